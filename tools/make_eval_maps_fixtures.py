#!/usr/bin/env python3
"""Generates tests/fixtures/eval_maps/: precomputed maps scored by `travpro eval --maps`.

Two images of different sizes in different folders, their d maps (`.teacher.npy`, f32 [3, 4] and
f64 [1, 5, 6]) and π maps (`.nonground.npy`) under maps/, pairs over every region kind and a
non-ground file; the expected accuracy per relation (numpy: PyTorch's adaptive average pooling of
each region's mask, Σ c·d / Σ c) and the pixel AUROC (scikit-learn, π upsampled bilinearly).

    python tools/make_eval_maps_fixtures.py

Requires: torch numpy pillow scikit-learn (and tools/make_fixtures.py's helpers)
"""
import json
import os
import shutil
import sys

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from sklearn.metrics import roc_auc_score

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_fixtures import FIX, coverage_np, region_mask_np


def main():
    out = os.path.join(FIX, "eval_maps")
    shutil.rmtree(out, ignore_errors=True)
    rng = np.random.default_rng(16)
    images = {"imgs/a.png": ((64, 96), (3, 4), np.float32, (3, 4)),
              "sub/deep/b.png": ((48, 80), (5, 6), np.float64, (1, 5, 6))}
    d, pi = {}, {}
    for name, ((h, w), grid, dt, shape) in images.items():
        os.makedirs(os.path.dirname(os.path.join(out, name)), exist_ok=True)
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(os.path.join(out, name))
        stem = os.path.join(out, "maps", os.path.splitext(name)[0])
        os.makedirs(os.path.dirname(stem), exist_ok=True)
        d[name] = rng.normal(size=grid).astype(dt)
        pi[name] = rng.random(grid).astype(dt)
        np.save(stem + ".teacher.npy", d[name].reshape(shape))
        np.save(stem + ".nonground.npy", pi[name].reshape(shape))
    yy, xx = np.mgrid[0:64, 0:96]
    Image.fromarray(((yy // 32) * 2 + (xx // 48)).astype(np.uint8)).save(os.path.join(out, "labels_a.png"))
    yb, xb = np.mgrid[0:48, 0:80]
    Image.fromarray((((yb - 20) ** 2 + (xb - 50) ** 2) < 15 ** 2).astype(np.uint8) * 255).save(
        os.path.join(out, "blob_b.png"))

    regions = []
    for name, ((h, w), *_rest) in images.items():
        regions.append({"image": name})
        for _ in range(4):
            regions.append({"image": name, "point": [float(rng.integers(0, w)) + 0.5, int(rng.integers(0, h))]})
    regions += [{"image": "imgs/a.png", "mask": "labels_a.png", "label": lab} for lab in range(4)]
    regions.append({"image": "sub/deep/b.png", "mask": "blob_b.png"})

    def score(r):
        size = images[r["image"]][0]
        c = coverage_np(region_mask_np(r, out, size), images[r["image"]][1])
        return float((c * d[r["image"]].astype(np.float64)).sum() / c.sum())

    rels = ["dry>wet", "asphalt>gravel", None]
    lines, n, correct, relations = [], 0, 0, {}
    while n < 30:
        a, b = rng.choice(len(regions), 2, replace=False)
        sa, sb = score(regions[a]), score(regions[b])
        if abs(sa - sb) < 1e-3:  # clear margins: f32 vs f64 cannot flip them
            continue
        rel = rels[n % 3]
        line = {"pos": regions[a], "neg": regions[b]}
        if rel:
            line["relation"] = rel
        lines.append(json.dumps(line))
        n += 1
        correct += sa > sb
        if rel:
            e = relations.setdefault(rel, [0, 0])
            e[0] += 1
            e[1] += bool(sa > sb)
    # an image without a map and a path that leaves the JSONL's folder: reported, skipped
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(os.path.join(out, "imgs", "nomap.png"))
    bad = [json.dumps({"pos": {"image": "imgs/nomap.png"}, "neg": {"image": "imgs/a.png"}}),
           json.dumps({"pos": {"image": "imgs/a.png"}, "neg": {"image": "../eval_maps/imgs/a.png"}})]
    lines.insert(4, bad[0])
    lines.insert(9, bad[1])
    bad_lines = [i + 1 for i, line in enumerate(lines) if line in bad]
    with open(os.path.join(out, "pairs.jsonl"), "w") as f:
        f.write("\n".join(lines) + "\n")

    ng = {"ng_a.png": ((yy + 2 * xx) % 11 < 4).astype(np.uint8), "ng_b.png": (xb > 30).astype(np.uint8) * 255}
    for k, v in ng.items():
        Image.fromarray(v).save(os.path.join(out, k))
    ng_lines = [("imgs/a.png", "ng_a.png"), ("sub/deep/b.png", "ng_b.png")]
    with open(os.path.join(out, "nonground.jsonl"), "w") as f:
        f.writelines(json.dumps({"image": im, "mask": m}) + "\n" for im, m in ng_lines)
    scores, labels = [], []
    for im, m in ng_lines:
        mask = ng[m] != 0
        up = F.interpolate(torch.from_numpy(pi[im].astype(np.float64))[None, None], size=mask.shape,
                           mode="bilinear", align_corners=False)
        scores.append(up[0, 0].numpy().ravel())
        labels.append(mask.ravel())
    auroc = roc_auc_score(np.concatenate(labels), np.concatenate(scores))
    expected = {"pairs": n, "correct": int(correct), "accuracy": correct / n, "skipped": len(bad),
                "relations": {k: {"pairs": v[0], "correct": int(v[1])} for k, v in relations.items()},
                "bad_lines": bad_lines, "nonground_auroc": auroc}
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
    print("eval_maps:", n, "pairs,", correct, "correct, auroc", auroc)


if __name__ == "__main__":
    main()
