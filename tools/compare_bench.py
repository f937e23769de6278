#!/usr/bin/env python3
"""Side-by-side table of `travpro bench --json` runs and tools/bench_torch.py results (the last
step of benches/gpu.sh). Usage: python3 tools/compare_bench.py DIR  (travpro-*.json, torch.json)

Peaks for the %-of-peak column: PEAK_FP32_TFLOPS (non-tensor) and PEAK_FP16_TENSOR_TFLOPS
(dense), defaults for an H100 SXM: 67 and 989.
"""
import glob
import json
import os
import sys

GEMM = ("qkv gemm", "out-proj", "mlp")


def main(d):
    peak32 = float(os.environ.get("PEAK_FP32_TFLOPS", 67)) * 1e3
    peak16 = float(os.environ.get("PEAK_FP16_TENSOR_TFLOPS", 989)) * 1e3
    torch = {}
    tp = os.path.join(d, "torch.json")
    if os.path.exists(tp):
        for r in json.load(open(tp)):
            torch[(r["dtype"], r["batch"])] = r
    runs = []
    for f in sorted(glob.glob(os.path.join(d, "travpro-*.json"))):
        try:
            rep = json.load(open(f))
        except (json.JSONDecodeError, OSError):
            continue
        runs.append((os.path.basename(f)[8:-5], rep))
    if runs and runs[0][1]["model"] != "vitb16-512":
        torch = {}  # bench_torch.py runs vitb16-512 only
    if runs:
        print(f"adapter: {runs[0][1]['adapter']}  model: {runs[0][1]['model']}\n")
    print("| travpro | batch | p50 ms | p90 ms | img/s (2 in flight) | GPU ms | GFLOP/s | torch same dtype p50 ms | torch img/s | latency ratio torch/travpro | throughput ratio travpro/torch |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, rep in runs:
        dt = "fp32" if rep["precision"] == "f32" else "fp16"
        for b in rep["runs"]:
            t = torch.get((dt, b["batch"]))
            tl = f"{t['p50_ms']:.2f}" if t else "-"
            ti = f"{t['images_per_s']:.1f}" if t else "-"
            lr = f"{t['p50_ms'] / b['p50_ms']:.2f}" if t else "-"
            thr = f"{b['pipelined_images_per_s'] / t['images_per_s']:.2f}" if t else "-"
            print(f"| {name} ({rep['precision']}) | {b['batch']} | {b['p50_ms']:.2f} | {b['p90_ms']:.2f} | "
                  f"{b['pipelined_images_per_s']:.1f} | {b.get('gpu_ms') or 0:.2f} | {b.get('gflops') or 0:.0f} | "
                  f"{tl} | {ti} | {lr} | {thr} |")
    for name, rep in runs:
        for b in rep["runs"]:
            peak = peak16 if name == "coop" else peak32
            print(f"\n{name} batch {b['batch']}: per kernel family (% of peak: "
                  f"{'fp16 tensor' if name == 'coop' else 'fp32 non-tensor'} {peak / 1e3:.0f} TFLOP/s)")
            print("| family | launches | GPU ms | share | GFLOP/s | % peak | GB/s |")
            print("|---|---|---|---|---|---|---|")
            for f in b["families"]:
                pct = 100 * f["gflops"] / peak
                print(f"| {f['family']} | {f['launches']} | {f['gpu_ms']:.3f} | {100 * f['share']:.1f}% | "
                      f"{f['gflops']:.0f} | {pct:.1f}% | {f['gbps']:.0f} |")
    if runs and runs[0][1].get("startup"):
        s = runs[0][1]["startup"]
        print(f"\nstartup: device {s['device_s']:.3f} s, model cold {s['model_cold_s']:.3f} s "
              f"(pipelines {s['pipelines_cold_s']:.3f} s), cached {s.get('model_cached_s')} s "
              f"(pipelines {s.get('pipelines_cached_s')} s, cache {s['cache_bytes']} bytes)")
    for k, t in sorted(torch.items()):
        print(f"torch {k[0]} batch {k[1]}: p50 {t['p50_ms']:.2f} ms, model alone {t['model_p50_ms']:.2f} ms, "
              f"peak memory {t['peak_mem_bytes'] / 2**20:.0f} MiB")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "bench-out")
