"""Simulator session: the current pre-impact state and the step map (the core of ``biped_sim_node``)."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import numpy as np

from metastable.online.common import slope_deg_to_rad, validate_controller, validate_slope_rad, validate_state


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
        """Return the statistics as a JSON-ready dict (controller counts keyed by strings)."""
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
    trajectory_rate_hz : float
        With ``trajectory``: the rate [Hz] the swing phase will be sampled at; only the rows such a
        sampler can take are recorded (``metastable.step.step(..., trajectory_rate_hz=...)``, the
        same samples from a fifth of the rows at 100 Hz). 0 = every integrator step.
    speculation_policy : metastable.online.PolicyAgent, optional
        A copy of the policy that decides the walk, for :meth:`policy_guess`: where the counts of
        :meth:`predict_controller` are unsure, a node can guess the choice from the policy's own
        table. Used only to decide what to :meth:`prefetch`; the decision stays the policy's.
    """

    def __init__(self, initial_state, config=None, *, max_steps: int = 0, max_falls: int = 0,
                 reset_on_fall: bool = True, step_fn: Callable | None = None, trajectory: bool = False,
                 trajectory_rate_hz: float = 0.0, speculation_policy=None):
        self.initial_state = validate_state(initial_state, "initial state").copy()
        self.initial_state.setflags(write=False)
        if config is None:
            from metastable.config import DEFAULT_CONFIG
            config = DEFAULT_CONFIG
        self.config = config
        if step_fn is None:
            from metastable.dynamics.step import step as step_fn
        self._step_fn = step_fn
        self._step_kw = {"trajectory": True} if trajectory else {}
        if trajectory and trajectory_rate_hz:
            from metastable.dynamics.step import record_grid

            record_grid(trajectory_rate_hz, config)  # ValueError for a rate that is not one
            self._step_kw["trajectory_rate_hz"] = float(trajectory_rate_hz)
        if speculation_policy is not None and not callable(getattr(speculation_policy, "decide", None)):
            raise ValueError("speculation_policy must be a PolicyAgent (an object with decide(state, slope_rad, "
                             f"next_slope_rad)), got {type(speculation_policy).__name__}")
        self.speculation_policy = speculation_policy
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
        self._transitions: dict = {}  # previous controller -> {controller: count}
        self._slope_transitions: dict = {}  # (previous controller, slope bin) -> {controller: count}
        self.prefetch_hits = 0
        self.prefetch_misses = 0
        self._next_global = 0
        self._sim_time_ns = 0
        self._start_walk()

    @classmethod
    def from_gait(cls, controller: int = 1, slope_deg: float = 0.0, config=None, *,
                  gait_fn: Callable | None = None, **kwargs) -> "SimulatorSession":
        """Start from the period-one gait of ``controller`` on ``slope_deg`` (``metastable.gait``).

        Parameters
        ----------
        controller : int
            1 or 2.
        slope_deg : float
            Slope of the gait [deg] (the nearest valid gait towards the controller's home slope if it
            is invalid there: :func:`metastable.gait.default_start_state`).
        config : metastable.config.ModelConfig, optional
        gait_fn : callable, optional
            ``(controller, slope_rad, config)`` returning the gait (or its state) instead.
        **kwargs
            Passed to :class:`SimulatorSession` (limits, ``trajectory``).

        """
        state = gait_initial_state(controller, slope_deg, config, gait_fn=gait_fn)
        return cls(state, config, **kwargs)

    # -- state -------------------------------------------------------------------------------
    @property
    def current(self) -> PreImpact | None:
        """The pre-impact state awaiting a decision (None once the run is finished)."""
        return self._current

    @property
    def finished(self) -> bool:
        """Whether the run is over (no state awaits a decision)."""
        return self._current is None

    @property
    def sim_time_ns(self) -> int:
        """Sim time of the run so far [ns] (the stamp of the next state)."""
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

    #: Width of the slope bins the predictor keys its counts by [rad] (0.25 deg, the pdf grid of
    #: the paper's terrain: one bin per slope value there).
    PREDICTOR_SLOPE_BIN_RAD = math.radians(0.25)

    def _slope_bin(self, slope_rad: float) -> int:
        return int(round(float(slope_rad) / self.PREDICTOR_SLOPE_BIN_RAD))

    def predict_controller(self, slope_rad: float | None = None) -> tuple[int, float]:
        """Guess the coming decision from the decisions so far: (controller, estimated probability).

        A predictor like a branch predictor: counts of what followed before, with a Laplace prior.
        With ``slope_rad`` (the slope of the step to be decided [rad], known ahead from the
        terrain) the counts are those of (previous controller, slope bin) -> controller, falling
        back to (previous controller) -> controller for a pair not seen yet; without it, only
        the latter. It knows nothing of the policy: a policy whose choice follows the ground
        ahead, alternates or keeps its controller is learnt as the walk goes. Used only to decide
        what to :meth:`prefetch`; where it is unsure a node can ask :meth:`policy_guess`.

        Parameters
        ----------
        slope_rad : float, optional
            Slope of the coming step [rad]; binned by :attr:`PREDICTOR_SLOPE_BIN_RAD`.

        Returns
        -------
        (int, float)
            The likelier controller (1 on a tie) and its estimated probability.
        """
        row = None
        if slope_rad is not None and math.isfinite(float(slope_rad)):
            row = self._slope_transitions.get((self._last_controller, self._slope_bin(slope_rad)))
        if not row:
            row = self._transitions.get(self._last_controller, {})
        n1, n2 = row.get(1, 0) + 1, row.get(2, 0) + 1
        return (1, n1 / (n1 + n2)) if n1 >= n2 else (2, n2 / (n1 + n2))

    def policy_guess(self, lookahead_rad, next_lookahead_rad=None) -> int | None:
        """The controller :attr:`speculation_policy` chooses at the current state, or None.

        The policy node decides from the same table, state and lookaheads, so the guess is its
        choice unless that node runs another policy; a guess is checked against the choice like
        any other (:meth:`apply`). ~0.1–0.3 ms (a KD-tree query), so a node asks only when
        :meth:`predict_controller` is unsure.

        Parameters
        ----------
        lookahead_rad : float
            The slope the policy is told for the coming step [rad] (terrain/slopes_ahead's
            ``lookahead``, noise included).
        next_lookahead_rad : float, optional
            The one told for the step after it, for a two-step table.

        Returns
        -------
        int or None
            1 or 2; None without a speculation policy or a current state, or when the policy
            cannot decide from these inputs (a two-step table without the next lookahead, a value
            out of range).
        """
        if self.speculation_policy is None or self._current is None:
            return None
        try:
            return int(self.speculation_policy.decide(self._current.state, lookahead_rad,
                                                      next_lookahead_rad).controller)
        except ValueError:
            return None

    def warm_up(self) -> float:
        """Take one step from the initial state and discard it: load the step map's kernels.

        The first call of the step map in a process loads (or compiles) its numba kernels,
        ~0.4 s with a warm cache. A node calls this while discovery runs, so that the first
        step of the walk costs what every other step costs; nothing of the session changes.

        Returns
        -------
        float
            Wall time the warm-up took [s].
        """
        import time

        t0 = time.perf_counter()
        self._step_fn(self.initial_state, 0.0, 1, self.config, **self._step_kw)
        return time.perf_counter() - t0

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
        """Take the step from the current state with ``controller`` on the ground of ``slope_rad``.

        The step map of the paper (eq. 5: impact, relabelling, single support until the next impact;
        :func:`metastable.step.step`), or the result :meth:`prefetch` computed for the same inputs.

        Parameters
        ----------
        controller : int
            1 or 2.
        slope_rad : float
            Slope of the step's ground [rad], within S's range.

        Returns
        -------
        StepOutcome
            The state it started from, the fall (and reason) if any, duration [s], step length [m], the
            next state (None once the run is over), the statistics of a walk that ended.

        Raises
        ------
        RuntimeError
            The run is finished.
        ValueError
            A controller or slope out of their domain.

        """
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
        for table, key in ((self._transitions, self._last_controller),
                           (self._slope_transitions, (self._last_controller, self._slope_bin(s)))):
            row = table.setdefault(key, {})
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
    """Return the pre-impact state walks start from: the period-one gait of ``controller`` on ``slope_deg``.

    By default this is ``metastable.gait.default_start_state`` (the state meshing starts from too:
    if the gait on ``slope_deg`` is invalid, e.g. violates friction, the nearest valid gait towards
    the controller's home slope), memoised per process and kept on disk beside numba's kernels
    (keyed by the package's source hash and the model, so a later process reads it back bit for bit
    instead of searching the gait again). ``gait_fn(c, slope_rad, config)`` returning an object with
    ``.state`` (or the state) replaces it.

    Parameters
    ----------
    controller : int
        1 or 2.
    slope_deg : float
        Slope of the gait [deg].
    config : metastable.config.ModelConfig, optional
        The model (default ``DEFAULT_CONFIG``).
    gait_fn : callable, optional
        Replaces the gait search (tests).

    Returns
    -------
    ndarray, shape (10,)
        q1..q5 [rad], dq1..dq5 [rad/s] (a copy).

    """
    c = validate_controller(controller)
    s = validate_slope_rad(slope_deg_to_rad(slope_deg), "gait slope")
    if config is None:
        from metastable.config import DEFAULT_CONFIG
        config = DEFAULT_CONFIG
    if gait_fn is None:
        return _default_gait_state(c, s, config).copy()
    gait = gait_fn(c, s, config)
    state = getattr(gait, "state", gait)
    return validate_state(state, f"gait fixed point of controller {c} on {slope_deg:g} deg").copy()


@functools.lru_cache(maxsize=16)
def _default_gait_state(c: int, slope_rad: float, config) -> np.ndarray:
    path = _start_state_file(c, slope_rad, config)
    state = _read_start_state(path)
    if state is None:
        from metastable.dynamics.gait import default_start_state
        state = validate_state(default_start_state(c, config, math.degrees(slope_rad)),
                               f"start state of controller {c} on {math.degrees(slope_rad):g} deg").copy()
        _write_start_state(path, state)
    state.setflags(write=False)
    return state


def _start_state_file(c: int, slope_rad: float, config):
    """Where the start state of (controller, slope, model) is kept between processes, or None.

    Beside numba's kernels, in the cache folder ``metastable`` keys on the hash of its own
    sources: a change of the gait code or of the step map cannot serve a stale state. Finding the
    gait costs ~0.7 s of the simulator node's start-up; reading it back, a millisecond.
    """
    import os
    import sys
    from pathlib import Path

    numba = sys.modules.get("numba")  # metastable/__init__ set its cache folder (or the env var)
    root = (getattr(numba.config, "CACHE_DIR", "") if numba is not None
            else os.environ.get("NUMBA_CACHE_DIR", ""))
    if not root:
        return None
    return Path(root) / "start-states" / f"{config.model_hash()}-c{c}-{float(slope_rad).hex()}.json"


def _read_start_state(path):
    import json

    if path is None:
        return None
    try:
        values = json.loads(path.read_text())
        return validate_state(values, f"cached start state {path}").copy()
    except (OSError, ValueError, TypeError):
        return None  # absent, unreadable or damaged: computed again


def _write_start_state(path, state: np.ndarray) -> None:
    import json
    import os

    if path is None:
        return
    try:  # atomically: a concurrent reader sees the whole file or none (repr keeps every bit)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps([float(v) for v in state]))
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache folder only costs the next process the search again
