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
The topics of the step loop, their types and QoS, resolved in a run's namespace.

The nodes use relative names (``biped/pre_impact_state`` ...) plus the conventional absolute
``/clock`` and ``/diagnostics``. ``metastable-walk`` starts every node of a run in its own
namespace (default ``/walk_<pid>``) and remaps ``/clock`` and ``/diagnostics`` into it, so two runs
that happen to share a ROS_DOMAIN_ID still cannot exchange a single message.
"""

from __future__ import annotations

from metastable.online import names
from metastable_node_common.loop import qos_profile  # noqa: F401 - part of this module's API

STEP_QOS_DEPTH = names.STEP_QOS_DEPTH

# (name relative to the run namespace, type, QoS kind of metastable.online.names.QOS)
LOOP = tuple((t.name.lstrip('/'), t.msgtype, t.qos) for t in names.LOOP_TOPICS)
GLOBAL_NAMES = tuple(n.lstrip('/') for n in names.GLOBAL)  # absolute in the nodes' code
RECORDER_STATUS = names.RECORDER_STATUS


def validate_namespace(ns: str) -> str:
    """'' (root) or '/a/b' with ROS name characters; returns it without a trailing slash."""
    ns = (ns or "").rstrip("/")
    if ns and not ns.startswith("/"):
        ns = "/" + ns
    for part in ns.split("/")[1:]:
        if (
            not part
            or not (part[0].isalpha() or part[0] == "_")
            or not all(c.isalnum() or c == "_" for c in part)
        ):
            raise ValueError(f"invalid ROS namespace {ns!r}")
    return ns


def resolve(name: str, namespace: str = "") -> str:
    """Return the absolute name of topic ``name`` (relative or absolute) inside ``namespace``."""
    return f"{validate_namespace(namespace)}/{name.lstrip('/')}"


def recorded_name(topic: str, namespace: str = "") -> str:
    """
    Return the stable (root-namespace) name a topic of the run is recorded under.

    The stable name a topic of the run in ``namespace`` is recorded under (the root-namespace
    name: ``/walk_4711/biped/fall`` -> ``/biped/fall``), so that saved viewer layouts keep
    working.
    """
    ns = validate_namespace(namespace)
    if ns and topic.startswith(ns + "/"):
        return topic[len(ns):]
    return topic


def loop_topics(namespace: str = "") -> tuple:
    """(absolute topic, type, qos kind) of every loop topic in ``namespace``."""
    return tuple((resolve(n, namespace), t, k) for n, t, k in LOOP)


def ros_remap_args(namespace: str) -> list:
    """ROS arguments that put a node into ``namespace`` with /clock and /diagnostics inside it."""
    ns = validate_namespace(namespace)
    if not ns:
        return []
    args = ["-r", f"__ns:={ns}"]
    for n in GLOBAL_NAMES:
        args += ["-r", f"/{n}:={ns}/{n}"]
    return args


def message_class(msgtype: str):
    """Return the Python class of 'pkg/msg/Type'."""
    import importlib

    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


# root-namespace names (nodes started by hand, tests)
LOOP_TOPICS = loop_topics("")
STATE_TOPIC = resolve(names.STATE)
STATS_TOPIC = resolve(names.STATS)
RECORDER_STATUS_TOPIC = resolve(RECORDER_STATUS)
