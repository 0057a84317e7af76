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

from stgjax import atomic

PLANNERS = ("STG", "MFP", "SL2015")
COLUMNS = (  # (metric, header, digits); nuPlan's name in brackets where it means the same
    ("collision_sumo", "collisions (SUMO)", None),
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
    ("failsafes", "fail-safe replans", 1),
    ("emergency_steps", "emergency steps", 1),
    ("conflicts", "prediction conflicts", 1),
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
    from stgjax import cosim

    t0 = time.perf_counter()
    try:
        batch = stgjax.scenarios.traffic(
            job.density, job.n, seed=job.seed, cache_path=job.cache, progress=False
        )
        scenario = stgjax.index(batch, job.index)
        cc = cosim.CosimConfig(job.duration, job.execute, job.replan_iters)
        r = cosim.run(scenario, job.planner, cc=cc, events=stress_event(job.stress))
        result = dict(dataclasses.asdict(job), **cosim.score(r, scenario), ended=r.ended)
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
                values = np.asarray([r[metric] for r in ok], float)
                if metric.startswith("collision"):
                    row[metric] = int(values.sum())
                else:
                    row[metric] = float(np.median(values)) if values.size else None
            row["driven_s"] = float(np.median([r["driven_s"] for r in ok])) if ok else None
    return table


def markdown(summary: dict, header: str) -> str:
    cols = " | ".join(h for _, h, _ in COLUMNS)
    lines = [header, "", f"| density | planner | runs | driven [s] | {cols} |",
             "|" + "---|" * (4 + len(COLUMNS))]  # fmt: skip
    for density, per in summary.items():
        for planner in PLANNERS:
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


def stress_markdown(results: list[dict]) -> str:
    """Per density, event and planner: the events that engaged, the collisions
    (SUMO or rectangles), those in events that braking at the emergency
    deceleration from the event avoids, median min TTC and emergency steps."""
    lines = [
        "| density | event | planner | engaged | avoidable | collisions | in avoidable "
        "| min TTC [s] | emergency steps | fail-safe replans |",
        "|" + "---|" * 10,
    ]
    keys = sorted({(r["density"], r["stress"]) for r in results if r.get("stress")})
    for density, kind in keys:
        for planner in PLANNERS:
            rows = [r for r in results if r["density"] == density and r.get("stress") == kind
                    and r["planner"] == planner and not r.get("error")]  # fmt: skip
            engaged = [r for r in rows if r["events"] and r["events"][0].get("step") is not None]
            hit = [r for r in engaged if r["collision"] or r["collision_sumo"]]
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


def animate(result: dict, scenario, path: Path, every: int = 2) -> Path:
    """A GIF of one run in Cartesian coordinates: the ego (blue) and the actors
    (grey) as rectangles, the ego's lead (red outline) with its gap and safe
    distance, the plan executed from the last replan (blue line, red when the
    fail-safe drove), the actors' predictions of that replan (dotted), and
    below it the ego's speed over the run."""
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Rectangle

    from stgjax import frenet, safety

    traj = result["trajectory"]
    as_float = lambda x: np.asarray(x, dtype=float)  # noqa: E731  (None -> nan)
    pos, actors = as_float(traj["positions"]), as_float(traj["actors"])
    size = as_float(traj["actor_size"]).reshape(-1, 2)
    speed, actor_speed = as_float(traj["ego_speed"]), as_float(traj["actor_speed"])
    replans, plans = np.asarray(traj["replans"], int), as_float(traj["plans"])
    predicted, failsafe = as_float(traj["predicted"]), np.asarray(traj["failsafe"], bool)
    path_ = scenario.reference_path
    to_xy = lambda sd: np.asarray(frenet.to_cartesian(jnp.asarray(sd, jnp.float32), path_))  # noqa: E731
    ego_xy = to_xy(pos)
    ego_size = np.asarray(scenario.ego_size, float)
    lead, gap = (np.zeros(actors.shape[:2], bool), np.zeros(actors.shape[:2]))
    if actors.shape[1]:
        valid = np.isfinite(actors[..., 0])
        lead, gap = safety.leads(
            jnp.asarray(pos, jnp.float32), jnp.asarray(ego_size, jnp.float32),
            jnp.asarray(np.nan_to_num(actors, nan=-1e6), jnp.float32),
            jnp.asarray(size, jnp.float32), jnp.asarray(valid),
        )  # fmt: skip
        lead, gap = np.asarray(lead) & valid, np.asarray(gap, float)
    fig, (ax, ax_v) = plt.subplots(
        2, 1, figsize=(9, 4.2), height_ratios=(2.2, 1), layout="constrained"
    )
    centres = np.asarray(scenario.lane_centers)[np.asarray(scenario.lane_valid)]
    half = float(scenario.lane_width) / 2
    t = np.arange(len(pos)) * 0.1
    ax_v.plot(t, speed * 3.6, color="tab:blue", lw=1.2, label="ego")
    ax_v.set_xlabel("time [s]")
    ax_v.set_ylabel("speed [km/h]")
    ax_v.grid(alpha=0.3)
    cursor = ax_v.axvline(0.0, color="k", lw=0.8)

    def frame(k):
        ax.clear()
        x0 = ego_xy[k, 0]
        edges = []
        for c in (*(centres - half), centres.max() + half):
            line = to_xy(np.stack([np.linspace(pos[k, 0] - 80, pos[k, 0] + 100, 2),
                                   np.full(2, c)], -1))  # fmt: skip
            ax.plot(line[:, 0], line[:, 1], color="0.6", lw=0.8)
            edges.append(line[:, 1])
        r = int(np.searchsorted(replans, k, side="right")) - 1
        if r >= 0 and plans.size:
            plan_xy = to_xy(plans[r])
            label = "fail-safe (braking)" if failsafe[r] else "plan"
            ax.plot(plan_xy[:, 0], plan_xy[:, 1], color="tab:red" if failsafe[r] else "tab:blue",
                    lw=1.2, label=label)  # fmt: skip
            if predicted.size:
                for a in range(predicted.shape[2]):
                    p = predicted[r, :, a]
                    if np.isfinite(p[:, 0]).any():
                        pxy = to_xy(np.nan_to_num(p))
                        ax.plot(pxy[:, 0], pxy[:, 1], ":", color="0.3", lw=0.8,
                                label="prediction" if a == 0 else None)  # fmt: skip
        ax.add_patch(Rectangle(ego_xy[k] - ego_size / 2, *ego_size, color="tab:blue",
                               label="ego"))  # fmt: skip
        ok = np.isfinite(actors[k, :, 0])
        i_lead = int(np.argmin(np.where(lead[k], gap[k], np.inf))) if lead[k].any() else None
        if ok.any():
            xy = to_xy(np.nan_to_num(actors[k]))
            for a in np.flatnonzero(ok):
                ax.add_patch(Rectangle(xy[a] - size[a] / 2, size[a, 0], size[a, 1], color="0.5",
                                       ec="tab:red" if a == i_lead else None, lw=1.5))  # fmt: skip
        text = f"t = {k * 0.1:.1f} s, ego {speed[k] * 3.6:.0f} km/h"
        if i_lead is not None:
            need = float(safety.safe_distance(speed[k], actor_speed[k, i_lead], scenario.limits))
            text += f"; lead gap {gap[k, i_lead]:.1f} m (safe distance {need:.1f} m)"
        ax.set_title(f"{result['planner']} in closed loop, {result['density']} "
                     f"#{result['index']}: {text}", fontsize=9)  # fmt: skip
        ax.set_xlim(x0 - 60, x0 + 100)
        ax.set_ylim(np.min(edges) - 1.5, np.max(edges) + 3.5)  # the road, room for the legend
        ax.set_aspect(2.0)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m] (stretched x2)")
        ax.legend(loc="upper left", fontsize=7, ncol=4)
        cursor.set_xdata([k * 0.1, k * 0.1])

    anim = FuncAnimation(fig, frame, frames=range(0, len(pos), every))
    with atomic.replacing(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=10))
    plt.close(fig)
    return path


def benchmark(args: argparse.Namespace) -> dict:
    """Runs every job (resuming from OUT/runs), then writes the report."""
    import stgjax
    from stgjax import viz

    out = Path(args.out)
    t_start = time.perf_counter()
    densities = [d.strip() for d in args.densities.split(",") if d.strip()]
    picked = {}
    for d in densities:  # SUMO recordings first, in this process: workers read the cache
        pool = stgjax.scenarios.traffic(d, args.pool, seed=args.seed, cache_path=args.cache)
        picked[d] = long_enough(pool, args.duration)[: args.n]
        if len(picked[d]) < args.n:
            print(f"{d}: only {len(picked[d])} of {args.pool} scenarios have road for the run")
    kinds = STRESS if args.stress else (None,)
    jobs = [
        Job(d, i, p, args.seed, args.pool, args.duration, args.execute, args.replan_iters,
            args.cache, kind)
        for d in densities for i in picked[d] for kind in kinds for p in PLANNERS
    ]  # fmt: skip
    done: dict[str, dict] = {}
    for j in jobs:
        f = out / "runs" / f"{j.name}.json"
        if f.exists():
            try:
                stored = json.loads(f.read_text())
            except json.JSONDecodeError:
                continue
            if all(stored.get(k) == v for k, v in dataclasses.asdict(j).items()):
                done[j.name] = stored  # the same job, finished by an earlier invocation
    todo = [j for j in jobs if j.name not in done]
    print(
        f"{len(jobs)} runs ({len(done)} already in {out / 'runs'}), {args.workers} workers",
        flush=True,
    )
    animated = {  # the first STG run per density (its first stress event with --stress)
        d: next(j.name for j in jobs if j.density == d and j.planner == "STG")
        for d in densities
        if picked[d]
    }
    ctx = multiprocessing.get_context("spawn")
    tries = 0
    while todo and tries < 2:  # a worker that dies takes its pool down: start another once
        tries += 1
        try:
            with cf.ProcessPoolExecutor(
                args.workers, mp_context=ctx, initializer=_init_worker
            ) as pool:
                futures = {
                    pool.submit(_one, j, str(out), j.name in animated.values()): j for j in todo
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
    for j in todo:  # still missing after a restart: reported, not lost silently
        done[j.name] = dict(dataclasses.asdict(j), error="the worker running it died")
    results = [done[j.name] for j in jobs]
    summary = summarize(results)
    wall = time.perf_counter() - t_start
    header = (
        f"# Closed loop in SUMO\n\n{len(densities)} densities x {args.n} scenarios (seed "
        f"{args.seed}; the first with road ahead for the whole run, out of {args.pool}) x "
        f"{args.duration:g} s, replanning every {args.execute} steps "
        f"({args.replan_iters} warm STG steps); {args.workers} worker processes; wall "
        f"{wall:.0f} s. Medians per run; collisions are counted over the runs. Actors "
        "are predicted with their acceleration over the last 0.5 s held for 2 s; \"inside a lead's "
        "safe distance\" is stgjax.safety's RSS distance."
    )
    if args.stress:
        header += (
            f" Stress runs: from {STRESS_AT:g} s on, the ego's lead brakes at 8 m/s² to a stop "
            "(brake), or a car in the next lane cuts in 5-8 m ahead (cut_in)."
        )
    text = markdown(summary, header) + ("\n" + stress_markdown(results) if args.stress else "")
    atomic.write_text(out / "closed_loop.md", text)
    slim = [{k: v for k, v in r.items() if k != "trajectory"} for r in results]
    report = {"config": vars(args), "wall_s": wall, "summary": summary, "runs": slim}
    atomic.write_text(out / "closed_loop.json", json.dumps(report, indent=1))
    if not args.no_figures:
        values = {
            d: {
                p: {
                    m: np.asarray([r[m] for r in results if r["density"] == d
                                   and r["planner"] == p and not r.get("error")], float)
                    for m in ("progress", "discomfort", "time_in_safety_gap")
                }
                for p in PLANNERS
            }
            for d in densities
        }  # fmt: skip
        viz.save(
            viz.box_plots(
                values,
                metrics=(
                    ("progress", "Progress [m]"),
                    ("discomfort", "Discomfort [m/s³]"),
                    ("time_in_safety_gap", "Time inside a lead's safe distance [s]"),
                ),
            ),
            out / "closed_loop_boxplots.png",
        )
        for d, name in animated.items():
            r = done.get(name)
            if r and not r.get("error") and "trajectory" in r:
                batch = stgjax.scenarios.traffic(
                    d, args.pool, seed=args.seed, cache_path=args.cache
                )
                tail = f"_{r['stress']}" if r.get("stress") else ""
                animate(r, stgjax.index(batch, r["index"]), out / f"closed_loop_{d}{tail}.gif")
    print(text)
    print(
        f"wrote {out / 'closed_loop.md'}, {out / 'closed_loop.json'} and the figures; {wall:.0f} s"
    )
    return report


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
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--execute", type=int, default=5, help="plan steps executed per replan")
    ap.add_argument("--replan-iters", type=int, default=5, help="warm STG optimiser steps")
    ap.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 2), help="processes")
    ap.add_argument("--out", default="results/closed_loop", help="report folder")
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
    for flag in ("n", "pool", "execute", "replan_iters", "workers"):
        if getattr(args, flag) <= 0:
            ap.error(f"--{flag.replace('_', '-')} must be positive")
    if not (np.isfinite(args.duration) and args.duration > 0):
        ap.error("--duration must be a positive, finite number of seconds")
    if args.execute > 50:
        ap.error("--execute must be at most the horizon (50 steps)")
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
