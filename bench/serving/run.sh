#!/usr/bin/env bash
# The serving benchmark (docs/design.md, "Budgets"): sdvt-server and the Python baseline
# (grpc.aio + PyTorch, bench/serving/baseline_server.py) serve the same untrained SDVT-LW
# `paper` checkpoint (obs 39, action 4) and are measured by the same load generator
# (sdvt-loadgen) in one run, alternating between the two servers round by round; compare.py
# prints the figures against the budgets. Extra arguments go to sdvt-loadgen (e.g. --seconds 5,
# --rounds 5, --sessions 1,16,256).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
. tools/env.sh
cargo build --release --locked -p sdvt-server -p sdvt-trainer >&2
bin="$CARGO_TARGET_DIR/release"
work="$(mktemp -d)"
py_pid=""
cleanup() {
  if [ -n "$py_pid" ]; then kill "$py_pid" 2>/dev/null || true; fi
  rm -rf "$work"
}
trap cleanup EXIT
"$bin/sdvt-train" init --obs-dim 39 --action-dim 4 --preset sdvt-lw --profile paper --out "$work/paper" >&2

echo "== Python baseline" >&2
python bench/serving/baseline_server.py --checkpoint "$work/paper" >"$work/baseline.out" 2>"$work/baseline.err" &
py_pid=$!
for _ in $(seq 1 300); do
  grep -q "listening" "$work/baseline.out" 2>/dev/null && break
  kill -0 "$py_pid" 2>/dev/null || { cat "$work/baseline.err" >&2; exit 1; }
  sleep 0.1
done
addr="$(sed -n 's/.*grpc=\([^ ]*\).*/\1/p' "$work/baseline.out" | head -1)"

# sdvt-loadgen starts sdvt-server with its defaults (batches of at most 16 steps on the dense
# copy, larger ones on libtorch with one thread) and measures it and the baseline in
# alternating rounds.
echo "== sdvt-server and the Python baseline" >&2
figures="$CARGO_TARGET_DIR/bench/serving-$(date +%Y%m%d-%H%M%S).json"
mkdir -p "$(dirname "$figures")"
"$bin/sdvt-loadgen" --checkpoint "$work/paper" --baseline "$addr" --baseline-pid "$py_pid" \
  --json "$figures" "$@"

python bench/serving/compare.py "$figures"
echo "figures of every round: $figures"
