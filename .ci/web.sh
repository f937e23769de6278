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
export TRAVPRO_BIN=${TRAVPRO_BIN:-$PWD/target/release/travpro}
[ -x "$TRAVPRO_BIN" ] || cargo build --release --locked
TRAVPRO_CI_CACHE="$CI_CACHE" bash web/build.sh
built=$SECONDS
SE_OFFLINE=true "$tools/bin/python" -m pytest -q -p no:cacheprovider tests/web
echo "ci: web stage took $((SECONDS - start)) s (build $((built - start)) s)"
