#!/usr/bin/env bash
# CI: lint every tracked Python file with ruff (syntax errors and pyflakes: undefined names,
# unused imports, redefinitions), and refuse TRAVPRO_UPDATE_HEADER, which turns the C header
# test (capi/tests/capi.rs) into a rewrite that cannot fail.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${TRAVPRO_UPDATE_HEADER+x}" ]; then
  echo "ci: TRAVPRO_UPDATE_HEADER is set: the header test would rewrite include/travpro.h instead of checking it; unset it" >&2
  exit 1
fi
# shellcheck source=/dev/null
source .ci/venv.sh
mapfile -t py < <(git ls-files '*.py')
if [ "${#py[@]}" -eq 0 ]; then
  echo "ci: lint: no Python files tracked"
  exit 0
fi
"$VENV/bin/ruff" check --no-cache --select E9,F --output-format concise "${py[@]}"
echo "ci: lint: ${#py[@]} Python files clean (ruff E9, F)"
