"""How ``stgjax.bench.table`` plans: the devices (``set_devices``, a
``jax.distributed`` run), STG in calls of one compiled size with a progress
bar (``plan_stg``), MFP in one vmapped call, batch-1 latencies, and the
phase clock that says what each phase took in the last run.

Not for: the report (``bench_report``) or the command line (``bench``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np


def init_distributed(args: argparse.Namespace) -> None:
    """Joins a ``jax.distributed`` run (one process per host) when asked."""
    if args.num_processes is None:
        return
    # cross-process collectives on CPU devices (the gather of the plans) need gloo;
    # the setting does not touch accelerators
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=args.coordinator,
        num_processes=args.num_processes,
        process_id=args.process_id,
    )


def set_devices(n: int | None) -> None:
    """Asks for ``n`` CPU devices (default 2) before the backend starts."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    try:
        jax.config.update("jax_num_cpu_devices", n or 2)
    except (AttributeError, RuntimeError):  # older jax or backend already up
        pass


def timeit(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


class Clock:
    """Phase timings, and the phase announcements with the elapsed time and
    what the phase took in the last run written to the same folder
    (``previous``, phase -> s)."""

    def __init__(self, previous: dict[str, float] | None = None):
        self.start = self.tick = time.perf_counter()
        self.phases: dict[str, float] = {}
        self.previous = previous or {}

    def say(self, text: str) -> None:
        if jax.process_index() == 0:
            print(f"[{time.perf_counter() - self.start:6.1f} s] {text}", flush=True)

    def done(self, name: str, then: str | None = None, upcoming: str | None = None) -> None:
        """Ends phase ``name``; announces ``then``, the ``upcoming`` phase."""
        now = time.perf_counter()
        self.phases[name], self.tick = now - self.tick, now
        if then:
            last = self.previous.get(upcoming)
            self.say(then + (f" (the last run here took {last:.0f} s)" if last else ""))


def previous_phases(out: Path, n: int) -> dict[str, float]:
    """The phase times of the last report in ``out`` of a run of as many
    scenarios (nothing when there is none)."""
    try:
        report = json.loads((out / "bench.json").read_text())
        same = sum(r["STG"]["n"] for r in report["results"].values()) == n
        return dict(report["timing"]["phases_s"]) if same else {}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


CHUNK = 25  # scenarios per device per call: one step of the progress bar


def chunks(n: int, n_dev: int) -> tuple[int, list[slice]]:
    """(size, slices): n scenarios in calls of one size, a multiple of the
    devices, about ``CHUNK`` per device; the last call is padded to it."""
    calls = math.ceil(n / (CHUNK * n_dev))
    size = math.ceil(math.ceil(n / calls) / n_dev) * n_dev
    return size, [slice(i, min(i + size, n)) for i in range(0, n, size)]


def plan_stg(all_sc, cfg, key, devices, clock: Clock) -> tuple[Any, dict, Any]:
    """STG over the batch in calls of one jit-compiled function (``chunks``:
    a progress bar with an ETA between calls), compile timed apart (AOT);
    under jax.distributed split over every process's devices. Also returns
    ``again(key) -> Plan``, the same compiled planner with another key."""
    from tqdm.auto import tqdm

    from stgjax.core import parallel

    distributed = jax.process_count() > 1
    n = all_sc.ego.shape[0]
    n_dev = jax.device_count() if distributed else min(len(devices), n)
    size, pieces = chunks(n, n_dev)

    def call(sl: slice, k: jax.Array) -> tuple[Any, tuple, Any]:
        part = jax.tree.map(lambda x: x[sl], all_sc)
        part = parallel.pad(part, sl.stop - sl.start, size)  # the last call: padded
        return parallel.prepare(part, cfg, k, None if distributed else len(devices), "map")

    fn, fn_args, _ = call(pieces[0], key)
    hits = []

    def count_hits(event: str, **_: Any) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            hits.append(event)

    jax.monitoring.register_event_listener(count_hits)
    try:
        t0 = time.perf_counter()
        compiled = fn.lower(*fn_args).compile()
        compile_s = time.perf_counter() - t0
    finally:
        jax.monitoring.unregister_event_listener(count_hits)
    clock.say(
        f"STG: planning {n} scenarios in {len(pieces)} calls of {size} (compiled in "
        f"{compile_s:.1f} s" + (", from the compilation cache)" if hits else ")")
    )

    def plan_all(k: jax.Array) -> Any:
        out = []
        with tqdm(
            total=n, unit="plan", desc="STG", disable=jax.process_index() != 0 or len(pieces) < 2
        ) as bar:
            for sl in pieces:
                _, args, finish = call(sl, k)
                m = sl.stop - sl.start
                # to the host: an eager jnp.concatenate of the calls' plans, each
                # sharded over the devices, is an XLA program with a collective
                # that deadlocked between the two CPU devices (and aborted the
                # process after XLA's 40 s once it ran during the next phase)
                done = jax.device_get(finish(compiled(*args)))
                out.append(jax.tree.map(lambda y, m=m: y[:m], done))
                bar.update(m)
        return jax.tree.map(lambda *x: np.concatenate(x), *out)

    t0 = time.perf_counter()
    plans = plan_all(key)
    wall = time.perf_counter() - t0
    timing = {
        "compile_s": compile_s,
        "compile_cached": bool(hits),
        "stg_wall_s": wall,
        "plans_per_s": n / wall,
        "ms_per_optimiser_step": 1e3 * wall * n_dev / float(np.sum(plans.steps)),
        "stg_restarted": int(np.sum(np.asarray(plans.attempts) > cfg.optimiser.starts)),
        "stg_steps_mean": float(np.mean(np.asarray(plans.steps))),
        "stg_steps_max": int(np.max(np.asarray(plans.steps))),
    }
    return plans, dict(timing, devices=n_dev), plan_all


def latency(all_sc, cfg, key, replan_iters: int) -> dict:
    """Batch-1 plan and warm replan of scenario 0, median wall times."""
    import stgjax

    one = stgjax.index(all_sc, 0)
    jax.block_until_ready(stgjax.plan(one, cfg, key))
    batch1 = timeit(lambda: stgjax.plan(one, cfg, key), 3)
    few = cfg.replace(iters=replan_iters)
    first = stgjax.plan(one, cfg, key)
    jax.block_until_ready(stgjax.replan(one, few, first.params, first.opt_state))
    replan = timeit(lambda: stgjax.replan(one, few, first.params, first.opt_state), 10)
    return {"batch1_latency_ms": 1e3 * batch1, "replan_latency_ms": 1e3 * replan}


def plan_mfp(all_sc, cfg) -> tuple[Any, dict]:
    """MFP over the whole batch (one vmapped call), first call and steady state."""
    from stgjax.baselines import mfp

    t0 = time.perf_counter()
    plans = jax.block_until_ready(mfp.mfp_plan_batch(all_sc, cfg))
    first = time.perf_counter() - t0
    wall = timeit(lambda: mfp.mfp_plan_batch(all_sc, cfg), 2)
    return plans, {
        "mfp_wall_s": wall,
        "mfp_first_call_s": first,
        "mfp_candidates_per_s": float(np.sum(np.asarray(plans.n_candidates)) / wall),
    }


def metrics_table(positions, batch, cfg) -> dict[str, np.ndarray]:
    import stgjax

    m = jax.jit(jax.vmap(stgjax.evaluate, in_axes=(0, 0, None)), static_argnums=2)(
        positions, batch, cfg
    )
    u = jax.jit(jax.vmap(stgjax.core.potentials.u_total, in_axes=(0, 0, None)), static_argnums=2)(
        positions, batch, cfg
    )
    return {**{k: np.array(v) for k, v in vars(m).items()}, "u_total": np.array(u)}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# the reference of --reference: about 10x the default's compute
REFERENCE_DRAWS = (1, 2, 3, 4)
REFERENCE_ITERS = 150


def random_start(cfg):
    """``cfg`` with the paper's start: a drawn network (no trained weights, no MFP)."""
    return cfg.replace(optimiser=dataclasses.replace(cfg.optimiser, start="random", pull=0.0))


def reference_config(cfg, draw: int):
    """The reference's planner for start seed ``draw``: one random start,
    ``REFERENCE_ITERS`` steps with no early stop."""
    ref = dataclasses.replace(
        random_start(cfg).optimiser,
        starts=1,
        iters=REFERENCE_ITERS,
        patience=10**6,
        start_seed=draw,
    )
    return cfg.replace(optimiser=ref)


def reference_u(all_sc, cfg, devices, clock: Clock) -> np.ndarray:
    """(n,) the lowest feasible U_total (inf: none) that a reference with about
    10x the default's compute finds: from each of ``REFERENCE_DRAWS`` random
    starts (start seeds), ``REFERENCE_ITERS`` steps with no early stop."""
    best = np.full(all_sc.ego.shape[0], np.inf)
    for k in REFERENCE_DRAWS:
        plans, _, _ = plan_stg(all_sc, reference_config(cfg, k), jax.random.key(k), devices, clock)
        m = metrics_table(plans.positions, all_sc, cfg)
        best = np.minimum(best, np.where(m["feasible"], m["u_total"], np.inf))
    return best


def gap(u: np.ndarray, feasible: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n,) U_total minus the best of the reference and the plan itself; inf
    where the plan is infeasible."""
    best = np.minimum(reference, np.where(feasible, u, np.inf))
    return np.where(feasible, u - best, np.inf)


def gap_summary(g: np.ndarray) -> dict[str, float]:
    """Median, 90th percentile and max of a density's gaps, and the infeasible count.

    A percentile that falls between two infinite gaps (infeasible plans) is
    inf, where numpy's interpolation gives inf - inf = NaN."""
    with np.errstate(invalid="ignore"):
        p90 = float(np.percentile(g, 90))
    return {
        "median": float(np.median(g)),
        "p90": np.inf if np.isnan(p90) and not np.isnan(g).any() else p90,
        "max": float(np.max(g)),
        "infeasible": int(np.sum(~np.isfinite(g))),
    }


def compile_cache(cache: str | None, off: bool = False) -> None:
    """JAX's persistent compilation cache in ``<cache>/xla`` (a repeat run loads
    the compiled planner instead of compiling it), unless ``off`` (``--no-compile-cache``)
    or the user has configured a cache folder already."""
    if off:
        jax.config.update("jax_enable_compilation_cache", False)
    elif not jax.config.jax_compilation_cache_dir:
        from stgjax.scenarios import cache_dir

        jax.config.update("jax_compilation_cache_dir", str(cache_dir(cache) / "xla"))
