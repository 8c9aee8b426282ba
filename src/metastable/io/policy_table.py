"""Policy-table files: what the switching-policy node loads (format versions 1 and 2).

A policy table is an ``.npz`` archive written with ``allow_pickle=False`` holding

=================  ================  ==========================================================
array              dtype, shape      meaning
=================  ================  ==========================================================
``mesh_states``    float64 (N, 10)   mesh (pre-impact) states [rad, rad/s]
``weights_r``      float64 (10,)     R of eq. 15: d(x, p) = sum_i ((x_i - p_i) / r_i)^2
``slopes_deg``     float64 (81,)     the slope set S [deg]
``choice``         int8 (N, 81)      controller (1 or 2) for mesh state i and slope S[j];
                   or (N, 81, 81)    version 2, two-step lookahead: for mesh state i, slope S[j]
                                     and the next step's slope S[k]
``metadata_json``  str (0-d)         JSON object, see below
=================  ================  ==========================================================

Metadata keys: ``format`` = "metastable-policy-table", ``format_version`` (1 for one-step tables, so
that readers of version 1 still read them; 2 for two-step tables), ``lookahead_steps`` (1 or 2), ``policy_kind``,
``mean_deg``, ``sigma_deg``, ``d_max``, ``mesh_size``, ``library_version``, ``model_hash``
(:meth:`metastable.config.ModelConfig.model_hash`), ``model_config`` and free-form extras.

Lookup: the nearest mesh state in the weighted space (``x / R``) by a KD-tree (scipy cKDTree),
the slope snapped to S, and the table entry there. Errors are :class:`PolicyTableError` (a
``ValueError``) whose message names the file and the problem.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np

from metastable import __version__, _validate, terrain
from metastable.io.jsonio import file_metadata
from metastable.io.safeio import PathError, atomic_write_bytes, check_input_file, check_output_file

FORMAT = "metastable-policy-table"
FORMAT_VERSION = 2
"""The newest format version this library writes (two-step tables); it reads 1 and 2."""
READABLE_VERSIONS = (1, 2)
_ARRAYS = ("mesh_states", "weights_r", "slopes_deg", "choice", "metadata_json")


class PolicyTableError(ValueError):
    """A policy-table file is missing, corrupt, of another version or of another model."""


def save_policy_table(path, mesh_states, weights_r, choice, metadata: dict | None = None, config=None) -> Path:
    """Write a policy table (atomically: a temporary file is renamed into place).

    Parameters
    ----------
    path : file name (``.npz`` is appended by numpy if missing; the returned path is exact)
    mesh_states : (N, 10) float; weights_r : (10,) positive; choice : (N, 81) in {1, 2}, or
    (N, 81, 81) for a two-step lookahead (written as format version 2)
    metadata : dict of JSON-serialisable extras (policy_kind, mean_deg, sigma_deg, d_max, ...)
    config : ModelConfig whose hash and options are recorded (default: DEFAULT_CONFIG)
    """
    from metastable.config import DEFAULT_CONFIG

    cfg = config or DEFAULT_CONFIG
    X = np.ascontiguousarray(mesh_states, dtype=np.float64)
    R = np.ascontiguousarray(weights_r, dtype=np.float64)
    C = np.asarray(choice)
    _validate_arrays(X, R, terrain.SLOPES_DEG, C, where="save_policy_table")
    meta = dict(metadata or {})
    steps = C.ndim - 1
    meta.update({"format": FORMAT, "format_version": 1 if steps == 1 else 2, "lookahead_steps": steps,
                 "library_version": __version__,
                 "model_hash": cfg.model_hash(), "model_config": cfg.to_dict(), "mesh_size": int(X.shape[0])})
    for key in ("policy_kind", "mean_deg", "sigma_deg", "d_max"):
        meta.setdefault(key, None)
    p = check_output_file(path, "policy table")  # not a folder or device; its folder must exist
    if p.suffix != ".npz":
        p = check_output_file(p.with_suffix(p.suffix + ".npz") if p.suffix else p.with_suffix(".npz"),
                              "policy table")
    buf = io.BytesIO()
    np.savez_compressed(buf, mesh_states=X, weights_r=R, slopes_deg=terrain.SLOPES_DEG.astype(np.float64),
                        choice=C.astype(np.int8), metadata_json=np.array(json.dumps(meta, sort_keys=True)))
    return atomic_write_bytes(p, buf.getvalue())


def _validate_arrays(X, R, S, C, where, version: int = FORMAT_VERSION):
    def bad(msg):
        raise PolicyTableError(f"{where}: {msg}")

    if X.ndim != 2 or X.shape[1] != 10 or X.shape[0] < 1:
        bad(f"mesh_states must have shape (N, 10) with N >= 1, got {X.shape}")
    if not np.all(np.isfinite(X)):
        bad("mesh_states has non-finite values")
    if R.shape != (10,) or not np.all(np.isfinite(R)) or np.any(R <= 0):
        bad(f"weights_r must be 10 finite positive values, got shape {R.shape}")
    if S.shape != terrain.SLOPES_DEG.shape or not np.allclose(S, terrain.SLOPES_DEG, atol=1e-12):
        bad("slopes_deg is not the slope set S of this library (-10..10 deg in 0.25 deg steps)")
    ns = len(terrain.SLOPES_DEG)
    shapes = [(X.shape[0], ns)] + ([(X.shape[0], ns, ns)] if version >= 2 else [])
    if C.shape not in shapes:
        bad(f"choice must have shape {' or '.join(str(s) for s in shapes)}, got {C.shape}")
    if not np.issubdtype(C.dtype, np.integer):
        bad(f"choice must be integers 1 or 2, got dtype {C.dtype}")
    if not np.all((C == 1) | (C == 2)):
        bad("choice values must be 1 or 2")


class PolicyTable:
    """A loaded policy table with nearest-mesh-state lookup (see the module docstring)."""

    def __init__(self, mesh_states, weights_r, choice, metadata: dict, path=None, *, build_index: bool = True):
        """``build_index=False`` defers the KD-tree (and scipy.spatial's ~0.4 s import) to the first
        lookup: for a table that is only checked or read for its metadata."""
        self.mesh_states = np.ascontiguousarray(mesh_states, dtype=np.float64)
        self.weights_r = np.ascontiguousarray(weights_r, dtype=np.float64)
        self.choice = np.ascontiguousarray(choice, dtype=np.int8)
        self.metadata = dict(metadata)
        self.path = None if path is None else Path(path)
        self._inv_r = 1.0 / self.weights_r
        self._kdtree = None
        if build_index:
            self._index()
        self._buf = np.empty(10)

    def _index(self):
        """The KD-tree of the mesh states scaled by 1/r (the weighted distance of eq. 15), built once."""
        if self._kdtree is None:
            from scipy.spatial import cKDTree

            self._kdtree = cKDTree(self.mesh_states * self._inv_r)
        return self._kdtree

    def __len__(self) -> int:
        return self.mesh_states.shape[0]

    @property
    def d_max(self):
        """The mesh's threshold d_max of eq. 15 (None for tables made without one)."""
        return self.metadata.get("d_max")

    @property
    def lookahead_steps(self) -> int:
        """How many coming slopes the table is indexed by: 1, or 2 for a two-step lookahead."""
        return self.choice.ndim - 1

    def choose(self, pre_impact_state, slope_deg, next_slope_deg=None) -> tuple[int, float, int]:
        """(controller, squared weighted distance to the nearest mesh state, its index).

        ``slope_deg`` is the coming step's slope [deg]; a two-step table also needs
        ``next_slope_deg``, the slope of the step after it (a one-step table ignores it).
        """
        x = _validate.state(pre_impact_state, "pre_impact_state")
        s = _validate.slope_deg(slope_deg)
        np.multiply(x, self._inv_r, out=self._buf)
        dist, idx = self._index().query(self._buf)
        j = terrain.slope_index(s)
        if self.choice.ndim == 3:
            if next_slope_deg is None:
                raise ValueError("this is a two-step table: the next step's slope is needed too")
            k = terrain.slope_index(_validate.slope_deg(next_slope_deg, "next slope"))
            return int(self.choice[idx, j, k]), float(dist * dist), int(idx)
        return int(self.choice[idx, j]), float(dist * dist), int(idx)

    def choose_batch(self, states, slopes_deg, next_slopes_deg=None):
        """Vectorised :meth:`choose`: returns (controllers int8 (K,), distances (K,), indices (K,))."""
        X = _validate.states(states)
        if not np.all(np.isfinite(X)):
            raise ValueError("states have non-finite values")
        S = np.asarray(slopes_deg, dtype=np.float64).reshape(-1)
        if S.shape[0] != X.shape[0]:
            raise ValueError("one slope per state is needed")
        S = _validate.slopes_deg(S, S.shape[0], "slopes")
        dist, idx = self._index().query(X * self._inv_r)
        j = terrain.slope_index(S)
        if self.choice.ndim == 3:
            if next_slopes_deg is None:
                raise ValueError("this is a two-step table: the next steps' slopes are needed too")
            N = np.asarray(next_slopes_deg, dtype=np.float64).reshape(-1)
            if N.shape[0] != X.shape[0]:
                raise ValueError("one next slope per state is needed")
            N = _validate.slopes_deg(N, N.shape[0], "next slopes")
            return self.choice[idx, j, terrain.slope_index(N)], dist * dist, idx
        return self.choice[idx, j], dist * dist, idx


def load_policy_table(path, expected_model_hash: str | None = None, *, build_index: bool = True) -> PolicyTable:
    """Load and validate a policy table; raise PolicyTableError naming the file and the problem.

    ``build_index=False``: the nearest-state index is built at the first lookup instead
    (:class:`PolicyTable`), for a caller that only checks the table or reads its metadata.
    """
    p = Path(path)
    where = f"policy table {p}"
    try:
        check_input_file(p, "policy table")
    except PathError as exc:
        raise PolicyTableError(str(exc)) from None
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in _ARRAYS if k not in z.files]
            if missing:
                raise PolicyTableError(f"{where}: missing array(s) {missing}; not a {FORMAT} file")
            arrays = {k: z[k] for k in _ARRAYS}
    except PolicyTableError:
        raise
    except Exception as exc:  # noqa: BLE001 - any way the bytes fail to read (zlib.error, a bad .npy header, ...)
        raise PolicyTableError(f"{where} is truncated or corrupt ({type(exc).__name__}: {exc})") from None
    meta = file_metadata(arrays["metadata_json"], where, FORMAT, PolicyTableError)
    version = meta.get("format_version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise PolicyTableError(f"{where}: format version {version!r}, this library reads "
                               f"versions {', '.join(map(str, READABLE_VERSIONS))}")
    if expected_model_hash is not None and meta.get("model_hash") != expected_model_hash:
        raise PolicyTableError(f"{where} was built for model {meta.get('model_hash')!r}, not {expected_model_hash!r} "
                               "(different model options)")
    _validate_arrays(arrays["mesh_states"], arrays["weights_r"], arrays["slopes_deg"], arrays["choice"], where,
                     version)
    if meta.get("mesh_size") not in (None, arrays["mesh_states"].shape[0]):
        raise PolicyTableError(f"{where}: metadata says {meta.get('mesh_size')} mesh states, file holds "
                               f"{arrays['mesh_states'].shape[0]}")
    d_max = meta.get("d_max")
    if d_max is not None and not (isinstance(d_max, (int, float)) and math.isfinite(d_max) and d_max > 0):
        raise PolicyTableError(f"{where}: d_max must be a positive number, got {d_max!r}")
    return PolicyTable(arrays["mesh_states"], arrays["weights_r"], arrays["choice"], meta, p,
                       build_index=build_index)
