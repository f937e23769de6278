#!/usr/bin/env bash
# CI: `cargo build`, `cargo test` (adds dev-dependencies) and maturin (python/) must resolve every shared
# crate with the same features, or each recompiles that crate and everything above it (minutes of CI);
# hack/Cargo.toml pins the union. Fails, naming the crates, when a dependency change splits them again.
set -euo pipefail
cd "$(dirname "$0")/.."
tree() { cargo tree --locked "$@" -f '{p}|{f}' --prefix none | sed 's/ (\*)$//' | grep -v '^$' | sort -u; }
build=$(tree -p travpro -p travpro-capi -e normal,build)
test=$(tree -p travpro -p travpro-capi -e normal,build,dev)
wheel=$(tree -p travpro-python -e normal,build)
# every crate `cargo build` compiles must be compiled with the same features by cargo test and maturin
# when they use it too (a second unit beside it is fine: cbindgen's own syn is a runtime dependency)
split=$(for other in "$test" "$wheel"; do
  awk -F'|' 'NR == FNR { seen[$0] = 1; name[$1] = 1; next }
             ($1 in name) && !($0 in seen) { print }' <(printf '%s\n' "$other") <(printf '%s\n' "$build")
done | sort -u)
if [ -n "$split" ]; then
  echo "ci: cargo test or maturin builds these crates with other features than cargo build (each would be" >&2
  echo "    recompiled with everything above it); add the missing features to hack/Cargo.toml:" >&2
  printf '%s\n' "$split" | while IFS='|' read -r k _; do
    for c in build test wheel; do printf '%s\n' "${!c}" | grep -F "$k|" | sed "s/^/      $c: /"; done
  done >&2
  exit 1
fi
echo "ci: features: cargo build, cargo test and maturin reuse the $(wc -l <<<"$build") crates of cargo build"
