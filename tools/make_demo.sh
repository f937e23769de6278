#!/usr/bin/env bash
# Makes weights/demo.safetensors, the model embedded in the binary: the student of the pipeline in
# miniature (examples/mini/run.sh at its defaults, SEED=0: a tiny DINOv3, hidden 96, 3 layers, LoRA + heads
# trained on the procedural mini dataset at 128 × 224, grid 8 × 14), packed by `travpro convert` (f32). It
# is not the paper's model.
#
#   bash tools/make_demo.sh [OUT]     OUT: the mini run's directory (default target/demo-mini); ~9 min of
#                                     CPU on 2 cores, creating the pinned venv first if needed
#
# The file committed was made this way at a244e3a (2026-12-15, re-run then: the same content, and since
# `travpro convert` writes sorted safetensors headers, the same bytes), when the mini generator still sampled
# its own pairs. Since the mini dataset goes through `travpro pairs` (and, 2026-12-21, the training relations
# gained gravel_dry > grass_dry) this script makes another student: its content hash differs from the one
# below, and on the same held-out pairs it ranks 0.771 where the committed file ranks 0.879
# (benches/results/2026-12-21-mini-run-builder-pairs.md), so the committed file is kept on purpose; `git
# checkout weights/demo.safetensors` restores it after a run. The SHA-256 below is the committed file's
# content (the travpro config and every tensor's name and bytes, in name order). PyTorch's CPU kernels may
# round differently on another CPU type, so even at a244e3a the hash held on one host type only: the script
# says when it differs, writes the file anyway, and OUT/report.md shows how good the student is.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-target/demo-mini}
WANT_SHA256=d60a7704cc80c18c9a24a180a96cafd8d746196ddf99005106638d68ac2f8934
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
