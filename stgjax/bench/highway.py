"""``python -m stgjax.bench.highway``: the closed-loop benchmark in highway-env.

For each density and each of ``--seeds`` seeds (0, 1, ...) of highway-v0,
STG, MFP and highway-env's own IDM/MOBIL ego drive ``--duration`` seconds
(``highway.drive``) in worker processes, scored as the SUMO benchmark scores
its runs (``scores.score``: collisions, time inside a lead's safe distance, min
TTC, progress, discomfort, conflicts, fail-safe decisions). Each run's scores
land in ``OUT/runs/`` as it ends (atomically; a second invocation resumes);
writes ``OUT/highway.json``, ``OUT/highway.md`` and box plots.

Needs the ``highway`` extra: ``pip install -e ".[highway]"``.
"""

from __future__ import annotations

from stgjax import extras

extras.need("highway", "python -m stgjax.bench.highway")

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from stgjax.bench import cli, jobs
from stgjax.bench.loop_report import BOX_METRICS, box_values, markdown, stress_markdown, summarize
from stgjax.core import atomic, predict


@dataclasses.dataclass(frozen=True)
class Job:
    """One closed-loop run of the benchmark (what its JSON records)."""

    density: str
    seed: int
    planner: str
    duration: float
    execute: int
    replan_iters: int
    safety_margin: float = 0.0  # PlannerConfig.safety_margin [m] of STG and MFP
    heading_max: float = 0.0  # PlannerConfig.heading_max [rad] of STG and MFP (0: none)
    lateral_hold: float = predict.LATERAL_HOLD  # s, the actors' lateral speed held (highway.drive)
    stress: str | None = None  # a ``cli.STRESS`` event, or None

    @property
    def name(self) -> str:
        tail = f"-{self.stress}" if self.stress else ""
        return f"{self.density}-{self.seed:03d}-{self.planner}{tail}"


def _plain(value):
    """A JSON value of an event's field (numpy scalars as Python numbers)."""
    return value.item() if isinstance(value, np.generic) else value


def _one(job: Job, out: str, keep_trajectory: bool = False) -> dict:
    """Runs one job in a worker; its JSON lands in OUT/base."""
    from stgjax.worlds import highway, scores

    del keep_trajectory  # no animations here
    t0 = time.perf_counter()
    try:
        cfg = cli.loop_config(job.safety_margin, job.heading_max)
        r, scene = highway.drive(
            job.density, job.seed, job.planner, cfg, duration=job.duration,
            execute=job.execute, replan_iters=job.replan_iters, lateral_hold=job.lateral_hold,
            events=cli.stress_event(job.stress),
        )  # fmt: skip
        result = dict(dataclasses.asdict(job), **scores.score(r, scene), ended=r.ended)
        result["index"] = job.seed
        result["events"] = [{k: _plain(v) for k, v in e.items()} for e in r.events]
        result["replan_ms_median"] = float(np.median(r.replan_ms)) if r.replan_ms.size else None
        result["error"] = None
    except Exception as err:  # one failed run is reported, the others go on
        result = dict(dataclasses.asdict(job), error=f"{type(err).__name__}: {err}")
    result["wall_s"] = time.perf_counter() - t0
    atomic.write_text(Path(out) / "runs" / f"{job.name}.json", json.dumps(result))
    return result


def benchmark(args: argparse.Namespace) -> dict:
    """Runs every job (resuming from OUT/runs), then writes the report."""
    from stgjax import viz
    from stgjax.worlds import highway

    out = Path(args.out)
    t_start = time.perf_counter()
    densities = args.densities
    kinds = cli.STRESS if args.stress else (None,)
    todo = [
        Job(
            d, s, p, args.duration, args.execute, args.replan_iters, args.safety_margin,
            args.heading_max, args.lateral_hold, kind,
        )
        for d in densities for s in range(args.seeds) for kind in kinds for p in highway.PLANNERS
    ]  # fmt: skip
    results = jobs.run_jobs(todo, jobs.finished(todo, out), _one, {}, args.workers, out, t_start)
    summary = summarize(results)
    wall = time.perf_counter() - t_start
    header = (
        f"# Closed loop in highway-env\n\n{len(densities)} densities x {args.seeds} seeds of "
        f"highway-v0 (3 lanes, 10 Hz) x {args.duration:g} s, replanning every {args.execute} "
        f"steps ({args.replan_iters} warm STG steps), the planners' safety margin "
        f"{args.safety_margin:g} m and heading bound {args.heading_max:g} rad; IDM is "
        "highway-env's own IDM/MOBIL ego; "
        f"{args.workers} worker processes; wall {wall:.0f} s. Medians per run; collisions are "
        "counted over the runs (simulator: highway-env's crash). Actors are predicted with "
        "their acceleration over the last 0.5 s held for 2 s and their lateral speed over it "
        f"held for {args.lateral_hold:g} s."
    )
    text = markdown(summary, header, planners=highway.PLANNERS)
    if args.stress:
        text += "\n" + stress_markdown(results, planners=highway.PLANNERS)
    atomic.write_text(out / "highway.md", text)
    report = {"config": vars(args), "wall_s": wall, "summary": summary, "runs": results}
    atomic.write_text(out / "highway.json", json.dumps(report, indent=1))
    if not args.no_figures:
        plots = viz.box_plots(box_values(results, densities, highway.PLANNERS), BOX_METRICS)
        viz.save(plots, out / "highway_boxplots.png")
    print(text)
    print(f"wrote {out / 'highway.md'}, {out / 'highway.json'} and the box plots; {wall:.0f} s")
    return report


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    from stgjax.worlds import highway

    ap = cli.parser("python -m stgjax.bench.highway", __doc__)
    ap.add_argument("--seeds", type=int, default=5, help="highway-v0 seeds 0..N-1 per density")
    cli.add_loop_arguments(ap, duration=30.0, out="results/highway")
    args = ap.parse_args(argv)
    cli.check_loop_arguments(ap, args, ("seeds",), highway.DENSITIES)
    try:
        import highway_env  # noqa: F401
    except ImportError:
        ap.error('highway-env is not installed: pip install -e ".[highway]"')
    return args


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    benchmark(parse(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
