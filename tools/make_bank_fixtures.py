#!/usr/bin/env python3
"""Writes tests/fixtures/bank/: references for `travpro bank`, `fit-teacher` and `grid-masks`
(tests/bank.rs, tests/fit_teacher.rs). numpy, scikit-learn, torch, safetensors and PIL from the
CI venv; the Rust tests read the files and need no Python.

Cases:
  lloyd/        tokens a.npy f32 [6, 8, C] with a ground mask, b.safetensors f32 [2, 5, 6, C]
                (no mask: --missing-mask ground), stats.safetensors (token_mean, token_std),
                init.safetensors (bank B0 [K, C]); expected.safetensors: the centroids of
                scikit-learn KMeans(init=B0, n_init=1, algorithm="lloyd", max_iter=N, tol=0) on the
                same standardised, l2-normalised ground tokens, for N = 1 and N = ITERS, and the
                per-iteration inertia. The generator replays Lloyd in numpy, checks it equals
                scikit-learn, and checks that every assignment of every iteration is far from a
                tie (second-best distance - best >= MARGIN); expected.json: the inertia.
  empty/        as lloyd, but B0 has one centroid no token is nearest: scikit-learn re-seeds it
                with the token farthest from its centroid (checked unique by MARGIN).
  pp/           a clustered set (8 blobs of unequal sizes) for k-means++; expected.json holds the
                median final inertia of scikit-learn's k-means++ over 5 seeds.
  fit/          a readout problem: tokens/images/img*.safetensors f32 [4, 6, C], images/*.png
                (25 x 37, for point regions), labels/*.png label maps, bin/*.png binary masks,
                ground/images/img*.npy ground masks, bank.safetensors (a partial bank),
                pairs.jsonl (whole-image, mask + label, binary mask and point regions, plus two
                bad lines); expected.json: u, log_tau, m, sigma_f after 100 full-batch
                AdamW steps (torch.optim.AdamW, lr 3e-2, weight decay 0.01) on the loss
                sum -log sigmoid(fbar(R+) - fbar(R-)) by autograd in float64.
  e2e/          tokens whose class carries a known preference (asphalt > gravel > puddle; sky is
                non-ground), in train/ (16 images) and held/ (8 held-out images), each with
                tokens/images/*.safetensors [6, 8, C], labels/images/*.png label maps,
                nonground/images/*.png (sky) and pairs.jsonl (label-mask regions).
  grid/         non-ground PNG masks (one with exact half-and-half windows) and the ground masks
                grid-masks must write, from torch's adaptive_avg_pool2d (fraction < 0.5).

Usage: python tools/make_bank_fixtures.py   (rewrites tests/fixtures/bank/)
"""

import json
import os
import shutil

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file as _save_file
from sklearn.cluster import KMeans

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "bank")
MARGIN = 1e-3
ITERS = 6


def normalize(raw, mean, std):
    """The Rust normalisation: f64 standardise, l2-normalise, round to f32."""
    z = (raw.astype(np.float64) - mean.astype(np.float64)) / std.astype(np.float64)
    n = np.maximum(np.sqrt((z * z).sum(-1, keepdims=True)), 1e-12)
    return (z / n).astype(np.float32)


def sq_dist(x, c):
    return ((x[:, None, :] - c[None, :, :]) ** 2).sum(-1)


def lloyd(x, c0, iters):
    """Lloyd as scikit-learn runs it (empty clusters: the farthest tokens), checking margins."""
    c = c0.copy()
    inertia = []
    for _ in range(iters):
        d = sq_dist(x, c)
        lab = d.argmin(1)
        srt = np.sort(d, 1)
        assert (srt[:, 1] - srt[:, 0]).min() >= MARGIN, "assignment too close to a tie"
        inertia.append(float(d[np.arange(len(x)), lab].sum()))
        sums = np.zeros_like(c)
        counts = np.zeros(len(c))
        np.add.at(sums, lab, x)
        np.add.at(counts, lab, 1)
        empty = np.where(counts == 0)[0]
        if len(empty):
            far = d[np.arange(len(x)), lab]
            order = np.argsort(-far, kind="stable")
            gaps = far[order[: len(empty)]] - far[order[1 : len(empty) + 1]]
            assert gaps.min() >= MARGIN, "farthest tokens too close to a tie"
            for e, i in zip(empty, order[: len(empty)]):
                sums[lab[i]] -= x[i]
                counts[lab[i]] -= 1
                sums[e] = x[i]
                counts[e] = 1
        nz = counts > 0
        c = sums.copy()
        c[nz] = sums[nz] / counts[nz, None]
    return c, inertia


def sklearn_lloyd(x, c0, iters):
    km = KMeans(
        n_clusters=len(c0), init=c0, n_init=1, algorithm="lloyd", max_iter=iters, tol=0
    )
    km.fit(x)
    return km.cluster_centers_


def save_file(tensors, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    _save_file(tensors, path)


def write_npy(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.save(path, arr)


def lloyd_case(name, seed, empty):
    rng = np.random.default_rng(seed)
    c, k = 24, 5
    centers = rng.normal(size=(k, c))
    mean = rng.normal(size=c).astype(np.float32) * 0.5
    std = rng.uniform(0.5, 2.0, size=c).astype(np.float32)

    def tokens(shape):
        lab = rng.integers(0, k, size=shape)
        z = centers[lab] + 0.25 * rng.normal(size=shape + (c,))
        return (z * std + mean).astype(np.float32)

    a = tokens((6, 8))
    b = tokens((2, 5, 6))
    ground = rng.random((6, 8)) > 0.25
    x = np.concatenate(
        [normalize(a, mean, std)[ground], normalize(b, mean, std).reshape(-1, c)]
    )
    x64 = x.astype(np.float64)
    # B0: the true centres (normalised) moved by noise, so that Lloyd has work to do
    b0 = centers / np.linalg.norm(centers, axis=1, keepdims=True)
    b0 = b0 + 0.3 * rng.normal(size=b0.shape) / np.sqrt(c)
    if empty:
        b0[2] = -3.0 * b0.mean(0) / np.linalg.norm(b0.mean(0))
    b0 = b0.astype(np.float32)
    mine1, _ = lloyd(x64, b0.astype(np.float64), 1)
    mine, inertia = lloyd(x64, b0.astype(np.float64), ITERS)
    ref1 = sklearn_lloyd(x64, b0.astype(np.float64), 1)
    ref = sklearn_lloyd(x64, b0.astype(np.float64), ITERS)
    assert np.abs(mine1 - ref1).max() < 1e-10 and np.abs(mine - ref).max() < 1e-10, (
        "numpy Lloyd disagrees with scikit-learn"
    )
    if empty:
        d0 = sq_dist(x64, b0.astype(np.float64)).argmin(1)
        assert 2 not in d0, "the empty case has no empty cluster"
    d = os.path.join(OUT, name)
    write_npy(os.path.join(d, "tokens", "a.npy"), a)
    save_file({"tokens": b}, os.path.join(d, "tokens", "b.safetensors"))
    write_npy(os.path.join(d, "ground", "a.npy"), ground)
    save_file(
        {"token_mean": mean, "token_std": std}, os.path.join(d, "stats.safetensors")
    )
    save_file({"bank": b0}, os.path.join(d, "init.safetensors"))
    save_file(
        {"centroids_1": ref1.astype(np.float32), "centroids": ref.astype(np.float32)},
        os.path.join(d, "expected.safetensors"),
    )
    with open(os.path.join(d, "expected.json"), "w") as f:
        json.dump({"inertia": inertia}, f)
    return len(x)


def pp_case():
    rng = np.random.default_rng(7)
    c, k = 12, 8
    sizes = [600, 400, 300, 250, 200, 120, 80, 50]
    centers = rng.normal(size=(k, c)) * 3
    x = np.concatenate(
        [centers[i] + 0.3 * rng.normal(size=(s, c)) for i, s in enumerate(sizes)]
    )
    x = x[rng.permutation(len(x))].astype(np.float32)
    mean = np.zeros(c, np.float32)
    std = np.ones(c, np.float32)
    z = normalize(x, mean, std).astype(np.float64)
    inertia = []
    for s in range(5):
        km = KMeans(
            n_clusters=k, init="k-means++", n_init=1, algorithm="lloyd", random_state=s
        )
        inertia.append(float(km.fit(z).inertia_))
    d = os.path.join(OUT, "pp")
    write_npy(os.path.join(d, "tokens", "x.npy"), x.reshape(len(x), 1, c))
    save_file(
        {"token_mean": mean, "token_std": std}, os.path.join(d, "stats.safetensors")
    )
    with open(os.path.join(d, "expected.json"), "w") as f:
        json.dump(
            {"k": k, "sklearn_inertia": inertia, "median": float(np.median(inertia))}, f
        )


def write_png(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(arr).save(path)


def cov(mask, h, w):
    """Adaptive average pooling of a pixel mask to [h, w] (torch's windows)."""
    t = torch.from_numpy(mask.astype(np.float64))[None, None]
    return torch.nn.functional.adaptive_avg_pool2d(t, (h, w))[0, 0].numpy()


def fit_case():
    rng = np.random.default_rng(11)
    c, k, gh, gw, ih, iw, nimg = 16, 8, 4, 6, 25, 37, 10
    d = os.path.join(OUT, "fit")
    mean = rng.normal(size=c).astype(np.float32) * 0.3
    std = rng.uniform(0.5, 1.5, size=c).astype(np.float32)
    bank = rng.normal(size=(k, c))
    bank = (bank / np.linalg.norm(bank, axis=1, keepdims=True)).astype(np.float32)
    proto_pref = rng.normal(size=k)
    toks, labels, grounds = [], [], []
    for i in range(nimg):
        lab = rng.integers(0, 4, size=(ih, iw)).astype(np.uint8)
        # blocky label maps (so masks cover cells unevenly), then tokens near the bank rows
        lab = np.kron(rng.integers(0, 4, size=(5, 5)), np.ones((5, 8), np.uint8))[
            :ih, :iw
        ]
        lab = lab.astype(np.uint8)
        which = rng.integers(0, k, size=(gh, gw))
        z = bank[which] + 0.6 * rng.normal(size=(gh, gw, c))
        raw = (z * std + mean).astype(np.float32)
        save_file(
            {"tokens": raw}, os.path.join(d, "tokens", "images", f"img{i}.safetensors")
        )
        write_png(
            os.path.join(d, "images", f"img{i}.png"),
            rng.integers(0, 255, (ih, iw, 3), dtype=np.uint8),
        )
        write_png(os.path.join(d, "labels", f"img{i}.png"), lab)
        write_png(
            os.path.join(d, "bin", f"img{i}.png"), ((lab == 1) * 255).astype(np.uint8)
        )
        g = rng.random((gh, gw)) > 0.2
        write_npy(os.path.join(d, "ground", "images", f"img{i}.npy"), g)
        toks.append(raw)
        labels.append(lab)
        grounds.append(g)
    save_file(
        {
            "bank": bank,
            "token_mean": mean,
            "token_std": std,
            "scores": np.zeros(k, np.float32),
            "log_tau": np.array([np.log(0.1)], np.float32),
        },
        os.path.join(d, "bank.safetensors"),
    )

    # regions: (json, weights [gh, gw] or None when empty)
    def region(i):
        kind = rng.integers(0, 4)
        img = f"images/img{i}.png"
        if kind == 0:
            return {"image": img}, np.ones((gh, gw))
        if kind == 1:
            lab = int(rng.integers(0, 4))
            return {"image": img, "mask": f"labels/img{i}.png", "label": lab}, cov(
                labels[i] == lab, gh, gw
            )
        if kind == 2:
            return {"image": img, "mask": f"bin/img{i}.png"}, cov(
                labels[i] == 1, gh, gw
            )
        x, y = int(rng.integers(0, iw)), int(rng.integers(0, ih))
        m = np.zeros((ih, iw), bool)
        m[y, x] = True
        return {"image": img, "point": [x, y]}, cov(m, gh, gw)

    zs = [
        torch.from_numpy(normalize(t, mean, std).astype(np.float64)).reshape(-1, c)
        for t in toks
    ]
    B = torch.from_numpy(bank.astype(np.float64))
    logits = [z @ B.T for z in zs]
    pairs, lines = [], []
    while len(pairs) < 150:
        i, j = rng.integers(0, nimg, size=2)
        (ra, wa), (rb, wb) = region(i), region(j)
        if wa.sum() == 0 or wb.sum() == 0:
            continue

        # the order follows a hidden preference of the covered tokens, with some noise
        def hidden(w, t):
            a = torch.softmax(logits[t] / 0.1, 1) @ torch.from_numpy(proto_pref)
            return float((torch.from_numpy(w.reshape(-1)) * a).sum() / w.sum())

        if hidden(wa, i) + 0.1 * rng.normal() < hidden(wb, j):
            (ra, wa, i), (rb, wb, j) = (rb, wb, j), (ra, wa, i)
        pairs.append((i, wa.reshape(-1) / wa.sum(), j, wb.reshape(-1) / wb.sum()))
        lines.append(json.dumps({"pos": ra, "neg": rb, "relation": "hidden"}))
    bad = [
        json.dumps(
            {"pos": {"image": "../outside.png"}, "neg": {"image": "images/img0.png"}}
        ),
        json.dumps(
            {
                "pos": {"image": "images/missing.png"},
                "neg": {"image": "images/img0.png"},
            }
        ),
    ]
    with open(os.path.join(d, "pairs.jsonl"), "w") as f:
        f.write(
            "\n".join(lines[:70] + bad[:1] + lines[70:120] + bad[1:] + lines[120:])
            + "\n"
        )

    u = torch.zeros(k, dtype=torch.float64, requires_grad=True)
    log_tau = torch.tensor(
        float(np.float32(np.log(0.1))), dtype=torch.float64, requires_grad=True
    )
    opt = torch.optim.AdamW([u, log_tau], lr=3e-2, weight_decay=0.01)
    wts = [(torch.from_numpy(wa), torch.from_numpy(wb)) for (_, wa, _, wb) in pairs]

    def fbar(t, w):
        a = torch.softmax(logits[t] / torch.exp(log_tau), 1)
        return (w * (a @ u)).sum()

    for _ in range(100):
        opt.zero_grad()
        loss = sum(
            -torch.nn.functional.logsigmoid(fbar(i, wa) - fbar(j, wb))
            for (i, _, j, _), (wa, wb) in zip(pairs, wts)
        )
        loss.backward()
        opt.step()
    with torch.no_grad():
        acc = np.mean(
            [
                float(fbar(i, wa) > fbar(j, wb))
                for (i, _, j, _), (wa, wb) in zip(pairs, wts)
            ]
        )
        used = sorted({p[0] for p in pairs} | {p[2] for p in pairs})
        f = torch.cat(
            [
                (torch.softmax(logits[t] / torch.exp(log_tau), 1) @ u)[
                    torch.from_numpy(grounds[t].reshape(-1))
                ]
                for t in used
            ]
        )
        m, s = float(f.mean()), float(f.std(unbiased=False))
    with open(os.path.join(d, "expected.json"), "w") as f:
        json.dump(
            {
                "u": u.detach().numpy().tolist(),
                "log_tau": log_tau.item(),
                "map_mean": m,
                "map_std": s,
                "train_accuracy": float(acc),
                "pairs": len(pairs),
            },
            f,
        )
    return acc


def e2e_case():
    rng = np.random.default_rng(5)
    c, gh, gw, cell = 16, 6, 8, 8
    d = os.path.join(OUT, "e2e")
    # class 0 asphalt > 1 gravel > 2 puddle; 3 sky (non-ground)
    centers = rng.normal(size=(4, c)) * 2.0
    offset = rng.normal(size=c) * 3.0

    def image(name, sub):
        lab = np.full((gh, gw), 3)
        sky = int(rng.integers(1, 3))
        for r in range(sky, gh):
            lab[r] = rng.integers(0, 3, size=gw)
        z = centers[lab] + 0.7 * rng.normal(size=(gh, gw, c)) + offset
        save_file(
            {"tokens": z.astype(np.float32)},
            os.path.join(d, sub, "tokens", "images", f"{name}.safetensors"),
        )
        px = np.kron(lab, np.ones((cell, cell), np.int64)).astype(np.uint8)
        write_png(os.path.join(d, sub, "labels", "images", f"{name}.png"), px)
        write_png(
            os.path.join(d, sub, "nonground", "images", f"{name}.png"),
            ((px == 3) * 255).astype(np.uint8),
        )
        return lab

    def pairs(names, labs, n):
        out = []
        while len(out) < n:
            i, j = rng.integers(0, len(names), size=2)
            a, b = sorted(rng.choice(3, size=2, replace=False))
            if not ((labs[i] == a).any() and (labs[j] == b).any()):
                continue
            out.append(
                json.dumps(
                    {
                        "pos": {
                            "image": f"images/{names[i]}.png",
                            "mask": f"labels/images/{names[i]}.png",
                            "label": int(a),
                        },
                        "neg": {
                            "image": f"images/{names[j]}.png",
                            "mask": f"labels/images/{names[j]}.png",
                            "label": int(b),
                        },
                        "relation": f"{a}>{b}",
                    }
                )
            )
        return out

    train = [f"train{i}" for i in range(16)]
    held = [f"held{i}" for i in range(8)]
    tl = [image(n, "train") for n in train]
    hl = [image(n, "held") for n in held]
    with open(os.path.join(d, "train", "pairs.jsonl"), "w") as f:
        f.write("\n".join(pairs(train, tl, 120)) + "\n")
    with open(os.path.join(d, "held", "pairs.jsonl"), "w") as f:
        f.write("\n".join(pairs(held, hl, 60)) + "\n")


def grid_case():
    """Non-ground masks and the ground masks grid-masks must write (torch's pooling windows)."""
    rng = np.random.default_rng(3)
    d = os.path.join(OUT, "grid")
    ng = (rng.random((25, 37)) > 0.55).astype(np.uint8) * 255
    write_png(os.path.join(d, "masks", "sub", "random.png"), ng)
    frac = cov(ng > 0, 4, 6)
    write_npy(
        os.path.join(d, "expected", "sub", "random.npy"), (frac < 0.5).astype(np.uint8)
    )
    # exact ties: each 2 x 2 window of this 4 x 4 mask is half non-ground -> non-ground
    tie = (
        np.array([[1, 0, 1, 1], [0, 1, 0, 0], [0, 0, 1, 0], [1, 1, 0, 0]], np.uint8) * 7
    )
    write_png(os.path.join(d, "masks", "tie.png"), tie)
    write_npy(
        os.path.join(d, "expected", "tie.npy"),
        (cov(tie > 0, 2, 2) < 0.5).astype(np.uint8),
    )


def main():
    if os.path.exists(OUT):
        shutil.rmtree(OUT)
    n = lloyd_case("lloyd", 1, False)
    m = lloyd_case("empty", 2, True)
    pp_case()
    acc = fit_case()
    e2e_case()
    grid_case()
    print(f"lloyd {n} tokens, empty {m} tokens, fit train accuracy {acc:.3f}")


if __name__ == "__main__":
    main()
