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

from stgjax import extras

extras.need("sumo", "python -m stgjax.bench")

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from stgjax.bench import cli, draws, stats
from stgjax.bench import plan as bench_plan
from stgjax.bench.report import PAPER, SCORES, figures, gap_figure, markdown, per_density, table
from stgjax.core import atomic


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
    keys: tuple[int, ...] | None = None  # planner PRNG keys (None: the seed); the first: Table II's
    # OptimiserConfig.start_seed values (None: the config's); the first is Table II's
    start_seeds: tuple[int, ...] | None = None
    # start weights files ("shipped": the package's; None: it); the first is Table II's
    weights: tuple[str, ...] | None = None
    random_start: bool = True  # also STG from the paper's random start, beside the default
    reference: bool = False  # the gap to a reference with ~10x the compute

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BenchConfig:
        lists = {"keys", "start_seeds", "weights"}
        flags = {"figures", "densities", "random_start", *lists}
        names = {f.name for f in dataclasses.fields(cls)} - flags
        return cls(
            **{k: getattr(args, k) for k in names},
            **{k: tuple(getattr(args, k)) if getattr(args, k) else None for k in lists},
            densities=tuple(args.densities),
            figures=not args.no_figures,
            random_start=not args.no_random_start,
        )

    def planner(self):
        import stgjax

        cfg = stgjax.PlannerConfig(virtual_nodes=self.virtual_nodes)
        if self.start_seeds:
            cfg = draws.seeded(cfg, self.start_seeds[0])
        if self.weights:
            cfg = draws.weighted(cfg, self.weights[0])
        return cfg.replace(iters=self.iters) if self.iters else cfg


def _load(bc: BenchConfig, clock: bench_plan.Clock):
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
    clock = bench_plan.Clock()
    batches, all_sc = _load(bc, clock)
    n = all_sc.ego.shape[0]
    clock.previous = bench_plan.previous_phases(Path(bc.out), n)
    clock.done(
        "scenarios",
        f"STG: compiling the planner for {n} scenarios (a first compile takes minutes on a "
        "CPU; JAX's compilation cache keeps it for later runs)",
        "stg_batch",
    )
    keys = bc.keys or (bc.seed,)
    key = jax.random.key(keys[0])
    plans, timing, again = bench_plan.plan_stg(all_sc, cfg, key, devices, clock)
    n_dev = timing.pop("devices")
    clock.done(
        "stg_batch", "STG: batch-1 and warm-replan latency (two more compiles)", "stg_latency"
    )
    timing.update(bench_plan.latency(all_sc, cfg, key, bc.replan_iters))
    clock.done("stg_latency", "MFP: planning every scenario", "mfp")
    mfp_plans, mfp_timing = bench_plan.plan_mfp(all_sc, cfg)
    timing.update(mfp_timing)
    clock.done("mfp", "scoring STG, MFP and SL2015", "metrics")
    per_all = {
        "STG": bench_plan.metrics_table(plans.positions, all_sc, cfg),
        "MFP": bench_plan.metrics_table(mfp_plans.positions, all_sc, cfg),
        "SL2015": bench_plan.metrics_table(all_sc.recorded, all_sc, cfg),
    }
    per_all["MFP"]["feasible"] &= np.asarray(mfp_plans.found)
    results, per_scenario, failures = per_density(batches, per_all)
    statistics = stats.report(per_scenario, SCORES, ("MFP", "SL2015"))
    spreads, phase = draws.spreads(bc, batches, all_sc, cfg, key, again, per_all, clock)
    default = (per_all["STG"], plans, timing)
    starts, phase = draws.starts(
        bc, batches, all_sc, cfg, key, devices, clock, default, per_all, phase
    )
    clock.done(phase, f"drawing the figures into {bc.out}" if bc.figures else None, "figures")
    if bc.figures and jax.process_index() == 0:
        figures(Path(bc.out), batches, all_sc, plans, mfp_plans, per_scenario, failures)
        if starts.get("gaps"):
            gap_figure(Path(bc.out) / "gap.png", starts["gaps"])
    clock.done("figures")
    return {
        "machine": {
            "platform": platform.platform(),
            "processor": bench_plan.cpu_name(),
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
            "start_seeds": list(bc.start_seeds or (cfg.optimiser.start_seed,)),
            "weights": list(bc.weights or (draws.SHIPPED,)),
            "iters": cfg.optimiser.iters,
            "virtual_nodes": cfg.virtual_nodes,
            "replan_iters": bc.replan_iters,
            "planner": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        },
        "results": results,
        "statistics": statistics,
        "starts": {k: v for k, v in starts.items() if k != "gaps"},
        **spreads,
        "timing": dict(timing, phases_s=clock.phases),
        "paper": PAPER,
        "stg_failures": failures,
        "per_scenario": per_scenario,
    }


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = cli.parser("python -m stgjax.bench", __doc__)
    parser.add_argument(
        "--n", "--n-per-density", dest="n_per_density", type=int, default=100,
        help="scenarios per density",
    )  # fmt: skip
    parser.add_argument(
        "--iters", type=int, default=None,
        help="optimiser steps K per start (None: OptimiserConfig.iters)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0, help="scenario seed, and the planner's key (its restarts)"
    )
    parser.add_argument(
        "--keys", default=None,
        help="comma list of planner PRNG keys: STG is planned with each and the report gives "
        "the spread per scenario (the first key's plans make Table II; default: the seed). "
        "The key draws only the restarts, so only plans that needed one can differ",
    )  # fmt: skip
    parser.add_argument(
        "--start-seeds", default=None,
        help="comma list of OptimiserConfig.start_seed values (the draw of the starts' weights): "
        "STG is planned with each, one compile each, and the report gives the spread per "
        "scenario (the first seed's plans make Table II; default: the config's 0)",
    )  # fmt: skip
    parser.add_argument(
        "--weights", default=None,
        help="comma list of start weights files (`python -m stgjax.train --out FILE`; "
        f"'{draws.SHIPPED}': the package's): STG is planned from each, one compile each, and "
        "the report gives the spread per scenario (the first file's plans make Table II; "
        "default: the package's)",
    )  # fmt: skip
    parser.add_argument("--densities", default="low,medium,high", help="comma list")
    parser.add_argument(
        "--no-random-start", action="store_true",
        help="skip STG from the paper's random start (reported beside the default)",
    )  # fmt: skip
    parser.add_argument(
        "--reference", action="store_true",
        help="the U_total gap per scenario to a reference with ~10x the compute (K = 150, no "
        "early stop, from 4 random starts), in the report and gap.png",
    )  # fmt: skip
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
    parser.add_argument("--cache", default=None, help=cli.CACHE_HELP)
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
    _check(parser, args)
    return args


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Ends the command with a message naming a flag out of range; turns the
    comma lists into lists."""
    from stgjax.scenarios import DENSITIES, cache_dir

    args.densities = cli.densities(parser, args.densities, DENSITIES)
    if args.quick:
        args.n_per_density = min(args.n_per_density, 3)
        args.iters = args.iters or 3
        args.replan_iters = min(args.replan_iters, 2)
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed {args.seed}: must be in [0, 2**32) (the planner's key is 32 bits)")
    for flag in ("keys", "start_seeds"):
        given, name = getattr(args, flag), "--" + flag.replace("_", "-")
        if given is None:
            continue
        try:
            values = [int(k) for k in given.split(",") if k.strip()]
        except ValueError:
            parser.error(f"{name} {given!r}: give integers separated by commas, e.g. 0,1,2")
        if not values:
            parser.error(f"{name}: give at least one, e.g. 0,1,2")
        if not all(0 <= k < 2**32 for k in values) or len(set(values)) < len(values):
            parser.error(f"{name} {values}: distinct integers in [0, 2**32)")
        setattr(args, flag, values)
    if args.weights is not None:
        args.weights = _weights(parser, args.weights)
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
    folders = [("--out", Path(args.out)), ("--cache", cache_dir(args.cache))]
    if args.json:
        folders.append(("--json", Path(args.json).parent))
    cli.check_writable(parser, folders)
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


def _weights(parser: argparse.ArgumentParser, given: str) -> list[str]:
    """The ``--weights`` files, each read and checked against the planner's
    network (``start.load``) before any work."""
    from stgjax.core import start
    from stgjax.core.config import ModelConfig

    files = [w.strip() for w in given.split(",") if w.strip()]
    if not files:
        parser.error(f"--weights: give at least one file, e.g. {draws.SHIPPED},w1.msgpack")
    if len(set(files)) < len(files):
        parser.error(f"--weights {files}: distinct files")
    for w in files:
        try:  # read once: the planner's start.variables finds it cached
            start.variables(draws.weights_file(w), ModelConfig())
        except start.WeightsError as e:
            parser.error(f"--weights {w}: {e}")
    return files


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures go to files; no display needed
    bench_plan.compile_cache(args.cache, args.no_compile_cache)
    bench_plan.set_devices(args.devices)
    bench_plan.init_distributed(args)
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
