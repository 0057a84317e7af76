"""``python -m stgjax.bench``: the paper's Table II on real SUMO scenarios, with timings.

STG plans the whole batch in one jit-compiled call (sharded over the local
devices; on a CPU the bench asks for two host devices unless the user chose;
with ``--coordinator/--num-processes/--process-id`` over the devices of every
``jax.distributed`` process, process 0 writing the report),
MFP in one vmapped call, and the ego's recorded SL2015 trajectory is scored
with the same metrics. Success = a feasible plan (``metrics.evaluate``); the
medians, means and interquartile ranges are over each planner's successful
plans, as in the paper.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax import atomic, stats

PAPER = {  # Table II: median discomfort [m/s^3], risk, distance [m]; success rate
    "low": {
        "STG": (0.52, 5.76, 108.24, 1.00),
        "MFP": (0.20, 5.19, 104.22, 0.73),
        "SL2015": (2.41, 5.81, 109.58, 1.00),
    },
    "medium": {
        "STG": (1.04, 6.30, 108.55, 1.00),
        "MFP": (0.22, 7.12, 96.85, 0.71),
        "SL2015": (2.26, 10.24, 96.98, 1.00),
    },
    "high": {
        "STG": (1.12, 7.08, 109.39, 1.00),
        "MFP": (0.26, 7.42, 97.92, 0.67),
        "SL2015": (2.88, 10.84, 98.26, 1.00),
    },
}
PLANNERS = ("STG", "MFP", "SL2015")
METRICS = ("discomfort", "risk", "distance")
SCORES = (*METRICS, "u_total")  # U_total: eq. (21), the objective all planners are ranked by


def _init_distributed(args: argparse.Namespace) -> None:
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


def _set_devices(n: int | None) -> None:
    """Asks for ``n`` CPU devices (default 2) before the backend starts."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    try:
        jax.config.update("jax_num_cpu_devices", n or 2)
    except (AttributeError, RuntimeError):  # older jax or backend already up
        pass


def summarize(per: dict[str, np.ndarray]) -> dict[str, float]:
    """Success rate and median / mean / IQR of each metric over the successes."""
    ok = np.asarray(per["feasible"], bool)
    out: dict[str, float] = dict(n=int(ok.size), n_success=int(ok.sum()))
    out["success_rate"] = float(ok.mean()) if ok.size else float("nan")
    for name in SCORES:
        if name not in per:
            continue
        x = np.asarray(per[name], float)[ok]
        if x.size:
            q1, q3 = np.percentile(x, [25, 75])
            out.update(
                {f"{name}_median": float(np.median(x)), f"{name}_mean": float(x.mean()),
                 f"{name}_iqr": float(q3 - q1)}
            )  # fmt: skip
        else:
            out.update({f"{name}_median": None, f"{name}_mean": None, f"{name}_iqr": None})
    return out


def _metrics_table(positions, batch, cfg) -> dict[str, np.ndarray]:
    import stgjax

    m = jax.jit(jax.vmap(stgjax.evaluate, in_axes=(0, 0, None)), static_argnums=2)(
        positions, batch, cfg
    )
    u = jax.jit(jax.vmap(stgjax.potentials.u_total, in_axes=(0, 0, None)), static_argnums=2)(
        positions, batch, cfg
    )
    return {**{k: np.array(v) for k, v in vars(m).items()}, "u_total": np.array(u)}


def _timeit(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _fmt(x: Any, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table(results: dict) -> str:
    """Table II as Markdown, ours beside the paper's."""
    lines = [
        "| density | planner | success | discomfort [m/s³] | risk | distance [m] | U_total "
        "| paper success | paper discomfort | paper risk | paper distance |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for density, per in results.items():
        for planner, r in per.items():
            p = PAPER.get(density, {}).get(planner)
            paper = [f"{p[3]:.0%}", f"{p[0]:.2f}", f"{p[1]:.2f}", f"{p[2]:.2f}"] if p else ["-"] * 4
            lines.append(
                f"| {density} | {planner} | {r['success_rate']:.0%} ({r['n_success']}/{r['n']}) "
                f"| {_fmt(r['discomfort_median'])} | {_fmt(r['risk_median'])} "
                f"| {_fmt(r['distance_median'])} | {_fmt(r.get('u_total_median'), 1)} | "
                + " | ".join(paper)
                + " |"
            )
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """One benchmark run (the command line, checked by ``parse``)."""

    n_per_density: int = 100
    densities: tuple[str, ...] = ("low", "medium", "high")
    seed: int = 0
    iters: int | None = None  # None: PlannerConfig's K
    virtual_nodes: str = "kinematic"
    devices: int | None = None  # None: every local device
    replan_iters: int = 5
    out: str = "results"
    cache: str | None = None
    figures: bool = True
    keys: tuple[int, ...] | None = (
        None  # planner PRNG keys (None: the seed); the first is Table II's
    )

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BenchConfig:
        names = {f.name for f in dataclasses.fields(cls)} - {"figures", "densities", "keys"}
        return cls(
            **{k: getattr(args, k) for k in names},
            densities=tuple(args.densities),
            keys=tuple(args.keys) if args.keys else None,
            figures=not args.no_figures,
        )

    def planner(self):
        import stgjax

        cfg = stgjax.PlannerConfig(virtual_nodes=self.virtual_nodes)
        return cfg.replace(iters=self.iters) if self.iters else cfg


class _Clock:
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


def _previous_phases(out: Path, n: int) -> dict[str, float]:
    """The phase times of the last report in ``out`` of a run of as many
    scenarios (nothing when there is none)."""
    try:
        report = json.loads((out / "bench.json").read_text())
        same = sum(r["STG"]["n"] for r in report["results"].values()) == n
        return dict(report["timing"]["phases_s"]) if same else {}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _load(bc: BenchConfig, clock: _Clock):
    """The scenarios per density and all of them as one batch (no ``meta``)."""
    from stgjax import scenarios

    clock.say(
        f"scenarios: {bc.n_per_density} per density, seed {bc.seed} "
        f"(cache {scenarios.cache_dir(bc.cache)}; SUMO simulates what is missing)"
    )
    batches = {
        d: scenarios.traffic(d, bc.n_per_density, seed=bc.seed, cache_path=bc.cache)
        for d in bc.densities
    }
    all_sc = jax.tree.map(
        lambda *x: np.concatenate(x), *[b.replace(meta=()) for b in batches.values()]
    )
    return batches, all_sc


CHUNK = 25  # scenarios per device per call: one step of the progress bar


def _chunks(n: int, n_dev: int) -> tuple[int, list[slice]]:
    """(size, slices): n scenarios in calls of one size, a multiple of the
    devices, about ``CHUNK`` per device; the last call is padded to it."""
    calls = math.ceil(n / (CHUNK * n_dev))
    size = math.ceil(math.ceil(n / calls) / n_dev) * n_dev
    return size, [slice(i, min(i + size, n)) for i in range(0, n, size)]


def _plan_stg(all_sc, cfg, key, devices, clock: _Clock) -> tuple[Any, dict, Any]:
    """STG over the batch in calls of one jit-compiled function (``_chunks``:
    a progress bar with an ETA between calls), compile timed apart (AOT);
    under jax.distributed split over every process's devices. Also returns
    ``again(key) -> Plan``, the same compiled planner with another key."""
    from tqdm.auto import tqdm

    from stgjax import parallel

    distributed = jax.process_count() > 1
    n = all_sc.ego.shape[0]
    n_dev = jax.device_count() if distributed else min(len(devices), n)
    size, pieces = _chunks(n, n_dev)

    def call(sl: slice, k: jax.Array) -> tuple[Any, tuple, Any]:
        part = jax.tree.map(lambda x: x[sl], all_sc)
        part = parallel._pad(part, sl.stop - sl.start, size)  # the last call: padded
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
                done = jax.block_until_ready(finish(compiled(*args)))
                out.append(jax.tree.map(lambda y, m=m: y[:m], done))
                bar.update(m)
        return jax.tree.map(lambda *x: jnp.concatenate(x), *out)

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


def _latency(all_sc, cfg, key, replan_iters: int) -> dict:
    """Batch-1 plan and warm replan of scenario 0, median wall times."""
    import stgjax

    one = stgjax.index(all_sc, 0)
    jax.block_until_ready(stgjax.plan(one, cfg, key))
    batch1 = _timeit(lambda: stgjax.plan(one, cfg, key), 3)
    few = cfg.replace(iters=replan_iters)
    first = stgjax.plan(one, cfg, key)
    jax.block_until_ready(stgjax.replan(one, few, first.params, first.opt_state))
    replan = _timeit(lambda: stgjax.replan(one, few, first.params, first.opt_state), 10)
    return {"batch1_latency_ms": 1e3 * batch1, "replan_latency_ms": 1e3 * replan}


def _plan_mfp(all_sc, cfg) -> tuple[Any, dict]:
    """MFP over the whole batch (one vmapped call), first call and steady state."""
    from stgjax.baselines import frenet as mfp

    t0 = time.perf_counter()
    plans = jax.block_until_ready(mfp.frenet_plan_batch(all_sc, cfg))
    first = time.perf_counter() - t0
    wall = _timeit(lambda: mfp.frenet_plan_batch(all_sc, cfg), 2)
    return plans, {
        "mfp_wall_s": wall,
        "mfp_first_call_s": first,
        "mfp_candidates_per_s": float(np.sum(np.asarray(plans.n_candidates)) / wall),
    }


def _per_density(batches, per_all) -> tuple[dict, dict, list]:
    """Table II per density, the per-scenario scores and STG's failures."""
    results, per_scenario, failures = {}, {}, []
    start = 0
    for density, b in batches.items():
        k = b.ego.shape[0]
        sl = slice(start, start + k)
        per_scenario[density] = {
            p: {
                name: per_all[p][name][sl].tolist()
                for name in (*SCORES, "feasible", "collision", "kinematic_ok", "keeps_distance")
            }
            for p in PLANNERS
        }
        results[density] = {
            p: summarize({m: per_all[p][m][sl] for m in (*SCORES, "feasible")}) for p in PLANNERS
        }
        # the paper's objective, scenario by scenario: how often STG's plan is the cheaper
        below = per_all["STG"]["u_total"][sl] < per_all["MFP"]["u_total"][sl]
        results[density]["STG"]["u_total_below_mfp"] = float(np.mean(below))
        # where both planners found a feasible plan (MFP's fallback when it found
        # none is its cheapest infeasible candidate, not a plan)
        both = per_all["STG"]["feasible"][sl] & per_all["MFP"]["feasible"][sl]
        results[density]["STG"]["u_total_below_mfp_both_feasible"] = (
            float(np.mean(below[both])) if both.any() else None
        )
        for i in np.flatnonzero(~per_all["STG"]["feasible"][sl]):
            j = start + i
            cause = (
                "collision"
                if per_all["STG"]["collision"][j]
                else "kinematic limit"
                if not per_all["STG"]["kinematic_ok"][j]
                else "into a lead's safe distance"
            )
            failures.append(dict(density=density, index=int(i), cause=cause))
        start += k
    return results, per_scenario, failures


def _figures(out: Path, batches, all_sc, plans, mfp_plans, per_scenario, failures) -> None:
    """Box plots, one drawn scenario per density and every STG failure."""
    import stgjax
    from stgjax import viz

    values = {
        d: {
            p: {
                m: np.asarray(per_scenario[d][p][m])[
                    np.asarray(per_scenario[d][p]["feasible"], bool)
                ]
                for m in METRICS
            }
            for p in PLANNERS
        }
        for d in batches
    }
    viz.save(viz.box_plots(values), out / "boxplots.png")
    offsets = dict(
        zip(batches, np.cumsum([0] + [b.ego.shape[0] for b in batches.values()]), strict=False)
    )
    for density, b in batches.items():
        j = offsets[density]
        drawn = {"STG": plans.positions[j], "MFP": mfp_plans.positions[j], "SL2015": b.sl2015[0]}
        title = f"{density} density, scenario 0"
        viz.save(
            viz.draw_scenario(stgjax.index(b, 0), drawn, title=title),
            out / f"example_{density}.png",
        )
    for f in failures:
        j = offsets[f["density"]] + f["index"]
        path = out / f"stg_failure_{f['density']}_{f['index']}.png"
        viz.save(
            viz.draw_scenario(
                stgjax.index(batches[f["density"]], f["index"]),
                {"STG": plans.positions[j], "SL2015": all_sc.sl2015[j]},
                title=f"STG failure ({f['cause']}): {f['density']} #{f['index']}",
            ),
            path,
        )
        f["figure"] = str(path)


def run(bc: BenchConfig | argparse.Namespace) -> dict:
    """Runs the benchmark's phases and returns the report (see ``markdown``)."""
    if isinstance(bc, argparse.Namespace):
        bc = BenchConfig.from_args(bc)
    cfg = bc.planner()
    devices = jax.local_devices()[: bc.devices] if bc.devices else jax.local_devices()
    distributed = jax.process_count() > 1
    print(
        f"devices: {len(devices)} x {devices[0].device_kind} ({jax.default_backend()})"
        + (f", process {jax.process_index()} of {jax.process_count()}" if distributed else "")
    )
    clock = _Clock()
    batches, all_sc = _load(bc, clock)
    n = all_sc.ego.shape[0]
    clock.previous = _previous_phases(Path(bc.out), n)
    clock.done(
        "scenarios",
        f"STG: compiling the planner for {n} scenarios (a first compile takes minutes on a "
        "CPU; JAX's compilation cache keeps it for later runs)",
        "stg_batch",
    )
    keys = bc.keys or (bc.seed,)
    key = jax.random.key(keys[0])
    plans, timing, again = _plan_stg(all_sc, cfg, key, devices, clock)
    n_dev = timing.pop("devices")
    clock.done(
        "stg_batch", "STG: batch-1 and warm-replan latency (two more compiles)", "stg_latency"
    )
    timing.update(_latency(all_sc, cfg, key, bc.replan_iters))
    clock.done("stg_latency", "MFP: planning every scenario", "mfp")
    mfp_plans, mfp_timing = _plan_mfp(all_sc, cfg)
    timing.update(mfp_timing)
    clock.done("mfp", "scoring STG, MFP and SL2015", "metrics")
    per_all = {
        "STG": _metrics_table(plans.positions, all_sc, cfg),
        "MFP": _metrics_table(mfp_plans.positions, all_sc, cfg),
        "SL2015": _metrics_table(all_sc.sl2015, all_sc, cfg),
    }
    per_all["MFP"]["feasible"] &= np.asarray(mfp_plans.found)
    results, per_scenario, failures = _per_density(batches, per_all)
    statistics = stats.report(per_scenario, SCORES, ("MFP", "SL2015"))
    spread = None
    if len(keys) > 1:
        clock.done(
            "metrics", f"STG: planning again with keys {', '.join(map(str, keys[1:]))}", "keys"
        )
        spread = _key_spread(batches, all_sc, cfg, per_all, again, keys)
    clock.done(
        "keys" if spread else "metrics",
        f"drawing the figures into {bc.out}" if bc.figures else None,
        "figures",
    )
    if bc.figures and jax.process_index() == 0:
        _figures(Path(bc.out), batches, all_sc, plans, mfp_plans, per_scenario, failures)
    clock.done("figures")
    return {
        "machine": {
            "platform": platform.platform(),
            "processor": _cpu_name(),
            "cpu_count": os.cpu_count(),
            "devices": n_dev,
            "processes": jax.process_count(),
            "device_kind": devices[0].device_kind,
            "backend": jax.default_backend(),
            "jax": jax.__version__,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        },
        "config": {
            "n_per_density": bc.n_per_density,
            "densities": list(bc.densities),
            "seed": bc.seed,
            "keys": list(keys),
            "iters": cfg.optimiser.iters,
            "virtual_nodes": cfg.virtual_nodes,
            "replan_iters": bc.replan_iters,
            "planner": _asdict(cfg),
        },
        "results": results,
        "statistics": statistics,
        "key_spread": spread,
        "timing": dict(timing, phases_s=clock.phases),
        "paper": PAPER,
        "stg_failures": failures,
        "per_scenario": per_scenario,
    }


def _key_spread(batches, all_sc, cfg, per_all, again, keys) -> dict:
    """``stats.key_spread`` per density: STG planned with every key."""
    u, ok = [per_all["STG"]["u_total"]], [per_all["STG"]["feasible"]]
    for k in keys[1:]:
        m = _metrics_table(again(jax.random.key(k)).positions, all_sc, cfg)
        u.append(m["u_total"])
        ok.append(m["feasible"])
    u, ok = np.stack(u), np.stack(ok)
    out, start = {}, 0
    for density, b in batches.items():
        sl = slice(start, start + b.ego.shape[0])
        out[density] = stats.key_spread(u[:, sl], ok[:, sl], per_all["MFP"]["u_total"][sl])
        start = sl.stop
    return out


def _asdict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def markdown(report: dict) -> str:
    """The human-readable report."""
    t, m = report["timing"], report["machine"]
    n_plans = sum(r["STG"]["n"] for r in report["results"].values())
    lines = [
        "# stgjax benchmark",
        "",
        f"{m['date']} · {m['processor']} · {m['cpu_count']} CPUs · {m['devices']} x "
        f"{m['device_kind']} · jax {m['jax']}",
        "",
        f"{report['config']['n_per_density']} scenarios per density, seed "
        f"{report['config']['seed']}, K = {report['config']['iters']} optimiser steps, "
        f"virtual nodes: {report['config']['virtual_nodes']}. Medians over each planner's "
        "successful plans.",
        "",
        table(report["results"]),
        "",
        "STG's U_total below MFP's (scenario by scenario): "
        + ", ".join(
            f"{d} {r['STG']['u_total_below_mfp']:.0%}" for d, r in report["results"].items()
        )
        + "; where both found a feasible plan: "
        + ", ".join(
            f"{d} {r['STG']['u_total_below_mfp_both_feasible'] or 0:.0%}"
            for d, r in report["results"].items()
        )
        + f". Optimiser steps used per plan: mean {t['stg_steps_mean']:.1f}, "
        f"max {t['stg_steps_max']} (early stop; restarts included).",
        "",
        "## Statistics",
        "",
        "Per density, on the scenarios where both planners' plans are feasible: medians with "
        f"{stats.LEVEL:.0%} percentile-bootstrap intervals ({stats.RESAMPLES} resamples), the "
        "median of the paired differences, the Wilcoxon signed-rank p-value and the share of "
        "scenarios where STG's score is the lower (Wilson interval). Lower is better for "
        "discomfort, risk and U_total; higher for distance.",
        "",
        stats.markdown(report["statistics"]),
        "",
        *(
            [
                "## Key spread",
                "",
                stats.spread_markdown(report["config"]["keys"], report["key_spread"]),
                "",
            ]
            if report.get("key_spread")
            else []
        ),
        "## Timing",
        "",
        f"- STG compile: {t['compile_s']:.1f} s"
        + (" (from the persistent compilation cache)" if t.get("compile_cached") else "")
        + f"; {n_plans} "
        f"plans in {t['stg_wall_s']:.1f} s steady state ({t['plans_per_s']:.2f} plans/s, "
        f"{t['ms_per_optimiser_step']:.1f} ms per optimiser step per device)",
        f"- STG batch-1 latency: {t['batch1_latency_ms']:.0f} ms; warm replan "
        f"({report['config']['replan_iters']} steps): {t['replan_latency_ms']:.1f} ms",
        f"- MFP: {t['mfp_wall_s']:.2f} s steady state ({t['mfp_candidates_per_s']:.0f} "
        f"candidates/s), first call {t['mfp_first_call_s']:.1f} s",
        "",
        "## STG failures",
        "",
    ]
    if not report["stg_failures"]:
        lines.append("None.")
    for f in report["stg_failures"]:
        lines.append(f"- {f['density']} #{f['index']}: {f['cause']} ({f.get('figure', '')})")
    return "\n".join(lines) + "\n"


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m stgjax.bench",
        description=__doc__.split("\n")[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--n", "--n-per-density", dest="n_per_density", type=int, default=100,
        help="scenarios per density",
    )  # fmt: skip
    parser.add_argument(
        "--iters", type=int, default=None, help="optimiser steps K (None: PlannerConfig's 30)"
    )
    parser.add_argument("--seed", type=int, default=0, help="scenario and planner seed")
    parser.add_argument(
        "--keys", default=None,
        help="comma list of planner PRNG keys: STG is planned with each and the report gives "
        "the spread per scenario (the first key's plans make Table II; default: the seed)",
    )  # fmt: skip
    parser.add_argument("--densities", default="low,medium,high", help="comma list")
    parser.add_argument(
        "--virtual-nodes", choices=("kinematic", "paper"), default="kinematic",
        help="kinematic: reachable windows (feasible by construction); paper: eqs. (5)-(10)",
    )  # fmt: skip
    parser.add_argument(
        "--devices", type=int, default=None, help="local devices (None: all; 2 on a CPU)"
    )
    parser.add_argument("--replan-iters", type=int, default=5, help="steps of the warm replan")
    parser.add_argument("--quick", action="store_true", help="a small run for smoke tests")
    parser.add_argument("--json", default=None, help="write the results as JSON here")
    parser.add_argument("--out", default="results", help="report and figures folder")
    parser.add_argument(
        "--cache", default=None, help="scenario cache (None: $STGJAX_CACHE or ~/.cache/stgjax)"
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="compile from scratch (default: JAX's persistent compilation cache in <cache>/xla, "
        "or $JAX_COMPILATION_CACHE_DIR)",
    )
    dist = parser.add_argument_group(
        "jax.distributed", "one process per host; every process runs the same command"
    )
    dist.add_argument("--coordinator", default=None, help="HOST:PORT of process 0")
    dist.add_argument("--num-processes", type=int, default=None, help="processes in all")
    dist.add_argument("--process-id", type=int, default=None, help="this process, 0..N-1")
    args = parser.parse_args(argv)
    args.densities = [d.strip() for d in args.densities.split(",") if d.strip()]
    if args.quick:
        args.n_per_density = min(args.n_per_density, 3)
        args.iters = args.iters or 3
        args.replan_iters = min(args.replan_iters, 2)
    from stgjax.scenarios import DENSITIES

    if not args.densities:
        parser.error(f"--densities: give at least one of {', '.join(DENSITIES)}")
    for d in args.densities:
        if d not in DENSITIES:
            parser.error(f"--densities: unknown density {d!r}; use {', '.join(DENSITIES)}")
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed {args.seed}: must be in [0, 2**32) (the planner's key is 32 bits)")
    if args.keys is not None:
        try:
            args.keys = [int(k) for k in args.keys.split(",") if k.strip()]
        except ValueError:
            parser.error(f"--keys {args.keys!r}: give integers separated by commas, e.g. 0,1,2")
        if not args.keys:
            parser.error("--keys: give at least one key, e.g. 0,1,2")
        if not all(0 <= k < 2**32 for k in args.keys) or len(set(args.keys)) < len(args.keys):
            parser.error(f"--keys {args.keys}: distinct integers in [0, 2**32)")
    if args.n_per_density <= 0:
        parser.error("--n-per-density must be positive")
    if args.iters is not None and args.iters <= 0:
        parser.error("--iters must be positive")
    if args.replan_iters <= 0:
        parser.error(f"--replan-iters {args.replan_iters}: must be a positive number of steps")
    if args.devices is not None and args.devices <= 0:
        parser.error(f"--devices {args.devices}: must be positive (or leave it out for all)")
    if args.num_processes is not None and args.num_processes <= 0:
        parser.error(f"--num-processes {args.num_processes}: must be positive")
    from stgjax.scenarios import cache_dir

    folders = [("--out", Path(args.out)), ("--cache", cache_dir(args.cache))]
    if args.json:
        folders.append(("--json", Path(args.json).parent))
    for flag, folder in folders:
        if problem := atomic.unwritable(folder):
            parser.error(f"{flag}: cannot write to {folder} ({problem}); pass a writable path")
    if args.json and Path(args.json).is_dir():
        parser.error(f"--json {args.json} is a folder; pass a file name such as bench.json")
    given = [a is not None for a in (args.coordinator, args.num_processes, args.process_id)]
    if any(given) and not all(given):
        parser.error("--coordinator, --num-processes and --process-id go together")
    if all(given):
        if not 0 <= args.process_id < args.num_processes:
            parser.error(f"--process-id must be in 0..{args.num_processes - 1}")
        if args.devices is not None:
            parser.error("--devices is for one process; jax.distributed uses every device")
    return args


def _compile_cache(args: argparse.Namespace) -> None:
    """JAX's persistent compilation cache in ``<cache>/xla`` (a repeat run loads
    the compiled planner instead of compiling it), unless ``--no-compile-cache``
    or the user has configured a cache folder already."""
    if args.no_compile_cache:
        jax.config.update("jax_enable_compilation_cache", False)
    elif not jax.config.jax_compilation_cache_dir:
        from stgjax.scenarios import cache_dir

        jax.config.update("jax_compilation_cache_dir", str(cache_dir(args.cache) / "xla"))


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures go to files; no display needed
    _compile_cache(args)
    _set_devices(args.devices)
    _init_distributed(args)
    t0 = time.perf_counter()
    report = run(args)
    report["timing"]["total_s"] = time.perf_counter() - t0
    if jax.process_index() != 0:  # process 0 reports for all
        return 0
    print(table(report["results"]))
    print(markdown(report).split("## Timing", 1)[1])
    out = Path(args.out)
    atomic.write_text(out / "report.md", markdown(report))
    text = json.dumps(report, indent=1)  # a value JSON cannot hold raises, not a silent null
    atomic.write_text(out / "bench.json", text)
    written = [out / "report.md", out / "bench.json"]
    if args.json:
        atomic.write_text(Path(args.json), text)
        written.append(Path(args.json))
    t = report["timing"]
    print(f"wrote {', '.join(map(str, written))}")
    if not args.no_figures:
        print(f"figures: {out}/boxplots.png, {out}/example_<density>.png")
    print(
        f"total {t['total_s']:.0f} s; STG plans restarted beyond its "
        f"{report['config']['planner']['optimiser']['starts']} starts: {t['stg_restarted']}; "
        f"STG failures: {len(report['stg_failures'])}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
