"""Algorithm 1: exact in-wave decisions, checkpoint/resume, file validation, a small real mesh."""

import json
import math

import numpy as np
import pytest

from metastable import terrain
from metastable.config import DEFAULT_CONFIG
from metastable.analysis.mesh import (CANDIDATES_PER_STATE, MeshError, build_mesh, load_mesh, load_raw_successors,
                                     raw_successors_path, save_mesh, save_raw_successors, sensitivity_weights,
                                     two_pass_mesh)
from metastable.analysis.transitions import raw_successors

RNG = np.random.default_rng(0)
A = np.diag(RNG.uniform(0.3, 0.8, 10))


def synthetic_step(X, slopes, ctrls, config):
    """A contracting affine map with a slope- and controller-dependent offset; falls when
    coordinate 0 leaves [-0.3, 0.3]."""
    X = np.asarray(X)
    off = np.outer(np.sin(3 * np.asarray(slopes) * 57.3 / 10), np.linspace(0.2, 1.0, 10))
    off += np.outer(np.asarray(ctrls) - 1.5, np.linspace(0.1, -0.1, 10))
    nxt = X @ A.T + off
    codes = np.where(np.abs(nxt[:, 0]) > 0.3, 7, 0).astype(np.int8)
    nxt[codes != 0] = np.nan
    return nxt, codes, np.full(len(X), 0.5), np.zeros(len(X))


def brute_force_mesh(P0, R, d_max):
    states = [x.copy() for x in P0]
    T = {}
    wave = list(range(len(states)))
    while wave:
        nxt_wave = []
        for i in wave:
            X = np.repeat(states[i][None], CANDIDATES_PER_STATE, axis=0)
            slopes = np.repeat(np.deg2rad(terrain.SLOPES_DEG), 2)
            ctrls = np.array([1, 2] * 81)
            nxt, codes, _, _ = synthetic_step(X, slopes, ctrls, None)
            row = np.empty(CANDIDATES_PER_STATE, np.int64)
            for k in range(CANDIDATES_PER_STATE):
                if codes[k]:
                    row[k] = -1
                    continue
                d = (((np.array(states) - nxt[k]) / R) ** 2).sum(axis=1)
                j = int(np.argmin(d))
                if d[j] >= d_max:
                    states.append(nxt[k].copy())
                    nxt_wave.append(len(states) - 1)
                    row[k] = len(states) - 1
                else:
                    row[k] = j
            T[i] = row.reshape(81, 2)
        wave = nxt_wave
    n = len(states)
    Td = np.array([T[i] for i in range(n)])
    Td[Td < 0] = n
    return np.array(states), Td


P0 = RNG.normal(0, 0.2, (3, 10))
R = np.linspace(0.5, 1.5, 10)


def test_mesh_equals_brute_force_algorithm_1():
    d_max = 0.2
    m = build_mesh(P0, R, d_max, step_fn=synthetic_step, progress=False, batch_states=5)
    states, Td = brute_force_mesh(P0, R, d_max)
    assert m.n_states == len(states) > 50
    np.testing.assert_array_equal(m.states, states)
    np.testing.assert_array_equal(m.T_d, Td)
    assert m.T_d.dtype == np.int32 and m.T_d.shape == (m.n_states, 81, 2)
    assert np.all((m.reasons == 7) == (m.T_d == m.n_states))
    assert m.metadata["step_simulations"] == m.n_states * CANDIDATES_PER_STATE


def test_resume_after_interruption_gives_the_same_mesh(tmp_path):
    d_max = 0.2
    full = build_mesh(P0, R, d_max, step_fn=synthetic_step, progress=False, batch_states=4)
    ck = tmp_path / "run.ckpt.npz"
    for k in (1, 3, 2, 5):  # interrupt repeatedly, each time resuming from the last checkpoint
        assert build_mesh(P0, R, d_max, step_fn=synthetic_step, progress=False, batch_states=4,
                          checkpoint=ck, checkpoint_every_s=1e9, stop_after_batches=k) is None
    # a crash while writing leaves a partial temporary file beside the checkpoint: it is ignored
    (tmp_path / "run.ckpt.npz.tmp.npz").write_bytes(b"PK\x03\x04 partial")
    resumed = build_mesh(P0, R, d_max, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck)
    np.testing.assert_array_equal(resumed.states, full.states)
    np.testing.assert_array_equal(resumed.T_d, full.T_d)
    np.testing.assert_array_equal(resumed.reasons, full.reasons)


def test_kept_raw_successors_equal_a_re_simulation(tmp_path):
    """The successors Algorithm 1 simulated, kept row by row, are those raw_successors re-simulates."""
    m = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4,
                   raw_successors_file=tmp_path / "raw.f8")
    again, _ = raw_successors(m, None, step_fn=synthetic_step, progress=False)
    assert m.raw_next.shape == (m.n_states, 81, 2, 10)
    np.testing.assert_array_equal(m.raw_next, again)   # NaN rows (falls) compare equal
    assert np.isnan(m.raw_next).any() and not np.isnan(m.raw_next[m.reasons == 0]).any()
    assert build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False).raw_next is None


def test_kept_raw_successors_survive_interruptions(tmp_path):
    full = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4,
                      raw_successors_file=tmp_path / "full.f8")
    ck, f = tmp_path / "run.ckpt.npz", tmp_path / "run.f8"
    for k in (2, 1, 4):
        assert build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck,
                          checkpoint_every_s=1e9, stop_after_batches=k, raw_successors_file=f) is None
    # rows written after the last checkpoint by a run that then died are rewritten on resume
    with open(f, "r+b") as fh:
        fh.seek(0, 2)
        fh.write(b"\xff" * 12_960 * 3)
    resumed = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck,
                         raw_successors_file=f)
    np.testing.assert_array_equal(resumed.raw_next, full.raw_next)


def test_resume_without_kept_rows_keeps_none(tmp_path, capsys):
    """A checkpoint made without the raw file (or whose file is gone) resumes without it, and says so."""
    ck = tmp_path / "run.ckpt.npz"
    build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck, stop_after_batches=2)
    m = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck,
                   raw_successors_file=tmp_path / "raw.f8")
    assert m.raw_next is None and "made without keeping them" in capsys.readouterr().err
    ck2, f2 = tmp_path / "b.ckpt.npz", tmp_path / "b.f8"
    build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck2,
               stop_after_batches=3, raw_successors_file=f2)
    f2.unlink()
    m = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, batch_states=4, checkpoint=ck2,
                   raw_successors_file=f2)
    assert m.raw_next is None and "which holds 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="checkpoint_dir"):
        two_pass_mesh(P0, 0.2, step_fn=synthetic_step, progress=False, keep_raw_successors=True)


def test_raw_successors_file_round_trip_and_errors(tmp_path):
    m = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, raw_successors_file=tmp_path / "raw.f8")
    p = raw_successors_path(tmp_path / "mesh.npz")
    assert p.name == "mesh.raw-successors.npz"
    save_raw_successors(p, m.raw_next, "hash-a", source="test")
    np.testing.assert_array_equal(load_raw_successors(p, "hash-a", m.n_states), m.raw_next)
    with pytest.raises(MeshError, match="belong to model 'hash-a', not 'hash-b'"):
        load_raw_successors(p, "hash-b", m.n_states)
    with pytest.raises(MeshError, match=r"expected float64 \(3,"):
        load_raw_successors(p, "hash-a", 3)
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(MeshError, match="truncated or corrupt"):
        load_raw_successors(p, "hash-a", m.n_states)
    with pytest.raises(ValueError, match="shape"):
        save_raw_successors(p, np.zeros((2, 81, 10)), "hash-a")


def test_two_pass_keeps_the_final_pass_raw_successors(tmp_path):
    first, final = two_pass_mesh(P0, 0.2, step_fn=synthetic_step, progress=False, checkpoint_dir=tmp_path,
                                 keep_raw_successors=True)
    assert first.raw_next is None
    again, _ = raw_successors(final, None, step_fn=synthetic_step, progress=False)
    np.testing.assert_array_equal(final.raw_next, again)


def test_checkpoint_of_another_run_is_refused(tmp_path):
    ck = tmp_path / "c.npz"
    build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, checkpoint=ck, stop_after_batches=1)
    with pytest.raises(MeshError, match="other weights or d_max"):
        build_mesh(P0, R, 0.05, step_fn=synthetic_step, progress=False, checkpoint=ck)
    ck.write_bytes(ck.read_bytes()[:100])
    with pytest.raises(MeshError, match="truncated or corrupt"):
        build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False, checkpoint=ck)


def test_mesh_file_round_trip_and_errors(tmp_path):
    m = build_mesh(P0, R, 0.05, step_fn=synthetic_step, progress=False)
    m.metadata["model_hash"] = DEFAULT_CONFIG.model_hash()
    p = save_mesh(tmp_path / "mesh.npz", m)
    m2 = load_mesh(p, expected_model_hash=DEFAULT_CONFIG.model_hash())
    np.testing.assert_array_equal(m2.T_d, m.T_d)
    with pytest.raises(MeshError, match="built for model"):
        load_mesh(p, expected_model_hash="0" * 16)
    bad = tmp_path / "trunc.npz"
    bad.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    with pytest.raises(MeshError, match=r"trunc.npz is truncated or corrupt"):
        load_mesh(bad)
    with pytest.raises(MeshError, match="does not exist"):
        load_mesh(tmp_path / "none.npz")
    z = dict(np.load(p))
    meta = json.loads(str(z["metadata_json"]))
    meta["format_version"] = 99
    z["metadata_json"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v99.npz", **z)
    with pytest.raises(MeshError, match="format version 99"):
        load_mesh(tmp_path / "v99.npz")


def test_two_pass_uses_std_of_first_mesh():
    first, final = two_pass_mesh(P0, 0.05, step_fn=synthetic_step, progress=False)
    np.testing.assert_allclose(final.weights_r, first.states.std(axis=0))
    np.testing.assert_array_equal(first.weights_r, np.ones(10))


def test_sensitivity_weights_of_a_linear_map():
    """For h(x) = B x the sensitivity of coordinate k is ||B[:, k] r_k / r|| exactly."""
    rng = np.random.default_rng(3)
    B = rng.normal(size=(10, 10))
    r0 = rng.uniform(0.1, 2.0, 10)

    def linear(X, slopes, ctrls, config):
        return np.asarray(X) @ B.T, np.zeros(len(X), np.int8), np.full(len(X), 0.5), np.zeros(len(X))

    X = rng.normal(size=(30, 10))
    R, info = sensitivity_weights(X, r0, step_fn=linear, max_states=12)
    sens = np.linalg.norm(B * r0[None, :] / r0[:, None], axis=0)
    expected = r0 / sens
    expected *= np.exp(np.mean(np.log(r0)) - np.mean(np.log(expected)))
    np.testing.assert_allclose(R, expected, rtol=1e-6)
    np.testing.assert_allclose(info["sensitivity"], sens, rtol=1e-6)
    assert info["states_sampled"] == 12 and info["pairs_used"] == [12 * 3 * 2] * 10
    np.testing.assert_allclose(np.exp(np.mean(np.log(R))), np.exp(np.mean(np.log(r0))))

    def failing(X, slopes, ctrls, config):
        nxt, codes, d, l = linear(X, slopes, ctrls, config)
        return nxt, np.where(np.asarray(X)[:, 0] > 0, 7, 0).astype(np.int8), d, l

    R2, info2 = sensitivity_weights(X, r0, step_fn=failing, max_states=12)   # failed pairs are left out
    np.testing.assert_allclose(R2, expected, rtol=1e-6)
    assert 0 < min(info2["pairs_used"]) < 12 * 6
    with pytest.raises(ValueError, match="every perturbed step failed"):
        sensitivity_weights(np.abs(X) + 1, r0, step_fn=failing)
    with pytest.raises(ValueError, match="weights_r"):
        sensitivity_weights(X, -r0, step_fn=linear)


def test_two_pass_with_sensitivity_weights():
    first, final = two_pass_mesh(P0, 0.05, step_fn=synthetic_step, progress=False, weights="sensitivity")
    R, info = sensitivity_weights(first.states, first.states.std(axis=0), step_fn=synthetic_step)
    np.testing.assert_allclose(final.weights_r, R)
    assert final.metadata["weights"]["weights"] == "sensitivity"
    with pytest.raises(ValueError, match="unknown weights"):
        two_pass_mesh(P0, 0.05, step_fn=synthetic_step, progress=False, weights="bogus")


@pytest.mark.slow
def test_small_real_mesh_of_the_biped(tmp_path):
    """Algorithm 1 with the real step map from a few gait states, coarse d_max."""
    from metastable.dynamics.gait import find_gait

    P = np.array([find_gait(1, math.radians(-2), perturbation_trials=0).state,
                  find_gait(2, math.radians(2), perturbation_trials=0).state])
    R = np.array([0.05, 0.1, 0.02, 0.05, 0.05, 0.5, 0.8, 0.3, 0.5, 0.4])
    m = build_mesh(P, R, 40.0, progress=False, max_states=400, batch_states=3, raw_successors_file=tmp_path / "raw.f8")
    assert 3 <= m.n_states <= 400
    # the kept successors are those a re-simulation in batches of another make-up gives, bit for bit
    again, _ = raw_successors(m, DEFAULT_CONFIG, batch=1_000, progress=False)
    np.testing.assert_array_equal(m.raw_next, again)
    fail = m.T_d == m.n_states
    assert 0 < fail.mean() < 1
    ok = ~fail
    assert np.all(m.reasons[ok] == 0) and np.all(m.reasons[fail] > 0)
    assert np.all(m.durations[ok] > 0.2)
    # no mesh state is a fallen robot (issue V), and the metadata has the candidates' outcome shares
    from metastable.dynamics.step import posture_failures

    assert not posture_failures(m.states).any()
    shares = m.metadata["candidate_outcomes"]
    assert abs(sum(shares.values()) - 1.0) < 1e-5 and shares["ok"] == pytest.approx(1 - fail.mean(), abs=1e-5)


def test_in_wave_buffer_rebuild_path_matches_brute_force(monkeypatch):
    """Force the KD-tree rebuild after every few additions (tiny buffer): same mesh."""
    import metastable.analysis.mesh as mesh_mod

    d_max = 0.2
    states, Td = brute_force_mesh(P0, R, d_max)
    orig = mesh_mod._decide_chunk

    def tiny_buffer(cand_w, tree_d2, tree_idx, d_max_, base, max_buf, out_idx, buf_w, created_by):
        return orig(cand_w, tree_d2, tree_idx, d_max_, base, 3, out_idx, buf_w, created_by)

    monkeypatch.setattr(mesh_mod, "_decide_chunk", tiny_buffer)
    m = build_mesh(P0, R, d_max, step_fn=synthetic_step, progress=False, batch_states=50)
    np.testing.assert_array_equal(m.states, states)
    np.testing.assert_array_equal(m.T_d, Td)


def test_load_mesh_checks_every_array(tmp_path):
    m = build_mesh(P0, R, 0.2, step_fn=synthetic_step, progress=False)
    p = save_mesh(tmp_path / "mesh.npz", m)
    z = dict(np.load(p))
    for key, bad, msg in (("weights_r", -np.ones(10), "weights_r"), ("reasons", z["reasons"][:, :, :1], "reasons"),
                          ("durations", z["durations"][:5], "durations"), ("T_d", z["T_d"].astype(np.int64), "T_d")):
        np.savez(tmp_path / f"bad_{key}.npz", **{**z, key: bad})
        with pytest.raises(MeshError, match=msg):
            load_mesh(tmp_path / f"bad_{key}.npz")
