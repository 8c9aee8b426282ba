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

from .config import DEFAULT_CONFIG, REFLECTED_ROTOR_INERTIA, ModelConfig
from .gait import slope_scan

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


# Table III "Simulation" column: (controller, mean_deg, sigma_deg, paper mean, paper std)
TABLE3_ROWS = (
    ("1", 0.0, 3.0, 20.9, 20.5),
    ("1", 0.0, 2.0, 140.0, 141.8),
    ("2", 0.0, 1.5, 515.1, 509.0),
    ("2", 1.0, 3.0, 15.1, 14.5),
    ("random", -1.0, 2.0, 5.1, 3.9),
)


def table3_variant(name: str, changes: dict, runs: int = 200, seed: int = 2013, max_steps: int = 20_000) -> dict:
    """Full-model Monte Carlo of Table III's five cases under one model variant."""
    from .montecarlo import walk_monte_carlo

    cfg = DEFAULT_CONFIG.replace(**changes)
    rows = []
    for ctrl, mean, sigma, p_mean, p_std in TABLE3_ROWS:
        t0 = time.time()
        st = walk_monte_carlo(ctrl, mean, sigma, runs, seed, max_steps, cfg)
        rows.append({"controller": ctrl, "mean_deg": mean, "sigma_deg": sigma, "mean_steps": round(st.mean_steps, 2),
                     "std_steps": round(st.std_steps, 2), "censored": int(st.censored.sum()), "runs": runs,
                     "paper_mean": p_mean, "paper_std": p_std, "ratio_to_paper": round(st.mean_steps / p_mean, 3),
                     "failure_reasons": st.reasons, "wall_s": round(time.time() - t0, 1)})
    return {"variant": name, "changes": changes, "rows": rows}


def study_variant(name: str, changes: dict, slopes_deg=SCAN_SLOPES_DEG) -> dict:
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


def _ranges(values, step=0.5) -> str:
    """Compact '-5 … -2, 1 … 5' form of a sorted list of grid slopes."""
    runs = []
    for v in sorted(values):
        if runs and abs(v - runs[-1][1] - step) < 1e-9:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ", ".join(f"{a:g}" if a == b else f"{a:g} … {b:g}" for a, b in runs)


def summary_markdown(results: list) -> str:
    lines = ["| variant | ζ1 stable slopes (deg) | ζ1 friction ratio at 0° | ζ2 stable slopes (deg) | ζ2 friction ratio at 0° |",
             "|---|---|---|---|---|"]
    for res in results:
        cells = [res["variant"]]
        for c in ("1", "2"):
            info = res["controllers"][c]
            st = info["stable_slopes_deg"]
            cells.append(_ranges(st) if st else "none")
            flat = next(r for r in info["rows"] if r["slope_deg"] == 0.0)
            if not flat["found"]:
                cells.append("no gait")
            else:
                cells.append(f"{flat['max_friction_ratio']:.3f}" + ("" if flat["valid"] else f" ({flat['failure_reason']})"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table3_markdown(results: list) -> str:
    lines = ["| variant | " + " | ".join(f"ζ{c} N({m:g},{s:g}²) (paper {pm:g})" if c != "random" else
                                        f"random N({m:g},{s:g}²) (paper {pm:g})" for c, m, s, pm, _ in TABLE3_ROWS) + " |",
             "|---|" + "---|" * len(TABLE3_ROWS)]
    for res in results:
        lines.append(f"| {res['variant']} | " + " | ".join(f"{r['mean_steps']:g} ± {r['std_steps']:g}" for r in res["rows"]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="metastable identify", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="identification.json", help="JSON file for the results")
    ap.add_argument("--variants", nargs="*", choices=sorted(VARIANTS), help="subset of variants (default all)")
    ap.add_argument("--markdown", action="store_true", help="print a markdown summary at the end")
    ap.add_argument("--table3", action="store_true", help="run Table III's Monte Carlo cases instead of the gait scan")
    ap.add_argument("--runs", type=int, default=200, help="runs per Table III case")
    a = ap.parse_args(argv)
    if a.table3:
        results = []
        for name in (a.variants or list(VARIANTS)):
            results.append(table3_variant(name, VARIANTS[name], runs=a.runs))
            print(table3_markdown(results[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
            with open(a.out, "w") as fh:
                json.dump(results, fh, indent=1)
        if a.markdown:
            print(table3_markdown(results))
        return 0
    res = run_study(a.variants, a.out)
    if a.markdown:
        print(summary_markdown(res))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
