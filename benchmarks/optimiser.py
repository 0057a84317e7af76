"""Does the online optimisation optimise? K, comfort and jerk studies on tuning scenarios.

    python benchmarks/optimiser.py [--seed 100] [--n 30] [--study iters,comfort] [--draws 0,1,2]

On SUMO scenarios of a tuning seed (never the benchmark's seed 0), per
density: the median U_total (eq. 21) of STG's plans, the share of scenarios
where STG's plan is better than MFP's (feasible first, then the lower
U_total: ``stats.better_share``; with ``--draws`` its range over the draws,
and the median per-scenario spread of U_total over the draws: draw k plans
with ``OptimiserConfig.start_seed = k`` and the PRNG key k, one compile
each), median risk, discomfort and distance of the feasible plans (the
first draw's), the optimiser steps used (early stop), the median step of the
returned iterate, and seconds per plan (steady state, the least of
``--rounds`` calls, the batch split over 2 host devices unless XLA_FLAGS says
otherwise).
``--study iters`` varies K with early stopping off; ``lane`` the weight of
the lane-keeping term (``PlannerConfig.lane_weight``); ``comfort`` compares the
comfort choices (the comfort term's weight, hard jerk bounds); ``starts`` one
to four starts; ``pull`` the start pulled toward MFP's plan
(``OptimiserConfig.pull``) against random starts; ``time`` the default against
two starts without the MFP start (the paired time ratio); ``converge`` more
steps per start (the spread over the draws against the time); ``stop`` the
early stop's patience and tolerance; ``lr`` Adam's learning rate (steps used
against plan quality); ``model`` the network's size (``MODELS``); ``refine``
the position-space refinement's own price on jerk
(``OptimiserConfig.polish_comfort``) and no refinement.
Prints a Markdown table per study. ``--reference`` adds each row's gap to the
bench's reference (``stgjax.bench.plan.reference_u``); ``--reference-floor``
first prints that reference's own gap, and a second one's (start seeds 5-8),
to the best of both: a gap the reference itself does not meet is no target
for the default (``--study ''`` prints only that)."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import studies  # noqa: E402  (benchmarks/studies.py, beside this script)

DENSITIES = ("low", "medium", "high")


def scenarios(seed: int, n: int):
    import stgjax.scenarios

    return {d: stgjax.scenarios.traffic(d, n, seed=seed, progress=False) for d in DENSITIES}


def mfp_scores(batches, cfg):
    from stgjax import evaluate
    from stgjax.baselines import mfp_plan_batch
    from stgjax.core import potentials

    out = {}
    for d, b in batches.items():
        m = mfp_plan_batch(b, cfg)
        ev = jax.vmap(evaluate, in_axes=(0, 0, None))(m.positions, b, cfg)
        u = jax.vmap(potentials.u_total, in_axes=(0, 0, None))(m.positions, b, cfg)
        out[d] = dict(u=np.asarray(u), ok=np.asarray(ev.feasible & m.found), ev=ev)
    return out


def plans(cfg, batches, key):
    """{density: (u (n,), feasible (n,))} of ``cfg``'s plans with ``key``."""
    import stgjax.scenarios
    from stgjax.core import parallel, potentials

    out = {}
    for d, b in batches.items():
        p = parallel.plan_batch(b, cfg, key)
        ev = jax.vmap(stgjax.evaluate, in_axes=(0, 0, None))(p.positions, b, cfg)
        u = jax.vmap(potentials.u_total, in_axes=(0, 0, None))(p.positions, b, cfg)
        out[d] = (np.asarray(u), np.asarray(ev.feasible))
    return out


SECOND_DRAWS = (5, 6, 7, 8)  # --reference-floor: a second reference, none of the bench's draws


def reference(batches, base, draws=None):
    """{density: (n,)} the lowest feasible U_total (inf: none) of the bench's
    reference (``bench_plan.reference_config``: about 10x the default's
    compute) from each start seed of ``draws`` (default
    ``bench_plan.REFERENCE_DRAWS``)."""
    from stgjax.bench import plan as bench_plan

    best = {d: np.full(b.ego.shape[0], np.inf) for d, b in batches.items()}
    for k in bench_plan.REFERENCE_DRAWS if draws is None else draws:
        cfg = bench_plan.reference_config(base, k)
        for d, (u, ok) in plans(cfg, batches, jax.random.key(k)).items():
            best[d] = np.minimum(best[d], np.where(ok, u, np.inf))
    return best


def reference_path(base, seed: int, n: int, draws=None) -> Path:
    """``results/`` file of the reference of (seed, n, draws) planned with ``base``:
    named by a hash of the config, so a changed objective or start computes anew."""
    tag = "" if draws is None else "-draws" + "-".join(map(str, draws))
    config = hashlib.sha256(repr(base).encode()).hexdigest()[:10]
    return Path("results") / f"reference-seed{seed}-n{n}{tag}-{config}.npz"


def cached_reference(batches, base, seed: int, n: int, draws=None):
    """``reference``, computed once per (seed, n, draws, config) and kept in ``results/``."""
    path = reference_path(base, seed, n, draws)
    if path.exists():
        with np.load(path) as z:
            return {d: z[d] for d in DENSITIES}
    from stgjax.core import atomic

    ref = reference(batches, base, draws)
    with atomic.replacing(path) as tmp:  # never a half-written cache
        np.savez(tmp, **ref)
    return ref


def floor_lines(first, second) -> list[str]:
    """The gap of each reference to the best of both, per density: how far a
    reference itself is from the best plan found (the gap's noise floor)."""
    out = []
    for d in first:
        best = np.minimum(first[d], second[d])
        a, b = (gap_cells(r, np.isfinite(r), best) for r in (first[d], second[d]))
        out.append(f"- {d}: the reference {a}; the second reference {b}")
    return out


def gap_cells(u, ok, ref) -> str:
    """'median / p90 / max' of ``bench_plan.gap``."""
    from stgjax.bench import plan as bench_plan

    g = bench_plan.gap_summary(bench_plan.gap(u, ok, ref))
    return f"{g['median']:.2f} / {g['p90']:.2f} / {g['max']:.1f}"


def row(label: str, cfg, batches, mfp, draws, rounds: int = 1, ref=None, keep=None) -> list[str]:
    import stgjax.scenarios
    from stgjax.bench import stats
    from stgjax.core import objective, parallel, potentials

    per = {d: dict(u=[], ok=[]) for d in batches}
    cells, wall, n = [], 0.0, 0
    extra = {"steps": [], "best": [], "feasible": 0, "offset": []}
    for i, k in enumerate(draws):
        drawn = cfg.replace(optimiser=dataclasses.replace(cfg.optimiser, start_seed=k))
        key, compiled = jax.random.key(k), None
        for d, b in batches.items():
            fn, args, finish = parallel.prepare(b, drawn, key, None, "map")
            compiled = compiled or fn.lower(*args).compile()  # same shapes for every density
            walls = []
            for _ in range(rounds):  # the least of the rounds: the machine's noise only adds
                t0 = time.perf_counter()
                plans = jax.block_until_ready(finish(compiled(*args)))
                walls.append(time.perf_counter() - t0)
            wall += min(walls)
            n += b.ego.shape[0]
            ev = jax.vmap(stgjax.evaluate, in_axes=(0, 0, None))(plans.positions, b, cfg)
            u = jax.vmap(potentials.u_total, in_axes=(0, 0, None))(plans.positions, b, cfg)
            per[d]["u"].append(np.asarray(u))
            per[d]["ok"].append(np.asarray(ev.feasible))
            extra["feasible"] += int(np.sum(ev.feasible))
            extra["steps"] += np.asarray(plans.steps).tolist()
            extra["best"] += np.asarray(plans.best_iter).tolist()
            if i == 0:  # the first draw's plans for the medians
                ok = np.asarray(ev.feasible)
                off = jax.vmap(objective.lane_offset)(plans.positions[:, 1:, 1], b)
                extra["offset"] += np.asarray(off.mean(axis=1)).tolist()
                risk, disc, dist = (
                    np.median(np.asarray(x)[ok]) for x in (ev.risk, ev.discomfort, ev.distance)
                )
                cells.append(f"{risk:.2f} / {disc:.2f} / {dist:.1f}")
    u_s, wins, spreads, gaps = [], [], [], []
    for d in batches:
        u, ok = np.stack(per[d]["u"]), np.stack(per[d]["ok"])
        u_s.append(np.median(u[0][ok[0]]))
        better = [
            stats.better_share(x, f, mfp[d]["u"], mfp[d]["ok"]) for x, f in zip(u, ok, strict=True)
        ]
        wins.append(f"{min(better):.0%}" + (f"-{max(better):.0%}" if len(draws) > 1 else ""))
        spread = u.max(0) - u.min(0)
        spreads.append(
            f"{np.median(spread):.2f} (max {spread.max():.1f})" if len(draws) > 1 else "-"
        )
        if ref is not None:
            gaps.append(gap_cells(u[0], ok[0], ref[d]))
        if keep is not None:  # the first draw's U_total, for a spread across rows
            keep.setdefault(d, []).append(u[0])
    return [
        label,
        f"{extra['feasible']}/{n}",
        " / ".join(f"{x:.1f}" for x in u_s),
        " / ".join(wins),
        " / ".join(spreads),
        *cells,
        f"{np.median(extra['offset']):.2f}",
        f"{np.mean(extra['steps']):.1f} / {np.median(extra['steps']):.0f}",
        f"{np.median(extra['best']):.0f}",
        f"{wall / n:.3f}",
        *(["; ".join(gaps)] if ref is not None else []),
    ]


HEADER = (
    "| choice | STG feasible | median U_total (low / medium / high) | STG better than MFP "
    "(feasible first; range over draws) | U_total spread over draws (median) "
    "| low: risk / discomfort / distance | medium | high "
    "| lane offset [m] (median of the plans' means) | steps used (mean / median) "
    "| best_iter (median) | s per plan |"
)
GAP_HEADER = " U_total gap to the reference (median / p90 / max; low; medium; high) |"


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--seed", type=int, default=100, help="tuning seed (not the bench's 0)")
    ap.add_argument("--n", type=int, default=30, help="scenarios per density")
    ap.add_argument("--study", default="iters,comfort")
    ap.add_argument(
        "--draws", default="",
        help="comma list: draw k plans with start_seed k and PRNG key k (default: the seed alone)",
    )  # fmt: skip
    ap.add_argument(
        "--rounds", type=int, default=1, help="timed calls per batch; s per plan is the least"
    )
    ap.add_argument(
        "--reference", action="store_true",
        help="add the gap to a reference with ~10x the compute (K = 150, no early stop, 4 draws)",
    )  # fmt: skip
    ap.add_argument(
        "--weights", default=None,
        help="the trained start's file (None: shipped); --study weights: a comma list",
    )  # fmt: skip
    ap.add_argument(
        "--programs", default="1:15:5",
        help="--study weights: starts:K:patience of each row, comma list (e.g. 1:15:5,2:15:5)",
    )  # fmt: skip
    ap.add_argument(
        "--reference-floor", action="store_true",
        help="the gap of the reference itself (implies --reference) to a second one (start "
        "seeds 5-8): the gap's noise floor",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds {args.rounds}: give at least 1 timed call per batch")
    return args


def main(argv: list[str] | None = None) -> int:
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        jax.config.update("jax_num_cpu_devices", 2)
    import stgjax.scenarios
    from stgjax.bench import plan as bench_plan

    args = parse(argv)
    if args.seed == 0:
        print("note: seed 0 is the benchmark's seed; tune on another", file=sys.stderr)
    base = stgjax.PlannerConfig()
    files = (args.weights or "").split(",")
    base = base.replace(optimiser=dataclasses.replace(base.optimiser, weights=files[0] or None))
    batches = scenarios(args.seed, args.n)
    ref = None
    if args.reference or args.reference_floor:
        ref = cached_reference(batches, base, args.seed, args.n)
    if args.reference_floor:
        second = cached_reference(batches, base, args.seed, args.n, SECOND_DRAWS)
        print(
            f"U_total gap (median / p90 / max) of the reference (start seeds "
            f"{','.join(map(str, bench_plan.REFERENCE_DRAWS))}) and of a second one (start "
            f"seeds {','.join(map(str, SECOND_DRAWS))}) to the best of both:"
        )
        print("\n".join(floor_lines(ref, second)) + "\n")
    mfp = mfp_scores(batches, base)
    draws = [int(k) for k in args.draws.split(",") if k.strip()] or [args.seed]
    mu = [np.median(mfp[d]["u"][mfp[d]["ok"]]) for d in DENSITIES]
    print(f"seed {args.seed}, {args.n} scenarios per density, {jax.device_count()} devices")
    print(f"MFP median U_total (low / medium / high): {' / '.join(f'{x:.1f}' for x in mu)}")
    cells = []
    for d in DENSITIES:
        ev = mfp[d]["ev"]
        ok = mfp[d]["ok"]
        cells.append(
            f"{np.median(ev.risk[ok]):.2f} / {np.median(ev.discomfort[ok]):.2f} / "
            f"{np.median(ev.distance[ok]):.1f}"
        )
    print(f"MFP risk / discomfort / distance (low, medium, high): {'; '.join(cells)}\n")
    table = studies.studies(base, files, args.programs)
    header = HEADER + (GAP_HEADER if ref is not None else "")
    for name in filter(None, args.study.split(",")):  # --study '': no study
        print(f"### {name}\n\n{header}\n|{'---|' * (12 + (ref is not None))}")
        kept: dict = {}
        for label, cfg in table[name]:
            cells = row(label, cfg, batches, mfp, draws, args.rounds, ref, kept)
            print("| " + " | ".join(cells) + " |", flush=True)
        if name == "weights" and len(files) > 1:  # one program, several trainings
            print("\nU_total spread across the weights files, per scenario (median / max):")
            for d, us in kept.items():
                spread = np.ptp(np.stack(us[:: len(us) // len(files)]), axis=0)
                print(f"- {d}: {np.median(spread):.2f} / {spread.max():.1f}")
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
