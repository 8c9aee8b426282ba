#!/usr/bin/env bash
# Create .venv (Python 3.11) and install metastable, its pinned dependencies and the node packages;
# then generate the interface packages of src/interfaces (scripts/build_interfaces.sh) and compile
# the walk's numba kernels (metastable precompile, when the sources changed).
# Idempotent and quick when nothing changed: the installs are skipped while requirements.txt, the
# packaging metadata (pyproject.toml, setup.py/setup.cfg/package.xml), the list of Python files
# and the interpreter are the same as at the last successful run (stamp in .venv/.setup-stamp).
# Editable installs are strict (setuptools editable_mode=strict): each package is exposed through
# a tree of links to its own files under build/__editable__*, so src/ itself is not on sys.path
# and its other folders (interfaces/, the node packages) do not import as namespace packages.
# A strict tree links files, not folders: a new or removed module needs a reinstall, which is why
# the file list is part of the stamp.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
PKGS="src/metastable_node_common src/terrain_node src/biped_sim_node src/switching_policy_node src/metastable_launch"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.setup-stamp
want=$( { .venv/bin/python -c 'import sys; print(sys.version)'; cat requirements.txt pyproject.toml;
          for p in $PKGS; do cat "$p"/setup.py "$p"/setup.cfg "$p"/package.xml 2>/dev/null || true; done;
          find src/metastable $PKGS -name '*.py' -not -path '*/build/*' -not -path '*/test/*' | sort; } \
        | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log=.venv/setup.log
  : >"$log"
  # pip's output (find-links notices, setuptools' editable-install warnings) goes to the log;
  # it is shown only when an install fails.
  run() { "$@" >>"$log" 2>&1 || { grep -v "is ignored: it is neither a file nor a directory" "$log" | tail -60 >&2; echo "setup.sh: '$*' failed (log: $log)" >&2; exit 1; }; }
  .venv/bin/pip install -q --upgrade pip >/dev/null 2>&1 || true
  run .venv/bin/pip install -q -r requirements.txt
  strict=(--config-settings editable_mode=strict)
  run .venv/bin/pip install -q --no-deps "${strict[@]}" -e .
  for pkg in $PKGS; do
    if [ -f "$pkg/setup.py" ]; then
      run .venv/bin/pip install -q --no-deps "${strict[@]}" -e "$pkg"
    fi
  done
  echo "$want" >"$stamp"
fi
bash scripts/build_interfaces.sh
# numba compiles the walk's kernels into a cache folder keyed by the package's source hash
# (metastable/__init__.py): once per source change and checkout, so that the first walk starts
# at once instead of waiting about a minute for its simulator to compile.
marker=$(.venv/bin/python -c 'import metastable; print(metastable.walk_kernels_marker())')
if [ ! -f "$marker" ]; then
  echo "setup.sh: compiling the walk's numba kernels into $(dirname "$marker") (once per source change, about a minute)" >&2
  .venv/bin/metastable precompile >/dev/null || { echo "setup.sh: 'metastable precompile' failed" >&2; exit 1; }
fi
