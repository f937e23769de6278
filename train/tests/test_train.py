"""Training: the step's loss wiring against numpy, a 20-step smoke run through the console entry point,
and --resume continuing exactly where the checkpoint stopped."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import GRID
from travpro_train import manifest as mf
from travpro_train import student
from travpro_train.cli import main
from travpro_train.images import pixels

TRAIN = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_take_visits_every_item_once_per_epoch_and_is_repeatable():
    seq = [i for s in range(6) for i in student.take(7, 3, s, 5, 0)]  # 18 draws = 2 epochs + 4
    assert sorted(seq[:7]) == list(range(7)) and sorted(seq[7:14]) == list(range(7))
    assert seq == [i for s in range(6) for i in student.take(7, 3, s, 5, 0)]
    assert seq != [i for s in range(6) for i in student.take(7, 3, s, 6, 0)]


def test_decoded_images_equal_the_files_and_are_read_once(dataset, monkeypatch):
    man = mf.load(dataset, GRID)
    paths = [e.image for e in man.entries]
    reads = []
    real = student.load_rgb
    monkeypatch.setattr(student, "load_rgb", lambda p, size: reads.append(p) or real(p, size))
    for _ in range(3):
        x = student.decoded(man, paths, (64, 96), False)
        x01 = student.decoded(man, paths[::-1], (64, 96), True)
    assert sorted(reads) == sorted(paths)  # each file once, whichever kind is asked for
    assert torch.equal(x, torch.stack([pixels(p, (64, 96)) for p in paths]))  # bit for bit
    from travpro_train.images import load_rgb

    want = np.stack([load_rgb(p, (64, 96)) for p in paths[::-1]]).transpose(0, 3, 1, 2) / np.float32(255)
    assert torch.equal(x01, torch.from_numpy(want.astype(np.float32)))
    monkeypatch.setattr(student, "CACHE_BYTES", 0)  # over the budget: read again each time, same values
    man2 = mf.load(dataset, GRID)
    assert torch.equal(student.decoded(man2, paths, (64, 96), False), x) and man2.decoded == {}
    assert len(reads) == 2 * len(paths)


def cfg_for(data, backbone, **kw):
    c = {
        "data": os.path.abspath(data),
        "backbone": backbone,
        "steps": 10,
        "batch": 3,
        "lr_lora": 1e-4,
        "lr_heads": 3e-4,
        "wd": 3.0,
        "wr": 2.0,
        "lora_rank": 4,
        "lora_alpha": 8.0,
        "cdim": 16,
        "grid": list(GRID),
        "size": [64, 96],
        "seed": 1,
        "pairs_per_step": 2,
        "weight_decay": 0.01,
    }
    c.update(kw)
    return c


def np_bce(logit, y):
    p = 1 / (1 + np.exp(-logit))
    return -(y * np.log(p) + (1 - y) * np.log(1 - p))


def np_smooth_l1(x):
    a = np.abs(x)
    return np.where(a < 1, 0.5 * x * x, a - 0.5)


@pytest.mark.parametrize("step", [0, 3])
def test_step_loss_equals_the_terms_computed_in_numpy(dataset, backbone, step):
    cfg = cfg_for(dataset, backbone)
    man = mf.load(dataset, GRID)
    model = student.build(cfg, "cpu").eval()
    total, l_ng, l_dist, l_rank = student.step_loss(model, man, cfg, step, "cpu")
    ents = [man.entries[i] for i in student.take(len(man.entries), 3, step, 1, 0)]
    prs = [man.pairs[i] for i in student.take(len(man.pairs), 2, step, 1, 1)]
    with torch.no_grad():

        def out(path):
            lg, d, _ = model(pixels(path, (64, 96))[None])
            return lg[0].double().numpy(), d[0].double().numpy()

        ng_terms, dist_terms = [], []
        for e in ents:
            lg, d = out(e.image)
            y = e.nonground.astype(np.float64)
            ng_terms.extend(np_bce(lg, y).ravel())
            dist_terms.extend(np_smooth_l1(d - e.teacher)[~e.nonground])
        rank = 0.0
        for p in prs:
            sp = (out(p.pos.image)[1] * p.pos.cover).sum() / p.pos.cover.sum()
            sn = (out(p.neg.image)[1] * p.neg.cover).sum() / p.neg.cover.sum()
            rank += np.log1p(np.exp(-(sp - sn)))
    ng, dist = np.mean(ng_terms), np.mean(dist_terms)
    assert l_ng.item() == pytest.approx(ng, rel=1e-5)
    assert l_dist.item() == pytest.approx(dist, rel=1e-5)
    assert l_rank.item() == pytest.approx(rank, rel=1e-5, abs=1e-6)
    assert total.item() == pytest.approx(ng + 3.0 * dist + 2.0 * rank, rel=1e-5)
    assert len(prs) == 2 and any(e.closeup for e in man.entries)


def test_optimizer_groups_and_cosine_schedule(dataset, backbone):
    cfg = cfg_for(dataset, backbone, steps=4)
    model = student.build(cfg, "cpu")
    opt, sched = student.optimizer_for(model, cfg)
    lora, heads = opt.param_groups
    assert lora["lr"] == 1e-4 and heads["lr"] == 3e-4
    n_lora = sum(p.numel() for p in lora["params"])
    assert n_lora == 2 * 4 * (2 * 4 * 48)  # 2 layers × q,k,v,o × (A [4, 48] + B [48, 4])
    assert sum(p.numel() for p in heads["params"]) == 16 * 48 + 16 + 2 * (16 + 1)
    assert all(
        not p.requires_grad
        for n, p in model.named_parameters()
        if "lora_" not in n and not n.startswith(("proj.", "nonground.", "preference."))
    )
    model.train()  # the backbone stays in eval mode: no training-time RoPE rescale/jitter, no dropout
    assert model.proj.training and not any(m.training for m in model.net.modules())
    lrs = []
    for _ in range(4):
        lrs.append(opt.param_groups[1]["lr"])
        opt.step()
        sched.step()
    # cosine annealing over 4 steps: lr·(1 + cos(π t / 4)) / 2
    np.testing.assert_allclose(lrs, [3e-4 * (1 + np.cos(np.pi * t / 4)) / 2 for t in range(4)], rtol=1e-12)


def test_smoke_20_steps_through_the_console_entry(dataset, backbone, tmp_path):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "travpro_train",
        "student",
        "--data",
        dataset,
        "-o",
        str(run),
        "--backbone",
        backbone,
        "--grid",
        "3x4",
        "--size",
        "64x96",
        "--steps",
        "20",
        "--cdim",
        "16",
        "--lora-rank",
        "4",
        "--lr-heads",
        "3e-3",
        "--lr-lora",
        "1e-3",
        "--log-every",
        "1",
        "--save-every",
        "10",
    ]
    env = dict(os.environ, PYTHONPATH=TRAIN + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log] == list(range(1, 21))
    for e in log:
        assert all(np.isfinite(e[k]) for k in ("loss", "ng", "dist", "rank"))
        assert e["loss"] == pytest.approx(e["ng"] + 3 * e["dist"] + 3 * e["rank"], rel=1e-5)
    assert log[0]["lr_lora"] == 1e-3 and log[-1]["lr_heads"] < 3e-3 * 0.01
    assert np.mean([e["loss"] for e in log[-5:]]) < np.mean([e["loss"] for e in log[:5]])
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 20 and json.loads((run / "config.json").read_text())["steps"] == 20


def args_for(data, backbone, run, *extra):
    return [
        "student",
        "--data",
        data,
        "-o",
        str(run),
        "--backbone",
        backbone,
        "--grid",
        "3x4",
        "--size",
        "64x96",
        "--steps",
        "6",
        "--cdim",
        "16",
        "--lora-rank",
        "4",
        "--lr-lora",
        "1e-2",
        "--log-every",
        "1",
        "--save-every",
        "3",
        "-q",
        *extra,
    ]


def test_resume_continues_exactly(dataset, backbone, tmp_path, monkeypatch):
    assert main(args_for(dataset, backbone, tmp_path / "a")) == 0
    real = student.step_loss

    def killed_at_5(model, man, cfg, step, device):
        if step == 4:  # steps 1-4 done, the checkpoint holds step 3
            raise KeyboardInterrupt
        return real(model, man, cfg, step, device)

    monkeypatch.setattr(student, "step_loss", killed_at_5)
    with pytest.raises(KeyboardInterrupt):
        main(args_for(dataset, backbone, tmp_path / "b"))
    monkeypatch.setattr(student, "step_loss", real)
    assert main(args_for(dataset, backbone, tmp_path / "b")) == 2  # no overwrite without --resume
    with open(tmp_path / "b" / "log.jsonl", "a") as f:
        f.write('{"step": 5, "lo')  # a line cut short by the kill
    assert main(args_for(dataset, backbone, tmp_path / "b", "--resume")) == 0
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 6
    for k in a["trainable"]:
        torch.testing.assert_close(b["trainable"][k], a["trainable"][k], rtol=0, atol=1e-6)
    la = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in lb] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose([e["loss"] for e in lb], [e["loss"] for e in la], rtol=1e-5)
    # other options than the run's are refused
    assert main(args_for(dataset, backbone, tmp_path / "b", "--resume", "--cdim", "8")) == 2
