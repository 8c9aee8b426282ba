"""metastable validate: chain prediction vs closed-loop walks, estimators, verdicts, bad input."""

import json
import math

import numpy as np
import pytest

from metastable import terrain
from metastable.io.jsonio import jsonable
from metastable.analysis.mesh import Mesh, save_mesh
from metastable.analysis.transitions import TransitionMap
from metastable.analysis.validation import (SUITE, censored_mean, closed_loop_walks, poisson_interval, poisson_p_value,
                                   validate_policy, validation_suite, verdict)

X0 = np.array([2.8265, 3.6657, -0.0071, -0.3684, -0.0705, -2.291, -0.7284, 0.0705, 0.0376, 0.38])
FAIL_FROM = 46   # slopes S[46:] (>= +1.5 deg) make the synthetic walker fall


def _fail_on_steep_slopes(states, slopes_rad, controllers, config):
    """A synthetic step map: the state never changes; a slope >= S[FAIL_FROM] is a fall."""
    j = terrain.slope_index(np.degrees(slopes_rad))
    fell = j >= FAIL_FROM
    nxt = np.array(states, dtype=float, copy=True)
    nxt[fell] = np.nan
    return nxt, fell.astype(np.int8), np.full(len(states), 0.5), np.zeros(len(states))


def _one_state_mesh(fail_from=FAIL_FROM):
    T = np.zeros((1, 81, 2), np.int32)
    T[0, fail_from:, :] = 1
    reasons = (T == 1).astype(np.int8)
    return Mesh(X0[None].copy(), np.ones(10), 1.0, T, reasons, np.zeros((1, 81, 2), np.float32), {})


def _p_fail(mean, sigma):
    return float(terrain.slope_probabilities(mean, sigma)[FAIL_FROM:].sum())


def test_correct_chain_is_consistent_and_predicts_one_over_p():
    mesh = _one_state_mesh()
    tmap = TransitionMap.from_deterministic(mesh.T_d)
    p = _p_fail(0.0, 1.0)
    res = validate_policy(mesh, tmap, np.ones((1, 81), np.int8), None, mean_deg=0.0, sigma_deg=1.0, walkers=400,
                          max_steps=5000, seed=3, start_state=X0, step_fn=_fail_on_steep_slopes)
    assert res["predicted_mfpt"] == pytest.approx(1.0 / p, rel=1e-9)
    assert res["simulated"]["censored"] == 0
    assert res["verdict"] == "consistent"
    # the chain's survival curve is geometric
    n = np.arange(res["survival_chain"].size)
    assert np.allclose(res["survival_chain"], (1 - p) ** n, rtol=1e-9)


def test_wrong_chain_is_flagged_optimistic():
    # the chain believes only slopes >= +3 deg fail: it promises far more steps than the walker takes
    mesh = _one_state_mesh(fail_from=FAIL_FROM + 6)
    tmap = TransitionMap.from_deterministic(mesh.T_d)
    res = validate_policy(mesh, tmap, np.ones((1, 81), np.int8), None, mean_deg=0.0, sigma_deg=1.0, walkers=300,
                          max_steps=5000, seed=4, start_state=X0, step_fn=_fail_on_steep_slopes)
    assert res["verdict"] == "optimistic" and res["ratio"] > 5


def test_censored_walks_use_the_poisson_rule():
    # p ~ 1e-3 per step, cap 300: most walkers are censored
    mean, sigma = -2.0, 1.0
    mesh = _one_state_mesh()
    p = _p_fail(mean, sigma)
    assert 1e-4 < p < 1e-2
    tmap = TransitionMap.from_deterministic(mesh.T_d)
    res = validate_policy(mesh, tmap, np.ones((1, 81), np.int8), None, mean_deg=mean, sigma_deg=sigma, walkers=400,
                          max_steps=300, seed=5, start_state=X0, step_fn=_fail_on_steep_slopes)
    sim = res["simulated"]
    assert sim["censored"] > 200 and sim["lower_bound"]
    assert res["verdict_detail"]["mode"] == "poisson" and res["verdict"] == "consistent"
    assert res["verdict_detail"]["expected_falls"] == pytest.approx(sim["walker_steps"] * p, rel=1e-9)


def test_walks_depend_on_seed_and_walker_only():
    mesh = _one_state_mesh()
    from metastable.io.policy_table import PolicyTable

    table = PolicyTable(mesh.states, mesh.weights_r, np.ones((1, 81), np.int8), {"d_max": 1.0})
    a = closed_loop_walks(table, 0.0, 2.0, 50, 400, 9, X0, None, step_fn=_fail_on_steep_slopes)
    b = closed_loop_walks(table, 0.0, 2.0, 80, 400, 9, X0, None, step_fn=_fail_on_steep_slopes)
    assert np.array_equal(a.steps, b.steps[:50])


def test_censored_mean_closed_forms():
    s = censored_mean([1, 2, 3, 4], [False] * 4)
    assert s["mean_steps"] == 2.5 and not s["lower_bound"] and s["falls"] == 4 and s["walker_steps"] == 10
    half = 1.959963984540054 * np.std([1, 2, 3, 4], ddof=1) / 2
    assert s["ci_low"] == pytest.approx(2.5 - half) and s["ci_high"] == pytest.approx(2.5 + half)
    assert s["rate_mfpt"] == 2.5
    c = censored_mean([10, 10, 3], [True, True, False])
    assert c["lower_bound"] and c["falls"] == 1 and c["rate_mfpt"] == 23.0
    z = censored_mean([10, 10], [True, True])
    assert z["rate_mfpt"] == math.inf and z["rate_ci_low"] == pytest.approx(20 / 3.688879, rel=1e-5)


def test_poisson_interval_and_p_value():
    assert poisson_interval(0) == pytest.approx((0.0, 3.688879), rel=1e-5)
    assert poisson_interval(10) == pytest.approx((4.795389, 18.390356), rel=1e-5)
    assert poisson_p_value(10, 10.0) == 1.0
    assert poisson_p_value(30, 10.0) < 1e-6
    assert poisson_p_value(0, 5.0) == pytest.approx(2 * math.exp(-5.0))


def test_verdict_modes():
    sim = censored_mean(np.full(100, 50.0) + np.arange(100) % 3, np.zeros(100, bool))
    assert verdict(51.0, sim)["verdict"] == "consistent"
    assert verdict(500.0, sim)["verdict"] == "optimistic"
    assert verdict(5.0, sim)["verdict"] == "pessimistic"


def test_verdict_reads_a_walk_without_falls_back_from_json():
    """No fall: the rate estimate is infinite, which a JSON row (``validate --json``, a suite file) stores as null."""
    sim = censored_mean(np.full(150, 2000.0), np.ones(150, bool))
    row = json.loads(json.dumps(jsonable(sim)))
    assert row["rate_mfpt"] is None
    for pred in (2e5, 1e12):  # expected falls 1.5 and 3e-7: both fit a count of 0 at p >= 0.05
        assert verdict(pred, row) == verdict(pred, sim) and verdict(pred, row)["verdict"] == "consistent"
    assert verdict(100.0, row)["verdict"] == "pessimistic"    # 3,000 falls expected, none seen


def test_stochastic_map_chain_matches_its_expectation():
    # one state that stays with probability 0.75 and falls with 0.25 on every slope -> MFPT 4
    succ = np.zeros((1, 81, 2, 4), np.int32)
    succ[..., 3] = 1
    w = np.full((1, 81, 2, 4), 0.25)
    tm = TransitionMap(succ, w, "cell:4")
    ch = tm.chain(np.ones((1, 81), np.int8), terrain.slope_probabilities(0.0, 1.0))
    assert ch.p_fail[0] == pytest.approx(0.25) and ch.Q[0, 0] == pytest.approx(0.75)
    from metastable.analysis.transitions import passage_time_from

    assert passage_time_from(tm, np.ones((1, 81), np.int8), terrain.slope_probabilities(0.0, 1.0), 0) == \
        pytest.approx(4.0)


def test_bad_weights_are_rejected():
    with pytest.raises(ValueError, match="sum to 1"):
        TransitionMap(np.zeros((1, 81, 2, 2), np.int32), np.full((1, 81, 2, 2), 0.4))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        TransitionMap(np.full((1, 81, 2, 1), 5, np.int32), np.ones((1, 81, 2, 1)))


# ----------------------------------------------------------------------------- CLI

def _run(argv, capsys):
    from metastable.cli import main

    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture()
def tiny_mesh(tmp_path):
    mesh = _one_state_mesh()
    mesh.metadata = {"model_hash": __import__("metastable.config", fromlist=["x"]).DEFAULT_CONFIG.model_hash()}
    p = save_mesh(tmp_path / "mesh.npz", mesh)
    return p


def test_cli_rejects_a_negative_walker_count(tiny_mesh, capsys):
    rc, _, err = _run(["validate", "--mesh", str(tiny_mesh), "--policy", "1", "--walkers", "-5"], capsys)
    assert rc == 2 and "--walkers must be a positive integer" in err


def test_cli_rejects_a_start_state_far_from_the_mesh(tiny_mesh, capsys):
    far = ",".join(str(v) for v in (X0 + 3.0))
    rc, _, err = _run(["validate", "--mesh", str(tiny_mesh), "--policy", "1", "--start-state", far,
                       "--walkers", "2", "--max-steps", "2"], capsys)
    assert rc == 2 and "start state is far from the mesh" in err


def test_cli_rejects_a_table_of_another_model(tiny_mesh, tmp_path, capsys):
    from metastable.config import ModelConfig
    from metastable.io.policy_table import save_policy_table

    t = save_policy_table(tmp_path / "t.npz", X0[None], np.ones(10), np.ones((1, 81), np.int8),
                          {"mean_deg": 0.0, "sigma_deg": 1.0, "d_max": 1.0}, ModelConfig(mu=0.5))
    rc, _, err = _run(["validate", str(t), "--mesh", str(tiny_mesh), "--config", "/dev/null"], capsys)
    assert rc == 2
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({}))
    rc, _, err = _run(["validate", str(t), "--mesh", str(tiny_mesh), "--config", str(cfg)], capsys)
    assert rc == 2 and "hash mismatch" in err


def _fail_by_controller(states, slopes_rad, controllers, config):
    """Synthetic map: controller 2 falls on slopes >= +1.5 deg, controller 1 on slopes <= -1.5 deg."""
    j = terrain.slope_index(np.degrees(slopes_rad))
    c = np.asarray(controllers)
    fell = ((c == 2) & (j >= FAIL_FROM)) | ((c == 1) & (j <= 80 - FAIL_FROM))
    nxt = np.array(states, dtype=float, copy=True)
    nxt[fell] = np.nan
    return nxt, fell.astype(np.int8), np.full(len(states), 0.5), np.zeros(len(states))


def test_a_two_step_table_is_walked_with_the_next_slope_and_predicted_on_the_augmented_chain():
    T = np.zeros((1, 81, 2), np.int32)
    T[0, FAIL_FROM:, 1] = 1
    T[0, :81 - FAIL_FROM, 0] = 1
    mesh = Mesh(X0[None].copy(), np.ones(10), 1.0, T, (T == 1).astype(np.int8), np.zeros((1, 81, 2), np.float32), {})
    tmap = TransitionMap.from_deterministic(mesh.T_d)
    choice = np.ones((1, 81, 81), np.int8)
    choice[0, :, 41:] = 2                         # controller 2 when the *next* slope is uphill
    probs = terrain.slope_probabilities(0.0, 1.5)
    # the exact answer on (known slope) states: psi(s) = 1 + sum_s' p(s') [c(s, s') survives s] psi(s')
    surv = np.array([[T[0, s, choice[0, s, s2] - 1] == 0 for s2 in range(81)] for s in range(81)], float)
    A = np.eye(81) - surv * probs[None, :]
    psi = np.linalg.solve(A, np.ones(81))
    exact = float(probs @ psi)
    res = validate_policy(mesh, tmap, choice, None, mean_deg=0.0, sigma_deg=1.5, walkers=400, max_steps=5000,
                          seed=8, start_state=X0, step_fn=_fail_by_controller)
    assert res["predicted_mfpt"] == pytest.approx(exact, rel=1e-9)
    assert res["simulated"]["censored"] == 0 and res["verdict"] == "consistent"
    with pytest.raises(ValueError, match="exact lookahead"):
        validate_policy(mesh, tmap, choice, None, mean_deg=0.0, sigma_deg=1.5, walkers=4, max_steps=10,
                        start_state=X0, lookahead_noise_deg=0.5, step_fn=_fail_by_controller)


def test_slopes_drawn_a_block_ahead_are_the_slopes_of_each_block():
    from metastable.analysis.validation import _Streams

    probs = terrain.slope_probabilities(0.0, 2.0)
    st = _Streams(7, 2, probs)
    st.refill([0, 1])
    first = st.slope_idx[:, :_Streams.BLOCK].copy()
    ahead = st.slope_idx[:, _Streams.BLOCK:].copy()
    st.refill([0, 1])
    assert np.array_equal(st.slope_idx[:, :_Streams.BLOCK], ahead)
    g = np.random.default_rng(np.random.SeedSequence(7).spawn(2)[0].spawn(3)[0])
    cdf = np.cumsum(probs)
    cdf[-1] = 1.0
    assert np.array_equal(first[0], np.minimum(np.searchsorted(cdf, g.random(_Streams.BLOCK), side="right"), 80))


def test_the_suite_predicts_every_case_exactly_on_a_synthetic_map():
    """Issue D's suite: each fixed, random and table case gets its closed-form chain MFPT and is walked
    with its own walker count (the design point with design_walkers)."""
    T = np.zeros((1, 81, 2), np.int32)
    T[0, FAIL_FROM:, 1] = 1
    T[0, :81 - FAIL_FROM, 0] = 1
    mesh = Mesh(X0[None].copy(), np.ones(10), 1.0, T, (T == 1).astype(np.int8), np.zeros((1, 81, 2), np.float32), {})
    tmap = TransitionMap.from_deterministic(mesh.T_d)
    table = np.where(np.arange(81) < 40, 2, 1).astype(np.int8)[None]   # 2 downhill, 1 uphill: never falls
    rows = validation_suite(mesh, tmap, table, None, walkers=60, max_steps=300, design_walkers=90, seed=2,
                            start_state=X0, table_name="tbl", step_fn=_fail_by_controller)
    assert [(r["mean_deg"], r["sigma_deg"]) for r in rows] == [(m, s) for _, m, s in SUITE]
    for (pol, mean, sigma), r in zip(SUITE, rows):
        probs = terrain.slope_probabilities(mean, sigma)
        p1, p2 = probs[:81 - FAIL_FROM].sum(), probs[FAIL_FROM:].sum()
        if pol == "table":
            assert r["policy"] == "tbl" and math.isinf(r["predicted_mfpt"])
            assert r["simulated"]["falls"] == 0 and r["verdict"] == "consistent"
        else:
            p = {"1": p1, "2": p2, "random": 0.5 * (p1 + p2)}[pol]
            assert r["predicted_mfpt"] == pytest.approx(1.0 / p, rel=1e-9), (pol, mean, sigma)
        walkers = 90 if (pol, mean, sigma) == ("table", 0.0, 1.0) else 60
        assert r["walkers"] == walkers and r["simulated"]["runs"] == walkers


def test_cli_suite_records_its_mesh_and_table(tiny_mesh, tmp_path, capsys):
    from metastable.io.policy_table import save_policy_table

    t = save_policy_table(tmp_path / "t.npz", X0[None], np.ones(10), np.ones((1, 81), np.int8),
                          {"mean_deg": 0.0, "sigma_deg": 1.0, "d_max": 1.0, "mesh_file": str(tiny_mesh)})
    out = tmp_path / "suite.json"
    rc, stdout, err = _run(["validate", str(t), "--suite", str(out), "--walkers", "2", "--max-steps", "2",
                            "--no-progress"], capsys)
    assert rc == 0, err
    d = json.loads(out.read_text())
    assert d["suite"]["mesh"] == str(tiny_mesh) and d["suite"]["table"] == str(t)
    assert len(d["rows"]) == len(SUITE) and stdout.count("\n| ") == len(SUITE)
    # a table without a policy_kind is named by its file
    assert [r["policy"] for r in d["rows"] if r["mean_deg"] == 0.0 and r["sigma_deg"] == 1.0] == [str(t)]


def test_cli_names_a_missing_table_mesh_and_how_to_rebuild_it(tmp_path, capsys):
    from metastable.io.policy_table import save_policy_table

    gone = tmp_path / "meshes" / "big" / "mesh.npz"
    t = save_policy_table(tmp_path / "t.npz", X0[None], np.ones(10), np.ones((1, 81), np.int8),
                          {"mean_deg": 0.0, "sigma_deg": 1.0, "d_max": 1.0, "mesh_file": str(gone)})
    rc, _, err = _run(["validate", str(t), "--walkers", "2", "--max-steps", "2"], capsys)
    assert rc == 2 and str(gone) in err and "is not on this machine" in err and "policies/README.md" in err


def test_paired_gain_of_walk_sets():
    from metastable.analysis.validation import paired_gain

    rng = np.random.default_rng(3)
    steps = rng.geometric(1 / 50, size=400).astype(float)
    cens = steps > 200
    steps = np.minimum(steps, 200)
    same = paired_gain(steps, cens, steps, cens, seed=1)
    assert same["gain"] == 1.0 and same["ci"] == [1.0, 1.0] and same["p_not_better"] == 1.0
    # B walks every walk twice as far and falls in the same walks: twice the steps per fall
    g = paired_gain(steps, cens, 2 * steps, cens, seed=1, boot=500)
    assert g["gain"] == pytest.approx(2.0) and g["ci"] == pytest.approx([2.0, 2.0])
    assert g["a"]["falls"] == g["b"]["falls"] == int((~cens).sum())
    # a noisy B: the interval brackets the point estimate, and the direction shows in p_not_better
    b = np.minimum(rng.geometric(1 / 80, size=400).astype(float), 200)
    g = paired_gain(steps, cens, b, b >= 200, seed=1)
    assert g["ci"][0] < g["gain"] < g["ci"][1] and g["gain"] > 1 and g["p_not_better"] < 0.05
    with pytest.raises(ValueError, match="same, non-zero length"):
        paired_gain(steps, cens, steps[:-1], cens[:-1])
    with pytest.raises(ValueError, match="boot"):
        paired_gain(steps, cens, steps, cens, boot=0)
