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

Failure reasons (validity conditions of SPEC.md section 5), codes index :data:`FAILURE_REASONS`.
"""

from __future__ import annotations

import dataclasses
import math

import numba as nb
import numpy as np

from .config import DEFAULT_CONFIG, ModelConfig
from .control import GAINS, REFERENCES_RAD, control_law, in_phase_one, validate_controller
from .model import (P_FOOT2, P_HIP, abs_to_q, point_position, accel_abs, accel_trig_row, impact_abs, model_arrays, q_to_abs, relabel_abs,
                    stance_force, stance_force_trig, torque_to_abs, trig5, _OFF_PTS)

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
FAILURE_CODES = {name: code for code, name in enumerate(FAILURE_REASONS)}

_N_OPTS = 15
_SCUFF_TOL = 1e-12  # m: the lifting foot starts exactly on the ground line


def _opts(config: ModelConfig) -> np.ndarray:
    return np.array([
        config.mu, config.torque_limit, config.control_dt, float(config.substeps),
        config.max_step_time, 0.0 if config.phase_rule == "walking" else 1.0,
        1.0 if config.saturation == "clip" else 0.0, 0.0 if config.impact_ground == "struck" else 1.0,
        1.0 if config.friction_check == "dense" else 0.0,
        config.control_dt if config.sliding_law == "implicit" else 0.0,
        math.radians(config.knee_hyperextension_deg), math.radians(config.hip_range_deg[0]),
        math.radians(config.hip_range_deg[1]), math.radians(config.torso_limit_deg), config.hip_min_height_m,
    ])


@nb.njit(cache=True)
def _posture_code(th, opts, pv, sf, cf, sb, cb):
    """Posture and joint-range validity (issue V) of the configuration with absolute angles th.

    Returns 0 when valid, else KNEE_HYPEREXTENSION, HIP_RANGE, TORSO_FALL or HIP_LOW. Thresholds
    come from opts[10:15] (radians, metres): knee limit, hip range low/high, torso limit, minimum
    hip height (0 = unchecked).
    """
    knee_lim = opts[10]
    # q3 = theta_t1 - theta_1 (stance knee), q4 = theta_t2 - theta_2 (swing knee)
    if th[0] - th[1] > knee_lim or th[4] - th[3] > knee_lim:
        return KNEE_HYPEREXTENSION
    q1 = th[1] - th[2]
    q2 = th[3] - th[2]
    if q1 < opts[11] or q1 > opts[12] or q2 < opts[11] or q2 > opts[12]:
        return HIP_RANGE
    if abs(th[2]) > opts[13]:
        return TORSO_FALL
    if opts[14] > 0.0:
        px, py = point_position(th, pv, P_HIP)
        if _ground_height(px, py, sf, cf, sb, cb) < opts[14]:
            return HIP_LOW
    return 0


def record_capacity(config: ModelConfig) -> int:
    """Rows needed to record one swing phase sample by sample."""
    return int(config.max_step_time / (config.control_dt / config.substeps)) + 64


@nb.njit(cache=True)
def _rk4(th, dth, c0, s0, tau, hs, pv, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s, out_th, out_dth, out_c, out_s):
    """One classic RK4 step of length hs with generalised forces tau held.

    c0, s0: cos/sin of th (reused from the previous step). k: (4, 10) stage rates; k[0] holds the
    rates at the start. out_c, out_s receive cos/sin of the new angles.
    """
    accel_trig_row(c0, s0, dth, tau, pv, D, L, hb, k, 0, 5)
    for i in range(5):
        k[0, i] = dth[i]
    for stage in range(1, 4):
        c = 0.5 * hs if stage < 3 else hs
        for i in range(5):
            tmp_th[i] = th[i] + c * k[stage - 1, i]
            tmp_dth[i] = dth[i] + c * k[stage - 1, 5 + i]
        trig5(tmp_th, tmp_c, tmp_s)
        accel_trig_row(tmp_c, tmp_s, tmp_dth, tau, pv, D, L, hb, k, stage, 5)
        for i in range(5):
            k[stage, i] = tmp_dth[i]
    h6 = hs / 6.0
    for i in range(5):
        out_th[i] = th[i] + h6 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
        out_dth[i] = dth[i] + h6 * (k[0, 5 + i] + 2.0 * k[1, 5 + i] + 2.0 * k[2, 5 + i] + k[3, 5 + i])
    trig5(out_th, out_c, out_s)


@nb.njit(cache=True, inline="always")
def _ground_height(px, py, sf, cf, sb, cb):
    """Height of point (px, py) above the piecewise ground (front slope sf/cf, behind sb/cb)."""
    if px >= 0.0:
        return -sf * px + cf * py
    return -sb * px + cb * py


@nb.njit(cache=True)
def _event_value(kind, th, pv, sf, cf):
    """kind 0: theta_1 - pi (reference switch); kind 1: swing-foot height above the front ground."""
    if kind == 0:
        return th[1] - math.pi
    x = 0.0
    y = 0.0
    for i in range(5):
        a = pv[_OFF_PTS + 5 * P_FOOT2 + i]
        x -= a * math.sin(th[i])
        y += a * math.cos(th[i])
    return -sf * x + cf * y


@nb.njit(cache=True)
def _locate(kind, th, dth, c0, s0, tau, hs, pv, sf, cf, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s,
            out_th, out_dth, out_c, out_s):
    """Find s in (0, hs] where the event function crosses zero along the RK4 step from (th, dth);
    leaves the state at the crossing (on the far side) in out_*. Returns s."""
    a = 0.0
    fa = _event_value(kind, th, pv, sf, cf)
    b = hs
    _rk4(th, dth, c0, s0, tau, b, pv, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s, out_th, out_dth, out_c, out_s)
    fb = _event_value(kind, out_th, pv, sf, cf)
    side = 0
    for _ in range(200):
        if fb == fa:
            break
        c = (a * fb - b * fa) / (fb - fa)
        if not (c > a and c < b):
            c = 0.5 * (a + b)
        _rk4(th, dth, c0, s0, tau, c, pv, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s, out_th, out_dth, out_c, out_s)
        fc = _event_value(kind, out_th, pv, sf, cf)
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
    _rk4(th, dth, c0, s0, tau, b, pv, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s, out_th, out_dth, out_c, out_s)
    return b


@nb.njit(cache=True)
def step_core(x_pre, slope, z, pv, opts, refs, gains, out_next, out_post,
              rec_t, rec_x, rec_ddq, rec_u, rec_grf, record):
    """Numba kernel of one step. Returns (code, duration_s, step_length_m, n_recorded).

    x_pre: pre-impact state (10, q coordinates). slope: ground slope of the step [rad].
    z: controller index 0 or 1. On success out_next holds the next pre-impact state and out_post
    the post-impact (relabelled) state; both are NaN-filled on failure before the swing phase.
    """
    mu = opts[0]
    torque_limit = opts[1]
    control_dt = opts[2]
    substeps = int(opts[3])
    max_time = opts[4]
    rule = int(opts[5])
    saturate = opts[6] > 0.5
    impact_next = opts[7] > 0.5
    check_friction = opts[8] > 0.5
    implicit_dt = opts[9]
    hsub = control_dt / substeps
    for i in range(10):
        out_next[i] = np.nan
        out_post[i] = np.nan
    for i in range(10):
        if not math.isfinite(x_pre[i]):
            return NON_FINITE, 0.0, 0.0, 0

    th = np.empty(5)
    dth = np.empty(5)
    q = np.empty(5)
    q_to_abs(x_pre[:5], th)
    q_to_abs(x_pre[5:], dth)

    # ---- impact (validity conditions 2, 3, 4)
    fx = 0.0
    fy = 0.0
    for i in range(5):
        a = pv[_OFF_PTS + 5 * P_FOOT2 + i]
        fx -= a * math.sin(th[i])
        fy += a * math.cos(th[i])
    if not fx > 0.0:
        return SWING_FOOT_BEHIND, 0.0, 0.0, 0
    slope_struck = math.atan2(fy, fx)
    # posture at the impact (both feet on the struck ground line)
    code = _posture_code(th, opts, pv, math.sin(slope_struck), math.cos(slope_struck),
                         math.sin(slope_struck), math.cos(slope_struck))
    if code != 0:
        return code, 0.0, 0.0, 0
    g_imp = slope if impact_next else slope_struck
    dth_plus = np.empty(5)
    fv = np.empty(2)
    imp = np.empty(2)
    impact_abs(th, dth, pv, dth_plus, fv, imp)
    i_n = -math.sin(g_imp) * imp[0] + math.cos(g_imp) * imp[1]
    i_t = math.cos(g_imp) * imp[0] + math.sin(g_imp) * imp[1]
    if not (i_n > 0.0 and abs(i_t) < mu * i_n):
        return IMPACT_FRICTION, 0.0, 0.0, 0
    v_n = -math.sin(slope_struck) * fv[0] + math.cos(slope_struck) * fv[1]
    if not v_n > 0.0:
        return NO_LIFTOFF, 0.0, 0.0, 0

    # ---- relabel (eq. 4)
    th_m = th.copy()
    relabel_abs(th_m, th)
    relabel_abs(dth_plus, dth)
    abs_to_q(th, q)
    for i in range(5):
        out_post[i] = q[i]
    abs_to_q(dth, q)
    for i in range(5):
        out_post[5 + i] = q[i]
    for i in range(10):
        if not math.isfinite(out_post[i]):
            return NON_FINITE, 0.0, 0.0, 0

    sf = math.sin(slope)
    cf = math.cos(slope)
    sb = math.sin(slope_struck)
    cb = math.cos(slope_struck)

    # ---- single support
    D = np.empty((5, 5))
    L = np.empty((5, 5))
    hb = np.empty(5)
    work = np.empty(64)
    u = np.zeros(4)
    tau = np.empty(5)
    k = np.empty((4, 10))
    tmp_th = np.empty(5)
    tmp_dth = np.empty(5)
    tmp_c = np.empty(5)
    tmp_s = np.empty(5)
    new_th = np.empty(5)
    new_dth = np.empty(5)
    cth = np.empty(5)
    sth = np.empty(5)
    new_c = np.empty(5)
    new_s = np.empty(5)
    trig5(th, cth, sth)
    n_rec = 0
    rec_cap = rec_t.shape[0]

    t = 0.0
    sample = 0
    next_sample = control_dt
    phase1 = in_phase_one(th[1], rule)
    while True:
        # control update (held until the next sample or the reference switch)
        control_law(th, dth, cth, sth, z, phase1, refs, gains, torque_limit, saturate, implicit_dt, pv, D, L, hb,
                    work, u)
        torque_to_abs(u, tau)
        switched = False
        while t < next_sample - 1e-13:
            for i in range(5):
                if not (math.isfinite(th[i]) and math.isfinite(dth[i])):
                    return NON_FINITE, t, 0.0, n_rec
            hs = min(hsub, next_sample - t)
            _rk4(th, dth, cth, sth, tau, hs, pv, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s,
                 new_th, new_dth, new_c, new_s)
            # validity condition 1 at the start of the integrator step (k[0] holds the rates there)
            grf_x, grf_y = stance_force_trig(cth, sth, dth, k, 0, 5, pv)
            f_n = -sf * grf_x + cf * grf_y
            f_t = cf * grf_x + sf * grf_y
            if record and n_rec < rec_cap:
                rec_t[n_rec] = t
                abs_to_q(th, q)
                for i in range(5):
                    rec_x[n_rec, i] = q[i]
                abs_to_q(dth, q)
                for i in range(5):
                    rec_x[n_rec, 5 + i] = q[i]
                abs_to_q(k[0, 5:], q)
                for i in range(5):
                    rec_ddq[n_rec, i] = q[i]
                for i in range(4):
                    rec_u[n_rec, i] = u[i]
                rec_grf[n_rec, 0] = grf_x
                rec_grf[n_rec, 1] = grf_y
                n_rec += 1
            if check_friction:
                if not f_n > 0.0:
                    return STANCE_LIFTOFF, t, 0.0, n_rec
                if not abs(f_t) < mu * f_n:
                    return STANCE_SLIP, t, 0.0, n_rec
            # reference switch inside this step: truncate the step at the switch instant
            if in_phase_one(new_th[1], rule) != phase1:
                hs = _locate(0, th, dth, cth, sth, tau, hs, pv, sf, cf, D, L, hb, k, tmp_th, tmp_dth, tmp_c, tmp_s,
                             new_th, new_dth, new_c, new_s)
                switched = True
            # ground contact of the swing foot and of the body
            for pt in range(5):
                px = 0.0
                py = 0.0
                for i in range(5):
                    a = pv[_OFF_PTS + 5 * pt + i]
                    px -= a * new_s[i]
                    py += a * new_c[i]
                hgt = _ground_height(px, py, sf, cf, sb, cb)
                if pt == P_FOOT2:
                    if px > 0.0 and hgt <= 0.0:
                        if _event_value(1, th, pv, sf, cf) <= 0.0:
                            return SCUFFING, t, 0.0, n_rec
                        s = _locate(1, th, dth, cth, sth, tau, hs, pv, sf, cf, D, L, hb, k, tmp_th, tmp_dth,
                                    tmp_c, tmp_s, new_th, new_dth, new_c, new_s)
                        t_imp = t + s
                        abs_to_q(new_th, q)
                        for i in range(5):
                            out_next[i] = q[i]
                        abs_to_q(new_dth, q)
                        for i in range(5):
                            out_next[5 + i] = q[i]
                        fx2 = 0.0
                        fy2 = 0.0
                        for i in range(5):
                            a = pv[_OFF_PTS + 5 * P_FOOT2 + i]
                            fx2 -= a * math.sin(new_th[i])
                            fy2 += a * math.cos(new_th[i])
                        for i in range(10):
                            if not math.isfinite(out_next[i]):
                                return NON_FINITE, t_imp, 0.0, n_rec
                        code = _posture_code(new_th, opts, pv, sf, cf, sb, cb)
                        if code != 0:
                            for i in range(10):
                                out_next[i] = np.nan
                            return code, t_imp, 0.0, n_rec
                        if record and n_rec < rec_cap:
                            rec_t[n_rec] = t_imp
                            for i in range(10):
                                rec_x[n_rec, i] = out_next[i]
                            accel_abs(new_th, new_dth, tau, pv, D, L, hb, tmp_dth)
                            abs_to_q(tmp_dth, q)
                            for i in range(5):
                                rec_ddq[n_rec, i] = q[i]
                            for i in range(4):
                                rec_u[n_rec, i] = u[i]
                            gx, gy = stance_force(new_th, new_dth, tmp_dth, pv)
                            rec_grf[n_rec, 0] = gx
                            rec_grf[n_rec, 1] = gy
                            n_rec += 1
                        return OK, t_imp, math.sqrt(fx2 * fx2 + fy2 * fy2), n_rec
                    if px <= 0.0 and hgt < -_SCUFF_TOL:
                        return SCUFFING, t + hs, 0.0, n_rec
                elif hgt <= 0.0:
                    return BODY_CONTACT, t + hs, 0.0, n_rec
            # posture and joint ranges, densely (at the end of every integrator step)
            code = _posture_code(new_th, opts, pv, sf, cf, sb, cb)
            if code != 0:
                return code, t + hs, 0.0, n_rec
            for i in range(5):
                th[i] = new_th[i]
                dth[i] = new_dth[i]
                cth[i] = new_c[i]
                sth[i] = new_s[i]
            t += hs
            if t > max_time:
                return TIMEOUT, t, 0.0, n_rec
            if switched:
                phase1 = not phase1
                break
        if not switched:
            sample += 1
            next_sample = (sample + 1) * control_dt


@nb.njit(cache=True)
def _posture_codes_kernel(states, opts, pv, out):
    th = np.empty(5)
    for j in range(states.shape[0]):
        q_to_abs(states[j, :5], th)
        fx, fy = point_position(th, pv, P_FOOT2)
        g = math.atan2(fy, fx) if fx != 0.0 or fy != 0.0 else 0.0
        out[j] = _posture_code(th, opts, pv, math.sin(g), math.cos(g), math.sin(g), math.cos(g))


def posture_failures(states, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Posture and joint-range validity (issue V) of pre-impact states, as the step map checks it
    at the impact: int8 codes (K,), 0 = valid, else KNEE_HYPEREXTENSION, HIP_RANGE, TORSO_FALL or
    HIP_LOW (names in :data:`FAILURE_REASONS`)."""
    X = np.ascontiguousarray(np.atleast_2d(np.asarray(states, dtype=float)))
    if X.ndim != 2 or X.shape[1] != 10:
        raise ValueError(f"states must have shape (K, 10), got {X.shape}")
    out = np.zeros(X.shape[0], np.int8)
    _posture_codes_kernel(X, _opts(config), model_arrays(config), out)
    return out


@nb.njit(cache=True, parallel=True)
def _step_batch_kernel(states, slopes, zs, pv, opts, refs, gains, out_next, codes, durations, lengths):
    n = states.shape[0]
    for j in nb.prange(n):
        post = np.empty(10)
        dummy_t = np.empty(0)
        dummy_x = np.empty((0, 10))
        dummy_q = np.empty((0, 5))
        dummy_u = np.empty((0, 4))
        dummy_g = np.empty((0, 2))
        code, dur, length, _ = step_core(states[j], slopes[j], zs[j], pv, opts, refs, gains, out_next[j], post,
                                         dummy_t, dummy_x, dummy_q, dummy_u, dummy_g, False)
        codes[j] = code
        durations[j] = dur
        lengths[j] = length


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
        d = {
            "failed": self.failed,
            "reason": self.reason,
            "next_state": None if self.next_state is None else [float(v) for v in self.next_state],
            "duration_s": float(self.duration_s),
            "step_length_m": float(self.step_length_m),
        }
        return d


def validate_state(state, name="pre_impact_state") -> np.ndarray:
    """Return the state as float64 (10,) or raise ValueError naming the problem."""
    try:
        a = np.asarray(state, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 10 numbers (q1..q5, dq1..dq5)") from None
    if a.shape != (10,):
        raise ValueError(f"{name} must have 10 values (q1..q5, dq1..dq5), got {a.size}")
    if not np.all(np.isfinite(a)):
        bad = [i for i in range(10) if not math.isfinite(a[i])]
        raise ValueError(f"{name} has non-finite values at positions {bad}")
    return a


def validate_slope_rad(slope_rad) -> float:
    s = float(slope_rad)
    if not math.isfinite(s):
        raise ValueError(f"slope must be finite, got {slope_rad!r}")
    if abs(s) > math.radians(10.0) + 1e-12:
        raise ValueError(f"slope {math.degrees(s):g} deg is outside the slope set's range [-10, 10] deg")
    return s


def step(pre_impact_state, slope_rad, controller, config: ModelConfig = DEFAULT_CONFIG,
         trajectory: bool = False) -> StepResult:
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
    """
    x = validate_state(pre_impact_state)
    s = validate_slope_rad(slope_rad)
    c = validate_controller(controller)
    pv = model_arrays(config)
    nxt = np.empty(10)
    post = np.empty(10)
    cap = record_capacity(config) if trajectory else 0
    rec_t = np.empty(cap)
    rec_x = np.empty((cap, 10))
    rec_ddq = np.empty((cap, 5))
    rec_u = np.empty((cap, 4))
    rec_grf = np.empty((cap, 2))
    code, dur, length, n = step_core(x, s, c - 1, pv, _opts(config), REFERENCES_RAD, GAINS, nxt, post,
                                     rec_t, rec_x, rec_ddq, rec_u, rec_grf, trajectory)
    failed = code != OK
    res = StepResult(failed=failed, reason=None if not failed else FAILURE_REASONS[code],
                     next_state=None if failed else nxt, duration_s=dur,
                     step_length_m=length, post_impact_state=post if np.all(np.isfinite(post)) else None)
    if trajectory:
        res.trajectory = {"t": rec_t[:n].copy(), "q": rec_x[:n, :5].copy(), "dq": rec_x[:n, 5:].copy(),
                          "ddq": rec_ddq[:n].copy(), "u": rec_u[:n].copy(), "grf": rec_grf[:n].copy()}
    return res


def validate_batch(states, slopes_rad, controllers):
    """The arguments of :func:`step_batch` as contiguous arrays (X (K, 10), slopes (K,) [rad],
    controllers (K,)), or ValueError naming the problem; scalars broadcast to K."""
    X = np.ascontiguousarray(states, dtype=float)
    if X.ndim != 2 or X.shape[1] != 10:
        raise ValueError(f"states must have shape (K, 10), got {X.shape}")
    K = X.shape[0]
    S = np.ascontiguousarray(np.broadcast_to(np.asarray(slopes_rad, dtype=float), (K,)))
    C = np.ascontiguousarray(np.broadcast_to(np.asarray(controllers), (K,)))
    if not np.all(np.isfinite(S)) or np.any(np.abs(S) > math.radians(10.0) + 1e-12):
        raise ValueError("slopes_rad must be finite and within [-10, 10] deg")
    if not np.all(np.isin(C, (1, 2))):
        raise ValueError(f"controllers must be 1 or 2, got {sorted(set(np.unique(C).tolist()) - {1, 2})}")
    return X, S, C


def step_batch(states, slopes_rad, controllers, config: ModelConfig = DEFAULT_CONFIG):
    """Many steps in parallel over all cores.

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
    K = X.shape[0]
    zs = (C.astype(np.int64) - 1)
    nxt = np.empty((K, 10))
    codes = np.empty(K, dtype=np.int8)
    dur = np.empty(K)
    lengths = np.empty(K)
    _step_batch_kernel(X, S, zs, model_arrays(config), _opts(config), REFERENCES_RAD, GAINS, nxt, codes, dur, lengths)
    return nxt, codes, dur, lengths
