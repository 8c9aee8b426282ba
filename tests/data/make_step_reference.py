"""Write tests/data/step_reference.npz: outputs of the step map at a pinned revision.

The restructured kernels (issue E part 2, issue I) must reproduce the step map of revision
``benchmarks/pinned_kernel.PINNED_REVISION`` bit for bit. This script runs that revision's
``step_batch``, ``step(..., trajectory=True)`` and ``posture_failures`` (imported from git, see
benchmarks/pinned_kernel.py) on a fixed set of inputs and stores inputs and outputs; the test
tests/test_step_kernels.py runs the current code on the same inputs and compares the bytes.

Inputs (about 3,900 step simulations):
- the default model on every slope of S (81) with both controllers, 12 states of the committed
  default mesh each (1,944), plus 500 perturbed mesh states on random slopes and controllers and a
  few non-finite or crafted states;
- 120 inputs for each of 12 non-default model options (friction off, explicit sliding law,
  literal phase rule, no saturation, impact on the next ground, 2 substeps, 0.5 ms control,
  minimum hip height, the literal RABBIT set, rotor inertia, a short time limit, posture checks
  off), so that every field of the options is exercised;
- 40 of them again through ``step(..., trajectory=True)`` (the simulator node's path): SHA-256
  digests of every recorded array, and two trajectories in full.

With ``--full-mesh`` it also steps every entry of the committed default mesh (791 states x 81
slopes x 2 controllers) and stores a SHA-256 digest of the four outputs, after checking the
outcomes and durations against the mesh file itself.

Usage: .venv/bin/python tests/data/make_step_reference.py [--full-mesh]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from pinned_kernel import PINNED_REVISION, load_pinned, pinned_config  # noqa: E402

from metastable.config import REFLECTED_ROTOR_INERTIA, ModelConfig  # noqa: E402

OUT = HERE / "step_reference.npz"
MESH = REPO / "meshes" / "default" / "mesh.npz"
SLOPES_RAD = np.deg2rad(np.round(-10.0 + np.arange(81) / 4.0, 10))
TRAJ_KEYS = ("t", "q", "dq", "ddq", "u", "grf")

# (name, overrides of the default ModelConfig); index 0 is the default model
CONFIGS = [
    ("default", {}),
    ("friction_off", {"friction_check": "off"}),
    ("explicit", {"sliding_law": "explicit"}),
    ("literal", {"phase_rule": "literal"}),
    ("no_clip", {"saturation": "none"}),
    ("impact_next", {"impact_ground": "next"}),
    ("substeps2", {"substeps": 2}),
    ("control_dt_half", {"control_dt": 5e-4}),
    ("hip_min_height", {"hip_min_height_m": 0.72}),
    ("rabbit", {"parameter_set": "rabbit"}),
    ("rotor", {"rotor_inertia": REFLECTED_ROTOR_INERTIA}),
    ("short_time", {"max_step_time": 0.3}),
    ("posture_off", {"friction_check": "off", "knee_hyperextension_deg": 180.0, "hip_range_deg": (0.0, 360.0),
                     "torso_limit_deg": 90.0}),
    ("rabbit_friction_off", {"parameter_set": "rabbit", "friction_check": "off"}),
    ("rabbit_posture_off", {"parameter_set": "rabbit", "friction_check": "off", "knee_hyperextension_deg": 180.0,
                            "hip_range_deg": (0.0, 360.0), "torso_limit_deg": 90.0}),
]
# crafted states of tests/test_step.py (found on the literal RABBIT set): (state, slope deg, config name)
_G1 = [2.8265, 3.6657, -0.0071, -0.3684, -0.0705, -2.291, -0.7284, 0.0705, 0.0376, 0.38]
CRAFTED = [
    ([2.449, 4.2992, -0.0833, -0.479, 0.0396, -2.0542, -0.7939, -0.072, -2.5216, 1.4235], 0.0, "rabbit"),
    ([2.826, 3.666, -0.007, -0.368, -0.07, -6.747, 0.174, -0.248, -3.52, -6.815], -2.0, "rabbit_posture_off"),
    (_G1[:5] + [-8.291] + _G1[6:], -2.0, "rabbit_friction_off"),                    # knee hyperextension
    (_G1[:5] + [-5.291] + _G1[6:], -2.0, "rabbit_friction_off"),
    (_G1[:9] + [-4.62], -2.0, "rabbit_friction_off"),                                 # torso fall
    (_G1[:7] + [2.0705] + _G1[8:], -2.0, "rabbit_friction_off"),                      # scuffing
    (_G1[:5] + [-4.291] + _G1[6:], -2.0, "rabbit"),
    (_G1[:5] + [-0.291] + _G1[6:], -2.0, "rabbit"),
    (_G1[:6] + [-2.7284] + _G1[7:], -2.0, "rabbit"),
    (_G1, -2.0, "rabbit"),
]


def config_of(index: int) -> ModelConfig:
    return ModelConfig().replace(**CONFIGS[index][1])


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def build_inputs(base: np.ndarray):
    """Inputs (X, slopes, controllers, config index, mesh index or -1), deterministic."""
    rng = np.random.default_rng(20261216)
    n = base.shape[0]
    X, S, C, K, M = [], [], [], [], []

    def add(x, s, c, k, m):
        X.append(np.asarray(x, float))
        S.append(float(s))
        C.append(int(c))
        K.append(int(k))
        M.append(int(m))

    # default model: every slope, both controllers, 12 mesh states each
    for j in range(81):
        for c in (1, 2):
            for m in rng.choice(n, 12, replace=False):
                add(base[m], SLOPES_RAD[j], c, 0, m)
    # perturbed mesh states
    for _ in range(500):
        m = int(rng.integers(n))
        x = base[m] + np.concatenate([rng.normal(0, 0.03, 5), rng.normal(0, 0.3, 5)])
        add(x, SLOPES_RAD[rng.integers(81)], rng.integers(1, 3), 0, -1)
    # non-finite and crafted states
    x = base[0].copy()
    x[3] = np.nan
    add(x, 0.0, 1, 0, -1)
    x = base[1].copy()
    x[7] = np.inf
    add(x, 0.0, 2, 0, -1)
    g = base[2].copy()
    add(np.concatenate([g[[1, 0, 3, 2, 4]], g[5:]]), 0.0, 1, 0, -1)      # swing foot behind
    for dv, i in ((-2.0, 6), (-2.0, 5), (2.0, 5), (2.0, 7), (-5.0, 9), (-6.0, 5)):
        y = base[3].copy()
        y[i] += dv
        add(y, math.radians(-2.0), 1, 0, -1)
    names = [c[0] for c in CONFIGS]
    for x, s_deg, name in CRAFTED:
        add(x, math.radians(s_deg), 1, names.index(name), -1)
    # the other model options
    for k in range(1, len(CONFIGS)):
        for _ in range(120):
            m = int(rng.integers(n))
            if rng.random() < 0.25:
                x = base[m] + np.concatenate([rng.normal(0, 0.02, 5), rng.normal(0, 0.2, 5)])
                mi = -1
            else:
                x = base[m]
                mi = m
            add(x, SLOPES_RAD[rng.integers(81)], rng.integers(1, 3), k, mi)
    return (np.array(X), np.array(S), np.array(C, np.int64), np.array(K, np.int8), np.array(M, np.int16))


def run_batches(step_batch, cfg_of, X, S, C, K):
    """step_batch over the inputs, one call per model config; outputs in input order."""
    nxt = np.empty((len(X), 10))
    codes = np.empty(len(X), np.int8)
    dur = np.empty(len(X))
    lengths = np.empty(len(X))
    for k in np.unique(K):
        idx = np.flatnonzero(K == k)
        a, b, c, d = step_batch(X[idx], S[idx], C[idx], cfg_of(int(k)))
        nxt[idx], codes[idx], dur[idx], lengths[idx] = a, b, c, d
    return nxt, codes, dur, lengths


def trajectory_selection(codes, K):
    """40 inputs for the recorded path: 16 default successes, 8 default failures, 16 others."""
    rng = np.random.default_rng(7)
    dflt = K == 0
    ok = np.flatnonzero(dflt & (codes == 0))
    bad = np.flatnonzero(dflt & (codes != 0))
    other = np.flatnonzero(~dflt)
    return np.concatenate([rng.choice(ok, 16, replace=False), rng.choice(bad, 8, replace=False),
                           rng.choice(other, 16, replace=False)])


def run_trajectories(step, cfg_of, X, S, C, K, sel):
    """step(..., trajectory=True) on the selection: per-input digest of every output."""
    out = []
    full = {}
    for n, i in enumerate(sel):
        r = step(X[i], S[i], int(C[i]), cfg_of(int(K[i])), trajectory=True)
        nxt = np.full(10, np.nan) if r.next_state is None else r.next_state
        post = np.full(10, np.nan) if r.post_impact_state is None else r.post_impact_state
        out.append(digest(nxt, post, np.array([r.duration_s, r.step_length_m]),
                          np.frombuffer(str(r.reason).encode(), np.uint8),
                          *(r.trajectory[k] for k in TRAJ_KEYS)))
        if n in (0, 16):                  # one success, one failure in full
            for k in TRAJ_KEYS:
                full[f"traj{n}_{k}"] = r.trajectory[k]
            full[f"traj{n}_post"] = post
    return np.array(out), full


def full_mesh_digest(step_batch, config, mesh):
    """Digest of step_batch over every entry of the mesh (transitions._entries' order)."""
    states = mesh["states"]
    n = states.shape[0]
    i = np.repeat(np.arange(n), 162)
    j = np.tile(np.repeat(np.arange(81), 2), n)
    c = np.tile(np.array([1, 2] * 81), n)
    nxt, codes, dur, lengths = step_batch(states[i], SLOPES_RAD[j], c, config)
    if not np.array_equal(codes.reshape(n, 81, 2), mesh["reasons"]):
        raise SystemExit("the pinned revision does not reproduce the committed mesh's outcomes")
    if not np.array_equal(dur.astype(np.float32).reshape(n, 81, 2), mesh["durations"]):
        raise SystemExit("the pinned revision does not reproduce the committed mesh's durations")
    return digest(nxt, codes, dur, lengths)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full-mesh", action="store_true", help="also digest the full pass over the default mesh")
    a = ap.parse_args()
    old = load_pinned(PINNED_REVISION)
    mesh = np.load(MESH)
    base = mesh["states"]
    X, S, C, K, M = build_inputs(base)
    cfgs = [pinned_config(old, config_of(k)) for k in range(len(CONFIGS))]
    nxt, codes, dur, lengths = run_batches(old.step.step_batch, lambda k: cfgs[k], X, S, C, K)
    sel = trajectory_selection(codes, K)
    traj_digests, full = run_trajectories(old.step.step, lambda k: cfgs[k], X, S, C, K, sel)
    posture = old.step.posture_failures(np.concatenate([base, X[M < 0]]), cfgs[0])
    extra = {}
    if a.full_mesh:
        extra["full_mesh_digest"] = np.array(full_mesh_digest(old.step.step_batch, cfgs[0], mesh))
    X_extra = X[M < 0]
    np.savez_compressed(
        OUT, revision=np.array(PINNED_REVISION), configs_json=np.array(json.dumps(CONFIGS)),
        base_states=base, mesh_index=M, X_extra=X_extra, slopes=S, controllers=C.astype(np.int8),
        config_index=K, next_states=nxt, codes=codes, durations=dur, step_lengths=lengths,
        traj_index=sel.astype(np.int32), traj_digests=traj_digests, posture_codes=posture, **full, **extra)
    shares = {int(c): int(np.count_nonzero(codes == c)) for c in np.unique(codes)}
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KiB): {len(X)} inputs, outcome counts {shares}"
          + (f", full-mesh digest {extra['full_mesh_digest']}" if extra else ""))


if __name__ == "__main__":
    main()
