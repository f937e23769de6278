#!/usr/bin/env bash
# CI stage: the Python bindings (python/, module `travpro`). Builds the abi3 wheel with maturin,
# installs it into a throwaway directory (the shared venv is not modified; numpy and pytest come
# from it) and runs python/tests against the CLI's outputs (TRAVPRO_BIN, built here if missing).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
# shellcheck source=venv.sh
source .ci/venv.sh
# shellcheck source=wheel.sh
source .ci/wheel.sh python/
# Ray Data for python/tests/test_scale.py, cached beside the CI venv (numpy pinned to the venv's,
# so the copy pulled in by pandas is the same one); its test fails, not skips, without it
source .ci/cache.sh
ray="$CI_CACHE/ray-2.60.0"
install_ray() {
  "$VENV/bin/pip" install --quiet --disable-pip-version-check --target "$CACHED" "ray[data]==2.60.0" numpy==2.4.6
}
cached "$ray" "ray[data] 2.60.0" install_ray
# the studio's HTTP server stays out of the wheel (the `studio` feature is the binary's only): the
# extension (stripped by maturin, so no symbol table) holds no source path of tokio, hyper, hyper-util or axum,
# which every linked crate leaves in its panic locations; wgpu-core's must be there
ext=$(find "$WHEEL_SITE" -name '*.so' | head -1)
[ -n "$ext" ] || { echo "ci: no extension module in the wheel" >&2; exit 1; }
grep -aqE '/wgpu-core-[0-9]' "$ext" || { echo "ci: $ext: no crate paths to check" >&2; exit 1; }
if grep -aqE '/(tokio|hyper|hyper-util|axum)-[0-9]' "$ext"; then
  echo "ci: $ext links the studio's HTTP crates" >&2
  exit 1
fi
echo "ci: $(basename "$ext"): no tokio/hyper/hyper-util/axum code"
echo "ci: python stage ready after $((SECONDS - start)) s"
TRAVPRO_REQUIRE_RAY=1 PYTHONPATH="$WHEEL_SITE:$ray" "$VENV/bin/python" -m pytest -q -p no:cacheprovider python/tests
echo "ci: python bindings stage took $((SECONDS - start)) s"
