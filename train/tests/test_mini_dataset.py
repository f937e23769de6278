"""The procedural terrain dataset: its label maps, close-up folders and `travpro pairs` spec, and what
`travpro pairs` builds from them (checked here with numpy on the label maps: every pair's classes and
coverage, counts per class pair, the masks pixel for pixel); the held-out domain is another domain with other
relations, and the files are what travpro eval and the student's manifest read."""

import json
import os
import subprocess

import numpy as np
import pytest
from PIL import Image
from test_export import BIN

from travpro_train import manifest as mf
from travpro_train.mini import dataset as ds

SIZE = (64, 112)


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("mini"))
    meta = ds.generate(out, scenes=10, closeups=12, heldout_scenes=8, heldout_closeups=12, size=SIZE, pairs=4, seed=3)
    assert os.path.isfile(BIN), f"no travpro binary at {BIN}"
    for split in ("train", "heldout"):
        r = subprocess.run(
            [BIN, "pairs", "-q", os.path.join(out, split, "pairs.toml")], capture_output=True, text=True, timeout=600
        )
        assert r.returncode == 0, r.stderr
    return out, meta


def rows(path):
    with open(path) as f:
        return [json.loads(x) for x in f]


def png(path):
    return np.asarray(Image.open(path))


@pytest.mark.parametrize("split", ["train", "heldout"])
def test_labels_closeups_and_nonground_masks(mini, split):
    out, _ = mini
    d = os.path.join(out, split)
    sc = rows(os.path.join(d, "scenes.jsonl"))
    assert len(sc) == (10 if split == "train" else 8)
    masks = {r["image"]: r["mask"] for r in rows(os.path.join(d, "pairs.nonground.jsonl"))}
    assert sorted(masks) == sorted(r["image"] for r in sc)
    for r in sc:
        img, lab = png(os.path.join(d, r["image"])), png(os.path.join(d, r["labels"]))
        ng = png(os.path.join(d, masks[r["image"]]))
        assert masks[r["image"]] == "pairs/nonground/" + r["image"]
        assert img.shape == (*SIZE, 3) and lab.shape == ng.shape == SIZE and lab.dtype == np.uint8
        ids = set(np.unique(lab).tolist())
        assert ids <= set(ds.CLASSES) and sorted(ids) == r["classes"]
        assert ds.SKY in ids and any(ds.CLASSES[i]["ground"] for i in ids)
        np.testing.assert_array_equal(ng, np.where((lab == ds.SKY) | (lab == ds.OBSTACLE), 255, 0))
        assert Image.open(os.path.join(d, masks[r["image"]])).info["Software"].startswith("travpro")
        for i in ids:  # textures, not flat colours
            m = lab == i
            if ds.CLASSES[i]["ground"] and m.sum() >= 200:
                assert img[m].astype(float).std(axis=0).max() > 5, (r["image"], ds.CLASSES[i]["name"])
    cl = rows(os.path.join(d, "closeups.jsonl"))
    assert sorted(c["label"] for c in cl) == sorted(k for k, v in ds.CLASSES.items() if v["ground"])
    for c in cl:  # each close-up in the folder named by its class
        assert ds.CLASSES[c["label"]]["name"] == c["class"] and c["image"].split("/")[1] == c["class"]


@pytest.mark.parametrize("split", ["train", "heldout"])
def test_pairs_follow_the_fixed_relations(mini, split):
    out, _ = mini
    d = os.path.join(out, split)
    sem_rel = ds.TRAIN_SEM if split == "train" else ds.HELDOUT_SEM
    cond_rel = ds.TRAIN_COND if split == "train" else ds.HELDOUT_COND
    sem = rows(os.path.join(d, "pairs.sem.jsonl"))
    assert {p["relation"] for p in sem} == set(sem_rel) and len(sem) == 4 * len(sem_rel)
    for p in sem:
        a, b = ds.relation_classes(p["relation"])
        assert (p["pos"]["label"], p["neg"]["label"]) == (a, b)
        assert ds.CLASSES[a]["utility"] > ds.CLASSES[b]["utility"]
        for side in ("pos", "neg"):
            r = p[side]
            assert set(r) == {"image", "mask", "label"}
            assert (png(os.path.join(d, r["mask"])) == r["label"]).sum() >= 0.01 * SIZE[0] * SIZE[1]
            assert r["mask"] == r["image"].replace("scenes/", "labels/")
    close = {c["image"]: c["label"] for c in rows(os.path.join(d, "closeups.jsonl"))}
    cond = rows(os.path.join(d, "pairs.cond.jsonl"))
    assert {p["relation"] for p in cond} == set(cond_rel) and len(cond) == 4 * len(cond_rel)
    for p in cond:
        a, b = ds.relation_classes(p["relation"])
        assert set(p["pos"]) == set(p["neg"]) == {"image"}  # whole close-up images
        assert (close[p["pos"]["image"]], close[p["neg"]["image"]]) == (a, b)
        assert ds.CLASSES[a]["utility"] > ds.CLASSES[b]["utility"]
    assert rows(os.path.join(d, "pairs.jsonl")) == sem + cond
    summary = json.load(open(os.path.join(d, "pairs", "summary.json")))
    assert summary["totals"]["pairs"] == len(sem) + len(cond) and summary["totals"]["failed"] == 0


def test_heldout_relations_are_not_used_in_training():
    train = {frozenset(ds.relation_classes(r)) for r in ds.TRAIN_SEM + ds.TRAIN_COND}
    held = {frozenset(ds.relation_classes(r)) for r in ds.HELDOUT_SEM + ds.HELDOUT_COND}
    assert not train & held
    for r in ds.TRAIN_COND + ds.HELDOUT_COND:  # condition relations compare one material
        a, b = ds.relation_classes(r)
        assert ds.CLASSES[a]["material"] == ds.CLASSES[b]["material"]


def sky_pixels(out, split):
    """Per scene of the split, its sky pixels (label 0): [n, 3] uint8 each."""
    return [
        png(os.path.join(out, split, r["image"]))[png(os.path.join(out, split, r["labels"])) == ds.SKY]
        for r in rows(os.path.join(out, split, "scenes.jsonl"))
    ]


def test_conditions_and_domains_look_different(mini):
    out, _ = mini
    lum = {}
    for split in ("train", "heldout"):
        for c in rows(os.path.join(out, split, "closeups.jsonl")):
            lum[(split, c["class"])] = png(os.path.join(out, split, c["image"])).astype(float).mean()
    for m in ds.MATERIALS:  # wet is darker than dry, in both domains
        for split in ("train", "heldout"):
            assert lum[(split, f"{m}_wet")] < lum[(split, f"{m}_dry")], (split, m)
    sky = {split: np.concatenate(sky_pixels(out, split)).astype(float).mean(0) for split in ("train", "heldout")}
    assert sky["train"][2] - sky["heldout"][2] > 40  # a blue sky vs a dusk sky


def test_training_skies_vary_and_the_heldout_sky_is_fixed(mini):
    """Each training image's sky (what its puddles and wet sheen reflect) mixes towards its own random colour;
    the held-out domain's sky is the domain's, drawing nothing from the image's generator (so the held-out
    images are what they were before the training skies varied)."""
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    top, bottom = ds.sky_colours(rng, ds.DOMAINS["heldout"])
    assert rng.bit_generator.state == before
    assert np.array_equal(bottom, np.float32(ds.DOMAINS["heldout"]["sky"][1]))
    base = np.float32(ds.DOMAINS["train"]["sky"][1])
    bottoms = np.stack([ds.sky_colours(np.random.default_rng(i), ds.DOMAINS["train"])[1] for i in range(400)])
    mix = np.abs(bottoms - base).max(1)
    assert mix.max() <= ds.DOMAINS["train"]["sky_vary"] * (base.max() - 0.35) + 1e-6  # the mix's bound
    assert (mix > 0.1).mean() > 0.5 and bottoms.std(0).min() > 0.05
    out, _ = mini
    spread = {}
    for split in ("train", "heldout"):  # the sky's chromaticity per scene (the light gain divides out)
        means = np.stack([px.astype(float).mean(0) for px in sky_pixels(out, split)])
        spread[split] = (means / means.sum(1, keepdims=True)).std(0).max()
    assert spread["train"] > 2 * spread["heldout"], spread


def test_generation_is_deterministic(mini, tmp_path):
    out, _ = mini
    ds.generate(
        str(tmp_path / "a"), scenes=2, closeups=1, heldout_scenes=1, heldout_closeups=1, size=SIZE, pairs=1, seed=3
    )
    ds.generate(
        str(tmp_path / "b"), scenes=2, closeups=1, heldout_scenes=1, heldout_closeups=1, size=SIZE, pairs=1, seed=4
    )
    same = open(os.path.join(out, "train/scenes/0001.png"), "rb").read()
    assert open(tmp_path / "a/train/scenes/0001.png", "rb").read() == same
    assert open(tmp_path / "b/train/scenes/0001.png", "rb").read() != same


def test_travpro_eval_reads_the_pairs_and_masks(mini):
    out, meta = mini
    d = os.path.join(out, "heldout")
    assert os.path.isfile(BIN), f"no travpro binary at {BIN}"
    r = subprocess.run(
        [
            BIN,
            "eval",
            "--pairs",
            os.path.join(d, "pairs.jsonl"),
            "--nonground",
            os.path.join(d, "pairs.nonground.jsonl"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    n = 4 * (len(ds.HELDOUT_SEM) + len(ds.HELDOUT_COND))
    assert res["pairs"] == n == len(rows(os.path.join(d, "pairs.jsonl"))) and not res["skipped"]
    assert set(res["relations"]) == set(ds.HELDOUT_SEM + ds.HELDOUT_COND)
    assert 0.0 <= res["nonground_auroc"] <= 1.0


def test_student_manifest_for_a_split(mini, tmp_path):
    out, _ = mini
    split = os.path.join(out, "train")
    maps = tmp_path / "maps"
    imgs = [r["image"] for r in rows(os.path.join(split, "scenes.jsonl"))] + [
        r["image"] for r in rows(os.path.join(split, "closeups.jsonl"))
    ]
    for p in imgs:
        os.makedirs(maps / os.path.dirname(p), exist_ok=True)
        np.save(maps / (os.path.splitext(p)[0] + ".teacher.npy"), np.zeros((2, 3), np.float32))
    ds.write_manifest(split, str(maps), str(tmp_path / "manifest.jsonl"))
    m = mf.load(str(tmp_path / "manifest.jsonl"), (2, 3))
    assert len(m.entries) == 10 + 12 and sum(e.closeup for e in m.entries) == 12
    assert len(m.pairs) == 4 * len(ds.TRAIN_COND)
