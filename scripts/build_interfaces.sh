#!/usr/bin/env bash
# Generate and install the interface packages under src/interfaces/ (rosidl, CMake) into .venv.
# Skipped when the interface files and the toolchain pins are unchanged since the last build.
set -euo pipefail
cd "$(dirname "$0")/.."
V=$PWD/.venv
stamp=$V/.interfaces-stamp
want=$(cat requirements.txt $(find src/interfaces -type f | sort) | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
start=$(date +%s)
export PATH=$V/bin:$PATH AMENT_PREFIX_PATH=$V CMAKE_PREFIX_PATH=$V
for pkg in src/interfaces/*/; do
  name=$(basename "$pkg")
  b=$V/build-interfaces/$name
  rm -rf "$b" && mkdir -p "$b"
  log=$b/build.log
  if ! { cmake -S "$pkg" -B "$b" -DCMAKE_INSTALL_PREFIX="$V" -DPython3_EXECUTABLE="$V/bin/python" \
           -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
         && cmake --build "$b" -j 2 && cmake --install "$b"; } >"$log" 2>&1; then
    tail -40 "$log" >&2
    echo "build_interfaces: building $name failed (log: $log)" >&2
    exit 1
  fi
done
echo "$want" >"$stamp"
echo "interfaces built in $(( $(date +%s) - start )) s"
