"""The step map reproduces the pinned revision's outputs bit for bit (issue E part 2, issue I).

tests/data/step_reference.npz holds the outputs of ``step_batch``, ``step(..., trajectory=True)``
and ``posture_failures`` at revision ``benchmarks/pinned_kernel.PINNED_REVISION`` (the monolithic
``step_core``) for about 4,100 inputs: mesh states on all 81 slopes with both controllers,
perturbed and crafted states reaching every failure reason, and every model option
(tests/data/make_step_reference.py writes it). Floats are compared as their bit patterns, so NaN
payloads and signed zeros count too.

``METASTABLE_FULL_STEP_REFERENCE=1`` also re-runs the whole default mesh (128,142 step
simulations, about a minute on two cores) against a digest of the pinned revision's outputs: the
committed mesh and the policy derived from its raw successors stay valid.
"""

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from metastable.dynamics.step import posture_failures, step, step_batch

DATA = Path(__file__).resolve().parent / "data"


def _generator():
    spec = importlib.util.spec_from_file_location("make_step_reference", DATA / "make_step_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


GEN = _generator()
REF = dict(np.load(DATA / "step_reference.npz"))


def _bits(a):
    a = np.ascontiguousarray(a)
    return a.view(np.uint64) if a.dtype == np.float64 else a


def _same(a, b):
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(_bits(a), _bits(b))


def _inputs():
    M = REF["mesh_index"]
    X = np.empty((M.size, 10))
    X[M >= 0] = REF["base_states"][M[M >= 0]]
    X[M < 0] = REF["X_extra"]
    return X, REF["slopes"], REF["controllers"].astype(np.int64), REF["config_index"]


def test_reference_matches_its_generator():
    assert str(REF["revision"]) == GEN.PINNED_REVISION
    assert str(REF["configs_json"]) == json.dumps(GEN.CONFIGS)
    X, S, C, K = _inputs()
    X2, S2, C2, K2, M2 = GEN.build_inputs(REF["base_states"])
    assert _same(X, X2) and _same(S, S2) and np.array_equal(C, C2) and np.array_equal(K, K2)
    # every failure reason and every model option is exercised
    assert set(np.unique(REF["codes"])) == set(range(14))
    assert set(np.unique(K)) == set(range(len(GEN.CONFIGS)))


@pytest.fixture(scope="module")
def batch_outputs():
    X, S, C, K = _inputs()
    return GEN.run_batches(step_batch, GEN.config_of, X, S, C, K)


def test_step_batch_bit_identical(batch_outputs):
    nxt, codes, dur, lengths = batch_outputs
    for name, new, ref in (("codes", codes, REF["codes"]), ("next_states", nxt, REF["next_states"]),
                           ("durations", dur, REF["durations"]), ("step_lengths", lengths, REF["step_lengths"])):
        differ = np.flatnonzero(np.any((_bits(new) != _bits(ref)).reshape(len(ref), -1), axis=1))
        assert differ.size == 0, f"{name} differ at {differ.size} inputs, first {differ[:10]}"


def test_recorded_trajectories_bit_identical():
    X, S, C, K = _inputs()
    sel = REF["traj_index"]
    digests, full = GEN.run_trajectories(step, GEN.config_of, X, S, C, K, sel)
    for key, arr in full.items():
        assert _same(arr, REF[key]), key
    bad = [int(sel[n]) for n in range(len(sel)) if digests[n] != REF["traj_digests"][n]]
    assert not bad, f"step(..., trajectory=True) differs for inputs {bad}"


def test_posture_failures_bit_identical():
    X, _, _, _ = _inputs()
    states = np.concatenate([REF["base_states"], X[REF["mesh_index"] < 0]])
    assert _same(posture_failures(states, GEN.config_of(0)), REF["posture_codes"])


@pytest.mark.skipif(os.environ.get("METASTABLE_FULL_STEP_REFERENCE") != "1",
                    reason="set METASTABLE_FULL_STEP_REFERENCE=1 (about a minute on two cores)")
def test_full_default_mesh_bit_identical():
    mesh = dict(np.load(GEN.MESH))
    assert GEN.full_mesh_digest(step_batch, GEN.config_of(0), mesh) == str(REF["full_mesh_digest"])


def test_results_do_not_depend_on_lanes_order_or_threads():
    """A step's outputs are the same bits whatever the lanes, the batch order and the threads."""
    import numba

    from metastable.control import GAINS, REFERENCES_RAD
    from metastable.model import model_arrays
    from metastable.step import _NO_POST, _NO_RECORD, _run_lanes, step_options

    X, S, C, K = _inputs()
    idx = np.flatnonzero(K == 0)[::9][:240]          # default model, mixed outcomes
    X, S, C = X[idx], S[idx], C[idx]
    ref = tuple(REF[k][idx] for k in ("next_states", "codes", "durations", "step_lengths"))
    cfg = GEN.config_of(0)
    pv, opts = model_arrays(cfg), step_options(cfg)
    n = len(X)
    for W in (1, 3, 16, 64):
        out = (np.empty((n, 10)), np.empty(n, np.int8), np.empty(n), np.empty(n))
        _run_lanes(X, S, C - 1, pv, opts, REFERENCES_RAD, GAINS, 0, n, W, out[0], _NO_POST, out[1], out[2], out[3],
                   _NO_RECORD)
        assert all(_same(a, b) for a, b in zip(out, ref)), f"W={W}"
    perm = np.random.default_rng(3).permutation(n)
    saved = numba.get_num_threads()
    try:
        for threads in (1, 2):
            numba.set_num_threads(threads)
            out = step_batch(X[perm], S[perm], C[perm], cfg)
            assert all(_same(a, b[perm]) for a, b in zip(out, ref)), f"threads={threads}"
    finally:
        numba.set_num_threads(saved)
