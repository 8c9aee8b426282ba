#!/usr/bin/env bash
# Set up (idempotent) and run the whole test suite. Any ROS 2 process a test starts stays on this
# host (localhost-only discovery, shared-memory transport) in a domain of its own.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTDDS_BUILTIN_TRANSPORTS=SHM
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( $$ % 90 + 5 ))}
export ROS_LOG_DIR=${ROS_LOG_DIR:-$(mktemp -d)}
export MPLBACKEND=Agg
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected" >&2
  exit 1
fi
exit "$rc"
