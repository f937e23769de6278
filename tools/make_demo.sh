#!/usr/bin/env bash
# Packs the demo model's parts (written by `python tools/make_fixtures.py` under
# target/demo-parts/) into weights/demo.safetensors, the model embedded in the binary.
set -euo pipefail
cd "$(dirname "$0")/.."
parts=target/demo-parts
if [ ! -f "$parts/heads.safetensors" ] || [ ! -d "$parts/backbone" ]; then
  echo "make_demo: $parts/ is missing; run: python tools/make_fixtures.py" >&2
  exit 1
fi
cargo build --release --locked -q
./target/release/travpro convert --backbone "$parts/backbone" --heads "$parts/heads.safetensors" \
  --dtype f16 -o weights/demo.safetensors
echo "make_demo: wrote weights/demo.safetensors (rebuild travpro to embed it)"
