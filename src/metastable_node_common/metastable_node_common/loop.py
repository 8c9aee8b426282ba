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
rclpy QoS profiles of the step loop, built from the library's one definition.

Topic, frame and joint names and the QoS kinds are defined once, without rclpy, in
:mod:`metastable.online.names`; this module turns a QoS kind into an rclpy ``QoSProfile`` for the
nodes, the runner, the recorder and ``metastable replay``. Types, units and fields: docs/ros.md.
"""

from __future__ import annotations

from metastable.online import names
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

_RELIABILITY = {
    'reliable': ReliabilityPolicy.RELIABLE,
    'best_effort': ReliabilityPolicy.BEST_EFFORT,
}
_DURABILITY = {
    'transient_local': DurabilityPolicy.TRANSIENT_LOCAL,
    'volatile': DurabilityPolicy.VOLATILE,
}


def qos_profile(kind: str, depth: int = names.STEP_QOS_DEPTH) -> QoSProfile:
    """
    Return the rclpy profile of a QoS kind of :data:`metastable.online.names.QOS`.

    Parameters
    ----------
    kind : str
        ``"step"``, ``"latched"``, ``"diagnostics"``, ``"volatile"`` or ``"replay"``.
    depth : int
        Keep-last depth of the ``"step"`` kind [messages] (the ``qos_depth`` parameter).

    Returns
    -------
    rclpy.qos.QoSProfile
        The kind's reliability, durability and history (keep last ``depth``, or keep all).

    Raises
    ------
    ValueError
        For an unknown kind.

    """
    try:
        spec = names.QOS[kind]
    except KeyError:
        raise ValueError(
            f'unknown QoS kind {kind!r}; expected one of {sorted(names.QOS)}'
        ) from None
    return QoSProfile(
        reliability=_RELIABILITY[spec.reliability],
        durability=_DURABILITY[spec.durability],
        history=HistoryPolicy.KEEP_ALL if spec.keep_all else HistoryPolicy.KEEP_LAST,
        depth=max(1, spec.resolved_depth(depth)),
    )


def step_qos(depth: int) -> QoSProfile:
    """Return the step loop's QoS: reliable, transient local, keep last ``depth`` messages."""
    return qos_profile('step', depth)


def latched_qos() -> QoSProfile:
    """Return the QoS of /robot_description and /tf_static: reliable, transient local, last 1."""
    return qos_profile('latched')
