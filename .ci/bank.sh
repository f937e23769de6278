#!/usr/bin/env bash
# CI stage for the teacher-building fixtures' generator (tools/make_bank_fixtures.py): ruff only.
# Regenerating the fixtures takes ~4 minutes on 2 cores (the PyTorch reference loop), so CI checks
# the committed fixtures through tests/bank.rs and tests/fit_teacher.rs instead.
set -euo pipefail
cd "$(dirname "$0")/.."
source .ci/venv.sh
"$VENV/bin/ruff" check tools/make_bank_fixtures.py
"$VENV/bin/ruff" format --check tools/make_bank_fixtures.py
