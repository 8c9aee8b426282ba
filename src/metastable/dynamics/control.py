"""Sliding-mode controllers zeta_1 and zeta_2 of the paper (eqs. 6-13, Tables I and II).

Controlled outputs (eq. 6): ``q_c = [theta_2, q3, q4, theta_5] = S q``. The feedback-linearising
law (eq. 7)

    u = (S D^-1 B)^-1 (v + S D^-1 (C dq + G))

gives ``ddq_c = v`` while no torque saturates. With ``e = q_c - q_c_ref`` and
``sigma_i = de_i + e_i / tau_i`` (eq. 10), the sliding law is
``v_i = -k_i |sigma_i|^(2 alpha_i - 1) sign(sigma_i)`` (eq. 11). Torques are then clipped to
+-torque_limit (SPEC.md section 6, *inferred* placement) and the true dynamics integrated.

The controller is digital: it is evaluated at the samples of period ``ModelConfig.control_dt``
(and at the exactly located reference switch) and its torques are held in between. Gains are in
radians (SPEC.md section 7 explains why).

Controllers are named 1 and 2 at every user-facing edge; ``z = controller - 1`` inside.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba as nb
import numpy as np

from metastable._validate import CONTROLLERS
from metastable._validate import controller as validate_controller
from metastable.dynamics.model import B_INPUT, dynamics_lanes, trig_lanes

# Table I: tau [s], k, alpha for i = 1..4
GAINS = np.array([
    [1 / 10, 50.0, 0.7],
    [1 / 10, 100.0, 0.7],
    [1 / 20, 75.0, 0.7],
    [1 / 5, 10.0, 0.7],
])
# Table II (degrees): theta2_ref1, theta2_ref2, q3_ref, q4_ref1, q4_ref2, theta5_ref
REFERENCES_DEG = np.array([
    [225.0, 204.0, 0.0, -60.0, -21.0, 0.0],    # zeta_1
    [230.0, 210.0, 0.0, -45.0, -25.0, -15.0],  # zeta_2
])
REFERENCES_RAD = np.deg2rad(REFERENCES_DEG)
S_OUTPUT = np.array([[0, 1, 0, 0, 1], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]], dtype=float)
"""Output matrix S of eq. (7): q_c = S q."""


@nb.njit(cache=True, inline="always")
def in_phase_one(th1, phase_rule):
    """Whether reference set 1 of eq. (13) applies.

    Parameters
    ----------
    th1 : float
        Absolute stance-femur angle theta_1 [rad].
    phase_rule : int
        0 = 'walking' (ref1 while the stance femur is in front of the vertical, theta_1 > pi),
        1 = 'literal' (ref1 while theta_1 <= pi).

    Returns
    -------
    bool
    """
    if phase_rule == 0:
        return th1 > math.pi
    return th1 <= math.pi


SlidingWork = namedtuple("SlidingWork",
                         ["e", "de", "tau", "k", "p", "a", "A", "c", "inv_p", "r", "special", "done", "v"])
"""Work arrays of :func:`sliding_laws`, one entry per sliding variable (float64; bool for special and done)."""


@nb.njit(cache=True)
def sliding_work(n):
    """Work arrays for up to n sliding variables solved together by :func:`sliding_laws`.

    Parameters
    ----------
    n : int

    Returns
    -------
    SlidingWork
    """
    return SlidingWork(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                       np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n))


@nb.njit(cache=True, inline="always")
def sliding_laws(w, n, implicit_dt):
    """The sliding law of eqs. (10)-(11) for n independent sliding variables, solved together.

    Parameters
    ----------
    w : SlidingWork
        Inputs for each variable q < n: ``e[q]`` output error [rad], ``de[q]`` its rate [rad/s],
        ``tau[q]`` [s], ``k[q]`` [rad/s^2] and ``p[q] = 2 alpha - 1`` of Table I; output ``v[q]``,
        the commanded output acceleration [rad/s^2]. The other fields are scratch.
    n : int
        Number of variables.
    implicit_dt : float
        Hold period h [s] of the implicit discretisation, or <= 0 for the explicit law.

    Notes
    -----
    Explicit: v = -k |sigma|^p sign(sigma), sigma = de + e / tau (eqs. 10-11).

    Implicit (``implicit_dt = h > 0``): the law is evaluated at the sliding variable predicted at
    the end of the hold period, sigma+ = a + beta v with a = sigma + h de / tau and
    beta = h (1 + h / (2 tau)) (double integrator e'' = v held for h), i.e. v solves
    v = -k |a + beta v|^p sign(a + beta v). This implicit discretisation (Acary & Brogliato 2010)
    removes the numerical chattering of a sampled |sigma|^p law and tends to eq. (11) as h -> 0.
    The scalar equation is solved exactly: with r = |sigma+|^p, r^(1/p) + beta k r = |a|, convex
    and increasing in r, by Newton's method from the right.

    The Newton iterations of all variables run in lockstep, each variable stopping on its own
    test: every variable goes through exactly the iterates it would alone (see
    :func:`sliding_law`), while the CPU overlaps the independent square-root/division chains.
    """
    if implicit_dt <= 0.0:
        for q in range(n):
            sig = w.de[q] + w.e[q] / w.tau[q]
            mag = w.k[q] * math.pow(abs(sig), w.p[q])
            w.v[q] = -mag if sig > 0 else (mag if sig < 0 else 0.0)
        return
    h = implicit_dt
    for q in range(n):
        tau = w.tau[q]
        de = w.de[q]
        sig = de + w.e[q] / tau
        a = sig + h * de / tau
        A = abs(a)
        w.a[q] = a
        w.A[q] = A
        w.done[q] = A == 0.0
        if A == 0.0:
            w.r[q] = 0.0
            continue
        c = h * (1.0 + 0.5 * h / tau) * w.k[q]
        w.c[q] = c
        inv_p = 1.0 / w.p[q]
        special = abs(inv_p - 2.5) < 1e-15   # alpha = 0.7 (Table I): r^2.5 = r r sqrt(r), no pow()
        w.inv_p[q] = inv_p
        w.special[q] = special
        # Newton starts from r = min(A / c, A^p). When r0 = A / c is below A^p by far more than
        # the rounding of r0^2.5 and of pow (1e-12 relative; |p - 0.4| < 1e-16 moves A^p by
        # < 3e-14 for 1e-100 < r0 < 1e100), the min is r0 and pow need not be evaluated.
        r0 = A / c
        if special and 1e-100 < r0 < 1e100 and r0 * r0 * math.sqrt(r0) < A * (1.0 - 1e-12):
            w.r[q] = r0
        else:
            w.r[q] = min(r0, math.pow(A, w.p[q]))
    for _ in range(100):
        left = False
        for q in range(n):
            if w.done[q]:
                continue
            r = w.r[q]
            c = w.c[q]
            inv_p = w.inv_p[q]
            if w.special[q]:
                sr = math.sqrt(r)
                rp = r * r * sr
                drp = 2.5 * r * sr
            else:
                rp = math.pow(r, inv_p)
                drp = inv_p * rp / r if r > 0 else 0.0
            g = rp + c * r - w.A[q]
            r_new = r - g / (drp + c)
            if r_new <= 0.0:
                r_new = 0.5 * r
            if abs(r_new - r) <= 4e-16 * r:
                w.done[q] = True
            else:
                left = True
            w.r[q] = r_new
        if not left:
            break
    for q in range(n):
        if w.A[q] == 0.0:
            w.v[q] = 0.0
        else:
            k = w.k[q]
            w.v[q] = -k * w.r[q] if w.a[q] > 0 else k * w.r[q]


@nb.njit(cache=True)
def sliding_law(e, de, tau, k, p, implicit_dt):
    """One sliding variable of :func:`sliding_laws` (eqs. 10-11).

    Parameters
    ----------
    e : float
        Output error [rad].
    de : float
        Its rate [rad/s].
    tau : float
        [s], Table I.
    k : float
        Gain [rad/s^2], Table I.
    p : float
        2 alpha - 1, Table I.
    implicit_dt : float
        Hold period [s] of the implicit law; <= 0 for the explicit law.

    Returns
    -------
    float
        v [rad/s^2].
    """
    w = sliding_work(1)
    w.e[0] = e
    w.de[0] = de
    w.tau[0] = tau
    w.k[0] = k
    w.p[0] = p
    sliding_laws(w, 1, implicit_dt)
    return w.v[0]


@nb.njit(cache=True, inline="always")
def _sym(D, i, j, l):
    """D[i, j] of a symmetric matrix stored as its lower triangle (lane l)."""
    return D[i, j, l] if j <= i else D[j, i, l]


@nb.njit(cache=True, _nrt=False, inline="always")
def control_lanes(th, dth, D, h, lanes, m, z, phase_one, refs, gains, torque_limit, saturate, implicit_dt, work, u):
    """Joint torques of the sliding-mode controllers (eqs. 6-13) for the lanes ``lanes[:m]``.

    Parameters
    ----------
    th, dth : (5, W) absolute link angles [rad] and rates [rad/s] (model.py's internal order).
    D, h : (5, 5, W) lower triangle of D_abs [kg m^2] and (5, W) h_abs [N m] at (th, dth)
        (:func:`metastable.model.dynamics_lanes`).
    lanes : int array, the lanes to update; m : how many of them.
    z : (W,) int, controller index zeta - 1 (0 or 1) of each lane.
    phase_one : (W,) bool, reference set 1 of eq. (13) in force.
    refs, gains : Table II in radians (:data:`REFERENCES_RAD`) and Table I (:data:`GAINS`).
    torque_limit : float [N m]; saturate : clip the torques to +-torque_limit.
    implicit_dt : hold period [s] of the implicit sliding law, <= 0 for the explicit law.
    work : SlidingWork for at least 4 m variables.
    u : (4, W) out, joint torques u1..u4 [N m] acting on q1..q4.

    Notes
    -----
    Outputs q_c = [theta_2, q3, q4, theta_5] (eq. 6), errors against Table II (eqs. 9, 13),
    v from the sliding law (eqs. 10-11, :func:`sliding_laws`), then eq. (7) without any matrix
    inverse: with ddq_c = v imposed, the absolute accelerations are ddth = ddth_v + a e with
    ddth_v = [v2, 0, v4, v1, v1 + v3] and e = [1, 1, 0, 0, 0] (a = stance femur acceleration, the
    one free direction). The unactuated equation (generalised force on q5, the sum of the
    absolute-coordinate equations, is zero) fixes a = -(1^T D ddth_v + 1^T h) / (1^T D e); the
    torques then follow from tau_abs = D ddth + h and tau_abs = T^-T B u. This equals
    (S D^-1 B)^-1 (v + S D^-1 (C dq + G)) exactly. Torques are then clipped (SPEC.md section 6).
    """
    for t in range(m):
        l = lanes[t]
        zl = z[l]
        if phase_one[l]:
            r0 = refs[zl, 0]
            r2 = refs[zl, 3]
        else:
            r0 = refs[zl, 1]
            r2 = refs[zl, 4]
        q = 4 * t
        # outputs q_c = [theta_2, q3, q4, theta_5], their errors and rates
        work.e[q] = th[3, l] - r0
        work.de[q] = dth[3, l]
        work.e[q + 1] = (th[0, l] - th[1, l]) - refs[zl, 2]
        work.de[q + 1] = dth[0, l] - dth[1, l]
        work.e[q + 2] = (th[4, l] - th[3, l]) - r2
        work.de[q + 2] = dth[4, l] - dth[3, l]
        work.e[q + 3] = th[2, l] - refs[zl, 5]
        work.de[q + 3] = dth[2, l]
        for i in range(4):
            work.tau[q + i] = gains[i, 0]
            work.k[q + i] = gains[i, 1]
            work.p[q + i] = 2.0 * gains[i, 2] - 1.0
    sliding_laws(work, 4 * m, implicit_dt)
    for t in range(m):
        l = lanes[t]
        q = 4 * t
        # ddth_v (a = 0) and the free direction e = [1, 1, 0, 0, 0]
        a0 = work.v[q + 1]
        a2 = work.v[q + 3]
        a3 = work.v[q]
        a4 = work.v[q] + work.v[q + 2]
        num = 0.0
        den = 0.0
        for i in range(5):
            num += h[i, l] + _sym(D, i, 0, l) * a0 + _sym(D, i, 2, l) * a2 + _sym(D, i, 3, l) * a3 \
                + _sym(D, i, 4, l) * a4
            den += _sym(D, i, 0, l) + _sym(D, i, 1, l)
        a = -num / den
        a0 += a
        a1 = a
        # tau_abs = D ddth + h for rows 0, 1, 3, 4 (row 2 follows from the unactuated equation)
        t0 = h[0, l] + D[0, 0, l] * a0 + D[1, 0, l] * a1 + D[2, 0, l] * a2 + D[3, 0, l] * a3 + D[4, 0, l] * a4
        t1 = h[1, l] + D[1, 0, l] * a0 + D[1, 1, l] * a1 + D[2, 1, l] * a2 + D[3, 1, l] * a3 + D[4, 1, l] * a4
        t3 = h[3, l] + D[3, 0, l] * a0 + D[3, 1, l] * a1 + D[3, 2, l] * a2 + D[3, 3, l] * a3 + D[4, 3, l] * a4
        t4 = h[4, l] + D[4, 0, l] * a0 + D[4, 1, l] * a1 + D[4, 2, l] * a2 + D[4, 3, l] * a3 + D[4, 4, l] * a4
        u[2, l] = t0
        u[3, l] = t4
        u[0, l] = t1 + t0
        u[1, l] = t3 + t4
        if saturate:
            for i in range(4):
                if u[i, l] > torque_limit:
                    u[i, l] = torque_limit
                elif u[i, l] < -torque_limit:
                    u[i, l] = -torque_limit


@nb.njit(cache=True)
def _control_one(th, dth, z, phase_one, refs, gains, torque_limit, saturate, implicit_dt, pv, u):
    """:func:`control_lanes` for one state (1-D th [rad], dth [rad/s]), writing u (4,) [N m]."""
    th2 = th.copy().reshape((5, 1))
    dth2 = dth.copy().reshape((5, 1))
    c = np.empty((5, 1))
    s = np.empty((5, 1))
    trig_lanes(th2, c, s, 0, 1)
    D = np.zeros((5, 5, 1))
    h = np.empty((5, 1))
    dynamics_lanes(c, s, dth2, pv, D, h, 0, 1)
    u2 = np.zeros((4, 1))
    control_lanes(th2, dth2, D, h, np.zeros(1, np.int64), 1, np.array([z]), np.array([phase_one]), refs, gains,
                  torque_limit, saturate, implicit_dt, sliding_work(4), u2)
    for i in range(4):
        u[i] = u2[i, 0]


def control_torques(x, controller, config=None, phase_one=None):
    """Python entry point: saturated torques u (4, N m) of ``controller`` (1 or 2) at state x.

    ``phase_one`` overrides the reference-set choice (default: the configured phase rule).
    """
    from metastable.config import DEFAULT_CONFIG
    from metastable.dynamics.model import T_Q_TO_ABS, model_arrays

    cfg = config or DEFAULT_CONFIG
    c = validate_controller(controller)
    x = np.asarray(x, dtype=float)
    if x.shape != (10,) or not np.all(np.isfinite(x)):
        raise ValueError("state must be 10 finite values")
    th = T_Q_TO_ABS @ x[:5]
    dth = T_Q_TO_ABS @ x[5:]
    rule = 0 if cfg.phase_rule == "walking" else 1
    p1 = bool(in_phase_one(th[1], rule)) if phase_one is None else bool(phase_one)
    u = np.zeros(4)
    implicit_dt = cfg.control_dt if cfg.sliding_law == "implicit" else 0.0
    _control_one(th, dth, c - 1, p1, REFERENCES_RAD, GAINS, cfg.torque_limit, cfg.saturation == "clip", implicit_dt,
                 model_arrays(cfg), u)
    return u


__all__ = ["CONTROLLERS", "GAINS", "REFERENCES_DEG", "REFERENCES_RAD", "S_OUTPUT", "B_INPUT",
           "validate_controller", "control_torques"]
