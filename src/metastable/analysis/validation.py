"""Do the chain's predictions hold on the full model? (issue D, ``metastable validate``)

A policy's MFPT is a prediction of the Markov chain built from the mesh. This module confronts it
with the model it came from:

- **the chain's prediction**: the mean passage time psi (eq. 22, the failing step counted, as in
  Table III) from the mesh state nearest the start state, and the chain's survival curve
  Pr(T > n) from that state;
- **the full model's answer**: K closed-loop walks of the full step map from the start state. At
  every step a walker draws its slope from the chain's own discretised law over S, the policy sees
  the slope (plus optional lookahead noise, clipped to S's range) and picks its controller by the
  nearest-mesh-state lookup of :class:`metastable.policy_table.PolicyTable` -- exactly what the
  policy node does -- and all walkers step together through ``step_batch`` (all cores). Walker w
  draws slopes, noise and random choices from its own streams (children of
  ``SeedSequence(seed).spawn(K)[w]``), so its walk depends on the seed and w only;
- **a verdict** (:func:`verdict`).

Estimators. With no run censored the mean steps to failure has a normal 95 % interval. Runs
censored at the cap make the sample mean a *lower bound* (``lower_bound: true``); the rate
estimate ``walker_steps / falls`` (exact for a constant per-step failure probability) is given
with its exact (Garwood) Poisson interval.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np

from metastable import terrain

VERDICTS = ("consistent", "optimistic", "pessimistic")
TOLERANCE = 0.2
"""Relative agreement accepted as consistent whatever the Monte Carlo interval (+-20 %)."""


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------

def poisson_interval(k: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Garwood) interval for the mean of a Poisson count ``k``."""
    from scipy.stats import chi2

    a = 1.0 - confidence
    lo = 0.0 if k == 0 else 0.5 * float(chi2.ppf(a / 2, 2 * k))
    hi = 0.5 * float(chi2.ppf(1 - a / 2, 2 * k + 2))
    return lo, hi


def poisson_p_value(k: int, lam: float) -> float:
    """Two-sided p-value of observing ``k`` events from Poisson(``lam``): 2 min(P(X<=k), P(X>=k))."""
    from scipy.stats import poisson

    if lam <= 0:
        return 1.0 if k == 0 else 0.0
    lower = float(poisson.cdf(k, lam))
    upper = float(poisson.sf(k - 1, lam))
    return min(1.0, 2.0 * min(lower, upper))


def censored_mean(steps, censored, confidence: float = 0.95) -> dict:
    """Mean steps to failure of walks, some censored at a cap.

    Returns ``mean_steps`` (a lower bound when any run is censored), its normal ``ci_low``/
    ``ci_high``, ``lower_bound``, ``runs``, ``censored``, ``falls``, ``walker_steps`` and the rate
    estimate ``rate_mfpt = walker_steps / falls`` with its exact Poisson interval
    (``rate_ci_low``/``rate_ci_high``; ``inf`` when no walker fell).
    """
    from scipy.stats import norm

    t = np.asarray(steps, dtype=float)
    c = np.asarray(censored, dtype=bool)
    if t.ndim != 1 or t.shape != c.shape or t.size == 0:
        raise ValueError("steps and censored must be 1-D arrays of the same, non-zero length")
    n = t.size
    z = float(norm.ppf(0.5 + confidence / 2))
    mean = float(t.mean())
    se = float(t.std(ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    falls = int(n - c.sum())
    ws = int(t.sum())
    if falls > 0:
        lo_k, hi_k = poisson_interval(falls, confidence)
        rate = ws / falls
        r_lo, r_hi = ws / hi_k, (ws / lo_k if lo_k > 0 else math.inf)
    else:
        _, hi_k = poisson_interval(0, confidence)
        rate, r_lo, r_hi = math.inf, ws / hi_k, math.inf
    return {"mean_steps": mean, "ci_low": mean - z * se, "ci_high": mean + z * se, "lower_bound": bool(c.any()),
            "runs": n, "censored": int(c.sum()), "falls": falls, "walker_steps": ws,
            "falls_per_walker_step": falls / ws if ws else math.nan,
            "rate_mfpt": rate, "rate_ci_low": r_lo, "rate_ci_high": r_hi}


def paired_gain(steps_a, censored_a, steps_b, censored_b, *, seed: int = 0, boot: int = 4000,
                confidence: float = 0.95) -> dict:
    """How much further policy B walks than policy A, from paired walks (walker w of both sets met
    the same slopes and lookahead noise: :func:`closed_loop_walks` with the same seed).

    The gain is the ratio of the rate estimates, (walker-steps per fall of B) / (of A); its
    interval is a paired bootstrap over walkers (``boot`` resamples from ``default_rng(seed)``).
    A set without a fall counts one fall, so the gain is then a bound: a lower bound when B has
    no fall, an upper bound when A has none.
    Returns ``gain``, ``ci`` [low, high], ``p_not_better`` (share of resamples with gain <= 1) and
    both sets' :func:`censored_mean`.
    """
    sa, sb = np.asarray(steps_a, dtype=float), np.asarray(steps_b, dtype=float)
    fa, fb = (~np.asarray(censored_a, dtype=bool)).astype(float), (~np.asarray(censored_b, dtype=bool)).astype(float)
    n = sa.size
    if sa.ndim != 1 or n == 0 or not (sa.shape == sb.shape == fa.shape == fb.shape):
        raise ValueError("paired walks must be four 1-D arrays of the same, non-zero length")
    if isinstance(boot, bool) or int(boot) != boot or boot < 1:
        raise ValueError(f"boot must be a positive integer, got {boot!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    gain = (sb.sum() / max(fb.sum(), 1)) / (sa.sum() / max(fa.sum(), 1))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(int(boot), n))
    g = (sb[idx].sum(1) / np.maximum(fb[idx].sum(1), 1)) / (sa[idx].sum(1) / np.maximum(fa[idx].sum(1), 1))
    q = (1 - confidence) / 2
    return {"gain": float(gain), "ci": [float(np.quantile(g, q)), float(np.quantile(g, 1 - q))],
            "p_not_better": float(np.mean(g <= 1.0)), "boot": int(boot),
            "a": censored_mean(sa, fa == 0, confidence), "b": censored_mean(sb, fb == 0, confidence)}


def verdict(predicted_mfpt: float, simulated: dict, tolerance: float = TOLERANCE) -> dict:
    """Compare the chain's prediction with the full model's walks.

    - No run censored: ``ratio = predicted / mean``; *consistent* when the prediction lies in the
      95 % interval of the mean or within +-``tolerance``; otherwise *optimistic* (the chain
      promises more steps than the model walks, ratio > 1) or *pessimistic*.
    - Some runs censored (the prediction is often beyond the cap): the falls are compared with a
      Poisson count of mean ``walker_steps / predicted``; *consistent* when the two-sided p-value is
      at least 0.05 or the rate estimate ``walker_steps / falls`` is within +-``tolerance`` of the
      prediction; ``ratio = predicted / rate estimate``.
    """
    sim = simulated
    pred = float(predicted_mfpt)
    if sim["censored"] == 0:
        mean = sim["mean_steps"]
        ratio = pred / mean
        ok = sim["ci_low"] <= pred <= sim["ci_high"] or abs(ratio - 1.0) <= tolerance
        return {"mode": "mean", "ratio": ratio, "verdict": "consistent" if ok else
                ("optimistic" if ratio > 1 else "pessimistic")}
    lam = sim["walker_steps"] / pred if pred > 0 else math.inf
    k = sim["falls"]
    p_value = poisson_p_value(k, lam)
    rate = sim["rate_mfpt"]
    rate = math.inf if rate is None else float(rate)     # no fall: JSON rows store the infinite estimate as null
    ratio = pred / rate if math.isfinite(rate) else (0.0 if math.isfinite(pred) else math.nan)
    ok = p_value >= 0.05 or (math.isfinite(ratio) and abs(ratio - 1.0) <= tolerance)
    if ok:
        v = "consistent"
    else:
        v = "optimistic" if k > lam else "pessimistic"
    return {"mode": "poisson", "ratio": ratio, "verdict": v, "expected_falls": lam, "p_value": p_value}


# --------------------------------------------------------------------------------------------
# the full model's answer
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class ClosedLoopWalks:
    """Outcome of K closed-loop walks of the full model.

    Attributes: steps (K,) steps to failure incl. the failing one (censored: the cap),
    censored (K,), reasons {failure reason: count}, controller_usage {"1": n, "2": n},
    far_steps (steps taken from a state farther than d_max from the mesh), alive_at (cap + 1,)
    number of walkers still walking after n steps.
    """

    steps: np.ndarray
    censored: np.ndarray
    reasons: dict
    controller_usage: dict
    far_steps: int
    alive_at: np.ndarray

    def survival(self) -> np.ndarray:
        """Share of walkers still walking after each step count (the survival curve)."""
        return self.alive_at / self.steps.size


class _Streams:
    """Per-walker random streams, pre-drawn in blocks (a walker's draws never depend on others)."""

    BLOCK = 256

    def __init__(self, seed: int, walkers: int, probs: np.ndarray):
        self.probs = probs
        self.gens = [[np.random.default_rng(s) for s in ss.spawn(3)]
                     for ss in np.random.SeedSequence(seed).spawn(walkers)]
        # slopes are drawn one block ahead, so that step t's next slope (two-step lookahead) is known
        self.slope_idx = np.zeros((walkers, 2 * self.BLOCK), np.int64)
        self.noise = np.zeros((walkers, self.BLOCK))
        self.unif = np.zeros((walkers, self.BLOCK))
        self._draw_slopes(range(walkers))

    def _draw_slopes(self, walkers):
        cdf = np.cumsum(self.probs)
        cdf[-1] = 1.0
        for w in walkers:
            self.slope_idx[w, self.BLOCK:] = np.minimum(
                np.searchsorted(cdf, self.gens[w][0].random(self.BLOCK), side="right"), len(self.probs) - 1)

    def refill(self, walkers):
        """Draw the next block of slopes (indices into S), lookahead noise and uniforms for ``walkers``.

        Afterwards ``slope_idx[w, b]`` is the slope of the block's step b and ``slope_idx[w, b + 1]``
        that of the step after it (b < BLOCK); the slopes are those of drawing block by block.
        """
        for w in walkers:
            self.slope_idx[w, :self.BLOCK] = self.slope_idx[w, self.BLOCK:]
        self._draw_slopes(walkers)
        for w in walkers:
            _, gn, gu = self.gens[w]
            self.noise[w] = gn.standard_normal(self.BLOCK)
            self.unif[w] = gu.random(self.BLOCK)


def closed_loop_walks(table, mean_deg: float, sigma_deg: float, walkers: int, max_steps: int, seed: int,
                      start_state, config, *, lookahead_noise_deg: float = 0.0, discretisation: str = "pdf",
                      random_choice: bool = False, step_fn=None, progress: bool = False) -> ClosedLoopWalks:
    """K closed-loop walks of the full model under a policy table (see the module docstring).

    ``table``: a :class:`metastable.policy_table.PolicyTable` (its ``choose_batch`` is the node's
    lookup). ``random_choice``: ignore the table's choices and pick each controller with
    probability 1/2 (Table III's "Random" row).
    """
    from metastable.dynamics.step import FAILURE_REASONS, step_batch, validate_state

    step_fn = step_fn or step_batch
    if isinstance(walkers, bool) or int(walkers) != walkers or walkers < 1:
        raise ValueError(f"walkers must be a positive integer, got {walkers!r}")
    if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    if not (math.isfinite(lookahead_noise_deg) and lookahead_noise_deg >= 0):
        raise ValueError(f"lookahead_noise_deg must be finite and >= 0, got {lookahead_noise_deg!r}")
    two_step = getattr(table, "lookahead_steps", 1) == 2
    if two_step and lookahead_noise_deg > 0:
        raise ValueError("a two-step table is validated with an exact lookahead (lookahead_noise_deg = 0)")
    K = int(walkers)
    cap = int(max_steps)
    probs = terrain.slope_probabilities(mean_deg, sigma_deg, discretisation)
    x0 = validate_state(start_state, "start_state")
    streams = _Streams(int(seed), K, probs)
    d_max = getattr(table, "d_max", None)
    d_max = float(d_max) if isinstance(d_max, (int, float)) else math.inf
    states = np.tile(x0, (K, 1))
    steps = np.zeros(K, np.int64)
    alive = np.ones(K, bool)
    censored = np.zeros(K, bool)
    alive_at = np.zeros(cap + 1, np.int64)
    alive_at[0] = K
    reasons: dict = {}
    usage = {"1": 0, "2": 0}
    far = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cap, desc="closed-loop walks", unit="step", file=sys.stderr, dynamic_ncols=True, leave=False)
    for t in range(cap):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        b = t % _Streams.BLOCK
        if b == 0:
            streams.refill(idx)
        true_deg = terrain.SLOPES_DEG[streams.slope_idx[idx, b]]
        seen_deg = true_deg
        if lookahead_noise_deg > 0:
            seen_deg = np.clip(true_deg + lookahead_noise_deg * streams.noise[idx, b],
                               terrain.SLOPE_MIN_DEG, terrain.SLOPE_MAX_DEG)
        if two_step:
            next_deg = terrain.SLOPES_DEG[streams.slope_idx[idx, b + 1]]
            ctrl, dist, _ = table.choose_batch(states[idx], seen_deg, next_deg)
        else:
            ctrl, dist, _ = table.choose_batch(states[idx], seen_deg)
        ctrl = np.asarray(ctrl, dtype=np.int64)
        if random_choice:
            ctrl = np.where(streams.unif[idx, b] < 0.5, 1, 2)
        far += int(np.count_nonzero(np.asarray(dist) > d_max))
        nxt, codes, _, _ = step_fn(states[idx], np.deg2rad(true_deg), ctrl, config)
        steps[idx] += 1
        usage["1"] += int(np.count_nonzero(ctrl == 1))
        usage["2"] += int(np.count_nonzero(ctrl == 2))
        fell = codes != 0
        for code in codes[fell]:
            name = FAILURE_REASONS[int(code)]
            reasons[name] = reasons.get(name, 0) + 1
        states[idx[~fell]] = nxt[~fell]
        alive[idx[fell]] = False
        alive_at[t + 1] = int(alive.sum())
        if bar is not None:
            bar.update(1)
            bar.set_postfix(walking=int(alive.sum()))
    if bar is not None:
        bar.close()
    censored[alive] = True
    return ClosedLoopWalks(steps, censored, reasons, usage, far, alive_at)


# --------------------------------------------------------------------------------------------
# the chain's prediction
# --------------------------------------------------------------------------------------------

def nearest_mesh_state(mesh_states, weights_r, state) -> tuple[int, float]:
    """(index, squared weighted distance of eq. 15) of the mesh state nearest ``state``."""
    X = np.asarray(mesh_states, dtype=float) / np.asarray(weights_r, dtype=float)
    d2 = np.sum((X - np.asarray(state, dtype=float) / weights_r) ** 2, axis=1)
    i = int(np.argmin(d2))
    return i, float(d2[i])


def chain_prediction(tmap, choice, slope_probs, start_index: int, max_steps: int) -> dict:
    """psi of the start's mesh state (eq. 22) and the chain's survival curve up to ``max_steps``."""
    from metastable.analysis.transitions import passage_time_from, survival_curve

    psi = passage_time_from(tmap, choice, slope_probs, start_index)
    surv = survival_curve(tmap, choice, slope_probs, start_index, max_steps)
    return {"predicted_mfpt": psi, "survival": surv,
            "restricted_mean": float(surv[:-1].sum()), "fall_probability_by_cap": float(1.0 - surv[-1])}


# --------------------------------------------------------------------------------------------
# the whole validation
# --------------------------------------------------------------------------------------------

def validate_policy(mesh, tmap, choice, config, *, mean_deg: float, sigma_deg: float, walkers: int, max_steps: int,
                    seed: int = 0, start_state=None, lookahead_noise_deg: float = 0.0, discretisation: str = "pdf",
                    far_factor: float = 4.0, step_fn=None, progress: bool = False, policy_name: str = "",
                    return_walks: bool = False):
    """Chain prediction, full-model walks and verdict for one policy on one terrain.

    ``choice``: (N, 81) controllers, or the float table 0.5 for random switching. ``start_state``
    defaults to the runner's (:func:`metastable.online.gait_initial_state` of controller 1 on flat
    ground). A start state farther than ``far_factor * d_max`` from the mesh is an error.
    Returns a JSON-able dict (see ``metastable validate --json``) plus the two survival curves;
    with ``return_walks`` a pair (that dict, the :class:`ClosedLoopWalks`), e.g. for
    :func:`paired_gain` against another table walked with the same seed.
    """
    from metastable.analysis.lookahead import noisy_choice
    from metastable.io.policy_table import PolicyTable
    from metastable.analysis.markov import validate_choice

    two_step = np.ndim(choice) == 3
    if two_step:
        from metastable.analysis.two_step import validate_two_step_choice

        c, stochastic = validate_two_step_choice(choice, mesh.n_states), False
        if lookahead_noise_deg > 0:
            raise ValueError("a two-step table is validated with an exact lookahead (lookahead_noise_deg = 0)")
    else:
        c, stochastic = validate_choice(choice, mesh.n_states)
    if start_state is None:
        from metastable.online import gait_initial_state

        start_state = gait_initial_state(1, 0.0, config)
    x0 = np.asarray(start_state, dtype=float)
    i0, d0 = nearest_mesh_state(mesh.states, mesh.weights_r, x0)
    if d0 > far_factor * mesh.d_max:
        raise ValueError(f"start state is far from the mesh: squared weighted distance {d0:.3g} to its nearest "
                         f"mesh state, more than {far_factor:g} x d_max = {far_factor * mesh.d_max:.3g}")
    probs = terrain.slope_probabilities(mean_deg, sigma_deg, discretisation)
    # the chain under the same lookahead noise as the walks: the table read through the noise
    if two_step:
        from metastable.analysis.two_step import two_step_prediction

        psi, surv = two_step_prediction(tmap, c, probs, i0, max_steps)
        pred = {"predicted_mfpt": psi, "survival": surv, "restricted_mean": float(surv[:-1].sum()),
                "fall_probability_by_cap": float(1.0 - surv[-1])}
    else:
        chain_choice = c if lookahead_noise_deg == 0 else noisy_choice(c, lookahead_noise_deg)
        pred = chain_prediction(tmap, chain_choice, probs, i0, max_steps)
    table_choice = np.ones((mesh.n_states, len(terrain.SLOPES_DEG)), np.int8) if stochastic else c
    table = PolicyTable(mesh.states, mesh.weights_r, table_choice, {"d_max": mesh.d_max})
    walks = closed_loop_walks(table, mean_deg, sigma_deg, walkers, max_steps, seed, x0, config,
                              lookahead_noise_deg=lookahead_noise_deg, discretisation=discretisation,
                              random_choice=stochastic, step_fn=step_fn, progress=progress)
    sim = censored_mean(walks.steps, walks.censored)
    sim.update(failure_reasons=walks.reasons, controller_usage=walks.controller_usage, far_steps=walks.far_steps)
    v = verdict(pred["predicted_mfpt"], sim)
    result = {
        "policy": policy_name, "transitions": getattr(tmap, "method", "paper"),
        "mean_deg": mean_deg, "sigma_deg": sigma_deg, "lookahead_noise_deg": lookahead_noise_deg,
        "discretisation": discretisation, "walkers": int(walkers), "max_steps": int(max_steps), "seed": int(seed),
        "start_state": [float(v_) for v_ in x0], "start_mesh_index": i0, "start_distance": d0,
        "predicted_mfpt": pred["predicted_mfpt"], "predicted_restricted_mean": pred["restricted_mean"],
        "predicted_fall_probability_by_cap": pred["fall_probability_by_cap"],
        "simulated": sim, "ratio": v["ratio"], "verdict": v["verdict"], "verdict_detail": v,
        "survival_chain": pred["survival"], "survival_model": walks.survival(),
    }
    return (result, walks) if return_walks else result


def plot_survival(result: dict, path) -> None:
    """Both survival curves (chain and full model) of a validation on one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = np.asarray(result["survival_chain"])
    sm = np.asarray(result["survival_model"])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(np.arange(sc.size), sc, label=f"chain (MFPT {result['predicted_mfpt']:.4g})")
    sim = result["simulated"]
    lab = "≥ " if sim["lower_bound"] else ""
    ax.plot(np.arange(sm.size), sm, label=f"full model ({result['walkers']} walkers, mean {lab}{sim['mean_steps']:.4g})")
    ax.set_xlabel("steps n")
    ax.set_ylabel("Pr(still walking after n steps)")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{result['policy']} on N({result['mean_deg']:g}°, {result['sigma_deg']:g}°²): {result['verdict']}"
                 f" (ratio {result['ratio']:.3g})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def jsonable(result: dict) -> dict:
    """``result`` without the survival arrays (for --json), numbers as plain floats."""
    out = {k: v for k, v in result.items() if not k.startswith("survival")}
    return out


# --------------------------------------------------------------------------------------------
# the validation suite of issue D
# --------------------------------------------------------------------------------------------

SUITE = (
    # (policy, mean_deg, sigma_deg)
    ("1", 0.0, 2.0),
    ("1", -1.0, 2.0),
    ("2", 1.0, 2.0),
    ("2", 0.0, 1.5),
    ("random", -1.0, 2.0),
    ("table", 0.0, 2.0),
    ("table", 0.0, 3.0),
    ("table", 1.0, 2.5),
    ("table", 0.0, 1.0),
)
"""Cases of the validation suite: the fixed controllers and random switching on Table III-like
terrain, and the policy table (the default policy) around and at its design point N(0, 1^2)."""


def validation_suite(mesh, tmap, table_choice, config, *, walkers: int = 200, max_steps: int = 2000,
                     design_walkers: int | None = None, seed: int = 0, start_state=None, cases=SUITE,
                     table_name: str = "table", progress: bool = False, log=None, step_fn=None) -> list:
    """Run :func:`validate_policy` on every case of ``cases`` (see :data:`SUITE`).

    ``table_choice`` is the (N, 81) choice of the policy table on ``mesh``; ``design_walkers``
    (default ``walkers``) is used for the table at N(0, 1^2), where at least 300,000 walker-steps
    are asked for.
    """
    n = mesh.n_states
    out = []
    for pol, mean, sigma in cases:
        if pol == "table":
            choice, name = table_choice, table_name
        elif pol == "random":
            choice, name = np.full((n, len(terrain.SLOPES_DEG)), 0.5), "random"
        else:
            choice, name = np.full((n, len(terrain.SLOPES_DEG)), int(pol), np.int8), f"zeta_{pol}"
        k = design_walkers if (pol == "table" and mean == 0.0 and sigma == 1.0 and design_walkers) else walkers
        r = validate_policy(mesh, tmap, choice, config, mean_deg=mean, sigma_deg=sigma, walkers=k,
                            max_steps=max_steps, seed=seed, start_state=start_state, progress=progress,
                            policy_name=name, step_fn=step_fn)
        row = jsonable(r)
        out.append(row)
        if log is not None:
            print(suite_markdown([row]).splitlines()[-1], file=log, flush=True)
    return out


def suite_markdown(rows: list) -> str:
    """A markdown table of suite results (chain, full model, ratio, verdict)."""
    lines = ["| policy | terrain | chain MFPT | full model mean [95 % CI] | censored | falls / walker-steps | ratio | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["simulated"]
        lb = "≥ " if s["lower_bound"] else ""
        lines.append(f"| {r['policy']} | N({r['mean_deg']:g}, {r['sigma_deg']:g}²) | {r['predicted_mfpt']:.4g} | "
                     f"{lb}{s['mean_steps']:.4g} [{s['ci_low']:.4g}, {s['ci_high']:.4g}] | {s['censored']}/{s['runs']} | "
                     f"{s['falls']} / {s['walker_steps']} | {r['ratio']:.3g} | {r['verdict']} |")
    return "\n".join(lines)
