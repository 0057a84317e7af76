"""Closed-loop jobs in worker processes: one run per job, each run's JSON
written as it ends, so a crash loses only its own run and a second
invocation resumes (``finished``, ``run_jobs``).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import multiprocessing
import os
import time
from pathlib import Path


def init_worker() -> None:
    """A worker: ends with its parent (a killed bench leaves no worker or SUMO
    behind), JAX on the CPU, no display."""
    from stgjax.scenarios import simulate

    simulate.exit_with_parent()
    os.environ.setdefault("MPLBACKEND", "Agg")
    import jax

    jax.config.update("jax_platforms", "cpu")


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
            with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_worker) as pool:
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
