#!/usr/bin/env bash
# CI stage: JetPack-compatible aarch64 builds. cargo-zigbuild (zig from PyPI's `ziglang`) links
# `travpro` and `libtravpro.so` for aarch64-unknown-linux-gnu against glibc 2.35 (JetPack 6 = L4T
# r36 = Ubuntu 22.04); `readelf -V` then checks that neither needs a symbol version above
# GLIBC_2.35. A toolchain that cannot be installed fails the stage (no skip).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
GLIBC=2.35
TARGET=aarch64-unknown-linux-gnu
ZIGLANG=0.17.0
ZIGBUILD=0.24.0

rustup target add "$TARGET" >/dev/null
# zig and cargo-zigbuild in a small venv cached beside the CI venv, keyed by their versions
source .ci/cache.sh
tools="$CI_CACHE/zigbuild-$ZIGLANG-$ZIGBUILD"
pip_tools "$tools" "ziglang==$ZIGLANG" "cargo-zigbuild==$ZIGBUILD"
export PATH="$tools/bin:$PATH"
# no debuginfo for the cross build (release keeps line tables for backtraces here): faster to
# build and link, and what ships to the robot
# --no-default-features: without `travpro studio` (its HTTP server); add `--features studio` to want it
CARGO_PROFILE_RELEASE_DEBUG=0 cargo zigbuild --release --locked --no-default-features --target "$TARGET.$GLIBC"
echo "ci: aarch64 build (glibc $GLIBC) took $((SECONDS - start)) s"

# the highest GLIBC_ version each file needs must not exceed $GLIBC
status=0
for f in "target/$TARGET/release/travpro" "target/$TARGET/release/libtravpro.so"; do
  machine=$(readelf -h "$f" | sed -n 's/^ *Machine: *//p')
  if [ "$machine" != "AArch64" ]; then
    echo "ci: $f is for $machine, not AArch64" >&2
    status=1
    continue
  fi
  versions=$(readelf -V --wide "$f" | grep -o 'GLIBC_[0-9][0-9.]*' | sed 's/^GLIBC_//' | sort -uV)
  highest=$(tail -n 1 <<<"$versions")
  if [ -z "$highest" ]; then
    echo "ci: $f references no GLIBC_ symbol version (not a glibc binary?)" >&2
    status=1
  elif [ "$(printf '%s\n%s\n' "$highest" "$GLIBC" | sort -V | tail -n 1)" != "$GLIBC" ]; then
    echo "ci: $f needs GLIBC_$highest > $GLIBC:" >&2
    readelf -V --wide "$f" | grep "GLIBC_$highest" >&2
    status=1
  else
    echo "ci: $f: AArch64, highest symbol version GLIBC_$highest (≤ $GLIBC)"
  fi
done
echo "ci: jetpack stage took $((SECONDS - start)) s"
exit $status
