"""``python -m stgjax.cosim_bench``: the closed-loop benchmark in SUMO with reactive traffic.

For each density, the first ``--n`` scenarios of ``scenarios.traffic`` (seed
``--seed``, the first ``--pool`` of them) whose ego has road ahead for the whole
run (``--duration`` seconds at the speed limit, plus a horizon) are driven by
STG, MFP and SUMO's own SL2015 ego (``cosim.run``), in parallel worker processes (one libsumo per
process). Each run's scores are written to ``OUT/runs/`` as soon as it ends
(atomically), so a crash loses only its own run and a second invocation
resumes where the first stopped. Writes ``OUT/closed_loop.json``,
``OUT/closed_loop.md``, box plots and one animated GIF of an STG run per
density.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

from stgjax import atomic, control, predict
from stgjax.config import PlannerConfig
from stgjax.cosim_report import (
    BOX_METRICS,
    PLANNERS,
    box_values,
    markdown,
    paired_markdown,
    stress_markdown,
    summarize,
)

STRESS = ("brake", "cut_in")
STRESS_AT = 5.0  # s into the run: the events are armed from then on


def stress_event(kind: str | None):
    """The scripted event of a stress run: a lead braking at 8 m/s^2 to a stop,
    or a car cutting in 5-8 m ahead of the ego; () for a plain run."""
    from stgjax import cosim

    if kind is None:
        return ()
    return (cosim.Event(time=STRESS_AT, kind=kind, decel=8.0, speed=0.0, gap=(5.0, 8.0)),)


# the closed loop's settings: control.closed_loop_config's margin and heading bound
CLOSED_LOOP_MARGIN = control.CLOSED_LOOP_MARGIN
CLOSED_LOOP_HEADING = PlannerConfig().heading_max


def loop_config(safety_margin: float, heading_max: float):
    """The planners' ``PlannerConfig`` of a closed-loop job:
    ``control.closed_loop_config`` with the margin [m] and the heading bound
    [rad] (0: none) of ``add_loop_arguments``."""
    return control.closed_loop_config(safety_margin=safety_margin, heading_max=heading_max or None)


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
    stress: str | None = None  # a ``STRESS`` event, or None
    safety_margin: float = 0.0  # PlannerConfig.safety_margin [m] of every planner
    heading_max: float = 0.0  # PlannerConfig.heading_max [rad] of every planner (0: none)
    lateral_hold: float = predict.LATERAL_HOLD  # s, the actors' lateral speed held (cosim.run)

    @property
    def name(self) -> str:
        tail = f"-{self.stress}" if self.stress else ""
        return f"{self.density}-{self.index:03d}-{self.planner}{tail}"


def _init_worker() -> None:
    """A worker: ends with its parent (a killed bench leaves no worker or SUMO
    behind), JAX on the CPU, no display."""
    from stgjax.scenarios import simulate

    simulate.exit_with_parent()
    os.environ.setdefault("MPLBACKEND", "Agg")
    import jax

    jax.config.update("jax_platforms", "cpu")


def _one(job: Job, out: str, keep_trajectory: bool) -> dict:
    """Runs one closed-loop job in a worker; its JSON lands in OUT/runs."""
    import stgjax
    from stgjax import cosim, runs

    t0 = time.perf_counter()
    try:
        batch = stgjax.scenarios.traffic(
            job.density, job.n, seed=job.seed, cache_path=job.cache, progress=False
        )
        scenario = stgjax.index(batch, job.index)
        cc = cosim.CosimConfig(job.duration, job.execute, job.replan_iters)
        cfg = loop_config(job.safety_margin, job.heading_max)
        r = cosim.run(
            scenario, job.planner, cfg, cc, lateral_hold=job.lateral_hold,
            events=stress_event(job.stress),
        )  # fmt: skip
        result = dict(dataclasses.asdict(job), **runs.score(r, scenario), ended=r.ended)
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
    import stgjax

    picked = {}
    for d in densities:
        pool = stgjax.scenarios.traffic(d, args.pool, seed=args.seed, cache_path=args.cache)
        picked[d] = long_enough(pool, args.duration)[: args.n]
        if len(picked[d]) < args.n:
            print(f"{d}: only {len(picked[d])} of {args.pool} scenarios have road for the run")
    kinds = STRESS if args.stress else (None,)
    return [
        Job(d, i, p, args.seed, args.pool, args.duration, args.execute, args.replan_iters,
            args.cache, kind, args.safety_margin, args.heading_max, args.lateral_hold)
        for d in densities for i in picked[d] for kind in kinds for p in PLANNERS
    ]  # fmt: skip


def finished(jobs: list, out: Path) -> dict[str, dict]:
    """The runs of ``jobs`` that an earlier invocation wrote to OUT/runs."""
    done = {}
    for j in jobs:
        f = out / "runs" / f"{j.name}.json"
        if f.exists():
            try:
                stored = json.loads(f.read_text())
            except json.JSONDecodeError:
                continue
            if all(stored.get(k) == v for k, v in dataclasses.asdict(j).items()):
                done[j.name] = stored
    return done


def run_jobs(jobs, done, one, animated, workers: int, out: Path, t_start: float) -> list[dict]:
    """Runs the jobs not ``done`` in ``workers`` processes, ``one(job, out,
    keep_trajectory)`` each (the jobs named in ``animated`` keep their
    trajectory); a pool whose worker died is restarted once, and a run still
    missing is reported, not lost. Returns the results in the jobs' order."""
    todo = [j for j in jobs if j.name not in done]
    print(
        f"{len(jobs)} runs ({len(done)} already in {out / 'runs'}), {workers} workers",
        flush=True,
    )
    ctx = multiprocessing.get_context("spawn")
    tries = 0
    while todo and tries < 2:
        tries += 1
        try:
            with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
                futures = {
                    pool.submit(one, j, str(out), j.name in animated.values()): j for j in todo
                }
                for fut in cf.as_completed(futures):
                    r = fut.result()
                    done[futures[fut].name] = r
                    status = (
                        r["error"] or f"progress {r['progress']:.0f} m, collision {r['collision']}"
                    )
                    print(
                        f"[{time.perf_counter() - t_start:6.1f} s] {futures[fut].name}: {status}",
                        flush=True,
                    )
        except cf.process.BrokenProcessPool as err:
            print(f"a worker died ({err}); restarting the pool for the remaining runs", flush=True)
        todo = [j for j in jobs if j.name not in done]
    for j in todo:
        done[j.name] = dict(dataclasses.asdict(j), error="the worker running it died")
    return [done[j.name] for j in jobs]


def _figures(results, named, animated, densities, args, out) -> None:
    """Box plots of the scores and a GIF of each animated run."""
    import stgjax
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
    densities = [d.strip() for d in args.densities.split(",") if d.strip()]
    jobs = _jobs(args, densities)
    animated = {}  # the first STG run per density (its first stress event with --stress)
    for j in jobs:
        if j.planner == "STG":
            animated.setdefault(j.density, j.name)
    results = run_jobs(jobs, finished(jobs, out), _one, animated, args.workers, out, t_start)
    summary = summarize(results)
    wall = time.perf_counter() - t_start
    header = (
        f"# Closed loop in SUMO\n\n{len(densities)} densities x {args.n} scenarios (seed "
        f"{args.seed}; the first with road ahead for the whole run, out of {args.pool}) x "
        f"{args.duration:g} s, replanning every {args.execute} steps "
        f"({args.replan_iters} warm STG steps), the planners' safety margin "
        f"{args.safety_margin:g} m and heading bound {args.heading_max:g} rad; "
        f"{args.workers} worker processes; wall "
        f"{wall:.0f} s. Medians per run; collisions are counted over the runs. Actors "
        "are predicted with their acceleration over the last 0.5 s held for 2 s and their "
        f"lateral speed over it held for {args.lateral_hold:g} s; \"inside a lead's safe "
        "distance\" is stgjax.safety's RSS distance."
    )
    if args.stress:
        header += (
            f" Stress runs: from {STRESS_AT:g} s on, the ego's lead brakes at 8 m/s² to a stop "
            "(brake), or a car in the next lane cuts in 5-8 m ahead (cut_in)."
        )
    text = markdown(summary, header) + ("\n" + stress_markdown(results) if args.stress else "")
    text += "\n## STG against MFP, run by run\n\n" + paired_markdown(results)
    atomic.write_text(out / "closed_loop.md", text)
    slim = [{k: v for k, v in r.items() if k != "trajectory"} for r in results]
    report = {"config": vars(args), "wall_s": wall, "summary": summary, "runs": slim}
    atomic.write_text(out / "closed_loop.json", json.dumps(report, indent=1))
    if not args.no_figures:
        named = {j.name: r for j, r in zip(jobs, results, strict=True)}
        _figures(results, named, animated, densities, args, out)
    print(text)
    print(
        f"wrote {out / 'closed_loop.md'}, {out / 'closed_loop.json'} and the figures; {wall:.0f} s"
    )
    return report


def add_loop_arguments(ap: argparse.ArgumentParser, duration: float, out: str) -> None:
    """The closed-loop benchmarks' shared flags: duration, execute, replan
    iterations, workers, out, safety margin, heading bound, lateral hold."""
    ap.add_argument("--duration", type=float, default=duration, help="simulated seconds per run")
    ap.add_argument("--execute", type=int, default=5, help="plan steps executed per replan")
    ap.add_argument("--replan-iters", type=int, default=5, help="warm STG optimiser steps")
    ap.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 2), help="processes")
    ap.add_argument("--out", default=out, help="report folder")
    ap.add_argument(
        "--safety-margin",
        type=float,
        default=CLOSED_LOOP_MARGIN,
        help="PlannerConfig.safety_margin of every planner [m]: the planner keeps it beyond "
        "the safe distance (tuned on SUMO seed 5; 0: the plain rule)",
    )
    ap.add_argument(
        "--heading-max",
        type=float,
        default=CLOSED_LOOP_HEADING,
        help="PlannerConfig.heading_max of every planner [rad]: |d_dot| <= s_dot tan(it) "
        "(0: no bound)",
    )
    ap.add_argument(
        "--lateral-hold",
        type=float,
        default=predict.LATERAL_HOLD,
        help="how long the prediction holds an actor's lateral speed [s] (0: actors keep their d)",
    )


def check_loop_arguments(ap: argparse.ArgumentParser, args, counts: tuple[str, ...]) -> None:
    """Names a shared flag (or one of ``counts``) out of range."""
    for flag in (*counts, "execute", "replan_iters", "workers"):
        if getattr(args, flag) <= 0:
            ap.error(f"--{flag.replace('_', '-')} must be positive")
    if not (np.isfinite(args.duration) and args.duration > 0):
        ap.error("--duration must be a positive, finite number of seconds")
    if args.execute > 50:
        ap.error("--execute must be at most the horizon (50 steps)")
    if not (np.isfinite(args.safety_margin) and args.safety_margin >= 0):
        ap.error("--safety-margin must be a finite number of metres >= 0")
    if not 0 <= args.heading_max < np.pi / 2:
        ap.error("--heading-max must be in [0, pi/2) rad (0: no bound)")
    if not (np.isfinite(args.lateral_hold) and args.lateral_hold >= 0):
        ap.error("--lateral-hold must be a finite number of seconds >= 0 (0: actors keep their d)")


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    from stgjax.scenarios import DENSITIES

    ap = argparse.ArgumentParser(
        prog="python -m stgjax.cosim_bench",
        description=__doc__.splitlines()[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--densities", default="low,medium,high", help="comma list")
    ap.add_argument("--n", type=int, default=20, help="scenarios per density")
    ap.add_argument(
        "--pool", type=int, default=100, help="scenarios per density to pick the --n from"
    )
    ap.add_argument("--seed", type=int, default=0, help="scenario seed")
    add_loop_arguments(ap, duration=20.0, out="results/closed_loop")
    ap.add_argument(
        "--cache", default=None, help="scenario cache (None: $STGJAX_CACHE or ~/.cache/stgjax)"
    )
    ap.add_argument("--no-figures", action="store_true", help="skip the box plots and GIFs")
    ap.add_argument(
        "--stress",
        action="store_true",
        help="stress runs instead: a lead braking at 8 m/s² to a stop, a cut-in at 5-8 m",
    )
    args = ap.parse_args(argv)
    if not any(d.strip() for d in args.densities.split(",")):
        ap.error(f"--densities: give at least one of {', '.join(DENSITIES)}")
    for d in args.densities.split(","):
        if d.strip() and d.strip() not in DENSITIES:
            ap.error(f"--densities: unknown density {d!r}; use {', '.join(DENSITIES)}")
    check_loop_arguments(ap, args, ("n", "pool"))
    from stgjax.scenarios import cache_dir

    for flag, folder in (("--out", Path(args.out)), ("--cache", cache_dir(args.cache))):
        if problem := atomic.unwritable(folder):
            ap.error(f"{flag}: cannot write to {folder} ({problem}); pass a writable folder")
    return args


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    benchmark(parse(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
