"""The command-line convention every benchmark shares.

One parser style (``parser``), one way to read ``--densities`` (a comma list,
each density once, in the order given: ``densities``), one check that the
folders a run writes to are writable (``check_writable``), and the
closed-loop benchmarks' shared flags (``add_loop_arguments``,
``check_loop_arguments``) and stress events (``stress_event``). A flag out of
range ends the command with a message that names the flag and the fix.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from stgjax.core import atomic, control, predict
from stgjax.core.config import PlannerConfig

STRESS = ("brake", "cut_in")
STRESS_AT = 5.0  # s into the run: the events are armed from then on
# the closed loop's settings: control.closed_loop_config's margin and heading bound
CLOSED_LOOP_MARGIN = control.CLOSED_LOOP_MARGIN
CLOSED_LOOP_HEADING = PlannerConfig().heading_max
CACHE_HELP = "scenario cache (None: $STGJAX_CACHE or ~/.cache/stgjax)"


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """A benchmark's parser: ``prog`` is its ``python -m`` command, the first
    line of its module docstring ``doc`` its description, defaults shown."""
    return argparse.ArgumentParser(
        prog=prog,
        description=doc.splitlines()[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )


def densities(ap: argparse.ArgumentParser, given: str, known: Sequence[str]) -> list[str]:
    """``--densities``' comma list as a list: blanks dropped, a repeated
    density kept once (in the order first given), each one of ``known``."""
    names = list(dict.fromkeys(d.strip() for d in given.split(",") if d.strip()))
    if not names:
        ap.error(f"--densities: give at least one of {', '.join(known)}")
    for d in names:
        if d not in known:
            ap.error(f"--densities: unknown density {d!r}; use {', '.join(known)}")
    return names


def check_writable(ap: argparse.ArgumentParser, folders: Iterable[tuple[str, Path]]) -> None:
    """Ends the command if a (flag, folder) pair names a folder it cannot write."""
    for flag, folder in folders:
        if problem := atomic.unwritable(folder):
            ap.error(f"{flag}: cannot write to {folder} ({problem}); pass a writable path")


def stress_event(kind: str | None) -> tuple:
    """The scripted event of a stress run (``worlds.base.Event``): a lead
    braking at 8 m/s^2 to a stop, or a car cutting in 5-8 m ahead of the ego;
    () for a plain run."""
    from stgjax.worlds.base import Event

    if kind is None:
        return ()
    return (Event(time=STRESS_AT, kind=kind, decel=8.0, speed=0.0, gap=(5.0, 8.0)),)


def loop_config(safety_margin: float, heading_max: float) -> PlannerConfig:
    """The planners' ``PlannerConfig`` of a closed-loop job:
    ``control.closed_loop_config`` with the margin [m] and the heading bound
    [rad] (0: none) of ``add_loop_arguments``."""
    return control.closed_loop_config(safety_margin=safety_margin, heading_max=heading_max or None)


def add_loop_arguments(ap: argparse.ArgumentParser, duration: float, out: str) -> None:
    """The closed-loop benchmarks' shared flags: densities, duration, execute,
    replan iterations, workers, out, safety margin, heading bound, lateral
    hold, stress and figures."""
    ap.add_argument("--densities", default="low,medium,high", help="comma list")
    ap.add_argument("--duration", type=float, default=duration, help="simulated seconds per run")
    ap.add_argument("--execute", type=int, default=5, help="plan steps executed per replan")
    ap.add_argument("--replan-iters", type=int, default=5, help="warm STG optimiser steps")
    ap.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 2), help="processes")
    ap.add_argument("--out", default=out, help="report folder")
    ap.add_argument(
        "--safety-margin",
        type=float,
        default=CLOSED_LOOP_MARGIN,
        help="PlannerConfig.safety_margin of every planner [m]: the planner keeps it beyond "
        "the safe distance (0: the plain rule)",
    )
    ap.add_argument(
        "--heading-max",
        type=float,
        default=CLOSED_LOOP_HEADING,
        help="PlannerConfig.heading_max of every planner [rad]: |d_dot| <= s_dot tan(it) "
        "(0: no bound)",
    )
    ap.add_argument(
        "--lateral-hold",
        type=float,
        default=predict.LATERAL_HOLD,
        help="how long the prediction holds an actor's lateral speed [s] (0: actors keep their d)",
    )
    ap.add_argument(
        "--stress",
        action="store_true",
        help="stress runs instead: 5 s in, the ego's lead brakes at 8 m/s² to a stop, or a car "
        "5-8 m ahead in the next lane cuts in",
    )
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")


def check_loop_arguments(
    ap: argparse.ArgumentParser, args: argparse.Namespace, counts: tuple[str, ...],
    known: Sequence[str],
) -> None:  # fmt: skip
    """Names a shared flag (or one of ``counts``) out of range; turns
    ``args.densities`` into its list (``densities``) and checks ``--out``."""
    args.densities = densities(ap, args.densities, known)
    for flag in (*counts, "execute", "replan_iters", "workers"):
        if getattr(args, flag) <= 0:
            ap.error(f"--{flag.replace('_', '-')} must be positive")
    if not (np.isfinite(args.duration) and args.duration > 0):
        ap.error("--duration must be a positive, finite number of seconds")
    if args.execute > 50:
        ap.error("--execute must be at most the horizon (50 steps)")
    if not (np.isfinite(args.safety_margin) and args.safety_margin >= 0):
        ap.error("--safety-margin must be a finite number of metres >= 0")
    if not 0 <= args.heading_max < np.pi / 2:
        ap.error("--heading-max must be in [0, pi/2) rad (0: no bound)")
    if not (np.isfinite(args.lateral_hold) and args.lateral_hold >= 0):
        ap.error("--lateral-hold must be a finite number of seconds >= 0 (0: actors keep their d)")
    check_writable(ap, [("--out", Path(args.out))])
