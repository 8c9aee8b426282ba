"""Stochastic transition maps: where a mesh state really goes, as a distribution (issue D).

The paper's chain (Algorithm 1) stores one nominal successor per (state, slope, controller): the
step map applied to the mesh state itself, snapped to its nearest mesh state. Every state of a
mesh cell is thereby assumed to go where the cell's centre goes. Drift smaller than a cell is
lost: a successor that lands within d_max of its source snaps back onto it and the chain walks
forever where the full model drifts off and falls a few steps later (SPEC.md section 7.2).

A :class:`TransitionMap` generalises T_d to ``K`` weighted successors per entry:

    succ   int32   (N, 81, 2, K)   mesh index of each successor, N = failure,
    weight float64 (N, 81, 2, K)   their probabilities (sum 1 over K),

and the chain of a policy becomes ``T_s[i, t] = sum_j Pr(s_j) sum_m weight[i, j, c, m]
[succ[i, j, c, m] = t]`` with ``c`` the policy's controller (eq. 20 with a stochastic map).

Methods (``--transitions`` of ``metastable validate``/``policy``):

- ``paper``: the deterministic T_d of Algorithm 1 (K = 1).
- ``knn:k``: the raw (unsnapped) successor of every entry spread over its ``k`` nearest mesh
  states, weights proportional to 1/d^2 in the R-scaled distance of eq. 15 (an exact hit gets all
  the weight).
- ``kernel:H``: like ``knn``, over the 16 nearest mesh states with Gaussian weights
  exp(-d^2 / (H d_max)): a spread tied to the cell size (H -> 0 is the paper's snap).
- ``cell:K``: *cell-aware* transitions. The cell of mesh state i is represented by the raw
  successors that Algorithm 1 snapped to i (re-simulated here: the states the dynamics actually
  delivers into that cell) together with x_i itself. For each entry (i, s, zeta), K members of the
  cell (x_i first, the rest drawn without replacement, seeded by i) are stepped with (s, zeta) on
  the full model; the failure probability is the share that fell and the successors are the
  snapped results, each with weight 1/K. This estimates the transition of the *cell*, not of its
  centre, so a drift that the snap would undo shows up as a spread over neighbours or as failures.

Every transition map yields a policy's :class:`metastable.markov.TransientChain`, so the MFPT,
passage times and quasi-stationary machinery of :mod:`metastable.markov` apply unchanged; value
iteration with eq. 36 (corrected, SPEC.md section 8) takes the expectation over the successors
inside the max over controllers (the policy sees the slope, not which successor will happen).
"""

from __future__ import annotations

import dataclasses
import sys

import numba as nb
import numpy as np
import scipy.sparse as sp

from metastable import _numerics, terrain
from metastable.analysis.markov import TransientChain, validate_choice, validate_slope_probs, validate_transition_map

N_SLOPES = terrain.N_SLOPES
METHODS = ("paper", "knn", "kernel", "cell")


def parse_method(spec: str) -> tuple[str, float]:
    """``"paper"`` -> ("paper", 1); ``"knn:8"`` -> ("knn", 8); ``"cell:8"`` -> ("cell", 8);
    ``"kernel:0.25"`` -> ("kernel", 0.25)."""
    s = str(spec).strip()
    if s == "paper":
        return "paper", 1
    name, _, k = s.partition(":")
    if name not in ("knn", "cell", "kernel"):
        raise ValueError(f"unknown transition method {spec!r}; expected paper, knn:K, cell:K or kernel:H")
    if name == "kernel":
        try:
            h = float(k)
        except ValueError:
            raise ValueError(f"transition method {spec!r}: H must be a number, e.g. kernel:0.25") from None
        if not (h > 0 and h <= 100):
            raise ValueError(f"transition method {spec!r}: H must be in (0, 100]")
        return name, h
    try:
        kk = int(k)
    except ValueError:
        raise ValueError(f"transition method {spec!r}: K must be an integer, e.g. {name}:8") from None
    if not 1 <= kk <= 64:
        raise ValueError(f"transition method {spec!r}: K must be in [1, 64]")
    return name, kk


@dataclasses.dataclass
class TransitionMap:
    """Successor distribution of every (mesh state, slope, controller) entry.

    Attributes
    ----------
    succ : int32 (N, 81, 2, K)
        Successor mesh indices; N (the failure index) for a fall.
    weight : float64 (N, 81, 2, K)
        Probabilities of the successors, summing to 1 over the last axis.
    method : str
        ``paper``, ``knn:k`` or ``cell:K``.
    """

    succ: np.ndarray
    weight: np.ndarray
    method: str = "paper"

    def __post_init__(self):
        s = np.asarray(self.succ)
        w = np.asarray(self.weight, dtype=np.float64)
        if s.ndim != 4 or s.shape[1:3] != (N_SLOPES, 2) or w.shape != s.shape:
            raise ValueError(f"succ and weight must have the same shape (N, {N_SLOPES}, 2, K), "
                             f"got {s.shape} and {w.shape}")
        n = s.shape[0]
        if s.size and (s.min() < 0 or s.max() > n):
            raise ValueError(f"successor indices must lie in [0, {n}] (index {n} = failure)")
        if not np.all(np.isfinite(w)) or w.min(initial=0.0) < 0:
            raise ValueError("successor weights must be finite and non-negative")
        tot = w.sum(axis=3)
        if tot.size and np.max(np.abs(tot - 1.0)) > 1e-9:
            raise ValueError("successor weights must sum to 1 over each entry's successors")
        self.succ = np.ascontiguousarray(s, dtype=np.int32)
        self.weight = np.ascontiguousarray(w)

    @property
    def n_states(self) -> int:
        """N, the number of mesh states (index N is the failure state)."""
        return self.succ.shape[0]

    @property
    def k(self) -> int:
        """K, the number of successors per (state, slope, controller) entry."""
        return self.succ.shape[3]

    @classmethod
    def from_deterministic(cls, T_d) -> "TransitionMap":
        """The paper's T_d as a map with one successor of weight 1 per entry."""
        T = validate_transition_map(T_d)
        return cls(T[..., None].astype(np.int32), np.ones(T.shape + (1,)), "paper")

    def failure_probability(self) -> np.ndarray:
        """Pr(fall) of every entry, shape (N, 81, 2)."""
        return (self.weight * (self.succ == self.n_states)).sum(axis=3)

    def chain(self, choice, slope_probs) -> TransientChain:
        """Transient block Q and failure probabilities of the chain of ``choice`` (eq. 20).

        ``choice``: (N, 81) controllers {1, 2}, or float Pr(controller 2) (e.g. 0.5 = random).
        """
        n = self.n_states
        c, stochastic = validate_choice(choice, n)
        p = validate_slope_probs(slope_probs)
        if stochastic:
            act_w = np.stack([1.0 - c, c], axis=2)            # (N, 81, 2) Pr(controller k+1)
        else:
            act_w = np.zeros((n, N_SLOPES, 2))
            ii, jj = np.indices((n, N_SLOPES))
            act_w[ii, jj, c.astype(np.int64) - 1] = 1.0
        w = self.weight * (act_w * p[None, :, None])[..., None]   # (N, 81, 2, K)
        rows = np.broadcast_to(np.arange(n)[:, None, None, None], w.shape).ravel()
        cols = self.succ.ravel()
        data = w.ravel()
        keep = data > 0
        rows, cols, data = rows[keep], cols[keep], data[keep]
        fail = cols == n
        p_fail = np.bincount(rows[fail], weights=data[fail], minlength=n)
        Q = sp.csr_matrix((data[~fail], (rows[~fail], cols[~fail])), shape=(n, n))
        return TransientChain(Q, p_fail)


# --------------------------------------------------------------------------------------------
# building the maps
# --------------------------------------------------------------------------------------------

def _entries(n: int):
    """All (state, slope index, controller) entries in Algorithm 1's order."""
    i = np.repeat(np.arange(n), N_SLOPES * 2)
    j = np.tile(np.repeat(np.arange(N_SLOPES), 2), n)
    k = np.tile(np.array([1, 2] * N_SLOPES), n)
    return i, j, k


def raw_successors(mesh, config, *, step_fn=None, batch: int = 20_000, progress: bool = True):
    """Re-simulate every entry of ``mesh``: the unsnapped successor states.

    Returns (next_states (N, 81, 2, 10) with NaN for falls, codes int8 (N, 81, 2)). The codes are
    checked against the mesh's stored failure reasons (a mismatch means another model).
    """
    from metastable.dynamics.step import step_batch

    step_fn = step_fn or step_batch
    n = mesh.n_states
    i, j, k = _entries(n)
    nxt = np.empty((i.size, 10))
    codes = np.empty(i.size, np.int8)
    slopes = np.deg2rad(terrain.SLOPES_DEG)
    bar = _bar(i.size, "raw successors", progress)
    for a in range(0, i.size, batch):
        b = min(a + batch, i.size)
        x, c, _, _ = step_fn(mesh.states[i[a:b]], slopes[j[a:b]], k[a:b], config)
        nxt[a:b] = x
        codes[a:b] = c
        if bar is not None:
            bar.update(b - a)
    if bar is not None:
        bar.close()
    codes = codes.reshape(n, N_SLOPES, 2)
    if not np.array_equal(codes, mesh.reasons):
        bad = int(np.count_nonzero(codes != mesh.reasons))
        raise ValueError(f"re-simulating the mesh gives other outcomes for {bad} entries: "
                         "the mesh was built with another model or library version")
    return nxt.reshape(n, N_SLOPES, 2, 10), codes


def _bar(total, desc, progress):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="sim", file=sys.stderr, dynamic_ncols=True, leave=False)


def _nearest(mesh, raw_next, k: int):
    """For every raw successor: (walked mask, squared weighted distances (M, k), mesh indices (M, k))
    of its k nearest mesh states (eq. 15), for the successors that did not fall."""
    from scipy.spatial import cKDTree

    inv = 1.0 / mesh.weights_r
    flat = raw_next.reshape(-1, 10)
    ok = np.all(np.isfinite(flat), axis=1)
    if not ok.any():
        return ok, np.empty((0, k)), np.empty((0, k), np.int64)
    d, idx = cKDTree(mesh.states * inv).query(flat[ok] * inv, k=k)
    return ok, np.asarray(d).reshape(-1, k) ** 2, np.asarray(idx).reshape(-1, k)


def _spread_map(mesh, raw_next, k: int, weights_fn, method: str) -> TransitionMap:
    """Each raw successor spread over its k nearest mesh states with ``weights_fn(d2)`` (rows
    normalised); falls go to the failure index with weight 1."""
    n = mesh.n_states
    ok, d2, idx = _nearest(mesh, raw_next, k)
    succ = np.full((ok.size, k), n, np.int32)
    weight = np.zeros((ok.size, k))
    weight[:, 0] = 1.0
    if ok.any():
        w = weights_fn(d2)
        succ[ok] = idx
        weight[ok] = w / w.sum(axis=1, keepdims=True)
    return TransitionMap(succ.reshape(n, N_SLOPES, 2, k), weight.reshape(n, N_SLOPES, 2, k), method)


def knn_map(mesh, raw_next, k: int) -> TransitionMap:
    """``knn:k``: each raw successor spread over its k nearest mesh states, weights ~ 1/d^2."""
    def inverse_square(d2):
        exact = d2[:, 0] <= 1e-300
        w = 1.0 / np.maximum(d2, 1e-300)
        w[exact] = 0.0
        w[exact, 0] = 1.0
        return w

    return _spread_map(mesh, raw_next, k, inverse_square, f"knn:{k}")


KERNEL_NEIGHBOURS = 16


def kernel_map(mesh, raw_next, h: float) -> TransitionMap:
    """``kernel:H``: each raw successor spread over its 16 nearest mesh states with Gaussian
    weights exp(-d^2 / (H d_max)) in the squared weighted distance of eq. 15, i.e. a bandwidth tied
    to the cell size (H -> 0 is the paper's snap; neighbours beyond a few H d_max get no weight)."""
    k = min(KERNEL_NEIGHBOURS, mesh.n_states)
    # relative to the nearest neighbour's distance, so the weights never all underflow
    return _spread_map(mesh, raw_next, k, lambda d2: _numerics.exp(-(d2 - d2[:, :1]) / (h * mesh.d_max)), f"kernel:{h:g}")


def cell_populations(mesh, raw_next) -> list:
    """For each mesh state i, the raw successors whose nearest mesh state is i (its cell's states
    as the dynamics delivers them), as arrays (M_i, 10); mesh states that joined the mesh are
    their own cell's first member."""
    from scipy.spatial import cKDTree

    n = mesh.n_states
    inv = 1.0 / mesh.weights_r
    flat = raw_next.reshape(-1, 10)
    flat = flat[np.all(np.isfinite(flat), axis=1)]
    _, idx = cKDTree(mesh.states * inv).query(flat * inv)
    order = np.argsort(idx, kind="stable")
    bounds = np.searchsorted(idx[order], np.arange(n + 1))
    return [flat[order[bounds[i]:bounds[i + 1]]] for i in range(n)]


def cell_map(mesh, config, raw_next, samples: int, *, seed: int = 0, step_fn=None, batch: int = 20_000,
             progress: bool = True) -> TransitionMap:
    """``cell:K``: the transition of each mesh cell, estimated from K of its states (see module)."""
    from scipy.spatial import cKDTree

    from metastable.dynamics.step import step_batch

    step_fn = step_fn or step_batch
    n = mesh.n_states
    K = int(samples)
    pops = cell_populations(mesh, raw_next)
    members = np.empty((n, K, 10))
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        pop = pops[i]
        # drop the population member identical to the centre (the state's own arrival)
        extra = pop[np.any(pop != mesh.states[i], axis=1)] if len(pop) else pop
        members[i, 0] = mesh.states[i]
        if K > 1:
            if len(extra) >= K - 1:
                pick = extra[rng.choice(len(extra), K - 1, replace=False)]
            elif len(extra):
                pick = extra[rng.choice(len(extra), K - 1, replace=True)]
            else:
                pick = np.repeat(mesh.states[i][None], K - 1, axis=0)
            members[i, 1:] = pick
    # entries x members, in (state, slope, controller, member) order; member 0 is the mesh state
    # itself, whose step is the raw successor already simulated (NaN row: a fall), so only the
    # K - 1 other members are stepped (the step map is pure: the same result as re-stepping it)
    i, j, k = _entries(n)
    E = i.size
    succ = np.empty((E, K), np.int32)
    inv = 1.0 / mesh.weights_r
    tree = cKDTree(mesh.states * inv)
    slopes = np.deg2rad(terrain.SLOPES_DEG)
    raw_flat = np.asarray(raw_next, dtype=np.float64).reshape(E, 10)
    bar = _bar(E * (K - 1), f"cell:{K} transitions", progress) if K > 1 else None

    def snap(nxt):
        out = np.full(nxt.shape[0], n, np.int32)
        ok = np.all(np.isfinite(nxt), axis=1)
        if ok.any():
            _, idx = tree.query(nxt[ok] * inv)
            out[ok] = idx
        return out

    succ[:, 0] = snap(raw_flat)
    per = max(1, batch // max(K - 1, 1))
    for a in range(0, E if K > 1 else 0, per):
        b = min(a + per, E)
        X = members[i[a:b], 1:].reshape(-1, 10)
        S = np.repeat(slopes[j[a:b]], K - 1)
        C = np.repeat(k[a:b], K - 1)
        nxt, codes, _, _ = step_fn(X, S, C, config)
        nxt = np.where((codes == 0)[:, None], nxt, np.nan)
        succ[a:b, 1:] = snap(nxt).reshape(b - a, K - 1)
        if bar is not None:
            bar.update((b - a) * (K - 1))
    if bar is not None:
        bar.close()
    weight = np.full((E, K), 1.0 / K)
    return TransitionMap(succ.reshape(n, N_SLOPES, 2, K), weight.reshape(n, N_SLOPES, 2, K), f"cell:{K}")


def build_transition_map(mesh, config, method: str = "paper", *, seed: int = 0, step_fn=None,
                         progress: bool = True, raw=None) -> TransitionMap:
    """The transition map of ``mesh`` by ``method`` (``paper``, ``knn:K``, ``kernel:H``, ``cell:K``).

    ``raw``: the mesh's raw successors from :func:`raw_successors`, if already computed.
    """
    name, k = parse_method(method)
    if name == "paper":
        return TransitionMap.from_deterministic(mesh.T_d)
    if raw is None:
        raw, _ = raw_successors(mesh, config, step_fn=step_fn, progress=progress)
    if name == "knn":
        return knn_map(mesh, raw, int(k))
    if name == "kernel":
        return kernel_map(mesh, raw, float(k))
    return cell_map(mesh, config, raw, int(k), seed=seed, step_fn=step_fn, progress=progress)


def save_transition_map(path, tmap: TransitionMap, model_hash: str, mesh_size: int):
    """Write a map as .npz (no pickle) with the model hash it belongs to."""
    import json
    from pathlib import Path

    from metastable.analysis.mesh import _atomic_savez

    meta = {"format": "metastable-transitions", "version": 1, "method": tmap.method, "model_hash": model_hash,
            "mesh_size": int(mesh_size)}
    _atomic_savez(Path(path), succ=tmap.succ, weight=tmap.weight, metadata_json=np.array(json.dumps(meta)))
    return Path(path)


def load_transition_map(path, expected_model_hash: str | None = None, mesh_size: int | None = None) -> TransitionMap:
    """Read a map written by :func:`save_transition_map`; ValueError naming the file otherwise."""
    import json
    from pathlib import Path

    from metastable.analysis.mesh import _load_npz

    p = Path(path)
    a = _load_npz(p, "transition map")
    try:
        meta = json.loads(str(a["metadata_json"]))
        succ, weight = a["succ"], a["weight"]
    except (KeyError, json.JSONDecodeError) as exc:
        raise ValueError(f"transition map {p} is malformed ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != "metastable-transitions":
        raise ValueError(f"{p} is not a metastable transition map")
    if expected_model_hash is not None and meta.get("model_hash") != expected_model_hash:
        raise ValueError(f"transition map {p} belongs to model {meta.get('model_hash')!r}, not {expected_model_hash!r}")
    if mesh_size is not None and meta.get("mesh_size") != mesh_size:
        raise ValueError(f"transition map {p} is for a mesh of {meta.get('mesh_size')} states, not {mesh_size}")
    try:
        return TransitionMap(succ, weight, str(meta.get("method", "?")))
    except ValueError as exc:
        raise ValueError(f"transition map {p}: {exc}") from None


# --------------------------------------------------------------------------------------------
# value iteration over a stochastic map (eq. 36, corrected)
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _vi_sweep_stochastic(succ, weight, p, V, Vnew, alpha, act):
    n, ns, _, K = succ.shape
    for i in range(n):
        tot = 0.0
        for j in range(ns):
            pj = p[j]
            best = -1.0
            bk = 0
            for c in range(2):
                e = 0.0
                for m in range(K):
                    w = weight[i, j, c, m]
                    if w > 0.0:
                        e += w * V[succ[i, j, c, m]]
                if e > best:
                    best = e
                    bk = c
            act[i, j] = bk + 1
            tot += pj * best
        Vnew[i] = 1.0 + alpha * tot
    Vnew[n] = 0.0


def check_value_iteration_arguments(alpha: float, sweeps: int) -> None:
    """ValueError unless the discount ``alpha`` is in (0, 1] and ``sweeps`` >= 1."""
    if not (0.0 < alpha <= 1.0):
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    if sweeps < 1:
        raise ValueError("sweeps must be >= 1")


def iterate_sweeps(sweep, values: np.ndarray, sweeps: int, tol: float) -> np.ndarray:
    """Value iteration's loop, shared by every Bellman operator on a stochastic map.

    ``sweep(v, v_new)`` writes one sweep from ``v`` into ``v_new`` (and its greedy choices wherever
    the operator keeps them). Runs at most ``sweeps`` sweeps from ``values``, fewer once the
    largest change is <= ``tol``, then one more sweep from the final values so that the greedy
    choices are those of the values returned. Returns the final values (same shape as ``values``).
    """
    v = values
    v_new = np.empty_like(v)
    for _ in range(int(sweeps)):
        sweep(v, v_new)
        d = float(np.max(np.abs(v_new - v)))
        v, v_new = v_new, v
        if d <= tol:
            break
    sweep(v, v_new)  # the greedy policy of the final values
    return v


def value_iteration_map(tmap: TransitionMap, slope_probs, *, alpha: float = 0.95, sweeps: int = 1000,
                        tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Optimal policy of eq. 36 (corrected) on a stochastic transition map.

    v_i <- 1 + alpha * sum_j Pr(s_j) max_c sum_m weight[i, j, c, m] v[succ[i, j, c, m]], v_fail = 0,
    from v = 1 (eq. 35), for ``sweeps`` sweeps (or until the largest change is below ``tol``).
    Ties go to controller 1. Returns (choice int8 (N, 81), values (N,)).
    """
    check_value_iteration_arguments(alpha, sweeps)
    p = validate_slope_probs(slope_probs)
    n = tmap.n_states
    V = np.ones(n + 1)
    V[n] = 0.0
    act = np.empty((n, N_SLOPES), np.int8)
    V = iterate_sweeps(lambda v, v_new: _vi_sweep_stochastic(tmap.succ, tmap.weight, p, v, v_new, float(alpha), act),
                       V, sweeps, tol)
    return act, V[:n].copy()


def passage_time_from(tmap: TransitionMap, choice, slope_probs, start_index: int) -> float:
    """Mean number of steps to failure (eq. 22, the failing step counted) from one mesh state."""
    from metastable.analysis.markov import _passage_times_chain

    ch = tmap.chain(choice, slope_probs)
    pt = _passage_times_chain(ch, rtol=1e-11, max_sweeps=20000)
    return float(pt.psi[int(start_index)])


def survival_curve(tmap: TransitionMap, choice, slope_probs, start_index: int, n_steps: int) -> np.ndarray:
    """Pr(still walking after n steps), n = 0..n_steps, from mesh state ``start_index``."""
    ch = tmap.chain(choice, slope_probs)
    QT = ch.Q.T.tocsr()
    pi = np.zeros(tmap.n_states)
    pi[int(start_index)] = 1.0
    out = np.empty(n_steps + 1)
    out[0] = 1.0
    for t in range(1, n_steps + 1):
        pi = QT @ pi
        out[t] = float(pi.sum())
    return np.minimum(out, 1.0)


def mfpt_on_map(tmap: TransitionMap, choice, slope_probs, phi0=None):
    """System-wide MFPT Psi (eq. 23, exact quasi-stationary form of SPEC.md section 8) of a policy."""
    from metastable.analysis.markov import quasi_stationary

    ch = tmap.chain(choice, slope_probs)
    return quasi_stationary(ch.Q, ch.p_fail, phi0=phi0)


def optimal_on_map(tmap: TransitionMap, mean_deg: float, sigma_deg: float = 1.0, *, alpha: float = 0.95,
                   sweeps: int = 1000, discretisation: str = "pdf") -> np.ndarray:
    """zeta_o(mean): eq. 36 (corrected) by value iteration on ``tmap`` for N(mean, sigma^2)."""
    probs = terrain.slope_probabilities(mean_deg, sigma_deg, discretisation)
    choice, _ = value_iteration_map(tmap, probs, alpha=alpha, sweeps=sweeps)
    return choice


def suggested_on_map(tmap: TransitionMap, sigma_deg: float = 1.0, means_deg=None, *, alpha: float = 0.95,
                     sweeps: int = 1000, discretisation: str = "pdf", progress: bool = False):
    """Eq. 37 on ``tmap``: zeta_o_mu at the mean of M where its MFPT peaks.

    Returns (choice int8 (N, 81), gamma_peak_deg, curve) with curve = {mean: MFPT of zeta_o_mu}.
    """
    means = terrain.MEANS_DEG if means_deg is None else np.asarray(means_deg, dtype=float)
    best = (-1.0, None, None)
    curve = {}
    phi = None
    it = means
    if progress:
        from tqdm import tqdm

        it = tqdm(means, desc="zeta_o_mu over M", unit="mean", file=sys.stderr, leave=False)
    for m in it:
        probs = terrain.slope_probabilities(float(m), sigma_deg, discretisation)
        choice, _ = value_iteration_map(tmap, probs, alpha=alpha, sweeps=sweeps)
        res = mfpt_on_map(tmap, choice, probs, phi0=phi)
        phi = res.phi
        curve[float(m)] = float(res.mfpt)
        if res.mfpt > best[0]:
            best = (float(res.mfpt), choice, float(m))
    return best[1], best[2], curve


__all__ = ["TransitionMap", "parse_method", "build_transition_map", "raw_successors", "knn_map", "kernel_map", "cell_map",
           "cell_populations", "value_iteration_map", "iterate_sweeps", "check_value_iteration_arguments",
           "passage_time_from", "survival_curve",
           "save_transition_map", "load_transition_map", "mfpt_on_map", "optimal_on_map", "suggested_on_map",
           "METHODS"]
