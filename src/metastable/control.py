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

import numba as nb
import numpy as np

from ._validate import CONTROLLERS
from ._validate import controller as validate_controller
from .model import B_INPUT, dynamics_trig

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
def outputs_abs(th, dth, yc, dyc):
    """q_c and its rate from absolute angles: [theta_2, q3, q4, theta_5]."""
    yc[0] = th[3]
    yc[1] = th[0] - th[1]
    yc[2] = th[4] - th[3]
    yc[3] = th[2]
    dyc[0] = dth[3]
    dyc[1] = dth[0] - dth[1]
    dyc[2] = dth[4] - dth[3]
    dyc[3] = dth[2]


@nb.njit(cache=True, inline="always")
def in_phase_one(th1, phase_rule):
    """True when reference set 1 applies (eq. 13). phase_rule 0 = 'walking', 1 = 'literal'."""
    if phase_rule == 0:
        return th1 > math.pi
    return th1 <= math.pi


@nb.njit(cache=True)
def sliding_law(e, de, tau, k, p, implicit_dt):
    """v = -k |sigma|^p sign(sigma), sigma = de + e / tau (eqs. 10-11), p = 2 alpha - 1.

    With ``implicit_dt = h > 0`` the law is evaluated at the sliding variable predicted at the end
    of the hold period, sigma+ = a + beta v with a = sigma + h de / tau and
    beta = h (1 + h / (2 tau)) (double integrator e'' = v held for h), i.e. v solves
    v = -k |a + beta v|^p sign(a + beta v). This implicit discretisation (Acary & Brogliato 2010)
    removes the numerical chattering of a sampled |sigma|^p law and tends to eq. (11) as h -> 0.
    The scalar equation is solved exactly: with r = |sigma+|^p, r^(1/p) + beta k r = |a|, convex
    and increasing in r, by Newton's method from the right.
    """
    sig = de + e / tau
    if implicit_dt <= 0.0:
        mag = k * math.pow(abs(sig), p)
        return -mag if sig > 0 else (mag if sig < 0 else 0.0)
    h = implicit_dt
    a = sig + h * de / tau
    A = abs(a)
    if A == 0.0:
        return 0.0
    c = h * (1.0 + 0.5 * h / tau) * k
    inv_p = 1.0 / p
    special = abs(inv_p - 2.5) < 1e-15   # alpha = 0.7 (Table I): r^2.5 = r r sqrt(r), no pow()
    r = min(A / c, math.pow(A, p))
    for _ in range(100):
        if special:
            sr = math.sqrt(r)
            rp = r * r * sr
            drp = 2.5 * r * sr
        else:
            rp = math.pow(r, inv_p)
            drp = inv_p * rp / r if r > 0 else 0.0
        g = rp + c * r - A
        r_new = r - g / (drp + c)
        if r_new <= 0.0:
            r_new = 0.5 * r
        if abs(r_new - r) <= 4e-16 * r:
            r = r_new
            break
        r = r_new
    return -k * r if a > 0 else k * r


@nb.njit(cache=True)
def control_law(th, dth, c_th, s_th, z, phase_one, refs, gains, torque_limit, saturate, implicit_dt, pv, D, L, h,
                work, u):
    """Joint torques u (4) of controller z (0 or 1) at state (th, dth) in absolute coordinates,
    with c_th, s_th the cosines and sines of th. ``work`` is unused (kept for the kernel signature).

    Eq. (7) without any matrix inverse: with ddq_c = v imposed, the absolute accelerations are
    ddth = ddth_v + a e with ddth_v = [v2, 0, v4, v1, v1 + v3] and e = [1, 1, 0, 0, 0] (a = stance
    femur acceleration, the one free direction). The unactuated equation (generalised force on q5,
    the sum of the absolute-coordinate equations, is zero) fixes
    a = -(1^T D ddth_v + 1^T h) / (1^T D e); the torques then follow from tau_abs = D ddth + h and
    tau_abs = T^-T B u. This equals (S D^-1 B)^-1 (v + S D^-1 (C dq + G)) exactly.
    """
    dynamics_trig(c_th, s_th, dth, pv, D, h)
    for i in range(5):
        for j in range(i):
            D[j, i] = D[i, j]
    # outputs q_c = [theta_2, q3, q4, theta_5] and their rates
    y0 = th[3]
    y1 = th[0] - th[1]
    y2 = th[4] - th[3]
    y3 = th[2]
    dy0 = dth[3]
    dy1 = dth[0] - dth[1]
    dy2 = dth[4] - dth[3]
    dy3 = dth[2]
    if phase_one:
        r0 = refs[z, 0]
        r2 = refs[z, 3]
    else:
        r0 = refs[z, 1]
        r2 = refs[z, 4]
    p0 = 2.0 * gains[0, 2] - 1.0
    v0 = sliding_law(y0 - r0, dy0, gains[0, 0], gains[0, 1], p0, implicit_dt)
    v1 = sliding_law(y1 - refs[z, 2], dy1, gains[1, 0], gains[1, 1], 2.0 * gains[1, 2] - 1.0, implicit_dt)
    v2 = sliding_law(y2 - r2, dy2, gains[2, 0], gains[2, 1], 2.0 * gains[2, 2] - 1.0, implicit_dt)
    v3 = sliding_law(y3 - refs[z, 5], dy3, gains[3, 0], gains[3, 1], 2.0 * gains[3, 2] - 1.0, implicit_dt)
    # ddth_v (a = 0) and the free direction e = [1, 1, 0, 0, 0]
    a0 = v1
    a2 = v3
    a3 = v0
    a4 = v0 + v2
    num = 0.0
    den = 0.0
    for i in range(5):
        num += h[i] + D[i, 0] * a0 + D[i, 2] * a2 + D[i, 3] * a3 + D[i, 4] * a4
        den += D[i, 0] + D[i, 1]
    a = -num / den
    a0 += a
    a1 = a
    # tau_abs = D ddth + h for rows 0, 1, 3, 4 (row 2 follows from the unactuated equation)
    t0 = h[0] + D[0, 0] * a0 + D[0, 1] * a1 + D[0, 2] * a2 + D[0, 3] * a3 + D[0, 4] * a4
    t1 = h[1] + D[1, 0] * a0 + D[1, 1] * a1 + D[1, 2] * a2 + D[1, 3] * a3 + D[1, 4] * a4
    t3 = h[3] + D[3, 0] * a0 + D[3, 1] * a1 + D[3, 2] * a2 + D[3, 3] * a3 + D[3, 4] * a4
    t4 = h[4] + D[4, 0] * a0 + D[4, 1] * a1 + D[4, 2] * a2 + D[4, 3] * a3 + D[4, 4] * a4
    u[2] = t0
    u[3] = t4
    u[0] = t1 + t0
    u[1] = t3 + t4
    if saturate:
        for i in range(4):
            if u[i] > torque_limit:
                u[i] = torque_limit
            elif u[i] < -torque_limit:
                u[i] = -torque_limit


def control_torques(x, controller, config=None, phase_one=None):
    """Python entry point: saturated torques u (4, N m) of ``controller`` (1 or 2) at state x.

    ``phase_one`` overrides the reference-set choice (default: the configured phase rule).
    """
    from .config import DEFAULT_CONFIG
    from .model import T_Q_TO_ABS, model_arrays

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
    control_law(th, dth, np.cos(th), np.sin(th), c - 1, p1, REFERENCES_RAD, GAINS, cfg.torque_limit, cfg.saturation == "clip",
                implicit_dt, model_arrays(cfg), np.empty((5, 5)), np.zeros((5, 5)), np.empty(5), np.empty(64), u)
    return u


__all__ = ["CONTROLLERS", "GAINS", "REFERENCES_DEG", "REFERENCES_RAD", "S_OUTPUT", "B_INPUT",
           "validate_controller", "control_torques"]
