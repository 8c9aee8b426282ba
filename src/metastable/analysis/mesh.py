"""Meshing of the step-to-step dynamics (paper Algorithm 1, with SPEC.md section 8's correction).

Starting from an initial set P_i, every mesh state is stepped on every slope of S with every
controller; a resulting state x joins the mesh (and the queue of the next wave) when its distance
to the mesh, eq. 15's squared weighted distance d(x, P_f) = min_p sum_i ((x_i - p_i)/r_i)^2, is
at least ``d_max``; otherwise it is snapped to its nearest mesh state. Falls go to the failure
state. The result is the deterministic transition map T_d.

Order and exactness. A wave's (state, slope, controller) triples are processed in the fixed order
(source state, slope index, controller), so a state added early in a wave is seen by every later
candidate of the same wave. Step simulations run in parallel in batches; the sequential decision
pass uses a KD-tree (scipy cKDTree) of the mesh plus a brute-force scan of the states added since
the tree was built (the tree is rebuilt when that buffer grows), which gives exactly the decisions
of a brute-force search (`tests/test_mesh.py`).

Long runs. Progress (states, queue, simulations per second, ETA of the wave) goes to stderr; the
whole state of the algorithm is checkpointed atomically at batch boundaries at least every
``checkpoint_every_s`` seconds, and :func:`build_mesh` resumes from a checkpoint (also after
``kill -9``) to exactly the mesh an uninterrupted run gives, because every decision depends only on
the deterministic step map and on the decisions before it.

Files (format version 1): a mesh is an ``.npz`` written without pickle holding ``states``
(N, 10), ``weights_r`` (10,), ``T_d`` int32 (N, 81, 2) (failure index N), ``reasons`` int8
(N, 81, 2) (:data:`metastable.step.FAILURE_REASONS` codes), ``durations`` float32 (N, 81, 2) and
``metadata_json`` (d_max, model hash and options, wall time, simulations per second, ...).

Raw successors. Every transition map other than the paper's snapped T_d needs the unsnapped
successor of every (state, slope, controller) entry. Algorithm 1 simulates each of them exactly
once, so :func:`build_mesh` can keep them (``raw_successors_file``): row i of a flat float64 file
(81 x 2 x 10 values, NaN for falls) is written when state i is processed, flushed to disk before
every checkpoint, and rewritten identically after a resume. :func:`save_raw_successors` stores
them beside the mesh as ``<mesh>.raw-successors.npz``, the file the transition maps read
(:func:`load_raw_successors`), so no second pass of N x 162 step simulations is needed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
import weakref
from pathlib import Path

import numba as nb
import numpy as np

from metastable import __version__, terrain
from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.io.jsonio import file_metadata

FORMAT = "metastable-mesh"
FORMAT_VERSION = 1
N_SLOPES = terrain.N_SLOPES
N_CONTROLLERS = 2
CANDIDATES_PER_STATE = N_SLOPES * N_CONTROLLERS


class MeshError(ValueError):
    """A mesh or checkpoint file is missing, corrupt, of another version or of another model."""


@dataclasses.dataclass
class Mesh:
    """A mesh of pre-impact states and its transition map (Algorithm 1).

    ``states`` (N, 10) [rad, rad/s]; ``weights_r`` (10,) the weight vector R of eq. 15; ``T_d``
    int32 (N, 81, 2): the next state's index for every (state, slope of S, controller), N being
    the absorbing failure state; ``reasons`` int8 (N, 81, 2) the failure reason of each entry.
    """
    states: np.ndarray      # (N, 10)
    weights_r: np.ndarray   # (10,)
    d_max: float
    T_d: np.ndarray         # int32 (N, 81, 2), failure index N
    reasons: np.ndarray     # int8 (N, 81, 2)
    durations: np.ndarray   # float32 (N, 81, 2)
    metadata: dict
    #: (N, 81, 2, 10) unsnapped successors (NaN for falls) when :func:`build_mesh` kept them;
    #: not part of the mesh file (:func:`save_raw_successors` writes them beside it).
    raw_next: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def n_states(self) -> int:
        """N, the number of mesh states (the failure state excluded)."""
        return self.states.shape[0]

    @property
    def failure_index(self) -> int:
        """Index of the absorbing failure state in ``T_d`` (= N)."""
        return self.n_states


# ----------------------------------------------------------------------------- decisions

class _Builder:
    """Algorithm 1 state: mesh states, partially filled T_d, the queue; (de)serialisable."""

    def __init__(self, initial_states, weights_r, d_max):
        self.R = np.asarray(weights_r, dtype=np.float64)
        self.d_max = float(d_max)
        self.states = [np.asarray(x, dtype=np.float64) for x in initial_states]
        n = len(self.states)
        self.T = [np.full((N_SLOPES, N_CONTROLLERS), -1, np.int32) for _ in range(n)]
        self.reasons = [np.zeros((N_SLOPES, N_CONTROLLERS), np.int8) for _ in range(n)]
        self.durations = [np.zeros((N_SLOPES, N_CONTROLLERS), np.float32) for _ in range(n)]
        self.wave = list(range(n))   # Q2: source states of the current wave
        self.pos = 0                 # next source position in the wave
        self.next_wave: list = []    # Q
        self.waves_done = 0
        self.sims = 0
        self.sim_seconds = 0.0

    def process(self, sources, step_fn, config, max_states=None, raw_sink=None):
        """One batch of Algorithm 1: simulate the sources' candidates, decide them in order.

        ``raw_sink``: a :class:`_RawSuccessorFile` that receives the sources' unsnapped successors.
        """
        from scipy.spatial import cKDTree

        k = len(sources)
        X = np.repeat(np.array([self.states[i] for i in sources]), CANDIDATES_PER_STATE, axis=0)
        slopes = np.tile(np.repeat(np.deg2rad(terrain.SLOPES_DEG), N_CONTROLLERS), k)
        ctrls = np.tile(np.array([1, 2] * N_SLOPES), k)
        t0 = time.perf_counter()
        nxt, codes, dur, _ = step_fn(X, slopes, ctrls, config)
        self.sim_seconds += time.perf_counter() - t0
        self.sims += len(X)
        codes = np.asarray(codes, dtype=np.int8)
        if raw_sink is not None:
            raw_sink.write(sources, nxt)
        okidx = np.flatnonzero(codes == 0)
        inv = 1.0 / self.R
        cand = np.ascontiguousarray(nxt[okidx] * inv)
        out = np.full(len(cand), -1, np.int64)
        done = 0
        max_buf = 4096
        buf_w = np.empty((max_buf, 10))
        created_by = np.empty(max_buf, np.int64)
        while done < len(cand):
            tree = cKDTree(np.array(self.states) * inv)
            d, idx = tree.query(cand[done:])
            base = len(self.states)
            n_proc, n_buf = _decide_chunk(cand[done:], d * d, idx.astype(np.int64), self.d_max, base, max_buf,
                                          out[done:], buf_w, created_by)
            for b in range(n_buf):
                self.states.append(nxt[okidx[done + created_by[b]]].copy())
                self.T.append(np.full((N_SLOPES, N_CONTROLLERS), -1, np.int32))
                self.reasons.append(np.zeros((N_SLOPES, N_CONTROLLERS), np.int8))
                self.durations.append(np.zeros((N_SLOPES, N_CONTROLLERS), np.float32))
            self.next_wave.extend(range(base, base + n_buf))
            done += n_proc
            if max_states is not None and len(self.states) > max_states:
                raise MeshError(f"the mesh grew past max_states = {max_states}; use a larger d_max")
        targets = np.full(k * CANDIDATES_PER_STATE, -1, np.int64)
        targets[okidx] = out
        targets = targets.reshape(k, N_SLOPES, N_CONTROLLERS)
        codes = codes.reshape(k, N_SLOPES, N_CONTROLLERS)
        dur = np.asarray(dur, dtype=np.float32).reshape(k, N_SLOPES, N_CONTROLLERS)
        for r, i in enumerate(sources):
            self.T[i] = targets[r].astype(np.int32)
            self.reasons[i] = codes[r]
            self.durations[i] = dur[r]

    def to_arrays(self) -> dict:
        """The builder's whole state as arrays, for a checkpoint."""
        return {"states": np.array(self.states), "R": self.R, "T": np.array(self.T), "reasons": np.array(self.reasons),
                "durations": np.array(self.durations), "wave": np.array(self.wave, np.int64),
                "next_wave": np.array(self.next_wave, np.int64),
                "scalars": np.array([self.d_max, self.pos, self.waves_done, self.sims, self.sim_seconds])}

    @classmethod
    def from_arrays(cls, a) -> "_Builder":
        """A builder resumed from a checkpoint written by :meth:`to_arrays`."""
        b = cls.__new__(cls)
        b.R = a["R"]
        b.states = list(a["states"])
        b.T = list(a["T"])
        b.reasons = list(a["reasons"])
        b.durations = list(a["durations"])
        b.wave = a["wave"].tolist()
        b.next_wave = a["next_wave"].tolist()
        d_max, pos, waves, sims, secs = a["scalars"].tolist()
        b.d_max, b.pos, b.waves_done, b.sims, b.sim_seconds = d_max, int(pos), int(waves), int(sims), secs
        return b

@nb.njit(cache=True)
def _decide_chunk(cand_w, tree_d2, tree_idx, d_max, base, max_buf, out_idx, buf_w, created_by):
    """Sequential Algorithm-1 decisions (weighted coordinates, squared distances).

    tree_d2/tree_idx: nearest state of the mesh as it was when the tree was built. States added
    during this chunk are kept in buf_w and searched by brute force; the b-th gets index base + b.
    A candidate at distance >= d_max from everything is added; otherwise out_idx gets the index of
    its nearest state. Stops when the buffer is full. Returns (candidates processed, states added).
    """
    m = cand_w.shape[0]
    n_buf = 0
    for k in range(m):
        best = tree_d2[k]
        best_i = tree_idx[k]
        for b in range(n_buf):
            d = 0.0
            for c in range(10):
                t = cand_w[k, c] - buf_w[b, c]
                d += t * t
            if d < best:
                best = d
                best_i = base + b
        if best >= d_max:
            if n_buf >= max_buf:
                return k, n_buf
            for c in range(10):
                buf_w[n_buf, c] = cand_w[k, c]
            created_by[n_buf] = k
            out_idx[k] = base + n_buf
            n_buf += 1
        else:
            out_idx[k] = best_i
    return m, n_buf


# ----------------------------------------------------------------------------- raw successors

RAW_ROW_SHAPE = (N_SLOPES, N_CONTROLLERS, 10)
RAW_SCRATCH_NAME = "pass2.raw-successors.f8"
_RAW_ROW_VALUES = N_SLOPES * N_CONTROLLERS * 10
_RAW_ROW_BYTES = _RAW_ROW_VALUES * 8


class _RawSuccessorFile:
    """A flat little-endian float64 file whose row i holds mesh state i's unsnapped successors
    (81 slopes x 2 controllers x 10 coordinates, NaN for falls), written at its row's offset.

    Rows of states processed after the last checkpoint may be partly written when a run dies;
    a resumed run processes those states again and writes the same values.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        self._closer = weakref.finalize(self, os.close, self._fd)   # closed even when the build raises

    def write(self, sources, next_states):
        rows = np.ascontiguousarray(np.asarray(next_states, dtype="<f8").reshape(len(sources), _RAW_ROW_VALUES))
        # a batch's sources are consecutive states of a wave; write runs of consecutive indices at once
        src = np.asarray(sources, dtype=np.int64)
        breaks = np.flatnonzero(np.diff(src) != 1) + 1
        for a, b in zip(np.r_[0, breaks], np.r_[breaks, len(src)]):
            os.pwrite(self._fd, rows[a:b].tobytes(), int(src[a]) * _RAW_ROW_BYTES)

    def clear(self):
        """Drop every row (a fresh build rewrites them all)."""
        os.ftruncate(self._fd, 0)

    def flush(self):
        os.fsync(self._fd)

    def rows_on_disk(self) -> int:
        return os.fstat(self._fd).st_size // _RAW_ROW_BYTES

    def read(self, n: int) -> np.ndarray:
        """The first ``n`` rows as an (n, 81, 2, 10) float64 array."""
        self.flush()
        if self.rows_on_disk() < n:
            raise MeshError(f"raw successors file {self.path} holds {self.rows_on_disk()} rows, the mesh has {n} states")
        a = np.fromfile(self.path, dtype="<f8", count=n * _RAW_ROW_VALUES)
        return a.reshape((n,) + RAW_ROW_SHAPE).astype(np.float64, copy=False)

    def close(self):
        self._closer()


def raw_successors_path(mesh_path) -> Path:
    """Where the raw successors of the mesh file ``mesh_path`` live: ``<stem>.raw-successors.npz``."""
    p = Path(mesh_path)
    return p.with_name(p.stem + ".raw-successors.npz")


def save_raw_successors(path, next_states, model_hash: str, *, source: str = "") -> Path:
    """Write a mesh's raw successors, (N, 81, 2, 10) float64 with NaN for falls, atomically."""
    nxt = np.asarray(next_states, dtype=np.float64)
    if nxt.ndim != 4 or nxt.shape[1:] != RAW_ROW_SHAPE:
        raise ValueError(f"raw successors must have shape (N, {N_SLOPES}, {N_CONTROLLERS}, 10), got {nxt.shape}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"model_hash": model_hash, "n_states": int(nxt.shape[0]), "source": source}
    _atomic_savez(p, next_states=nxt, metadata_json=np.array(json.dumps(meta)))
    return p


def load_raw_successors(path, model_hash: str, n_states: int) -> np.ndarray:
    """The raw successors saved by :func:`save_raw_successors`; MeshError when the file is missing,
    corrupt, of another model or of another number of states."""
    p = Path(path)
    a = _load_npz(p, "raw successors")
    if "next_states" not in a or "metadata_json" not in a:
        raise MeshError(f"raw successors {p}: missing next_states or metadata_json")
    try:
        meta = json.loads(str(a["metadata_json"]))
    except ValueError:
        raise MeshError(f"raw successors {p}: metadata_json is not JSON") from None
    if not isinstance(meta, dict) or meta.get("model_hash") != model_hash:
        got = meta.get("model_hash") if isinstance(meta, dict) else None
        raise MeshError(f"raw successors {p} belong to model {got!r}, not {model_hash!r}")
    nxt = a["next_states"]
    if nxt.shape != (n_states,) + RAW_ROW_SHAPE or nxt.dtype != np.float64:
        raise MeshError(f"raw successors {p}: shape {nxt.shape} {nxt.dtype}, expected float64 "
                        f"({n_states}, {N_SLOPES}, {N_CONTROLLERS}, 10)")
    return nxt


# ----------------------------------------------------------------------------- files

def _atomic_savez(path: Path, **arrays):
    tmp = path.with_name(path.name + ".tmp.npz")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _load_npz(path: Path, what: str) -> dict:
    from metastable.io.safeio import PathError, check_input_file

    try:
        check_input_file(path, what)
    except PathError as exc:
        raise MeshError(str(exc)) from None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - any way the bytes fail to read (zlib.error, a bad .npy header, ...)
        raise MeshError(f"{what} {path} is truncated or corrupt ({type(exc).__name__}: {exc})") from None


def save_mesh(path, mesh: Mesh) -> Path:
    """Write ``mesh`` (with its metadata and format version) to an .npz file atomically."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(mesh.metadata)
    meta.update({"format": FORMAT, "format_version": FORMAT_VERSION, "n_states": mesh.n_states, "d_max": mesh.d_max})
    _atomic_savez(p, states=mesh.states, weights_r=mesh.weights_r, T_d=mesh.T_d, reasons=mesh.reasons,
                  durations=mesh.durations, metadata_json=np.array(json.dumps(meta, sort_keys=True)))
    return p


def load_mesh(path, expected_model_hash: str | None = None) -> Mesh:
    """Load and validate a mesh file; MeshError names the file and the problem."""
    p = Path(path)
    a = _load_npz(p, "mesh")
    need = ("states", "weights_r", "T_d", "reasons", "durations", "metadata_json")
    missing = [k for k in need if k not in a]
    if missing:
        raise MeshError(f"mesh {p}: missing array(s) {missing}; not a {FORMAT} file")
    meta = file_metadata(a["metadata_json"], f"mesh {p}", FORMAT, MeshError)
    if meta.get("format_version") != FORMAT_VERSION:
        raise MeshError(f"mesh {p}: format version {meta.get('format_version')!r}, this library reads {FORMAT_VERSION}")
    if expected_model_hash is not None and meta.get("model_hash") != expected_model_hash:
        raise MeshError(f"mesh {p} was built for model {meta.get('model_hash')!r}, not {expected_model_hash!r}")
    X, T = a["states"], a["T_d"]
    n = X.shape[0] if X.ndim == 2 else -1
    if X.ndim != 2 or X.shape[1] != 10 or not np.all(np.isfinite(X)):
        raise MeshError(f"mesh {p}: states must be finite with shape (N, 10), got {X.shape}")
    if T.shape != (n, N_SLOPES, N_CONTROLLERS) or T.dtype != np.int32 or T.min() < 0 or T.max() > n:
        raise MeshError(f"mesh {p}: T_d must be int32 (N, 81, 2) with entries in [0, N]")
    Rw = a["weights_r"]
    if Rw.shape != (10,) or not np.all(np.isfinite(Rw)) or np.any(Rw <= 0):
        raise MeshError(f"mesh {p}: weights_r must be 10 finite positive values, got shape {Rw.shape}")
    if a["reasons"].shape != T.shape or a["reasons"].dtype != np.int8:
        raise MeshError(f"mesh {p}: reasons must be int8 with the shape of T_d")
    if a["durations"].shape != T.shape or not np.issubdtype(a["durations"].dtype, np.floating):
        raise MeshError(f"mesh {p}: durations must be floats with the shape of T_d")
    if not np.array_equal(a["reasons"] != 0, T == n):
        raise MeshError(f"mesh {p}: failure reasons and failure entries of T_d disagree")
    d_max = meta.get("d_max")
    if not isinstance(d_max, (int, float)) or not (math.isfinite(d_max) and d_max > 0):
        raise MeshError(f"mesh {p}: d_max must be a positive number, got {d_max!r}")
    return Mesh(X, a["weights_r"], float(meta["d_max"]), T, a["reasons"], a["durations"], meta)


# ----------------------------------------------------------------------------- driver

def build_mesh(initial_states, weights_r, d_max: float, config: ModelConfig = DEFAULT_CONFIG, *,
               step_fn=None, checkpoint=None, checkpoint_every_s: float = 120.0, batch_states: int = 64,
               max_states: int | None = None, progress: bool = True, stop_after_batches: int | None = None,
               label: str = "mesh", raw_successors_file=None) -> Mesh | None:
    """Algorithm 1 from ``initial_states`` with weights R and threshold d_max.

    ``checkpoint``: path of a checkpoint file; if it exists the run resumes from it (its model hash,
    R and d_max must match). ``max_states``: raise MeshError if the mesh grows beyond it (a guard
    against a too-small d_max). ``stop_after_batches`` simulates an
    interruption (returns None after that many batches, leaving the checkpoint) for tests.
    ``step_fn``: where the step simulations run, with the signature of ``step_batch`` (default), e.g.
    a :class:`metastable.engine.RayEngine`; the mesh does not depend on it, and a checkpoint made
    with one engine resumes with another. ``raw_successors_file``: path of a scratch file in which
    every simulated successor is kept (see the module docstring); the result's ``raw_next`` then
    holds them, equal to what :func:`metastable.analysis.transitions.raw_successors` re-simulates.
    A checkpoint made without it resumes without it (with a note on stderr).
    """
    from metastable.dynamics.step import step_batch

    step_fn = step_fn or step_batch
    R = np.asarray(weights_r, dtype=np.float64)
    if R.shape != (10,) or not np.all(np.isfinite(R)) or np.any(R <= 0):
        raise ValueError("weights_r must be 10 finite positive values")
    if not (math.isfinite(d_max) and d_max > 0):
        raise ValueError(f"d_max must be a positive number, got {d_max!r}")
    P0 = np.asarray(initial_states, dtype=np.float64)
    if P0.ndim != 2 or P0.shape[1] != 10 or P0.shape[0] < 1 or not np.all(np.isfinite(P0)):
        raise ValueError("initial_states must be finite with shape (M, 10), M >= 1")
    model_hash = config.model_hash()
    ck = None if checkpoint is None else Path(checkpoint)
    builder = None
    wall0 = time.time()
    wall_before = 0.0
    if ck is not None and ck.exists():
        a = _load_npz(ck, "mesh checkpoint")
        meta = json.loads(str(a.pop("metadata_json")))
        if meta.get("model_hash") != model_hash or meta.get("format") != FORMAT + "-checkpoint":
            raise MeshError(f"mesh checkpoint {ck} belongs to another model or run (hash {meta.get('model_hash')!r}); "
                            "delete it or use another --checkpoint")
        builder = _Builder.from_arrays(a)
        if not (np.array_equal(builder.R, R) and builder.d_max == float(d_max)):
            raise MeshError(f"mesh checkpoint {ck} was made with other weights or d_max")
        wall_before = float(meta.get("wall_s", 0.0))
    raw = None
    if raw_successors_file is not None:
        raw = _RawSuccessorFile(raw_successors_file)
        if builder is None:
            raw.clear()
        else:
            processed = np.flatnonzero((np.array(builder.T) >= 0).any(axis=(1, 2)) |
                                       (np.array(builder.reasons) != 0).any(axis=(1, 2)))
            need = int(processed[-1]) + 1 if processed.size else 0
            if not meta.get("raw_successors") or raw.rows_on_disk() < need:
                why = ("was made without keeping them" if not meta.get("raw_successors")
                       else f"needs {need} rows of {raw.path}, which holds {raw.rows_on_disk()}")
                print(f"mesh checkpoint {ck} {why}: the raw successors are not kept in this run "
                      "(a transition map will simulate them again)", file=sys.stderr)
                raw.close()
                raw = None
    if builder is None:
        builder = _Builder(P0, R, d_max)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(builder.wave) * CANDIDATES_PER_STATE, initial=builder.pos * CANDIDATES_PER_STATE,
                   desc=f"{label} wave {builder.waves_done + 1}", unit="sim", file=sys.stderr, dynamic_ncols=True)
    last_ck = time.time()
    batches = 0

    def save_checkpoint():
        if ck is None:
            return
        if raw is not None:
            raw.flush()   # the checkpoint never claims rows that are not on disk
        meta = {"format": FORMAT + "-checkpoint", "model_hash": model_hash, "wall_s": wall_before + time.time() - wall0,
                "raw_successors": raw is not None}
        ck.parent.mkdir(parents=True, exist_ok=True)
        _atomic_savez(ck, metadata_json=np.array(json.dumps(meta)), **builder.to_arrays())

    while builder.wave:
        while builder.pos < len(builder.wave):
            sources = builder.wave[builder.pos:builder.pos + batch_states]
            builder.process(sources, step_fn, config, max_states, raw_sink=raw)
            builder.pos += len(sources)
            batches += 1
            if bar is not None:
                bar.update(len(sources) * CANDIDATES_PER_STATE)
                rate = builder.sims / builder.sim_seconds if builder.sim_seconds > 0 else 0.0
                bar.set_postfix(states=len(builder.states), queue=len(builder.next_wave), sims_per_s=f"{rate:.0f}",
                                workers=getattr(step_fn, "workers", "all cores"))
            if time.time() - last_ck >= checkpoint_every_s:
                save_checkpoint()
                last_ck = time.time()
            if stop_after_batches is not None and batches >= stop_after_batches:
                save_checkpoint()
                if bar is not None:
                    bar.close()
                if raw is not None:
                    raw.close()
                return None
        builder.wave = builder.next_wave
        builder.next_wave = []
        builder.pos = 0
        builder.waves_done += 1
        if bar is not None:
            bar.close()
            bar = None
            if builder.wave:
                from tqdm import tqdm

                bar = tqdm(total=len(builder.wave) * CANDIDATES_PER_STATE, desc=f"{label} wave {builder.waves_done + 1}",
                           unit="sim", file=sys.stderr, dynamic_ncols=True)
        save_checkpoint()
        last_ck = time.time()
    if bar is not None:
        bar.close()
    n = len(builder.states)
    T = np.array(builder.T, dtype=np.int32)
    T[T < 0] = n
    wall = wall_before + time.time() - wall0
    meta = {"label": label, "model_hash": model_hash, "model_config": config.to_dict(), "library_version": __version__,
            "initial_states": int(P0.shape[0]), "waves": builder.waves_done, "step_simulations": int(builder.sims),
            "wall_s": round(wall, 3),
            "step_simulations_per_s": round(builder.sims / builder.sim_seconds, 1) if builder.sim_seconds else None,
            "failure_fraction": float(np.mean(T == n))}
    reasons = np.array(builder.reasons, dtype=np.int8)
    meta["candidate_outcomes"] = outcome_shares(reasons)
    raw_next = None
    if raw is not None:
        try:
            raw_next = raw.read(n)
        finally:
            raw.close()
        if not np.array_equal(np.isnan(raw_next).any(axis=3), reasons != 0):
            raise MeshError(f"raw successors file {raw.path} disagrees with the mesh's failures; delete it and "
                            "build the transition map from a re-simulation")
    return Mesh(np.array(builder.states), R.copy(), float(d_max), T, reasons,
                np.array(builder.durations, dtype=np.float32), meta, raw_next=raw_next)


def outcome_shares(reasons) -> dict:
    """Share of the (state, slope, controller) candidates ending in each outcome.

    ``reasons``: int8 codes of :data:`metastable.step.FAILURE_REASONS`, any shape. Returns
    {reason name: fraction} for every reason that occurs ("ok" for the candidates that walked),
    in code order; the fractions sum to 1.
    """
    from metastable.dynamics.step import FAILURE_REASONS

    r = np.asarray(reasons).ravel()
    counts = np.bincount(r.astype(np.int64), minlength=len(FAILURE_REASONS))
    total = max(int(r.size), 1)
    return {FAILURE_REASONS[k]: round(float(c) / total, 6) for k, c in enumerate(counts) if c}


WEIGHTS = ("std", "sensitivity")
SENSITIVITY_SLOPES_DEG = (-4.0, 0.0, 4.0)


def sensitivity_weights(states, weights_r, config: ModelConfig = DEFAULT_CONFIG, *, step_fn=None,
                        slopes_deg=SENSITIVITY_SLOPES_DEG, max_states: int = 200, rel_step: float = 1e-3,
                        seed: int = 0) -> tuple[np.ndarray, dict]:
    """Weights R from the local sensitivity of the step map (the paper's Section VII suggestion).

    With the step map's output measured in units of ``weights_r`` (the paper's R, one standard
    deviation per coordinate), coordinate k's sensitivity is the RMS over a sample of ``states``
    (at most ``max_states``, seeded), the slopes ``slopes_deg`` and both controllers of
    ``||(h(x + e_k delta_k) - h(x - e_k delta_k)) / weights_r|| / (2 rel_step)`` with
    ``delta_k = rel_step weights_r[k]`` (central differences; entries where either side fails
    are left out). The new weight is ``weights_r[k] / sensitivity_k``: a move of one weight along
    any coordinate moves the next state by about one standard deviation, so eq. 15's distance
    measures how far apart two states' successors land rather than how far apart the states are.
    The weights are scaled to the geometric mean of ``weights_r`` so that a cell of a given
    ``d_max`` keeps its 10-D volume (a mesh of the same d_max has a comparable size).

    Returns (R (10,), info dict with the sensitivities, the samples used and the settings).
    Raises ValueError when no perturbed pair survives.
    """
    from metastable.dynamics.step import step_batch

    step_fn = step_fn or step_batch
    X = np.asarray(states, dtype=np.float64)
    R0 = np.asarray(weights_r, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 10 or len(X) == 0 or not np.all(np.isfinite(X)):
        raise ValueError("states must be a non-empty (N, 10) array of finite pre-impact states")
    if R0.shape != (10,) or not np.all(np.isfinite(R0)) or np.any(R0 <= 0):
        raise ValueError("weights_r must be 10 finite positive values")
    if not (math.isfinite(rel_step) and rel_step > 0):
        raise ValueError(f"rel_step must be a positive number, got {rel_step!r}")
    rng = np.random.default_rng(seed)
    if len(X) > max_states:
        X = X[np.sort(rng.choice(len(X), size=max_states, replace=False))]
    slopes = np.deg2rad(np.asarray(slopes_deg, dtype=np.float64))
    M, S = len(X), len(slopes)
    # rows ordered (state, slope, controller, coordinate, sign)
    base = np.repeat(X, S * 2 * 10 * 2, axis=0)
    k = np.tile(np.repeat(np.arange(10), 2), M * S * 2)
    sign = np.tile(np.array([1.0, -1.0]), M * S * 2 * 10)
    base[np.arange(len(base)), k] += sign * rel_step * R0[k]
    sl = np.tile(np.repeat(slopes, 2 * 10 * 2), M)
    ctrl = np.tile(np.repeat(np.array([1, 2]), 10 * 2), M * S)
    nxt, codes, _, _ = step_fn(base, sl, ctrl, config)
    nxt = nxt.reshape(M * S * 2, 10, 2, 10)
    ok = (np.asarray(codes).reshape(M * S * 2, 10, 2) == 0).all(axis=2)          # (entries, coordinate)
    g = np.linalg.norm((nxt[:, :, 0] - nxt[:, :, 1]) / R0, axis=2) / (2 * rel_step)   # (entries, coordinate)
    used = ok.sum(axis=0)
    if np.any(used == 0):
        raise ValueError("sensitivity_weights: every perturbed step failed for coordinate(s) "
                         f"{np.flatnonzero(used == 0).tolist()}; give states that walk")
    sens = np.sqrt(np.where(ok, g ** 2, 0.0).sum(axis=0) / used)
    sens = np.where(sens > 1e-12, sens, 1e-12)
    R = R0 / sens
    R *= math.exp(float(np.mean(np.log(R0)) - np.mean(np.log(R))))
    info = {"weights": "sensitivity", "sensitivity": [float(v) for v in sens], "states_sampled": int(M),
            "slopes_deg": [float(v) for v in slopes_deg], "rel_step": float(rel_step), "seed": int(seed),
            "pairs_used": [int(v) for v in used], "reference_weights_r": [float(v) for v in R0]}
    return R, info


def two_pass_mesh(initial_states, d_max: float, config: ModelConfig = DEFAULT_CONFIG, *, d_max_first: float | None = None,
                  checkpoint_dir=None, progress: bool = True, weights: str = "std", keep_raw_successors: bool = False,
                  **kwargs) -> tuple[Mesh, Mesh]:
    """The paper's two passes: R = 1 first, then R = the standard deviation of the first mesh's
    states. ``d_max_first`` (default ``d_max``) is the first pass's threshold, in raw units.

    ``keep_raw_successors``: the final pass keeps its raw successors (``final.raw_next``), in the
    scratch file ``pass2.raw-successors.f8`` of ``checkpoint_dir`` (which it then requires).

    ``weights="sensitivity"``: the second pass uses :func:`sensitivity_weights` of the first
    mesh's states (relative to their standard deviations) instead; recorded in the metadata.
    """
    if weights not in WEIGHTS:
        raise ValueError(f"unknown weights {weights!r}; expected one of {', '.join(WEIGHTS)}")
    ckd = None if checkpoint_dir is None else Path(checkpoint_dir)
    if keep_raw_successors and ckd is None:
        raise ValueError("keep_raw_successors needs a checkpoint_dir for its scratch file")
    first = build_mesh(initial_states, np.ones(10), d_max if d_max_first is None else d_max_first, config,
                       checkpoint=None if ckd is None else ckd / "pass1.ckpt.npz", progress=progress,
                       label="pass 1 (R = 1)", **kwargs)
    R = first.states.std(axis=0)
    R = np.where(R > 1e-12, R, 1.0)
    info = {"weights": "std"}
    if weights == "sensitivity":
        R, info = sensitivity_weights(first.states, R, config, step_fn=kwargs.get("step_fn"))
    final = build_mesh(initial_states, R, d_max, config, checkpoint=None if ckd is None else ckd / "pass2.ckpt.npz",
                       progress=progress, label=f"pass 2 (R = {weights})",
                       raw_successors_file=ckd / RAW_SCRATCH_NAME if keep_raw_successors else None, **kwargs)
    final.metadata["first_pass"] = {"n_states": first.n_states, "d_max": first.d_max, "wall_s": first.metadata["wall_s"]}
    final.metadata["weights"] = info
    return first, final
