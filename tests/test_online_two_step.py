"""Two slopes told per state (issue G part 2), in the pure cores of the online stack, no ROS graph.

- ``check_lookahead_steps``: 1 or 2, anything else a ValueError naming the parameter;
- ``TerrainStream.lookaheads_rad``: the next step's lookahead is that step's own noisy lookahead,
  bit for bit (the one place noise is drawn, ``TerrainStream.lookahead_deg``);
- ``PolicyAgent`` on a real version-2 table decides exactly as ``PolicyTable.choose(state, slope,
  next_slope)``, refuses a missing next slope, and a one-step table ignores it;
- ``closed_loop_walk`` feeds a two-step table gamma[n] and gamma[n+1].
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from metastable import online, terrain
from metastable.dynamics.step import StepResult
from metastable.io.policy_table import load_policy_table, save_policy_table
from metastable.online import PolicyAgent, SimulatorSession, TerrainStream, closed_loop_walk

NS = terrain.SLOPES_DEG.size


def _mesh(n=30, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 0.05, (n, 10)), np.linspace(0.5, 1.5, 10)


def _two_step_choice(n):
    """zeta_1 when the mean of the two coming slopes is below a mesh-state-dependent threshold."""
    s = terrain.SLOPES_DEG
    thr = np.linspace(-1.0, 1.0, n)[:, None, None]
    return np.where((s[None, :, None] + s[None, None, :]) / 2 < thr, 1, 2).astype(np.int8)


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    d = tmp_path_factory.mktemp("two_step_tables")
    X, R = _mesh()
    two = save_policy_table(d / "two.npz", X, R, _two_step_choice(len(X)),
                            {"policy_kind": "two-step test table", "d_max": 0.5})
    one = save_policy_table(d / "one.npz", X, R, _two_step_choice(len(X))[:, :, 40],
                            {"policy_kind": "one-step test table", "d_max": 0.5})
    return one, two


# ------------------------------------------------------------------------------- the parameter
@pytest.mark.parametrize("value", [1, 2, np.int64(2)])
def test_lookahead_steps_one_or_two(value):
    assert online.check_lookahead_steps(value) == int(value)


@pytest.mark.parametrize("value", [0, 3, -1, True, 1.0, 2.5, "2", None])
def test_lookahead_steps_anything_else_names_the_parameter(value):
    with pytest.raises(ValueError, match=r"^lookahead_steps must be 1 .* or 2 .*got"):
        online.check_lookahead_steps(value)
    with pytest.raises(ValueError, match="^--lookahead-steps must be"):
        online.check_lookahead_steps(value, "--lookahead-steps")


# ------------------------------------------------------------------------------- the terrain
def test_the_next_lookahead_is_that_steps_own_noisy_lookahead():
    t = TerrainStream(0.5, 1.0, 11, lookahead_noise_deg=0.7)
    ref = TerrainStream(0.5, 1.0, 11, lookahead_noise_deg=0.7)
    for g in (0, 1, 1022, 1023, 1024, 5000):  # across the noise blocks of 1024
        now, nxt = t.lookaheads_rad(g, 2)
        assert now == ref.sample(g).lookahead_rad and nxt == ref.sample(g + 1).lookahead_rad
        assert t.lookaheads_rad(g, 1) == (now,)
    assert any(t.lookaheads_rad(g, 2)[1] != t.sample(g + 1).slope_rad for g in range(20))  # noisy
    # asking for the next slope early changes no draw of the stream
    plain = TerrainStream(0.5, 1.0, 11, lookahead_noise_deg=0.7)
    assert [plain.sample(g).lookahead_rad for g in range(3000)] == \
        [t.sample(g).lookahead_rad for g in range(3000)]
    with pytest.raises(ValueError, match="steps must be"):
        t.lookaheads_rad(0, 3)


def test_a_replayed_sequence_has_no_next_slope_after_its_last():
    t = TerrainStream(slopes_deg=[0.25, -1.0], replay_loop=False)
    assert t.lookaheads_rad(0, 2) == (math.radians(0.25), math.radians(-1.0))
    with pytest.raises(online.TerrainExhausted):
        t.lookaheads_rad(1, 2)


# ------------------------------------------------------------------------------- the policy
def test_agent_on_a_two_step_table_chooses_as_the_table(tables):
    _, two = tables
    table = load_policy_table(two)
    agent = PolicyAgent.from_file(two)
    assert agent.lookahead_steps == 2 and table.lookahead_steps == 2
    rng = np.random.default_rng(3)
    X = table.mesh_states[rng.integers(0, len(table), 200)] + rng.normal(0, 0.01, (200, 10))
    s = np.radians(rng.uniform(-3, 3, 200))
    n = np.radians(rng.uniform(-3, 3, 200))
    depends = 0
    for x, a, b in zip(X, s, n):
        d = agent.decide(x, a, b)
        c, dist, idx = table.choose(x, math.degrees(a), math.degrees(b))
        assert (d.controller, d.distance, d.mesh_index) == (c, dist, idx)
        assert d.slope_index == terrain.slope_index(math.degrees(a))
        assert d.next_slope_index == terrain.slope_index(math.degrees(b))
        depends += table.choose(x, math.degrees(a), -math.degrees(a) + 4)[0] != \
            table.choose(x, math.degrees(a), -math.degrees(a) - 4)[0]
    assert depends > 0, "the test table's choice should depend on the next slope"
    # the batch lookup (validate's) agrees
    cb, _, _ = table.choose_batch(X, np.degrees(s), np.degrees(n))
    assert cb.tolist() == [agent.decide(x, a, b).controller for x, a, b in zip(X, s, n)]


def test_agent_on_a_two_step_table_refuses_one_slope(tables):
    agent = PolicyAgent.from_file(tables[1])
    with pytest.raises(ValueError, match="two-step policy table .*lookahead_steps:=2"):
        agent.decide(np.zeros(10), 0.0)
    with pytest.raises(ValueError, match="next lookahead slope"):
        agent.decide(np.zeros(10), 0.0, math.radians(20.0))


def test_a_one_step_table_ignores_the_next_slope(tables):
    agent = PolicyAgent.from_file(tables[0])
    assert agent.lookahead_steps == 1
    x = np.full(10, 0.01)
    plain = agent.decide(x, 0.01)
    assert plain.next_slope_index == -1
    assert agent.decide(x, 0.01, 0.1) == plain
    assert agent.decide(x, 0.01, float("nan")) == plain  # not even read


# ------------------------------------------------------------------------------- the loop
def _toy_step(state, slope_rad, controller, config):
    x = np.asarray(state, dtype=float)
    nxt = 0.6 * x + 0.4 * np.full(10, 2.0 * slope_rad) + (0.01 if controller == 2 else -0.01)
    return StepResult(False, None, nxt, 0.5, 0.4)


def test_closed_loop_tells_a_two_step_table_both_slopes(tables):
    agent = PolicyAgent.from_file(tables[1])
    x0 = load_policy_table(tables[1]).mesh_states[0]

    def run(**kw):
        t = TerrainStream(0.0, 1.5, 7, lookahead_noise_deg=0.5)
        s = SimulatorSession(x0, object(), max_steps=150, step_fn=_toy_step)
        return closed_loop_walk(agent, t, s, **kw)

    log = run()
    ref = TerrainStream(0.0, 1.5, 7, lookahead_noise_deg=0.5)
    assert log.next_lookahead_rad.tolist() == [ref.sample(g + 1).lookahead_rad for g in log.global_step]
    assert log.lookahead_rad.tolist() == [ref.sample(g).lookahead_rad for g in log.global_step]
    table = load_policy_table(tables[1])
    want = [table.choose(x, math.degrees(a), math.degrees(b))[0]
            for x, a, b in zip(log.state, log.lookahead_rad, log.next_lookahead_rad)]
    assert log.controller.tolist() == want
    assert set(want) == {1, 2}
    assert np.array_equal(run(lookahead_steps=2).controller, log.controller)
    with pytest.raises(ValueError, match="two slopes"):
        run(lookahead_steps=1)


def test_closed_loop_of_a_one_step_table_is_unchanged_by_a_second_slope(tables):
    agent = PolicyAgent.from_file(tables[0])
    x0 = load_policy_table(tables[0]).mesh_states[0]
    logs = []
    for steps in (None, 2):
        t = TerrainStream(0.0, 1.5, 7, lookahead_noise_deg=0.5)
        s = SimulatorSession(x0, object(), max_steps=150, step_fn=_toy_step)
        logs.append(closed_loop_walk(agent, t, s, lookahead_steps=steps))
    assert logs[0].next_lookahead_rad is None and logs[1].next_lookahead_rad is not None
    for f in ("state", "slope_rad", "lookahead_rad", "controller", "distance", "mesh_index"):
        assert np.array_equal(getattr(logs[0], f), getattr(logs[1], f)), f
