#!/usr/bin/env bash
# CI stage: travpro in a real browser. Builds web/dist (web/build.sh: wasm32 + wasm-bindgen at
# Cargo.lock's version, cached), then runs tests/web against it in Debian's headless Chromium on
# WebGPU (Dawn over SwiftShader; flags in the test) through chromedriver + selenium, with the
# native release binary as the reference. Nothing is skipped: no WebGPU or adapter fails.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
source .ci/cache.sh
export DEBIAN_FRONTEND=noninteractive
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  apt-get install -y -qq chromium chromium-driver >/dev/null
fi
echo "ci: web: $(chromium --version 2>/dev/null | head -1), $(chromedriver --version | head -1)"
tools="$CI_CACHE/web-selenium-4.51.0-pytest-9.2.0-numpy-2.4.6-pillow-13.0.0"
pip_tools "$tools" selenium==4.51.0 pytest==9.2.0 numpy==2.4.6 pillow==13.0.0
# the core's wasm32 tree: no C code (a -sys crate other than the JS bindings, cc), no blocking
# executor, no getrandom/tempfile; the tree itself is there (wgpu in it)
tree=$(cargo tree -q --locked -p travpro-core --target wasm32-unknown-unknown -e normal,build --prefix none --format '{p}' | awk '{print $1}' | sort -u)
grep -qx wgpu <<<"$tree" || { echo "ci: web: cargo tree of travpro-core for wasm32 has no wgpu" >&2; exit 1; }
bad=$(grep -E -- '-sys$|^cc$|^getrandom$|^tempfile$|^pollster$' <<<"$tree" | grep -vxE 'js-sys|web-sys' || true)
[ -z "$bad" ] || { echo "ci: web: travpro-core for wasm32 pulls in: $bad" >&2; exit 1; }
echo "ci: web: travpro-core for wasm32: $(wc -l <<<"$tree") crates, no C code, no getrandom, no pollster"
export TRAVPRO_BIN=${TRAVPRO_BIN:-$PWD/target/release/travpro}
[ -x "$TRAVPRO_BIN" ] || cargo build --release --locked
TRAVPRO_CI_CACHE="$CI_CACHE" bash web/build.sh
built=$SECONDS
SE_OFFLINE=true "$tools/bin/python" -m pytest -q -p no:cacheprovider tests/web
echo "ci: web stage took $((SECONDS - start)) s (build $((built - start)) s)"
