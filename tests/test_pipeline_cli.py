"""Offline pipeline commands on a small synthetic mesh: mfpt, policy, export, report."""

import json

import numpy as np
import pytest

from metastable.cli import main
from metastable.analysis.mesh import build_mesh, save_mesh
from metastable.io.policy_table import load_policy_table


def _step(X, slopes, ctrls, config):
    """A walker that falls more often on steep slopes and with the 'wrong' controller."""
    X = np.asarray(X)
    slopes = np.asarray(slopes)
    ctrls = np.asarray(ctrls)
    nxt = 0.5 * X + np.outer(np.degrees(slopes) / 10.0, np.linspace(0.5, 1.0, 10)) + np.outer(ctrls - 1.5, np.full(10, 0.1))
    wrong = ((ctrls == 1) & (slopes > 0)) | ((ctrls == 2) & (slopes < 0))
    bad = np.abs(nxt[:, 0]) > np.where(wrong, 0.1, 0.25)
    codes = np.where(bad, 2, 0).astype(np.int8)
    nxt[bad] = np.nan
    return nxt, codes, np.full(len(X), 0.6), np.zeros(len(X))


@pytest.fixture(scope="module")
def mesh_file(tmp_path_factory):
    m = build_mesh(np.zeros((1, 10)), np.full(10, 0.1), 0.5, step_fn=_step, progress=False)
    return save_mesh(tmp_path_factory.mktemp("mesh") / "mesh.npz", m), m


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_mfpt_command_three_ways(mesh_file, capsys):
    path, m = mesh_file
    rc, out, _ = run(capsys, "mfpt", "--mesh", str(path), "--policy", "1", "--mean-deg", "-1", "--walkers", "4000")
    d = json.loads(out)
    assert rc == 0 and d["n_states"] == m.n_states
    assert d["mfpt_exact"] > 1
    assert d["mfpt_estimation2"] == pytest.approx(d["mfpt_exact"], rel=1e-6)
    assert d["mfpt_estimation1"] == pytest.approx(d["mfpt_exact"], rel=0.1)


def test_policy_and_export_write_loadable_tables(mesh_file, capsys, tmp_path):
    path, m = mesh_file
    rc, out, _ = run(capsys, "policy", "--mesh", str(path), "--kind", "optimal", "--out", str(tmp_path / "o.npz"))
    assert rc == 0
    t = load_policy_table(tmp_path / "o.npz")
    assert len(t) == m.n_states and set(np.unique(t.choice)) <= {1, 2}
    rc, out, _ = run(capsys, "mfpt", "--mesh", str(path), "--policy", str(tmp_path / "o.npz"), "--no-eigs")
    opt = json.loads(out)["mfpt_exact"]
    for fixed in ("1", "2", "simple:0"):
        rc, out, _ = run(capsys, "mfpt", "--mesh", str(path), "--policy", fixed, "--no-eigs")
        assert json.loads(out)["mfpt_exact"] <= opt * (1 + 1e-9)
    rc, out, _ = run(capsys, "export", "--mesh", str(path), "--out", str(tmp_path / "d.npz"))
    assert rc == 0 and "suggested" in load_policy_table(tmp_path / "d.npz").metadata["policy_kind"]


def test_policy_records_the_chain_its_promise_is_computed_on(mesh_file, capsys, tmp_path):
    """A table optimised on one chain can promise on another (validate's default chain)."""
    path, _ = mesh_file
    rc, _, _ = run(capsys, "policy", "--mesh", str(path), "--kind", "optimal", "--out", str(tmp_path / "a.npz"))
    meta = load_policy_table(tmp_path / "a.npz").metadata
    assert rc == 0 and meta["transitions"] == "paper" and meta["prediction_transitions"] == "paper"
    rc, _, _ = run(capsys, "policy", "--mesh", str(path), "--kind", "optimal", "--predict-transitions", "kernel:0.25",
                   "--out", str(tmp_path / "b.npz"))
    assert rc == 0 and load_policy_table(tmp_path / "b.npz").metadata["prediction_transitions"] == "kernel:0.25"
    rc, _, err = run(capsys, "policy", "--mesh", str(path), "--kind", "optimal", "--predict-transitions", "snap",
                     "--out", str(tmp_path / "c.npz"))
    assert rc == 2 and "--predict-transitions" in err and not (tmp_path / "c.npz").exists()


def test_report_writes_tables_and_figures(mesh_file, capsys, tmp_path):
    path, _ = mesh_file
    rc, out, _ = run(capsys, "report", "--mesh", str(path), "--out", str(tmp_path / "rep"), "--walkers", "500",
                     "--thresholds-step", "1.0", "--no-progress")
    assert rc == 0 and "Table IV" in out
    for f in ("fig4_simple_switching", "fig5_simple_with_mean", "fig6_avoid_failure", "fig7_optimal"):
        assert (tmp_path / "rep" / f"{f}.png").stat().st_size > 1000
        rows = (tmp_path / "rep" / f"{f}.csv").read_text().splitlines()
        assert len(rows) == 66 and rows[0].startswith("mean_deg,")
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    t4 = rep["table_iv"]
    assert t4["zeta_o_mu"]["mfpt_at_0"] >= max(t4["zeta_1"]["mfpt_at_0"], t4["zeta_2"]["mfpt_at_0"]) * (1 - 1e-9)


def test_report_extended_ranks_the_lookahead_policies(mesh_file, capsys, tmp_path):
    path, _ = mesh_file
    val = tmp_path / "val.jsonl"
    val.write_text(json.dumps({"policy_row": "zeta_o(0)", "simulated": {"falls": 3, "walker_steps": 3000,
                                                                       "rate_mfpt": 1000.0, "rate_ci_low": 300.0,
                                                                       "rate_ci_high": 4000.0}}) + "\n")
    rc, out, _ = run(capsys, "report", "--mesh", str(path), "--out", str(tmp_path / "ext"), "--extended",
                     "--lookahead-noise-deg", "1", "--means-step", "2", "--validated", str(val), "--no-progress")
    assert rc == 0 and "Extended Table IV" in out and "1000 [300, 4000]" in out
    rep = json.loads((tmp_path / "ext" / "extended_table_iv.json").read_text())
    mfpt = {r["policy"]: r["mfpt_at_design"] for r in rep["rows"]}
    # at the design mean, on this chain: seeing further helps, noise hurts, the robust table does best under noise
    # (expected, not theorems: value iteration maximises the discounted value, not the system MFPT of eq. 23)
    assert mfpt["zeta_o2(0)"] >= mfpt["zeta_o(0)"] * (1 - 1e-9)
    assert mfpt["zeta_m(0)"] >= mfpt["zeta_o(0)"] * (1 - 1e-6)
    assert mfpt["zeta_o(0) told with noise"] <= mfpt["zeta_o(0)"] * (1 + 1e-9)
    assert mfpt["zeta_r(0) told with noise"] >= mfpt["zeta_o(0) told with noise"] * (1 - 1e-6)
    rows = (tmp_path / "ext" / "fig7_extended.csv").read_text().splitlines()
    assert len(rows) == 1 + 9 and (tmp_path / "ext" / "fig7_extended.png").stat().st_size > 1000
    rc, _, err = run(capsys, "report", "--mesh", str(path), "--out", str(tmp_path / "ext"), "--extended",
                     "--means-step", "0")
    assert rc == 2 and "--means-step" in err


def test_bad_mesh_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "m.npz"
    bad.write_text("not a mesh")
    rc, _, err = run(capsys, "mfpt", "--mesh", str(bad), "--policy", "1")
    assert rc == 2 and "m.npz is truncated or corrupt" in err
    rc, _, err = run(capsys, "mfpt", "--mesh", str(tmp_path / "none.npz"), "--policy", "1")
    assert rc == 2 and "does not exist" in err


def test_unknown_policy_spec(mesh_file, capsys):
    path, _ = mesh_file
    rc, _, err = run(capsys, "mfpt", "--mesh", str(path), "--policy", "zeta9")
    assert rc == 2 and "unknown policy" in err


@pytest.mark.slow
def test_mesh_command_keeps_the_raw_successors_the_maps_read(capsys, tmp_path, monkeypatch):
    """`metastable mesh` saves the final pass's raw successors beside the mesh; a kernel map then
    reads them instead of simulating the mesh again."""
    import math

    import metastable.analysis.transitions as transitions
    import metastable.dynamics.gait as gait
    from metastable.analysis.mesh import load_mesh, load_raw_successors
    from metastable.config import DEFAULT_CONFIG

    P = np.array([gait.find_gait(1, math.radians(-2), perturbation_trials=0).state,
                  gait.find_gait(2, math.radians(2), perturbation_trials=0).state])
    monkeypatch.setattr(gait, "initial_mesh_states", lambda cfg, steps: (P, {}))
    out = tmp_path / "m"
    rc, o, _ = run(capsys, "mesh", "--d-max", "8", "--d-max-first", "2", "--out", str(out), "--no-progress")
    assert rc == 0
    m = load_mesh(out / "mesh.npz")
    raw = load_raw_successors(out / "mesh.raw-successors.npz", DEFAULT_CONFIG.model_hash(), m.n_states)
    again, _ = transitions.raw_successors(m, DEFAULT_CONFIG, progress=False)
    np.testing.assert_array_equal(raw, again)
    assert not (out / "pass2.raw-successors.f8").exists()          # the scratch file is gone

    def no_resimulation(*a, **k):
        raise AssertionError("the kept raw successors were not used")

    monkeypatch.setattr(transitions, "raw_successors", no_resimulation)
    rc, o, _ = run(capsys, "policy", "--mesh", str(out / "mesh.npz"), "--transitions", "kernel:0.5", "--kind", "optimal",
                   "--out", str(tmp_path / "t.npz"))
    assert rc == 0
    rc, o, _ = run(capsys, "mesh", "--d-max", "8", "--d-max-first", "2", "--out", str(tmp_path / "n"), "--no-progress",
                   "--no-raw-successors")
    assert rc == 0 and not (tmp_path / "n" / "mesh.raw-successors.npz").exists()
