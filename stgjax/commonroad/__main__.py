"""``python -m stgjax.commonroad FILE...``: plan CommonRoad scenarios and check
every plan with CommonRoad's own tools.

For each file and planner: the plan, its CommonRoad solution
(``DIR/<benchmark id>-<planner>.xml``, KS states of the BMW 320i, vehicle
type 2), stgjax's verdict and CommonRoad's (collision, kinematic
feasibility, road boundary). With ``--closed-loop`` also a closed loop
along the recording (``drive``): its executed trajectory as a solution
(``<benchmark id>-<planner>-closed.xml``), CommonRoad's verdicts on it and
its collisions, a recorded follower's from behind apart. Writes
``DIR/results.json`` (one record per plan, written as each ends,
atomically), ``DIR/results.md`` and one figure per scenario
(``DIR/<benchmark id>.png``: CommonRoad's renderer, the obstacles and every
trajectory); a file that fails to read or plan is reported and the others
go on.
"""

from __future__ import annotations

import os

os.environ.setdefault("PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION", "python")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from stgjax.bench import cli
from stgjax.commonroad import Problem, check, drive, plan, read, solution, verdict, write
from stgjax.commonroad.solve import PLANNERS, cartesian
from stgjax.core import atomic


def closed(file: Path, planner: str, out: Path, duration: float) -> tuple[dict, np.ndarray]:
    """The ``closed_loop`` part of a record, the drive along the recording,
    and the executed trajectory's (K, 2) Cartesian points."""
    scenario, problem = read(file, duration=duration)
    d = drive(scenario, problem, planner, duration=duration)
    name = f"{problem.benchmark_id}-{planner}-closed.xml"
    write(d.solution, out, name)
    run = d.run
    part = dict(
        steps=len(run.positions) - 1, ended=run.ended, solution=name, commonroad=d.commonroad,
        collisions=d.collisions, ego_caused=d.ego_caused, decisions=len(run.replans),
        failsafe=int(run.failsafe.sum()),
    )  # fmt: skip
    return part, cartesian(d.solution)


def one(file: Path, planner: str, out: Path, duration: float | None = None) -> tuple:
    """One (file, planner) record of ``results.json``, with ``duration`` [s]
    also its closed loop; and what the figure draws: the ``Problem`` and the
    trajectories' Cartesian points by name (None and {} after an error)."""
    t0 = time.perf_counter()
    record: dict = dict(file=str(file), planner=planner)
    problem, xy = None, {}
    try:
        scenario, problem = read(file)
        positions = plan(scenario, planner)
        name = f"{problem.benchmark_id}-{planner}.xml"
        sol = solution(positions, scenario, problem)
        write(sol, out, name)
        mine = verdict(positions, scenario)
        record.update(
            scenario=problem.benchmark_id, **mine, solution=name,
            commonroad=check(sol, problem), notes=list(problem.notes), error=None,
        )  # fmt: skip
        xy[planner] = cartesian(sol)
        if duration is not None:
            record["closed_loop"], xy[f"{planner} closed loop"] = closed(
                file, planner, out, duration
            )
    except Exception as err:  # one file's failure is reported, the others go on
        record.update(error=f"{type(err).__name__}: {err}")
    record["wall_s"] = time.perf_counter() - t0
    return record, problem, xy


def draw(problem: Problem, xy: dict[str, np.ndarray], out: Path) -> None:
    """``DIR/<benchmark id>.png``: a file's plans and closed loops drawn over
    the map by CommonRoad's renderer."""
    import matplotlib

    matplotlib.use("Agg")
    from stgjax.commonroad.draw import figure

    figure(problem, xy, out / f"{problem.benchmark_id}.png")


def agree(r: dict) -> bool | None:
    """Whether stgjax's "feasible" and CommonRoad's three checks agree."""
    if r.get("error"):
        return None
    return r["feasible"] == all(r["commonroad"].values())


def markdown(records: list[dict]) -> str:
    """The Markdown table of the records."""
    lines = [
        "| scenario | planner | stgjax feasible (why not) | CommonRoad collision-free "
        "| KS-feasible | on road | agree |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in records:
        if r.get("error"):
            lines.append(f"| {Path(r['file']).name} | {r['planner']} | error: {r['error']} |||||")
            continue
        c = r["commonroad"]
        mine = "yes" if r["feasible"] else f"no ({r['why']}, step {r['step']})"
        yes = lambda b: "yes" if b else "no"  # noqa: E731
        lines.append(
            f"| {r['scenario']} | {r['planner']} | {mine} | {yes(c['collision_free'])} "
            f"| {yes(c['kinematic'])} | {yes(c['on_road'])} | {yes(agree(r))} |"
        )
    done = [r for r in records if not r.get("error")]
    wrong = sum(r["feasible"] and not all(r["commonroad"].values()) for r in done)
    both = sum(r["feasible"] and all(r["commonroad"].values()) for r in done)
    lines += [
        "",
        f"Plans stgjax calls feasible that CommonRoad rejects: {wrong} of {len(done)}; "
        f"feasible by both: {both}.",
    ]
    loops = [r for r in done if "closed_loop" in r]
    if loops:
        lines += [
            "",
            "Closed loop along the recording (the executed trajectory, checked by CommonRoad):",
            "",
            "| scenario | planner | steps | ended | decisions (fail-safe) | collision-free "
            "| collisions from behind | ego-caused | KS-feasible | on road |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in loops:
            c = r["closed_loop"]
            yes = lambda b: "yes" if b else "no"  # noqa: E731
            behind = sum(x["behind"] for x in c["collisions"])
            lines.append(
                f"| {r['scenario']} | {r['planner']} | {c['steps']} | {c['ended']} "
                f"| {c['decisions']} ({c['failsafe']}) | {yes(c['commonroad']['collision_free'])} "
                f"| {behind} | {yes(c['ego_caused'])} | {yes(c['commonroad']['kinematic'])} "
                f"| {yes(c['commonroad']['on_road'])} |"
            )
    return "\n".join(lines) + "\n"


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = cli.parser("python -m stgjax.commonroad", __doc__)
    ap.add_argument("files", nargs="+", help="CommonRoad scenario files (.xml)")
    ap.add_argument("--planners", default="STG,MFP", help="comma list of STG, MFP")
    ap.add_argument("--out", default="results/commonroad", help="solutions and results folder")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument(
        "--closed-loop", type=float, default=None, metavar="SECONDS",
        help="also drive each recording in closed loop for up to SECONDS (replanning every 0.5 s)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    args.planners = list(dict.fromkeys(p.strip() for p in args.planners.split(",") if p.strip()))
    if not args.planners or any(p not in PLANNERS for p in args.planners):
        ap.error(f"--planners {','.join(args.planners)!r}: use some of {', '.join(PLANNERS)}")
    for f in args.files:
        if not Path(f).is_file():
            ap.error(f"{f}: no such file; give CommonRoad .xml scenario files")
    cli.check_writable(ap, [("--out", Path(args.out))])
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    out = Path(args.out)
    records = []
    for f in args.files:
        problem, drawn = None, {}
        for p in args.planners:
            r, problem_p, xy = one(Path(f), p, out, args.closed_loop)
            records.append(r)
            problem, drawn = problem or problem_p, {**drawn, **xy}
            status = r["error"] or f"stgjax {r['feasible']}, CommonRoad {r['commonroad']}"
            print(f"{Path(f).name} {p}: {status}", flush=True)
            atomic.write_text(out / "results.json", json.dumps(records, indent=1))
        if drawn and not args.no_figures:
            draw(problem, drawn, out)
    text = markdown(records)
    atomic.write_text(out / "results.md", text)
    print(text)
    print(f"wrote {out / 'results.json'}, {out / 'results.md'} and the solutions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
