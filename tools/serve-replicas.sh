#!/usr/bin/env bash
# Serve N sdvt-server replicas behind HAProxy on loopback until interrupted (docs/replicas.md):
#   bash tools/serve-replicas.sh [--tls-cert C --tls-key K [--tls-client-ca CA]] 3 --model m=PATH [more sdvt-server arguments]
# It prints the proxy's gRPC and REST addresses, and each replica's; Ctrl-C stops everything.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/env.sh"
exec python -m sdvt_client.replicas "$@"
