#!/usr/bin/env bash
# Set up everything on a fresh machine, or check it quickly on a warm one: the cached venv,
# then an incremental release build of the workspace (all targets).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/env.sh"
# HAProxy, from Debian's packages, fronts the replicated-serving tests and benchmark
# (docs/replicas.md).
if ! command -v haproxy >/dev/null && [ ! -x /usr/sbin/haproxy ]; then
  echo "setup: installing haproxy (apt-get)" >&2
  sudo=""
  if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
  $sudo apt-get install -y -q haproxy >/dev/null 2>&1 \
    || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q haproxy >/dev/null; }
fi
echo "setup: building the workspace into $CARGO_TARGET_DIR" >&2
cargo build --release --workspace --all-targets --locked
