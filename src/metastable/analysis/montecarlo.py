"""Full-model Monte Carlo walks: steps to failure on random terrain (Table III, "Simulation").

Every step's slope is drawn from N(mean, sigma^2) in degrees and snapped to the nearest member of
the slope set S (clipped to [-10, 10] deg); the controller is fixed or, for ``"random"``, drawn
uniformly from {1, 2} at every step. Walkers are stepped together through
:func:`metastable.step.step_batch` (all cores), while each run draws from its own random stream
(``SeedSequence(seed).spawn(runs)``), so a run's outcome depends only on ``seed`` and its index,
never on batching or thread count.

Counting convention (the same as the chain's mean passage time, eq. 22): a run's *steps to
failure* is the number of steps taken including the one that fails, so a walker that falls on its
first step scores 1. Runs still walking after ``max_steps`` are censored at ``max_steps``.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np

from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.dynamics.step import FAILURE_REASONS, step_batch, validate_state
from metastable.terrain import snap_slope_deg

CONTROLLER_CHOICES = ("1", "2", "random")


@dataclasses.dataclass
class MonteCarloStats:
    """Steps to failure of Monte Carlo walks (Table III's Simulation column).

    ``steps`` (runs,) counts the failing step; a censored run (no fall by ``max_steps``) counts
    ``max_steps``, so the mean is then a lower bound.
    """
    steps: np.ndarray          # (runs,) steps to failure (censored runs: max_steps)
    censored: np.ndarray       # (runs,) bool
    reasons: dict              # failure reason -> count
    controller_usage: dict     # controller -> number of steps it was used

    @property
    def mean_steps(self) -> float:
        """Mean steps to failure [steps]."""
        return float(self.steps.mean())

    @property
    def std_steps(self) -> float:
        """Sample standard deviation of the steps to failure [steps] (0 for one run)."""
        return float(self.steps.std(ddof=1)) if len(self.steps) > 1 else 0.0

    def to_dict(self) -> dict:
        """The statistics as plain JSON types."""
        return {"mean_steps": self.mean_steps, "std_steps": self.std_steps, "runs": int(len(self.steps)),
                "censored": int(self.censored.sum()), "failure_reasons": self.reasons,
                "controller_usage": self.controller_usage}


def parse_controller_choice(controller) -> str:
    """``"1"``, ``"2"`` or ``"random"`` from a user's controller choice; ValueError otherwise."""
    c = str(controller)
    if c not in CONTROLLER_CHOICES:
        raise ValueError(f"unknown controller {controller!r}; expected 1, 2 or random")
    return c


def walk_monte_carlo(controller, mean_deg: float, sigma_deg: float, runs: int, seed: int,
                     max_steps: int = 100_000, config: ModelConfig = DEFAULT_CONFIG,
                     start_state=None, progress: bool = False, step_fn=None) -> MonteCarloStats:
    """Steps to failure of ``runs`` independent walks of the full model.

    Parameters
    ----------
    controller : 1, 2 or "random"
    mean_deg, sigma_deg : slope distribution N(mean, sigma^2) [deg], snapped to S
    runs : number of walks; seed : master seed
    max_steps : censoring limit
    start_state : pre-impact state to start every run from (default: the period-one gait of the
        controller (controller 1 for "random") on the mean slope snapped to S, see
        :func:`metastable.gait.default_start_state`)
    step_fn : callable, optional
        Engine for the steps, with the signature of :func:`metastable.step.step_batch` (default);
        e.g. a :class:`metastable.engine.RayEngine`. Results do not depend on it.
    """
    c = parse_controller_choice(controller)
    if not (math.isfinite(mean_deg) and math.isfinite(sigma_deg)) or sigma_deg < 0:
        raise ValueError("mean_deg must be finite and sigma_deg finite and >= 0")
    if runs < 1 or max_steps < 1:
        raise ValueError("runs and max_steps must be >= 1")
    if start_state is None:
        from metastable.dynamics.gait import default_start_state

        start_state = default_start_state(2 if c == "2" else 1, config, float(snap_slope_deg(mean_deg)))
    x0 = validate_state(start_state, "start_state")
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(runs)]
    states = np.tile(x0, (runs, 1))
    steps = np.zeros(runs, dtype=np.int64)
    alive = np.ones(runs, dtype=bool)
    censored = np.zeros(runs, dtype=bool)
    reasons: dict = {}
    usage = {1: 0, 2: 0}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=runs, desc="walks", unit="run", file=sys.stderr, leave=False)
    while alive.any():
        idx = np.flatnonzero(alive)
        slopes_deg = np.empty(len(idx))
        ctrls = np.empty(len(idx), dtype=np.int64)
        for k, i in enumerate(idx):
            r = rngs[i]
            slopes_deg[k] = r.normal(mean_deg, sigma_deg)
            ctrls[k] = int(c) if c != "random" else int(r.integers(1, 3))
        slopes_deg = snap_slope_deg(slopes_deg)
        nxt, codes, _, _ = (step_fn or step_batch)(states[idx], np.deg2rad(slopes_deg), ctrls, config)
        steps[idx] += 1
        usage[1] += int((ctrls == 1).sum())
        usage[2] += int((ctrls == 2).sum())
        fell = codes != 0
        for code in codes[fell]:
            name = FAILURE_REASONS[int(code)]
            reasons[name] = reasons.get(name, 0) + 1
        ok = ~fell
        states[idx[ok]] = nxt[ok]
        done = idx[fell]
        cap = idx[ok & (steps[idx] >= max_steps)]
        censored[cap] = True
        alive[done] = False
        alive[cap] = False
        if bar is not None:
            bar.update(len(done) + len(cap))
    if bar is not None:
        bar.close()
    return MonteCarloStats(steps=steps, censored=censored, reasons=reasons, controller_usage={str(k): v for k, v in usage.items()})
