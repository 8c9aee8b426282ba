"""The biped as a ROS user sees it: URDF, joint states, planar floating base, TF and ground profile.

Pure functions over arrays (no ROS here); the simulator node and the recorder publish what these
compute. Frames follow REP 103 (x forward, y left, z up): the model's sagittal plane (SPEC.md
section 2: x forward, y up) is the x-z plane of ``world``; a model angle measured counter-clockwise
from the upward vertical is a rotation about ``-y``. Units: metres, radians, seconds, N m.

Frames and joints (the URDF of :func:`urdf_xml`)::

    world -> odom                       identity (static)
    odom -> base_link                   planar floating base: the torso, origin at the hip,
                                        +z along the torso; rotation about -y by q5
    base_link -> {left,right}_thigh     revolute {left,right}_hip, axis -y, origin at the hip;
                                        0 = femur straight down from an upright torso
    *_thigh -> *_shin                   revolute {left,right}_knee, axis -y, origin (0, 0, -L_femur)
    *_shin -> *_sole                    fixed, origin (0, 0, -L_tibia): the point foot

Legs and the model's stance/swing coordinates. In the swing phase of the step taken from the
pre-impact state with walk step ``k`` (after its impact and relabelling), the stance leg is the left
one for even ``k`` and the right one for odd ``k`` (:func:`stance_leg`): each impact swaps the roles
and each walk starts on the left leg. Then ``stance_hip = q1 - pi`` (wrapped to (-pi, pi]),
``swing_hip = q2 - pi``, ``stance_knee = q3``, ``swing_knee = q4``; efforts are u1..u4 on the same
joints.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from xml.sax.saxutils import escape

import numpy as np

JOINTS = ("left_hip", "right_hip", "left_knee", "right_knee")
"""Revolute joints of the URDF, in the order of every joint array here."""
LEGS = ("left", "right")
BASE_FRAME = "base_link"
ODOM_FRAME = "odom"
WORLD_FRAME = "world"
ROBOT_NAME = "metastable_biped"


def _params(config):
    """Link masses, lengths, inertias and COM offsets of a ModelConfig (its parameter set with the
    per-parameter overrides), or a dict of them (e.g. :func:`lengths_from_urdf`)."""
    if isinstance(config, dict):
        return config
    if config is None:
        from metastable.config import DEFAULT_CONFIG
        config = DEFAULT_CONFIG
    lp = getattr(config, "link_parameters", None)  # ModelConfig with per-parameter overrides (issue F)
    return dict(lp) if lp is not None else config.params


link_parameters = _params


def stance_leg(walk_step: int) -> str:
    """Return the leg on the ground during the swing phase of walk step ``walk_step``: 'left' for even."""
    return LEGS[int(walk_step) % 2]


def _wrap(a):
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def joint_arrays(q, dq=None, u=None, walk_step: int = 0):
    """URDF joint positions, velocities and efforts from the model's coordinates.

    Parameters
    ----------
    q : array_like, shape (..., 5)
        q1..q5 [rad] (stance/swing labels of the swing phase of walk step ``walk_step``).
    dq : array_like, shape (..., 5), optional
        dq1..dq5 [rad/s].
    u : array_like, shape (..., 4), optional
        Torques u1..u4 [N m] on q1..q4.
    walk_step : int
        Walk step whose swing phase this is (its parity says which leg is the stance leg).

    Returns
    -------
    position, velocity, effort : ndarray, shape (..., 4)
        In the order of :data:`JOINTS` [rad, rad/s, N m]; velocity/effort are None when not given.
    """
    q = np.asarray(q, dtype=float)
    left_stance = stance_leg(walk_step) == "left"
    # model index of each URDF joint: (left_hip, right_hip, left_knee, right_knee)
    idx = [0, 1, 2, 3] if left_stance else [1, 0, 3, 2]
    pos = q[..., idx].copy()
    pos[..., :2] = _wrap(pos[..., :2] - np.pi)
    vel = None if dq is None else np.asarray(dq, dtype=float)[..., idx].copy()
    eff = None if u is None else np.asarray(u, dtype=float)[..., idx].copy()
    return pos, vel, eff


def _e(theta):
    """Unit vector of a link at model angle theta, as (x, z) in the world's sagittal plane."""
    return np.stack([-np.sin(theta), np.cos(theta)], axis=-1)


def base_pose(q, stance_foot, config=None) -> np.ndarray:
    """Return the planar pose of ``base_link`` in ``odom`` per sample: (x [m], z [m], theta [rad]).

    ``theta`` is the torso's model angle q5 (the rotation of base_link about -y); the origin is the
    hip, reached from the stance foot at ``stance_foot`` = (x, z) through the stance tibia and femur.

    Parameters
    ----------
    q : array_like, shape (..., 5)
        q1..q5 [rad].
    stance_foot : array_like, shape (2,)
        Stance foot (x, z) in odom [m].
    config : metastable.config.ModelConfig, optional
        Link lengths (default ``DEFAULT_CONFIG``).

    Returns
    -------
    ndarray, shape (..., 3)

    """
    p = _params(config)
    q = np.asarray(q, dtype=float)
    th_tibia = q[..., 0] + q[..., 2] + q[..., 4]
    th_femur = q[..., 0] + q[..., 4]
    hip = (np.asarray(stance_foot, dtype=float) - p["L_tibia"] * _e(th_tibia) - p["L_femur"] * _e(th_femur))
    return np.concatenate([hip, q[..., 4:5]], axis=-1)


def swing_foot_offset(q, config=None) -> np.ndarray:
    """Swing foot minus stance foot, (x, z) [m], of the model coordinates q (..., 5)."""
    p = _params(config)
    q = np.asarray(q, dtype=float)
    return (-p["L_tibia"] * _e(q[..., 0] + q[..., 2] + q[..., 4]) - p["L_femur"] * _e(q[..., 0] + q[..., 4])
            + p["L_femur"] * _e(q[..., 1] + q[..., 4]) + p["L_tibia"] * _e(q[..., 1] + q[..., 3] + q[..., 4]))


def _swing_foot_offset_1(q, p) -> np.ndarray:
    """:func:`swing_foot_offset` of one state (q1..q5 as floats) with scalar math (~1 us)."""
    lt, lf = float(p["L_tibia"]), float(p["L_femur"])
    q1, q2, q3, q4, q5 = q
    x = 0.0
    z = 0.0
    for length, th, sign in ((lt, q1 + q3 + q5, -1.0), (lf, q1 + q5, -1.0), (lf, q2 + q5, 1.0),
                             (lt, q2 + q4 + q5, 1.0)):
        x += sign * length * -math.sin(th)
        z += sign * length * math.cos(th)
    return np.array([x, z])


def quaternion_about_minus_y(theta) -> np.ndarray:
    """Quaternion (x, y, z, w) of a rotation by ``theta`` about -y (a model angle), shape (..., 4)."""
    h = 0.5 * np.asarray(theta, dtype=float)
    z = np.zeros_like(h)
    return np.stack([z, -np.sin(h), z, np.cos(h)], axis=-1)


@dataclasses.dataclass(frozen=True)
class Transform:
    """A TF edge: ``parent -> child`` with translation (x, y, z) [m] and quaternion (x, y, z, w)."""

    parent: str
    child: str
    translation: tuple
    rotation: tuple


def static_transforms(config=None) -> list[Transform]:
    """Return the transforms that never change: world -> odom (identity) and shin -> sole.

    Parameters
    ----------
    config : metastable.config.ModelConfig, optional
        The tibia length [m] places the soles.

    Returns
    -------
    list of Transform

    """
    p = _params(config)
    out = [Transform(WORLD_FRAME, ODOM_FRAME, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))]
    for leg in LEGS:
        out.append(Transform(f"{leg}_shin", f"{leg}_sole", (0.0, 0.0, -float(p["L_tibia"])), (0.0, 0.0, 0.0, 1.0)))
    return out


MOVING_EDGES = ((ODOM_FRAME, BASE_FRAME), (BASE_FRAME, "left_thigh"), ("left_thigh", "left_shin"),
                (BASE_FRAME, "right_thigh"), ("right_thigh", "right_shin"))
"""(parent, child) of the transforms that change with every sample, in the order used here."""


def moving_transform_array(base, joints, config=None) -> np.ndarray:
    """Moving transforms of K samples as numbers: (K, 5, 7) = translation (3) + quaternion (4) of
    each edge of :data:`MOVING_EDGES`.

    Parameters
    ----------
    base : (K, 3) planar base pose (x, z, theta) from :func:`base_pose`.
    joints : (K, 4) joint positions in the order of :data:`JOINTS` [rad].
    config : ModelConfig or dict with L_femur [m].
    """
    p = _params(config)
    base = np.asarray(base, dtype=float).reshape(-1, 3)
    joints = np.asarray(joints, dtype=float).reshape(-1, 4)
    k = base.shape[0]
    out = np.zeros((k, len(MOVING_EDGES), 7))
    out[:, 0, 0] = base[:, 0]
    out[:, 0, 2] = base[:, 1]
    # the edges' angles: base pitch, left hip, left knee, right hip, right knee
    angles = np.stack([base[:, 2], joints[:, 0], joints[:, 2], joints[:, 1], joints[:, 3]], axis=1)
    out[:, :, 3:] = quaternion_about_minus_y(angles)
    out[:, 2, 2] = out[:, 4, 2] = -float(p["L_femur"])
    return out


def moving_transforms(base, joints, config=None) -> list[Transform]:
    """Transforms of one sample: odom -> base_link and the four revolute joints.

    Parameters
    ----------
    base : (3,) planar base pose (x, z, theta) from :func:`base_pose`.
    joints : (4,) joint positions in the order of :data:`JOINTS` [rad].
    """
    a = moving_transform_array(base, joints, config)[0]
    return [Transform(pa, ch, tuple(a[i, :3].tolist()), tuple(a[i, 3:].tolist()))
            for i, (pa, ch) in enumerate(MOVING_EDGES)]


def lengths_from_urdf(xml: str) -> dict:
    """L_femur and L_tibia [m] from a URDF of :func:`urdf_xml` (knee and sole joint origins)."""
    j = parse_urdf_chain(xml)
    return {"L_femur": -float(j["left_knee"]["xyz"][2]), "L_tibia": -float(j["left_sole_joint"]["xyz"][2])}


def frame_positions(base, joints, config=None) -> dict:
    """Return the forward kinematics of one sample: (x, z) [m] in odom of every URDF frame origin.

    Keys: base_link (= hip), {left,right}_thigh (= hip), {left,right}_shin (= knee),
    {left,right}_sole (= foot), torso_top.

    Parameters
    ----------
    base : array_like, shape (3,)
        Planar base pose (x [m], z [m], theta [rad]) from :func:`base_pose`.
    joints : array_like, shape (4,)
        Joint positions in the order of :data:`JOINTS` [rad].
    config : metastable.config.ModelConfig, optional
        Link lengths.

    Returns
    -------
    dict
        Frame name -> ndarray (2,) [m].

    """
    p = _params(config)
    x, z, th = (float(v) for v in base)
    hip = np.array([x, z])
    out = {BASE_FRAME: hip, "torso_top": hip + p["L_torso"] * _e(th)}
    for i, leg in enumerate(LEGS):
        a_thigh = th + float(joints[i]) + math.pi
        knee = hip + p["L_femur"] * _e(a_thigh)
        a_shin = a_thigh + float(joints[2 + i])
        out[f"{leg}_thigh"] = hip
        out[f"{leg}_shin"] = knee
        out[f"{leg}_sole"] = knee + p["L_tibia"] * _e(a_shin)
    return out


@dataclasses.dataclass
class StepMotion:
    """The swing phase of one step, sampled: what /joint_states and /tf show.

    Attributes
    ----------
    stamp_ns : (K,) int64 sim time of each sample [ns] (the step's stamp + the sample's time).
    position, velocity, effort : (K, 4) joint arrays in the order of :data:`JOINTS`.
    base : (K, 3) planar base pose (x, z, theta) in odom [m, m, rad].
    base_rate : (K, 3) its time derivative [m/s, m/s, rad/s].
    stance_foot : (2,) stance foot (x, z) in odom [m].
    walk_step : int
    """

    stamp_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    base: np.ndarray
    base_rate: np.ndarray
    stance_foot: np.ndarray
    walk_step: int

    def __len__(self) -> int:
        return int(self.stamp_ns.size)


def sample_indices(t, duration_s: float, rate_hz: float) -> np.ndarray:
    """Rows of a trajectory nearest to the grid 0, 1/rate, 2/rate, ... below ``duration_s``."""
    t = np.ascontiguousarray(t, dtype=float)
    if t.size == 0 or rate_hz <= 0:
        return np.zeros(0, dtype=np.int64)
    if t.size == 1:
        grid = np.arange(0.0, max(float(duration_s), 0.0), 1.0 / float(rate_hz))
        return np.zeros(int(np.count_nonzero(grid <= t[-1] + 0.5 / rate_hz)), dtype=np.int64)
    if not duration_s > 0:
        return np.zeros(0, dtype=np.int64)
    return _kernels().sample_rows(t, float(duration_s), float(rate_hz))


def load_kernels() -> float:
    """Load (or compile) the compiled samplers of :func:`step_motion`; returns the wall time [s].

    A node calls this while discovery runs, so that its first step costs what the others do.
    """
    import time

    t0 = time.perf_counter()
    k = _kernels()
    t = np.array([0.0, 0.005, 0.01])
    idx = k.sample_rows(t, 0.01, 100.0)
    z = np.zeros((3, 5))
    m = idx.size
    k.swing_samples(t, z, z, np.zeros((3, 4)), idx, True, 0.4, 0.4, 0.0, 0.0, np.empty(m, np.int64),
                    np.empty((m, 4)), np.empty((m, 4)), np.empty((m, 4)), np.empty((m, 3)), np.empty((m, 3)))
    return time.perf_counter() - t0


def _sample_rows(t, duration_s, rate_hz):
    """:func:`sample_indices` for t.size >= 2 and duration_s > 0, in one compiled pass: grid
    point g = i / rate (i < ceil(duration rate), as np.arange) up to t[-1] + 0.5 / rate, the row
    nearest to it (the earlier on a tie), each row once, rows before ``duration_s`` only."""
    step = 1.0 / rate_hz
    n = int(math.ceil(duration_s / step))
    out = np.empty(n, dtype=np.int64)
    m = 0
    last = t.size - 1
    for i in range(n):
        g = i * step
        if not g <= t[last] + 0.5 / rate_hz:
            break
        j = min(max(np.searchsorted(t, g), 1), last)
        k = j - 1 if abs(g - t[j - 1]) <= abs(t[j] - g) else j
        if (m == 0 or out[m - 1] != k) and t[k] < duration_s:
            out[m] = k
            m += 1
    return out[:m]


def step_motion(trajectory: dict, step_stamp_ns: int, duration_s: float, walk_step: int, stance_foot,
                rate_hz: float = 100.0, config=None) -> StepMotion:
    """Sample the swing phase returned by ``metastable.step.step(..., trajectory=True)``.

    Parameters
    ----------
    trajectory : dict with "t" [s from the impact], "q", "dq" (K, 5), "u" (K, 4).
    step_stamp_ns : int
        Sim time of the pre-impact state the step starts from [ns].
    duration_s : float
        The step's duration (rows at or after it belong to the next state).
    walk_step : int
        Walk step of that pre-impact state (its parity selects the stance leg).
    stance_foot : (2,)
        Stance foot (x, z) in odom during this swing phase [m].
    rate_hz : float
        Sampling rate in sim time [Hz]; the sample times are the trajectory's own rows nearest to
        the grid, so every sample is an exact state of the integration.
    """
    t = np.asarray(trajectory["t"], dtype=float)
    idx = sample_indices(t, duration_s, rate_hz)
    m = idx.size
    offsets = np.empty(m, dtype=np.int64)
    pos, vel, eff = np.empty((m, 4)), np.empty((m, 4)), np.empty((m, 4))
    base, rate = np.empty((m, 3)), np.empty((m, 3))
    swing_samples_into(trajectory, idx, walk_step, stance_foot, config, offsets, pos, vel, eff, base, rate)
    foot = np.asarray(stance_foot, dtype=float).reshape(2)
    return StepMotion(int(step_stamp_ns) + offsets, pos, vel, eff, base, rate, foot, int(walk_step))


def swing_samples_into(trajectory: dict, idx, walk_step: int, stance_foot, config,
                       sample_offset_ns, position, velocity, effort, base_pose, base_rate) -> None:
    """Write the rows ``idx`` of a swing phase (:func:`sample_indices`) into the given arrays.

    What :func:`step_motion` returns, written in place: the simulator node passes views into the
    bytes of the message it publishes. ``sample_offset_ns`` (M,) int64 gets each row's time from
    the impact [ns, rounded]; ``position``, ``velocity``, ``effort`` (M, 4) float64 the joints in
    the order of :data:`JOINTS`; ``base_pose`` and ``base_rate`` (M, 3) float64 the planar base
    pose in odom and its rate. Every array must be C-contiguous and hold exactly M rows.
    """
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    m = idx.size
    for name, a, cols in (("sample_offset_ns", sample_offset_ns, None), ("position", position, 4),
                          ("velocity", velocity, 4), ("effort", effort, 4), ("base_pose", base_pose, 3),
                          ("base_rate", base_rate, 3)):
        shape = (m,) if cols is None else (m, cols)
        if a.shape != shape or not a.flags.c_contiguous or not a.flags.writeable:
            raise ValueError(f"{name} must be a writable C-contiguous array of shape {shape}, "
                             f"got {a.shape}")
    p = _params(config)
    foot = np.asarray(stance_foot, dtype=float).reshape(2)
    _kernels().swing_samples(
        np.ascontiguousarray(trajectory["t"], dtype=float),
        np.ascontiguousarray(trajectory["q"], dtype=float), np.ascontiguousarray(trajectory["dq"], dtype=float),
        np.ascontiguousarray(trajectory["u"], dtype=float), idx, stance_leg(walk_step) == "left",
        float(p["L_tibia"]), float(p["L_femur"]), float(foot[0]), float(foot[1]),
        sample_offset_ns, position, velocity, effort, base_pose, base_rate)


@functools.cache
def _kernels():
    """:func:`_sample_rows` and :func:`_swing_samples` compiled, as ``sample_rows`` and
    ``swing_samples`` (numba is imported on first use: the recorder never needs it)."""
    import types

    import numba as nb

    return types.SimpleNamespace(sample_rows=nb.njit(cache=True)(_sample_rows),
                                 swing_samples=nb.njit(cache=True)(_swing_samples))


def _swing_samples(t, q, dq, u, idx, left_stance, l_tibia, l_femur, foot_x, foot_z, off, pos, vel, eff, base,
                   rate):
    """Rows ``idx`` of a swing phase as :func:`joint_arrays`, :func:`base_pose` and the base's rate
    give them, in one compiled pass (the simulator node samples every step: ~0.15 ms in numpy),
    written into off (M,) [ns from the impact], position, velocity, effort (M, 4) in the order of
    :data:`JOINTS`, base (M, 3) and its rate (M, 3)."""
    m = idx.size
    order = np.array([0, 1, 2, 3]) if left_stance else np.array([1, 0, 3, 2])
    for r in range(m):
        i = idx[r]
        off[r] = np.int64(np.rint(t[i] * 1e9))
        for j in range(4):
            k = order[j]
            pos[r, j] = q[i, k]
            vel[r, j] = dq[i, k]
            eff[r, j] = u[i, k]
        for j in range(2):  # hips: q - pi wrapped to (-pi, pi], as _wrap
            pos[r, j] = np.pi - np.mod(np.pi - (pos[r, j] - np.pi), 2.0 * np.pi)
        th_t = q[i, 0] + q[i, 2] + q[i, 4]
        th_f = q[i, 0] + q[i, 4]
        dth_t = dq[i, 0] + dq[i, 2] + dq[i, 4]
        dth_f = dq[i, 0] + dq[i, 4]
        # hip = foot - L_tibia e(th_t) - L_femur e(th_f), e(th) = (-sin th, cos th)
        base[r, 0] = foot_x - l_tibia * -math.sin(th_t) - l_femur * -math.sin(th_f)
        base[r, 1] = foot_z - l_tibia * math.cos(th_t) - l_femur * math.cos(th_f)
        base[r, 2] = q[i, 4]
        # its rate: d/dt e(th) = (-cos th, -sin th) dth
        rate[r, 0] = -l_tibia * (-math.cos(th_t) * dth_t) - l_femur * (-math.cos(th_f) * dth_f)
        rate[r, 1] = -l_tibia * (-math.sin(th_t) * dth_t) - l_femur * (-math.sin(th_f) * dth_f)
        rate[r, 2] = dq[i, 4]


class Odometry:
    """Where the stance foot is in odom, step after step (the footholds of the walk).

    A walk starts with the pre-impact stance foot at ``origin``; each impact puts the new stance
    foot where the swing foot of the pre-impact state was. A new walk (after a fall) starts at the
    last stance foot, so the walks follow each other along +x instead of overlapping.
    ``footholds`` keeps the last ``keep`` of them (x, z) [m], oldest first: the simulator takes
    one a step for as long as it runs, so the memory stays bounded (the markers' ground strip,
    :func:`terrain_lines`, shows 40).
    """

    def __init__(self, config=None, origin=(0.0, 0.0), keep: int = 40):
        self.config = config
        self.foot = np.asarray(origin, dtype=float).reshape(2).copy()
        self.footholds = collections.deque([self.foot.copy()], maxlen=int(keep))

    def impact(self, pre_impact_state) -> np.ndarray:
        """The impact of a pre-impact state: returns the new stance foot (x, z) [m]."""
        q = np.asarray(pre_impact_state, dtype=float)[:5]
        self.foot = self.foot + _swing_foot_offset_1(q.tolist(), _params(self.config))
        self.footholds.append(self.foot.copy())
        return self.foot.copy()

    def new_walk(self) -> None:
        """A new walk starts from its initial state at the current stance foot."""
        self.footholds.append(self.foot.copy())


def terrain_lines(footholds, slope_ahead_rad: float | None = None, ahead_m: float = 1.0,
                  keep: int = 40):
    """Ground profile for the markers: the polyline through the last ``keep`` footholds (x, z) and,
    when the coming slope is known, the segment of length ``ahead_m`` from the last foothold at
    that slope (positive uphill in +x). Returns (walked (N, 2), ahead (2, 2) or None)."""
    f = np.asarray(footholds, dtype=float).reshape(-1, 2)[-int(keep):]
    ahead = None
    if slope_ahead_rad is not None and f.size:
        a = float(slope_ahead_rad)
        ahead = np.stack([f[-1], f[-1] + ahead_m * np.array([math.cos(a), math.sin(a)])])
    return f, ahead


def _inertial(mass, com_z, iyy) -> str:
    small = 1e-4 * max(mass, 1e-3)
    return (f'    <inertial>\n      <origin xyz="0 0 {com_z:.12g}" rpy="0 0 0"/>\n      <mass value="{mass:.12g}"/>\n'
            f'      <inertia ixx="{iyy:.12g}" ixy="0" ixz="0" iyy="{iyy:.12g}" iyz="0" izz="{small:.12g}"/>\n'
            f'    </inertial>\n')


def _visual(length, sign, radius, material, rgba) -> str:
    return (f'    <visual>\n      <origin xyz="0 0 {sign * length / 2:.12g}" rpy="0 0 0"/>\n'
            f'      <geometry><cylinder radius="{radius:.12g}" length="{length:.12g}"/></geometry>\n'
            f'      <material name="{material}"><color rgba="{rgba}"/></material>\n'
            f'    </visual>\n')


def urdf_xml(config=None, name: str = ROBOT_NAME) -> str:
    """Return the URDF of the five-link biped generated from the model's parameters.

    Lengths, masses, COM offsets and inertias are those the step map uses (:func:`link_parameters`),
    so a changed or identified parameter set is what a viewer shows. The out-of-plane inertias are
    nominal (the model is planar; only iyy is physical).

    Parameters
    ----------
    config : metastable.config.ModelConfig, optional
        The model (default ``DEFAULT_CONFIG``); metres, kilograms, kg m^2.
    name : str
        The robot's name in the URDF.

    Returns
    -------
    str
        URDF XML: base_link (torso), {left,right}_{thigh,shin,sole}, revolute hips and knees.

    """
    p = _params(config)
    Lt, Lf, LT = float(p["L_tibia"]), float(p["L_femur"]), float(p["L_torso"])
    colours = {"left": "0.20 0.45 0.85 1", "right": "0.85 0.40 0.20 1"}
    parts = [f'<?xml version="1.0"?>\n<robot name="{escape(name)}">\n',
             f'  <link name="{BASE_FRAME}">\n', _inertial(float(p["m_torso"]), float(p["c_torso"]), float(p["I_torso"])),
             _visual(LT, +1, 0.04, "torso", "0.6 0.6 0.6 1"), '  </link>\n']
    for leg in LEGS:
        c = colours[leg]
        parts += [f'  <link name="{leg}_thigh">\n', _inertial(float(p["m_femur"]), -float(p["c_femur"]), float(p["I_femur"])),
                  _visual(Lf, -1, 0.03, leg, c), '  </link>\n',
                  f'  <link name="{leg}_shin">\n', _inertial(float(p["m_tibia"]), -float(p["c_tibia"]), float(p["I_tibia"])),
                  _visual(Lt, -1, 0.025, leg, c), '  </link>\n',
                  f'  <link name="{leg}_sole"/>\n']
        for joint, parent, child, z in ((f"{leg}_hip", BASE_FRAME, f"{leg}_thigh", 0.0),
                                        (f"{leg}_knee", f"{leg}_thigh", f"{leg}_shin", -Lf)):
            parts.append(f'  <joint name="{joint}" type="revolute">\n    <parent link="{parent}"/>\n'
                         f'    <child link="{child}"/>\n    <origin xyz="0 0 {z:.12g}" rpy="0 0 0"/>\n'
                         f'    <axis xyz="0 -1 0"/>\n'
                         f'    <limit lower="{-math.pi:.12g}" upper="{math.pi:.12g}" effort="1000" velocity="100"/>\n'
                         f'  </joint>\n')
        parts.append(f'  <joint name="{leg}_sole_joint" type="fixed">\n    <parent link="{leg}_shin"/>\n'
                     f'    <child link="{leg}_sole"/>\n    <origin xyz="0 0 {-Lt:.12g}" rpy="0 0 0"/>\n  </joint>\n')
    parts.append("</robot>\n")
    return "".join(parts)


def parse_urdf_chain(xml: str) -> dict:
    """Joints of a URDF: name -> dict(type, parent, child, xyz (3,), axis (3,)). For tests/renders."""
    import xml.etree.ElementTree as ET
    root = ET.fromstring(xml)
    out = {}
    for j in root.findall("joint"):
        o = j.find("origin")
        a = j.find("axis")
        out[j.get("name")] = {
            "type": j.get("type"), "parent": j.find("parent").get("link"), "child": j.find("child").get("link"),
            "xyz": np.array([float(v) for v in (o.get("xyz") if o is not None else "0 0 0").split()]),
            "axis": np.array([float(v) for v in (a.get("xyz") if a is not None else "1 0 0").split()])}
    return out
