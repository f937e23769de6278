#!/usr/bin/env bash
# CI stage: travpro's --mcap-out read back by the reference Python reader (mcap-ros2-support); needs the
# release binary the Rust stage built (TRAVPRO_BIN overrides its path). tools/tests also holds the JPEG
# corpus to PIL's decodes and examples/images' procedural scenes to tools/make_scenes.py.
set -euo pipefail
cd "$(dirname "$0")/.."
source .ci/venv.sh
"$VENV/bin/python" -m pytest -q -p no:cacheprovider tools/tests
