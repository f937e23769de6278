#!/usr/bin/env bash
# Builds travpro for the browser into web/dist/: travpro-web for wasm32-unknown-unknown (wgpu's
# WebGPU backend), wasm-bindgen's ES module (--target web) beside the JS API (web/js/travpro.js),
# the TypeScript declarations, package.json (`npm pack web/dist`), the demo page and its samples.
# Needs only cargo: the wasm32 target is added with rustup and the wasm-bindgen CLI is installed
# from crates.io at the version Cargo.lock pins (cached under $TRAVPRO_CI_CACHE or ~/.cache).
# No Node, no npm.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
out=${1:-web/dist}
version=$(awk '/^name = "wasm-bindgen"$/ { getline; gsub(/[^0-9.]/, ""); print; exit }' Cargo.lock)
[ -n "$version" ] || { echo "web/build.sh: no wasm-bindgen in Cargo.lock" >&2; exit 1; }
rustup target list --installed | grep -qx wasm32-unknown-unknown || rustup target add wasm32-unknown-unknown
cache=${TRAVPRO_CI_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/travpro}
tool="$cache/wasm-bindgen-$version"
if [ ! -x "$tool/bin/wasm-bindgen" ]; then
  echo "web/build.sh: installing wasm-bindgen-cli $version into $tool" >&2
  mkdir -p "$cache"
  # not --locked: its lock file names a webpki-roots this registry mirror does not have
  cargo install -q wasm-bindgen-cli --version "$version" --root "$tool"
fi
cargo build -q --locked --release -p travpro-web --target wasm32-unknown-unknown
rm -rf "$out"
mkdir -p "$out/samples"
"$tool/bin/wasm-bindgen" --target web --out-dir "$out" --out-name travpro_wasm \
  target/wasm32-unknown-unknown/release/travpro_web.wasm
# the module the API loads is travpro_bg.wasm, beside travpro.js
mv "$out/travpro_wasm_bg.wasm" "$out/travpro_bg.wasm"
rm -f "$out/travpro_wasm_bg.wasm.d.ts"
cp web/js/travpro.js web/js/travpro.d.ts web/js/index.html web/js/page.js web/js/package.json "$out/"
for s in mini-heldout-0035 mini-heldout-0004 mini-heldout-0016 grass gravel; do
  cp "examples/images/$s.png" "$out/samples/"
done
echo "web/build.sh: wrote $out ($(du -sh "$out" | cut -f1); travpro_bg.wasm $(stat -c %s "$out/travpro_bg.wasm") bytes)"
