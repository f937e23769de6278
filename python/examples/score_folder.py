"""Score a large folder of images beyond one process: Ray Data, or concurrent.futures + shards.

Writes the same files as `travpro score INPUTS -o OUT --save SAVE` (same job list and output
names, same decoder, same writer), so the CLI, this script and any mix of them can fill one OUT.

    python score_folder.py IMAGES -o OUT --ray --actors 4 --num-gpus 1      # Ray Data
    python score_folder.py IMAGES -o OUT --workers 2                        # processes, K/N shards

Ray: `map_batches` with one `Scorer` (one travpro.Engine) per actor; `num_gpus` per actor is a
parameter. Ray schedules only the GPUs it counts (CUDA), so on other GPUs (or lavapipe) run with
num_gpus=0 and pick the adapter with WGPU_ADAPTER_NAME; each actor opens its own device.
concurrent.futures: worker K of N scores travpro.jobs(..., shard=(K, N)), the split of
`travpro score --shard K/N`.
"""

import argparse
import concurrent.futures as cf
import os
import sys

import numpy as np

import travpro


class Scorer:
    """One Engine, loaded once; called on batches {"input": [...], "stem": [...]}."""

    def __init__(self, model=None, site=None, precision="f32", save="preference,nonground,png"):
        self.engine = travpro.Engine(model=model, site=site, precision=precision)
        self.save = save
        self.features = "features" in save.split(",")

    def __call__(self, batch):
        inputs, stems = list(batch["input"]), list(batch["stem"])
        images, ok, errors = [], [], []
        for p in inputs:
            try:
                images.append(travpro.read_image(p))
                errors.append("")
            except travpro.TravproError as e:  # a bad file is reported, the rest are scored
                images.append(None)
                errors.append(str(e))
        good = [i for i, im in enumerate(images) if im is not None]
        maps = self.engine.infer_batch([images[i] for i in good]) if good else []
        for i, (pi, d) in zip(good, maps):
            try:
                phi = self.engine.features(images[i]) if self.features else None
                travpro.write_outputs(stems[i], images[i], pi, d, features=phi, save=self.save)
            except travpro.TravproError as e:  # e.g. a full disk: this image fails, not the run
                errors[i] = f"writing outputs: {e}"
        ok = [e == "" for e in errors]
        return {"input": np.array(inputs, dtype=object), "ok": np.array(ok), "error": np.array(errors, dtype=object)}


def _job_batch(jobs):
    return {"input": [str(i) for i, _ in jobs], "stem": [str(s) for _, s in jobs]}


def score_ray(inputs, output, *, actors=2, num_gpus=0.0, batch_size=4, **engine):
    """Ray Data: one Scorer (Engine) per actor; returns the rows {input, ok, error}."""
    import ray.data

    rows = [{"input": str(i), "stem": str(s)} for i, s in travpro.jobs(inputs, output)]
    ds = ray.data.from_items(rows)
    out = ds.map_batches(
        Scorer,
        fn_constructor_kwargs=engine,
        batch_size=batch_size,
        batch_format="numpy",
        concurrency=actors,
        num_gpus=num_gpus,
    )
    return out.take_all()


def _score_shard(inputs, output, shard, batch_size, engine):
    scorer = Scorer(**engine)
    jobs = travpro.jobs(inputs, output, shard=shard)
    rows = []
    for k in range(0, len(jobs), batch_size):
        r = scorer(_job_batch(jobs[k : k + batch_size]))
        rows += [dict(input=i, ok=bool(o), error=e) for i, o, e in zip(r["input"], r["ok"], r["error"])]
    return rows


def score_futures(inputs, output, *, workers=2, batch_size=4, **engine):
    """Processes, worker K scoring shard K/N (`travpro score --shard K/N`'s split)."""
    inputs = [str(p) for p in inputs]
    with cf.ProcessPoolExecutor(workers) as ex:
        parts = [ex.submit(_score_shard, inputs, str(output), (k, workers), batch_size, engine) for k in range(workers)]
        return [row for f in parts for row in f.result()]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--model")
    ap.add_argument("--site")
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--save", default="preference,nonground,png")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--ray", action="store_true", help="Ray Data instead of local processes")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--num-gpus", type=float, default=0.0, help="GPUs per Ray actor (CUDA-counted)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args(argv)
    engine = dict(model=a.model, site=a.site, precision=a.precision, save=a.save)
    if a.ray:
        rows = score_ray(a.inputs, a.output, actors=a.actors, num_gpus=a.num_gpus, batch_size=a.batch, **engine)
    else:
        rows = score_futures(a.inputs, a.output, workers=a.workers, batch_size=a.batch, **engine)
    bad = [r for r in rows if not r["ok"]]
    for r in bad:
        print(f"travpro: skipped {r['input']}: {r['error']}", file=sys.stderr)
    print(f"scored {len(rows) - len(bad)} of {len(rows)} images into {a.output}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
