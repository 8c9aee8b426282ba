"""Pure-Python cores of the online (ROS 2) stack: terrain stream, simulator session, policy agent.

The three node packages (``terrain_node``, ``biped_sim_node``, ``switching_policy_node``) are
thin adapters over these classes; :func:`closed_loop_walk` runs the same loop in one process and
is the reference the ROS integration test compares against (same seeds give the same per-step
states, slopes and choices, bit for bit). Nothing here imports rclpy.

Step protocol (one decision per pre-impact state)
-------------------------------------------------
Every pre-impact state the simulator produces gets a *global step index* ``g`` (0, 1, 2, ...
over the whole run, across walks) and a sim time ``t_ns`` (integer nanoseconds, strictly
increasing). For the state of index ``g``:

1. the terrain gives the true slope of the coming step ``slope(g)`` and the lookahead the policy
   sees ``lookahead(g)`` (equal unless ``lookahead_noise_deg > 0``);
2. the policy chooses the controller from the state and the lookahead;
3. the simulator applies the step map with that controller on the true slope; the result is the
   state ``g + 1`` (or a fall, after which a new walk starts from the initial state, also with
   index ``g + 1``, if the session resets on falls).

The slope of step ``g`` depends only on the seed and ``g`` (random access into a seeded stream),
never on arrival order or timing.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import _validate
from . import terrain as _terrain

STATE_DIM = 10
NUM_JOINTS = 5
JOINT_NAMES = ("q1_stance_hip", "q2_swing_hip", "q3_stance_knee", "q4_swing_knee", "q5_torso")
"""Names of the five generalised coordinates as published (q5 is the torso's absolute angle)."""
CONTROLLERS = (1, 2)
MAX_STEP_INDEX = 10**8
"""Largest global step index the terrain stream serves (guards against absurd requests)."""

_BLOCK = 1024  # slopes drawn per refill of a stream; fixed so the sequence depends on the seed only
_SLOPE_TOL_DEG = 1e-9


# --------------------------------------------------------------------------------------------
# Validation helpers (shared by the cores and the nodes)
# --------------------------------------------------------------------------------------------

def validate_state(state, name: str = "pre-impact state") -> np.ndarray:
    """Return ``state`` as a float64 array of shape (10,), or raise ValueError naming the problem."""
    try:
        a = np.asarray(state, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 10 numbers (q1..q5 [rad], dq1..dq5 [rad/s])") from None
    if a.ndim != 1 or a.shape[0] != STATE_DIM:
        raise ValueError(f"{name} must have {STATE_DIM} values (q1..q5, dq1..dq5), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = [i for i in range(STATE_DIM) if not math.isfinite(a[i])]
        raise ValueError(f"{name} has non-finite values at positions {bad}")
    return a


def validate_slope_rad(slope_rad, name: str = "slope") -> float:
    """Return ``slope_rad`` as float, or raise ValueError if non-finite or outside S's range."""
    try:
        s = float(slope_rad)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number [rad], got {slope_rad!r}") from None
    if not math.isfinite(s):
        raise ValueError(f"{name} must be finite, got {slope_rad!r}")
    deg = math.degrees(s)
    if deg < _terrain.SLOPE_MIN_DEG - _SLOPE_TOL_DEG or deg > _terrain.SLOPE_MAX_DEG + _SLOPE_TOL_DEG:
        raise ValueError(f"{name} {deg:g} deg ({s:g} rad) is outside the slope set's range "
                         f"[{_terrain.SLOPE_MIN_DEG:g}, {_terrain.SLOPE_MAX_DEG:g}] deg")
    return s


def validate_controller(controller) -> int:
    """Return the controller as int 1 or 2, or raise ValueError."""
    try:
        f = float(controller)
    except (TypeError, ValueError):
        raise ValueError(f"controller must be 1 or 2, got {controller!r}") from None
    if not math.isfinite(f) or f != int(f) or int(f) not in CONTROLLERS:
        raise ValueError(f"controller must be 1 or 2, got {controller!r}")
    return int(f)


def format_step_id(global_step: int, walk: int, walk_step: int) -> str:
    """Human-readable step identifier: ``"step/<global_step>/walk/<walk>/walk_step/<walk_step>"``.

    Used in logs and diagnostics. The header *stamp* (sim time) is the join key of the step-loop
    messages and ``biped/step_info`` names the step of each stamp; recordings made before that
    topic existed carry this string in ``header.frame_id``.
    """
    return f"step/{int(global_step)}/walk/{int(walk)}/walk_step/{int(walk_step)}"


def parse_step_id(frame_id: str) -> tuple[int, int, int]:
    """Inverse of :func:`format_step_id`; raises ValueError for anything else."""
    parts = str(frame_id).split("/")
    if len(parts) != 6 or parts[0] != "step" or parts[2] != "walk" or parts[4] != "walk_step":
        raise ValueError(f"frame_id {frame_id!r} is not a step id 'step/<g>/walk/<w>/walk_step/<k>'")
    try:
        g, w, k = int(parts[1]), int(parts[3]), int(parts[5])
    except ValueError:
        raise ValueError(f"frame_id {frame_id!r} has non-integer step indices") from None
    if g < 0 or w < 0 or k < 0:
        raise ValueError(f"frame_id {frame_id!r} has negative step indices")
    return g, w, k


def split_ns(t_ns: int) -> tuple[int, int]:
    """Nanoseconds -> (sec, nanosec) of builtin_interfaces/Time."""
    t = int(t_ns)
    if t < 0:
        raise ValueError(f"sim time must be >= 0, got {t} ns")
    return t // 1_000_000_000, t % 1_000_000_000


def join_ns(sec: int, nanosec: int) -> int:
    return int(sec) * 1_000_000_000 + int(nanosec)


def state_from_joint_arrays(names: Sequence[str], position: Sequence[float],
                            velocity: Sequence[float]) -> np.ndarray:
    """Pre-impact state from the fields of a sensor_msgs/JointState (validated, (10,) float64).

    ``names`` may be empty (positional q1..q5) or a permutation of :data:`JOINT_NAMES`.
    """
    pos = list(position)
    vel = list(velocity)
    if len(pos) != NUM_JOINTS or len(vel) != NUM_JOINTS:
        raise ValueError(f"pre-impact state needs {NUM_JOINTS} joint positions and {NUM_JOINTS} "
                         f"velocities (q1..q5, dq1..dq5), got {len(pos)} positions and {len(vel)} velocities")
    names = list(names)
    if names:
        if len(names) != NUM_JOINTS or sorted(names) != sorted(JOINT_NAMES):
            raise ValueError(f"joint names {names} are not {list(JOINT_NAMES)}")
        if names != list(JOINT_NAMES):
            order = [names.index(n) for n in JOINT_NAMES]
            pos = [pos[i] for i in order]
            vel = [vel[i] for i in order]
    return validate_state(pos + vel)


def slope_deg_to_rad(slope_deg: float) -> float:
    """The one conversion used for slopes on the wire (so in-process and ROS agree bit for bit)."""
    return math.radians(float(slope_deg))


# --------------------------------------------------------------------------------------------
# Terrain stream
# --------------------------------------------------------------------------------------------

class StepIndexGuard:
    """Which step indices a terrain serves: it must not be made to draw millions of slopes.

    The simulator asks for indices 0, 1, 2, ... (one more per step). An index up to ``max_jump``
    beyond the largest one served so far is admitted, but the indices *skipped over* count
    against a budget of ``max_jump`` for the whole run: thirty requests each 100,000 beyond the
    last are not admitted one by one. So the slopes drawn stay below (indices served) + max_jump,
    and so does the memory of the stream's cache. Indices at or below the largest served (repeats,
    a restarted simulator) are always admitted: they draw nothing new.
    """

    def __init__(self, max_jump: int = 100_000):
        if isinstance(max_jump, bool) or int(max_jump) != max_jump or max_jump < 1:
            raise ValueError(f"max_jump must be a positive integer, got {max_jump!r}")
        self.max_jump = int(max_jump)
        self.highest = -1
        self.skipped = 0  # indices jumped over so far (never served)

    def check(self, index: int) -> None:
        """Raise ValueError if ``index`` may not be served; nothing is recorded (see :meth:`served`)."""
        gap = index - self.highest - 1
        if gap > 0 and self.skipped + gap > self.max_jump:
            raise ValueError(f"step {index} would skip {gap} steps beyond the last served ({self.highest}); "
                             f"{self.skipped} of the run's max_jump={self.max_jump} are used already")

    def served(self, index: int) -> None:
        gap = index - self.highest - 1
        if gap > 0:
            self.skipped += gap
        self.highest = max(self.highest, index)


class TerrainExhausted(IndexError):
    """A replayed slope sequence has no slope for the requested step (and does not loop)."""


@dataclasses.dataclass(frozen=True)
class TerrainSample:
    """Slope of step ``index``: the true slope (simulator) and the lookahead (policy)."""

    index: int
    slope_deg: float
    slope_rad: float
    lookahead_deg: float
    lookahead_rad: float


def load_slope_file(path) -> np.ndarray:
    """Read a replay file of slopes in degrees, one per step; validate every value.

    Formats: ``.npy`` (1-D array), or text (``.txt``/``.csv``/anything else): numbers separated
    by newlines, commas or whitespace; ``#`` starts a comment. Every value must be finite, inside
    S's range and a member of S (a multiple of 0.25 deg) -- the policy and mesh only know S.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"slope file {p} does not exist")
    if p.suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
            raise ValueError(f"slope file {p} is not a readable .npy array: {exc}") from None
        vals = np.asarray(arr, dtype=float)
        if vals.ndim != 1:
            raise ValueError(f"slope file {p} must hold a 1-D array, got shape {vals.shape}")
        where = [f"element {i}" for i in range(vals.size)]
    else:
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"slope file {p} is not readable text: {exc}") from None
        out, where = [], []
        for lineno, line in enumerate(text.splitlines(), start=1):
            line = line.split("#", 1)[0]
            for tok in line.replace(",", " ").split():
                try:
                    out.append(float(tok))
                except ValueError:
                    raise ValueError(f"slope file {p} line {lineno}: {tok!r} is not a number") from None
                where.append(f"line {lineno}")
        vals = np.asarray(out, dtype=float)
    if vals.size == 0:
        raise ValueError(f"slope file {p} holds no slopes")
    for v, w in zip(vals, where):
        try:
            _validate.slope_deg(v)
        except ValueError as exc:
            raise ValueError(f"slope file {p} {w}: {exc}") from None
        if abs(_terrain.snap_slope_deg(v) - v) > _SLOPE_TOL_DEG:
            raise ValueError(f"slope file {p} {w}: {v:g} deg is not in the slope set S "
                             f"(multiples of {_terrain.SLOPE_STEP_DEG:g} deg)")
    return np.asarray(_terrain.snap_slope_deg(vals), dtype=float)


class TerrainStream:
    """Per-step slopes: drawn from N(mean, sigma^2) discretised on S, or replayed from a sequence.

    Random mode uses ``metastable.terrain.sample_slope_indices`` (the same law as the Markov
    chain; ``discretisation="cdf"`` is the law of a continuous N(mean, sigma^2) draw snapped to the
    nearest member of S). ``sigma_deg = 0`` gives the constant slope ``snap(mean)``.

    The lookahead is the true slope plus N(0, lookahead_noise_deg^2) noise drawn from a *separate*
    stream (child 1 of ``SeedSequence(seed)``; the slopes use child 0), so switching noise on or
    off never changes the true slopes. The noisy lookahead is clipped to S's range but not snapped
    (the policy looks up the nearest member of S).

    Slopes are served by global step index (random access, cached), so the sequence depends only
    on the seed and the index.
    """

    def __init__(self, mean_deg: float = 0.0, sigma_deg: float = 1.0, seed: int = 0, *,
                 lookahead_noise_deg: float = 0.0, discretisation: str = "pdf",
                 slopes_deg: Sequence[float] | None = None, replay_loop: bool = True):
        self.lookahead_noise_deg = float(lookahead_noise_deg)
        if not math.isfinite(self.lookahead_noise_deg) or self.lookahead_noise_deg < 0:
            raise ValueError(f"lookahead_noise_deg must be finite and >= 0, got {lookahead_noise_deg!r}")
        if isinstance(seed, bool) or int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        self.mean_deg = float(mean_deg)
        self.sigma_deg = float(sigma_deg)
        self.discretisation = discretisation
        self.replay_loop = bool(replay_loop)
        self._replay = None
        if slopes_deg is not None:
            arr = np.asarray(slopes_deg, dtype=float)
            if arr.ndim != 1 or arr.size == 0:
                raise ValueError("slopes_deg must be a non-empty 1-D sequence")
            for i, v in enumerate(arr):
                try:
                    _validate.slope_deg(v)
                except ValueError as exc:
                    raise ValueError(f"replayed slope {i}: {exc}") from None
            self._replay = np.asarray(_terrain.snap_slope_deg(arr), dtype=float)
            self._probs = None
        else:
            if not math.isfinite(self.mean_deg):
                raise ValueError(f"mean_deg must be finite, got {mean_deg!r}")
            if not math.isfinite(self.sigma_deg) or self.sigma_deg < 0:
                raise ValueError(f"sigma_deg must be finite and >= 0, got {sigma_deg!r}")
            if discretisation not in _terrain.DISCRETISATIONS:
                raise ValueError(f"unknown discretisation {discretisation!r}; "
                                 f"expected one of {_terrain.DISCRETISATIONS}")
            if self.sigma_deg > 0:
                self._probs = _terrain.slope_probabilities(self.mean_deg, self.sigma_deg, discretisation)
            else:
                self._probs = None
                self._const = float(_terrain.snap_slope_deg(self.mean_deg))
        child_slopes, child_noise = np.random.SeedSequence(self.seed).spawn(2)
        self._rng = np.random.default_rng(child_slopes)
        self._noise_rng = np.random.default_rng(child_noise)
        self._slope_blocks: list[np.ndarray] = []  # indices into S, _BLOCK per block
        self._noise_blocks: list[np.ndarray] = []

    @classmethod
    def from_file(cls, path, *, seed: int = 0, lookahead_noise_deg: float = 0.0,
                  replay_loop: bool = True) -> "TerrainStream":
        """Replay the slopes of ``path`` (see :func:`load_slope_file`)."""
        return cls(seed=seed, lookahead_noise_deg=lookahead_noise_deg,
                   slopes_deg=load_slope_file(path), replay_loop=replay_loop)

    @property
    def replaying(self) -> bool:
        return self._replay is not None

    def _check_index(self, index) -> int:
        if isinstance(index, bool) or int(index) != index:
            raise ValueError(f"step index must be an integer, got {index!r}")
        i = int(index)
        if i < 0 or i > MAX_STEP_INDEX:
            raise ValueError(f"step index {i} outside [0, {MAX_STEP_INDEX}]")
        return i

    def slope_deg(self, index: int) -> float:
        """True slope [deg] of the step taken from the state with global index ``index``."""
        i = self._check_index(index)
        if self._replay is not None:
            n = self._replay.size
            if i >= n and not self.replay_loop:
                raise TerrainExhausted(f"the replayed slope sequence has {n} slopes; step {i} has none")
            return float(self._replay[i % n])
        if self._probs is None:
            return self._const
        b = i // _BLOCK
        while len(self._slope_blocks) <= b:
            idx = _terrain.sample_slope_indices(self._rng, self.mean_deg, self.sigma_deg, _BLOCK,
                                                self.discretisation)
            self._slope_blocks.append(np.asarray(idx, dtype=np.int16))
        return float(_terrain.SLOPES_DEG[self._slope_blocks[b][i % _BLOCK]])

    def lookahead_deg(self, index: int) -> float:
        """Slope [deg] the policy is told for step ``index``: true slope (+ noise, clipped to S's range)."""
        true = self.slope_deg(index)
        if self.lookahead_noise_deg == 0.0:
            return true
        i = int(index)
        b = i // _BLOCK
        while len(self._noise_blocks) <= b:
            self._noise_blocks.append(self._noise_rng.standard_normal(_BLOCK))
        noisy = true + self.lookahead_noise_deg * float(self._noise_blocks[b][i % _BLOCK])
        return float(min(max(noisy, _terrain.SLOPE_MIN_DEG), _terrain.SLOPE_MAX_DEG))

    def sample(self, index: int) -> TerrainSample:
        s = self.slope_deg(index)
        la = self.lookahead_deg(index)
        return TerrainSample(int(index), s, slope_deg_to_rad(s), la, slope_deg_to_rad(la))


# --------------------------------------------------------------------------------------------
# Simulator session
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PreImpact:
    """A pre-impact state the simulator publishes, with its identifiers."""

    global_step: int
    walk: int
    walk_step: int
    sim_time_ns: int
    state: np.ndarray


@dataclasses.dataclass
class WalkStats:
    """Statistics of one walk (from its initial state to its fall or to the end of the run)."""

    walk: int
    steps: int = 0                 # successful steps
    fell: bool = False
    reason: str | None = None      # failure reason (metastable.step.FAILURE_REASONS) if fell
    distance_m: float = 0.0        # sum of step lengths of the successful steps
    sim_duration_s: float = 0.0    # sim time from the walk's start to its last event
    controller_counts: dict = dataclasses.field(default_factory=lambda: {1: 0, 2: 0})
    first_global_step: int = 0

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["controller_counts"] = {str(k): int(v) for k, v in self.controller_counts.items()}
        return d


@dataclasses.dataclass(frozen=True)
class StepOutcome:
    """What one application of the step map did."""

    start: PreImpact
    controller: int
    slope_rad: float
    failed: bool
    reason: str | None
    duration_s: float
    step_length_m: float
    next: PreImpact | None          # next state to decide on (None when the run is over)
    walk_ended: WalkStats | None    # stats of the walk that ended with this step (fall), if any
    trajectory: dict | None = None  # the swing phase (metastable.step.step(..., trajectory=True)), if kept


def sim_time_increment_ns(duration_s: float) -> int:
    """Sim-time advance of one step [ns]: the step's duration rounded, at least 1 ns."""
    d = float(duration_s)
    if not math.isfinite(d) or d < 0:
        d = 0.0
    return max(1, int(round(d * 1e9)))


class SimulatorSession:
    """Holds the current pre-impact state and applies chosen controllers through the step map.

    Parameters
    ----------
    initial_state : (10,) pre-impact state every walk starts from (usually a gait fixed point).
    config : metastable.config.ModelConfig (default ``DEFAULT_CONFIG``).
    max_steps : int
        The run is finished after this many successful steps in total (0 = no limit).
    max_falls : int
        The run is finished after this many falls (0 = no limit).
    reset_on_fall : bool
        After a fall start a new walk from ``initial_state`` (else the run is finished).
    step_fn : callable ``(state, slope_rad, controller, config) -> StepResult``
        The step map; defaults to :func:`metastable.step.step` (injectable for tests).
    trajectory : bool
        Ask the step map for the swing phase too (``trajectory=True``) and return it in
        :attr:`StepOutcome.trajectory`. The step's result is the same bit for bit (the kernel only
        copies its states out).
    """

    def __init__(self, initial_state, config=None, *, max_steps: int = 0, max_falls: int = 0,
                 reset_on_fall: bool = True, step_fn: Callable | None = None, trajectory: bool = False):
        self.initial_state = validate_state(initial_state, "initial state").copy()
        self.initial_state.setflags(write=False)
        if config is None:
            from .config import DEFAULT_CONFIG
            config = DEFAULT_CONFIG
        self.config = config
        if step_fn is None:
            from .step import step as step_fn
        self._step_fn = step_fn
        self._step_kw = {"trajectory": True} if trajectory else {}
        for name, val in (("max_steps", max_steps), ("max_falls", max_falls)):
            if isinstance(val, bool) or int(val) != val or val < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {val!r}")
        self.max_steps = int(max_steps)
        self.max_falls = int(max_falls)
        self.reset_on_fall = bool(reset_on_fall)
        self.total_steps = 0
        self.total_falls = 0
        self.walks: list[WalkStats] = []
        self._walk_start_ns = 0
        self._current: PreImpact | None = None
        self._prefetched = None
        self._last_controller = None
        self._transitions: dict = {}
        self.prefetch_hits = 0
        self.prefetch_misses = 0
        self._next_global = 0
        self._sim_time_ns = 0
        self._start_walk()

    @classmethod
    def from_gait(cls, controller: int = 1, slope_deg: float = 0.0, config=None, *,
                  gait_fn: Callable | None = None, **kwargs) -> "SimulatorSession":
        """Start from the period-one gait of ``controller`` on ``slope_deg`` (``metastable.gait``)."""
        state = gait_initial_state(controller, slope_deg, config, gait_fn=gait_fn)
        return cls(state, config, **kwargs)

    # -- state -------------------------------------------------------------------------------
    @property
    def current(self) -> PreImpact | None:
        """The pre-impact state awaiting a decision (None once the run is finished)."""
        return self._current

    @property
    def finished(self) -> bool:
        return self._current is None

    @property
    def sim_time_ns(self) -> int:
        return self._sim_time_ns

    def _limits_reached(self) -> bool:
        return ((self.max_steps and self.total_steps >= self.max_steps)
                or (self.max_falls and self.total_falls >= self.max_falls))

    def _start_walk(self) -> None:
        w = len(self.walks)
        self.walks.append(WalkStats(walk=w, first_global_step=self._next_global))
        self._walk_start_ns = self._sim_time_ns
        self._current = self._make(self.initial_state.copy(), walk=w, walk_step=0)

    def _make(self, state, walk, walk_step) -> PreImpact:
        state = np.array(state, dtype=float)
        state.setflags(write=False)
        p = PreImpact(self._next_global, walk, walk_step, self._sim_time_ns, state)
        self._next_global += 1
        return p

    def finish(self) -> WalkStats | None:
        """End the run now (e.g. on shutdown); returns the stats of the walk that was in progress."""
        if self._current is None:
            return None
        self._current = None
        return self.walks[-1]

    def reset(self) -> PreImpact:
        """Abandon the current walk (if any) and start a new one from the initial state."""
        if self._current is not None:
            self._current = None
        self._start_walk()
        return self._current

    @property
    def last_controller(self) -> int | None:
        """Controller of the most recent step taken (None before the first step)."""
        return self._last_controller

    def predict_controller(self) -> tuple[int, float]:
        """Guess the coming decision from the decisions so far: (controller, estimated probability).

        A first-order predictor (like a branch predictor): counts of (previous controller -> next
        controller) with a Laplace prior. It knows nothing of the policy; a policy that alternates
        or keeps its controller is learnt within a few steps. Used only to decide what to
        :meth:`prefetch`.
        """
        row = self._transitions.get(self._last_controller, {})
        n1, n2 = row.get(1, 0) + 1, row.get(2, 0) + 1
        return (1, n1 / (n1 + n2)) if n1 >= n2 else (2, n2 / (n1 + n2))

    def prefetch(self, controller, slope_rad) -> None:
        """Compute the step from the current state for a *guessed* controller ahead of the decision.

        The step map is a pure function, so when :meth:`apply` is then called with the same
        controller and slope it uses this result (bit-identical to computing it then); any other
        call recomputes. Lets a node overlap the physics with waiting for the policy's choice.
        """
        if self._current is None:
            return
        c = validate_controller(controller)
        s = validate_slope_rad(slope_rad)
        self._prefetched = (self._current.global_step, c, s,
                            self._step_fn(self._current.state, s, c, self.config, **self._step_kw))

    def apply(self, controller, slope_rad) -> StepOutcome:
        """Take the step from the current state with ``controller`` on the ground of ``slope_rad``."""
        if self._current is None:
            raise RuntimeError("the run is finished; no state awaits a decision")
        c = validate_controller(controller)
        s = validate_slope_rad(slope_rad)
        start = self._current
        pre, self._prefetched = self._prefetched, None
        if pre is not None and pre[0] == start.global_step and pre[1] == c and pre[2] == s:
            res = pre[3]
            self.prefetch_hits += 1
        else:
            res = self._step_fn(start.state, s, c, self.config, **self._step_kw)
            if pre is not None:
                self.prefetch_misses += 1
        row = self._transitions.setdefault(self._last_controller, {})
        row[c] = row.get(c, 0) + 1
        self._last_controller = c
        stats = self.walks[-1]
        stats.controller_counts[c] = stats.controller_counts.get(c, 0) + 1
        self._sim_time_ns += sim_time_increment_ns(res.duration_s)
        stats.sim_duration_s = (self._sim_time_ns - self._walk_start_ns) * 1e-9
        ended = None
        if res.failed or res.next_state is None:
            reason = res.reason or "non_finite"
            stats.fell, stats.reason = True, reason
            self.total_falls += 1
            ended = stats
            self._current = None
            if self.reset_on_fall and not self._limits_reached():
                self._start_walk()
            failed = True
        else:
            reason = None
            failed = False
            stats.steps += 1
            stats.distance_m += float(res.step_length_m)
            self.total_steps += 1
            if self._limits_reached():
                self._current = None
            else:
                self._current = self._make(res.next_state, walk=start.walk, walk_step=start.walk_step + 1)
        return StepOutcome(start=start, controller=c, slope_rad=s, failed=failed, reason=reason,
                           duration_s=float(res.duration_s), step_length_m=float(res.step_length_m),
                           next=self._current, walk_ended=ended,
                           trajectory=getattr(res, "trajectory", None) if self._step_kw else None)


def gait_initial_state(controller: int = 1, slope_deg: float = 0.0, config=None, *,
                       gait_fn: Callable | None = None) -> np.ndarray:
    """Pre-impact state walks start from: the period-one gait of ``controller`` on ``slope_deg``.

    By default this is ``metastable.gait.default_start_state`` (the state meshing starts from too:
    if the gait on ``slope_deg`` is invalid, e.g. violates friction, the nearest valid gait towards
    the controller's home slope), memoised per process. ``gait_fn(c, slope_rad, config)`` returning
    an object with ``.state`` (or the state) replaces it.
    """
    c = validate_controller(controller)
    s = validate_slope_rad(slope_deg_to_rad(slope_deg), "gait slope")
    if config is None:
        from .config import DEFAULT_CONFIG
        config = DEFAULT_CONFIG
    if gait_fn is None:
        return _default_gait_state(c, s, config).copy()
    gait = gait_fn(c, s, config)
    state = getattr(gait, "state", gait)
    return validate_state(state, f"gait fixed point of controller {c} on {slope_deg:g} deg").copy()


@functools.lru_cache(maxsize=16)
def _default_gait_state(c: int, slope_rad: float, config) -> np.ndarray:
    from .gait import default_start_state
    state = validate_state(default_start_state(c, config, math.degrees(slope_rad)),
                           f"start state of controller {c} on {math.degrees(slope_rad):g} deg").copy()
    state.setflags(write=False)
    return state


# --------------------------------------------------------------------------------------------
# Policy agent
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Decision:
    controller: int
    distance: float      # squared weighted distance to the nearest mesh state (eq. 15)
    mesh_index: int
    far: bool            # distance > far threshold (state outside the mesh's resolution)
    slope_index: int     # index into S of the lookahead used for the lookup


def default_policy_candidates() -> list[Path]:
    """Where the default policy table is looked for, in order."""
    cands = []
    env = os.environ.get("METASTABLE_POLICY")
    if env:
        cands.append(Path(env))
    cands.append(Path.cwd() / "policies" / "default.npz")
    repo = Path(__file__).resolve().parents[2]  # src/metastable/online.py -> repository root
    cands.append(repo / "policies" / "default.npz")
    out = []
    for c in cands:
        if c not in out:
            out.append(c)
    return out


def default_policy_path() -> Path:
    """The default policy table (``$METASTABLE_POLICY``, ./policies/default.npz, <repo>/policies/default.npz).

    Raises FileNotFoundError listing every place looked at when none exists.
    """
    cands = default_policy_candidates()
    for c in cands:
        if c.is_file():
            return c
    raise FileNotFoundError("no default policy table: looked for " + ", ".join(str(c) for c in cands)
                            + "; build one (metastable policy ...) or pass a table explicitly")


class PolicyAgent:
    """Wraps a policy table: validates inputs, chooses the controller, flags far-from-mesh states.

    Parameters
    ----------
    table : a ``metastable.policy_table.PolicyTable`` (anything with ``choose(state, slope_deg)
        -> (controller, distance, mesh_index)`` and a ``metadata`` dict).
    far_factor : float
        A state is *far* from the mesh when its squared weighted distance exceeds
        ``far_factor * d_max`` (``d_max`` from the table's metadata: below it Algorithm 1 snaps a
        state to the mesh). ``far_distance`` overrides the threshold directly.
    """

    def __init__(self, table, *, far_factor: float = 1.0, far_distance: float | None = None):
        self.table = table
        meta = getattr(table, "metadata", None) or {}
        self.metadata = dict(meta) if isinstance(meta, dict) else {}
        if far_distance is None:
            ff = float(far_factor)
            if not math.isfinite(ff) or ff <= 0:
                raise ValueError(f"far_factor must be finite and > 0, got {far_factor!r}")
            d_max = self.metadata.get("d_max")
            try:
                d_max = float(d_max)
            except (TypeError, ValueError):
                d_max = None
            far_distance = ff * d_max if d_max is not None and math.isfinite(d_max) and d_max > 0 else math.inf
        self.far_distance = float(far_distance)

    @classmethod
    def from_file(cls, path=None, **kwargs) -> "PolicyAgent":
        """Load a table with ``metastable.policy_table.load_policy_table`` (default table if None).

        Raises ValueError with a clear message for a missing or unreadable file.
        """
        p = default_policy_path() if path in (None, "") else Path(path)
        if not p.is_file():
            raise ValueError(f"policy table {p} does not exist")
        from .policy_table import load_policy_table
        try:
            table = load_policy_table(p)
        except Exception as exc:  # noqa: BLE001 - a corrupt file must become a clear error
            text = str(exc)
            if str(p) not in text:
                text = f"policy table {p} could not be loaded: {type(exc).__name__}: {text}"
            raise ValueError(text) from None
        agent = cls(table, **kwargs)
        agent.path = p
        return agent

    def decide(self, state, slope_rad) -> Decision:
        """Choose the controller for the step from ``state`` whose upcoming slope is ``slope_rad``."""
        x = validate_state(state)
        s = validate_slope_rad(slope_rad, "lookahead slope")
        slope_deg = math.degrees(s)
        controller, distance, mesh_index = self.table.choose(x, slope_deg)
        c = validate_controller(controller)
        d = float(distance)
        return Decision(c, d, int(mesh_index), bool(d > self.far_distance),
                        int(_terrain.slope_index(slope_deg)))


# --------------------------------------------------------------------------------------------
# In-process closed loop (the reference for the ROS stack)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class WalkLog:
    """Per-decision record of a closed-loop run (arrays, one row per decision)."""

    global_step: np.ndarray
    walk: np.ndarray
    walk_step: np.ndarray
    sim_time_ns: np.ndarray
    state: np.ndarray            # (K, 10)
    slope_rad: np.ndarray
    lookahead_rad: np.ndarray
    controller: np.ndarray
    distance: np.ndarray
    mesh_index: np.ndarray
    far: np.ndarray
    failed: np.ndarray
    reason: list
    walks: list                  # WalkStats of every walk
    wall_time_s: float
    decision_time_s: np.ndarray  # time spent in PolicyAgent.decide per decision

    @property
    def steps(self) -> int:
        return int(np.count_nonzero(~self.failed))

    @property
    def falls(self) -> int:
        return int(np.count_nonzero(self.failed))

    def __len__(self) -> int:
        return int(self.global_step.size)


def closed_loop_walk(agent: PolicyAgent, terrain: TerrainStream, session: SimulatorSession,
                     *, max_decisions: int | None = None, clock=time.perf_counter) -> WalkLog:
    """Run terrain -> policy -> simulator in one process until the session is finished.

    The same objects built with the same parameters as the nodes' give the same per-step states,
    slopes and choices as the three-process ROS loop. ``max_decisions`` is a safety cap for
    sessions without limits.
    """
    if session.finished:
        raise ValueError("the session is already finished")
    if max_decisions is None and not (session.max_steps or session.max_falls
                                      or not session.reset_on_fall):
        raise ValueError("the session has no limit (max_steps, max_falls or reset_on_fall=False); "
                         "pass max_decisions")
    rows = {k: [] for k in ("global_step", "walk", "walk_step", "sim_time_ns", "state", "slope_rad",
                            "lookahead_rad", "controller", "distance", "mesh_index", "far", "failed",
                            "reason", "decision_time_s")}
    t0 = clock()
    n = 0
    while not session.finished and (max_decisions is None or n < max_decisions):
        cur = session.current
        smp = terrain.sample(cur.global_step)
        td = clock()
        dec = agent.decide(cur.state, smp.lookahead_rad)
        rows["decision_time_s"].append(clock() - td)
        out = session.apply(dec.controller, smp.slope_rad)
        rows["global_step"].append(cur.global_step)
        rows["walk"].append(cur.walk)
        rows["walk_step"].append(cur.walk_step)
        rows["sim_time_ns"].append(cur.sim_time_ns)
        rows["state"].append(cur.state)
        rows["slope_rad"].append(smp.slope_rad)
        rows["lookahead_rad"].append(smp.lookahead_rad)
        rows["controller"].append(dec.controller)
        rows["distance"].append(dec.distance)
        rows["mesh_index"].append(dec.mesh_index)
        rows["far"].append(dec.far)
        rows["failed"].append(out.failed)
        rows["reason"].append(out.reason)
        n += 1
    wall = clock() - t0
    if not session.finished:
        session.finish()
    st = np.array(rows["state"], dtype=float).reshape(-1, STATE_DIM)
    return WalkLog(
        global_step=np.array(rows["global_step"], dtype=np.int64),
        walk=np.array(rows["walk"], dtype=np.int64),
        walk_step=np.array(rows["walk_step"], dtype=np.int64),
        sim_time_ns=np.array(rows["sim_time_ns"], dtype=np.int64),
        state=st,
        slope_rad=np.array(rows["slope_rad"], dtype=float),
        lookahead_rad=np.array(rows["lookahead_rad"], dtype=float),
        controller=np.array(rows["controller"], dtype=np.int8),
        distance=np.array(rows["distance"], dtype=float),
        mesh_index=np.array(rows["mesh_index"], dtype=np.int64),
        far=np.array(rows["far"], dtype=bool),
        failed=np.array(rows["failed"], dtype=bool),
        reason=rows["reason"],
        walks=list(session.walks),
        wall_time_s=wall,
        decision_time_s=np.array(rows["decision_time_s"], dtype=float),
    )
