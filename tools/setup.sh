#!/usr/bin/env bash
# One setup entry point for every README command: a cached Python venv with pinned packages
# (keyed by the sha256 of tools/requirements.txt) and one persistent cargo target directory,
# both outside the checkout, so fresh clones reuse them. Idempotent; quick when warm.
# Source it (`. tools/setup.sh`) to get the exported environment, or run it to only set up.
set -euo pipefail

SDVT_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SDVT_CACHE="${SDVT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/sdvt}"
requirements="$SDVT_ROOT/tools/requirements.txt"
venv_key="$(sha256sum "$requirements" | cut -c1-16)"
SDVT_VENV="$SDVT_CACHE/venv-$venv_key"
mkdir -p "$SDVT_CACHE"

if [ ! -f "$SDVT_VENV/.sdvt-complete" ]; then
  echo "setup: creating Python venv $SDVT_VENV (torch and metaworld: about 5 GB, a few minutes)" >&2
  rm -rf "$SDVT_VENV"
  python3 -m venv "$SDVT_VENV"
  "$SDVT_VENV/bin/python" -m pip install --quiet --upgrade pip
  "$SDVT_VENV/bin/python" -m pip install --quiet -r "$requirements"
  touch "$SDVT_VENV/.sdvt-complete"
fi

# libtorch comes from the venv's PyTorch wheel; torch-sys queries that python for paths and ABI.
export VIRTUAL_ENV="$SDVT_VENV"
export PATH="$SDVT_VENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$SDVT_CACHE/target}"
export SDVT_ROOT SDVT_CACHE SDVT_VENV

echo "setup: building the workspace (target dir $CARGO_TARGET_DIR)" >&2
cargo build --release --workspace --all-targets --locked --quiet
