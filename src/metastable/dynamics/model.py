"""Five-link planar point-foot biped (RABBIT-like): dynamics, kinematics, impact map, relabelling.

Derivation (by hand, in absolute link angles; this module is its own generator)
-------------------------------------------------------------------------------
Conventions are those of SPEC.md section 2: world x forward, y up; an absolute angle theta is
measured counter-clockwise from the upward vertical and a link at angle theta points along
``e(theta) = (-sin theta, cos theta)`` from its proximal joint. The five absolute angles, in the
order used internally, are

    th = [theta_t1 (stance tibia), theta_1 (stance femur), theta_5 (torso),
          theta_2 (swing femur), theta_t2 (swing tibia)] = T q,

with ``T`` the constant integer matrix of :data:`T_Q_TO_ABS` (theta_t1 = q1+q3+q5, theta_1 = q1+q5,
theta_5 = q5, theta_2 = q2+q5, theta_t2 = q2+q4+q5). With the stance foot at the origin every point
of the robot is a constant combination ``p = sum_i a_i e(th_i)``; e.g. the hip is
``-L_t e(th_t1) - L_f e(th_1)``. For centres of mass with coefficients ``a_ki`` (link k, angle i),
the kinetic energy is

    T = 1/2 sum_ij M_ij cos(th_i - th_j) dth_i dth_j + 1/2 sum_i I_i dth_i^2,
    M_ij = sum_k m_k a_ki a_kj,

and the potential energy ``V = g sum_i mb_i cos th_i`` with ``mb_i = sum_k m_k a_ki``. Lagrange's
equations give, in absolute coordinates,

    D_abs(th) ddth + h_abs(th, dth) = tau_abs,
    D_abs_ij = M_ij cos(th_i - th_j) + I_i delta_ij (+ rotor inertia),
    h_abs_i  = sum_j M_ij sin(th_i - th_j) dth_j^2 - g mb_i sin th_i,

and the joint torques u (acting on the relative angles q1..q4, B = [I4; 0]) enter as
``tau_abs = T^-T B u``. The relative-coordinate model of the paper's eq. (1) follows exactly:
``D(q) = T^T D_abs T`` and ``C(q, dq) dq + G(q) = T^T h_abs``. Reflected rotor inertia ``J_r`` on
each actuated relative joint adds ``diag(J_r, J_r, J_r, J_r, 0)`` to ``D(q)``.

The rigid impact (SPEC.md section 4) uses extended coordinates (th, p) with p the stance-foot
position; its inertia couples the foot velocity through ``mb_i e'(th_i)``. It is solved in the
same absolute coordinates (the impact equations are invariant under the linear change q -> th).

Numba kernels take a packed parameter vector (see :func:`model_arrays`) and preallocated work
arrays, so that nothing allocates inside the integration loop.
"""

from __future__ import annotations

import functools
import math

import numba as nb
import numpy as np

from metastable.config import DEFAULT_CONFIG, ModelConfig

# theta = T q  (absolute link angles from the paper's coordinates)
T_Q_TO_ABS = np.array(
    [[1, 0, 1, 0, 1],   # stance tibia
     [1, 0, 0, 0, 1],   # stance femur (theta_1)
     [0, 0, 0, 0, 1],   # torso (theta_5)
     [0, 1, 0, 0, 1],   # swing femur (theta_2)
     [0, 1, 0, 1, 1]],  # swing tibia
    dtype=float)
T_ABS_TO_Q = np.linalg.inv(T_Q_TO_ABS).round()
B_INPUT = np.vstack([np.eye(4), np.zeros((1, 4))])
"""Input matrix B of eq. (1): u1..u4 act on q1..q4."""
RELABEL = np.array([[0, 1, 0, 0, 0], [1, 0, 0, 0, 0], [0, 0, 0, 1, 0], [0, 0, 1, 0, 0], [0, 0, 0, 0, 1]],
                   dtype=float)
"""Relabelling matrix R of eq. (4): swaps (q1, q2) and (q3, q4)."""

# Named points (rows of the point-coefficient table).
POINT_NAMES = ("knee1", "hip", "knee2", "foot2", "torso_top")
P_KNEE1, P_HIP, P_KNEE2, P_FOOT2, P_TORSO_TOP = range(5)

# Layout of the packed parameter vector.
_OFF_MM = 0          # 25: M_ij
_OFF_DC = 25         # 25: constant part of D_abs (link inertias + rotor)
_OFF_GC = 50         # 5: g * mb_i
_OFF_MB = 55         # 5: mb_i
_OFF_MTOT = 60       # 1: total mass
_OFF_PTS = 61        # 25: point coefficients (5 points x 5 angles)
_OFF_G = 86          # 1: gravity
PV_SIZE = 87


def _link_tables(p: dict):
    """COM coefficient rows, masses and inertias of the five links, point coefficient rows."""
    Lt, Lf, LT = p["L_tibia"], p["L_femur"], p["L_torso"]
    ct, cf, cT = p["c_tibia"], p["c_femur"], p["c_torso"]
    com = np.array([
        [-(Lt - ct), 0, 0, 0, 0],        # stance tibia (COM ct below the knee)
        [-Lt, -Lf + cf, 0, 0, 0],        # stance femur (COM cf below the hip)
        [-Lt, -Lf, cT, 0, 0],            # torso
        [-Lt, -Lf, 0, cf, 0],            # swing femur
        [-Lt, -Lf, 0, Lf, ct],           # swing tibia
    ])
    masses = np.array([p["m_tibia"], p["m_femur"], p["m_torso"], p["m_femur"], p["m_tibia"]])
    inertias = np.array([p["I_tibia"], p["I_femur"], p["I_torso"], p["I_femur"], p["I_tibia"]])
    pts = np.array([
        [-Lt, 0, 0, 0, 0],               # knee1
        [-Lt, -Lf, 0, 0, 0],             # hip
        [-Lt, -Lf, 0, Lf, 0],            # knee2
        [-Lt, -Lf, 0, Lf, Lt],           # foot2 (swing foot)
        [-Lt, -Lf, LT, 0, 0],            # torso top
    ])
    return com, masses, inertias, pts


@functools.lru_cache(maxsize=64)
def model_arrays(config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Packed parameter vector (float64, read-only) used by every numba kernel."""
    com, masses, inertias, pts = _link_tables(config.link_parameters)
    Mm = (com * masses[:, None]).T @ com
    Jr = T_ABS_TO_Q.T @ np.diag([config.rotor_inertia] * 4 + [0.0]) @ T_ABS_TO_Q
    Dc = np.diag(inertias) + Jr
    mb = masses @ com
    pv = np.zeros(PV_SIZE)
    pv[_OFF_MM:_OFF_MM + 25] = Mm.ravel()
    pv[_OFF_DC:_OFF_DC + 25] = Dc.ravel()
    pv[_OFF_GC:_OFF_GC + 5] = config.gravity * mb
    pv[_OFF_MB:_OFF_MB + 5] = mb
    pv[_OFF_MTOT] = masses.sum()
    pv[_OFF_PTS:_OFF_PTS + 25] = pts.ravel()
    pv[_OFF_G] = config.gravity
    pv.flags.writeable = False
    return pv


# ----------------------------------------------------------------------------- numba kernels

@nb.njit(cache=True, inline="always")
def q_to_abs(q, th):
    """Absolute link angles from the paper's coordinates, th = T q (module docstring).

    Parameters
    ----------
    q : (5,) array
        q1..q5 [rad] (or rates [rad/s]: the map is linear).
    th : (5,) array
        Out: [theta_t1, theta_1, theta_5, theta_2, theta_t2].
    """
    th[0] = q[0] + q[2] + q[4]
    th[1] = q[0] + q[4]
    th[2] = q[4]
    th[3] = q[1] + q[4]
    th[4] = q[1] + q[3] + q[4]


@nb.njit(cache=True, inline="always")
def abs_to_q(th, q):
    """The paper's coordinates from the absolute link angles, q = T^-1 th (inverse of :func:`q_to_abs`).

    Parameters
    ----------
    th : (5,) array
        Absolute angles [rad] (or rates).
    q : (5,) array
        Out: q1..q5.
    """
    q[4] = th[2]
    q[0] = th[1] - th[2]
    q[1] = th[3] - th[2]
    q[2] = th[0] - th[1]
    q[3] = th[4] - th[3]


@nb.njit(cache=True, inline="always")
def torque_to_abs_lane(u, tau, l):
    """Generalised forces in absolute coordinates, tau_abs = T^-T B u (eq. 1's B u), lane l of
    u (4, W) [N m] into tau (5, W) [N m]."""
    tau[0, l] = u[2, l]
    tau[1, l] = u[0, l] - u[2, l]
    tau[2, l] = -u[0, l] - u[1, l]
    tau[3, l] = u[1, l] - u[3, l]
    tau[4, l] = u[3, l]


@nb.njit(cache=True)
def torque_to_abs(u, tau):
    """Generalised forces in absolute coordinates, tau_abs = T^-T B u (eq. 1's B u).

    Parameters
    ----------
    u : (4,) array
        Joint torques u1..u4 [N m].
    tau : (5,) array
        Out [N m].
    """
    torque_to_abs_lane(u.reshape((4, 1)), tau.reshape((5, 1)), 0)


@nb.njit(cache=True, inline="always")
def chol5(A, L):
    """Cholesky factor of a symmetric positive definite 5x5 matrix.

    Parameters
    ----------
    A : (5, 5) array
        Lower triangle read.
    L : (5, 5) array
        Out: lower-triangular L with L L^T = A (upper part not written).
    """
    for j in range(5):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, 5):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d


@nb.njit(cache=True, inline="always")
def cholsolve5(L, b, x):
    """Solve L L^T x = b.

    Parameters
    ----------
    L : (5, 5) array
        Cholesky factor (:func:`chol5`).
    b : (5,) array
    x : (5,) array
        Out; may alias b.
    """
    for i in range(5):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(4, -1, -1):
        s = x[i]
        for k in range(i + 1, 5):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@nb.njit(cache=True, _nrt=False)
def gauss_solve(A, b, n):
    """Solve A x = b in place for the leading n x n block, Gaussian elimination with partial pivoting.

    Parameters
    ----------
    A : (m, m) array, m >= n
        Overwritten.
    b : (m,) array
        Right-hand side; overwritten with x.
    n : int
    """
    for col in range(n):
        piv = col
        best = abs(A[col, col])
        for r in range(col + 1, n):
            val = abs(A[r, col])
            if val > best:
                best = val
                piv = r
        if piv != col:
            for k in range(n):
                tmp = A[col, k]
                A[col, k] = A[piv, k]
                A[piv, k] = tmp
            tmp = b[col]
            b[col] = b[piv]
            b[piv] = tmp
        for r in range(col + 1, n):
            f = A[r, col] / A[col, col]
            for k in range(col, n):
                A[r, k] -= f * A[col, k]
            b[r] -= f * b[col]
    for r in range(n - 1, -1, -1):
        s = b[r]
        for k in range(r + 1, n):
            s -= A[r, k] * b[k]
        b[r] = s / A[r, r]


@nb.njit(cache=True, inline="always")
def trig5(th, c, s):
    """c[i] = cos(th[i]), s[i] = sin(th[i]) for five angles [rad]."""
    for i in range(5):
        c[i] = math.cos(th[i])
        s[i] = math.sin(th[i])


@nb.njit(cache=True, inline="always")
def dynamics_trig(c, s, dth, pv, D, h):
    """D_abs and h_abs of eq. (1) in absolute coordinates from precomputed cos/sin.

    Parameters
    ----------
    c, s : (5,) arrays
        cos and sin of the absolute angles.
    dth : (5,) array
        Absolute rates [rad/s].
    pv : packed model parameters (:func:`model_arrays`).
    D : (5, 5) array
        Out: lower triangle of D_abs [kg m^2].
    h : (5,) array
        Out: h_abs [N m] (Coriolis/centrifugal + gravity).
    """
    for i in range(5):
        acc = -pv[_OFF_GC + i] * s[i]
        ci = c[i]
        si = s[i]
        for j in range(5):
            m = pv[_OFF_MM + 5 * i + j]
            if j <= i:
                D[i, j] = m * (ci * c[j] + si * s[j]) + pv[_OFF_DC + 5 * i + j]
            acc += m * (si * c[j] - ci * s[j]) * (dth[j] * dth[j])
        h[i] = acc


@nb.njit(cache=True)
def dynamics_abs(th, dth, pv, D, h):
    """D_abs(th) (full, symmetric) [kg m^2] and h_abs(th, dth) [N m] of eq. (1) in absolute coordinates.

    Parameters
    ----------
    th, dth : (5,) arrays
        Absolute angles [rad] and rates [rad/s].
    pv : packed model parameters.
    D : (5, 5) array, out
    h : (5,) array, out
    """
    c = np.empty(5)
    s = np.empty(5)
    trig5(th, c, s)
    dynamics_trig(c, s, dth, pv, D, h)
    for i in range(5):
        for j in range(i):
            D[j, i] = D[i, j]


@nb.njit(cache=True)
def accel_trig(c, s, dth, tau, pv, D, L, h, ddth):
    """Absolute angular accelerations [rad/s^2] of eq. (1) from precomputed cos/sin.

    Parameters
    ----------
    c, s : (5,) arrays
        cos and sin of the absolute angles.
    dth : (5,) array
        Rates [rad/s].
    tau : (5,) array
        Generalised forces tau_abs [N m].
    pv : packed model parameters.
    D, L, h : scratch (5, 5), (5, 5), (5,)
    ddth : (5,) array, out
    """
    dynamics_trig(c, s, dth, pv, D, h)
    chol5(D, L)
    for i in range(5):
        ddth[i] = tau[i] - h[i]
    cholsolve5(L, ddth, ddth)


@nb.njit(cache=True)
def accel_abs(th, dth, tau, pv, D, L, h, ddth):
    """Absolute angular accelerations [rad/s^2] of eq. (1) for generalised forces tau_abs [N m].

    Parameters
    ----------
    th, dth : (5,) arrays
        Absolute angles [rad] and rates [rad/s].
    tau : (5,) array
    pv : packed model parameters.
    D, L, h : scratch (5, 5), (5, 5), (5,)
    ddth : (5,) array, out
    """
    c = np.empty(5)
    s = np.empty(5)
    trig5(th, c, s)
    accel_trig(c, s, dth, tau, pv, D, L, h, ddth)


@nb.njit(cache=True, inline="always")
def point_position(th, pv, k):
    """Position of a named point relative to the stance foot.

    Parameters
    ----------
    th : (5,) array
        Absolute angles [rad].
    pv : packed model parameters.
    k : int
        Point index of :data:`POINT_NAMES`.

    Returns
    -------
    x, y : float
        [m], p = sum_i a_ki e(th_i) with e(th) = (-sin th, cos th).
    """
    x = 0.0
    y = 0.0
    for i in range(5):
        a = pv[_OFF_PTS + 5 * k + i]
        x -= a * math.sin(th[i])
        y += a * math.cos(th[i])
    return x, y


@nb.njit(cache=True)
def stance_force(th, dth, ddth, pv):
    """Ground reaction force on the stance foot (:func:`stance_force_lane`) from 1-D arrays.

    Parameters
    ----------
    th, dth, ddth : (5,) arrays
        Absolute angles [rad], rates [rad/s] and accelerations [rad/s^2].
    pv : packed model parameters.

    Returns
    -------
    Fx, Fy : float
        [N], world axes.
    """
    c = np.empty((5, 1))
    s = np.empty((5, 1))
    for i in range(5):
        c[i, 0] = math.cos(th[i])
        s[i, 0] = math.sin(th[i])
    return stance_force_lane(c, s, dth.reshape((5, 1)), ddth.reshape((5, 1)), 0, pv)


@nb.njit(cache=True)
def impact_abs(th, dth, pv, dth_plus, foot_vel, impulse):
    """Rigid impact of the swing foot (Westervelt-Grizzle), before relabelling (eq. 3).

    Parameters
    ----------
    th, dth : (5,) arrays
        Pre-impact absolute angles [rad] and rates [rad/s].
    pv : packed model parameters.
    dth_plus : (5,) array
        Out: absolute rates just after the impact [rad/s].
    foot_vel : (2,) array
        Out: velocity of the former stance foot after the impact [m/s].
    impulse : (2,) array
        Out: impulse on the swing foot, world (x, y) [N s].

    Notes
    -----
    Solves [D_e -E2^T; E2 0][dq_e+; F2] = [D_e dq_e-; 0] in absolute coordinates (SPEC.md
    section 4); :func:`impact_abs_into` with work arrays of its own.
    """
    impact_abs_into(th, dth, pv, np.empty((9, 9)), np.empty(9), np.empty((5, 5)), np.empty(5), np.empty(5),
                    np.empty(5), dth_plus, foot_vel, impulse)


@nb.njit(cache=True, _nrt=False)
def impact_abs_into(th, dth, pv, A, rhs, D, h, c, s, dth_plus, foot_vel, impulse):
    """:func:`impact_abs` with the caller's work arrays (nothing allocated).

    Parameters
    ----------
    th, dth, pv, dth_plus, foot_vel, impulse
        As :func:`impact_abs`.
    A : (9, 9) array
    rhs : (9,) array
    D : (5, 5) array
    h, c, s : (5,) arrays
        Work arrays.
    """
    for i in range(9):
        rhs[i] = 0.0
        for j in range(9):
            A[i, j] = 0.0
    trig5(th, c, s)
    dynamics_trig(c, s, dth, pv, D, h)
    for i in range(5):
        for j in range(i):
            D[j, i] = D[i, j]
    mtot = pv[_OFF_MTOT]
    for i in range(5):
        for j in range(5):
            A[i, j] = D[i, j]
        ci = math.cos(th[i])
        si = math.sin(th[i])
        mb = pv[_OFF_MB + i]
        A[i, 5] = -mb * ci
        A[i, 6] = -mb * si
        A[5, i] = -mb * ci
        A[6, i] = -mb * si
        af = pv[_OFF_PTS + 5 * P_FOOT2 + i]
        # E2 = d foot2 / d (th, p): rows x, y
        A[7, i] = -af * ci
        A[8, i] = -af * si
        A[i, 7] = af * ci
        A[i, 8] = af * si
    A[5, 5] = mtot
    A[6, 6] = mtot
    A[7, 5] = 1.0
    A[8, 6] = 1.0
    A[5, 7] = -1.0
    A[6, 8] = -1.0
    for i in range(7):
        acc = 0.0
        for j in range(5):
            acc += A[i, j] * dth[j]
        rhs[i] = acc
    gauss_solve(A, rhs, 9)
    for i in range(5):
        dth_plus[i] = rhs[i]
    foot_vel[0] = rhs[5]
    foot_vel[1] = rhs[6]
    impulse[0] = rhs[7]
    impulse[1] = rhs[8]


@nb.njit(cache=True, inline="always")
def relabel_abs(th, out):
    """Relabelling (eq. 4) in absolute coordinates: the two tibias and the two femurs swap.

    Parameters
    ----------
    th : (5,) array
        Absolute angles (or rates).
    out : (5,) array
        Out: may alias th.
    """
    a0 = th[0]; a1 = th[1]; a2 = th[2]; a3 = th[3]; a4 = th[4]
    out[0] = a4
    out[1] = a3
    out[2] = a2
    out[3] = a1
    out[4] = a0


# ----------------------------------------------------------------------------- lane kernels
#
# The step map integrates several walkers ("lanes") in lockstep. A lane kernel takes arrays whose
# last axis is the lane, (5, W) for angles, rates and their cos/sin, (5, 5, W) for matrices, and
# works on the lanes l0..l1-1 with the lane loop innermost: the lanes' arithmetic chains are
# independent, so the CPU overlaps them (the Cholesky factorisation and the substitutions are
# chains of square roots and divisions, latency-bound for a single walker). Every lane computes
# exactly the scalar formulas above in the same order, so a lane's results do not depend on the
# other lanes or on W, bit for bit. They allocate nothing and are compiled without reference
# counting (``_nrt=False``), so a call costs no more than its arguments.

@nb.njit(cache=True, _nrt=False, inline="always")
def trig_lanes(th, c, s, l0, l1):
    """cos and sin of the five absolute angles of lanes l0..l1-1.

    Parameters
    ----------
    th : (5, W) array
        [rad]
    c, s : (5, W) arrays, out
    l0, l1 : int
    """
    for i in range(5):
        for l in range(l0, l1):
            c[i, l] = math.cos(th[i, l])
            s[i, l] = math.sin(th[i, l])


@nb.njit(cache=True, _nrt=False, inline="always")
def dynamics_lanes(c, s, dth, pv, D, h, l0, l1):
    """Lagrangian dynamics D_abs ddth + h_abs = tau_abs of eq. (1) in absolute coordinates.

    Parameters
    ----------
    c, s : (5, W) cos and sin of the absolute link angles th.
    dth : (5, W) absolute angular rates [rad/s].
    pv : packed model parameters (:func:`model_arrays`).
    D : (5, 5, W) out, lower triangle of D_abs(th) [kg m^2] (upper triangle not written).
    h : (5, W) out, h_abs(th, dth) = Coriolis/centrifugal + gravity terms [N m].
    l0, l1 : the lanes l0..l1-1 to compute.

    D_abs_ij = M_ij cos(th_i - th_j) + Dc_ij and h_abs_i = sum_j M_ij sin(th_i - th_j) dth_j^2
    - g mb_i sin th_i (module docstring), with the angle differences expanded in c and s so that
    no trigonometric function is evaluated here.
    """
    for i in range(5):
        g = -pv[_OFF_GC + i]
        for l in range(l0, l1):
            h[i, l] = g * s[i, l]
        for j in range(5):
            m = pv[_OFF_MM + 5 * i + j]
            if j <= i:
                dc = pv[_OFF_DC + 5 * i + j]
                for l in range(l0, l1):
                    D[i, j, l] = m * (c[i, l] * c[j, l] + s[i, l] * s[j, l]) + dc
            for l in range(l0, l1):
                h[i, l] += m * (s[i, l] * c[j, l] - c[i, l] * s[j, l]) * (dth[j, l] * dth[j, l])


@nb.njit(cache=True, _nrt=False, inline="always")
def accel_lanes(D, L, h, tau, ddth, l0, l1):
    """Solve eq. (1), D_abs ddth = tau_abs - h_abs, for the absolute angular accelerations.

    Parameters
    ----------
    D : (5, 5, W) lower triangle of D_abs [kg m^2] (:func:`dynamics_lanes`).
    L : (5, 5, W) out, its Cholesky factor (lower).
    h : (5, W) h_abs [N m].
    tau : (5, W) generalised forces tau_abs = T^-T B u [N m] (:func:`torque_to_abs`).
    ddth : (5, W) out, absolute angular accelerations [rad/s^2].
    l0, l1 : the lanes l0..l1-1 to compute.

    The arithmetic is that of :func:`chol5` and :func:`cholsolve5`, lane by lane.
    """
    for j in range(5):
        for l in range(l0, l1):
            acc = D[j, j, l]
            for k in range(j):
                acc -= L[j, k, l] * L[j, k, l]
            L[j, j, l] = math.sqrt(acc)
        for i in range(j + 1, 5):
            for l in range(l0, l1):
                acc = D[i, j, l]
                for k in range(j):
                    acc -= L[i, k, l] * L[j, k, l]
                L[i, j, l] = acc / L[j, j, l]
    # forward substitution L y = tau - h, then back substitution L^T ddth = y
    for i in range(5):
        for l in range(l0, l1):
            acc = tau[i, l] - h[i, l]
            for k in range(i):
                acc -= L[i, k, l] * ddth[k, l]
            ddth[i, l] = acc / L[i, i, l]
    for i in range(4, -1, -1):
        for l in range(l0, l1):
            acc = ddth[i, l]
            for k in range(i + 1, 5):
                acc -= L[k, i, l] * ddth[k, l]
            ddth[i, l] = acc / L[i, i, l]


@nb.njit(cache=True, inline="always")
def point_position_lane(c, s, l, pv, k):
    """Position of a named point relative to the stance foot, for lane l of cos/sin arrays.

    Parameters
    ----------
    c, s : (5, W) arrays
        cos and sin of the absolute angles.
    l : int
        Lane.
    pv : packed model parameters.
    k : int
        Point index of :data:`POINT_NAMES`.

    Returns
    -------
    x, y : float
        [m]; the arithmetic of :func:`point_position`.
    """
    x = 0.0
    y = 0.0
    for i in range(5):
        a = pv[_OFF_PTS + 5 * k + i]
        x -= a * s[i, l]
        y += a * c[i, l]
    return x, y


@nb.njit(cache=True, inline="always")
def stance_force_lane(c, s, dth, ddth, l, pv):
    """Ground reaction force on the stance foot of lane l in single support.

    Parameters
    ----------
    c, s : (5, W) arrays
        cos and sin of the absolute angles.
    dth, ddth : (5, W) arrays
        Rates [rad/s] and accelerations [rad/s^2].
    l : int
        Lane.
    pv : packed model parameters.

    Returns
    -------
    Fx, Fy : float
        F = M_tot (p_com'' + g y) [N], world axes (SPEC.md section 5, validity condition 1), with
        p_com'' = sum_i mb_i (ddth_i e'(th_i) - dth_i^2 e(th_i)) / M_tot and e' = (-cos, -sin).
    """
    ax = 0.0
    ay = 0.0
    for i in range(5):
        b = pv[_OFF_MB + i]
        w = dth[i, l] * dth[i, l]
        dd = ddth[i, l]
        ax += b * (-dd * c[i, l] + w * s[i, l])
        ay += b * (-dd * s[i, l] - w * c[i, l])
    return ax, ay + pv[_OFF_MTOT] * pv[_OFF_G]


# ----------------------------------------------------------------------------- Python API

def _check_q(q, name="q"):
    """q as float64 (5,), or ValueError when it has another shape or non-finite values."""
    a = np.asarray(q, dtype=float)
    if a.shape != (5,):
        raise ValueError(f"{name} must have 5 values (q1..q5), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a}")
    return a


def mass_matrix(q, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """D(q) of eq. (1) in the paper's coordinates, 5x5 [kg m^2]."""
    q = _check_q(q)
    pv = model_arrays(config)
    D = np.empty((5, 5))
    h = np.empty(5)
    dynamics_abs(T_Q_TO_ABS @ q, np.zeros(5), pv, D, h)
    return T_Q_TO_ABS.T @ D @ T_Q_TO_ABS


def bias_forces(q, dq, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """C(q, dq) dq + G(q) of eq. (1), 5 values [N m]."""
    q = _check_q(q)
    dq = _check_q(dq, "dq")
    pv = model_arrays(config)
    D = np.empty((5, 5))
    h = np.empty(5)
    dynamics_abs(T_Q_TO_ABS @ q, T_Q_TO_ABS @ dq, pv, D, h)
    return T_Q_TO_ABS.T @ h


def gravity_forces(q, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """G(q) of eq. (1) [N m]."""
    return bias_forces(q, np.zeros(5), config)


def forward_dynamics(q, dq, u, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """ddq = D^-1 (B u - C dq - G) for joint torques u (4 values, N m)."""
    u = np.asarray(u, dtype=float)
    if u.shape != (4,):
        raise ValueError(f"u must have 4 torques, got shape {u.shape}")
    return np.linalg.solve(mass_matrix(q, config), B_INPUT @ u - bias_forces(q, dq, config))


def points(q, config: ModelConfig = DEFAULT_CONFIG) -> dict:
    """Positions (x, y) [m] of the stance foot (origin) and every named point, stance foot at 0."""
    q = _check_q(q)
    pv = model_arrays(config)
    th = T_Q_TO_ABS @ q
    out = {"foot1": np.zeros(2)}
    for k, name in enumerate(POINT_NAMES):
        out[name] = np.array(point_position(th, pv, k))
    return out


def com_position(q, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Centre of mass (x, y) [m] relative to the stance foot."""
    q = _check_q(q)
    pv = model_arrays(config)
    th = T_Q_TO_ABS @ q
    mb = pv[_OFF_MB:_OFF_MB + 5]
    return np.array([-(mb * np.sin(th)).sum(), (mb * np.cos(th)).sum()]) / pv[_OFF_MTOT]


def swing_foot_jacobian(q, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """d foot2 / d q, 2x5 (rows: world x, y)."""
    q = _check_q(q)
    pv = model_arrays(config)
    th = T_Q_TO_ABS @ q
    a = pv[_OFF_PTS + 5 * P_FOOT2:_OFF_PTS + 5 * P_FOOT2 + 5]
    J_abs = np.vstack([-a * np.cos(th), -a * np.sin(th)])
    return J_abs @ T_Q_TO_ABS


def total_energy(x, config: ModelConfig = DEFAULT_CONFIG) -> float:
    """Kinetic + potential energy [J] of state x (stance foot fixed at the origin)."""
    x = np.asarray(x, dtype=float)
    q, dq = x[:5], x[5:]
    pv = model_arrays(config)
    D = mass_matrix(q, config)
    th = T_Q_TO_ABS @ q
    V = pv[_OFF_G] * (pv[_OFF_MB:_OFF_MB + 5] * np.cos(th)).sum()
    return 0.5 * dq @ D @ dq + V


def stance_foot_force(x, u, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Ground reaction force (world x, y) [N] on the stance foot in single support."""
    x = np.asarray(x, dtype=float)
    ddq = forward_dynamics(x[:5], x[5:], u, config)
    pv = model_arrays(config)
    return np.array(stance_force(T_Q_TO_ABS @ x[:5], T_Q_TO_ABS @ x[5:], T_Q_TO_ABS @ ddq, pv))


def relabel(x) -> np.ndarray:
    """Relabelling of eq. (4) applied to a state (angles and rates): q+ = R q, dq+ = R dq."""
    x = np.asarray(x, dtype=float)
    if x.shape != (10,):
        raise ValueError(f"state must have 10 values, got shape {x.shape}")
    return np.concatenate([RELABEL @ x[:5], RELABEL @ x[5:]])


def impact(x_pre, config: ModelConfig = DEFAULT_CONFIG):
    """Rigid impact map Delta before relabelling.

    Returns ``(dq_plus, former_stance_foot_velocity, impulse)``: joint rates just after impact in
    the pre-impact labelling (the swing foot of x_pre is the new pivot), the velocity (x, y) [m/s]
    of the former stance foot, and the impulse (x, y) [N s] the ground applies to the swing foot.
    """
    x = np.asarray(x_pre, dtype=float)
    if x.shape != (10,) or not np.all(np.isfinite(x)):
        raise ValueError("x_pre must be 10 finite values")
    pv = model_arrays(config)
    dth_plus = np.empty(5)
    fv = np.empty(2)
    imp = np.empty(2)
    impact_abs(T_Q_TO_ABS @ x[:5], T_Q_TO_ABS @ x[5:], pv, dth_plus, fv, imp)
    return T_ABS_TO_Q @ dth_plus, fv, imp


def impact_and_relabel(x_pre, config: ModelConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Post-impact state x+ = relabel(Delta(x-)) (eqs. 3-4), the stance foot being the new pivot."""
    x = np.asarray(x_pre, dtype=float)
    dq_plus, _, _ = impact(x, config)
    return relabel(np.concatenate([x[:5], dq_plus]))
