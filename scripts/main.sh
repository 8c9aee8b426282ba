#!/usr/bin/env bash
# Set up (idempotent) and run the main job: a closed-loop walk of the three ROS 2 nodes on the
# default policy table, recorded to MCAP under runs/. Until the node stack is installed, the
# most complete job the library has: both controllers' gaits and a full-model Monte Carlo walk.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTDDS_BUILTIN_TRANSPORTS=SHM
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42}
export ROS_LOG_DIR=${ROS_LOG_DIR:-$(mktemp -d)}
if [ -x .venv/bin/metastable-walk ] && [ -f policies/default.npz ]; then
  exec .venv/bin/metastable-walk "$@"
fi
.venv/bin/metastable gait --controller 1 --slope-deg -2
.venv/bin/metastable gait --controller 2 --slope-deg 2
.venv/bin/metastable walk --controller random --mean-deg -1 --sigma-deg 2 --runs 200 --seed 1
