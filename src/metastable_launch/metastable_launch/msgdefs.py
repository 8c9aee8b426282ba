# Copyright 2026 metastable developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
ros2msg schemas and type hashes of the installed interfaces (from the venv's share/<pkg>/msg).

The schema of a type is its .msg text, then for every (transitive) dependency a line of 80 '=',
``MSG: pkg/Type`` and that type's .msg text -- the layout rosbag2 writes into MCAP files and that
rosbags, mcap_ros2 and Foxglove parse. The RIHS01 type hash comes from the generated
``<Type>.json`` next to the .msg file.
"""

from __future__ import annotations

import functools
import json
import re
import sys
from pathlib import Path

PRIMITIVES = {
    "bool",
    "byte",
    "char",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "string",
    "wstring",
}
SEPARATOR = "=" * 80


def share_dirs() -> list[Path]:
    """Return the folders that may hold share/<pkg>/msg (the prefix, then site-packages')."""
    out = [Path(sys.prefix) / "share", Path(sys.base_prefix) / "share"]
    try:
        import std_msgs

        p = Path(std_msgs.__file__).resolve()
        for parent in p.parents:
            if (parent / "share" / "std_msgs").is_dir():
                out.append(parent / "share")
                break
    except ImportError:
        pass
    seen, res = set(), []
    for d in out:
        if d not in seen and d.is_dir():
            seen.add(d)
            res.append(d)
    return res


def _split(msgtype: str) -> tuple[str, str]:
    """Split 'sensor_msgs/msg/JointState' or 'sensor_msgs/JointState' into (package, type)."""
    parts = msgtype.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a message type name: {msgtype!r}")


def msg_file(msgtype: str, suffix: str = ".msg") -> Path:
    pkg, name = _split(msgtype)
    for d in share_dirs():
        f = d / pkg / "msg" / f"{name}{suffix}"
        if f.is_file():
            return f
    raise FileNotFoundError(f"no {name}{suffix} of {pkg} under {[str(d) for d in share_dirs()]}")


def _field_types(text: str, pkg: str) -> list[str]:
    """Non-primitive field types of a .msg text, as 'pkg/Type', in order of appearance."""
    deps = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        if len(tok) < 2:
            continue
        ftype = tok[0]  # constants ("uint8 OK=0") are always of primitive types
        base = re.sub(r"\[.*\]$", "", ftype)
        base = re.sub(r"<=\d+$", "", base)
        if base in PRIMITIVES:
            continue
        if "/" not in base:
            base = "std_msgs/Header" if base == "Header" else f"{pkg}/{base}"
        if base not in deps:
            deps.append(base)
    return deps


@functools.lru_cache(maxsize=None)
def msgdef(msgtype: str) -> str:
    """Return the ros2msg schema text of ``msgtype`` with all dependencies appended."""
    pkg, name = _split(msgtype)
    top = msg_file(msgtype).read_text()
    sections, order = {}, []

    def visit(text: str, p: str):
        for dep in _field_types(text, p):
            if dep in sections or dep == f"{pkg}/{name}":
                continue
            dtext = msg_file(dep).read_text()
            sections[dep] = dtext
            order.append(dep)
            visit(dtext, _split(dep)[0])

    visit(top, pkg)
    parts = [top.rstrip("\n")]
    for dep in order:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{sections[dep].rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


@functools.lru_cache(maxsize=None)
def rihs01(msgtype: str) -> str:
    """RIHS01 type hash of ``msgtype`` (from the generated type-description JSON)."""
    pkg, name = _split(msgtype)
    data = json.loads(msg_file(msgtype, ".json").read_text())
    full = f"{pkg}/msg/{name}"
    for h in data.get("type_hashes", []):
        if h.get("type_name") == full:
            return h["hash_string"]
    raise ValueError(f"no RIHS01 hash for {full} in {msg_file(msgtype, '.json')}")
