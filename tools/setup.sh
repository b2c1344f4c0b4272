#!/usr/bin/env bash
# Set up everything on a fresh machine, or check it quickly on a warm one: the cached venv,
# then an incremental release build of the workspace (all targets).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/env.sh"
echo "setup: building the workspace into $CARGO_TARGET_DIR" >&2
cargo build --release --workspace --all-targets --locked
