#!/usr/bin/env bash
# CI stage: `travpro studio` in a real browser. Installs Debian's chromium + chromium-driver (apt),
# selenium and pytest in a small venv of their own cached beside the CI venv (keyed by their
# versions; not the torch venv, whose hash keys its cache), then runs tests/browser/test_studio.py
# against the release binary. Also checks that libtravpro.so links none of the server's crates (the
# `studio` feature is the binary's only; .ci/python.sh checks the wheel). Nothing here is skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
SELENIUM=4.51.0
PYTEST=9.2.0
export DEBIAN_FRONTEND=noninteractive
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  apt-get install -y -qq chromium chromium-driver >/dev/null
fi
echo "ci: studio: $(chromium --version 2>/dev/null | head -1), $(chromedriver --version | head -1) after $((SECONDS - start)) s"
source .ci/cache.sh
tools="$CI_CACHE/selenium-$SELENIUM-pytest-$PYTEST"
pip_tools "$tools" "selenium==$SELENIUM" "pytest==$PYTEST"
export TRAVPRO_BIN=${TRAVPRO_BIN:-$PWD/target/release/travpro}
[ -x "$TRAVPRO_BIN" ] || cargo build --release --locked
# the server's crates stay out of the C library: no symbol of tokio, hyper, hyper-util or axum (the wheel's
# extension, which maturin strips, is checked by .ci/python.sh through its crate paths)
checked=0
for f in target/release/libtravpro.so; do
  [ -f "$f" ] || continue
  syms=$(nm -C "$f" 2>/dev/null || true)
  # the check sees crates at all: wgpu's symbols are there
  grep -qE 'wgpu(_core)?::' <<<"$syms" || { echo "ci: $f: no symbols to check (stripped?)" >&2; exit 1; }
  if grep -qE '(tokio|hyper|hyper_util|axum)::' <<<"$syms"; then
    echo "ci: $f links the studio's HTTP crates" >&2
    exit 1
  fi
  echo "ci: $f: no tokio/hyper/hyper-util/axum symbols"
  checked=$((checked + 1))
done
if [ "$checked" -eq 0 ]; then
  echo "ci: studio: no libtravpro.so to check (build it first)" >&2
  exit 1
fi
SE_OFFLINE=true "$tools/bin/python" -m pytest -q -p no:cacheprovider tests/browser
echo "ci: studio stage took $((SECONDS - start)) s"
