"""The configurations each study of ``benchmarks/optimiser.py`` compares
(``studies``): one list of (label, PlannerConfig) per ``--study`` name."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from stgjax.core.config import MFPConfig, PlannerConfig

# the network sizes of --study model: width, GAT layers, heads, MLP hidden width
MODELS = (
    (32, 2, 2, 64),
    (16, 2, 2, 64),
    (32, 1, 2, 64),
    (16, 1, 2, 64),
    (16, 1, 2, 32),
    (16, 2, 2, 32),
    (24, 1, 2, 48),
    (16, 1, 1, 32),
)


# the weights of --study lane [1/m^2]
LANE_WEIGHTS = (0.0, 0.05, 0.2, 0.5, 1.0)


# coarser grids than MFP's (3 offsets x 8 speeds x 4 times per lane) for the
# start pulled toward MFP's plan (--study pull): MFPConfig's arguments
PULL_GRIDS = (
    dict(lateral_offsets=(0.0,), n_speeds=8, times=(3.0, 5.0)),
    dict(lateral_offsets=(0.0,), n_speeds=4, times=(4.0,)),
)


def grid_label(grid) -> str:
    per_lane = len(grid.lateral_offsets) * grid.n_speeds * len(grid.times)
    return f"{per_lane} MFP candidates per lane"


def studies(base: PlannerConfig, files: list[str], programs: str) -> dict[str, list]:
    """Per study, its rows: (label, config), each a variant of ``base``;
    ``files`` are the weights files and ``programs`` the starts:K:patience
    rows of ``--study weights``."""
    return {**_objective(base), **_optimiser(base, files, programs)}


def _objective(base: PlannerConfig) -> dict[str, list]:
    """K, the lane and comfort terms, the starts and the pull toward MFP."""
    studies = {}
    no_stop = base.optimiser.__class__(
        **{**vars(base.optimiser), "patience": base.optimiser.iters + 10**6}
    )
    studies["iters"] = [
        (f"K = {k}, no early stop", base.replace(optimiser=no_stop).replace(iters=k))
        for k in (5, 10, 30, 100)
    ] + [(f"K = {base.optimiser.iters}, default early stop", base)]
    studies["lane"] = [(f"lane_weight {w:g}", base.replace(lane_weight=w)) for w in LANE_WEIGHTS]
    studies["comfort"] = [
        (f"comfort {w:g}, no jerk bound", base.replace(comfort=w, jerk_max=None))
        for w in (0.0, 1e-3, 2e-3, 3e-3, 5e-3, 1e-2)
    ] + [
        (f"comfort 0, jerk bound {j:g} m/s³", base.replace(comfort=0.0, jerk_max=j))
        for j in (1.0, 2.0, 3.0)
    ]
    studies["starts"] = [
        (
            f"{n} start{'s' * (n > 1)}, patience {p}",
            base.replace(optimiser=dataclasses.replace(base.optimiser, starts=n, patience=p)),
        )
        for n, p in ((1, 10), (2, 10), (3, 10), (4, 10), (4, 5))
    ]
    opt = base.optimiser
    studies["pull"] = [
        (
            f"{n} starts, "
            + (f"pull {w:g} over {t} steps" if w else "no MFP start")
            + (f", {grid_label(g)}" if w else ""),
            base.replace(
                optimiser=dataclasses.replace(opt, starts=n, pull=w, pull_steps=t, pull_grid=g)
            ),
        )
        for n, w, t, g in (
            (2, 0.0, 20, opt.pull_grid),
            (3, 0.0, 20, opt.pull_grid),
            (2, 1.0, 20, opt.pull_grid),
            (2, 1.0, 10, opt.pull_grid),
            (2, 10.0, 10, opt.pull_grid),
            (2, 0.3, 25, opt.pull_grid),
            *((2, opt.pull, opt.pull_steps, MFPConfig(**g)) for g in PULL_GRIDS),
        )
    ]
    studies["refine"] = [
        (
            f"refinement's price on jerk {w:g}" + (" (default)" if w == opt.polish_comfort else ""),
            base.replace(optimiser=dataclasses.replace(opt, polish_comfort=w)),
        )
        for w in (0.0, 0.01, 0.02, 0.05, 0.1)
    ] + [("no refinement", base.replace(optimiser=dataclasses.replace(opt, polish=0)))]
    # the default against the default when the reproducibility issue was filed
    # (two starts, no MFP start): the paired time ratio
    studies["time"] = [
        ("2 starts, no MFP start", studies["pull"][0][1]),
        ("the default", base),
    ]
    return studies


def _optimiser(base: PlannerConfig, files: list[str], programs: str) -> dict[str, list]:
    """Convergence, the early stop, the step size, the network and the start."""
    studies = {}
    studies["converge"] = [
        (
            f"{n} starts, K = {k}, " + ("no early stop" if p > k else f"patience {p}, tol {t:g}"),
            base.replace(
                optimiser=dataclasses.replace(base.optimiser, starts=n, iters=k, patience=p, tol=t)
            ),
        )
        for n, k, p, t in (
            (2, 30, 10, 1e-3),  # the defaults' steps
            (2, 25, 10**6, 1e-3),
            (2, 50, 15, 1e-4),
            (2, 100, 10**6, 1e-3),
        )
    ]
    studies["stop"] = [
        (
            f"patience {n}, tol {t:g}",
            base.replace(optimiser=dataclasses.replace(base.optimiser, patience=n, tol=t)),
        )
        for n, t in ((10, 1e-3), (5, 1e-3), (3, 1e-3), (5, 1e-2), (3, 1e-2))
    ]
    studies["lr"] = [
        (
            f"learning rate {lr:g}",
            base.replace(optimiser=dataclasses.replace(base.optimiser, learning_rate=lr)),
        )
        for lr in (3e-3, 6e-3, 1e-2, 2e-2)
    ]
    studies["model"] = [
        (
            f"width {w}, {n} GAT layer{'s' * (n > 1)}, {h} heads, MLP {m}",
            base.replace(
                model=dataclasses.replace(base.model, width=w, layers=n, heads=h, mlp_hidden=m)
            ),
        )
        for w, n, h, m in MODELS
    ]
    opt = base.optimiser
    random = dataclasses.replace(opt, start="random")
    studies["amortised"] = [
        ("random starts, pulled toward MFP (before)", base.replace(optimiser=random)),
        ("random starts, no MFP", base.replace(optimiser=dataclasses.replace(random, pull=0.0))),
        *(
            (
                f"trained start, {n} start{'s' * (n > 1)}, K = {k}, patience {p}",
                base.replace(
                    optimiser=dataclasses.replace(
                        opt, pull=0.0, starts=n, iters=k, patience=p, restarts=2
                    )
                ),
            )
            for n, k, p in ((1, 0 + 1, 1), (1, 15, 5), (1, 30, 10), (2, 15, 5))
        ),
    ]
    studies["weights"] = [
        (
            f"{Path(f).stem}, {n} start{'s' * (n > 1)}, K = {k}, patience {p}",
            base.replace(
                optimiser=dataclasses.replace(
                    opt, weights=f or None, pull=0.0, starts=n, iters=k, patience=p
                )
            ),
        )
        for f in files
        for n, k, p in (tuple(map(int, x.split(":"))) for x in programs.split(","))
    ]
    return studies
