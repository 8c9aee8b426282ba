"""Stochastic transition maps on a synthetic mesh: the cell-aware map."""

import numpy as np
from scipy.spatial import cKDTree

from metastable import terrain
from metastable.analysis.mesh import build_mesh
from metastable.analysis.transitions import _entries, cell_map, cell_populations, raw_successors
from test_mesh import P0, synthetic_step

R = np.ones(10)


def test_cell_map_reuses_the_centres_steps_and_steps_members_of_the_cell():
    mesh = build_mesh(P0, R, 0.5, step_fn=synthetic_step, progress=False)
    raw, codes = raw_successors(mesh, None, step_fn=synthetic_step, progress=False)
    assert np.array_equal(codes, mesh.reasons) and (codes != 0).any() and (codes == 0).any()
    stepped = []

    def recording(X, S, C, config):
        stepped.append((np.array(X), np.array(S), np.array(C)))
        return synthetic_step(X, S, C, config)

    K = 3
    tm = cell_map(mesh, None, raw, K, step_fn=recording, batch=97, progress=False)
    n = mesh.n_states
    i, j, k = _entries(n)
    X = np.concatenate([s[0] for s in stepped])
    S = np.concatenate([s[1] for s in stepped])
    C = np.concatenate([s[2] for s in stepped])
    assert len(X) == i.size * (K - 1)                   # the centres are not stepped again
    np.testing.assert_array_equal(S, np.repeat(np.deg2rad(terrain.SLOPES_DEG)[j], K - 1))
    np.testing.assert_array_equal(C, np.repeat(k, K - 1))
    # every stepped member belongs to its entry's cell (a raw successor snapped there, or the centre)
    pops = cell_populations(mesh, raw)
    src = np.repeat(i, K - 1)
    for e in range(0, len(X), 37):
        cell = np.vstack([mesh.states[src[e]][None], pops[src[e]]])
        assert np.any(np.all(cell == X[e], axis=1))
    # successors: column 0 is the centre's raw successor snapped, the others the members' steps snapped
    tree = cKDTree(mesh.states / R)

    def snap(nxt, c):
        out = np.full(len(nxt), n, np.int32)
        ok = c == 0
        out[ok] = tree.query(nxt[ok] / R)[1]
        return out

    flat = tm.succ.reshape(-1, K)
    np.testing.assert_array_equal(flat[:, 0], snap(raw.reshape(-1, 10), codes.reshape(-1)))
    nxt, c, _, _ = synthetic_step(X, S, C, None)
    np.testing.assert_array_equal(flat[:, 1:].reshape(-1), snap(nxt, c))
    np.testing.assert_allclose(tm.weight, 1.0 / K)
    # K = 1 is the centre alone: no step simulated, failures where the mesh fails
    stepped.clear()
    tm1 = cell_map(mesh, None, raw, 1, step_fn=recording, progress=False)
    assert not stepped
    np.testing.assert_array_equal(tm1.succ[..., 0] == n, mesh.reasons != 0)
