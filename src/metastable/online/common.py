"""Checks and wire conventions shared by the online cores, the nodes and the recordings.

Validation of what crosses a process boundary (states, slopes, controllers), the step id text of
older recordings, and the split of sim time [ns] into ``builtin_interfaces/Time``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from metastable import _validate
from metastable._validate import CONTROLLERS  # noqa: F401 - part of this module's interface
from metastable.online.names import JOINT_NAMES, NUM_JOINTS, STATE_DIM

_SLOPE_TOL_DEG = _validate.SLOPE_TOL_DEG
# one validator for the library, the command line and the nodes (metastable._validate)
validate_state = _validate.state
validate_slope_rad = _validate.slope_rad
validate_controller = _validate.controller


def format_step_id(global_step: int, walk: int, walk_step: int) -> str:
    """Human-readable step identifier: ``"step/<global_step>/walk/<walk>/walk_step/<walk_step>"``.

    Used in logs and diagnostics. The header *stamp* (sim time) is the join key of the step-loop
    messages and ``biped/step_info`` names the step of each stamp; recordings made before that
    topic existed carry this string in ``header.frame_id``.
    """
    return f"step/{int(global_step)}/walk/{int(walk)}/walk_step/{int(walk_step)}"


def parse_step_id(frame_id: str) -> tuple[int, int, int]:
    """Inverse of :func:`format_step_id`; raises ValueError for anything else."""
    parts = str(frame_id).split("/")
    if len(parts) != 6 or parts[0] != "step" or parts[2] != "walk" or parts[4] != "walk_step":
        raise ValueError(f"frame_id {frame_id!r} is not a step id 'step/<g>/walk/<w>/walk_step/<k>'")
    try:
        g, w, k = int(parts[1]), int(parts[3]), int(parts[5])
    except ValueError:
        raise ValueError(f"frame_id {frame_id!r} has non-integer step indices") from None
    if g < 0 or w < 0 or k < 0:
        raise ValueError(f"frame_id {frame_id!r} has negative step indices")
    return g, w, k


def split_ns(t_ns: int) -> tuple[int, int]:
    """Return (sec, nanosec) of builtin_interfaces/Time for a sim time ``t_ns`` [ns] >= 0."""
    t = int(t_ns)
    if t < 0:
        raise ValueError(f"sim time must be >= 0, got {t} ns")
    return t // 1_000_000_000, t % 1_000_000_000


def join_ns(sec: int, nanosec: int) -> int:
    """Return ``builtin_interfaces/Time`` (sec, nanosec) as integer nanoseconds [ns]."""
    return int(sec) * 1_000_000_000 + int(nanosec)


def state_from_joint_arrays(names: Sequence[str], position: Sequence[float],
                            velocity: Sequence[float]) -> np.ndarray:
    """Pre-impact state from the fields of a sensor_msgs/JointState (validated, (10,) float64).

    ``names`` may be empty (positional q1..q5) or a permutation of :data:`JOINT_NAMES`.
    """
    pos = list(position)
    vel = list(velocity)
    if len(pos) != NUM_JOINTS or len(vel) != NUM_JOINTS:
        raise ValueError(f"pre-impact state needs {NUM_JOINTS} joint positions and {NUM_JOINTS} "
                         f"velocities (q1..q5, dq1..dq5), got {len(pos)} positions and {len(vel)} velocities")
    names = list(names)
    if names:
        if len(names) != NUM_JOINTS or sorted(names) != sorted(JOINT_NAMES):
            raise ValueError(f"joint names {names} are not {list(JOINT_NAMES)}")
        if names != list(JOINT_NAMES):
            order = [names.index(n) for n in JOINT_NAMES]
            pos = [pos[i] for i in order]
            vel = [vel[i] for i in order]
    return validate_state(pos + vel)


def slope_deg_to_rad(slope_deg: float) -> float:
    """The one conversion used for slopes on the wire (so in-process and ROS agree bit for bit)."""
    return math.radians(float(slope_deg))
