"""metastable.viewer.robot: the URDF, the leg mapping, the planar floating base and the footholds."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from metastable import online
from metastable.viewer import robot
from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.dynamics.step import step

SLOPE = math.radians(-1.5)


@pytest.fixture(scope="module")
def walk():
    """Three steps of the default gait with their trajectories."""
    x = online.gait_initial_state(1, 0.0, DEFAULT_CONFIG)
    out = []
    for k in range(3):
        r = step(x, SLOPE, 1, DEFAULT_CONFIG, trajectory=True)
        assert not r.failed
        out.append((x, r))
        x = r.next_state
    return out


def test_urdf_is_generated_from_the_model_parameters():
    for cfg in (DEFAULT_CONFIG, ModelConfig(parameter_set="hzd")):
        p = robot.link_parameters(cfg)
        root = ET.fromstring(robot.urdf_xml(cfg))
        links = {ln.get("name") for ln in root.findall("link")}
        assert links == {"base_link", "left_thigh", "left_shin", "left_sole", "right_thigh", "right_shin", "right_sole"}
        joints = robot.parse_urdf_chain(robot.urdf_xml(cfg))
        revolute = sorted(n for n, j in joints.items() if j["type"] == "revolute")
        assert revolute == sorted(robot.JOINTS)
        assert joints["left_knee"]["xyz"][2] == -p["L_femur"]
        assert joints["right_sole_joint"]["xyz"][2] == -p["L_tibia"]
        assert all(np.array_equal(joints[n]["axis"], [0, -1, 0]) for n in robot.JOINTS)
        masses = {ln.get("name"): float(ln.find("inertial/mass").get("value"))
                  for ln in root.findall("link") if ln.find("inertial") is not None}
        assert masses["base_link"] == p["m_torso"] and masses["left_thigh"] == p["m_femur"]
        assert masses["right_shin"] == p["m_tibia"]
        assert robot.lengths_from_urdf(robot.urdf_xml(cfg)) == {"L_femur": p["L_femur"], "L_tibia": p["L_tibia"]}
    assert robot.urdf_xml() == robot.urdf_xml()  # deterministic


def test_legs_follow_the_step_parity():
    q = np.array([3.5, 2.8, -0.1, -0.5, 0.05])
    dq = np.arange(5.0)
    u = np.array([1.0, 2.0, 3.0, 4.0])
    pos, vel, eff = robot.joint_arrays(q, dq, u, walk_step=0)  # left leg on the ground
    assert np.allclose(pos, [3.5 - math.pi, 2.8 - math.pi, -0.1, -0.5])
    assert np.array_equal(vel, [0, 1, 2, 3]) and np.array_equal(eff, [1, 2, 3, 4])
    pos, vel, eff = robot.joint_arrays(q, dq, u, walk_step=1)  # right leg on the ground
    assert np.allclose(pos, [2.8 - math.pi, 3.5 - math.pi, -0.5, -0.1])
    assert np.array_equal(vel, [1, 0, 3, 2]) and np.array_equal(eff, [2, 1, 4, 3])
    assert robot.stance_leg(0) == "left" and robot.stance_leg(7) == "right"
    assert robot.joint_arrays(np.array([0.0, 2 * math.pi, 0, 0, 0]))[0][1] == pytest.approx(math.pi)


def test_stance_sole_stays_on_its_foothold_and_the_swing_foot_lands_on_the_next(walk):
    odo = robot.Odometry(DEFAULT_CONFIG)
    for k, (x, r) in enumerate(walk):
        prev = odo.foot.copy()
        foot = odo.impact(x)
        m = robot.step_motion(r.trajectory, 10**9 * k, r.duration_s, k, foot, 100.0, DEFAULT_CONFIG)
        assert 40 < len(m) <= int(r.duration_s * 100) + 1
        assert np.all(np.diff(m.stamp_ns) > 0) and m.stamp_ns[0] == 10**9 * k
        assert m.stamp_ns[-1] < 10**9 * k + r.duration_s * 1e9
        st, sw = robot.stance_leg(k), robot.LEGS[(k + 1) % 2]
        for i in range(len(m)):
            f = robot.frame_positions(m.base[i], m.position[i], DEFAULT_CONFIG)
            assert np.abs(f[f"{st}_sole"] - foot).max() < 1e-12
        first = robot.frame_positions(m.base[0], m.position[0], DEFAULT_CONFIG)
        assert np.abs(first[f"{sw}_sole"] - prev).max() < 1e-12  # lifts off where it stood
        # the next pre-impact state has its swing foot on the ground line of slope gamma
        nxt = robot.swing_foot_offset(r.next_state[:5], DEFAULT_CONFIG)
        assert math.atan2(nxt[1], nxt[0]) == pytest.approx(SLOPE, abs=1e-9)


def test_base_rate_is_the_derivative_of_the_base_pose(walk):
    x, r = walk[0]
    tr = r.trajectory
    m = robot.step_motion(tr, 0, r.duration_s, 0, np.zeros(2), 1000.0, DEFAULT_CONFIG)
    dt = np.diff(m.stamp_ns) * 1e-9
    num = np.diff(m.base, axis=0) / dt[:, None]
    mid = 0.5 * (m.base_rate[1:] + m.base_rate[:-1])
    assert np.abs(num - mid)[5:-5].max() < 2e-3


def test_transforms_compose_to_the_forward_kinematics(walk):
    x, r = walk[1]
    m = robot.step_motion(r.trajectory, 0, r.duration_s, 1, np.array([0.5, -0.01]), 100.0, DEFAULT_CONFIG)

    def rot(qt):  # quaternion (x, y, z, w) -> 3x3
        qx, qy, qz, w = qt
        return np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * w), 2 * (qx * qz + qy * w)],
                         [2 * (qx * qy + qz * w), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * w)],
                         [2 * (qx * qz - qy * w), 2 * (qy * qz + qx * w), 1 - 2 * (qx * qx + qy * qy)]])

    static = {t.child: t for t in robot.static_transforms(DEFAULT_CONFIG)}
    for i in range(len(m)):
        tfs = {t.child: t for t in robot.moving_transforms(m.base[i], m.position[i], DEFAULT_CONFIG)}
        tfs.update(static)
        fk = robot.frame_positions(m.base[i], m.position[i], DEFAULT_CONFIG)
        for leg in robot.LEGS:
            R, p = np.eye(3), np.zeros(3)
            for frame in ("base_link", f"{leg}_thigh", f"{leg}_shin", f"{leg}_sole"):
                t = tfs[frame]
                p = p + R @ np.array(t.translation)
                R = R @ rot(t.rotation)
                assert abs(p[1]) < 1e-15
                assert np.abs(p[[0, 2]] - fk[frame]).max() < 1e-12, frame


def test_terrain_lines():
    walked, ahead = robot.terrain_lines([(0, 0), (0.5, 0.01), (1.0, 0.0)], math.radians(5), ahead_m=2.0, keep=2)
    assert walked.shape == (2, 2) and np.array_equal(walked[-1], [1.0, 0.0])
    assert ahead[1] == pytest.approx([1 + 2 * math.cos(math.radians(5)), 2 * math.sin(math.radians(5))])
    assert robot.terrain_lines([(0, 0)])[1] is None


def test_session_with_trajectories_gives_the_same_walk():
    x0 = online.gait_initial_state(1, 0.0, DEFAULT_CONFIG)
    a = online.SimulatorSession(x0, max_steps=4)
    b = online.SimulatorSession(x0, max_steps=4, trajectory=True)
    while not a.finished:
        oa, ob = a.apply(1, SLOPE), b.apply(1, SLOPE)
        assert oa.trajectory is None and ob.trajectory is not None and ob.trajectory["q"].shape[1] == 5
        if oa.next is not None:
            assert np.array_equal(oa.next.state, ob.next.state) and oa.next.sim_time_ns == ob.next.sim_time_ns


def _nearest_rows(t, duration_s, rate_hz):
    """Oracle of sample_indices, vectorised: the row nearest each grid point, each row once."""
    grid = np.arange(0.0, max(duration_s, 0.0), 1.0 / rate_hz)
    grid = grid[grid <= t[-1] + 0.5 / rate_hz]
    j = np.clip(np.searchsorted(t, grid), 1, t.size - 1)
    idx = np.unique(np.where(np.abs(grid - t[j - 1]) <= np.abs(t[j] - grid), j - 1, j))
    return idx[t[idx] < duration_s] if duration_s > 0 else idx[:0]


def test_compiled_sample_indices_equal_the_vectorised_definition():
    rng = np.random.default_rng(0)
    for trial in range(400):
        n = int(rng.integers(2, 80))
        t = np.sort(rng.uniform(0, 1, n)) if trial % 2 else np.arange(n) * 0.0005 * rng.uniform(0.5, 40)
        d = float(rng.choice([rng.uniform(-0.1, 1.2), 0.0, t[-1]]))
        rate = float(rng.choice([100.0, 1000.0, 33.3, rng.uniform(1, 300)]))
        got = robot.sample_indices(t, d, rate)
        assert got.dtype == np.int64 and np.array_equal(got, _nearest_rows(t, d, rate)), (n, d, rate)
    assert robot.sample_indices(np.zeros(0), 1.0, 100.0).size == 0
    assert robot.sample_indices(np.array([0.0]), 0.05, 100.0).tolist() == [0]
    assert robot.sample_indices(np.array([0.0, 0.01]), 1.0, 0.0).size == 0


@pytest.mark.parametrize("rate", [100.0, 30.0, 250.0])
def test_trajectory_recorded_on_the_sampling_grid_gives_the_same_motion(walk, rate):
    """step(trajectory_rate_hz=rate) keeps only rows near the grid: the same samples, the same step."""
    for k, (x, full) in enumerate(walk):
        for c, slope in ((1, SLOPE), (2, math.radians(2.0))):
            if (c, slope) != (1, SLOPE):
                full = step(x, slope, c, DEFAULT_CONFIG, trajectory=True)
            thin = step(x, slope, c, DEFAULT_CONFIG, trajectory=True, trajectory_rate_hz=rate)
            assert thin.failed == full.failed and thin.duration_s == full.duration_s
            assert np.array_equal(thin.next_state, full.next_state) or full.next_state is None
            tf, tt = full.trajectory["t"], thin.trajectory["t"]
            assert tt.size < 0.5 * tf.size if rate <= 100 else tt.size < tf.size
            rows = np.searchsorted(tf, tt)  # the kept rows are rows of the full recording
            for f in full.trajectory:
                assert np.array_equal(thin.trajectory[f], full.trajectory[f][rows]), f
            assert tt[-1] == tf[-1]  # the impact row is kept
            foot = np.array([0.3 * k, 0.0])
            a = robot.step_motion(full.trajectory, 7, full.duration_s, k, foot, rate, DEFAULT_CONFIG)
            b = robot.step_motion(thin.trajectory, 7, thin.duration_s, k, foot, rate, DEFAULT_CONFIG)
            for f in ("stamp_ns", "position", "velocity", "effort", "base", "base_rate"):
                assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_trajectory_rate_must_be_a_rate():
    x = online.gait_initial_state(1, 0.0, DEFAULT_CONFIG)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="trajectory_rate_hz"):
            step(x, 0.0, 1, DEFAULT_CONFIG, trajectory=True, trajectory_rate_hz=bad)
        with pytest.raises(ValueError, match="trajectory_rate_hz"):
            online.SimulatorSession(x, DEFAULT_CONFIG, trajectory=True, trajectory_rate_hz=bad)


def test_step_motion_equals_the_joint_map_and_the_base_pose(walk):
    for k, (x, r) in enumerate(walk):
        foot = np.array([0.3 * k, -0.01 * k])
        m = robot.step_motion(r.trajectory, 0, r.duration_s, k, foot, 100.0, DEFAULT_CONFIG)
        idx = robot.sample_indices(r.trajectory["t"], r.duration_s, 100.0)
        q, dq, u = (r.trajectory[f][idx] for f in ("q", "dq", "u"))
        pos, vel, eff = robot.joint_arrays(q, dq, u, k)
        assert np.array_equal(m.position, pos) and np.array_equal(m.velocity, vel)
        assert np.array_equal(m.effort, eff)
        assert np.abs(m.base - robot.base_pose(q, foot, DEFAULT_CONFIG)).max() < 1e-15
    odo = robot.Odometry(DEFAULT_CONFIG)
    x = walk[1][0]
    assert np.abs(odo.impact(x) - robot.swing_foot_offset(x[:5], DEFAULT_CONFIG)).max() < 1e-15
    for _ in range(100):  # a walk of any length keeps the last 40 footholds only
        odo.impact(x)
    assert len(odo.footholds) == 40 and np.array_equal(odo.footholds[-1], odo.foot)
    assert np.abs(odo.footholds[-1] - odo.footholds[-2] - robot.swing_foot_offset(x[:5], DEFAULT_CONFIG)).max() < 1e-12
