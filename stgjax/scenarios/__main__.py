"""``python -m stgjax.scenarios generate|inspect``: fill or describe the scenario cache
(driving-through-traffic scenarios, and with ``generate --tasks`` the merge and exit tasks)."""

from __future__ import annotations

import argparse
import sys

from stgjax import scenarios
from stgjax.core import atomic


def main(argv: list[str] | None = None) -> int:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(
        prog="python -m stgjax.scenarios",
        description=__doc__.replace("``", ""),
        formatter_class=fmt,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser(
        "generate", help="simulate driving-through-traffic scenarios", formatter_class=fmt
    )
    gen.add_argument(
        "--densities", "--density", dest="density", default="all",
        help="comma list of low, medium, high; or all",
    )  # fmt: skip
    gen.add_argument("--n", type=int, default=100, help="scenarios per density")
    gen.add_argument("--seed", type=int, default=0, help="scenario seed")
    gen.add_argument("--net-file", default=None, help="a SUMO .net.xml (None: the highway)")
    cache_help = "cache folder (None: $STGJAX_CACHE or ~/.cache/stgjax)"
    gen.add_argument("--cache", default=None, help=cache_help)
    gen.add_argument(
        "--workers", type=int, default=None, help="SUMO processes (None: the CPUs, at most 4)"
    )
    gen.add_argument("--tasks", action="store_true", help="also record the merge and exit tasks")
    ins = sub.add_parser("inspect", help="describe the cached scenarios", formatter_class=fmt)
    ins.add_argument("--cache", default=None, help=cache_help)
    args = parser.parse_args(argv)
    if args.command == "generate":
        names = [d.strip() for d in args.density.split(",") if d.strip()]
        names = list(scenarios.DENSITIES) if names == ["all"] else names
        for name in names:
            if name not in scenarios.DENSITIES:
                known = ", ".join(scenarios.DENSITIES)
                gen.error(f"--densities: unknown {name!r}; use {known} or all")
        if args.n <= 0:
            gen.error(f"--n {args.n}: must be a positive number of scenarios")
        if problem := atomic.unwritable(scenarios.cache_dir(args.cache)):
            folder = scenarios.cache_dir(args.cache)
            gen.error(f"--cache / $STGJAX_CACHE: cannot write to {folder} ({problem})")
        if args.workers is not None and args.workers <= 0:
            gen.error(f"--workers {args.workers}: must be positive (or leave it out)")
        for name in names:
            try:
                batch = scenarios.traffic(
                    name, args.n, args.seed, args.net_file, cache_path=args.cache,
                    workers=args.workers,
                )  # fmt: skip
            except ValueError as err:
                gen.error(str(err))
            print(f"{name}: {batch.ego.shape[0]} scenarios in {scenarios.cache_dir(args.cache)}")
        if args.tasks:
            for task in (scenarios.merge, scenarios.exit_ramp):
                sc = task(cache_path=args.cache)
                print(f"{dict(sc.meta)['task']}: {sc.actors.shape[0] - 1} steps recorded")
        return 0
    report = scenarios.inspect(args.cache)
    print(f"cache: {report['cache']}")
    tasks = report["tasks"]
    print("tasks: " + ", ".join(f"{k} ({v} recording(s))" for k, v in tasks.items()))
    for name in scenarios.DENSITIES:
        info = report[name]
        speed = info["ego_speed"]
        speed_text = f"{speed[0]:.1f}-{speed[1]:.1f} m/s" if speed else "-"
        seeds = ", ".join(f"seed {k}: {v}" for k, v in info["seeds"].items()) or "-"
        hist = " ".join(f"{k}:{v}" for k, v in info["histogram"].items()) or "-"
        print(
            f"{name:7s} n={info['n']:4d} ({seeds})  ego speed {speed_text}  "
            f"scenarios by number of actors (actors:scenarios) {hist}"
        )
    if report["stale"]:
        print(f"stale (older cache version, regenerated on use): {report['stale']} file(s)")
    if report["corrupt"]:
        print(f"corrupt (unreadable or truncated, regenerated on use): {len(report['corrupt'])}")
        for path in report["corrupt"]:
            print(f"  {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
