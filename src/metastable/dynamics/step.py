"""Full-model step map x[n+1] = h(x[n], gamma[n], zeta[n]) (paper eq. 17, SPEC.md section 3).

One step: impact Delta on the pre-impact state x[n] with its validity checks, relabelling, then
single support under controller zeta[n] on the ground of slope gamma[n] through the new stance
foot until the swing foot next crosses the ground downwards in front of the stance foot; the state
there, just before impact, is x[n+1].

Ground. In front of the stance foot (world x >= 0) the ground is the line of slope gamma[n]; behind
it, the line the previous step walked on, i.e. the line through both feet of x[n] (the feet of a
pre-impact state are both on the ground). Heights are measured along the normal of that line.

Integration. The controller is sampled every ``control_dt`` and its torques held; between control
updates the dynamics are smooth and integrated by classic RK4 with ``substeps`` steps per period.
The reference switch (theta_1 = pi) and the impact (swing-foot height = 0) are located by
Illinois regula falsi on the RK4 step length from the last step, to ~1e-14 s, and the controller is
re-evaluated at the switch instant. Stance-foot friction (validity condition 1) is checked at the
start of every integrator step (1 ms by default; SPEC.md notes violations lasting 3-4 ms).

Kernels, split the way the hybrid model is:

- impact (eqs. 3-4, validity conditions 2-4 and the posture at the impact): :func:`_impact`;
- swing integration (eqs. 1-2 under the controller of eqs. 6-13): :func:`_rk4_stages` after the
  shared dynamics and the controller of :func:`_run_lanes`;
- switch and guard location (eq. 13's theta_1 = pi, the swing-foot height): :func:`_locate`;
- checks during the swing (validity conditions 1, 5, 6, posture, time limit):
  :func:`_stance_friction`, :func:`_contacts`, :func:`_posture_code`, :func:`_take_step`, and the
  end of the step at the impact, :func:`_end_at_impact`;
- recording of the swing phase: :func:`_keep_row` (the sampling grid), :func:`_record_sample`, :func:`_record_impact`.

:func:`_run_lanes` drives them for a range of steps, integrating up to :data:`LANES` walkers in
lockstep (see the lane kernels of :mod:`metastable.model`): a lane whose step ends takes the next
step of the range. Every walker goes through exactly the arithmetic it would alone, so the results
do not depend on the lanes, the batch or the thread count, bit for bit
(tests/test_step_kernels.py checks them against the kernel before this structure).

Failure reasons (validity conditions of SPEC.md section 5), codes index :data:`FAILURE_REASONS`.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np

from metastable import _validate
from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.dynamics.control import GAINS, REFERENCES_RAD, control_lanes, in_phase_one, sliding_work, validate_controller
from metastable.dynamics.model import (P_FOOT2, P_HIP, abs_to_q, accel_lanes, dynamics_lanes, impact_abs_into, model_arrays, point_position,
                    point_position_lane, q_to_abs, relabel_abs, stance_force_lane, torque_to_abs_lane, trig_lanes)

FAILURE_REASONS = (
    "ok",
    "stance_slip",         # 1: |F_t| >= mu F_n at the stance foot during single support
    "stance_liftoff",      # 2: F_n <= 0 at the stance foot
    "impact_friction",     # 3: impact impulse outside the friction cone (or pulling)
    "no_liftoff",          # 4: former stance foot does not lift off after impact
    "swing_foot_behind",   # 5: swing foot not in front of the stance foot at impact
    "body_contact",        # 6: a knee, the hip or the torso top touches the ground
    "scuffing",            # 7: swing foot below the ground behind the stance foot / before lift-off
    "timeout",             # 8: no impact within max_step_time
    "non_finite",          # 9: non-finite state
    "knee_hyperextension",  # 10: a knee (q3, q4) beyond straight by more than knee_hyperextension_deg
    "hip_range",           # 11: a relative hip angle (q1, q2) outside hip_range_deg
    "torso_fall",          # 12: torso further than torso_limit_deg from upright
    "hip_low",             # 13: hip lower than hip_min_height_m above the ground
)
OK, STANCE_SLIP, STANCE_LIFTOFF, IMPACT_FRICTION, NO_LIFTOFF, SWING_FOOT_BEHIND, BODY_CONTACT, \
    SCUFFING, TIMEOUT, NON_FINITE, KNEE_HYPEREXTENSION, HIP_RANGE, TORSO_FALL, HIP_LOW = range(len(FAILURE_REASONS))
POSTURE_REASONS = ("knee_hyperextension", "hip_range", "torso_fall", "hip_low")

_SCUFF_TOL = 1e-12    # m: the lifting foot starts exactly on the ground line
_SAMPLE_TOL = 1e-13   # s: a control sample is reached at t >= next_sample - _SAMPLE_TOL
# numpy integers, not Python ints: numba would compile a function once per literal int argument
_SWITCH, _GUARD = np.int64(0), np.int64(1)  # event functions of _locate
_ZERO = np.int64(0)   # counters and the first lane start from it, for the same reason
_RUNNING = -1         # lane status while its step is under way (else the step's failure code)
_IMPACT = -2          # the swing foot crossed the front ground in this integrator step

LANES = 16
"""Walkers integrated in lockstep by one thread of :func:`step_batch`."""

StepOptions = namedtuple("StepOptions", [
    "mu",                # friction coefficient (stance foot and impact impulse)
    "torque_limit",      # N m
    "control_dt",        # s, controller sampling period
    "substeps",          # int, RK4 steps per control period
    "max_step_time",     # s
    "phase_rule",        # int, 0 = "walking", 1 = "literal" (eq. 13)
    "saturate",          # bool, clip the torques
    "impact_next",       # bool, impact checks on the next step's ground instead of the struck one
    "check_friction",    # bool, validity condition 1 during the swing
    "implicit_dt",       # s, hold period of the implicit sliding law (0 = explicit)
    "knee_limit",        # rad, knee hyperextension limit
    "hip_min",           # rad, relative hip angle range
    "hip_max",           # rad
    "torso_limit",       # rad, |q5| limit
    "hip_min_height",    # m, 0 = unchecked
])
"""Options of the step kernels, typed (float, int and bool fields), from :func:`step_options`."""


def step_options(config: ModelConfig) -> StepOptions:
    """The :class:`StepOptions` of a model configuration.

    Parameters
    ----------
    config : ModelConfig

    Returns
    -------
    StepOptions
        Angles in radians, times in seconds, the torque limit in N m, the hip height in m; the
        choices of SPEC.md sections 5-7 as ints and bools.
    """
    return StepOptions(
        mu=float(config.mu), torque_limit=float(config.torque_limit), control_dt=float(config.control_dt),
        substeps=int(config.substeps), max_step_time=float(config.max_step_time),
        phase_rule=0 if config.phase_rule == "walking" else 1, saturate=config.saturation == "clip",
        impact_next=config.impact_ground != "struck", check_friction=config.friction_check == "dense",
        implicit_dt=float(config.control_dt) if config.sliding_law == "implicit" else 0.0,
        knee_limit=math.radians(config.knee_hyperextension_deg), hip_min=math.radians(config.hip_range_deg[0]),
        hip_max=math.radians(config.hip_range_deg[1]), torso_limit=math.radians(config.torso_limit_deg),
        hip_min_height=float(config.hip_min_height_m))


Lanes = namedtuple("Lanes", [
    # each lane's walker: absolute angles [rad] and rates [rad/s] (5, W), their cos/sin,
    # the held torques u (4, W) [N m] and tau_abs (5, W) [N m]
    "th", "dth", "c", "s", "u", "tau",
    # RK4: stage states and their cos/sin (scratch), stage rates v1..v3 and accelerations a0..a3
    # (a0 at the start of the step), the end state and its cos/sin
    "tmp_th", "tmp_c", "tmp_s", "v1", "v2", "v3", "a0", "a1", "a2", "a3", "new_th", "new_dth", "new_c", "new_s",
    # dynamics (5, 5, W) lower triangles of D_abs and its Cholesky factor, h_abs (5, W)
    "D", "L", "h",
    # per lane (W,): time in the swing [s], step length of the current integrator step [s], next
    # control sample [s] and its index, reference set 1 in force, controller index, step index
    # in the batch, ground (sin, cos) in front and behind, controller due, status
    "t", "hs", "next_sample", "sample", "phase1", "z", "job", "sf", "cf", "sb", "cb", "need_control", "status",
    # lanes due for a control update (W,), the sliding laws' work arrays; scratch for one walker:
    # rows of five (12, 5), of two (2, 2), the impact's 9x9 system and right-hand side, a 5x5
    # matrix, a post-impact state (10)
    "due", "sliding", "w5", "w2", "A9", "r9", "D55", "post10",
])
"""Work arrays of :func:`_run_lanes` for W lanes (struct of arrays, lane index last)."""


@nb.njit(cache=True)
def _new_lanes(W):
    """Zeroed :class:`Lanes` for W walkers.

    Parameters
    ----------
    W : int
        Number of lanes.

    Returns
    -------
    Lanes
    """
    f = np.zeros
    return Lanes(f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((4, W)), f((5, W)),
                 f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((5, W)),
                 f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((5, W)), f((5, W)),
                 f((5, 5, W)), f((5, 5, W)), f((5, W)),
                 f(W), f(W), f(W), np.zeros(W, np.int64), np.zeros(W, np.bool_), np.zeros(W, np.int64),
                 np.zeros(W, np.int64), f(W), f(W), f(W), f(W), np.zeros(W, np.bool_), np.zeros(W, np.int64),
                 np.zeros(W, np.int64), sliding_work(4 * W), f((12, 5)), f((2, 2)), f((9, 9)), f(9), f((5, 5)),
                 f(10))


Recorder = namedtuple("Recorder", ["t", "x", "ddq", "u", "grf", "grid"])
"""Swing-phase samples: t (n,) [s from the impact], x (n, 10) state, ddq (n, 5) [rad/s^2],
u (n, 4) [N m], grf (n, 2) stance-foot force (world x, y) [N]; zero rows = not recorded.
grid (2,) = [period, half window] [s]: with period > 0 only the rows within the half window of
a multiple of the period are kept (and the impact row), see :func:`record_grid`; period 0 = every
row."""


def record_grid(rate_hz: float, config: ModelConfig) -> tuple[float, float]:
    """The recording grid of a swing phase that will be sampled at ``rate_hz`` (Recorder.grid).

    A sampler at ``rate_hz`` (:func:`metastable.viewer.robot.sample_indices`) takes, for each grid
    point g = i / rate, the recorded row nearest to g. Consecutive rows are at most one integrator
    step h = control_dt / substeps apart (every integrator step starts with a row), so the nearest
    row, and both rows of a tie, lie within h / 2 of g: keeping only the rows within h / 2 of a grid
    point (and the impact row, the last one, which also bounds the grid) leaves the sampler's
    choice unchanged, row for row, at about a fifth of the rows at 100 Hz.

    Parameters
    ----------
    rate_hz : float
        Sampling rate in sim time [Hz], > 0.
    config : ModelConfig

    Returns
    -------
    (float, float)
        Grid period 1 / rate_hz [s] and the half window h / 2 plus 1 ns of slack [s].
    """
    rate = float(rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"trajectory_rate_hz must be a positive finite rate [Hz], got {rate_hz!r}")
    return 1.0 / rate, 0.5 * config.control_dt / config.substeps + 1e-9


def record_capacity(config: ModelConfig) -> int:
    """Rows needed to record one swing phase sample by sample.

    Parameters
    ----------
    config : ModelConfig

    Returns
    -------
    int
        max_step_time / integrator step, plus a margin for the located events and the impact row.
    """
    return int(config.max_step_time / (config.control_dt / config.substeps)) + 64


# ----------------------------------------------------------------------------- checks

@nb.njit(cache=True, inline="always")
def _ground_height(px, py, sf, cf, sb, cb):
    """Height of a point above the piecewise ground (SPEC.md section 3).

    Parameters
    ----------
    px, py : float
        Point relative to the stance foot [m].
    sf, cf : float
        sin and cos of the slope gamma of the ground in front of the stance foot (px >= 0).
    sb, cb : float
        sin and cos of the slope of the line walked on before, behind it.

    Returns
    -------
    float
        n . p [m] with n = (-sin, cos) the normal of the ground under the point.
    """
    if px >= 0.0:
        return -sf * px + cf * py
    return -sb * px + cb * py


@nb.njit(cache=True, inline="always")
def _posture_code(th, c, s, l, opts, pv, sf, cf, sb, cb):
    """Posture and joint-range validity (issue V) of lane l's configuration.

    Parameters
    ----------
    th, c, s : (5, W) arrays
        Absolute link angles [rad] (model.py's internal order) and their cos/sin.
    l : int
        Lane.
    opts : StepOptions
        knee_limit, hip_min, hip_max, torso_limit [rad]; hip_min_height [m] (0 = unchecked).
    pv : packed model parameters (:func:`metastable.model.model_arrays`).
    sf, cf, sb, cb : float
        The ground in front of and behind the stance foot (:func:`_ground_height`).

    Returns
    -------
    int
        0 when valid, else KNEE_HYPEREXTENSION (q3 or q4 > knee_limit), HIP_RANGE (q1 or q2 outside
        [hip_min, hip_max]), TORSO_FALL (|q5| > torso_limit) or HIP_LOW (hip below hip_min_height).
    """
    knee_lim = opts.knee_limit
    # q3 = theta_t1 - theta_1 (stance knee), q4 = theta_t2 - theta_2 (swing knee)
    if th[0, l] - th[1, l] > knee_lim or th[4, l] - th[3, l] > knee_lim:
        return KNEE_HYPEREXTENSION
    q1 = th[1, l] - th[2, l]
    q2 = th[3, l] - th[2, l]
    if q1 < opts.hip_min or q1 > opts.hip_max or q2 < opts.hip_min or q2 > opts.hip_max:
        return HIP_RANGE
    if abs(th[2, l]) > opts.torso_limit:
        return TORSO_FALL
    if opts.hip_min_height > 0.0:
        px, py = point_position_lane(c, s, l, pv, P_HIP)
        if _ground_height(px, py, sf, cf, sb, cb) < opts.hip_min_height:
            return HIP_LOW
    return 0


@nb.njit(cache=True, inline="always")
def _stance_friction(w, l, pv, opts):
    """Validity condition 1 at the start of lane l's integrator step (eq. 5, SPEC.md section 5).

    Parameters
    ----------
    w : Lanes
        The lane's state (c, s, dth) and its accelerations a0 at the start of the step.
    l : int
        Lane.
    pv : packed model parameters.
    opts : StepOptions
        mu and check_friction.

    Returns
    -------
    code : int
        STANCE_LIFTOFF when F_n <= 0, STANCE_SLIP when |F_t| >= mu F_n, else OK (also when the check
        is off).
    grf_x, grf_y : float
        The stance-foot force F = M_tot (p_com'' + g y) [N], world axes; F_n = n.F and F_t = t.F on
        the front ground.
    """
    grf_x, grf_y = stance_force_lane(w.c, w.s, w.dth, w.a0, l, pv)
    sf = w.sf[l]
    cf = w.cf[l]
    f_n = -sf * grf_x + cf * grf_y
    f_t = cf * grf_x + sf * grf_y
    if opts.check_friction:
        if not f_n > 0.0:
            return STANCE_LIFTOFF, grf_x, grf_y
        if not abs(f_t) < opts.mu * f_n:
            return STANCE_SLIP, grf_x, grf_y
    return OK, grf_x, grf_y


# ----------------------------------------------------------------------------- impact

@nb.njit(cache=True, _nrt=False)
def _impact(x_pre, slope, pv, opts, w, l, post):
    """Impact map and relabelling (eqs. 3-4) of a pre-impact state, into lane l.

    Parameters
    ----------
    x_pre : (10,) array
        Pre-impact state x[n] = [q1..q5 rad, dq1..dq5 rad/s].
    slope : float
        Slope gamma[n] of the coming step's ground [rad].
    pv : packed model parameters.
    opts : StepOptions
    w : Lanes
        On success lane l holds the post-impact, relabelled state (angles, rates, their cos/sin) and
        the grounds: in front (sf, cf) = (sin, cos) gamma, behind the line through both feet of x_pre.
    l : int
        Lane.
    post : (10,) array
        Out: the post-impact state x+ in q coordinates, NaN unless the impact is valid.

    Returns
    -------
    int
        NON_FINITE; SWING_FOOT_BEHIND (validity condition 4); a posture code at the impact (both feet
        on the struck ground); IMPACT_FRICTION (condition 2: the impulse outside the friction cone of
        the ground of ``impact_ground``); NO_LIFTOFF (condition 3); or OK. The rigid impact itself is
        :func:`metastable.model.impact_abs_into` (SPEC.md section 4).
    """
    for i in range(10):
        post[i] = np.nan
    for i in range(10):
        if not math.isfinite(x_pre[i]):
            return NON_FINITE
    th = w.w5[0]
    dth = w.w5[1]
    q_to_abs(x_pre[:5], th)
    q_to_abs(x_pre[5:], dth)
    fx, fy = point_position(th, pv, P_FOOT2)
    if not fx > 0.0:
        return SWING_FOOT_BEHIND
    slope_struck = math.atan2(fy, fx)
    # posture at the impact (both feet on the struck ground line)
    for i in range(5):
        w.th[i, l] = th[i]
    trig_lanes(w.th, w.c, w.s, l, l + 1)
    ss = math.sin(slope_struck)
    cs = math.cos(slope_struck)
    code = _posture_code(w.th, w.c, w.s, l, opts, pv, ss, cs, ss, cs)
    if code != 0:
        return code
    g_imp = slope if opts.impact_next else slope_struck
    dth_plus = w.w5[2]
    fv = w.w2[0]
    imp = w.w2[1]
    impact_abs_into(th, dth, pv, w.A9, w.r9, w.D55, w.w5[3], w.w5[4], w.w5[5], dth_plus, fv, imp)
    i_n = -math.sin(g_imp) * imp[0] + math.cos(g_imp) * imp[1]
    i_t = math.cos(g_imp) * imp[0] + math.sin(g_imp) * imp[1]
    if not (i_n > 0.0 and abs(i_t) < opts.mu * i_n):
        return IMPACT_FRICTION
    v_n = -math.sin(slope_struck) * fv[0] + math.cos(slope_struck) * fv[1]
    if not v_n > 0.0:
        return NO_LIFTOFF
    # relabel (eq. 4)
    th_m = w.w5[6]
    for i in range(5):
        th_m[i] = th[i]
    relabel_abs(th_m, th)
    relabel_abs(dth_plus, dth)
    q = w.w5[7]
    abs_to_q(th, q)
    for i in range(5):
        post[i] = q[i]
    abs_to_q(dth, q)
    for i in range(5):
        post[5 + i] = q[i]
    for i in range(10):
        if not math.isfinite(post[i]):
            return NON_FINITE
    for i in range(5):
        w.th[i, l] = th[i]
        w.dth[i, l] = dth[i]
    trig_lanes(w.th, w.c, w.s, l, l + 1)
    w.sf[l] = math.sin(slope)
    w.cf[l] = math.cos(slope)
    w.sb[l] = ss
    w.cb[l] = cs
    return OK


# ----------------------------------------------------------------------------- swing integration

@nb.njit(cache=True, _nrt=False, inline="always")
def _rk4_stage(th, dth, hs, tau, v_prev, a_prev, half, tmp_th, tmp_c, tmp_s, D, L, h, pv, v_out, a_out, l0, l1):
    """One RK4 stage of eq. (2) for lanes l0..l1-1.

    Parameters
    ----------
    th, dth : (5, W) arrays
        State at the start of the step [rad, rad/s].
    hs : (W,) array
        Step length of each lane [s].
    tau : (5, W) array
        Generalised forces held over the step [N m].
    v_prev, a_prev : (5, W) arrays
        The previous stage's rates [rad/s] and accelerations [rad/s^2].
    half : bool
        Stage state at hs/2 (stages 2 and 3) or at hs (stage 4).
    tmp_th, tmp_c, tmp_s, D, L, h : arrays
        Scratch: the stage state's angles and their cos/sin, the dynamics.
    pv : packed model parameters.
    v_out, a_out : (5, W) arrays
        Out: this stage's rates v = dth + c a_prev [rad/s] and accelerations of eq. (1) [rad/s^2].
    l0, l1 : int
        Lanes l0..l1-1.
    """
    for i in range(5):
        for l in range(l0, l1):
            c = 0.5 * hs[l] if half else hs[l]
            tmp_th[i, l] = th[i, l] + c * v_prev[i, l]
            v_out[i, l] = dth[i, l] + c * a_prev[i, l]
    trig_lanes(tmp_th, tmp_c, tmp_s, l0, l1)
    dynamics_lanes(tmp_c, tmp_s, v_out, pv, D, h, l0, l1)
    accel_lanes(D, L, h, tau, a_out, l0, l1)


@nb.njit(cache=True, _nrt=False, inline="always")
def _rk4_stages(w, pv, l0, l1):
    """Classic RK4 step of the single-support dynamics x' = f(x) + g(x) u (eq. 2), torques held.

    Parameters
    ----------
    w : Lanes
        From (th, dth) [rad, rad/s] over hs [s] with tau [N m] held, the accelerations at the start of
        the step already in a0 [rad/s^2]; writes stages 2-4 (v1..v3, a1..a3) and the end state
        new_th, new_dth with its cos/sin new_c, new_s.
    pv : packed model parameters.
    l0, l1 : int
        Lanes l0..l1-1.

    Notes
    -----
    Stage 1 is not recomputed: the driver evaluates it with the dynamics it shares with the
    controller, and event location, which repeats the step with other lengths from the same state,
    reuses it.
    """
    for stage in range(3):
        if stage == 0:
            v_prev, a_prev, v_out, a_out = w.dth, w.a0, w.v1, w.a1
        elif stage == 1:
            v_prev, a_prev, v_out, a_out = w.v1, w.a1, w.v2, w.a2
        else:
            v_prev, a_prev, v_out, a_out = w.v2, w.a2, w.v3, w.a3
        _rk4_stage(w.th, w.dth, w.hs, w.tau, v_prev, a_prev, stage < 2, w.tmp_th, w.tmp_c, w.tmp_s, w.D, w.L, w.h,
                   pv, v_out, a_out, l0, l1)
    for i in range(5):
        for l in range(l0, l1):
            h6 = w.hs[l] / 6.0
            w.new_th[i, l] = w.th[i, l] + h6 * (w.dth[i, l] + 2.0 * w.v1[i, l] + 2.0 * w.v2[i, l] + w.v3[i, l])
            w.new_dth[i, l] = w.dth[i, l] + h6 * (w.a0[i, l] + 2.0 * w.a1[i, l] + 2.0 * w.a2[i, l] + w.a3[i, l])
    trig_lanes(w.new_th, w.new_c, w.new_s, l0, l1)


# ----------------------------------------------------------------------------- event location

@nb.njit(cache=True, inline="always")
def _event_value(kind, th, c, s, l, pv, sf, cf):
    """Event functions of the hybrid model for lane l.

    Parameters
    ----------
    kind : int
        _SWITCH: theta_1 - pi [rad], the reference switch of eq. (13); _GUARD: the swing-foot height
        above the front ground [m], the impact guard (SPEC.md section 3).
    th, c, s : (5, W) arrays
        Absolute angles [rad] and their cos/sin.
    l : int
        Lane.
    pv : packed model parameters.
    sf, cf : float
        sin and cos of the front slope.

    Returns
    -------
    float
    """
    if kind == _SWITCH:
        return th[1, l] - math.pi
    x, y = point_position_lane(c, s, l, pv, P_FOOT2)
    return -sf * x + cf * y


@nb.njit(cache=True, _nrt=False)
def _locate(kind, w, l, pv):
    """The instant in lane l's integrator step at which an event function crosses zero.

    Parameters
    ----------
    kind : int
        _SWITCH or _GUARD (:func:`_event_value`).
    w : Lanes
        Lane l holds the state at the start of the step, its stage-1 accelerations a0 and, in
        new_*, the step of full length hs[l]. Out: new_* holds the state at the crossing (on the far
        side) and hs[l] its step length.
    l : int
        Lane.
    pv : packed model parameters.

    Returns
    -------
    float
        The step length s in (0, hs] to the crossing [s].

    Notes
    -----
    Illinois regula falsi on the RK4 step length, to 1e-14 s. The full-length step and stage 1 are
    reused, not recomputed, and the last step is not repeated when the bracket ends on it.
    """
    sf = w.sf[l]
    cf = w.cf[l]
    a = 0.0
    fa = _event_value(kind, w.th, w.c, w.s, l, pv, sf, cf)
    b = w.hs[l]
    fb = _event_value(kind, w.new_th, w.new_c, w.new_s, l, pv, sf, cf)
    at = b      # the step length of the state held in w.new_*
    side = 0
    for _ in range(200):
        if fb == fa:
            break
        c = (a * fb - b * fa) / (fb - fa)
        if not (c > a and c < b):
            c = 0.5 * (a + b)
        w.hs[l] = c
        _rk4_stages(w, pv, l, l + 1)
        at = c
        fc = _event_value(kind, w.new_th, w.new_c, w.new_s, l, pv, sf, cf)
        if fc == 0.0:
            a = c
            b = c
            break
        if (fc > 0) == (fb > 0):
            b = c
            fb = fc
            if side == -1:
                fa *= 0.5
            side = -1
        else:
            a = c
            fa = fc
            if side == 1:
                fb *= 0.5
            side = 1
        if b - a < 1e-14:
            break
    w.hs[l] = b
    if at != b:
        _rk4_stages(w, pv, l, l + 1)
    return b


# ----------------------------------------------------------------------------- recording

@nb.njit(cache=True, inline="always")
def _keep_row(grid, t):
    """Whether a row at time t [s] is recorded under Recorder.grid (:func:`record_grid`).

    Checked before the call of :func:`_record_sample`, whose arguments (the lanes) cost more to
    pass than this test.
    """
    period = grid[0]
    return period <= 0.0 or abs(t - period * math.floor(t / period + 0.5)) <= grid[1]


@nb.njit(cache=True, _nrt=False)
def _record_sample(rec, n, t, w, l, grf_x, grf_y):
    """Record one swing-phase sample of lane l.

    Parameters
    ----------
    rec : Recorder
    n : int
        Row to write; rows beyond the capacity are dropped.
    t : float
        Time since the impact [s].
    w : Lanes
        Lane l's state at t, its accelerations a0 and its torques u.
    l : int
        Lane.
    grf_x, grf_y : float
        Stance-foot force [N].

    Returns
    -------
    int
        The next row.
    """
    if n >= rec.t.shape[0]:
        return n
    rec.t[n] = t
    q = w.w5[8]
    th = w.w5[9]
    for i in range(5):
        th[i] = w.th[i, l]
    abs_to_q(th, q)
    for i in range(5):
        rec.x[n, i] = q[i]
        th[i] = w.dth[i, l]
    abs_to_q(th, q)
    for i in range(5):
        rec.x[n, 5 + i] = q[i]
        th[i] = w.a0[i, l]
    abs_to_q(th, q)
    for i in range(5):
        rec.ddq[n, i] = q[i]
    for i in range(4):
        rec.u[n, i] = w.u[i, l]
    rec.grf[n, 0] = grf_x
    rec.grf[n, 1] = grf_y
    return n + 1


@nb.njit(cache=True, _nrt=False)
def _record_impact(rec, n, t_imp, x_next, w, l, pv):
    """Record the last row of the swing phase: the pre-impact state x[n+1].

    Parameters
    ----------
    rec : Recorder
    n : int
        Row to write.
    t_imp : float
        Impact time since the last impact [s].
    x_next : (10,) array
        The pre-impact state in q coordinates.
    w : Lanes
        Lane l's state at the impact (new_*) and its held torques; lane l's RK4 scratch is used for
        the accelerations there (eq. 1) and the stance-foot force, with the arithmetic of
        :func:`metastable.model.accel_abs` and :func:`metastable.model.stance_force`.
    l : int
        Lane.
    pv : packed model parameters.

    Returns
    -------
    int
        The next row.
    """
    if n >= rec.t.shape[0]:
        return n
    rec.t[n] = t_imp
    for i in range(10):
        rec.x[n, i] = x_next[i]
    # accelerations at the impact state under the held torques (lane l's RK4 scratch is free now;
    # the same arithmetic as model.accel_abs and model.stance_force)
    dynamics_lanes(w.new_c, w.new_s, w.new_dth, pv, w.D, w.h, l, l + 1)
    accel_lanes(w.D, w.L, w.h, w.tau, w.a1, l, l + 1)
    q = w.w5[8]
    dd = w.w5[9]
    for i in range(5):
        dd[i] = w.a1[i, l]
    abs_to_q(dd, q)
    for i in range(5):
        rec.ddq[n, i] = q[i]
    for i in range(4):
        rec.u[n, i] = w.u[i, l]
    gx, gy = stance_force_lane(w.new_c, w.new_s, w.new_dth, w.a1, l, pv)
    rec.grf[n, 0] = gx
    rec.grf[n, 1] = gy
    return n + 1


# ----------------------------------------------------------------------------- one integrator step's checks
#
# The checks run for every lane after every integrator step. They call no compiled function that
# takes arrays (numba would then count references to every array of the lanes at each call, which
# costs more than the checks); the rare work (event location, the impact's end, recording) is
# called from the driver, :func:`_run_lanes`.

@nb.njit(cache=True, inline="always")
def _contacts(w, l, pv):
    """Ground contacts at the end of lane l's integrator step (validity conditions 5, 6 and the guard).

    Parameters
    ----------
    w : Lanes
        Lane l's state at the start of the step (th, c, s) and at its end (new_c, new_s).
    l : int
        Lane.
    pv : packed model parameters.

    Returns
    -------
    code : int
        BODY_CONTACT when a knee, the hip or the torso top is at or below the ground; SCUFFING when
        the swing foot is below the ground behind the stance foot, or crosses the front ground while
        already on or below it at the start of the step; _IMPACT when it crosses the front ground
        downwards (the step ends there, :func:`_end_at_impact`); _RUNNING otherwise. Points are
        checked in the order of POINT_NAMES.
    duration : float
        Time of the failure [s] (0 when _RUNNING).
    """
    t = w.t[l]
    hs = w.hs[l]
    sf = w.sf[l]
    cf = w.cf[l]
    sb = w.sb[l]
    cb = w.cb[l]
    for pt in range(5):
        px, py = point_position_lane(w.new_c, w.new_s, l, pv, pt)
        hgt = _ground_height(px, py, sf, cf, sb, cb)
        if pt == P_FOOT2:
            if px > 0.0 and hgt <= 0.0:
                if _event_value(_GUARD, w.th, w.c, w.s, l, pv, sf, cf) <= 0.0:
                    return SCUFFING, t
                return _IMPACT, t
            if px <= 0.0 and hgt < -_SCUFF_TOL:
                return SCUFFING, t + hs
        elif hgt <= 0.0:
            return BODY_CONTACT, t + hs
    return _RUNNING, 0.0


@nb.njit(cache=True, _nrt=False)
def _end_at_impact(w, l, pv, opts, out_next, rec, n_rec):
    """The end of lane l's step at the impact located in its integrator step (:func:`_locate`).

    Parameters
    ----------
    w : Lanes
    l : int
        Lane.
    pv : packed model parameters.
    opts : StepOptions
    out_next : (10,) array
        Out: the pre-impact state x[n+1] (q coordinates); NaN again on a posture failure.
    rec : Recorder
        Records the impact row when it has rows.
    n_rec : int
        Rows recorded so far.

    Returns
    -------
    code : int
        NON_FINITE, a posture code at the impact, or OK.
    duration : float
        Impact time [s].
    step_length : float
        Distance between the feet at the impact [m] (0 on failure).
    n_rec : int
    """
    t_imp = w.t[l] + _locate(_GUARD, w, l, pv)
    q = w.w5[8]
    th = w.w5[9]
    for i in range(5):
        th[i] = w.new_th[i, l]
    abs_to_q(th, q)
    for i in range(5):
        out_next[i] = q[i]
        th[i] = w.new_dth[i, l]
    abs_to_q(th, q)
    for i in range(5):
        out_next[5 + i] = q[i]
    fx2, fy2 = point_position_lane(w.new_c, w.new_s, l, pv, P_FOOT2)
    for i in range(10):
        if not math.isfinite(out_next[i]):
            return NON_FINITE, t_imp, 0.0, n_rec
    code = _posture_code(w.new_th, w.new_c, w.new_s, l, opts, pv, w.sf[l], w.cf[l], w.sb[l], w.cb[l])
    if code != 0:
        for i in range(10):
            out_next[i] = np.nan
        return code, t_imp, 0.0, n_rec
    if rec.t.shape[0] > 0:
        n_rec = _record_impact(rec, n_rec, t_imp, out_next, w, l, pv)
    return OK, t_imp, math.sqrt(fx2 * fx2 + fy2 * fy2), n_rec


@nb.njit(cache=True, inline="always")
def _take_step(w, l, pv, opts, switched):
    """Take lane l's integrator step when the swing goes on.

    Parameters
    ----------
    w : Lanes
    l : int
        Lane.
    pv : packed model parameters.
    opts : StepOptions
    switched : bool
        The step was truncated at the reference switch.

    Returns
    -------
    code : int
        A posture code at the end of the step, TIMEOUT past max_step_time, else _RUNNING: the state
        and time advance and the next control update is due at the switch or at the next control
        sample.
    duration : float
        Time of the failure [s] (0 when _RUNNING).
    """
    t = w.t[l]
    hs = w.hs[l]
    code = _posture_code(w.new_th, w.new_c, w.new_s, l, opts, pv, w.sf[l], w.cf[l], w.sb[l], w.cb[l])
    if code != 0:
        return code, t + hs
    for i in range(5):
        w.th[i, l] = w.new_th[i, l]
        w.dth[i, l] = w.new_dth[i, l]
        w.c[i, l] = w.new_c[i, l]
        w.s[i, l] = w.new_s[i, l]
    t += hs
    w.t[l] = t
    if t > opts.max_step_time:
        return TIMEOUT, t
    if switched:
        w.phase1[l] = not w.phase1[l]
        w.need_control[l] = True
    elif not t < w.next_sample[l] - _SAMPLE_TOL:
        w.sample[l] += 1
        w.next_sample[l] = (w.sample[l] + 1) * opts.control_dt
        w.need_control[l] = True
    return _RUNNING, 0.0


# ----------------------------------------------------------------------------- the lockstep driver

@nb.njit(cache=True, _nrt=False)
def _start_lane(w, l, j, states, slopes, zs, pv, opts, out_next, post, codes, durations, lengths):
    """Impact phase of step j into lane l (:func:`_impact`).

    Parameters
    ----------
    w : Lanes
    l, j : int
        Lane and step index.
    states, slopes, zs : arrays
        The batch: pre-impact states (K, 10), slopes (K,) [rad], controller indices zeta - 1 (K,).
    pv : packed model parameters.
    opts : StepOptions
    out_next, post, codes, durations, lengths : arrays
        The batch's outputs; out_next[j] is set to NaN, post[j] (when post has rows) receives the
        post-impact state.

    Returns
    -------
    bool
        True when step j's swing phase starts in lane l; False when its impact failed, its outputs
        are then written.
    """
    for i in range(10):
        out_next[j, i] = np.nan
    code = _impact(states[j], slopes[j], pv, opts, w, l, post[j] if post.shape[0] > 0 else w.post10)
    if code != OK:
        codes[j] = code
        durations[j] = 0.0
        lengths[j] = 0.0
        return False
    w.t[l] = 0.0
    w.sample[l] = 0
    w.next_sample[l] = opts.control_dt
    w.phase1[l] = in_phase_one(w.th[1, l], opts.phase_rule)
    w.z[l] = zs[j]
    w.job[l] = j
    w.need_control[l] = True
    w.status[l] = _RUNNING
    return True


@nb.njit(cache=True, _nrt=False)
def _move_lane(w, src, dst):
    """Copy the walker of lane src into lane dst (the per-step scratch is not copied).

    Parameters
    ----------
    w : Lanes
    src, dst : int
        Lanes.
    """
    for i in range(5):
        w.th[i, dst] = w.th[i, src]
        w.dth[i, dst] = w.dth[i, src]
        w.c[i, dst] = w.c[i, src]
        w.s[i, dst] = w.s[i, src]
        w.tau[i, dst] = w.tau[i, src]
    for i in range(4):
        w.u[i, dst] = w.u[i, src]
    w.t[dst] = w.t[src]
    w.next_sample[dst] = w.next_sample[src]
    w.sample[dst] = w.sample[src]
    w.phase1[dst] = w.phase1[src]
    w.z[dst] = w.z[src]
    w.job[dst] = w.job[src]
    w.sf[dst] = w.sf[src]
    w.cf[dst] = w.cf[src]
    w.sb[dst] = w.sb[src]
    w.cb[dst] = w.cb[src]
    w.need_control[dst] = w.need_control[src]
    w.status[dst] = w.status[src]


@nb.njit(cache=True, nogil=True)
def _run_lanes(states, slopes, zs, pv, opts, refs, gains, j0, j1, W, out_next, post, codes, durations, lengths,
               rec):
    """Steps j0..j1-1 of a batch, up to W walkers in lockstep.

    Parameters
    ----------
    states : (K, 10) array
        Pre-impact states [rad, rad/s].
    slopes : (K,) array
        Slopes [rad].
    zs : (K,) int array
        Controller indices zeta - 1 (0 or 1).
    pv : packed model parameters.
    opts : StepOptions
    refs, gains : arrays
        Table II [rad] and Table I (:data:`metastable.control.REFERENCES_RAD`, ``GAINS``).
    j0, j1 : int
        The range of steps.
    W : int
        Lanes.
    out_next : (K, 10) array
        Out: next pre-impact states x[n+1] (NaN where the step failed).
    post : (K, 10) or (0, 10) array
        Out when it has rows: post-impact states.
    codes : (K,) int8 array
        Out: failure codes (:data:`FAILURE_REASONS`).
    durations, lengths : (K,) arrays
        Out: swing time to the impact or the failure [s], step length [m].
    rec : Recorder
        Records the swing phase when it has rows (then j1 = j0 + 1).

    Returns
    -------
    int
        Rows recorded.

    Notes
    -----
    Every iteration takes one integrator step in every lane: the dynamics at the lanes' states
    (shared by the controller and RK4's first stage), the control updates due (eqs. 6-13, torques
    held until the next sample or the reference switch), the RK4 step (:func:`_rk4_stages`), then
    each lane's checks and events in the order of the hybrid model (:func:`_stance_friction`,
    :func:`_locate` at the reference switch, :func:`_contacts`, then :func:`_end_at_impact` or
    :func:`_take_step`). A lane whose step has ended takes the next step of the range; when none is
    left the last lane moves into it, so lanes 0..nl-1 are always busy.
    """
    return _drive(_new_lanes(W), states, slopes, zs, pv, opts, refs, gains, j0, j1, W, out_next, post, codes,
                  durations, lengths, rec)


@nb.njit(cache=True, _nrt=False)
def _drive(w, states, slopes, zs, pv, opts, refs, gains, j0, j1, W, out_next, post, codes, durations, lengths, rec):
    """The loop of :func:`_run_lanes` on the lanes w (same parameters).

    Compiled without reference counting (``_nrt=False``): it allocates nothing.
    """
    hsub = opts.control_dt / opts.substeps
    n_rec = _ZERO
    nl = _ZERO
    nxt = j0
    while nl < W and nxt < j1:
        if _start_lane(w, nl, nxt, states, slopes, zs, pv, opts, out_next, post, codes, durations, lengths):
            nl += 1
        nxt += 1
    while nl > 0:
        # dynamics at the current states: for the controller and for RK4's first stage
        dynamics_lanes(w.c, w.s, w.dth, pv, w.D, w.h, 0, nl)
        m = _ZERO
        for l in range(nl):
            if w.need_control[l]:
                w.due[m] = l
                m += 1
        if m > 0:
            control_lanes(w.th, w.dth, w.D, w.h, w.due, m, w.z, w.phase1, refs, gains, opts.torque_limit,
                          opts.saturate, opts.implicit_dt, w.sliding, w.u)
            for k in range(m):
                l = w.due[k]
                torque_to_abs_lane(w.u, w.tau, l)
                w.need_control[l] = False
                # a control sample already reached (a switch within _SAMPLE_TOL of it): the same
                # torques again at that sample
                while not w.t[l] < w.next_sample[l] - _SAMPLE_TOL:
                    w.sample[l] += 1
                    w.next_sample[l] = (w.sample[l] + 1) * opts.control_dt
        for l in range(nl):
            for i in range(5):
                if not (math.isfinite(w.th[i, l]) and math.isfinite(w.dth[i, l])):
                    w.status[l] = NON_FINITE
            w.hs[l] = min(hsub, w.next_sample[l] - w.t[l])
        accel_lanes(w.D, w.L, w.h, w.tau, w.a0, 0, nl)
        _rk4_stages(w, pv, 0, nl)  # literal 0: compiled apart, lane loops from 0 vectorise better
        # each lane's checks and events, in the order of the hybrid model
        for l in range(nl):
            j = w.job[l]
            code = w.status[l]                 # non-finite at the start of the step, or _RUNNING
            dur = w.t[l]
            length = 0.0
            if code == _RUNNING:
                # validity condition 1 at the start of the step (recorded there)
                code, grf_x, grf_y = _stance_friction(w, l, pv, opts)
                if rec.t.shape[0] > 0 and _keep_row(rec.grid, w.t[l]):
                    n_rec = _record_sample(rec, n_rec, w.t[l], w, l, grf_x, grf_y)
                if code == OK:
                    # the reference switch inside the step: the step is truncated there
                    switched = in_phase_one(w.new_th[1, l], opts.phase_rule) != w.phase1[l]
                    if switched:
                        _locate(_SWITCH, w, l, pv)
                    code, dur = _contacts(w, l, pv)
                    if code == _IMPACT:
                        code, dur, length, n_rec = _end_at_impact(w, l, pv, opts, out_next[j], rec, n_rec)
                    elif code == _RUNNING:
                        code, dur = _take_step(w, l, pv, opts, switched)
            if code != _RUNNING:
                w.status[l] = code
                codes[j] = code
                durations[j] = dur
                lengths[j] = length
        # lanes whose step ended take the next step, or the last lane
        l = _ZERO
        while l < nl:
            if w.status[l] == _RUNNING:
                l += 1
                continue
            started = False
            while nxt < j1 and not started:
                started = _start_lane(w, l, nxt, states, slopes, zs, pv, opts, out_next, post, codes, durations,
                                      lengths)
                nxt += 1
            if not started:
                nl -= 1
                if l < nl:
                    _move_lane(w, nl, l)
    return n_rec


@nb.njit(cache=True)
def _posture_codes_kernel(states, opts, pv, out):
    """:func:`_posture_code` of each pre-impact state (K, 10) into out (K,), both feet on the line
    through them (as the step map checks it at the impact).
    """
    th = np.empty(5)
    w = np.empty((5, 1))
    c = np.empty((5, 1))
    s = np.empty((5, 1))
    for j in range(states.shape[0]):
        q_to_abs(states[j, :5], th)
        fx, fy = point_position(th, pv, P_FOOT2)
        g = math.atan2(fy, fx) if fx != 0.0 or fy != 0.0 else 0.0
        for i in range(5):
            w[i, 0] = th[i]
        trig_lanes(w, c, s, 0, 1)
        out[j] = _posture_code(w, c, s, 0, opts, pv, math.sin(g), math.cos(g), math.sin(g), math.cos(g))


def posture_failures(states, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Posture and joint-range validity (issue V) of pre-impact states, as the step map checks it
    at the impact: int8 codes (K,), 0 = valid, else KNEE_HYPEREXTENSION, HIP_RANGE, TORSO_FALL or
    HIP_LOW (names in :data:`FAILURE_REASONS`)."""
    X = np.ascontiguousarray(np.atleast_2d(np.asarray(states, dtype=float)))
    if X.ndim != 2 or X.shape[1] != 10:
        raise ValueError(f"states must have shape (K, 10), got {X.shape}")
    out = np.zeros(X.shape[0], np.int8)
    _posture_codes_kernel(X, step_options(config), model_arrays(config), out)
    return out


_NO_POST = np.empty((0, 10))
_NO_RECORD = Recorder(np.empty(0), np.empty((0, 10)), np.empty((0, 5)), np.empty((0, 4)), np.empty((0, 2)),
                      np.zeros(2))


_CHUNK = 512
"""Steps per task of :func:`_run_batch` (at least LANES; fewer when the batch is small)."""


def _run_batch(X, S, zs, pv, opts, out_next, codes, durations, lengths):
    """:func:`_run_lanes` over a batch on numba's thread count (``numba.get_num_threads()``).

    Parameters
    ----------
    X, S, zs : arrays
        Writable states (K, 10), slopes (K,) [rad], controller indices zeta - 1 (K,).
    pv : packed model parameters.
    opts : StepOptions
    out_next, codes, durations, lengths : arrays
        Outputs as in :func:`_run_lanes`.

    Notes
    -----
    The batch is cut into contiguous ranges of at most _CHUNK steps handed to the threads as they
    become free (the kernel releases the GIL). A step's outputs do not depend on its range.
    """
    K = X.shape[0]
    threads = max(1, min(nb.get_num_threads(), -(-K // LANES)))
    chunk = max(LANES, min(_CHUNK, -(-K // threads)))

    def run(j0):
        """Steps j0..j0+chunk-1 (one task)."""
        _run_lanes(X, S, zs, pv, opts, REFERENCES_RAD, GAINS, j0, min(K, j0 + chunk), LANES, out_next, _NO_POST,
                   codes, durations, lengths, _NO_RECORD)

    if threads == 1:
        for j0 in range(0, K, chunk):
            run(j0)
        return
    with ThreadPoolExecutor(threads) as pool:
        for _ in pool.map(run, range(0, K, chunk)):
            pass


@dataclasses.dataclass
class StepResult:
    """Outcome of one step of the map h (eq. 17).

    Attributes: failed, reason (None or a FAILURE_REASONS name), next_state (10, or None),
    duration_s (swing-phase time to impact or to the failure), step_length_m (distance between
    the feet at the impact), post_impact_state (after impact and relabelling, None if the impact
    itself failed), trajectory (dict of arrays when requested).
    """

    failed: bool
    reason: str | None
    next_state: np.ndarray | None
    duration_s: float
    step_length_m: float
    post_impact_state: np.ndarray | None = None
    trajectory: dict | None = None

    def to_dict(self) -> dict:
        """The result as plain JSON types (what ``metastable step`` prints)."""
        d = {
            "failed": self.failed,
            "reason": self.reason,
            "next_state": None if self.next_state is None else [float(v) for v in self.next_state],
            "duration_s": float(self.duration_s),
            "step_length_m": float(self.step_length_m),
        }
        return d


def validate_state(state, name="pre_impact_state") -> np.ndarray:
    """A pre-impact state [rad, rad/s] as float64 (10,), or ValueError (:func:`metastable._validate.state`)."""
    return _validate.state(state, name)


def validate_slope_rad(slope_rad) -> float:
    """A slope [rad] within the slope set's range, or ValueError (:func:`metastable._validate.slope_rad`)."""
    return _validate.slope_rad(slope_rad)


def step(pre_impact_state, slope_rad, controller, config: ModelConfig = DEFAULT_CONFIG,
         trajectory: bool = False, trajectory_rate_hz: float = 0.0) -> StepResult:
    """One step of the full-model map: x[n+1] = h(x[n], gamma[n], zeta[n]).

    Parameters
    ----------
    pre_impact_state : array_like, shape (10,)
        x[n] = [q1..q5, dq1..dq5] just before impact [rad, rad/s].
    slope_rad : float
        Slope gamma[n] of the ground of this step [rad], positive uphill, |gamma| <= 10 deg.
    controller : {1, 2}
        zeta[n].
    config : ModelConfig
    trajectory : bool
        Also return the swing phase sampled at every integrator step (t, q, dq, ddq, u, grf).
    trajectory_rate_hz : float
        With ``trajectory``: keep only the rows a sampler at this rate [Hz] can take (those near
        its grid, and the impact row; :func:`record_grid`), for a caller that samples the swing
        phase at that rate anyway (the simulator node's motion). 0 = every row. The step's result
        is the same either way.
    """
    x = validate_state(pre_impact_state)
    s = validate_slope_rad(slope_rad)
    c = validate_controller(controller)
    pv = model_arrays(config)
    nxt = np.empty((1, 10))
    post = np.empty((1, 10))
    codes = np.empty(1, np.int8)
    durs = np.empty(1)
    lengths = np.empty(1)
    rec = _NO_RECORD
    if trajectory:
        rec = _record_buffers(record_capacity(config))
        rec.grid[:] = record_grid(trajectory_rate_hz, config) if trajectory_rate_hz else (0.0, 0.0)
    X, S = _writable(x[None], np.array([s]))
    n = _run_lanes(X, S, np.array([c - 1], np.int64), pv, step_options(config), REFERENCES_RAD, GAINS, 0, 1, LANES, nxt,
                   post, codes, durs, lengths, rec)
    code, dur, length, nxt, post = int(codes[0]), float(durs[0]), float(lengths[0]), nxt[0], post[0]
    failed = code != OK
    res = StepResult(failed=failed, reason=None if not failed else FAILURE_REASONS[code],
                     next_state=None if failed else nxt, duration_s=dur,
                     step_length_m=length, post_impact_state=post if np.all(np.isfinite(post)) else None)
    if trajectory:
        res.trajectory = {"t": rec.t[:n].copy(), "q": rec.x[:n, :5].copy(), "dq": rec.x[:n, 5:].copy(),
                          "ddq": rec.ddq[:n].copy(), "u": rec.u[:n].copy(), "grf": rec.grf[:n].copy()}
    return res


_RECORD_BUFFERS = threading.local()


def _record_buffers(capacity: int) -> Recorder:
    """This thread's arrays for recording a swing phase, reused from call to call.

    Fresh arrays of ``capacity`` rows (~0.36 MB with the default model) cost ~0.12 ms a step in
    page faults, 8 % of the step itself; :func:`step` copies out the rows it returns.
    """
    rec = getattr(_RECORD_BUFFERS, "rec", None)
    if rec is None or rec.t.shape[0] != capacity:
        rec = Recorder(np.empty(capacity), np.empty((capacity, 10)), np.empty((capacity, 5)),
                       np.empty((capacity, 4)), np.empty((capacity, 2)), np.zeros(2))
        _RECORD_BUFFERS.rec = rec
    return rec


def _writable(*arrays):
    """The arrays, copied where read-only: numba types read-only arrays apart, and one type for
    every call lets step() and step_batch() share one compiled kernel (pv is always read-only)."""
    return tuple(a if a.flags.writeable else a.copy() for a in arrays)


def validate_batch(states, slopes_rad, controllers):
    """The arguments of :func:`step_batch` as contiguous arrays (X (K, 10), slopes (K,) [rad],
    controllers (K,)), or ValueError naming the problem; scalars broadcast to K
    (:func:`metastable._validate.step_batch_arguments`)."""
    return _validate.step_batch_arguments(states, slopes_rad, controllers)


def step_batch(states, slopes_rad, controllers, config: ModelConfig = DEFAULT_CONFIG):
    """Many steps in parallel over numba's threads (``numba.get_num_threads()``, all cores by default).

    Parameters
    ----------
    states : (K, 10) pre-impact states; slopes_rad : (K,) [rad]; controllers : (K,) in {1, 2}.

    Returns
    -------
    next_states : (K, 10) float64, NaN rows where the step failed
    fail_codes : (K,) int8, 0 = ok, else an index into FAILURE_REASONS
    durations_s : (K,) float64
    step_lengths_m : (K,) float64 (0 on failure)
    """
    X, S, C = validate_batch(states, slopes_rad, controllers)
    X, S = _writable(X, S)
    K = X.shape[0]
    zs = (C.astype(np.int64) - 1)
    nxt = np.empty((K, 10))
    codes = np.empty(K, dtype=np.int8)
    dur = np.empty(K)
    lengths = np.empty(K)
    _run_batch(X, S, zs, model_arrays(config), step_options(config), nxt, codes, dur, lengths)
    return nxt, codes, dur, lengths
