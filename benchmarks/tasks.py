"""The merging and exit tasks (paper §IV-A) driven in closed loop.

    python benchmarks/tasks.py [--execute 5] [--replan-iters 5] [--out results/tasks]

Prints the README's table: per task the replans (how many fell back to a plan
from scratch), their feasibility, collisions, the speeds, the smallest
bumper-to-bumper gap to an actor in the ego's lane, the offset from the path
and the warm-replan latency; draws each run into ``--out`` (the README's
figures in ``benchmarks/figures`` are written only when asked for by name).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax
import numpy as np
import sumolib

import stgjax.scenarios
from stgjax import viz
from stgjax.core import frenet, metrics


def run(name: str, task, cfg, execute: int, replan_iters: int, out: Path) -> dict:
    stgjax.drive(task, cfg, jax.random.key(0), execute=execute, replan_iters=replan_iters)  # warm
    t0 = time.perf_counter()
    d = stgjax.drive(task, cfg, jax.random.key(0), execute=execute, replan_iters=replan_iters)
    wall = time.perf_counter() - t0
    pos = np.asarray(d.positions)
    k1 = pos.shape[0]
    actors = np.asarray(task.actors[:k1])
    valid = np.asarray(task.actor_valid[:k1])
    size = np.asarray(task.actor_size)
    half_widths = (float(task.ego_size[1]) + size[:, 1]) / 2
    same_lane = np.abs(actors[..., 1] - pos[:, None, 1]) < half_widths
    gap = np.abs(actors[..., 0] - pos[:, None, 0]) - (float(task.ego_size[0]) + size[:, 0]) / 2
    gap = np.where(same_lane & valid, gap, np.inf)
    executed = task.replace(actors=task.actors[:k1], actor_valid=task.actor_valid[:k1])
    speed = np.diff(pos[:, 0]) / 0.1 * 3.6
    cold = np.asarray(d.cold)
    ms = np.asarray(d.replan_ms)
    row = dict(
        task=name,
        driven_s=(k1 - 1) * 0.1,
        replans=len(cold),
        cold=int(cold.sum()),
        feasible=f"{int(np.asarray(d.feasible).sum())}/{len(cold)}",
        collision=bool(np.asarray(metrics.collisions(d.positions, executed)).any()),
        warm_ms_median=float(np.median(ms[~cold])) if (~cold).any() else float("nan"),
        cold_ms_median=float(np.median(ms[cold])),
        speed_kmh=(round(float(speed.min()), 1), round(float(speed.max()), 1)),
        start_kmh=round(float(speed[0]), 1),
        final_kmh=round(float(speed[-1]), 1),
        min_gap_m=round(float(gap.min()), 2),
        # offset from the path (the target lane's centre line at the end)
        final_d_m=round(float(pos[-1, 1]), 2),
        max_abs_d_last_5s_m=round(float(np.abs(pos[-50:, 1]).max()), 2),
        wall_s=round(wall, 2),
    )
    net = sumolib.net.readNet(dict(task.meta)["net_file"], withInternal=True)
    lanes = [np.asarray(lane.getShape()) for e in net.getEdges() for lane in e.getLanes()]
    names = dict(task.meta)["actors"]
    fig = viz.draw_drive(task, pos, np.asarray(d.attention), lanes, names, title=name)
    viz.save(fig, out / f"{name}.png")
    # the Frenet frame follows the path: the end of the run lies on it
    row["final_xy"] = np.round(np.asarray(frenet.to_cartesian(pos[-1], task.reference_path)), 1)
    return row


HEADER = (
    "| task | replans (from scratch) | feasible | collision | speed [km/h] "
    "| min gap in lane [m] | offset from the path, last 5 s | warm replan |\n"
    "|---|---|---|---|---|---|---|---|"
)


def markdown_row(row: dict, v_rec_kmh: float) -> str:
    """One line of the README's task table."""
    start = f"{row['start_kmh']:.0f} → {row['final_kmh']:.0f}"
    return (
        f"| {row['task']} (v_rec {v_rec_kmh:.0f} km/h) | {row['replans']} ({row['cold']}) "
        f"| {row['feasible']} | {'yes' if row['collision'] else 'no'} | {start} "
        f"| {row['min_gap_m']:.1f} | <= {row['max_abs_d_last_5s_m']:.2f} m, "
        f"{abs(row['final_d_m']):.2f} m at the end | {row['warm_ms_median']:.0f} ms |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--execute", type=int, default=5, help="steps executed per replan")
    ap.add_argument("--replan-iters", type=int, default=5, help="optimiser steps per warm replan")
    ap.add_argument("--out", type=Path, default=Path("results/tasks"), help="figures folder")
    args = ap.parse_args(argv)
    for flag, value in (("--execute", args.execute), ("--replan-iters", args.replan_iters)):
        if value <= 0:
            ap.error(f"{flag} {value}: must be a positive number of steps")
    os.environ.setdefault("MPLBACKEND", "Agg")
    cfg = stgjax.PlannerConfig()
    print(f"devices: {jax.device_count()} x {jax.devices()[0].device_kind}\n\n{HEADER}")
    for name, make in (("merge", stgjax.scenarios.merge), ("exit", stgjax.scenarios.exit_ramp)):
        task = make()
        row = run(name, task, cfg, args.execute, args.replan_iters, args.out)
        print(markdown_row(row, float(task.limits.v_rec) * 3.6), flush=True)
    print(f"\nfigures: {args.out}/merge.png, {args.out}/exit.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
