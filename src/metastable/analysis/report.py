"""Reproduction of the paper's Table III, Table IV and Figures 4-7 from a mesh.

Input: the deterministic transition map ``T_d`` of a mesh (and optionally the full-model
"Simulation" column from :mod:`metastable.montecarlo`). Output (in one folder): PNG figures, the
numbers behind every curve as CSV, ``report.json`` and ``report.md`` with the paper's values
beside ours.

Safe mean range (SMR, Table IV): the interval of terrain means over which the MFPT exceeds 1e6
steps, around the curve's peak; its ends are interpolated linearly in log10(MFPT) between
neighbouring means of M (0.25 deg apart), as the paper's non-grid ends (-2.107 ...) suggest.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np

from metastable import paper, terrain
from metastable.analysis import markov
from metastable.analysis import policies

SMR_LEVEL = 1e6

FIG4_THRESHOLDS_DEG = (0.0, 0.25, 3.0)


def safe_mean_range(means_deg, mfpt, level: float = SMR_LEVEL):
    """(low, high) ends of the range around the peak where mfpt > level, or None."""
    m = np.asarray(means_deg, dtype=float)
    y = np.log10(np.maximum(np.asarray(mfpt, dtype=float), 1e-300))
    lv = math.log10(level)
    k = int(np.argmax(y))
    if y[k] <= lv:
        return None
    lo = k
    while lo > 0 and y[lo - 1] > lv:
        lo -= 1
    hi = k
    while hi < len(m) - 1 and y[hi + 1] > lv:
        hi += 1

    def cross(i, j):  # y[i] > lv >= y[j]
        if not np.isfinite(y[i]):
            return float(m[i])
        return float(m[i] + (m[j] - m[i]) * (y[i] - lv) / (y[i] - y[j]))

    low = cross(lo, lo - 1) if lo > 0 else float(m[0])
    high = cross(hi, hi + 1) if hi < len(m) - 1 else float(m[-1])
    return low, high


def _policy_for(kind: str, n: int, T_d):
    if kind == "1":
        return policies.fixed_policy(n, 1)
    if kind == "2":
        return policies.fixed_policy(n, 2)
    if kind == "random":
        return np.full((n, len(terrain.SLOPES_DEG)), 0.5)
    raise ValueError(kind)


def table3(T_d, simulation=None, *, walkers: int = 20000, seed: int = 0, method: str = "pdf") -> list:
    """Table III rows: Estimation_1 (Monte Carlo on the chain), Estimation_2 (1/(1 - lambda_2)), the
    exact MFPT, and the full-model Simulation column when ``simulation`` (list of dicts with
    mean_steps/std_steps in the same order) is given."""
    n = np.asarray(T_d).shape[0]
    rows = []
    for k, (ctrl, mean, sigma, p_sim, p_est1, p_est2) in enumerate(paper.TABLE_III):
        choice = _policy_for(ctrl, n, T_d)
        probs = terrain.slope_probabilities(mean, sigma, method)
        exact = markov.mfpt_exact(T_d, choice, probs)
        est2 = markov.mfpt_eigs(T_d, choice, probs)
        # Monte Carlo on the chain costs walkers x MFPT steps: keep it within ~2e7 chain steps
        n_walk = int(max(200, min(walkers, 2e7 / max(exact.mfpt, 1.0))))
        mc = markov.mfpt_monte_carlo(T_d, choice, probs, n_walkers=n_walk, rng=np.random.default_rng(seed + k),
                                     max_steps=int(min(1e6, max(1e3, 50 * exact.mfpt))))
        row = {"controller": ctrl, "mean_deg": mean, "sigma_deg": sigma,
               "estimation1_mean": float(mc.mean), "estimation1_std": float(mc.std),
               "estimation1_walkers": int(mc.n_walkers), "estimation1_censored": int(mc.n_censored),
               "estimation2": float(est2.mfpt), "exact": float(exact.mfpt),
               "paper_simulation": p_sim, "paper_estimation1": p_est1, "paper_estimation2": p_est2}
        if simulation is not None:
            row["simulation_mean"] = float(simulation[k]["mean_steps"])
            row["simulation_std"] = float(simulation[k]["std_steps"])
        rows.append(row)
    return rows


def compute_curves(T_d, *, sigma_deg: float = 1.0, means_deg=None, method: str = "pdf",
                   thresholds_deg=None, progress: bool = False, vi_kwargs=None) -> dict:
    """Every MFPT-over-mean curve of Figures 4-7 and the policies behind Table IV."""
    T = markov.validate_transition_map(T_d)
    n = T.shape[0]
    means = np.asarray(terrain.MEANS_DEG if means_deg is None else means_deg, dtype=float)
    timings = {}
    curves = {}
    t0 = time.perf_counter()
    for c in (1, 2):
        curves[f"zeta_{c}"] = markov.mfpt_over_means(T, policies.fixed_policy(n, c), means, sigma_deg, method).mfpt
    for g in FIG4_THRESHOLDS_DEG:
        curves[f"zeta_s({g:g})"] = markov.mfpt_over_means(T, policies.simple_policy(n, g), means, sigma_deg, method).mfpt
    timings["fixed_and_simple_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    simple = policies.threshold_search(T, "simple", means, sigma_deg, thresholds_deg, method, progress=progress)
    avoid = policies.threshold_search(T, "avoid", means, sigma_deg, thresholds_deg, method, progress=progress)
    timings["threshold_searches_s"] = time.perf_counter() - t0
    curves["zeta_s_mu"] = simple.best_mfpt
    curves["zeta_a_mu"] = avoid.best_mfpt
    # zeta_a(gamma*) with the single gamma* that is best over all means (largest area under log MFPT)
    score = np.log10(np.maximum(avoid.mfpt, 1.0)).sum(axis=1)
    g_best = float(avoid.thresholds_deg[int(np.argmax(score))])
    curves[f"zeta_a({g_best:g})"] = avoid.mfpt[int(np.argmax(score))]
    t0 = time.perf_counter()
    opt = policies.optimal_policies(T, means, sigma_deg, method, progress=progress, vi_kwargs=vi_kwargs)
    timings["value_iteration_and_mfpt_s"] = time.perf_counter() - t0
    curves["zeta_o_mu"] = opt.mfpt
    k0 = int(np.argmin(np.abs(means - 0.0)))
    curves["zeta_o(0)"] = markov.mfpt_over_means(T, opt.vi.choice(k0), means, sigma_deg, method).mfpt
    return {"means_deg": means, "sigma_deg": sigma_deg, "curves": curves, "simple": simple, "avoid": avoid,
            "optimal": opt, "avoid_fixed_threshold_deg": g_best, "timings": timings, "n_states": n}


def table4(res: dict) -> dict:
    """Table IV from the curves of :func:`compute_curves`: per policy, its peak MFPT [steps], the
    safe mean range (means with MFPT > 1e6, [deg]) and its width, beside the paper's values.
    """
    means = res["means_deg"]
    k0 = int(np.argmin(np.abs(means - 0.0)))
    out = {}
    for name in ("zeta_1", "zeta_2", "zeta_o_mu", "zeta_o(0)"):
        y = res["curves"][name]
        smr = safe_mean_range(means, y)
        out[name] = {"mfpt_at_0": float(y[k0]), "smr": smr, "smr_length": None if smr is None else smr[1] - smr[0],
                     "paper": paper.TABLE_IV[name]}
    return out


FIGURES = {
    "fig4_simple_switching": ["zeta_1", "zeta_2"] + [f"zeta_s({g:g})" for g in FIG4_THRESHOLDS_DEG],
    "fig5_simple_with_mean": ["zeta_1", "zeta_2", "zeta_s_mu"],
    "fig6_avoid_failure": ["zeta_1", "zeta_2", "zeta_a_mu", None],   # None -> zeta_a(best fixed gamma*)
    "fig7_optimal": ["zeta_1", "zeta_2", "zeta_o_mu", "zeta_o(0)"],
}


def _figure_series(res, fig):
    names = []
    for name in FIGURES[fig]:
        names.append(name if name is not None else f"zeta_a({res['avoid_fixed_threshold_deg']:g})")
    return names


def write_report(res: dict, out_dir, table3_rows=None, mesh_info: dict | None = None) -> Path:
    """Write figures (PNG), CSVs, report.json and report.md into out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    means = res["means_deg"]
    for fig in FIGURES:
        names = _figure_series(res, fig)
        with open(out / f"{fig}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["mean_deg"] + names)
            for k, m in enumerate(means):
                w.writerow([f"{m:g}"] + [f"{res['curves'][n][k]:.10g}" for n in names])
        f, ax = plt.subplots(figsize=(6.4, 4.2))
        for name in names:
            ax.semilogy(means, np.maximum(res["curves"][name], 1.0), label=name.replace("zeta", "ζ"))
        ax.axhline(SMR_LEVEL, color="0.6", lw=0.8, ls=":")
        ax.set_xlabel("mean slope μ [deg] (σ = %g deg)" % res["sigma_deg"])
        ax.set_ylabel("MFPT [steps]")
        ax.set_title(fig.replace("_", " "))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        f.tight_layout()
        f.savefig(out / f"{fig}.png", dpi=110)
        plt.close(f)
    t4 = table4(res)
    summary = {"mesh": mesh_info or {}, "n_states": res["n_states"], "sigma_deg": res["sigma_deg"],
               "table_iv": t4, "table_iii": table3_rows, "timings_s": res["timings"],
               "avoid_fixed_threshold_deg": res["avoid_fixed_threshold_deg"],
               "suggested_gamma_peak_deg": res["optimal"].peak_mean_deg,
               "simple_best_threshold_deg": res["simple"].best_threshold_deg.tolist(),
               "avoid_best_threshold_deg": res["avoid"].best_threshold_deg.tolist()}
    from metastable.io.jsonio import jsonable

    (out / "report.json").write_text(json.dumps(jsonable(summary), indent=1))
    (out / "report.md").write_text(report_markdown(summary))
    return out


def _fmt(x):
    if x is None:
        return "—"
    if isinstance(x, float) and (x >= 1e4 or (0 < x < 1e-2)):
        return f"{x:.3e}"
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def report_markdown(summary: dict) -> str:
    """The reproduction report (Tables III, IV, Figures 4-7) as markdown, ours beside the paper's."""
    lines = ["# Reproduction of Tables III, IV and Figures 4-7", ""]
    mesh = summary.get("mesh") or {}
    lines.append(f"Mesh: {summary['n_states']} states" + (f", d_max = {mesh.get('d_max')}" if mesh.get("d_max") is not None else "")
                 + f"; terrain σ = {summary['sigma_deg']} deg (pdf discretisation onto S). Paper mesh: 139,241 states.")
    lines += ["", "## Table IV", "", "| policy | MFPT at μ=0 (ours) | (paper) | SMR (ours) | (paper) | length (ours) | (paper) |",
              "|---|---|---|---|---|---|---|"]
    for name, row in summary["table_iv"].items():
        p_mfpt, p_smr, p_len = row["paper"]
        smr = row["smr"]
        lines.append(f"| {name} | {_fmt(row['mfpt_at_0'])} | {p_mfpt:.3e} | "
                     f"{'none' if smr is None else f'({smr[0]:.3f}, {smr[1]:.3f})'} | ({p_smr[0]}, {p_smr[1]}) | "
                     f"{_fmt(row['smr_length'])} | {p_len} |")
    if summary.get("table_iii"):
        lines += ["", "## Table III (steps to failure, including the failing step)", "",
                  "| controller | (μ, σ) | Simulation (ours) | (paper) | Estimation₁ (ours) | (paper) | Estimation₂ (ours) | (paper) | exact φ·p (ours) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in summary["table_iii"]:
            sim = f"({r['simulation_mean']:.1f}, {r['simulation_std']:.1f})" if "simulation_mean" in r else "—"
            lines.append(f"| {r['controller']} | ({r['mean_deg']:g}, {r['sigma_deg']:g}) | {sim} | {tuple(r['paper_simulation'])} | "
                         f"({r['estimation1_mean']:.1f}, {r['estimation1_std']:.1f}) | {tuple(r['paper_estimation1'])} | "
                         f"{_fmt(r['estimation2'])} | {r['paper_estimation2']} | {_fmt(r['exact'])} |")
    lines += ["", f"Suggested policy (eq. 37): γ_peak = {summary['suggested_gamma_peak_deg']:g} deg. "
              f"ζa(γ*) curve of Fig. 6 uses γ* = {summary['avoid_fixed_threshold_deg']:g} deg.", "",
              "Figures: `fig4_simple_switching.png`, `fig5_simple_with_mean.png`, `fig6_avoid_failure.png`, "
              "`fig7_optimal.png` (numbers in the CSV files beside them).", ""]
    t = summary.get("timings_s") or {}
    if t:
        lines.append("Timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# beyond the paper: an extended Table IV and a Fig. 7-style plot (issue G)
# --------------------------------------------------------------------------------------------

EXTENDED_POLICIES = ("zeta_o(0)", "zeta_m(0)", "zeta_o(0) told with noise", "zeta_r(0) told with noise",
                     "zeta_o2(0)")
"""The extended rows: ζo(0) (one-step, exact lookahead, eq. 36 with α = 0.95), the undiscounted
MFPT-optimal ζm(0) (most expected steps to failure from every mesh state), ζo(0) and the robust ζr(0)
when the policy is told the slope with noise σn, and the two-step ζo2(0) (exact lookahead of two
slopes)."""


def extended_curves(tmap, means_deg, sigma_deg: float = 1.0, noise_deg: float = 1.0, *, design_mean_deg: float = 0.0,
                    alpha: float = 0.95, progress: bool = False) -> dict:
    """System MFPT (eq. 23, quasi-stationary) over terrain means of the policies optimised at
    ``design_mean_deg``: :data:`EXTENDED_POLICIES`, on the transition map ``tmap``.

    Slopes and noise in degrees. Returns {"means_deg", "sigma_deg", "noise_deg", "curves", "timings"}.
    """
    from metastable.analysis.lookahead import noisy_choice, robust_value_iteration
    from metastable.analysis.policies import mfpt_optimal_policy
    from metastable.analysis.two_step import augmented_chain, two_step_value_iteration
    from metastable.analysis.transitions import value_iteration_map

    means = np.asarray(means_deg, dtype=float)
    p0 = terrain.slope_probabilities(design_mean_deg, sigma_deg)
    timings = {}
    t0 = time.perf_counter()
    one, _ = value_iteration_map(tmap, p0, alpha=alpha)
    timings["one_step_vi_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    undiscounted = mfpt_optimal_policy(tmap, p0, start=one).choice
    timings["mfpt_optimal_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rob, _ = robust_value_iteration(tmap, p0, noise_deg, alpha=alpha, tol=1e-9)
    timings["robust_vi_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    two, _ = two_step_value_iteration(tmap, p0, alpha=alpha, tol=1e-9)
    timings["two_step_vi_s"] = time.perf_counter() - t0
    tables = {"zeta_o(0)": one, "zeta_m(0)": undiscounted, "zeta_o(0) told with noise": noisy_choice(one, noise_deg),
              "zeta_r(0) told with noise": noisy_choice(rob, noise_deg)}
    curves = {name: np.empty(means.size) for name in EXTENDED_POLICIES}
    it = enumerate(means)
    if progress:
        import sys

        from tqdm import tqdm

        it = tqdm(list(it), desc="extended Table IV", unit="mean", file=sys.stderr, leave=False)
    t0 = time.perf_counter()
    for k, m in it:
        probs = terrain.slope_probabilities(float(m), sigma_deg)
        for name, choice in tables.items():
            ch = tmap.chain(choice, probs)
            curves[name][k] = markov.quasi_stationary(ch.Q, ch.p_fail).mfpt
        ch = augmented_chain(tmap, two, probs)
        curves["zeta_o2(0)"][k] = markov.quasi_stationary(ch.Q, ch.p_fail).mfpt
    timings["curves_s"] = time.perf_counter() - t0
    return {"means_deg": means, "sigma_deg": sigma_deg, "noise_deg": noise_deg, "design_mean_deg": design_mean_deg,
            "transitions": tmap.method, "curves": curves, "timings": timings}


def extended_table4(res: dict, validated: list | None = None) -> list:
    """Rows of the extended Table IV: MFPT at the design mean, safe mean range and its length, and
    where given the full model's walks at the design terrain (``validated``: rows of
    ``scripts/lookahead_noise_study.py`` or ``metastable validate --json`` with a ``policy_row`` key)."""
    means = res["means_deg"]
    k0 = int(np.argmin(np.abs(means - res["design_mean_deg"])))
    rows = []
    for name in EXTENDED_POLICIES:
        y = res["curves"][name]
        smr = safe_mean_range(means, y)
        full = next((v for v in (validated or []) if v.get("policy_row") == name), None)
        rows.append({"policy": name, "mfpt_at_design": float(y[k0]), "smr": smr,
                     "smr_length": None if smr is None else smr[1] - smr[0], "full_model": full})
    return rows


def write_extended(res: dict, out_dir, validated: list | None = None) -> Path:
    """``extended_table_iv.md``, ``.json``, ``fig7_extended.csv`` and ``fig7_extended.png`` into out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from metastable.io.jsonio import jsonable

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    means = res["means_deg"]
    with open(out / "fig7_extended.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["mean_deg"] + list(EXTENDED_POLICIES))
        for k, m in enumerate(means):
            w.writerow([f"{m:g}"] + [f"{res['curves'][n][k]:.10g}" for n in EXTENDED_POLICIES])
    f, ax = plt.subplots(figsize=(6.4, 4.2))
    for name in EXTENDED_POLICIES:
        ax.semilogy(means, np.maximum(res["curves"][name], 1.0), marker=".", label=name.replace("zeta", "ζ"))
    ax.axhline(SMR_LEVEL, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel(f"mean slope μ [deg] (σ = {res['sigma_deg']:g} deg; told with noise σn = {res['noise_deg']:g} deg)")
    ax.set_ylabel("MFPT [steps] (chain)")
    ax.set_title(f"Fig. 7 extended: lookahead policies on {res['transitions']}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    f.tight_layout()
    f.savefig(out / "fig7_extended.png", dpi=110)
    plt.close(f)
    rows = extended_table4(res, validated)
    (out / "extended_table_iv.json").write_text(json.dumps(jsonable({"rows": rows, "timings_s": res["timings"],
                                                                     "transitions": res["transitions"],
                                                                     "sigma_deg": res["sigma_deg"],
                                                                     "noise_deg": res["noise_deg"]}), indent=1))
    lines = ["# Extended Table IV: policies beyond the paper", "",
             f"Chain `{res['transitions']}`; terrain σ = {res['sigma_deg']:g}°, design mean "
             f"{res['design_mean_deg']:g}°; told-with-noise rows: σn = {res['noise_deg']:g}°. MFPT and safe mean "
             "ranges are chain predictions (eq. 23); the last column is the full model at the design terrain "
             "(`metastable validate`: walker-steps per fall, 95 % interval), where measured.", "",
             "| policy | MFPT at design mean (chain) | SMR (chain) | length | full model |", "|---|---|---|---|---|"]
    for r in rows:
        smr = r["smr"]
        fm = r["full_model"]
        fm_text = "—" if not fm else (f"{fm['falls']} falls in {fm['walker_steps']} walker-steps "
                                      f"(≥ {_fmt(fm['rate_ci_low'])})" if fm["falls"] == 0 else
                                      f"{_fmt(fm['rate_mfpt'])} [{_fmt(fm['rate_ci_low'])}, {_fmt(fm['rate_ci_high'])}]")
        lines.append(f"| {r['policy']} | {_fmt(r['mfpt_at_design'])} | "
                     f"{'none' if smr is None else f'({smr[0]:.3f}, {smr[1]:.3f})'} | {_fmt(r['smr_length'])} | {fm_text} |")
    p = paper.TABLE_IV["zeta_o(0)"]
    lines += ["", f"Paper, ζo(0) with an exact one-step lookahead: MFPT {p[0]:.3e}, SMR ({p[1][0]}, {p[1][1]}), "
              f"length {p[2]} (its own mesh of 139,241 states and the snapped T_d).", ""]
    (out / "extended_table_iv.md").write_text("\n".join(lines) + "\n")
    return out
