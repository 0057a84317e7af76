"""The closed-loop benchmark's report: per density and planner the medians
of ``base.score`` (``summarize``), as markdown (``markdown``), and the stress
runs' table (``stress_markdown``).

Not for: running the benchmark (``bench.sumo``).
"""

from __future__ import annotations

import numpy as np

from stgjax.bench import stats

PLANNERS = ("STG", "MFP", "SL2015")
COLUMNS = (  # (metric, header, digits); nuPlan's name in brackets where it means the same
    ("collision_sim", "collisions (simulator)", None),
    ("collision", "collisions (rectangles) [no_ego_at_fault_collisions]", None),
    ("ttc_min", "min TTC [s]", 2),
    ("time_ttc_below_1_5_s", "time TTC < 1.5 s [s] [time_to_collision_within_bound]", 2),
    ("time_in_safety_gap", "time inside a lead's safe distance [s]", 2),
    ("progress", "progress [m] [ego_progress_along_expert_route]", 1),
    ("discomfort", "discomfort [m/s³]", 2),
    ("max_accel_long", "max accel long [m/s²] [ego_is_comfortable]", 2),
    ("max_jerk", "max jerk [m/s³]", 1),
    ("lane_offset", "lane offset [m]", 2),
    ("lane_changes", "lane changes", 1),
    ("fallbacks", "fallback plans", 1),
    ("failsafes", "fail-safe decisions", 1),
    ("phantom_failsafes", "phantom fail-safes", 1),
    ("emergency_steps", "emergency steps", 1),
    ("conflicts", "prediction conflicts", 1),
)


def summarize(results: list[dict]) -> dict:
    """Per density and planner: runs, failed runs, medians (collision counts summed)."""
    table: dict = {}
    for r in results:
        row = table.setdefault(r["density"], {}).setdefault(r["planner"], {"runs": 0, "errors": 0})
        row["runs"] += 1
        if r.get("error"):
            row["errors"] += 1
    for density, per in table.items():
        for planner, row in per.items():
            ok = [
                r for r in results
                if r["density"] == density and r["planner"] == planner and not r.get("error")
            ]  # fmt: skip
            for metric, _, _ in COLUMNS:
                # a run scored before a metric existed lacks it
                values = np.asarray([r[metric] for r in ok if metric in r], float)
                if metric.startswith("collision"):
                    row[metric] = int(values.sum())
                else:
                    row[metric] = float(np.median(values)) if values.size else None
            row["driven_s"] = float(np.median([r["driven_s"] for r in ok])) if ok else None
    return table


def markdown(summary: dict, header: str, planners: tuple[str, ...] = PLANNERS) -> str:
    """``summarize``'s table under ``header``, the ``planners``' rows per density."""
    cols = " | ".join(h for _, h, _ in COLUMNS)
    lines = [header, "", f"| density | planner | runs | driven [s] | {cols} |",
             "|" + "---|" * (4 + len(COLUMNS))]  # fmt: skip
    for density, per in summary.items():
        for planner in planners:
            row = per.get(planner)
            if row is None:
                continue
            cells = []
            for metric, _, digits in COLUMNS:
                x = row.get(metric)
                cells.append(
                    "-" if x is None else (f"{x}" if digits is None else f"{x:.{digits}f}")
                )
            runs = f"{row['runs'] - row['errors']}/{row['runs']}"
            driven = "-" if row.get("driven_s") is None else f"{row['driven_s']:.1f}"
            lines.append(
                f"| {density} | {planner} | {runs} | {driven} | " + " | ".join(cells) + " |"
            )
    return "\n".join(lines) + "\n"


def stress_markdown(results: list[dict], planners: tuple[str, ...] = PLANNERS) -> str:
    """Per density, event and planner: the events that engaged, the collisions
    (SUMO or rectangles), those in events that braking at the emergency
    deceleration from the event avoids, median min TTC and emergency steps."""
    lines = [
        "| density | event | planner | engaged | avoidable | collisions | in avoidable "
        "| min TTC [s] | emergency steps | fail-safe decisions |",
        "|" + "---|" * 10,
    ]
    keys = sorted({(r["density"], r["stress"]) for r in results if r.get("stress")})
    for density, kind in keys:
        for planner in planners:
            rows = [r for r in results if r["density"] == density and r.get("stress") == kind
                    and r["planner"] == planner and not r.get("error")]  # fmt: skip
            engaged = [
                r for r in rows if r.get("events") and r["events"][0].get("step") is not None
            ]
            hit = [r for r in engaged if r["collision"] or r["collision_sim"]]
            avoidable = [r for r in engaged if r["events"][0].get("avoidable")]
            hit_avoidable = [r for r in hit if r["events"][0].get("avoidable")]
            med = lambda m, rs=engaged: (  # noqa: E731
                f"{np.median([r[m] for r in rs]):.2f}" if rs else "-"
            )
            lines.append(
                f"| {density} | {kind} | {planner} | {len(engaged)}/{len(rows)} | "
                f"{len(avoidable)} | {len(hit)} | {len(hit_avoidable)} | {med('ttc_min')} | "
                f"{med('emergency_steps')} | {med('failsafes')} |"
            )
    return "\n".join(lines) + "\n"


BOX_METRICS = (
    ("progress", "Progress [m]"),
    ("discomfort", "Discomfort [m/s³]"),
    ("time_in_safety_gap", "Time inside a lead's safe distance [s]"),
)


def box_values(results: list[dict], densities, planners=PLANNERS) -> dict:
    """density -> planner -> metric -> (runs,) values of ``BOX_METRICS`` for
    ``viz.box_plots``, the failed runs left out."""
    return {
        d: {
            p: {
                m: np.asarray([r[m] for r in results if r["density"] == d
                               and r["planner"] == p and not r.get("error")], float)
                for m, _ in BOX_METRICS
            }
            for p in planners
        }
        for d in densities
    }  # fmt: skip


PAIRED = (  # (metric, header, higher is better)
    ("progress", "progress [m]", True),
    ("discomfort", "discomfort [m/s³]", False),
    ("max_accel_long", "max accel long [m/s²]", False),
    ("time_in_safety_gap", "time inside a lead's safe distance [s]", False),
)


def paired_markdown(results: list[dict], a: str = "STG", b: str = "MFP") -> str:
    """Per density and metric, ``a`` against ``b`` run by run (the same
    scenario and event): the median of a - b with its 95% bootstrap interval,
    the Wilcoxon signed-rank p-value, the share of runs where ``a`` is
    better (with its Wilson interval) and where it is worse (ties are
    neither)."""
    lines = [
        f"| density | metric | runs | {a} - {b} median [95% CI] | Wilcoxon p | {a} better in "
        f"| {a} worse in |",
        "|---|---|---|---|---|---|---|",
    ]
    ok = [r for r in results if not r.get("error")]
    key = lambda r: (r["density"], r["index"], r.get("stress"))  # noqa: E731
    mine = {key(r): r for r in ok if r["planner"] == a}
    theirs = {key(r): r for r in ok if r["planner"] == b}
    both = sorted(set(mine) & set(theirs), key=str)
    for density in dict.fromkeys(k[0] for k in both):
        keys = [k for k in both if k[0] == density]
        for metric, header, higher in PAIRED:
            x = np.asarray([mine[k][metric] for k in keys], float)
            y = np.asarray([theirs[k][metric] for k in keys], float)
            sign = -1.0 if higher else 1.0  # stats.paired counts the lower as better
            cmp, diff = stats.paired(sign * x, sign * y), stats.median_ci(x - y)
            p = "-" if cmp["p"] is None else f"{cmp['p']:.2g}"
            win = "-" if cmp["win"] is None else "{:.0%} [{:.0%}, {:.0%}]".format(*cmp["win"])
            span = "-" if diff is None else "{:.2f} [{:.2f}, {:.2f}]".format(*diff)
            worse = f"{np.mean(sign * x > sign * y):.0%}"
            lines.append(f"| {density} | {header} | {len(keys)} | {span} | {p} | {win} | {worse} |")
    return "\n".join(lines) + "\n"
