#!/usr/bin/env bash
# Source this: sets VENV to a Python environment with .ci/requirements.txt installed, cached outside
# the clone and keyed by the requirements' hash, so only the first run on a machine pays for torch
# (~5.6 GB with its CUDA wheels, ~4-5 minutes here). TRAVPRO_CI_CACHE moves the cache.
_req="$(dirname "${BASH_SOURCE[0]}")/requirements.txt"
_key=$(sha256sum "$_req" | cut -c1-16)
source "$(dirname "${BASH_SOURCE[0]}")/cache.sh"
VENV="$CI_CACHE/venv-$_key"
pip_tools "$VENV" -r "$_req" || return 1
export VENV
unset _req _key
