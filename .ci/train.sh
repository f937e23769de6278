#!/usr/bin/env bash
# CI stage for the Python training package train/: ruff (lint and format), then its pytest suite (tokens, each loss term, the
# manifest's bad inputs, a 20-step smoke training, --resume, export parity with the travpro binary, which
# the Rust stage has built at target/release/travpro; TRAVPRO_BIN overrides the path).
set -euo pipefail
cd "$(dirname "$0")/.."
source .ci/venv.sh
"$VENV/bin/ruff" check train
"$VENV/bin/ruff" format --check train
PYTHONPATH="$PWD/train${PYTHONPATH:+:$PYTHONPATH}" "$VENV/bin/python" -m pytest -q -p no:cacheprovider train/tests
