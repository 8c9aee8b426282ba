"""Model identification study (SPEC.md sections 1, 6, 7).

The paper does not pin its model down. Each open choice is a :class:`~metastable.config.ModelConfig`
option; this study scans named variants and, for each, the period-one gaits of both controllers
on a grid of constant slopes. The evidence it is judged against, from the paper:

- both controllers walk stably on flat ground with mu = 0.6 (Section III);
- zeta_1 is better on downhill means and zeta_2 on uphill ones, with the MFPT crossover at a mean
  of 0.218 deg (Fig. 4) and safe mean ranges (-2.107, -0.002) and (0.657, 1.939) (Table IV).

Run: ``metastable identify --out docs/identification.json`` (about 10 minutes on 2 cores).
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from metastable import paper
from metastable.config import DEFAULT_CONFIG, REFLECTED_ROTOR_INERTIA
from metastable.dynamics.gait import slope_scan

VARIANTS = {
    "default": {},
    "rotor_0.10": {"rotor_inertia": 0.10},
    "rotor_0.25": {"rotor_inertia": 0.25},
    "rotor_0.40": {"rotor_inertia": 0.40},
    "rotor_0.58": {"rotor_inertia": 0.58},
    "rotor_full": {"rotor_inertia": REFLECTED_ROTOR_INERTIA},
    "hzd_set": {"parameter_set": "hzd"},
    "hzd_set_rotor_full": {"parameter_set": "hzd", "rotor_inertia": REFLECTED_ROTOR_INERTIA},
    "literal_phase_rule": {"phase_rule": "literal"},
    "explicit_sliding_law": {"sliding_law": "explicit"},
    "control_dt_0.5ms": {"control_dt": 5e-4},
    "no_saturation": {"saturation": "none"},
    "impact_ground_next": {"impact_ground": "next"},
    "friction_unenforced": {"friction_check": "off"},
    "rotor_0.25_friction_unenforced": {"rotor_inertia": 0.25, "friction_check": "off"},
}
SCAN_SLOPES_DEG = tuple(float(v) for v in np.arange(-6.0, 6.01, 0.5))


def table3_variant(name: str, changes: dict, runs: int = 200, seed: int = 2013, max_steps: int = 20_000) -> dict:
    """Full-model Monte Carlo of Table III's five cases under one model variant."""
    from metastable.analysis.montecarlo import walk_monte_carlo

    cfg = DEFAULT_CONFIG.replace(**changes)
    rows = []
    for ctrl, mean, sigma, (p_mean, p_std), _, _ in paper.TABLE_III:
        t0 = time.time()
        st = walk_monte_carlo(ctrl, mean, sigma, runs, seed, max_steps, cfg)
        rows.append({"controller": ctrl, "mean_deg": mean, "sigma_deg": sigma, "mean_steps": round(st.mean_steps, 2),
                     "std_steps": round(st.std_steps, 2), "censored": int(st.censored.sum()), "runs": runs,
                     "paper_mean": p_mean, "paper_std": p_std, "ratio_to_paper": round(st.mean_steps / p_mean, 3),
                     "failure_reasons": st.reasons, "wall_s": round(time.time() - t0, 1)})
    return {"variant": name, "changes": changes, "rows": rows}


def study_variant(name: str, changes: dict, slopes_deg=SCAN_SLOPES_DEG) -> dict:
    """Both controllers' gaits over constant slopes [deg] under one model variant (``changes``)."""
    cfg = DEFAULT_CONFIG.replace(**changes)
    out = {"variant": name, "changes": changes, "controllers": {}}
    for c in (1, 2):
        gaits = slope_scan(c, np.deg2rad(slopes_deg), cfg, perturbation_trials=4, perturbation_steps=60)
        rows = []
        for s, g in zip(slopes_deg, gaits):
            if g is None:
                rows.append({"slope_deg": s, "found": False})
            else:
                rows.append({"slope_deg": s, "found": True, "valid": g.valid, "stable": g.stable,
                             "failure_reason": g.failure_reason,
                             "max_friction_ratio": round(g.max_friction_ratio, 4),
                             "spectral_radius": round(g.spectral_radius, 4),
                             "step_length_m": round(g.step_length_m, 4), "step_time_s": round(g.step_time_s, 4)})
        stable = [r["slope_deg"] for r in rows if r.get("stable")]
        out["controllers"][str(c)] = {
            "rows": rows,
            "stable_slopes_deg": stable,
            "flat_ground_stable": 0.0 in stable,
        }
    return out


def run_study(variants=None, out_path=None, log=sys.stderr) -> list:
    """The option-switch study: :func:`study_variant` for every named variant, written to
    ``out_path`` (JSON) after each one.
    """
    names = list(VARIANTS) if variants is None else list(variants)
    results = []
    for name in names:
        t0 = time.time()
        res = study_variant(name, VARIANTS[name])
        res["wall_s"] = round(time.time() - t0, 1)
        results.append(res)
        c1 = res["controllers"]["1"]
        c2 = res["controllers"]["2"]
        print(f"{name:24s} zeta1 stable {c1['stable_slopes_deg']}  zeta2 stable {c2['stable_slopes_deg']}"
              f"  ({res['wall_s']} s)", file=log, flush=True)
        if out_path:
            with open(out_path, "w") as fh:
                json.dump(results, fh, indent=1)
    return results


def format_ranges(values, step=0.5) -> str:
    """Compact '-5 … -2, 1 … 5' form of a sorted list of grid slopes."""
    runs = []
    for v in sorted(values):
        if runs and abs(v - runs[-1][1] - step) < 1e-9:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ", ".join(f"{a:g}" if a == b else f"{a:g} … {b:g}" for a, b in runs)


def summary_markdown(results: list) -> str:
    """The gait study as a markdown table: stable slopes and flat-ground friction ratio per variant."""
    lines = ["| variant | ζ1 stable slopes (deg) | ζ1 friction ratio at 0° | ζ2 stable slopes (deg) | ζ2 friction ratio at 0° |",
             "|---|---|---|---|---|"]
    for res in results:
        cells = [res["variant"]]
        for c in ("1", "2"):
            info = res["controllers"][c]
            st = info["stable_slopes_deg"]
            cells.append(format_ranges(st) if st else "none")
            flat = next(r for r in info["rows"] if r["slope_deg"] == 0.0)
            if not flat["found"]:
                cells.append("no gait")
            else:
                cells.append(f"{flat['max_friction_ratio']:.3f}" + ("" if flat["valid"] else f" ({flat['failure_reason']})"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table3_markdown(results: list) -> str:
    """Table III's Monte Carlo cases per variant as a markdown table, the paper's means beside."""
    lines = ["| variant | " + " | ".join(f"ζ{c} N({m:g},{s:g}²) (paper {pm:g})" if c != "random" else
                                        f"random N({m:g},{s:g}²) (paper {pm:g})" for c, m, s, (pm, _), _, _ in paper.TABLE_III) + " |",
             "|---|" + "---|" * len(paper.TABLE_III)]
    for res in results:
        lines.append(f"| {res['variant']} | " + " | ".join(f"{r['mean_steps']:g} ± {r['std_steps']:g}" for r in res["rows"]) + " |")
    return "\n".join(lines)


# ============================================================================= identification as estimation
#
# Issue F: the paper's unpublished model [11] is estimated from the paper's own facts. A candidate
# is a set of ModelConfig changes (named readings of the published numbers, or free values); its
# residuals against the facts below are combined into one weighted objective.

"""|P_i| of Section IV: walks of 100 steps per (controller, slope of S) that did not fall."""

OBJECTIVE_WEIGHTS = {
    # fact: (weight, tolerance) -- a residual within its tolerance counts as met
    "flat_gaits": (4.0, 0.0),        # 1 per controller whose flat-ground gait is missing, invalid or unstable
    "initial_set": (1.0, 0.1),       # |log(|P_i| / 65)|
    "table3": (1.0, 0.2),            # |log(simulated mean / paper mean)| per Table III row
}
"""Weights and tolerances of the identification objective (docs/model_identification.md).

objective = 4 * (number of controllers without a valid, stable flat gait)
            + 1 * max(0, |log(|P_i| / 65)| - 0.1)^2 * 10
            + 1 * mean over the five Table III rows of max(0, |log(sim / paper)| - 0.2)^2

The flat-gait fact is the paper's plainest statement (Section III) and dominates; |P_i| and the
Table III means are graded by their log ratio beyond a tolerance of about 10 % and 20 % (the
Monte Carlo error of 100-200 runs is 7-10 %).
"""


def _parse_reading_set(s: str) -> dict:
    return json.loads(s)


def published_readings() -> dict:
    """Named readings of the published RABBIT numbers (SPEC.md section 1), as parameter overrides.

    - ``com_<link>_from_distal``: the COM offset measured from the link's other end
      (c -> L - c);
    - ``inertia_about_joint``: the published inertias taken about the proximal joint, so the
      inertia about the COM is I - m c^2 (with the reading's c).
    """
    from metastable.config import PARAMETER_SETS

    p = PARAMETER_SETS["rabbit"]
    return {
        "com_torso_from_distal": {"c_torso": round(p["L_torso"] - p["c_torso"], 6)},
        "com_femur_from_distal": {"c_femur": round(p["L_femur"] - p["c_femur"], 6)},
        "com_tibia_from_distal": {"c_tibia": round(p["L_tibia"] - p["c_tibia"], 6)},
    }


def inertia_about_joint(params: dict) -> dict:
    """Overrides I_k -> I_k - m_k c_k^2 (published inertia read about the proximal joint)."""
    from metastable.config import PARAMETER_SETS

    p = dict(PARAMETER_SETS["rabbit"])
    p.update(params)
    out = dict(params)
    for link in ("torso", "femur", "tibia"):
        out["I_" + link] = round(p["I_" + link] - p["m_" + link] * p["c_" + link] ** 2, 6)
    return out


def candidate_config(changes: dict):
    """ModelConfig of a candidate: the literal published RABBIT set (``parameter_set="rabbit"``)
    with the default's other options, then ``changes`` (ModelConfig fields)."""
    base = {"parameter_set": "rabbit"}
    base.update(changes)
    return DEFAULT_CONFIG.replace(**base)


def evaluate_candidate(changes: dict, *, runs: int = 100, seed: int = 2013, max_steps: int = 3000,
                       facts=("flat_gaits", "initial_set", "table3")) -> dict:
    """The paper's facts under one candidate model, each with its residual.

    Returns a JSON-able dict: ``flat_gaits`` (per controller: found, valid, stable, friction ratio),
    ``initial_set_size``, ``table3`` rows (simulated mean and std, censored count, ratio to the
    paper), and ``residuals`` / ``objective`` (see :data:`OBJECTIVE_WEIGHTS`). A candidate whose
    parameters are invalid gets ``objective = inf`` and the error.
    """
    from metastable.dynamics.gait import GaitNotFound, find_gait_continued, initial_mesh_states
    from metastable.analysis.montecarlo import walk_monte_carlo

    t0 = time.time()
    out = {"changes": changes}
    try:
        cfg = candidate_config(changes)
    except ValueError as exc:
        out.update(error=str(exc), objective=math.inf)
        return out
    res = {}
    if "flat_gaits" in facts:
        gaits = {}
        missing = 0
        for c in (1, 2):
            try:
                g = find_gait_continued(c, 0.0, cfg, perturbation_trials=4, perturbation_steps=60)
                gaits[str(c)] = {"found": True, "valid": bool(g.valid), "stable": bool(g.stable),
                                 "failure_reason": g.failure_reason,
                                 "max_friction_ratio": round(float(g.max_friction_ratio), 4),
                                 "step_length_m": round(float(g.step_length_m), 4)}
                missing += 0 if (g.valid and g.stable) else 1
            except GaitNotFound:
                gaits[str(c)] = {"found": False}
                missing += 1
        out["flat_gaits"] = gaits
        res["flat_gaits"] = float(missing)
    if "initial_set" in facts:
        try:
            P0, _ = initial_mesh_states(cfg)
            n0 = int(len(P0))
        except GaitNotFound:
            n0 = 0
        out["initial_set_size"] = n0
        res["initial_set"] = abs(math.log(max(n0, 1) / paper.INITIAL_SET_SIZE))
    if "table3" in facts:
        rows = []
        for ctrl, mean, sigma, (p_mean, p_std), _, _ in paper.TABLE_III:
            try:
                st = walk_monte_carlo(ctrl, mean, sigma, runs, seed, max_steps, cfg)
                m = st.mean_steps
                rows.append({"controller": ctrl, "mean_deg": mean, "sigma_deg": sigma, "mean_steps": round(m, 2),
                             "std_steps": round(st.std_steps, 2), "censored": int(st.censored.sum()), "runs": runs,
                             "paper_mean": p_mean, "log_ratio": round(math.log(m / p_mean), 4),
                             "failure_reasons": st.reasons})
            except GaitNotFound:
                rows.append({"controller": ctrl, "mean_deg": mean, "sigma_deg": sigma, "mean_steps": None,
                             "paper_mean": p_mean, "log_ratio": None})
        out["table3"] = rows
        res["table3"] = [abs(r["log_ratio"]) if r["log_ratio"] is not None else 5.0 for r in rows]
    out["residuals"] = res
    out["objective"] = objective(res)
    out["wall_s"] = round(time.time() - t0, 1)
    return out


def objective(residuals: dict) -> float:
    """Weighted objective of :data:`OBJECTIVE_WEIGHTS` from a candidate's residuals."""
    total = 0.0
    if "flat_gaits" in residuals:
        w, _ = OBJECTIVE_WEIGHTS["flat_gaits"]
        total += w * residuals["flat_gaits"]
    if "initial_set" in residuals:
        w, tol = OBJECTIVE_WEIGHTS["initial_set"]
        total += w * 10.0 * max(0.0, residuals["initial_set"] - tol) ** 2
    if "table3" in residuals:
        w, tol = OBJECTIVE_WEIGHTS["table3"]
        r = residuals["table3"]
        total += w * float(np.mean([max(0.0, v - tol) ** 2 for v in r]))
    return round(total, 6)


def candidate_key(changes: dict) -> str:
    """Canonical key of a candidate (for the resumable results file)."""
    return json.dumps(changes, sort_keys=True)


def default_fit_candidates() -> list:
    """The search of issue F, on a stated budget (about 30 evaluations).

    1. Discrete readings of the published numbers: each COM offset from either end (2^3), the
       inertias about the COM or about the proximal joint (x2).
    2. The two most sensitive free values on a grid: the tibia's COM offset (knee -> COM,
       0.12 ... 0.24 m) and the reflected rotor inertia (0, 0.1, 0.25, 0.5 kg m^2; full = 0.83).
    """
    import itertools

    reads = published_readings()
    cands = []
    for flips in itertools.product((False, True), repeat=3):
        params = {}
        for flip, name in zip(flips, ("com_torso_from_distal", "com_femur_from_distal", "com_tibia_from_distal")):
            if flip:
                params.update(reads[name])
        for about_joint in (False, True):
            pp = inertia_about_joint(params) if about_joint else dict(params)
            cands.append({"params": pp} if pp else {})
    for ct in (0.12, 0.14, 0.16, 0.18, 0.20, 0.24):
        for rot in (0.0, 0.1, 0.25, 0.5):
            c = {"params": {"c_tibia": ct}} if ct != 0.24 else {}
            if rot:
                c["rotor_inertia"] = rot
            cands.append(c)
    seen = set()
    uniq = []
    for c in cands:
        k = candidate_key(c)
        if k not in seen:
            seen.add(k)
            uniq.append(c)
    return uniq


def load_fit_results(path) -> list:
    """Results saved so far by :func:`fit` (one JSON object per line; a torn last line is ignored)."""
    from metastable.io.safeio import read_jsonl

    return read_jsonl(path)


def fit(candidates, results_path, *, runs: int = 100, seed: int = 2013, max_steps: int = 3000,
        screen: bool = True, progress: bool = True, evaluate=None) -> list:
    """Evaluate every candidate (resuming from ``results_path``), best first.

    Each evaluation is appended to ``results_path`` as one JSON line and flushed to disk at once,
    so an interrupted fit resumes where it stopped. With ``screen``, a candidate whose flat-ground
    gaits both fail is not walked further (its objective is then at least 8). ``evaluate`` replaces
    :func:`evaluate_candidate` (tests).
    """
    from metastable.io.safeio import append_jsonl

    evaluate = evaluate or evaluate_candidate
    done = {candidate_key(r["changes"]): r for r in load_fit_results(results_path)}
    todo = [c for c in candidates if candidate_key(c) not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(candidates), initial=len(candidates) - len(todo), desc="identify --fit",
                   unit="candidate", file=sys.stderr, dynamic_ncols=True)
    for c in todo:
        if screen:
            r = evaluate(c, runs=runs, seed=seed, max_steps=max_steps, facts=("flat_gaits",))
            if r.get("residuals", {}).get("flat_gaits", 2.0) < 2.0:
                r = evaluate(c, runs=runs, seed=seed, max_steps=max_steps)
            elif "error" not in r:
                r["screened_out"] = "neither flat-ground gait is valid and stable"
        else:
            r = evaluate(c, runs=runs, seed=seed, max_steps=max_steps)
        done[candidate_key(c)] = r
        append_jsonl(results_path, r)
        if bar is not None:
            bar.update(1)
            best = min(done.values(), key=lambda v: v["objective"])
            bar.set_postfix(best=f"{best['objective']:.3g}")
    if bar is not None:
        bar.close()
    wanted = {candidate_key(c) for c in candidates}
    return sorted((r for k, r in done.items() if k in wanted), key=lambda v: v["objective"])


def switch_hazard(config=None, *, mean_deg: float = -1.0, sigma_deg: float = 2.0, runs: int = 200,
                  seed: int = 2013, max_steps: int = 2000) -> dict:
    """Why random switching is worse than either controller: per-step failure probability of a
    random-switching walk (Table III's last row), split by whether the step's controller differs
    from the previous step's (the first step after a switch) or not.

    Returns {"switch": {...}, "same": {...}, "1->1": ..., "1->2": ..., "2->1": ..., "2->2": ...}
    (previous -> current controller), each with steps, falls, hazard and the failure reasons.
    """
    from metastable.dynamics.gait import default_start_state
    from metastable.dynamics.step import FAILURE_REASONS, step_batch
    from metastable.terrain import snap_slope_deg

    cfg = config or DEFAULT_CONFIG
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(runs)]
    X = np.tile(default_start_state(1, cfg, float(snap_slope_deg(mean_deg))), (runs, 1))
    prev = np.ones(runs, np.int64)
    alive = np.ones(runs, bool)
    stats = {k: {"steps": 0, "falls": 0, "reasons": {}} for k in ("switch", "same", "1->1", "1->2", "2->1", "2->2")}
    for _ in range(max_steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        sl = np.array([rngs[i].normal(mean_deg, sigma_deg) for i in idx])
        c = np.array([int(rngs[i].integers(1, 3)) for i in idx])
        nxt, codes, _, _ = step_batch(X[idx], np.deg2rad(snap_slope_deg(sl)), c, cfg)
        sw = c != prev[idx]
        pairs = [(f"{a}->{b}", (prev[idx] == a) & (c == b)) for a in (1, 2) for b in (1, 2)]
        for key, mask in [("switch", sw), ("same", ~sw)] + pairs:
            st = stats[key]
            st["steps"] += int(mask.sum())
            fell = mask & (codes != 0)
            st["falls"] += int(fell.sum())
            for code in codes[fell]:
                name = FAILURE_REASONS[int(code)]
                st["reasons"][name] = st["reasons"].get(name, 0) + 1
        ok = codes == 0
        X[idx[ok]] = nxt[ok]
        prev[idx] = c
        alive[idx[~ok]] = False
    for st in stats.values():
        st["hazard"] = st["falls"] / st["steps"] if st["steps"] else float("nan")
    return stats


def plot_objective_grid(results: list, path, *, x="c_tibia", y="rotor_inertia") -> None:
    """Figure of the fit's objective over its two most sensitive parameters (tibia COM offset from
    the knee [m], reflected rotor inertia [kg m^2]) from :func:`fit` results; other candidates are
    left out. Screened-out or invalid candidates are drawn at the top of the colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from metastable.config import PARAMETER_SETS

    base = PARAMETER_SETS["rabbit"]
    pts = []
    for r in results:
        ch = r["changes"]
        params = ch.get("params", {})
        if set(params) - {x} or set(ch) - {"params", y}:
            continue
        xv = params.get(x, base[x])
        yv = ch.get(y, 0.0)
        pts.append((xv, yv, r["objective"]))
    if not pts:
        raise ValueError("no grid candidates in the results")
    xs = sorted({p[0] for p in pts})
    ys = sorted({p[1] for p in pts})
    Z = np.full((len(ys), len(xs)), np.nan)
    for xv, yv, o in pts:
        Z[ys.index(yv), xs.index(xv)] = o
    top = 8.0
    Zc = np.where(np.isfinite(Z), np.minimum(Z, top), top)
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    im = ax.imshow(Zc, origin="lower", aspect="auto", cmap="viridis_r", vmin=0, vmax=top)
    for i in range(len(ys)):
        for j in range(len(xs)):
            if np.isfinite(Z[i, j]):
                ax.text(j, i, f"{Z[i, j]:.2f}" if Z[i, j] < 100 else f"{Z[i, j]:.0f}", ha="center", va="center",
                        color="white" if Zc[i, j] > top / 2 else "black", fontsize=8)
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
    ax.set_xlabel("tibia COM offset from the knee c_tibia [m] (published 0.24; from the foot 0.16)")
    ax.set_ylabel("rotor inertia [kg m²]")
    ax.set_title("identification objective (lower is better; each missing or invalid flat-ground gait adds 4)", fontsize=9)
    fig.colorbar(im, ax=ax, label="objective (clipped at 8)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fit_markdown(results: list, top: int = 10) -> str:
    """Table of the best candidates with every fact's residual."""
    lines = ["| # | candidate (changes from the published set) | objective | ζ1 / ζ2 flat gait (friction ratio) | |P_i| (65) | "
             + " | ".join(f"{'ζ' + c if c != 'random' else 'random'} N({m:g},{s:g}²) ({pm:g})" for c, m, s, (pm, _), _, _ in paper.TABLE_III)
             + " |", "|---|---|---|---|---|" + "---|" * len(paper.TABLE_III)]
    for k, r in enumerate(results[:top], 1):
        fg = r.get("flat_gaits", {})
        cells = []
        for c in ("1", "2"):
            g = fg.get(c, {})
            if not g.get("found"):
                cells.append("none")
            else:
                ok = "stable" if g.get("valid") and g.get("stable") else (g.get("failure_reason") or "unstable")
                cells.append(f"{ok} ({g.get('max_friction_ratio', float('nan')):.2f})")
        t3 = r.get("table3", [])
        t3c = [f"{t['mean_steps']:g}" if t.get("mean_steps") is not None else "–" for t in t3] or ["–"] * len(paper.TABLE_III)
        lines.append(f"| {k} | `{json.dumps(r['changes'], sort_keys=True)}` | {r['objective']:.3g} | {' / '.join(cells)} | "
                     f"{r.get('initial_set_size', '–')} | " + " | ".join(t3c) + " |")
    return "\n".join(lines)
