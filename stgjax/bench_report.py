"""The open-loop benchmark's report: Table II beside the paper's (``table``),
the markdown report (``markdown``) and its figures (``figures``).

Not for: running the benchmark (``stgjax.bench``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stgjax import stats

PAPER = {  # Table II: median discomfort [m/s^3], risk, distance [m]; success rate
    "low": {
        "STG": (0.52, 5.76, 108.24, 1.00),
        "MFP": (0.20, 5.19, 104.22, 0.73),
        "SL2015": (2.41, 5.81, 109.58, 1.00),
    },
    "medium": {
        "STG": (1.04, 6.30, 108.55, 1.00),
        "MFP": (0.22, 7.12, 96.85, 0.71),
        "SL2015": (2.26, 10.24, 96.98, 1.00),
    },
    "high": {
        "STG": (1.12, 7.08, 109.39, 1.00),
        "MFP": (0.26, 7.42, 97.92, 0.67),
        "SL2015": (2.88, 10.84, 98.26, 1.00),
    },
}
PLANNERS = ("STG", "MFP", "SL2015")
METRICS = ("discomfort", "risk", "distance")


def _fmt(x: Any, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table(results: dict) -> str:
    """Table II as Markdown, ours beside the paper's."""
    lines = [
        "| density | planner | success | discomfort [m/s³] | risk | distance [m] | U_total "
        "| paper success | paper discomfort | paper risk | paper distance |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for density, per in results.items():
        for planner, r in per.items():
            p = PAPER.get(density, {}).get(planner)
            paper = [f"{p[3]:.0%}", f"{p[0]:.2f}", f"{p[1]:.2f}", f"{p[2]:.2f}"] if p else ["-"] * 4
            lines.append(
                f"| {density} | {planner} | {r['success_rate']:.0%} ({r['n_success']}/{r['n']}) "
                f"| {_fmt(r['discomfort_median'])} | {_fmt(r['risk_median'])} "
                f"| {_fmt(r['distance_median'])} | {_fmt(r.get('u_total_median'), 1)} | "
                + " | ".join(paper)
                + " |"
            )
    return "\n".join(lines)


def markdown(report: dict) -> str:
    """The human-readable report."""
    t, m = report["timing"], report["machine"]
    n_plans = sum(r["STG"]["n"] for r in report["results"].values())
    lines = [
        "# stgjax benchmark",
        "",
        f"{m['date']} · {m['processor']} · {m['cpu_count']} CPUs · {m['devices']} x "
        f"{m['device_kind']} · jax {m['jax']}",
        "",
        f"{report['config']['n_per_density']} scenarios per density, seed "
        f"{report['config']['seed']}, K = {report['config']['iters']} optimiser steps, "
        f"virtual nodes: {report['config']['virtual_nodes']}. Medians over each planner's "
        "successful plans.",
        "",
        table(report["results"]),
        "",
        "STG's U_total below MFP's (scenario by scenario): "
        + ", ".join(
            f"{d} {r['STG']['u_total_below_mfp']:.0%}" for d, r in report["results"].items()
        )
        + "; where both found a feasible plan: "
        + ", ".join(
            f"{d} {r['STG']['u_total_below_mfp_both_feasible'] or 0:.0%}"
            for d, r in report["results"].items()
        )
        + "; STG's plan better than MFP's (feasible first, then the lower U_total; MFP's "
        "infeasible fallback never wins): "
        + ", ".join(f"{d} {r['STG']['better_than_mfp']:.0%}" for d, r in report["results"].items())
        + f". Optimiser steps used per plan: mean {t['stg_steps_mean']:.1f}, "
        f"max {t['stg_steps_max']} (early stop; restarts included).",
        "",
        "## Statistics",
        "",
        "Per density, on the scenarios where both planners' plans are feasible: medians with "
        f"{stats.LEVEL:.0%} percentile-bootstrap intervals ({stats.RESAMPLES} resamples), the "
        "median of the paired differences, the Wilcoxon signed-rank p-value and the share of "
        "scenarios where STG's score is the lower (Wilson interval). Lower is better for "
        "discomfort, risk and U_total; higher for distance.",
        "",
        stats.markdown(report["statistics"]),
        "",
        *(
            line
            for title, field, spread in (
                ("Key", "key", "key_spread"),
                ("Start-seed", "start_seed", "start_seed_spread"),
            )
            if report.get(spread)
            for line in (
                f"## {title} spread",
                "",
                stats.spread_markdown(report["config"][field + "s"], report[spread], title),
                "",
            )
        ),
        "## Timing",
        "",
        f"- STG compile: {t['compile_s']:.1f} s"
        + (" (from the persistent compilation cache)" if t.get("compile_cached") else "")
        + f"; {n_plans} "
        f"plans in {t['stg_wall_s']:.1f} s steady state ({t['plans_per_s']:.2f} plans/s, "
        f"{t['ms_per_optimiser_step']:.1f} ms per optimiser step per device)",
        f"- STG batch-1 latency: {t['batch1_latency_ms']:.0f} ms; warm replan "
        f"({report['config']['replan_iters']} steps): {t['replan_latency_ms']:.1f} ms",
        f"- MFP: {t['mfp_wall_s']:.2f} s steady state ({t['mfp_candidates_per_s']:.0f} "
        f"candidates/s), first call {t['mfp_first_call_s']:.1f} s",
        "",
        "## STG failures",
        "",
    ]
    if not report["stg_failures"]:
        lines.append("None.")
    for f in report["stg_failures"]:
        lines.append(f"- {f['density']} #{f['index']}: {f['cause']} ({f.get('figure', '')})")
    return "\n".join(lines) + "\n"


def figures(out: Path, batches, all_sc, plans, mfp_plans, per_scenario, failures) -> None:
    """Box plots, one drawn scenario per density and every STG failure."""
    import stgjax
    from stgjax import viz

    values = {
        d: {
            p: {
                m: np.asarray(per_scenario[d][p][m])[
                    np.asarray(per_scenario[d][p]["feasible"], bool)
                ]
                for m in METRICS
            }
            for p in PLANNERS
        }
        for d in batches
    }
    viz.save(viz.box_plots(values), out / "boxplots.png")
    offsets = dict(
        zip(batches, np.cumsum([0] + [b.ego.shape[0] for b in batches.values()]), strict=False)
    )
    for density, b in batches.items():
        j = offsets[density]
        drawn = {"STG": plans.positions[j], "MFP": mfp_plans.positions[j], "SL2015": b.sl2015[0]}
        title = f"{density} density, scenario 0"
        viz.save(
            viz.draw_scenario(stgjax.index(b, 0), drawn, title=title),
            out / f"example_{density}.png",
        )
    for f in failures:
        j = offsets[f["density"]] + f["index"]
        path = out / f"stg_failure_{f['density']}_{f['index']}.png"
        viz.save(
            viz.draw_scenario(
                stgjax.index(batches[f["density"]], f["index"]),
                {"STG": plans.positions[j], "SL2015": all_sc.sl2015[j]},
                title=f"STG failure ({f['cause']}): {f['density']} #{f['index']}",
            ),
            path,
        )
        f["figure"] = str(path)
