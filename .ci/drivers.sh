#!/usr/bin/env bash
# CI stage: travpro on two driver stacks besides lavapipe, both CPU drivers from Debian's packages:
# - SwiftShader (Google's CPU Vulkan, Subzero JIT; its ICD extracted from chromium-common, cached):
#   no SHADER_F16, 10 storage buffers per stage, 256 invocations and 32 KiB of workgroup memory;
# - wgpu's GL backend (naga → GLSL) on Mesa llvmpipe (EGL, OpenGL 4.5): no f16, no subgroups.
# On each, `travpro info` must name the adapter meant (else the stage fails: a missing driver is a
# failure, never a skip), `travpro selftest --quick` must pass and name the backend, and a few
# decisive tests run (TESTS below; chosen for what a driver can get wrong, in minutes on SwiftShader).
# Their output goes to stdout; `.ci/run` counts these lines apart from the main suite's.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
export DEBIAN_FRONTEND=noninteractive
T=target/release/travpro
# libegl1 (glvnd) + libegl-mesa0 + libgl1-mesa-dri: EGL and llvmpipe for the GL backend
apt-get install -y -qq libvulkan1 libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
# SwiftShader: only its ICD out of chromium-common (installing the package pulls in Chromium's
# dependencies), cached and keyed by the package version
ver=$(apt-cache policy chromium-common | sed -n 's/^ *Candidate: *//p')
[ -n "$ver" ] && [ "$ver" != "(none)" ] || { echo "ci: drivers: apt has no chromium-common (SwiftShader)" >&2; exit 1; }
source .ci/cache.sh
ss="$CI_CACHE/swiftshader-$ver"
extract_swiftshader() ( # a subshell: its cd stays inside
  cd "$CACHED" && apt-get download -qq "chromium-common=$ver" 2>/dev/null &&
    dpkg -x chromium-common_*.deb root && rm -f chromium-common_*.deb
)
cached "$ss" "SwiftShader (from chromium-common $ver)" extract_swiftshader
icd="$ss/root/usr/lib/chromium/vk_swiftshader_icd.json"
[ -f "$icd" ] || { echo "ci: drivers: no SwiftShader ICD at $icd" >&2; exit 1; }

# Tests, each for a reason:
# - parity (tests/parity.rs): the three PyTorch fixtures end to end at f32 (head dims 48/64/24,
#   registers, LoRA, gated MLP, patch 8), packed files, batching, site adapters: every kernel of
#   the student, against the references, on this driver's compiler;
# - limits (tests/limits.rs): every kernel within this adapter's limits (storage buffers per
#   stage, invocations, workgroup memory) and attention's key tile sized to its budget;
# - frame (tests/frame.rs): the GPU decode/resize (u32 pixel unpacking, odd sizes, strides);
# - ops::teacher_readout_odd_sizes / ops::pool_ / ops::heads_: the teacher GEMM tile and the small
#   ops the student's parity does not reach at odd sizes.
# Not here: gemm.rs, attention.rs, ops.rs in full (tens of minutes on SwiftShader; their kernels are
# the same code the parity fixtures compile), f16.rs (neither driver has SHADER_F16).
TESTS=(--test parity --test limits --test frame)
OPS=(teacher_readout_odd_sizes pool_ heads_)

status=0
# DRIVER LABEL ADAPTER_PATTERN BACKEND, then the environment to run under
run_driver() {
  local label=$1 pattern=$2 backend=$3
  shift 3
  local t0=$SECONDS info
  echo "ci: drivers: $label"
  info=$(env "$@" "$T" info 2>/dev/null) || true
  if ! grep -qE "^adapter [0-9]+: $pattern.*<- used" <<<"$info" ||
    ! grep -A1 -E "<- used" <<<"$info" | grep -q "backend: $backend,"; then
    echo "ci: drivers: $label: travpro info does not show the $pattern adapter ($backend) in use:" >&2
    echo "${info:-(no adapter)}" >&2
    status=1
    return
  fi
  grep -A1 -E "<- used" <<<"$info"
  local out
  out=$(env "$@" "$T" selftest --quick 2>&1) || status=1
  echo "$out"
  if ! grep -qE "^travpro selftest on $pattern.*\($backend, " <<<"$out" || ! grep -q '^selftest PASSED' <<<"$out"; then
    echo "ci: drivers: $label: selftest --quick did not pass on $pattern ($backend)" >&2
    status=1
  fi
  echo "ci: drivers: $label: selftest took $((SECONDS - t0)) s"
  env "$@" cargo test --release --locked --no-fail-fast "${TESTS[@]}" 2>&1 || status=1
  for o in "${OPS[@]}"; do
    env "$@" cargo test --release --locked --test ops "$o" 2>&1 || status=1
  done
  echo "ci: drivers: $label took $((SECONDS - t0)) s"
}

run_driver swiftshader "SwiftShader" Vulkan WGPU_BACKEND=vulkan VK_ICD_FILENAMES="$icd"
run_driver gl "llvmpipe" GL WGPU_BACKEND=gl
echo "ci: drivers stage took $((SECONDS - start)) s"
exit $status
