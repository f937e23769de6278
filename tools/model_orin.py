#!/usr/bin/env python3
"""Modeled Jetson AGX Orin latency for the student, from `travpro bench --json` figures.

Every launch's counted FLOPs and bytes (hardware-independent, from any adapter's bench JSON, e.g.
lavapipe) are put on Orin's roofline: t = max(FLOPs / (eff · peak), bytes / (effm · bandwidth)) +
launches · overhead. Efficiencies are the fraction of peak each family reaches: measured on a
real GPU when `--measured RUN.json --measured-peak TFLOPS --measured-bw GBps` is given (the same
fraction is assumed on Orin), otherwise the assumptions printed with the table.

    python3 tools/model_orin.py bench-out/travpro-f32.json [--measured bench-out/travpro-f32.json \
        --measured-peak 67 --measured-bw 3350]

Orin figures (AGX Orin 64 GB datasheet): 2048 CUDA cores at 1.3 GHz = 5.3 TFLOP/s FP32, FP16 on
tensor cores 42.5 TFLOP/s dense (170 sparse INT8 TOPS / 4), LPDDR5 204.8 GB/s.
"""
import argparse
import json

ORIN = {"fp32": 5.3e12, "fp16_tensor": 42.5e12, "bw": 204.8e9, "launch_s": 5e-6}
# the targets for the GEMMs (50 % of FP32, 30 % of the tensor peak); attention runs on
# the CUDA cores in f32 in every path (no cooperative-matrix attention yet)
ASSUMED = {"gemm": 0.5, "gemm_tensor": 0.3, "attention": 0.3, "mem": 0.7}
GEMM = {"qkv gemm", "out-proj", "mlp", "patch embed", "heads"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bench")
    ap.add_argument("--measured")
    ap.add_argument("--measured-peak", type=float, help="TFLOP/s of the measured GPU's path")
    ap.add_argument("--measured-bw", type=float, help="GB/s of the measured GPU")
    a = ap.parse_args()
    rep = json.load(open(a.bench))
    eff = {}
    if a.measured:
        m = json.load(open(a.measured))
        for b in m["runs"]:
            for f in b["families"]:
                ms = f["gpu_ms"] / 1e3
                c = f["gflop"] * 1e9 / ms / (a.measured_peak * 1e12) if ms else 0
                w = f["gbytes"] * 1e9 / ms / (a.measured_bw * 1e9) if ms else 0
                eff[(b["batch"], f["family"])] = (min(c, 1.0), min(w, 1.0))
    print(f"modeled AGX Orin latency (counted work from {rep['model']} on {rep['adapter']}; "
          f"{'efficiencies measured' if eff else 'assumed efficiencies ' + str(ASSUMED)})\n")
    print("| batch | path | GEMM ms | attention ms | other ms | launches | total ms | images/s |")
    print("|---|---|---|---|---|---|---|---|")
    for b in rep["runs"]:
        for path, peak, tensor, wscale in (("f32 portable", ORIN["fp32"], False, 1.0),
                                           ("f16 weights, portable", ORIN["fp32"], False, 0.5),
                                           ("f16 coop-matrix", ORIN["fp16_tensor"], True, 0.5)):
            tot = {"gemm": 0.0, "attention": 0.0, "other": 0.0}
            launches = 0
            for f in b["families"]:
                fam = f["family"]
                flops, byts = f["gflop"] * 1e9, f["gbytes"] * 1e9
                kind = "gemm" if fam in GEMM else "attention" if fam == "attention" else "other"
                if kind == "gemm":
                    # weights are the n·k part of the traffic; only they shrink with f16
                    byts *= (1 + wscale) / 2
                    ec = ASSUMED["gemm_tensor" if tensor else "gemm"]
                    p = peak
                elif kind == "attention":
                    ec, p = ASSUMED["attention"], ORIN["fp32"]
                else:
                    ec, p = 1.0, ORIN["fp32"]
                em = ASSUMED["mem"]
                if (b["batch"], fam) in eff and not (tensor and kind == "gemm"):
                    ec, em = max(eff[(b["batch"], fam)][0], 1e-3), max(eff[(b["batch"], fam)][1], 0.05)
                t = max(flops / (ec * p), byts / (em * ORIN["bw"])) + f["launches"] * ORIN["launch_s"]
                tot[kind] += t
                launches += f["launches"]
            total = sum(tot.values())
            print(f"| {b['batch']} | {path} | {1e3 * tot['gemm']:.1f} | {1e3 * tot['attention']:.1f} | "
                  f"{1e3 * tot['other']:.1f} | {launches} | {1e3 * total:.1f} | {b['batch'] / total:.1f} |")


if __name__ == "__main__":
    main()
