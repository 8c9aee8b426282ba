"""Pure cores of the online stack (metastable.online), without any ROS graph.

The step map and the policy table are replaced by small fakes here; the real modules are
exercised by the integration tests (tests/test_ros_integration.py) and the slow test below.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from metastable import online, terrain
from metastable.dynamics.step import StepResult
from metastable.online import (PolicyAgent, SimulatorSession, TerrainExhausted, TerrainStream,
                               closed_loop_walk, load_slope_file)


# ---------------------------------------------------------------------------------------- fakes
def fake_step(state, slope_rad, controller, config):
    """Deterministic toy map: contracts towards a slope-dependent point; falls if q1 leaves [-1, 1]."""
    x = np.asarray(state, dtype=float)
    target = np.full(10, 4.0 * slope_rad) + (0.05 if controller == 2 else -0.05)
    nxt = 0.5 * x + 0.5 * target + 0.01 * np.sin(7.0 * x)
    if abs(nxt[0]) > 0.3:
        return StepResult(True, "stance_slip", None, 0.123456789, 0.0)
    return StepResult(False, None, nxt, 0.5 + 0.01 * float(nxt[1]), 0.4)


class FakeTable:
    metadata = {"d_max": 0.02, "format": "metastable-policy-table"}

    def choose(self, state, slope_deg):
        x = np.asarray(state, dtype=float)
        return (1 if slope_deg < 0.5 else 2), float(np.sum(x * x)), int(abs(slope_deg) * 4)


X0 = np.linspace(-0.05, 0.05, 10)


def make(seed=3, mean=0.0, sigma=1.0, noise=0.0, max_steps=300, max_falls=0, reset=True):
    t = TerrainStream(mean, sigma, seed, lookahead_noise_deg=noise)
    s = SimulatorSession(X0, object(), max_steps=max_steps, max_falls=max_falls,
                         reset_on_fall=reset, step_fn=fake_step)
    return PolicyAgent(FakeTable()), t, s


# ---------------------------------------------------------------------------------------- terrain
def test_terrain_is_seeded_and_on_the_slope_set():
    a = TerrainStream(1.0, 1.0, seed=7)
    b = TerrainStream(1.0, 1.0, seed=7)
    c = TerrainStream(1.0, 1.0, seed=8)
    sa = [a.slope_deg(i) for i in range(3000)]
    assert sa == [b.slope_deg(i) for i in range(3000)]
    assert sa != [c.slope_deg(i) for i in range(3000)]
    assert set(sa) <= set(terrain.SLOPES_DEG.tolist())
    assert abs(np.mean(sa) - 1.0) < 0.1 and abs(np.std(sa) - 1.0) < 0.1


def test_terrain_random_access_does_not_depend_on_request_order():
    a = TerrainStream(0.0, 1.0, seed=11, lookahead_noise_deg=0.5)
    b = TerrainStream(0.0, 1.0, seed=11, lookahead_noise_deg=0.5)
    fwd = [a.sample(i) for i in range(2500)]
    rev = [b.sample(i) for i in reversed(range(2500))][::-1]
    assert fwd == rev


def test_lookahead_noise_does_not_change_true_slopes():
    clean = TerrainStream(2.0, 1.0, seed=5)
    noisy = TerrainStream(2.0, 1.0, seed=5, lookahead_noise_deg=0.7)
    for i in range(2000):
        assert clean.slope_deg(i) == noisy.slope_deg(i)
        assert clean.lookahead_deg(i) == clean.slope_deg(i)
    diffs = np.array([noisy.lookahead_deg(i) - noisy.slope_deg(i) for i in range(2000)])
    assert 0.6 < diffs.std() < 0.8
    assert all(terrain.SLOPE_MIN_DEG <= noisy.lookahead_deg(i) <= terrain.SLOPE_MAX_DEG for i in range(2000))


def test_terrain_sample_radians_use_the_wire_conversion():
    t = TerrainStream(0.0, 1.0, seed=1)
    smp = t.sample(5)
    assert smp.slope_rad == math.radians(smp.slope_deg)
    assert smp.lookahead_rad == smp.slope_rad


def test_terrain_sigma_zero_is_constant_snapped_mean():
    t = TerrainStream(0.3, 0.0, seed=1)
    assert {t.slope_deg(i) for i in range(50)} == {0.25}


@pytest.mark.parametrize("kwargs", [dict(sigma_deg=-1), dict(mean_deg=float("nan")),
                                    dict(lookahead_noise_deg=-0.1), dict(seed=-1),
                                    dict(discretisation="weird")])
def test_terrain_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        TerrainStream(**kwargs)


def test_terrain_rejects_bad_indices():
    t = TerrainStream()
    for bad in (-1, 1.5, online.MAX_STEP_INDEX + 1):
        with pytest.raises(ValueError):
            t.slope_deg(bad)


def test_replay_file_text_and_npy(tmp_path):
    p = tmp_path / "slopes.txt"
    p.write_text("# header\n0.25, -1.5\n3 # comment\n\n-10\n")
    vals = load_slope_file(p)
    assert vals.tolist() == [0.25, -1.5, 3.0, -10.0]
    q = tmp_path / "slopes.npy"
    np.save(q, np.array([1.0, 2.0]))
    assert load_slope_file(q).tolist() == [1.0, 2.0]
    t = TerrainStream.from_file(p)
    assert [t.slope_deg(i) for i in range(6)] == [0.25, -1.5, 3.0, -10.0, 0.25, -1.5]
    t2 = TerrainStream.from_file(p, replay_loop=False)
    assert t2.slope_deg(3) == -10.0
    with pytest.raises(TerrainExhausted):
        t2.slope_deg(4)


@pytest.mark.parametrize("text,needle", [("0.3\n", "not in the slope set"), ("11\n", "outside"),
                                          ("nan\n", "finite"), ("abc\n", "not a number"),
                                          ("# nothing\n", "no slopes")])
def test_replay_file_validation(tmp_path, text, needle):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(ValueError, match=needle):
        load_slope_file(p)


def test_replay_file_missing(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_slope_file(tmp_path / "nope.txt")


# ---------------------------------------------------------------------------------------- session
def test_session_steps_and_sim_time():
    s = SimulatorSession(X0, object(), max_steps=3, step_fn=fake_step)
    cur = s.current
    assert (cur.global_step, cur.walk, cur.walk_step, cur.sim_time_ns) == (0, 0, 0, 0)
    assert np.array_equal(cur.state, X0)
    out = s.apply(1, 0.0)
    assert not out.failed and out.next.global_step == 1 and out.next.walk_step == 1
    assert out.next.sim_time_ns == online.sim_time_increment_ns(out.duration_s) > 0
    s.apply(2, 0.01)
    out = s.apply(1, 0.0)
    assert out.next is None and s.finished and s.total_steps == 3
    assert s.walks[0].steps == 3 and s.walks[0].controller_counts == {1: 2, 2: 1}
    with pytest.raises(RuntimeError):
        s.apply(1, 0.0)


def test_session_fall_and_reset():
    s = SimulatorSession(X0, object(), max_falls=2, step_fn=fake_step)
    out = s.apply(2, math.radians(10))  # drives q1 past the toy fall threshold within a few steps
    while not out.failed:
        out = s.apply(2, math.radians(10))
    assert out.reason == "stance_slip" and out.walk_ended.fell
    nxt = out.next
    assert nxt.walk == 1 and nxt.walk_step == 0 and nxt.global_step == out.start.global_step + 1
    assert nxt.sim_time_ns > out.start.sim_time_ns
    assert np.array_equal(nxt.state, X0)
    out = s.apply(2, math.radians(10))
    while not out.failed:
        out = s.apply(2, math.radians(10))
    assert s.finished and s.total_falls == 2 and len(s.walks) == 2


def test_session_no_reset_finishes_on_first_fall():
    s = SimulatorSession(X0, object(), reset_on_fall=False, step_fn=fake_step)
    out = s.apply(2, math.radians(10))
    while not out.failed:
        out = s.apply(2, math.radians(10))
    assert s.finished and out.next is None


@pytest.mark.parametrize("controller,slope", [(3, 0.0), (0, 0.0), (1.5, 0.0), ("x", 0.0),
                                              (1, float("nan")), (1, math.radians(10.5)), (1, "a")])
def test_session_rejects_bad_inputs_and_keeps_state(controller, slope):
    s = SimulatorSession(X0, object(), step_fn=fake_step)
    before = s.current
    with pytest.raises(ValueError):
        s.apply(controller, slope)
    assert s.current is before and s.total_steps == 0


def test_session_rejects_bad_initial_state():
    with pytest.raises(ValueError, match="10 values"):
        SimulatorSession(np.zeros(9), object(), step_fn=fake_step)
    with pytest.raises(ValueError, match="non-finite"):
        SimulatorSession(np.full(10, np.nan), object(), step_fn=fake_step)


def test_session_from_gait_uses_gait_state():
    class G:
        state = X0 * 2

    s = SimulatorSession.from_gait(2, 1.0, object(), gait_fn=lambda c, sl, cfg: G(), step_fn=fake_step)
    assert np.array_equal(s.current.state, X0 * 2)


def test_session_reset_starts_new_walk():
    s = SimulatorSession(X0, object(), step_fn=fake_step)
    s.apply(1, 0.0)
    p = s.reset()
    assert p.walk == 1 and p.walk_step == 0 and p.global_step == 2


# ---------------------------------------------------------------------------------------- agent
def test_agent_decides_and_flags_far_states():
    a = PolicyAgent(FakeTable())
    d = a.decide(X0, math.radians(1.0))
    assert d.controller == 2 and d.slope_index == terrain.slope_index(1.0)
    assert d.far == (d.distance > 0.02)
    assert a.decide(np.zeros(10), 0.0).far is False
    assert a.decide(np.ones(10), 0.0).far is True
    assert PolicyAgent(FakeTable(), far_factor=1000).decide(np.ones(10), 0.0).far is False


@pytest.mark.parametrize("state,slope,needle", [
    (np.zeros(8), 0.0, "10 values"),
    (np.r_[np.zeros(9), np.nan], 0.0, "non-finite"),
    (np.zeros(10), math.radians(12.0), "outside"),
    (np.zeros(10), float("inf"), "finite"),
])
def test_agent_rejects_bad_inputs(state, slope, needle):
    with pytest.raises(ValueError, match=needle):
        PolicyAgent(FakeTable()).decide(state, slope)


def test_agent_rejects_bad_table_answer():
    class Bad(FakeTable):
        def choose(self, state, slope_deg):
            return 3, 0.0, 0

    with pytest.raises(ValueError, match="controller"):
        PolicyAgent(Bad()).decide(X0, 0.0)


def test_agent_from_missing_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        PolicyAgent.from_file(tmp_path / "missing.npz")


def test_default_policy_path_error_lists_candidates(tmp_path, monkeypatch):
    monkeypatch.setenv("METASTABLE_POLICY", str(tmp_path / "x.npz"))
    cands = online.default_policy_candidates()
    assert cands[0] == tmp_path / "x.npz"
    if not any(c.is_file() for c in cands):
        with pytest.raises(FileNotFoundError, match="x.npz"):
            online.default_policy_path()


# ---------------------------------------------------------------------------------------- loop
def test_closed_loop_is_deterministic_and_consistent():
    a = closed_loop_walk(*make(seed=4, mean=4.0, max_steps=200, max_falls=5))
    b = closed_loop_walk(*make(seed=4, mean=4.0, max_steps=200, max_falls=5))
    for f in ("global_step", "walk", "walk_step", "sim_time_ns", "state", "slope_rad",
              "lookahead_rad", "controller", "failed"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.reason == b.reason
    assert np.array_equal(a.global_step, np.arange(len(a)))
    assert np.all(np.diff(a.sim_time_ns) > 0)
    assert a.steps == 200 or a.falls == 5
    # the slopes are the terrain stream's, indexed by global step
    t = TerrainStream(4.0, 1.0, 4)
    assert a.slope_rad.tolist() == [t.sample(g).slope_rad for g in a.global_step]
    # choices are the table's for (state, lookahead)
    assert a.controller.tolist() == [FakeTable().choose(x, math.degrees(s))[0]
                                     for x, s in zip(a.state, a.lookahead_rad)]


def test_closed_loop_falls_and_walk_stats():
    log = closed_loop_walk(*make(seed=1, mean=6.0, sigma=1.0, max_steps=0, max_falls=3))
    assert log.falls == 3 and len(log.walks) == 3
    assert sum(w.steps for w in log.walks) == log.steps
    assert [r for r in log.reason if r] == ["stance_slip"] * 3
    # after each fall the walk restarts from the initial state
    idx = np.flatnonzero(log.failed)[:-1] + 1
    assert all(np.array_equal(log.state[i], X0) for i in idx)
    assert all(log.walk_step[i] == 0 for i in idx)


def test_closed_loop_needs_a_limit():
    agent, t, _ = make()
    s = SimulatorSession(X0, object(), step_fn=fake_step)
    with pytest.raises(ValueError, match="limit"):
        closed_loop_walk(agent, t, s)
    log = closed_loop_walk(agent, t, s, max_decisions=10)
    assert len(log) == 10 and s.finished


def test_noise_changes_choices_not_slopes():
    clean = closed_loop_walk(*make(seed=9, mean=0.5, noise=0.0, max_steps=300))
    noisy = closed_loop_walk(*make(seed=9, mean=0.5, noise=1.0, max_steps=300))
    n = min(len(clean), len(noisy))
    assert np.array_equal(clean.global_step[:n], noisy.global_step[:n])
    t = TerrainStream(0.5, 1.0, 9)
    assert noisy.slope_rad.tolist() == [t.sample(g).slope_rad for g in noisy.global_step]
    assert not np.array_equal(noisy.lookahead_rad, noisy.slope_rad)


def test_prefetch_gives_the_same_walk_hit_or_miss():
    calls = []

    def counting(state, slope, c, cfg):
        calls.append(c)
        return fake_step(state, slope, c, cfg)

    plain = SimulatorSession(X0, object(), max_steps=50, step_fn=fake_step)
    spec = SimulatorSession(X0, object(), max_steps=50, step_fn=counting)
    t = TerrainStream(0.0, 1.0, 2)
    while not plain.finished:
        g = plain.current.global_step
        c = 1 if g % 3 else 2
        s = t.sample(g).slope_rad
        spec.prefetch(spec.last_controller or 1, s)  # guess: the previous controller
        a, b = plain.apply(c, s), spec.apply(c, s)
        assert (a.next is None) == (b.next is None)
        if a.next is not None:
            assert np.array_equal(a.next.state, b.next.state) and a.next.sim_time_ns == b.next.sim_time_ns
    assert spec.prefetch_hits > 0 and spec.prefetch_misses > 0
    assert spec.prefetch_hits + spec.prefetch_misses == 50
    assert len(calls) == 50 + spec.prefetch_misses  # a miss costs one extra step, a hit none


def test_protocol_helpers():
    assert online.parse_step_id(online.format_step_id(12, 3, 4)) == (12, 3, 4)
    for bad in ("", "base_link", "step/1/walk/2", "step/a/walk/0/walk_step/0", "step/-1/walk/0/walk_step/0"):
        with pytest.raises(ValueError):
            online.parse_step_id(bad)
    assert online.split_ns(3_000_000_007) == (3, 7) and online.join_ns(3, 7) == 3_000_000_007
    x = online.state_from_joint_arrays(list(reversed(online.JOINT_NAMES)), [5, 4, 3, 2, 1], [10, 9, 8, 7, 6])
    assert x.tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    assert online.state_from_joint_arrays([], [1] * 5, [2] * 5).tolist() == [1] * 5 + [2] * 5
    with pytest.raises(ValueError, match="5 joint positions"):
        online.state_from_joint_arrays([], [1] * 4, [2] * 5)
    with pytest.raises(ValueError, match="joint names"):
        online.state_from_joint_arrays(["a"] * 5, [1] * 5, [2] * 5)


def test_policy_guess_is_the_speculation_policys_choice_at_the_current_state():
    class Two(FakeTable):  # a two-step table: the choice depends on the next lookahead too
        lookahead_steps = 2

        def choose(self, state, slope_deg, next_slope_deg):
            return (2 if next_slope_deg > 0 else 1), 0.0, 0

    s = SimulatorSession(X0, object(), step_fn=fake_step)
    assert s.speculation_policy is None and s.policy_guess(0.0) is None
    agent = PolicyAgent(FakeTable())
    s = SimulatorSession(X0, object(), step_fn=fake_step, speculation_policy=agent)
    for slope in (math.radians(-1.0), math.radians(1.0)):
        assert s.policy_guess(slope) == agent.decide(s.current.state, slope).controller
    s.apply(1, 0.0)  # the guess is for the state now current
    assert s.policy_guess(0.01) == agent.decide(s.current.state, 0.01).controller
    assert s.policy_guess(math.radians(30.0)) is None  # a lookahead out of range: no guess
    two = SimulatorSession(X0, object(), step_fn=fake_step, speculation_policy=PolicyAgent(Two()))
    assert two.policy_guess(0.0) is None  # the next lookahead is not known yet
    assert two.policy_guess(0.0, 0.01) == 2 and two.policy_guess(0.0, -0.01) == 1
    with pytest.raises(ValueError, match="speculation_policy must be a PolicyAgent"):
        SimulatorSession(X0, object(), step_fn=fake_step, speculation_policy="policies/default.npz")


def test_predictor_learns_alternation_and_persistence():
    s = SimulatorSession(X0, object(), step_fn=fake_step)
    assert s.predict_controller() == (1, 0.5)
    for k in range(20):
        s.apply(1 + k % 2, 0.0)
    c, p = s.predict_controller()
    assert c == 1 + 20 % 2 and p > 0.9  # alternating: after a 2 comes a 1
    s2 = SimulatorSession(X0, object(), step_fn=fake_step)
    for _ in range(10):
        s2.apply(2, 0.0)
    assert s2.predict_controller()[0] == 2 and s2.predict_controller()[1] > 0.9


def test_predictor_learns_a_choice_that_follows_the_slope_ahead():
    """A threshold on the coming slope is invisible to controller counts alone (it looks like a
    coin toss) and learnt exactly when the counts are keyed by the slope's bin as well."""
    bin_rad = SimulatorSession.PREDICTOR_SLOPE_BIN_RAD
    s = SimulatorSession(X0, object(), step_fn=fake_step)
    slopes = np.random.default_rng(3).integers(-4, 5, size=300) * bin_rad
    hits_slope = hits_plain = 0
    for k, slope in enumerate(slopes):
        c = 2 if slope > 0 else 1
        if k >= 100:  # after a learning phase
            hits_slope += s.predict_controller(slope)[0] == c
            hits_plain += s.predict_controller()[0] == c
        s.apply(c, slope)
    assert hits_slope == 200 and hits_plain < 150
    c, p = s.predict_controller(3 * bin_rad)
    assert c == 2 and p > 0.9
    # a pair never seen falls back to the counts by the previous controller
    assert s.predict_controller(40 * bin_rad) == s.predict_controller()


def test_default_policy_is_never_looked_for_beside_the_installed_package(tmp_path, monkeypatch):
    """Issue I: the default table is $METASTABLE_POLICY or ./policies/default.npz, nothing
    relative to the package's files (a non-editable install has no repository around it)."""
    monkeypatch.delenv("METASTABLE_POLICY", raising=False)
    monkeypatch.chdir(tmp_path)
    assert online.default_policy_candidates() == [tmp_path / "policies" / "default.npz"]
    with pytest.raises(FileNotFoundError, match=r"\$METASTABLE_POLICY is unset"):
        online.default_policy_path()
    (tmp_path / "policies").mkdir()
    (tmp_path / "policies" / "default.npz").write_bytes(b"")
    assert online.default_policy_path() == tmp_path / "policies" / "default.npz"


def test_editable_install_is_strict_src_is_not_on_sys_path():
    """Issue I: scripts/setup.sh installs editable with editable_mode=strict, so src/ is not a
    path entry and its other folders (interfaces/, ...) do not import as namespace packages."""
    import subprocess
    import sys
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src"
    code = ("import sys, importlib.util; print(repr(sys.path)); "
            "print(importlib.util.find_spec('interfaces'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd="/", timeout=60).stdout.splitlines()
    assert str(src) not in eval(out[0])
    assert out[1] == "None"
    import metastable.online
    assert "__editable__" in metastable.online.__file__  # the strict link tree, not src/


OLD_ONLINE_NAMES = (
    "STATE_DIM NUM_JOINTS JOINT_NAMES CONTROLLERS MAX_STEP_INDEX validate_state validate_slope_rad "
    "validate_controller format_step_id parse_step_id split_ns join_ns state_from_joint_arrays "
    "slope_deg_to_rad StepIndexGuard TerrainExhausted TerrainSample load_slope_file TerrainStream "
    "PreImpact WalkStats StepOutcome sim_time_increment_ns SimulatorSession gait_initial_state "
    "Decision default_policy_candidates default_policy_path PolicyAgent WalkLog closed_loop_walk"
).split()


def test_online_package_exports_every_public_name_of_the_old_module():
    """Issue I: online.py became a package (one module per node's core); old imports still work."""
    import metastable.online as o

    missing = [n for n in OLD_ONLINE_NAMES if not hasattr(o, n)]
    assert not missing
    assert set(OLD_ONLINE_NAMES) <= set(o.__all__)
    for mod in ("terrain_stream", "session", "agent", "closed_loop", "names", "common"):
        __import__(f"metastable.online.{mod}")


def test_the_library_side_of_the_stack_imports_without_rclpy():
    """The names, QoS specs and cores are plain Python: no rclpy in a process that only reads."""
    import subprocess
    import sys

    code = ("import sys, metastable.online, metastable.online.names, metastable.recording, "
            "metastable.scene, metastable.robot; print('rclpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False", out.stderr


def test_every_topic_is_named_once_with_a_known_qos_kind():
    from metastable.online import names

    topics = [t.name for t in (*names.LOOP_TOPICS, *names.VIEWER_TOPICS)]
    assert len(topics) == len(set(topics))
    assert {t.qos for t in (*names.LOOP_TOPICS, *names.VIEWER_TOPICS)} <= set(names.QOS)
    assert names.recorded(names.STATE) == "/biped/pre_impact_state" == names.recorded("/" + names.STATE)
