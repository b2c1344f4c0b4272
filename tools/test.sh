#!/usr/bin/env bash
# The test command (README): setup, then formatting, lints and every test on real libtorch.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash tools/setup.sh
. tools/env.sh
start=$(date +%s)
cargo fmt --all --check
cargo clippy --release --workspace --all-targets --locked -- -D warnings
# native-py (the native benchmark's Python module) is a workspace of its own (its Cargo.toml).
cargo fmt --manifest-path native-py/Cargo.toml --check
CARGO_TARGET_DIR="$SDVT_CACHE/target-native-py" \
  cargo clippy --release --manifest-path native-py/Cargo.toml --locked -- -D warnings
ruff check .
ruff format --check .
cargo test --release --workspace --locked
# The model check of the dense helper's hand-off (docs/design.md, "Dense step"): its tests
# alone, as loom's atomics panic outside a model.
cargo test --release -p sdvt-core --locked --features loom --lib dense::helper::loom_checks
python -m pytest -q tests/python
echo "test: all checks passed in $(( $(date +%s) - start )) s after setup" >&2
