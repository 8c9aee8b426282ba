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
# Ray (metastable.engine) binds to loopback only and sends no usage statistics (SPEC.md section 10)
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
export RAY_USAGE_STATS_ENABLED=0
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected" >&2
  exit 1
fi
exit "$rc"
