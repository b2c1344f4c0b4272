#!/usr/bin/env bash
# The native training demo (README, "Commands"): set up, train an SDVT-LW agent on the native benchmark with the
# `cpu` profile (B = 20M frames: about half an hour on one core here; README), evaluate it on the
# train and test splits, and print the table and where the checkpoint, logs and composition
# heatmap are. Extra arguments go to `sdvt-train` (e.g. `--set num_frames=1000000`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash tools/setup.sh
. tools/env.sh
out="runs/demo-$(date +%Y%m%d-%H%M%S)"
"$CARGO_TARGET_DIR/release/sdvt-train" --preset sdvt-lw --benchmark native --profile cpu --out "$out" "$@"
