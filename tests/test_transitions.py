"""Stochastic transition maps on a synthetic mesh: the cell-aware map against a brute-force reference."""

import numpy as np
from scipy.spatial import cKDTree

from metastable import terrain
from metastable.analysis.mesh import build_mesh
from metastable.analysis.transitions import _entries, cell_map, cell_populations, raw_successors

RNG = np.random.default_rng(5)
A = np.diag(RNG.uniform(0.3, 0.8, 10))
P0 = RNG.normal(0, 0.05, (4, 10))
R = np.full(10, 1.0)


def synthetic_step(X, slopes, ctrls, config):
    """A contracting affine map, falling when coordinate 0 leaves [-0.25, 0.25]."""
    X = np.asarray(X)
    off = np.outer(np.sin(3 * np.asarray(slopes) * 57.3 / 10), np.linspace(0.2, 1.0, 10))
    off += np.outer(np.asarray(ctrls) - 1.5, np.linspace(0.1, -0.1, 10))
    nxt = X @ A.T + off
    codes = np.where(np.abs(nxt[:, 0]) > 0.25, 7, 0).astype(np.int8)
    nxt[codes != 0] = np.nan
    return nxt, codes, np.full(len(X), 0.5), np.zeros(len(X))


def test_cell_map_reuses_the_centres_steps_and_matches_stepping_every_member():
    mesh = build_mesh(P0, R, 0.5, step_fn=synthetic_step, progress=False)
    raw, codes = raw_successors(mesh, None, step_fn=synthetic_step, progress=False)
    assert np.array_equal(codes, mesh.reasons) and (codes != 0).any() and (codes == 0).any()
    calls = []

    def counting(X, S, C, config):
        calls.append(len(X))
        return synthetic_step(X, S, C, config)

    K = 3
    tm = cell_map(mesh, None, raw, K, step_fn=counting, batch=97, progress=False)
    n = mesh.n_states
    assert sum(calls) == n * terrain.N_SLOPES * 2 * (K - 1)           # the centres are not stepped again
    # reference: every member (centre first, then the seeded picks) stepped and snapped
    pops = cell_populations(mesh, raw)
    tree = cKDTree(mesh.states / R)
    i, j, k = _entries(n)
    ref = np.empty((i.size, K), np.int32)
    for m in range(n):
        rng = np.random.default_rng([0, m])
        extra = pops[m][np.any(pops[m] != mesh.states[m], axis=1)]
        if len(extra) >= K - 1:
            pick = extra[rng.choice(len(extra), K - 1, replace=False)]
        elif len(extra):
            pick = extra[rng.choice(len(extra), K - 1, replace=True)]
        else:
            pick = np.repeat(mesh.states[m][None], K - 1, axis=0)
        members = np.vstack([mesh.states[m][None], pick])
        for e in np.flatnonzero(i == m):
            nxt, c, _, _ = synthetic_step(members, np.full(K, np.deg2rad(terrain.SLOPES_DEG[j[e]])), np.full(K, k[e]), None)
            for q in range(K):
                ref[e, q] = n if c[q] else tree.query(nxt[q] / R)[1]
    np.testing.assert_array_equal(tm.succ.reshape(-1, K), ref)
    np.testing.assert_allclose(tm.weight, 1.0 / K)
    # K = 1 is the centre alone: no step simulated, failures where the mesh fails
    calls.clear()
    tm1 = cell_map(mesh, None, raw, 1, step_fn=counting, progress=False)
    assert sum(calls) == 0
    np.testing.assert_array_equal(tm1.succ[..., 0] == n, mesh.reasons != 0)
