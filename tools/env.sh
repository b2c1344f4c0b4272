# Sourced by the setup and test commands: makes sure the cached Python venv exists (pinned
# packages from tools/requirements.txt, keyed by its sha256) and exports the environment the
# build needs. The venv and the cargo target directory live outside the checkout, under
# $SDVT_CACHE (default ~/.cache/sdvt), so fresh clones reuse them.

SDVT_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SDVT_CACHE="${SDVT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/sdvt}"
SDVT_VENV="$SDVT_CACHE/venv-$(sha256sum "$SDVT_ROOT/tools/requirements.txt" | cut -c1-16)"
mkdir -p "$SDVT_CACHE"

if [ ! -f "$SDVT_VENV/.sdvt-complete" ]; then
  echo "setup: creating the Python venv $SDVT_VENV (torch, metaworld: about 5 GB, a few minutes)" >&2
  rm -rf "$SDVT_VENV"
  python3 -m venv "$SDVT_VENV"
  "$SDVT_VENV/bin/python" -m pip install --quiet --upgrade pip
  "$SDVT_VENV/bin/python" -m pip install --quiet -r "$SDVT_ROOT/tools/requirements.txt"
  touch "$SDVT_VENV/.sdvt-complete"
fi

# libtorch comes from the venv's PyTorch wheel: torch-sys asks that python for its paths and ABI,
# and the crates' build script records torch/lib as an rpath (no LD_LIBRARY_PATH needed).
export VIRTUAL_ENV="$SDVT_VENV"
export PATH="$SDVT_VENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
# pyo3 (the Meta-World workers embed Python) builds against the venv's interpreter.
export PYO3_PYTHON="$SDVT_VENV/bin/python"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$SDVT_CACHE/target}"
export SDVT_ROOT SDVT_CACHE SDVT_VENV

# The Python client: stubs generated from proto/ (only when it changed), then an editable
# install of client-py into the venv, redone when this checkout (or its pyproject) is not the
# one installed.
"$SDVT_VENV/bin/python" "$SDVT_ROOT/client-py/generate_stubs.py" >/dev/null
SDVT_CLIENT_STAMP="$SDVT_ROOT $(sha256sum "$SDVT_ROOT/client-py/pyproject.toml" | cut -c1-16)"
if [ "$(cat "$SDVT_VENV/.sdvt-client-stamp" 2>/dev/null)" != "$SDVT_CLIENT_STAMP" ]; then
  echo "setup: installing sdvt_client from $SDVT_ROOT/client-py" >&2
  "$SDVT_VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e "$SDVT_ROOT/client-py" 2>/dev/null \
    || "$SDVT_VENV/bin/python" -m pip install --no-deps --no-build-isolation -e "$SDVT_ROOT/client-py"
  echo "$SDVT_CLIENT_STAMP" >"$SDVT_VENV/.sdvt-client-stamp"
fi

# The native benchmark for Python (native-py/: the sdvt-native crate as the extension module
# `sdvt_native`, docs/native-benchmark.md "From Python"): built by maturin (pinned in
# tools/requirements-native.txt, installed on top of the venv so that its key, and with it
# libtorch's bindings, stay as they are) into a wheel, installed when its sources changed.
# A workspace of its own with its own target directory.
SDVT_NATIVE_STAMP="$(cd "$SDVT_ROOT" && find native native-py tools/requirements-native.txt -type f \
  \( -name '*.rs' -o -name '*.toml' -o -name '*.py' -o -name '*.txt' -o -name Cargo.lock \) -print0 \
  | sort -z | xargs -0 sha256sum | sha256sum | cut -c1-16)"
if [ "$(cat "$SDVT_VENV/.sdvt-native-stamp" 2>/dev/null)" != "$SDVT_NATIVE_STAMP" ]; then
  echo "setup: building the native benchmark's Python module (native-py, maturin)" >&2
  "$SDVT_VENV/bin/python" -m pip install --quiet -r "$SDVT_ROOT/tools/requirements-native.txt"
  rm -rf "$SDVT_CACHE/wheels-native"
  CARGO_TARGET_DIR="$SDVT_CACHE/target-native-py" "$SDVT_VENV/bin/maturin" build --quiet --release --locked \
    --manifest-path "$SDVT_ROOT/native-py/Cargo.toml" -i "$SDVT_VENV/bin/python" -o "$SDVT_CACHE/wheels-native" >&2
  "$SDVT_VENV/bin/python" -m pip install --quiet --force-reinstall --no-deps "$SDVT_CACHE"/wheels-native/sdvt_native-*.whl
  echo "$SDVT_NATIVE_STAMP" >"$SDVT_VENV/.sdvt-native-stamp"
fi
