#!/usr/bin/env bash
# Source this: `cached DIR WHAT CMD...` runs CMD once per machine to fill DIR (a folder under the
# CI cache, its name keyed by versions or a hash), marking it complete only when CMD succeeds
# (a half-filled DIR is removed and rebuilt next time); CMD sees the folder as $CACHED.
# `pip_tools DIR PKG==VER...`: a venv at DIR with those pins. TRAVPRO_CI_CACHE moves the cache
# (default /var/cache/travpro-ci). Every cached tool of .ci/ is made this one way.
CI_CACHE="${TRAVPRO_CI_CACHE:-/var/cache/travpro-ci}"

cached() {
  local dir=$1 what=$2
  shift 2
  [ -f "$dir/.complete" ] && return 0
  echo "ci: installing $what into $dir (first run on this machine)" >&2
  rm -rf "$dir"
  mkdir -p "$dir"
  if ! CACHED="$dir" "$@"; then
    rm -rf "$dir"
    echo "ci: installing $what failed" >&2
    return 1
  fi
  touch "$dir/.complete"
}

_pip_venv() {
  python3 -m venv "$CACHED" && "$CACHED/bin/pip" install -q --disable-pip-version-check "$@"
}

pip_tools() {
  local dir=$1
  shift
  cached "$dir" "$*" _pip_venv "$@"
}
