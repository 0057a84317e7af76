"""What the bench's per-scenario scores support: bootstrap intervals of
medians and of paired differences, Wilcoxon signed-rank tests and win rates
with Wilson intervals (host-side numpy and scipy)."""

from __future__ import annotations

import numpy as np
from scipy import stats as _scipy

LEVEL = 0.95
RESAMPLES = 10_000


def median_ci(
    x: np.ndarray, *, resamples: int = RESAMPLES, level: float = LEVEL, seed: int = 0
) -> tuple[float, float, float] | None:
    """(median, low, high): the percentile bootstrap interval of the median of
    ``x`` (n,), ``resamples`` resamples; None for an empty sample."""
    x = np.asarray(x, float)
    if x.size == 0:
        return None
    rng = np.random.default_rng(seed)
    boot = np.median(x[rng.integers(0, x.size, (resamples, x.size))], axis=1)
    alpha = (1.0 - level) / 2
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    return float(np.median(x)), float(low), float(high)


def wilson(k: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """The Wilson score interval of a proportion k / n (Wilson 1927)."""
    if n == 0:
        return float("nan"), float("nan")
    z = float(_scipy.norm.ppf(0.5 + level / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(centre - half), float(centre + half)


def paired(a: np.ndarray, b: np.ndarray, *, seed: int = 0) -> dict:
    """Scenario-by-scenario comparison of scores ``a`` and ``b`` (n,) of two
    planners on the same scenarios (lower is better for the win rate).

    Returns: n; ``diff``, the median of a - b with its bootstrap interval;
    ``p``, the two-sided Wilcoxon signed-rank p-value of a - b (None when
    every difference is 0); ``win``, the share of a < b with its Wilson
    interval.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = a - b
    n = int(d.size)
    out: dict = dict(n=n, diff=median_ci(d, seed=seed), p=None, win=None)
    if n == 0:
        return out
    if np.any(d != 0):
        out["p"] = float(_scipy.wilcoxon(d).pvalue)
    k = int(np.sum(a < b))
    out["win"] = (k / n, *wilson(k, n))
    return out


def _span(ci: tuple | None, digits: int = 2) -> str:
    if ci is None:
        return "-"
    return f"{ci[0]:.{digits}f} [{ci[1]:.{digits}f}, {ci[2]:.{digits}f}]"


def report(per_scenario: dict, scores: tuple[str, ...], rivals: tuple[str, ...]) -> dict:
    """Per density and score: STG's and each rival's median with its interval,
    and the paired STG - rival comparison, on the scenarios where both
    planners' plans are feasible. ``per_scenario[density][planner][score]``
    as in the bench report."""
    out: dict = {}
    for density, per in per_scenario.items():
        stg = per["STG"]
        ok = np.asarray(stg["feasible"], bool)
        rows = {}
        for rival in rivals:
            both = ok & np.asarray(per[rival]["feasible"], bool)
            rows[rival] = {
                s: dict(
                    stg=median_ci(np.asarray(stg[s], float)[both]),
                    rival=median_ci(np.asarray(per[rival][s], float)[both]),
                    **paired(
                        np.asarray(stg[s], float)[both], np.asarray(per[rival][s], float)[both]
                    ),
                )
                for s in scores
            }
        out[density] = rows
    return out


def markdown(report_: dict) -> str:
    """The statistics table: medians with 95% bootstrap intervals, the median
    paired difference with its interval, Wilcoxon p and STG's win rate (lower
    score) with its Wilson interval."""
    lines = [
        "| density | vs | score | n | STG median [95% CI] | rival median [95% CI] "
        "| STG - rival [95% CI] | Wilcoxon p | STG lower [95% CI] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for density, rows in report_.items():
        for rival, scores in rows.items():
            for s, r in scores.items():
                p = "-" if r["p"] is None else f"{r['p']:.2g}"
                win = "-" if r["win"] is None else (
                    f"{r['win'][0]:.0%} [{r['win'][1]:.0%}, {r['win'][2]:.0%}]"
                )  # fmt: skip
                lines.append(
                    f"| {density} | {rival} | {s} | {r['n']} | {_span(r['stg'])} "
                    f"| {_span(r['rival'])} | {_span(r['diff'])} | {p} | {win} |"
                )
    return "\n".join(lines)


def better_share(
    u_total: np.ndarray, feasible: np.ndarray, rival_u_total: np.ndarray, rival_feasible: np.ndarray
) -> float:
    """The share of scenarios (n,) where a plan beats the rival's in the
    planner's own order (``metrics.better``): feasible where the rival's is
    not, or both feasible and the lower U_total. A rival's infeasible plan
    never wins on its U_total (it may be cheap because it breaks a limit)."""
    ok, rival_ok = np.asarray(feasible, bool), np.asarray(rival_feasible, bool)
    below = np.asarray(u_total, float) < np.asarray(rival_u_total, float)
    return float(np.mean(ok & (~rival_ok | below)))


def key_spread(
    u_total: np.ndarray,
    feasible: np.ndarray,
    mfp_u_total: np.ndarray,
    mfp_feasible: np.ndarray,
) -> dict:
    """How much STG's plans depend on the PRNG key (or on another draw, such
    as ``OptimiserConfig.start_seed``), over one density.

    Args:
      u_total: (K, n) STG's U_total with each of K keys (or draws); feasible:
        (K, n) bool.
      mfp_u_total: (n,) MFP's U_total on the same scenarios; mfp_feasible:
        (n,) bool, whether MFP's plan is feasible.

    Returns: ``spread``, the median over scenarios of max - min U_total
    across keys (with its bootstrap interval), and ``max``, its largest
    scenario's; per key, the median U_total
    of the feasible plans, the share of scenarios below MFP's U_total
    (``below_mfp``, feasibility ignored) and the share better than MFP's
    plan (``better_than_mfp``, ``better_share``).
    """
    u = np.asarray(u_total, float)
    ok = np.asarray(feasible, bool)
    mfp = np.asarray(mfp_u_total, float)
    spread = u.max(0) - u.min(0)
    return dict(
        spread=median_ci(spread),
        max=float(np.max(spread)),
        median=[float(np.median(x[f])) if f.any() else None for x, f in zip(u, ok, strict=True)],
        below_mfp=[float(np.mean(x < mfp)) for x in u],
        better_than_mfp=[better_share(x, f, mfp, mfp_feasible) for x, f in zip(u, ok, strict=True)],
    )


def spread_markdown(values: list[int], per_density: dict, what: str = "Key") -> str:
    """The spread table of ``key_spread`` results per density, over the keys
    (``what``: "Key") or another draw of the plans ("Start-seed"), whose
    ``values`` head the table."""
    w = what.lower()
    lines = [
        f"| density | median spread of U_total over {w}s [95% CI] | max spread "
        f"| median U_total per {w} | U_total below MFP per {w} "
        f"| better than MFP per {w} (feasible first) |",
        "|---|---|---|---|---|---|",
    ]
    for density, r in per_density.items():
        med = ", ".join("-" if m is None else f"{m:.1f}" for m in r["median"])
        below = ", ".join(f"{b:.0%}" for b in r["below_mfp"])
        better = ", ".join(f"{b:.0%}" for b in r["better_than_mfp"])
        top = f"{r['max']:.1f}" if "max" in r else "-"  # reports before the max: "-"
        lines.append(f"| {density} | {_span(r['spread'])} | {top} | {med} | {below} | {better} |")
    return f"{what}s {', '.join(map(str, values))}.\n\n" + "\n".join(lines)
