#!/usr/bin/env bash
# Source this (after venv.sh): lints the Python folder $1 with ruff, makes sure the CLI the tests
# compare with is built (TRAVPRO_BIN), builds the travpro abi3 wheel with maturin and installs it
# into a throwaway folder, removed on exit: sets $tmp and WHEEL_SITE ($tmp/site). The same profile
# and (through hack/) the same dependency features as `cargo build`: only pyo3, numpy and the
# extension itself compile here. Used by .ci/python.sh and .ci/ros.sh.
"$VENV/bin/ruff" check "$1"
"$VENV/bin/ruff" format --check "$1"
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
export TRAVPRO_BIN=${TRAVPRO_BIN:-$PWD/target/release/travpro}
[ -x "$TRAVPRO_BIN" ] || cargo build --release --locked
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$VENV/bin/maturin" build --release --locked --quiet -m python/Cargo.toml -i "$VENV/bin/python" --out "$tmp/wheel"
echo "ci: travpro wheel built: $(basename "$tmp"/wheel/*.whl)"
"$VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps --no-index --target "$tmp/site" "$tmp"/wheel/*.whl
WHEEL_SITE="$tmp/site"
