#!/usr/bin/env bash
# Create .venv (Python 3.11) and install metastable, its pinned dependencies and the node packages.
set -euo pipefail
# pip on this machine warns about missing local find-links folders; keep the log readable.
quiet() { "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }; return "${PIPESTATUS[0]}"; }
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/pip install -q --upgrade pip >/dev/null 2>&1 || true
quiet .venv/bin/pip install -q -r requirements.txt
quiet .venv/bin/pip install -q --no-deps -e .
for pkg in src/metastable_node_common src/terrain_node src/biped_sim_node src/switching_policy_node src/metastable_launch; do
  if [ -f "$pkg/setup.py" ]; then
    quiet .venv/bin/pip install -q --no-deps -e "$pkg"
  fi
done
