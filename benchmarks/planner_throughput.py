"""STG planner scaling study on synthetic scenarios: compile time apart from steady state.

    python benchmarks/planner_throughput.py [--batches 1,30,300] [--iters 30] [--study all]

Reports compile time, steady-state wall time, plans/s, ms per optimiser step
(per device) and peak resident memory against batch size, attention kernel,
devices (1 or all), optimiser steps K, and actors (the count in the padded
slots, and the padding budget A), plus the warm-replan latency. Splits
batches over 2 host devices unless XLA_FLAGS says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def synthetic(n: int, seed: int = 0, n_actors: int | None = None, max_actors: int = 24):
    """n straight 3-lane scenarios with 1..20 constant-speed actors (or ``n_actors``)."""
    import stgjax

    rng = np.random.default_rng(seed)
    t = np.arange(51) * 0.1
    out = []
    for _ in range(n):
        k = int(rng.integers(1, 21)) if n_actors is None else n_actors
        lane = rng.choice([-3.2, 0.0, 3.2], k)
        s0 = rng.uniform(-80, 120, k)
        s0 = np.where(np.abs(s0) < 15, s0 + 30, s0)
        v = rng.uniform(14, 22, k)
        actors = np.stack([s0[None] + v[None] * t[:, None], np.broadcast_to(lane, (51, k))], -1)
        out.append(
            stgjax.make_scenario(
                [0.0, 0.0, rng.uniform(15, 22), 0.0],
                actors,
                np.tile(v, (51, 1)),
                max_actors=max_actors,
            )  # fmt: skip
        )
    return stgjax.stack(out).replace(meta=())


def measure(cfg, batch, devices) -> dict:
    from stgjax.core import parallel

    n = batch.ego.shape[0]
    n_dev = min(len(devices), n)
    fn, args, _ = parallel.prepare(batch, cfg, jax.random.key(0), len(devices), "map")
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm
    t0 = time.perf_counter()
    plans = jax.block_until_ready(compiled(*args))
    wall = time.perf_counter() - t0
    return dict(
        n=n, devices=n_dev, compile_s=compile_s, wall_s=wall, plans_per_s=n / wall,
        ms_per_step=1e3 * wall * n_dev / float(np.sum(plans.steps)),  # early stops counted
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )  # fmt: skip


ROW = "| {study} | {setting} | {n} | {devices} | {compile_s:.1f} | {wall_s:.2f} | {plans_per_s:.2f} | {ms_per_step:.1f} | {peak_rss_mb:.0f} |"  # noqa: E501


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--batches", default="1,30,300")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--study-batch", type=int, default=30, help="batch of the other studies")
    parser.add_argument(
        "--study", default="all", help="comma list of batch,kernel,devices,iters,actors or all"
    )
    args = parser.parse_args()
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        jax.config.update("jax_num_cpu_devices", 2)
    import stgjax

    studies = {"batch", "kernel", "devices", "iters", "actors"}
    chosen = studies if args.study == "all" else set(args.study.split(","))
    devices = jax.local_devices()
    print(
        f"{len(devices)} x {devices[0].device_kind}, jax {jax.__version__}, {os.cpu_count()} CPUs"
    )
    base = stgjax.PlannerConfig().replace(iters=args.iters)
    b = args.study_batch
    print(
        "| study | setting | batch | devices | compile [s] | wall [s] | plans/s | ms/step "
        "| peak RSS [MB] |"
    )
    print("|---|---|---|---|---|---|---|---|---|")

    def row(study, setting, cfg, batch, devs):
        print(ROW.format(study=study, setting=setting, **measure(cfg, batch, devs)), flush=True)

    if "batch" in chosen:
        for n in (int(x) for x in args.batches.split(",")):
            row("batch", f"n = {n}", base, synthetic(n), devices)
    if "kernel" in chosen:
        for kernel in ("dense", "segment"):
            cfg = dataclasses.replace(base, model=dataclasses.replace(base.model, attention=kernel))
            row("kernel", kernel, cfg, synthetic(b), devices)
    if "devices" in chosen:
        for n_dev in sorted({1, len(devices)}):
            row("devices", f"{n_dev} device(s)", base, synthetic(b), devices[:n_dev])
    if "iters" in chosen:
        for k in (10, 30, 60):
            row("iters", f"K = {k}", base.replace(iters=k), synthetic(b), devices)
    if "actors" in chosen:
        for k in (1, 10, 20):  # the same padded shapes: one compile serves all three
            row("actors", f"{k} actors, A = 24", base, synthetic(b, n_actors=k), devices)
        row("actors", "20 actors, A = 48", base, synthetic(b, n_actors=20, max_actors=48), devices)

    one = jax.tree.map(lambda x: x[0], synthetic(1))
    first = stgjax.plan(one, base)
    for iters in (1, 3, 5):
        few = base.replace(iters=iters)
        jax.block_until_ready(stgjax.replan(one, few, first.params, first.opt_state))
        times = []
        for _ in range(10):
            t0 = time.perf_counter()
            jax.block_until_ready(stgjax.replan(one, few, first.params, first.opt_state))
            times.append(time.perf_counter() - t0)
        print(f"warm replan, {iters} step(s): {1e3 * np.median(times):.1f} ms (median of 10)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
