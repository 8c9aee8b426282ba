"""Small random transition maps for tests of the chain code (no step map, no mesh)."""

from __future__ import annotations

import numpy as np

from metastable import terrain
from metastable.analysis.transitions import TransitionMap

NS = terrain.N_SLOPES


def random_map(n: int, k: int, seed: int, fail: float = 0.05) -> TransitionMap:
    """n states with k successors per (state, slope, controller) entry, a share ``fail`` of them falls."""
    rng = np.random.default_rng(seed)
    succ = rng.integers(0, n, size=(n, NS, 2, k)).astype(np.int32)
    succ[rng.random(succ.shape) < fail] = n
    w = rng.random((n, NS, 2, k)) + 0.05
    return TransitionMap(succ, w / w.sum(axis=3, keepdims=True), "test")
