#!/usr/bin/env bash
# Source this: sets VENV to a Python environment with .ci/requirements.txt installed, cached outside
# the clone and keyed by the requirements' hash, so only the first run on a machine pays for torch
# (~5.6 GB with its CUDA wheels, ~4-5 minutes here). TRAVPRO_CI_CACHE moves the cache.
_req="$(dirname "${BASH_SOURCE[0]}")/requirements.txt"
_key=$(sha256sum "$_req" | cut -c1-16)
VENV="${TRAVPRO_CI_CACHE:-/var/cache/travpro-ci}/venv-$_key"
if [ ! -f "$VENV/.complete" ]; then
  echo "ci: creating the Python environment $VENV (first run on this machine)" >&2
  rm -rf "$VENV"
  mkdir -p "$(dirname "$VENV")"
  python3 -m venv "$VENV"
  if ! "$VENV/bin/pip" install -q --disable-pip-version-check -r "$_req"; then
    rm -rf "$VENV"
    echo "ci: pip could not install $_req" >&2
    return 1
  fi
  touch "$VENV/.complete"
fi
export VENV
unset _req _key
