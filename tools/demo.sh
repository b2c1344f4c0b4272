#!/usr/bin/env bash
# The main command (README): the end-to-end demo. Sets up (venv, build), starts sdvt-server on
# free loopback ports with the two shipped SDVT-LW checkpoints (models/: ML10 and native v2),
# runs sdvt_client.rollout on a train task and a test task of each with MCAP logs, prints
# success, the composition and where the files are, and stops the server. Extra arguments go to
# tools/demo.py.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash tools/setup.sh
. tools/env.sh
python tools/demo.py "$@"
