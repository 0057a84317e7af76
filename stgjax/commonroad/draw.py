"""A CommonRoad scenario drawn by CommonRoad's own renderer with stgjax's
trajectories over it (``figure``); needs the ``plot`` extra too."""

from __future__ import annotations

from stgjax import extras

extras.need("plot", "stgjax.commonroad.draw (CommonRoad figures)")

from collections.abc import Mapping
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from commonroad.visualization.mp_renderer import MPRenderer

from stgjax import viz
from stgjax.commonroad.read import Problem

MARGIN = 15.0  # m of map around the trajectories


def figure(problem: Problem, trajectories: Mapping[str, np.ndarray], path: str | Path) -> Path:
    """Draws the map, the obstacles at the planning problem's initial time
    step (with their recorded futures) and the planning problem by
    CommonRoad's ``MPRenderer``, and each of ``trajectories`` (name -> (K, 2)
    Cartesian points [m]) over them; writes ``path`` atomically."""
    pp = problem.planning_problems.planning_problem_dict[problem.planning_problem_id]
    points = np.concatenate([np.asarray(xy).reshape(-1, 2) for xy in trajectories.values()])
    lo, hi = points.min(axis=0) - MARGIN, points.max(axis=0) + MARGIN
    span = max(hi[0] - lo[0], hi[1] - lo[1], 1.0)
    fig, ax = plt.subplots(figsize=(12, 12 * (hi[1] - lo[1]) / span + 1.0))
    rnd = MPRenderer(ax=ax, plot_limits=[lo[0], hi[0], lo[1], hi[1]])
    rnd.draw_params.time_begin = int(pp.initial_state.time_step)
    rnd.draw_params.dynamic_obstacle.trajectory.draw_trajectory = True
    problem.scenario.draw(rnd)
    pp.draw(rnd)
    rnd.render()
    for name, xy in trajectories.items():
        xy = np.asarray(xy)
        color = viz.COLORS.get(name.split()[0], None)
        ax.plot(xy[:, 0], xy[:, 1], lw=2.5, zorder=40, label=name, color=color)
    ax.set_title(problem.benchmark_id)
    ax.legend(loc="upper right")
    return viz.save(fig, path)


__all__ = ["figure"]
