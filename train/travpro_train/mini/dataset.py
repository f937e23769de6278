"""A procedural terrain dataset for the miniature TravPro pipeline.

    python -m travpro_train.mini.dataset OUT [--scenes 240] [--closeups 120] [--heldout-scenes 80]
                                             [--heldout-closeups 48] [--size 128x224] [--pairs 40] [--seed 0]

Scenes (H × W, default 128 × 224) have a sky above a tilted horizon, ground made of one to three material
strips (asphalt, gravel, soil, grass: each a procedural texture with structure and noise) in a condition
(dry or wet, and puddle blobs inside a strip), and zero to two obstacles. In the training domain each image's
sky (what wet sheen and puddles reflect) mixes towards a random colour of its own (`sky_vary`): students trained
under one blue sky learned puddles by the reflection's colour, and on the held-out dusk domain put grass puddles
above dry grass. Close-ups are whole images of one material in one condition (dry, wet, puddle =
water-covered), a zoomed-in texture. Every scene has a pixel label map.

Class ids (the label maps' values): 0 sky, 1 obstacle (non-ground); 2 + 3·m + c for material m (asphalt,
gravel, soil, grass) and condition c (dry, wet, puddle). A fixed latent preference u = M[material] +
C[condition] orders the ground classes; the relations are fixed class relations consistent with u:

- train: TRAIN_SEM between scene regions (P_sem), TRAIN_COND between whole close-ups (P_cond);
- held-out: another domain (other material palettes, darker and warmer lighting, another sky) with the
  relations HELDOUT_SEM and HELDOUT_COND, none of which appears in training.

The generator writes annotations, not pairs: each split gets a `travpro pairs` spec (pairs.toml: the scenes a
semantic source with the 14 classes, sky and obstacle non-ground; the close-ups an image-label source, each in
a folder named by its class; `--pairs` pairs per class pair), and `travpro pairs SPLIT/pairs.toml` builds the
pairs and the non-ground masks (examples/mini/run.sh). Layout of OUT:

    classes.json, relations.json, meta.json
    {train,heldout}/scenes/NNNN.png; labels/NNNN.png (8-bit ids)
                                    (only images below scenes/ and closeup/: tokens run on those folders)
    {train,heldout}/closeup/<class>/NNNN.png
    {train,heldout}/scenes.jsonl     {"image", "labels", "classes": [ids present]}
    {train,heldout}/closeups.jsonl   {"image", "class", "label"}
    {train,heldout}/pairs.toml       the spec; travpro pairs writes next to it pairs.jsonl (P_sem + P_cond),
                                     pairs.sem.jsonl, pairs.cond.jsonl, pairs.nonground.jsonl and
                                     pairs/nonground/scenes/NNNN.png (255 = non-ground), pairs/summary.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
from PIL import Image

MATERIALS = ["asphalt", "gravel", "soil", "grass"]
CONDITIONS = ["dry", "wet", "puddle"]
SKY, OBSTACLE = 0, 1
M_UTIL = {"asphalt": 3.0, "gravel": 2.0, "grass": 1.5, "soil": 1.0}
C_UTIL = {"dry": 0.0, "wet": -0.7, "puddle": -1.8}


def class_id(material: str, condition: str) -> int:
    return 2 + 3 * MATERIALS.index(material) + CONDITIONS.index(condition)


CLASSES = {SKY: {"name": "sky", "ground": False}, OBSTACLE: {"name": "obstacle", "ground": False}}
for _m in MATERIALS:
    for _c in CONDITIONS:
        CLASSES[class_id(_m, _c)] = {
            "name": f"{_m}_{_c}",
            "material": _m,
            "condition": _c,
            "ground": True,
            "utility": M_UTIL[_m] + C_UTIL[_c],
        }
BY_NAME = {v["name"]: k for k, v in CLASSES.items()}

TRAIN_SEM = [
    "asphalt_dry>gravel_dry",
    "gravel_dry>soil_dry",
    "asphalt_dry>soil_dry",
    "grass_dry>soil_dry",
    # without it no training relation orders grass against asphalt or gravel, so the held-out
    # asphalt_dry > grass_dry followed from nothing and was a coin flip per seed (teacher 0.525)
    "gravel_dry>grass_dry",
    "soil_dry>soil_puddle",
    "gravel_dry>gravel_puddle",
    "asphalt_dry>asphalt_puddle",
]
TRAIN_COND = [
    "asphalt_dry>asphalt_wet",
    "gravel_dry>gravel_wet",
    "soil_dry>soil_wet",
    "grass_dry>grass_wet",
    "asphalt_wet>asphalt_puddle",
]
HELDOUT_SEM = ["grass_dry>grass_puddle", "asphalt_wet>soil_wet", "gravel_wet>soil_puddle", "asphalt_dry>grass_dry"]
HELDOUT_COND = ["gravel_wet>gravel_puddle", "soil_wet>soil_puddle", "grass_wet>grass_puddle"]

# per domain: material base colours (RGB 0..1), lighting and sky
DOMAINS = {
    "train": {
        "palette": {
            "asphalt": (0.30, 0.30, 0.32),
            "gravel": (0.55, 0.50, 0.44),
            "soil": (0.45, 0.32, 0.20),
            "grass": (0.25, 0.45, 0.18),
        },
        "light": (0.9, 1.15),
        "tint": (1.0, 1.0, 1.0),
        "sky": ((0.35, 0.55, 0.90), (0.80, 0.88, 0.97)),
        # per image, the sky (and so what wet ground and puddles reflect) mixes towards a random colour by
        # U(0, sky_vary): clear, overcast and tinted skies, as real training data has them
        "sky_vary": 0.7,
    },
    "heldout": {
        "palette": {
            "asphalt": (0.36, 0.34, 0.38),
            "gravel": (0.60, 0.47, 0.40),
            "soil": (0.52, 0.30, 0.18),
            "grass": (0.34, 0.46, 0.16),
        },
        "light": (0.65, 0.9),
        "tint": (1.08, 0.98, 0.88),
        "sky": ((0.55, 0.45, 0.60), (0.95, 0.70, 0.50)),
    },
}


def relation_classes(rel: str) -> tuple[int, int]:
    a, b = rel.split(">")
    return BY_NAME[a], BY_NAME[b]


# ---------------------------------------------------------------- noise and textures


def smooth_noise(rng, h, w, cell_h, cell_w=None):
    """Value noise: a random grid of cells ~cell pixels apart, bicubically upsampled, in about [-1, 1]."""
    cell_w = cell_w or cell_h
    gh, gw = max(2, int(np.ceil(h / cell_h)) + 1), max(2, int(np.ceil(w / cell_w)) + 1)
    g = rng.uniform(-1, 1, size=(gh, gw)).astype(np.float32)
    im = Image.fromarray(g, mode="F").resize((w, h), Image.BICUBIC)
    return np.asarray(im, dtype=np.float32)


def fbm(rng, h, w, base, octaves=3):
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * smooth_noise(rng, h, w, max(1.0, base / 2**o))
        total += amp
        amp *= 0.5
    return out / total


def voronoi(rng, h, w, cell):
    """Jittered-grid Voronoi: per pixel the id of its nearest seed and the gap to the second nearest."""
    gh, gw = int(np.ceil(h / cell)) + 2, int(np.ceil(w / cell)) + 2
    sy = (np.arange(gh)[:, None] - 1 + rng.uniform(0, 1, size=(gh, gw))) * cell
    sx = (np.arange(gw)[None, :] - 1 + rng.uniform(0, 1, size=(gh, gw))) * cell
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cy, cx = (yy // cell).astype(int) + 1, (xx // cell).astype(int) + 1
    d = []
    ids = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ny, nx = np.clip(cy + dy, 0, gh - 1), np.clip(cx + dx, 0, gw - 1)
            d.append((sy[ny, nx] - yy) ** 2 + (sx[ny, nx] - xx) ** 2)
            ids.append(ny * gw + nx)
    d = np.sqrt(np.stack(d, -1))
    ids = np.stack(ids, -1)
    order = np.argsort(d, axis=-1)
    nearest = np.take_along_axis(ids, order[..., :1], -1)[..., 0]
    d1 = np.take_along_axis(d, order[..., :2], -1)
    return nearest, d1[..., 1] - d1[..., 0], gh * gw


def material_texture(rng, material, h, w, base, zoom=1.0):
    """Dry material texture, RGB float [h, w, 3]."""
    base = np.asarray(base, np.float32)
    px = rng.normal(0, 1, size=(h, w)).astype(np.float32)
    if material == "asphalt":
        lum = 0.05 * px + 0.04 * fbm(rng, h, w, 24 * zoom)
        lum += 0.18 * (rng.uniform(size=(h, w)) < 0.03)  # light aggregate speckles
        rgb = base + lum[..., None]
    elif material == "gravel":
        ids, gap, n = voronoi(rng, h, w, 5.0 * zoom)
        shade = rng.uniform(-0.15, 0.15, size=n).astype(np.float32)[ids]
        hue = rng.uniform(-0.04, 0.04, size=(n, 3)).astype(np.float32)[ids]
        edge = np.clip(1.0 - gap / (1.2 * zoom), 0, 1)
        rgb = base + hue + (shade - 0.22 * edge + 0.03 * px)[..., None]
    elif material == "soil":
        lum = 0.12 * fbm(rng, h, w, 20 * zoom) + 0.05 * px
        clods = (fbm(rng, h, w, 5 * zoom, 2) > 0.45).astype(np.float32)
        rgb = base + (lum - 0.10 * clods)[..., None]
    elif material == "grass":
        blades = smooth_noise(rng, h, w, 6 * zoom, 1.2 * zoom)  # streaks elongated vertically
        patches = fbm(rng, h, w, 28 * zoom)
        rgb = base + 0.10 * blades[..., None] + 0.05 * px[..., None]
        rgb = rgb + np.float32(0.06) * patches[..., None] * np.array([1.0, 0.7, -0.2], np.float32)
    else:
        raise ValueError(material)
    return rgb.astype(np.float32)


def apply_condition(rng, rgb, condition, sky_colour, zoom=1.0):
    """Wet: darker, lower contrast, a sheen of specular highlights. Puddle: water reflecting the sky, with ripples
    and a faint trace of the ground below."""
    h, w, _ = rgb.shape
    if condition == "dry":
        return rgb
    mean = rgb.mean(axis=(0, 1), keepdims=True)
    if condition == "wet":
        out = 0.6 * (0.85 * rgb + 0.15 * mean)
        sheen = np.clip(fbm(rng, h, w, 18 * zoom), 0, None) ** 2
        return out + 0.35 * sheen[..., None] * np.asarray(sky_colour, np.float32)
    if condition == "puddle":
        yy = np.mgrid[0:h, 0:w][0].astype(np.float32)
        ripple = 0.09 * np.sin(2 * np.pi * (yy / (3.0 * zoom) + 0.8 * fbm(rng, h, w, 16 * zoom)))
        water = (
            0.65 * np.asarray(sky_colour, np.float32)
            + ripple[..., None]
            + 0.06 * smooth_noise(rng, h, w, 30 * zoom)[..., None]
        )
        return 0.7 * water + 0.3 * 0.6 * rgb  # muddy: a trace of the ground below
    raise ValueError(condition)


def sky_colours(rng, dom) -> tuple[np.ndarray, np.ndarray]:
    """The image's sky (top, bottom), RGB f32: the domain's, mixed towards a random colour (the top towards a
    darker one) in the domains that vary it; no draw from rng otherwise."""
    top, bottom = (np.asarray(c, np.float32) for c in dom["sky"])
    vary = dom.get("sky_vary", 0.0)
    if vary > 0:
        a = np.float32(rng.uniform(0, vary))
        target = rng.uniform(0.35, 1.0, size=3).astype(np.float32)
        top, bottom = (1 - a) * top + a * 0.8 * target, (1 - a) * bottom + a * target
    return top, bottom


def finish(rgb, rng, dom):
    lo, hi = dom["light"]
    light = rng.uniform(lo, hi) * np.asarray(dom["tint"], np.float32) * rng.uniform(0.96, 1.04, size=3)
    return (np.clip(rgb * light, 0, 1) * 255 + 0.5).astype(np.uint8)


# ---------------------------------------------------------------- scenes and close-ups


def scene(rng, h, w, dom, force=None):
    """→ (uint8 RGB [h, w, 3], uint8 labels [h, w]). `force`: a ground class id the scene must hold (on at
    least 1 % of its pixels), so that every class a relation needs appears in the split."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    horizon = rng.uniform(0.25, 0.45) * h + rng.uniform(-0.08, 0.08) * (xx - w / 2)
    labels = np.full((h, w), SKY, np.uint8)
    top, bottom = sky_colours(rng, dom)
    t = np.clip(yy / max(1.0, horizon.mean()), 0, 1)[..., None]
    rgb = (1 - t) * top + t * bottom
    clouds = np.clip(fbm(rng, h, w, 30) - 0.2, 0, None)[..., None]
    rgb = rgb + 0.6 * clouds * (1 - rgb)
    ground = yy >= horizon
    # material strips: boundaries converge towards a vanishing point on the horizon
    k = int(rng.integers(1, 4))
    mats = list(rng.choice(MATERIALS, size=k, replace=False))
    vx = rng.uniform(0.3, 0.7) * w
    depth = np.clip((yy - horizon) / (h - horizon + 1e-6), 0, 1)
    xs = np.sort(rng.uniform(-0.4, 1.4, size=k - 1)) * w if k > 1 else np.zeros(0)
    strip = np.zeros((h, w), int)
    for b in xs:
        strip += (xx > vx + (b - vx) * depth).astype(int)
    conds = ["wet" if rng.uniform() < 0.4 else "dry" for _ in range(k)]
    n_puddles = [int(rng.integers(0, 3)) if rng.uniform() < 0.6 else 0 for _ in range(k)]
    forced = None
    if force is not None:
        fm, fc = CLASSES[force]["material"], CLASSES[force]["condition"]
        forced = int(np.argmax([(ground & (strip == i)).sum() for i in range(k)]))  # the largest strip
        if fm in mats:
            mats[mats.index(fm)] = mats[forced]
        mats[forced] = fm
        if fc != "puddle":
            conds[forced] = fc
    sky_colour = bottom
    min_px = max(1, h * w // 100)
    for i, m in enumerate(mats):
        region = ground & (strip == i)
        if not region.any():
            continue
        tex = apply_condition(rng, material_texture(rng, m, h, w, dom["palette"][m]), conds[i], sky_colour)
        rgb[region] = tex[region]
        labels[region] = class_id(m, conds[i])
        need = forced == i and CLASSES[force]["condition"] == "puddle"
        water = None
        for attempt in range(n_puddles[i] + (20 if need else 0)):  # puddle blobs inside the strip
            ys, xs_ = np.nonzero(region)
            j = int(rng.integers(len(ys)))
            cy, cx = ys[j], xs_[j]
            grow = 1.0 + (0.15 * attempt if need else 0.0)
            ry = rng.uniform(3, 10) * (0.4 + depth[cy, cx]) * grow
            rx = rng.uniform(10, 30) * (0.4 + depth[cy, cx]) * grow
            edge = 1 + 0.25 * smooth_noise(rng, h, w, 8)
            blob = region & ((((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2) < edge)
            if blob.sum() < 20:
                continue
            if water is None:
                water = apply_condition(rng, material_texture(rng, m, h, w, dom["palette"][m]), "puddle", sky_colour)
            rgb[blob] = water[blob]
            labels[blob] = class_id(m, "puddle")
            if need and (labels == class_id(m, "puddle")).sum() >= 2 * min_px:
                break
    # obstacles standing on the ground
    for _ in range(int(rng.integers(0, 3))):
        bx = rng.uniform(0.05, 0.95) * w
        base_y = rng.uniform(horizon.mean() + 5, h)
        s = 0.4 + (base_y - horizon.mean()) / h
        oh, ow = rng.uniform(0.15, 0.4) * h * s, rng.uniform(0.05, 0.15) * w * s
        if rng.uniform() < 0.5:
            m = (np.abs(xx - bx) < ow / 2) & (yy < base_y) & (yy > base_y - oh)
        else:
            m = (((xx - bx) / (ow / 2 + 1)) ** 2 + ((yy - (base_y - oh / 2)) / (oh / 2 + 1)) ** 2) < 1
        colour = rng.uniform(0.1, 0.6, size=3).astype(np.float32)
        tex = colour + 0.06 * rng.normal(size=(h, w, 1)).astype(np.float32) + 0.08 * fbm(rng, h, w, 6)[..., None]
        rgb[m] = tex[m]
        labels[m] = OBSTACLE
    return finish(rgb, rng, dom), labels


def closeup(rng, h, w, dom, cls):
    m, c = CLASSES[cls]["material"], CLASSES[cls]["condition"]
    zoom = 2.5
    tex = material_texture(rng, m, h, w, dom["palette"][m], zoom)
    rgb = apply_condition(rng, tex, c, sky_colours(rng, dom)[1], zoom)
    return finish(rgb, rng, dom)


# ---------------------------------------------------------------- pairs and the whole split


def spec_text(sem_rel, cond_rel, n_pairs, seed) -> str:
    """The split's `travpro pairs` spec: the scenes' label maps with every class (sky and obstacle merged into
    the non-ground masks), the close-ups by folder, `n_pairs` pairs per class pair, regions of at least 1 % of
    their image."""
    classes = ", ".join(f"{v['name']} = {k}" for k, v in sorted(CLASSES.items()))
    rel = lambda rs: ", ".join(f'"{r}"' for r in rs)  # noqa: E731
    return (
        "# travpro pairs spec of this split (written by travpro_train.mini.dataset)\n"
        f"seed = {seed}\nper_class_pair = {n_pairs}\nmin_region = 0.01\n\n"
        '[[semantic]]\nname = "scenes"\nimages = "scenes"\nlabel = "labels/{dir}/{stem}.png"\n'
        f"classes = {{ {classes} }}\n"
        'nonground = ["sky", "obstacle"]\n'
        f"relations = [{rel(sem_rel)}]\n\n"
        '[[image_labels]]\nname = "closeup"\nimages = "closeup"\n'
        f"relations = [{rel(cond_rel)}]\n"
    )


def _jsonl(path, rows):
    with open(path, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")


def split_scene(split, i, size=(128, 224), seed=0, sem_rel=None):
    """Scene i of a split, as `make_split` draws it: (uint8 RGB [h, w, 3], uint8 labels [h, w]), the same
    pixels as OUT/<split>/scenes/NNNN.png and labels/NNNN.png of `generate(..., size, seed)`. sem_rel: the
    split's semantic relations (default the split's own: TRAIN_SEM or HELDOUT_SEM), whose classes the scenes
    take turns to force."""
    if sem_rel is None:
        sem_rel = {"train": TRAIN_SEM, "heldout": HELDOUT_SEM}[split]
    need = sorted({c for rel in sem_rel for c in relation_classes(rel)})
    rng = np.random.default_rng([seed, list(DOMAINS).index(split), 0, i])
    return scene(rng, *size, DOMAINS[split], force=need[i % len(need)])


def make_split(out, split, n_scenes, n_close, size, n_pairs, seed, sem_rel, cond_rel):
    dom = DOMAINS[split]
    sid = list(DOMAINS).index(split)
    h, w = size
    d = os.path.join(out, split)
    os.makedirs(os.path.join(d, "scenes"), exist_ok=True)
    os.makedirs(os.path.join(d, "labels"), exist_ok=True)
    scenes_rows = []
    for i in range(n_scenes):
        rgb, lab = split_scene(split, i, size, seed, sem_rel)
        stem = f"scenes/{i:04d}"
        Image.fromarray(rgb).save(os.path.join(d, stem + ".png"))
        Image.fromarray(lab, mode="L").save(os.path.join(d, f"labels/{i:04d}.png"))
        scenes_rows.append(
            {"image": stem + ".png", "labels": f"labels/{i:04d}.png", "classes": [int(a) for a in np.unique(lab)]}
        )
    ground_ids = [k for k, v in CLASSES.items() if v["ground"]]
    close_rows = []
    for i in range(n_close):
        cls = ground_ids[i % len(ground_ids)]  # every class equally often
        rgb = closeup(np.random.default_rng([seed, sid, 1, i]), h, w, dom, cls)
        name = CLASSES[cls]["name"]
        os.makedirs(os.path.join(d, "closeup", name), exist_ok=True)
        image = f"closeup/{name}/{i:04d}.png"
        Image.fromarray(rgb).save(os.path.join(d, image))
        close_rows.append({"image": image, "class": name, "label": cls})
    _jsonl(os.path.join(d, "scenes.jsonl"), scenes_rows)
    _jsonl(os.path.join(d, "closeups.jsonl"), close_rows)
    with open(os.path.join(d, "pairs.toml"), "w") as f:
        f.write(spec_text(sem_rel, cond_rel, n_pairs, seed))
    return {"scenes": n_scenes, "closeups": n_close, "pairs_per_class_pair": n_pairs}


def generate(out, scenes=240, closeups=120, heldout_scenes=80, heldout_closeups=48, size=(128, 224), pairs=40, seed=0):
    os.makedirs(out, exist_ok=True)
    meta = {
        "size": list(size),
        "seed": seed,
        "train": make_split(out, "train", scenes, closeups, size, pairs, seed, TRAIN_SEM, TRAIN_COND),
        "heldout": make_split(
            out, "heldout", heldout_scenes, heldout_closeups, size, pairs, seed, HELDOUT_SEM, HELDOUT_COND
        ),
    }
    with open(os.path.join(out, "classes.json"), "w") as f:
        json.dump({str(k): v for k, v in CLASSES.items()}, f, indent=1)
    with open(os.path.join(out, "relations.json"), "w") as f:
        json.dump(
            {"train": {"sem": TRAIN_SEM, "cond": TRAIN_COND}, "heldout": {"sem": HELDOUT_SEM, "cond": HELDOUT_COND}},
            f,
            indent=1,
        )
    with open(os.path.join(out, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    return meta


def write_manifest(split_dir, maps_dir, path):
    """A `travpro-train student` manifest for a split that `travpro pairs` has run on: its scenes with their
    non-ground masks (pairs.nonground.jsonl), its close-ups (`closeup`), teacher maps at
    maps_dir/<image path without extension>.teacher.npy, and its P_cond pairs (pairs.cond.jsonl)."""
    base = os.path.dirname(os.path.abspath(path))

    def rel(p):
        return os.path.relpath(os.path.join(split_dir, p), base)

    def teacher(p):
        return os.path.relpath(os.path.join(maps_dir, os.path.splitext(p)[0] + ".teacher.npy"), base)

    rows = []
    with open(os.path.join(split_dir, "pairs.nonground.jsonl")) as f:
        for r in map(json.loads, f):
            rows.append({"image": rel(r["image"]), "nonground": rel(r["mask"]), "teacher": teacher(r["image"])})
    with open(os.path.join(split_dir, "closeups.jsonl")) as f:
        for r in map(json.loads, f):
            rows.append({"image": rel(r["image"]), "closeup": True, "teacher": teacher(r["image"])})
    rows.append({"pairs": rel("pairs.cond.jsonl")})
    _jsonl(path, rows)


def main(argv=None):
    from ..images import parse_hw

    ap = argparse.ArgumentParser(prog="python -m travpro_train.mini.dataset", description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--scenes", type=int, default=240)
    ap.add_argument("--closeups", type=int, default=120)
    ap.add_argument("--heldout-scenes", type=int, default=80)
    ap.add_argument("--heldout-closeups", type=int, default=48)
    ap.add_argument("--size", default="128x224")
    ap.add_argument("--pairs", type=int, default=40, help="pairs per class pair (the spec's per_class_pair)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    meta = generate(
        a.out, a.scenes, a.closeups, a.heldout_scenes, a.heldout_closeups, parse_hw(a.size, "--size"), a.pairs, a.seed
    )
    print(json.dumps(meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
