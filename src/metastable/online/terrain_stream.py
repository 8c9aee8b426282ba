"""Terrain stream: the slope of every step by global step index (the core of ``terrain_node``)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from metastable import _validate
from metastable import terrain as _terrain
from metastable.online.common import _SLOPE_TOL_DEG, slope_deg_to_rad

MAX_STEP_INDEX = 10**8
"""Largest global step index the terrain stream serves (guards against absurd requests)."""

_BLOCK = 1024  # slopes drawn per refill of a stream; fixed so the sequence depends on the seed only

LOOKAHEAD_STEPS = (1, 2)
"""How many coming slopes the policy may be told at each state: gamma[n], or gamma[n] and gamma[n+1]."""


def check_lookahead_steps(value, name: str = "lookahead_steps") -> int:
    """Return ``value`` as 1 or 2 (the slopes the policy is told per state); else ValueError naming ``name``.

    One: the coming step's slope gamma[n] (the paper's lookahead). Two: also the slope of the
    step after it, gamma[n+1] (a two-step table, format version 2).
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) not in LOOKAHEAD_STEPS:
        raise ValueError(f"{name} must be 1 (the coming step's slope) or 2 (also the next step's), "
                         f"got {value!r}")
    return int(value)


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
        """Record that step ``index`` was served (its skipped-over gap is spent)."""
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
        """Whether the slopes are replayed from a sequence (else drawn)."""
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
        """Return the slopes of step ``index``: true slope and lookahead, in degrees and radians.

        Parameters
        ----------
        index : int
            Global step index, 0 .. :data:`MAX_STEP_INDEX`.

        Returns
        -------
        TerrainSample

        Raises
        ------
        ValueError
            For an index that is not a non-negative integer in range.
        TerrainExhausted
            A replayed sequence without looping has no slope for ``index``.

        """
        s = self.slope_deg(index)
        la = self.lookahead_deg(index)
        return TerrainSample(int(index), s, slope_deg_to_rad(s), la, slope_deg_to_rad(la))

    def lookaheads_rad(self, index: int, steps: int = 1) -> tuple[float, ...]:
        """What the policy is told at the state of step ``index``: the lookaheads [rad] of steps
        ``index`` .. ``index + steps - 1``.

        Each is :meth:`lookahead_deg` of its own step (true slope + that step's noise draw), so the
        next step's slope told one state early is the value its own state is told later, and the
        ``terrain/slopes_ahead`` values, bit for bit.

        Parameters
        ----------
        index : int
            Global step index of the state.
        steps : int
            1 or 2 (:func:`check_lookahead_steps`).

        Raises
        ------
        ValueError
            A bad index or ``steps``.
        TerrainExhausted
            A replayed sequence without looping has no slope for one of the steps.

        """
        n = check_lookahead_steps(steps, "steps")
        i = self._check_index(index)
        return tuple(slope_deg_to_rad(self.lookahead_deg(i + k)) for k in range(n))
