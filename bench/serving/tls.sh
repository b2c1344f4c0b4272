#!/usr/bin/env bash
# What TLS costs per step (docs/serving.md, "Running it off loopback"): sdvt-loadgen starts two
# sdvt-servers on the same untrained SDVT-LW `paper` checkpoint, one in clear text and one with
# TLS (a CA and a server certificate made here by openssl), and measures both in alternating
# rounds, the TLS one over TLS. Extra arguments go to sdvt-loadgen (e.g. --rounds 5,
# --sessions 1,16,256, --json FILE).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
. tools/env.sh
cargo build --release --locked -p sdvt-server -p sdvt-trainer >&2
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
ssl() { openssl "$@" 2>/dev/null; }
ssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$work/ca.key" -out "$work/ca.pem" \
  -days 2 -subj "/CN=sdvt-bench-ca"
ssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$work/server.key" -out "$work/server.csr" \
  -subj "/CN=sdvt-bench-server"
echo "subjectAltName=IP:127.0.0.1,DNS:localhost" >"$work/server.ext"
ssl x509 -req -in "$work/server.csr" -CA "$work/ca.pem" -CAkey "$work/ca.key" -CAcreateserial \
  -out "$work/server.pem" -days 2 -extfile "$work/server.ext"
"$CARGO_TARGET_DIR/release/sdvt-loadgen" --tls-cert "$work/server.pem" --tls-key "$work/server.key" \
  --tls-ca "$work/ca.pem" --sessions 1,16,256 --mode unary,stream --skip-raw --idle-sessions 0 "$@"
