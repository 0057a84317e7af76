"""What the receding-horizon controller compiles: one program or two.

    python benchmarks/replan_compile.py [--replan-iters 5] [--repeats 5]

A controller that plans from scratch with ``plan`` (K steps, restarts) and
replans warm with ``replan(cfg.replace(iters=5))`` compiles two programs;
``replanning.plan_warm`` (what ``control.Controller`` runs) is one program
for both, the warm attempt's step count traced. On one scene of the default
padding (16 actors, N = 50), default ``PlannerConfig()``: the compile time of
each program (ahead of time, no compilation cache) and the steady-state time
of a cold plan and of a warm replan (median of ``--repeats`` calls). Prints a
Markdown table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def scene():
    """A straight 3-lane road, the ego at 18 m/s among six constant-speed cars
    (a plan from scratch is feasible, so a warm replan need not fall back)."""
    import stgjax

    t = np.arange(51) * 0.1
    s0 = np.array([60.0, -35.0, 45.0, 15.0, -40.0, 70.0])
    d = np.array([0.0, 0.0, 3.2, -3.2, 3.2, -3.2])
    v = np.array([18.0, 17.0, 20.0, 16.0, 21.0, 18.0])
    s = s0[None] + v[None] * t[:, None]
    actors = np.stack([s, np.broadcast_to(d, s.shape)], -1)
    return stgjax.make_scenario([0.0, 0.0, 18.0, 0.0], actors, np.broadcast_to(v, s.shape))


def seconds(fn) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replan-iters", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)

    import stgjax
    from stgjax.core import checks, planner, replanning

    cfg, n = stgjax.PlannerConfig(), args.replan_iters
    sc = scene()
    bare = sc.replace(meta=())
    key = checks.key_data(jax.random.key(0))
    few = cfg.replace(iters=n)
    one = jax.tree.map(lambda x: x[None], bare)
    params, opt_state = stgjax.init(sc, cfg)  # shapes to compile on
    # ahead of time, before any call: a call would fill the compiled-function cache
    plan_aot = planner.single_device(cfg).lower(one, key, {})
    replan_aot = replanning.optimise_jit.lower(params, opt_state, bare, {}, few, False)
    warm = replanning.Warm(params, opt_state, jax.numpy.bool_(True), np.int32(n))
    warm_aot = replanning.warm_program(cfg).lower(bare, key, {}, warm)
    compile_s = {
        "plan": seconds(plan_aot.compile),
        "replan": seconds(replan_aot.compile),
        "plan_warm": seconds(warm_aot.compile),
    }
    first = stgjax.plan(sc, cfg)  # the weights of a warm start
    if not bool(first.feasible):
        raise SystemExit("the scene has no feasible plan: a warm replan would fall back")

    def steady(fn) -> float:
        fn()
        return statistics.median(seconds(fn) for _ in range(args.repeats))

    cold_two = steady(lambda: stgjax.plan(sc, cfg).positions)
    warm_two = steady(lambda: stgjax.replan(sc, few, first.params, first.opt_state).positions)
    cold_one = steady(lambda: stgjax.plan_warm(sc, cfg, None).positions)
    warm_one = steady(
        lambda: stgjax.plan_warm(sc, cfg, None, first.params, first.opt_state, iters=n).positions
    )
    two = compile_s["plan"] + compile_s["replan"]
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, replan_iters={n}\n")
    print("| controller | programs | compile [s] | cold plan [ms] | warm replan [ms] |")
    print("|---|---|---|---|---|")
    print(
        f"| plan + replan(iters={n}) | 2 | {two:.1f} ({compile_s['plan']:.1f} + "
        f"{compile_s['replan']:.1f}) | {1e3 * cold_two:.0f} | {1e3 * warm_two:.0f} |"
    )
    print(
        f"| plan_warm | 1 | {compile_s['plan_warm']:.1f} | {1e3 * cold_one:.0f} | "
        f"{1e3 * warm_one:.0f} |"
    )
    print(f"\ncompile time, one program / two: {compile_s['plan_warm'] / two:.2f}x")


if __name__ == "__main__":
    main()
