"""The open-loop benchmark's report: Table II beside the paper's (``table``),
the markdown report (``markdown``) and its figures (``figures``).

Not for: running the benchmark (``stgjax.bench.table``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stgjax.bench import stats
from stgjax.core import atomic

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
SCORES = (*METRICS, "u_total")  # U_total: eq. (21), the objective all planners are ranked by


def summarize(per: dict[str, np.ndarray]) -> dict[str, float]:
    """Success rate and median / mean / IQR of each metric over the successes."""
    ok = np.asarray(per["feasible"], bool)
    out: dict[str, float] = dict(n=int(ok.size), n_success=int(ok.sum()))
    out["success_rate"] = float(ok.mean()) if ok.size else float("nan")
    for name in SCORES:
        if name not in per:
            continue
        x = np.asarray(per[name], float)[ok]
        if x.size:
            q1, q3 = np.percentile(x, [25, 75])
            out.update(
                {f"{name}_median": float(np.median(x)), f"{name}_mean": float(x.mean()),
                 f"{name}_iqr": float(q3 - q1)}
            )  # fmt: skip
        else:
            out.update({f"{name}_median": None, f"{name}_mean": None, f"{name}_iqr": None})
    return out


def per_density(batches, per_all) -> tuple[dict, dict, list]:
    """Table II per density, the per-scenario scores and STG's failures."""
    results, per_scenario, failures = {}, {}, []
    start = 0
    for density, b in batches.items():
        k = b.ego.shape[0]
        sl = slice(start, start + k)
        per_scenario[density] = {
            p: {
                name: per_all[p][name][sl].tolist()
                for name in (*SCORES, "feasible", "collision", "kinematic_ok", "keeps_distance")
            }
            for p in PLANNERS
        }
        results[density] = {
            p: summarize({m: per_all[p][m][sl] for m in (*SCORES, "feasible")}) for p in PLANNERS
        }
        # the paper's objective, scenario by scenario: how often STG's plan is the cheaper
        below = per_all["STG"]["u_total"][sl] < per_all["MFP"]["u_total"][sl]
        results[density]["STG"]["u_total_below_mfp"] = float(np.mean(below))
        # where both planners found a feasible plan (MFP's fallback when it found
        # none is its cheapest infeasible candidate, not a plan)
        both = per_all["STG"]["feasible"][sl] & per_all["MFP"]["feasible"][sl]
        results[density]["STG"]["u_total_below_mfp_both_feasible"] = (
            float(np.mean(below[both])) if both.any() else None
        )
        # in the planner's own order (feasible first, then the lower U_total)
        results[density]["STG"]["better_than_mfp"] = stats.better_share(
            per_all["STG"]["u_total"][sl],
            per_all["STG"]["feasible"][sl],
            per_all["MFP"]["u_total"][sl],
            per_all["MFP"]["feasible"][sl],
        )
        for i in np.flatnonzero(~per_all["STG"]["feasible"][sl]):
            j = start + i
            cause = (
                "collision"
                if per_all["STG"]["collision"][j]
                else "kinematic limit"
                if not per_all["STG"]["kinematic_ok"][j]
                else "into a lead's safe distance"
            )
            failures.append(dict(density=density, index=int(i), cause=cause))
        start += k
    return results, per_scenario, failures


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
                ("Weights file", "weight", "weights_spread"),
            )
            if report.get(spread)
            for line in (
                f"## {title} spread",
                "",
                stats.spread_markdown(report["config"][field + "s"], report[spread], title),
                "",
            )
        ),
        *starts_markdown(report.get("starts")),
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
        drawn = {"STG": plans.positions[j], "MFP": mfp_plans.positions[j], "SL2015": b.recorded[0]}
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
                {"STG": plans.positions[j], "SL2015": all_sc.recorded[j]},
                title=f"STG failure ({f['cause']}): {f['density']} #{f['index']}",
            ),
            path,
        )
        f["figure"] = str(path)


def starts_markdown(starts: dict | None) -> list[str]:
    """The default start beside the paper's random start, and their gaps to
    the reference (``draws.starts``), as Markdown lines (none without)."""
    if not starts or len(next(iter(starts["densities"].values()))) < 2 and not _has_gap(starts):
        return []
    names = list(next(iter(starts["densities"].values())))
    gap = _has_gap(starts)
    head = "| density | start | feasible | median U_total | better than MFP |"
    head += " U_total gap to the reference: median / p90 / max |" if gap else ""
    lines = ["## The start", "", head, "|---" * (5 + gap) + "|"]
    for density, per in starts["densities"].items():
        for name in names:
            r = per[name]
            u = "-" if r["u_total_median"] is None else f"{r['u_total_median']:.1f}"
            cells = [density, name, str(r["feasible"]), u, f"{r['better_than_mfp']:.0%}"]
            if gap:
                g = r["gap"]
                cells.append(
                    f"{g['median']:.2f} / {g['p90']:.2f} / {g['max']:.1f}"
                    + (f" ({g['infeasible']} infeasible)" if g["infeasible"] else "")
                )
            lines.append("| " + " | ".join(cells) + " |")
    for name in names:
        if name in starts:
            t = starts[name]
            lines.append(
                f"\n{name}: optimiser steps per plan median {t['steps_median']:.0f} (mean "
                f"{t['steps_mean']:.1f}), {t['stg_wall_s']:.1f} s for the batch."
            )
    return [*lines, ""]


def _has_gap(starts: dict) -> bool:
    return any("gap" in r for per in starts["densities"].values() for r in per.values())


def gap_figure(path: Path, gaps: dict[str, dict[str, list[float]]]) -> Path:
    """Histograms of the per-scenario U_total gap to the reference, one panel
    per density, one series per start (infeasible plans counted in the title)."""
    import matplotlib.pyplot as plt

    densities = list(next(iter(gaps.values())))
    fig, axes = plt.subplots(1, len(densities), figsize=(4 * len(densities), 3), squeeze=False)
    for ax, d in zip(axes[0], densities, strict=True):
        finite = {n: np.asarray(g[d])[np.isfinite(g[d])] for n, g in gaps.items()}
        top = max([1.0, *(float(x.max()) for x in finite.values() if x.size)])
        bins = np.linspace(0.0, top, 25)
        for name, x in finite.items():
            ax.hist(np.clip(x, 0, top), bins=bins, alpha=0.6, label=name)
        lost = {n: int(np.sum(~np.isfinite(g[d]))) for n, g in gaps.items()}
        ax.set_title(f"{d} (infeasible: " + ", ".join(f"{n} {k}" for n, k in lost.items()) + ")")
        ax.set_xlabel("U_total gap to the reference")
        ax.set_ylabel("scenarios")
    axes[0][0].legend()
    fig.tight_layout()
    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path
