#!/usr/bin/env bash
# Makes weights/demo.safetensors, the model embedded in the binary: the student of the pipeline in
# miniature (examples/mini/run.sh at its defaults, SEED=0: a tiny DINOv3, hidden 96, 3 layers, LoRA + heads
# trained on the procedural mini dataset at 128 × 224, grid 8 × 14), packed by `travpro convert` (f32). It
# is not the paper's model.
#
#   bash tools/make_demo.sh [OUT]     OUT: the mini run's directory (default target/demo-mini); ~9 min of
#                                     CPU on 2 cores, creating the pinned venv first if needed
#
# The file committed was made this way on 2026-12-22 (the mini dataset's training skies varying, the pairs of
# `travpro pairs`; seed 0's student: 0.914 on the held-out pairs, π AUROC 0.983,
# benches/results/2026-12-22-mini-run-sky-variety.md); this script's run and that file's seed-0 run gave
# the same content, and since `travpro convert` writes sorted safetensors headers, the same bytes.
# The SHA-256 below is that content (the travpro config and every tensor's name and bytes, in name order).
# PyTorch's CPU kernels may round differently on another CPU type, so the hash holds on one host type only:
# the script says when it differs, writes the file anyway, and OUT/report.md shows how good the student is.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-target/demo-mini}
WANT_SHA256=69d47bcdd1ed1030dbde0daf5c5ac479ee77d7c8f67dba1a6aab271eed22256e
source .ci/venv.sh
content_sha256() {
  "$VENV/bin/python" - "$1" <<'PY'
import hashlib, sys
from safetensors import safe_open
h = hashlib.sha256()
with safe_open(sys.argv[1], "np") as f:
    h.update(f.metadata()["travpro"].encode())
    for k in sorted(f.keys()):
        t = f.get_tensor(k)
        h.update(f"{k} {t.dtype} {list(t.shape)}".encode() + t.tobytes())
print(h.hexdigest())
PY
}
# the run.sh defaults, whatever the caller's environment holds
env -u STEPS -u K -u HIDDEN -u LAYERS -u HEADS -u LR_LORA -u LR_HEADS -u SCENES -u CLOSEUPS -u AUGMENT \
  -u AUG_STRENGTH -u AUG_HUE -u WD -u WR SEED=0 bash examples/mini/run.sh "$OUT"
cp "$OUT/run.safetensors" weights/demo.safetensors
got=$(content_sha256 weights/demo.safetensors)
bytes=$(stat -c %s weights/demo.safetensors)
if [ "$got" = "$WANT_SHA256" ]; then
  echo "make_demo: wrote weights/demo.safetensors ($bytes bytes): its content equals the committed one's"
else
  echo "make_demo: wrote weights/demo.safetensors ($bytes bytes, content sha256 $got): it differs from the" \
    "committed one's ($WANT_SHA256); see $OUT/report.md for its accuracy" >&2
fi
echo "make_demo: rebuild travpro to embed it (cargo build --release)"
