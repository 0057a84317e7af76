"""``python -m stgjax.scenarios generate|inspect``: fill or describe the scenario cache
(driving-through-traffic scenarios, and with ``generate --tasks`` the merge and exit tasks)."""

from __future__ import annotations

import argparse
import sys

from stgjax import scenarios


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stgjax.scenarios", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="simulate driving-through-traffic scenarios")
    gen.add_argument("--density", default="all", help="low, medium, high or all")
    gen.add_argument("--n", type=int, default=100, help="scenarios per density")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--net-file", default=None, help="a SUMO .net.xml (default: highway)")
    gen.add_argument("--cache", default=None, help="cache folder")
    gen.add_argument("--workers", type=int, default=None)
    gen.add_argument("--tasks", action="store_true", help="also record the merge and exit tasks")
    ins = sub.add_parser("inspect", help="describe the cached scenarios")
    ins.add_argument("--cache", default=None, help="cache folder")
    args = parser.parse_args(argv)
    if args.command == "generate":
        names = list(scenarios.DENSITIES) if args.density == "all" else [args.density]
        for name in names:
            try:
                batch = scenarios.traffic(
                    name, args.n, args.seed, args.net_file, cache_path=args.cache,
                    workers=args.workers,
                )  # fmt: skip
            except ValueError as err:
                parser.error(str(err))
            print(f"{name}: {batch.ego.shape[0]} scenarios in {scenarios.cache_dir(args.cache)}")
        if args.tasks:
            for task in (scenarios.merge, scenarios.exit_ramp):
                sc = task(cache_path=args.cache)
                print(f"{dict(sc.meta)['task']}: {sc.actors.shape[0] - 1} steps recorded")
        return 0
    report = scenarios.inspect(args.cache)
    print(f"cache: {report.pop('cache')}")
    tasks = report.pop("tasks")
    print("tasks: " + ", ".join(f"{k} ({v} recording(s))" for k, v in tasks.items()))
    for name, info in report.items():
        speed = info["ego_speed"]
        speed_text = f"{speed[0]:.1f}-{speed[1]:.1f} m/s" if speed else "-"
        hist = " ".join(f"{k}:{v}" for k, v in info["histogram"].items()) or "-"
        print(f"{name:7s} n={info['n']:4d}  ego speed {speed_text}  actors {hist}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
