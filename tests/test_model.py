"""The five-link model against pinocchio, energy, momentum and the impact map."""

import math

import numpy as np
import pytest

from metastable.dynamics import model
from metastable.config import DEFAULT_CONFIG, REFLECTED_ROTOR_INERTIA, ModelConfig
from metastable.dynamics.model import T_Q_TO_ABS, accel_abs, model_arrays, torque_to_abs

pin = pytest.importorskip("pinocchio")


def _pin_model(cfg: ModelConfig):
    """Planar chain in pinocchio's x-z plane, rooted at the stance foot.

    Pinocchio coordinates psi (rotations about +y): psi = K q + c with
    psi = [-(theta_t1 + pi), q3, q1 + pi, q1 - q2 + pi, -q4] (a rotation about +y by beta is a
    counter-clockwise rotation by -beta in this project's x-y convention).
    """
    p = cfg.link_parameters
    Lt, Lf = p["L_tibia"], p["L_femur"]
    m = pin.Model()

    def body(jid, mass, com_z, inertia):
        m.appendBodyToJoint(jid, pin.Inertia(mass, np.array([0.0, 0.0, com_z]), np.diag([inertia] * 3)),
                            pin.SE3.Identity())

    up = lambda d: pin.SE3(np.eye(3), np.array([0.0, 0.0, d]))  # noqa: E731
    j1 = m.addJoint(0, pin.JointModelRY(), pin.SE3.Identity(), "ankle")            # stance tibia, foot -> knee
    body(j1, p["m_tibia"], Lt - p["c_tibia"], p["I_tibia"])
    j2 = m.addJoint(j1, pin.JointModelRY(), up(Lt), "knee1")                      # stance femur, knee -> hip
    body(j2, p["m_femur"], Lf - p["c_femur"], p["I_femur"])
    j3 = m.addJoint(j2, pin.JointModelRY(), up(Lf), "hip_torso")                  # torso
    body(j3, p["m_torso"], p["c_torso"], p["I_torso"])
    j4 = m.addJoint(j2, pin.JointModelRY(), up(Lf), "hip2")                       # swing femur, hip -> knee
    body(j4, p["m_femur"], p["c_femur"], p["I_femur"])
    j5 = m.addJoint(j4, pin.JointModelRY(), up(Lf), "knee2")                      # swing tibia, knee -> foot
    body(j5, p["m_tibia"], p["c_tibia"], p["I_tibia"])
    fid = m.addFrame(pin.Frame("foot2", j5, up(Lt), pin.FrameType.OP_FRAME))
    K = np.array([[-1, 0, -1, 0, -1],
                  [0, 0, 1, 0, 0],
                  [1, 0, 0, 0, 0],
                  [1, -1, 0, 0, 0],
                  [0, 0, 0, -1, 0]], dtype=float)
    c = np.array([-math.pi, 0.0, math.pi, math.pi, 0.0])
    return m, fid, K, c


def _random_configs(n, seed=1):
    rng = np.random.default_rng(seed)
    q = np.column_stack([rng.uniform(2.4, 3.6, n), rng.uniform(2.6, 4.2, n), rng.uniform(-0.6, 0.3, n),
                         rng.uniform(-1.2, 0.1, n), rng.uniform(-0.5, 0.5, n)])
    dq = rng.normal(0, 2.0, (n, 5))
    return q, dq


@pytest.mark.parametrize("cfg", [DEFAULT_CONFIG, ModelConfig(parameter_set="rabbit"), ModelConfig(parameter_set="hzd")],
                         ids=["default_rabbit_tibia_distal", "rabbit", "hzd"])
def test_mass_matrix_bias_and_jacobian_match_pinocchio(cfg):
    m, fid, K, c = _pin_model(cfg)
    data = m.createData()
    for q, dq in zip(*_random_configs(25)):
        psi = K @ q + c
        dpsi = K @ dq
        M = pin.crba(m, data, psi)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(model.mass_matrix(q, cfg), K.T @ M @ K, atol=1e-10, rtol=0)
        nle = pin.nonLinearEffects(m, data, psi, dpsi)
        np.testing.assert_allclose(model.bias_forces(q, dq, cfg), K.T @ nle, atol=1e-10, rtol=0)
        pin.computeJointJacobians(m, data, psi)
        pin.updateFramePlacements(m, data)
        J = pin.getFrameJacobian(m, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(model.swing_foot_jacobian(q, cfg), J[[0, 2], :] @ K, atol=1e-10, rtol=0)
        foot = data.oMf[fid].translation
        np.testing.assert_allclose(model.points(q, cfg)["foot2"], foot[[0, 2]], atol=1e-12)


def test_conventions_of_spec_section_2():
    # theta = pi: femur straight down; stance leg vertical and straight -> hip at 0.8 m above the foot
    q = np.array([math.pi, math.pi, 0.0, 0.0, 0.0])
    pts = model.points(q)
    np.testing.assert_allclose(pts["hip"], [0.0, 0.8], atol=1e-12)
    np.testing.assert_allclose(pts["torso_top"], [0.0, 1.425], atol=1e-12)
    # theta_2 = 225 deg: swing femur 45 deg forward of the hip
    q = np.array([math.pi, math.radians(225), 0.0, 0.0, 0.0])
    knee2 = model.points(q)["knee2"] - model.points(q)["hip"]
    np.testing.assert_allclose(knee2, 0.4 * np.array([math.sqrt(0.5), -math.sqrt(0.5)]), atol=1e-12)
    # theta_5 = -15 deg leans the torso forward (+x)
    q = np.array([math.pi + math.radians(15), math.pi, 0.0, 0.0, math.radians(-15)])
    assert (model.points(q)["torso_top"] - model.points(q)["hip"])[0] > 0
    # q4 < 0 flexes the swing knee anatomically: the swing foot moves back (-x) of the knee
    q = np.array([math.pi, math.pi, 0.0, -0.5, 0.0])
    assert model.points(q)["foot2"][0] < model.points(q)["knee2"][0]
    # total mass and leg length of the default set
    assert model_arrays(DEFAULT_CONFIG)[60] == pytest.approx(32.0)


def test_rotor_inertia_adds_to_actuated_diagonal():
    q, _ = _random_configs(1)
    D0 = model.mass_matrix(q[0])
    D1 = model.mass_matrix(q[0], ModelConfig(rotor_inertia=REFLECTED_ROTOR_INERTIA))
    np.testing.assert_allclose(D1 - D0, np.diag([REFLECTED_ROTOR_INERTIA] * 4 + [0.0]), atol=1e-12)


def test_energy_conserved_over_passive_swing():
    """Zero torque, RK4 at 0.1 ms for 0.5 s: total energy constant to 1e-8 relative."""
    import numba as nb

    from metastable.dynamics.model import accel_lanes, dynamics_lanes, trig_lanes
    from metastable.dynamics.step import _new_lanes, _rk4_stages

    @nb.njit
    def rk4_step(w, pv, hs):
        # one integrator step of lane 0, torques held at zero, as the step map takes it
        w.hs[0] = hs
        trig_lanes(w.th, w.c, w.s, 0, 1)
        dynamics_lanes(w.c, w.s, w.dth, pv, w.D, w.h, 0, 1)
        accel_lanes(w.D, w.L, w.h, w.tau, w.a0, 0, 1)
        _rk4_stages(w, pv, 0, 1)
        w.th[:, 0] = w.new_th[:, 0]
        w.dth[:, 0] = w.new_dth[:, 0]

    pv = model_arrays(DEFAULT_CONFIG)
    q0 = np.array([2.9, 3.5, -0.05, -0.4, 0.05])
    dq0 = np.array([-1.5, 1.0, 0.3, -0.5, 0.2])
    x0 = np.concatenate([q0, dq0])
    w = _new_lanes(1)
    w.th[:, 0] = T_Q_TO_ABS @ q0
    w.dth[:, 0] = T_Q_TO_ABS @ dq0
    E0 = model.total_energy(x0)
    worst = 0.0
    for _ in range(5000):
        rk4_step(w, pv, 1e-4)
        x = np.concatenate([np.linalg.solve(T_Q_TO_ABS, w.th[:, 0]), np.linalg.solve(T_Q_TO_ABS, w.dth[:, 0])])
        worst = max(worst, abs(model.total_energy(x) - E0) / abs(E0))
    assert worst < 1e-8


def test_forward_dynamics_equals_kernel_and_torque_map():
    pv = model_arrays(DEFAULT_CONFIG)
    q, dq = _random_configs(5, seed=3)
    rng = np.random.default_rng(0)
    for qi, dqi in zip(q, dq):
        u = rng.normal(0, 20, 4)
        ddq = model.forward_dynamics(qi, dqi, u)
        D = model.mass_matrix(qi)
        np.testing.assert_allclose(D @ ddq + model.bias_forces(qi, dqi), model.B_INPUT @ u, atol=1e-9)
        tau = np.empty(5)
        torque_to_abs(u, tau)
        ddth = np.empty(5)
        accel_abs(T_Q_TO_ABS @ qi, T_Q_TO_ABS @ dqi, tau, pv, np.empty((5, 5)), np.zeros((5, 5)), np.empty(5), ddth)
        np.testing.assert_allclose(np.linalg.solve(T_Q_TO_ABS, ddth), ddq, atol=1e-9)


def test_stance_force_is_total_momentum_rate():
    """F = M_tot (a_com + g y): compare with a finite difference of the COM velocity."""
    q0 = np.array([2.9, 3.5, -0.05, -0.4, 0.05])
    dq0 = np.array([-1.5, 1.0, 0.3, -0.5, 0.2])
    u = np.array([10.0, -5.0, 3.0, 1.0])
    x = np.concatenate([q0, dq0])
    F = model.stance_foot_force(x, u)
    ddq = model.forward_dynamics(q0, dq0, u)
    h = 1e-4
    eps = 1e-5

    def vcom(t):
        q = q0 + dq0 * t + 0.5 * ddq * t * t
        dq = dq0 + ddq * t
        return (model.com_position(q + dq * eps) - model.com_position(q - dq * eps)) / (2 * eps)

    acc = (vcom(h) - vcom(-h)) / (2 * h)
    np.testing.assert_allclose(F, 32.0 * (acc + np.array([0.0, 9.81])), rtol=1e-6, atol=1e-5)


def _angular_momentum_about(x, point, cfg=DEFAULT_CONFIG):
    """Angular momentum (z) of the robot about a fixed world point, stance foot at the origin
    moving with velocity v_foot (given inside x as a tuple)."""
    q, dq, v_foot = x
    com, masses, inertias, _ = model._link_tables(cfg.link_parameters)
    th = T_Q_TO_ABS @ q
    dth = T_Q_TO_ABS @ dq
    H = 0.0
    for k in range(5):
        r = np.array([-(com[k] * np.sin(th)).sum(), (com[k] * np.cos(th)).sum()])
        v = np.array([-(com[k] * dth * np.cos(th)).sum(), -(com[k] * dth * np.sin(th)).sum()]) + v_foot
        d = r - point
        H += masses[k] * (d[0] * v[1] - d[1] * v[0]) + inertias[k] * dth[k]
    return H


def test_impact_conserves_momentum_about_impacting_foot_and_stops_it():
    q0 = np.array([2.86, 3.63, -0.003, -0.37, -0.037])
    dq0 = np.array([-1.73, -0.50, 0.03, 0.02, 0.19])
    x = np.concatenate([q0, dq0])
    dq_plus, v_old, impulse = model.impact(x)
    foot2 = model.points(q0)["foot2"]
    H_before = _angular_momentum_about((q0, dq0, np.zeros(2)), foot2)
    H_after = _angular_momentum_about((q0, dq_plus, v_old), foot2)
    assert H_after == pytest.approx(H_before, rel=1e-10, abs=1e-10)
    # the impacting foot is at rest afterwards: v_foot2 = v_old + J dq+ = 0
    np.testing.assert_allclose(v_old + model.swing_foot_jacobian(q0) @ dq_plus, 0.0, atol=1e-10)
    # linear momentum jump equals the impulse
    com_vel = lambda dq, v: v + (model.com_position(q0 + 1e-7 * dq) - model.com_position(q0 - 1e-7 * dq)) / 2e-7  # noqa: E731
    np.testing.assert_allclose(32.0 * (com_vel(dq_plus, v_old) - com_vel(dq0, 0.0)), impulse, rtol=1e-5, atol=1e-5)
    assert impulse[1] > 0 and v_old[1] > 0


def test_relabel_is_an_involution_and_swaps_legs():
    rng = np.random.default_rng(4)
    x = rng.normal(size=10)
    np.testing.assert_array_equal(model.relabel(model.relabel(x)), x)
    y = model.relabel(x)
    assert (y[0], y[1], y[2], y[3], y[4]) == (x[1], x[0], x[3], x[2], x[4])
    # relabelled swing foot sits where the old stance foot was, seen from the new stance foot
    q = np.array([2.86, 3.63, -0.003, -0.37, -0.037])
    np.testing.assert_allclose(model.points(model.relabel(np.concatenate([q, q]))[:5])["foot2"],
                               -model.points(q)["foot2"], atol=1e-12)


def test_model_api_rejects_bad_input():
    with pytest.raises(ValueError, match="5 values"):
        model.mass_matrix([1, 2, 3])
    with pytest.raises(ValueError, match="finite"):
        model.mass_matrix([1, 2, 3, 4, np.nan])
    with pytest.raises(ValueError, match="unknown parameter_set"):
        ModelConfig(parameter_set="atlas")
