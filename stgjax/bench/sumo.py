"""``python -m stgjax.bench.sumo``: the closed-loop benchmark in SUMO with reactive traffic.

For each density, the first ``--n`` scenarios of ``scenarios.traffic`` (seed
``--seed``, the first ``--pool`` of them) whose ego has road ahead for the whole
run (``--duration`` seconds at the speed limit, plus a horizon) are driven by
STG, MFP and SUMO's own SL2015 ego (``sumo_drive.drive``), in parallel worker
processes (one libsumo per process). Each run's scores are written to
``OUT/runs/`` as soon as it ends (atomically), so a crash loses only its own
run and a second invocation resumes where the first stopped. Writes
``OUT/closed_loop.json``, ``OUT/closed_loop.md``, box plots and one animated
GIF of an STG run per density.
"""

from __future__ import annotations

from stgjax import extras

extras.need("sumo", "python -m stgjax.bench.sumo")

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from stgjax.bench import cli, jobs
from stgjax.bench.loop_report import (
    BOX_METRICS,
    PLANNERS,
    box_values,
    markdown,
    paired_markdown,
    stress_markdown,
    summarize,
)
from stgjax.core import atomic, predict


@dataclasses.dataclass(frozen=True)
class Job:
    density: str
    index: int  # in the pool of ``n`` scenarios
    planner: str
    seed: int
    n: int
    duration: float
    execute: int
    replan_iters: int
    cache: str | None
    stress: str | None = None  # a ``cli.STRESS`` event, or None
    safety_margin: float = 0.0  # PlannerConfig.safety_margin [m] of every planner
    heading_max: float = 0.0  # PlannerConfig.heading_max [rad] of every planner (0: none)
    lateral_hold: float = (
        predict.LATERAL_HOLD
    )  # s, the actors' lateral speed held (sumo_drive.drive)

    @property
    def name(self) -> str:
        tail = f"-{self.stress}" if self.stress else ""
        return f"{self.density}-{self.index:03d}-{self.planner}{tail}"


def _one(job: Job, out: str, keep_trajectory: bool) -> dict:
    """Runs one closed-loop job in a worker; its JSON lands in OUT/runs."""
    import stgjax.scenarios
    from stgjax.worlds import scores, sumo_drive

    t0 = time.perf_counter()
    try:
        batch = stgjax.scenarios.traffic(
            job.density, job.n, seed=job.seed, cache_path=job.cache, progress=False
        )
        scenario = stgjax.index(batch, job.index)
        cc = sumo_drive.CosimConfig(job.duration, job.execute, job.replan_iters)
        cfg = cli.loop_config(job.safety_margin, job.heading_max)
        r = sumo_drive.drive(
            scenario, job.planner, cfg, cc, lateral_hold=job.lateral_hold,
            events=cli.stress_event(job.stress),
        )  # fmt: skip
        result = dict(dataclasses.asdict(job), **scores.score(r, scenario), ended=r.ended)
        result["events"] = list(r.events)
        result["replan_ms_median"] = float(np.median(r.replan_ms)) if r.replan_ms.size else None
        if keep_trajectory:
            nan_none = lambda x: np.where(np.isfinite(x), x, None).tolist()  # noqa: E731
            result["trajectory"] = dict(
                positions=r.positions.tolist(),
                actors=nan_none(r.actors),
                actor_size=r.actor_size.tolist(),
                actor_speed=nan_none(r.actor_speed),
                ego_speed=r.ego_speed.tolist(),
                replans=r.replans.tolist(),
                failsafe=r.failsafe.tolist(),
                plans=r.plans.tolist(),
                predicted=nan_none(r.predicted[:, ::5]),  # every 0.5 s of each prediction
            )
        result["error"] = None
    except Exception as err:  # one failed run is reported, the others go on
        result = dict(dataclasses.asdict(job), error=f"{type(err).__name__}: {err}")
    result["wall_s"] = time.perf_counter() - t0
    atomic.write_text(Path(out) / "runs" / f"{job.name}.json", json.dumps(result))
    return result


def long_enough(batch, duration: float, horizon_s: float = 5.0) -> list[int]:
    """Indices of the scenarios whose ego has road ahead for ``duration`` s
    at the speed limit, plus one horizon."""
    s_end = np.max(
        np.where(
            np.asarray(batch.reference_path.valid), np.asarray(batch.reference_path.s), -np.inf
        ),
        axis=1,
    )
    ahead = s_end - np.asarray(batch.ego[:, 0])
    need = (duration + horizon_s) * np.asarray(batch.limits.v_max)
    return np.flatnonzero(ahead >= need).tolist()


def _jobs(args: argparse.Namespace, densities: list[str]) -> list[Job]:
    """Every run of the benchmark; SUMO recordings are made here first (the
    workers read the cache)."""
    import stgjax.scenarios

    picked = {}
    for d in densities:
        pool = stgjax.scenarios.traffic(d, args.pool, seed=args.seed, cache_path=args.cache)
        picked[d] = long_enough(pool, args.duration)[: args.n]
        if len(picked[d]) < args.n:
            print(f"{d}: only {len(picked[d])} of {args.pool} scenarios have road for the run")
    kinds = cli.STRESS if args.stress else (None,)
    return [
        Job(d, i, p, args.seed, args.pool, args.duration, args.execute, args.replan_iters,
            args.cache, kind, args.safety_margin, args.heading_max, args.lateral_hold)
        for d in densities for i in picked[d] for kind in kinds for p in PLANNERS
    ]  # fmt: skip


def _figures(results, named, animated, densities, args, out) -> None:
    """Box plots of the scores and a GIF of each animated run."""
    import stgjax.scenarios
    from stgjax import viz

    plots = viz.box_plots(box_values(results, densities), metrics=BOX_METRICS)
    viz.save(plots, out / "closed_loop_boxplots.png")
    for d, name in animated.items():
        r = named.get(name)
        if r and not r.get("error") and "trajectory" in r:
            batch = stgjax.scenarios.traffic(d, args.pool, seed=args.seed, cache_path=args.cache)
            tail = f"_{r['stress']}" if r.get("stress") else ""
            viz.animate_run(r, stgjax.index(batch, r["index"]), out / f"closed_loop_{d}{tail}.gif")


def benchmark(args: argparse.Namespace) -> dict:
    """Runs every job (resuming from OUT/runs), then writes the report."""
    out = Path(args.out)
    t_start = time.perf_counter()
    densities = args.densities
    todo = _jobs(args, densities)
    animated = {}  # the first STG run per density (its first stress event with --stress)
    for j in todo:
        if j.planner == "STG":
            animated.setdefault(j.density, j.name)
    results = jobs.run_jobs(
        todo, jobs.finished(todo, out), _one, animated, args.workers, out, t_start
    )
    summary = summarize(results)
    wall = time.perf_counter() - t_start
    header = (
        f"# Closed loop in SUMO\n\n{len(densities)} densities x {args.n} scenarios (seed "
        f"{args.seed}; the first with road ahead for the whole run, out of {args.pool}) x "
        f"{args.duration:g} s, replanning every {args.execute} steps "
        f"({args.replan_iters} warm STG steps), the planners' safety margin "
        f"{args.safety_margin:g} m and heading bound {args.heading_max:g} rad; "
        f"{args.workers} worker processes; wall "
        f"{wall:.0f} s. Medians per run; collisions are counted over the base. Actors "
        "are predicted with their acceleration over the last 0.5 s held for 2 s and their "
        f"lateral speed over it held for {args.lateral_hold:g} s; \"inside a lead's safe "
        "distance\" is stgjax.core.safety's RSS distance."
    )
    if args.stress:
        header += (
            f" Stress runs: from {cli.STRESS_AT:g} s on, the ego's lead brakes at 8 m/s² to a stop "
            "(brake), or a car in the next lane cuts in 5-8 m ahead (cut_in)."
        )
    text = markdown(summary, header) + ("\n" + stress_markdown(results) if args.stress else "")
    text += "\n## STG against MFP, run by run\n\n" + paired_markdown(results)
    atomic.write_text(out / "closed_loop.md", text)
    slim = [{k: v for k, v in r.items() if k != "trajectory"} for r in results]
    report = {"config": vars(args), "wall_s": wall, "summary": summary, "runs": slim}
    atomic.write_text(out / "closed_loop.json", json.dumps(report, indent=1))
    if not args.no_figures:
        named = {j.name: r for j, r in zip(todo, results, strict=True)}
        _figures(results, named, animated, densities, args, out)
    print(text)
    print(
        f"wrote {out / 'closed_loop.md'}, {out / 'closed_loop.json'} and the figures; {wall:.0f} s"
    )
    return report


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    from stgjax.scenarios import DENSITIES, cache_dir

    ap = cli.parser("python -m stgjax.bench.sumo", __doc__)
    ap.add_argument("--n", type=int, default=20, help="scenarios per density")
    ap.add_argument(
        "--pool", type=int, default=100, help="scenarios per density to pick the --n from"
    )
    ap.add_argument("--seed", type=int, default=0, help="scenario seed")
    ap.add_argument("--cache", default=None, help=cli.CACHE_HELP)
    cli.add_loop_arguments(ap, duration=20.0, out="results/closed_loop")
    args = ap.parse_args(argv)
    cli.check_loop_arguments(ap, args, ("n", "pool"), DENSITIES)
    cli.check_writable(ap, [("--cache", cache_dir(args.cache))])
    return args


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    benchmark(parse(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
