#!/usr/bin/env bash
# The main command (README): the end-to-end demo. Sets up (venv, build), starts sdvt-server on
# free loopback ports with the shipped ML10 SDVT-LW checkpoint (models/), runs
# sdvt_client.rollout on an ML10 train task and a test task with MCAP logs, prints success, the
# composition and where the files are, and stops the server. Extra arguments go to tools/demo.py.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash tools/setup.sh
. tools/env.sh
python tools/demo.py "$@"
