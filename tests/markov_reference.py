"""Reference outputs of value iteration and the MFPT machinery on the committed default mesh.

Recorded before the issue-13 refactor of :mod:`metastable.policies`, :mod:`metastable.markov` and
the value-iteration part of :mod:`metastable.transitions`, so that a test can show the refactored
code reproduces them bit for bit (``tests/test_markov_reference.py``). Arrays are stored as
SHA-256 digests of their bytes (dtype and shape included), floats as ``float.hex``.

Two chains of ``meshes/default/mesh.npz`` (791 states):

* ``paper``: Algorithm 1's snapped T_d, through :func:`metastable.policies.value_iteration`
  (default stopping rule and variants), :func:`~metastable.policies.optimal_policies`,
  :func:`metastable.markov.mfpt_over_means` (block and mean-by-mean) and
  :func:`~metastable.markov.passage_times`;
* ``kernel``: the ``kernel:0.5`` map (the default table's chain until 2026-12-16), through
  :func:`metastable.transitions.value_iteration_map`, ``optimal_on_map``, ``suggested_on_map``,
  ``mfpt_on_map``, ``passage_time_from`` and ``survival_curve``.

Regenerate (only when a change of results is intended)::

    .venv/bin/python tests/markov_reference.py paper paper_slow kernel
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MESH = ROOT / "meshes" / "default" / "mesh.npz"
REFERENCE = Path(__file__).resolve().parent / "data" / "markov_reference.json"
VI_MEANS = (-4.0, -1.25, 0.0, 1.0, 3.0)          # a few means for the variants and the kernel map
SWEEPS = {"solver": "sweeps"}   # value iteration proper, the only solver when this was recorded


def digest(a) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()[:32]


def fx(x) -> str:
    return float(x).hex()


def _vi_record(res) -> dict:
    return {
        "values": [digest(res.values[k]) for k in range(len(res))],
        "choice": [digest(res.choice(k)) for k in range(len(res))],
        "sweeps": res.sweeps.tolist(),
        "stopped_early": res.stopped_early.tolist(),
        "policy_stable_sweeps": res.policy_stable_sweeps.tolist(),
        "value_bound": [fx(b) for b in res.value_bound],
    }


def load_mesh():
    from metastable.analysis.mesh import load_mesh as _load

    return _load(MESH)


def kernel_map(mesh):
    """The ``kernel:0.5`` map of the default mesh, from the CLI's cache beside the mesh when it is
    there (it is gitignored; building it re-simulates 128k steps, ~2 min)."""
    from metastable.config import ModelConfig
    from metastable.analysis.transitions import build_transition_map, load_transition_map

    cfg = ModelConfig()
    cache = MESH.with_name("mesh.transitions-kernel0.5.npz")
    if cache.exists():
        try:
            return load_transition_map(cache, cfg.model_hash(), mesh.n_states)
        except ValueError:
            pass
    return build_transition_map(mesh, cfg, "kernel:0.5", progress=False)


def paper_reference(mesh) -> dict:
    from metastable import terrain
    from metastable.analysis import markov
    from metastable.analysis import policies

    T = mesh.T_d
    n = T.shape[0]
    out: dict = {}
    means = terrain.MEANS_DEG
    out["vi_default"] = _vi_record(policies.value_iteration(T, means_deg=means, solver="sweeps"))
    out["vi_check1"] = _vi_record(policies.value_iteration(T, means_deg=VI_MEANS, check_every=1, solver="sweeps"))
    out["vi_1000"] = _vi_record(policies.value_iteration(T, means_deg=VI_MEANS, max_sweeps=1000, value_tol=0.0,
                                                          solver="sweeps"))
    out["vi_patience"] = _vi_record(policies.value_iteration(T, means_deg=VI_MEANS, check_every=7, patience=20,
                                                             reorder=True, solver="sweeps"))
    P = np.stack([terrain.slope_probabilities(mu, 0.5, "cdf") for mu in (-3.0, 0.0, 2.5)])
    out["vi_probs"] = _vi_record(policies.value_iteration(T, P, solver="sweeps"))
    opt = policies.optimal_policies(T, means, vi_kwargs=SWEEPS)
    out["optimal_mfpt"] = [fx(x) for x in opt.mfpt]
    out["optimal_peak"] = opt.peak_index
    p0 = terrain.slope_probabilities(0.0, 1.0)
    for name, c in _policies(T, opt.vi.choice_for_mean(0.0)):
        ex = markov.mfpt_exact(T, c, p0)
        out[f"mfpt_exact_{name}"] = {"mfpt": fx(ex.mfpt), "phi": digest(ex.phi), "sweeps": ex.sweeps}
        pt = markov.passage_times(T, c, p0)
        out[f"psi_{name}"] = {"psi": digest(pt.psi), "sweeps": pt.sweeps, "method": pt.method,
                              "converged": bool(pt.converged), "mfpt": fx(pt.mfpt.mfpt)}
        if name in ("simple0.25", "opt0", "random"):
            out[f"mfpt_block_{name}"] = _curve(markov.mfpt_over_means(T, c, means))
    out["mfpt_seq_random"] = _curve(markov.mfpt_over_means(T, np.full((n, 81), 0.5), means, block=False))
    return out


def _policies(T, opt0):
    from metastable.analysis import policies

    n = T.shape[0]
    return (("zeta1", policies.fixed_policy(n, 1)), ("zeta2", policies.fixed_policy(n, 2)),
            ("simple0.25", policies.simple_policy(n, 0.25)), ("opt0", opt0), ("random", np.full((n, 81), 0.5)))


def _curve(c) -> dict:
    return {"mfpt": [fx(x) for x in c.mfpt], "sweeps": c.sweeps.tolist()}


def paper_slow_reference(mesh) -> dict:
    """The slowly mixing chains of the fixed controllers (thousands of power-iteration sweeps) and
    the mean-by-mean iteration; minutes."""
    from metastable import terrain
    from metastable.analysis import markov
    from metastable.analysis import policies

    T = mesh.T_d
    means = terrain.MEANS_DEG
    opt0 = policies.optimal_policy(T, 0.0, **SWEEPS)
    out: dict = {}
    for name, c in _policies(T, opt0):
        if name in ("zeta1", "zeta2"):
            out[f"mfpt_block_{name}"] = _curve(markov.mfpt_over_means(T, c, means))
        if name != "random":
            out[f"mfpt_seq_{name}"] = _curve(markov.mfpt_over_means(T, c, means, block=False))
    return out


def kernel_reference(mesh) -> dict:
    from metastable import terrain
    from metastable.analysis import transitions

    tm = kernel_map(mesh)
    out: dict = {"map": {"succ": digest(tm.succ), "weight": digest(tm.weight)}}
    for mu in VI_MEANS:
        p = terrain.slope_probabilities(mu, 1.0)
        c, v = transitions.value_iteration_map(tm, p)
        out[f"vimap_{mu:g}"] = {"choice": digest(c), "values": digest(v)}
        c2, v2 = transitions.value_iteration_map(tm, p, sweeps=300, tol=1e-9)
        out[f"vimap_tol_{mu:g}"] = {"choice": digest(c2), "values": digest(v2)}
    c0 = transitions.optimal_on_map(tm, 0.0, 1.0)
    out["optimal_on_map_0"] = digest(c0)
    table_choice = c0   # zeta_o(0) on this map: the choice table of policies/default.npz until 2026-12-16
    out["default_table_choice"] = digest(table_choice)
    choice, peak, curve = transitions.suggested_on_map(tm, 1.0)
    out["suggested"] = {"choice": digest(choice), "peak": fx(peak),
                        "curve": [fx(curve[float(m)]) for m in terrain.MEANS_DEG]}
    for mu in (0.0, 2.0):
        p = terrain.slope_probabilities(mu, 1.0)
        r = transitions.mfpt_on_map(tm, table_choice, p)
        out[f"mfpt_on_map_{mu:g}"] = {"mfpt": fx(r.mfpt), "phi": digest(r.phi), "sweeps": r.sweeps}
        out[f"passage_{mu:g}"] = [fx(transitions.passage_time_from(tm, table_choice, p, s)) for s in (0, 100, 790)]
        out[f"survival_{mu:g}"] = digest(transitions.survival_curve(tm, table_choice, p, 0, 200))
    return out


def compute(parts=("paper", "paper_slow", "kernel")) -> dict:
    mesh = load_mesh()
    out = {}
    if "paper" in parts:
        out["paper"] = paper_reference(mesh)
    if "paper_slow" in parts:
        out["paper_slow"] = paper_slow_reference(mesh)
    if "kernel" in parts:
        out["kernel"] = kernel_reference(mesh)
    return out


def main(argv) -> int:
    parts = tuple(argv) or ("paper", "paper_slow", "kernel")
    old = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
    old.update(compute(parts))
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE} ({', '.join(parts)})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
