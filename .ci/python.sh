#!/usr/bin/env bash
# CI stage: the Python bindings (python/, module `travpro`). Builds the abi3 wheel with maturin,
# installs it into a throwaway directory (the shared venv is not modified; numpy and pytest come
# from it) and runs python/tests against the CLI's outputs (TRAVPRO_BIN, built here if missing).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
# shellcheck source=venv.sh
source .ci/venv.sh
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
export TRAVPRO_BIN=${TRAVPRO_BIN:-$PWD/target/release/travpro}
[ -x "$TRAVPRO_BIN" ] || cargo build --release --locked
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$VENV/bin/maturin" build --release --locked --quiet -m python/Cargo.toml -i "$VENV/bin/python" --out "$tmp/wheel"
echo "ci: python wheel built after $((SECONDS - start)) s: $(basename "$tmp"/wheel/*.whl)"
"$VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps --no-index --target "$tmp/site" "$tmp"/wheel/*.whl
PYTHONPATH="$tmp/site" "$VENV/bin/python" -m pytest -q -p no:cacheprovider python/tests
echo "ci: python bindings stage took $((SECONDS - start)) s"
