"""Matplotlib figures: metric box plots, scenarios drawn in Cartesian coordinates,
and closed-loop runs animated (``animate_run``).

Figures are written atomically (a temporary file, then a rename). The module
leaves matplotlib's backend alone, so figures show in notebooks and with
``plt.show()``; the command-line tools pick a non-interactive one for themselves.
"""

from __future__ import annotations

from stgjax import extras

extras.need("plot", "stgjax.viz (figures)")

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon

from stgjax.core import atomic, frenet
from stgjax.core.types import Scenario

COLORS = {"STG": "tab:blue", "MFP": "tab:orange", "SL2015": "tab:green"}
LATERAL_STRETCH = 3.0  # a 200 m stretch of a 10 m road is unreadable at true scale


def save(fig, path: str | Path) -> Path:
    """Writes ``fig`` to ``path`` atomically and closes it."""
    path = Path(path)
    try:
        with atomic.replacing(path) as tmp:
            fig.savefig(tmp, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def box_plots(
    values: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
    metrics: Sequence[tuple[str, str]] = (
        ("discomfort", "Discomfort [m/s³]"),
        ("risk", "Risk"),
        ("distance", "Longitudinal distance [m]"),
    ),
):
    """Box plots of each metric per density and planner, outliers drawn and
    each box's sample count written under it.

    Args:
      values: ``values[density][planner][metric]`` -> 1-D array over the
        successful plans (or runs); ``metrics``: (name, y-axis label).
    """
    densities = list(values)
    planners = list(next(iter(values.values())))
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 4), layout="constrained")
    width = 0.8 / len(planners)
    for ax, (name, label) in zip(np.atleast_1d(axes), metrics, strict=True):
        for j, planner in enumerate(planners):
            data = [np.asarray(values[d][planner][name], float) for d in densities]
            data = [x[np.isfinite(x)] for x in data]
            pos = np.arange(len(densities)) + (j - (len(planners) - 1) / 2) * width
            color = COLORS.get(planner, "grey")
            bp = ax.boxplot(
                [x if x.size else [np.nan] for x in data], positions=pos, widths=width * 0.9,
                patch_artist=True, showfliers=True,
                flierprops=dict(marker=".", markersize=4, markeredgecolor=color),
            )  # fmt: skip
            for box in bp["boxes"]:
                box.set_facecolor(color)
                box.set_alpha(0.6)
            for x, n in zip(pos, (len(d) for d in data), strict=True):
                ax.annotate(
                    f"n={n}", (x, 0), xycoords=("data", "axes fraction"), xytext=(0, 2),
                    textcoords="offset points", ha="center", va="bottom", fontsize=7,
                )  # fmt: skip
        ax.set_xticks(np.arange(len(densities)), densities)
        ax.set_xlabel("traffic density")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=COLORS.get(p, "grey"), alpha=0.6) for p in planners
    ]
    fig.legend(handles, planners, loc="outside upper center", ncol=len(planners))
    return fig


def _rectangle(xy: np.ndarray, heading: float, size: np.ndarray) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    half = np.asarray(size) / 2
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * half
    return xy + corners @ np.array([[c, s], [-s, c]])


def draw_scenario(
    scenario: Scenario,
    plans: Mapping[str, np.ndarray],
    title: str = "",
    every: int = 10,
):
    """One scenario in Cartesian coordinates: the road, the actors (grey
    rectangles every ``every`` steps, darker later) and each plan's ego.

    Args:
      scenario: one (unbatched) scenario.
      plans: planner name -> (N+1, 2) Frenet positions.
    """
    path = scenario.reference_path
    n1 = scenario.actors.shape[0]
    ego_s = np.asarray(scenario.ego[0])
    s_grid = np.linspace(ego_s - 60, ego_s + 160, 100)
    fig, ax = plt.subplots(figsize=(13, 4))
    centres = np.asarray(scenario.lane_centers)[np.asarray(scenario.lane_valid)]
    half = float(scenario.lane_width) / 2
    edges = sorted({*(centres - half), *(centres + half)})
    for d in edges:
        xy = np.asarray(frenet.to_cartesian(np.stack([s_grid, np.full_like(s_grid, d)], 1), path))
        outer = d in (min(edges), max(edges))
        ax.plot(xy[:, 0], xy[:, 1], color="k", lw=1.2 if outer else 0.6, ls="-" if outer else "--")
    actors = np.asarray(scenario.actors)
    valid = np.asarray(scenario.actor_valid)
    sizes = np.asarray(scenario.actor_size)
    for k in range(0, n1, every):
        shade = 0.35 + 0.5 * k / (n1 - 1)
        for a in np.flatnonzero(valid[k]):
            xy = np.asarray(frenet.to_cartesian(actors[k, a], path))
            h = float(frenet.heading(actors[k, a, 0], path))
            ax.add_patch(
                Polygon(_rectangle(xy, h, sizes[a]), closed=True, fc=str(1 - shade), ec="k", lw=0.3)
            )
    for name, positions in plans.items():
        xy = np.asarray(frenet.to_cartesian(np.asarray(positions), path))
        color = COLORS.get(name, None)
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.8, label=name)
        for k in range(0, n1, every):
            h = float(frenet.heading(np.asarray(positions)[k, 0], path))
            ax.add_patch(
                Polygon(_rectangle(xy[k], h, np.asarray(scenario.ego_size)), closed=True,
                        fc="none", ec=color, lw=1.0)
            )  # fmt: skip
    ax.set_aspect(LATERAL_STRETCH)
    ax.set_xlabel("x [m]")
    ax.set_ylabel(f"y [m] (stretched x{LATERAL_STRETCH:g})")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return fig


def draw_drive(
    task: Scenario,
    positions: np.ndarray,
    attention: np.ndarray,
    lanes: Sequence[np.ndarray] = (),
    names: Sequence[str] = (),
    title: str = "",
    every: int = 20,
):
    """A closed-loop run (``stgjax.drive``) of a task: the top view, the speed
    profiles and the ego<-actor attention over time (paper Figs. 8, 9 and 7).

    Args:
      task: the task's scenario (T+1 recorded steps).
      positions: (K+1, 2) executed Frenet positions, K <= T.
      attention: (K, A) attention of the plan each step came from.
      lanes: Cartesian centre lines (P, 2) of the net's lanes, drawn thin.
      names: the actors' names in slot order.
    """
    path = task.reference_path
    k1 = positions.shape[0]
    dt = float(np.asarray(task.dt))
    t = np.arange(k1) * dt
    actors = np.asarray(task.actors)[:k1]
    used = np.flatnonzero(np.asarray(task.actor_valid)[:k1].any(axis=0))
    names = list(names) or [f"actor {a}" for a in used]
    colors = ["tab:green", "tab:red", "tab:purple", "tab:brown"]
    fig = plt.figure(figsize=(13, 7))
    top = fig.add_subplot(2, 1, 1)
    for lane in lanes:
        top.plot(lane[:, 0], lane[:, 1], color="0.7", lw=0.8)
    valid_path = np.asarray(path.valid)
    xy_path = np.asarray(path.xy)[valid_path]
    top.plot(xy_path[:, 0], xy_path[:, 1], "k--", lw=0.8, label="reference path")
    ego_xy = np.asarray(frenet.to_cartesian(positions, path))
    top.plot(ego_xy[:, 0], ego_xy[:, 1], color=COLORS["STG"], lw=1.5, label="ego (STG)")
    for k in range(0, k1, every):
        h = float(frenet.heading(positions[k, 0], path))
        top.add_patch(
            Polygon(_rectangle(ego_xy[k], h, np.asarray(task.ego_size)), closed=True,
                    fc="none", ec=COLORS["STG"], lw=1.0)
        )  # fmt: skip
        for i, a in enumerate(used):
            xy = np.asarray(frenet.to_cartesian(actors[k, a], path))
            h = float(frenet.heading(actors[k, a, 0], path))
            top.add_patch(
                Polygon(_rectangle(xy, h, np.asarray(task.actor_size)[a]), closed=True,
                        fc="none", ec=colors[i % len(colors)], lw=1.0)
            )  # fmt: skip
    lo, hi = ego_xy.min(axis=0), ego_xy.max(axis=0)
    top.set_xlim(lo[0] - 30, hi[0] + 30)
    top.set_ylim(lo[1] - 12, hi[1] + 12)
    top.set_aspect(LATERAL_STRETCH)
    top.set_xlabel("x [m]")
    top.set_ylabel(f"y [m] (x{LATERAL_STRETCH:g})")
    top.set_title(title + f" (rectangles every {every * dt:g} s)")
    top.legend(loc="upper left", fontsize=8)
    speed = fig.add_subplot(2, 2, 3)
    ego_v = np.concatenate([[float(task.ego[2])], np.diff(positions[:, 0]) / dt])
    speed.plot(t, ego_v * 3.6, color=COLORS["STG"], label="ego (STG)")
    for i, a in enumerate(used):
        v = np.asarray(task.actor_speed)[:k1, a] * 3.6
        speed.plot(t, v, color=colors[i % len(colors)], label=names[i])
    speed.axhline(float(task.limits.v_rec) * 3.6, color="k", ls=":", lw=0.8, label="v_rec")
    speed.set_xlabel("t [s]")
    speed.set_ylabel("speed [km/h]")
    speed.legend(fontsize=8)
    att = fig.add_subplot(2, 2, 4)
    for i, a in enumerate(used):
        att.plot(t[1:], attention[:, a], color=colors[i % len(colors)], label=names[i])
    att.set_xlabel("t [s]")
    att.set_ylabel("ego←actor attention")
    att.legend(fontsize=8)
    fig.tight_layout()
    return fig


def animate_run(result: dict, scenario: Scenario, path: str | Path, every: int = 2) -> Path:
    """A GIF of one run in Cartesian coordinates: the ego (blue) and the actors
    (grey) as rectangles, the ego's lead (red outline) with its gap and safe
    distance, the plan executed from the last replan (blue line, red when the
    fail-safe drove), the actors' predictions of that replan (dotted), and
    below it the ego's speed over the run.

    ``result``: one run of ``bench.sumo`` with its ``"trajectory"``.
    """
    import jax.numpy as jnp
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Rectangle

    from stgjax.core import safety

    traj = result["trajectory"]
    as_float = lambda x: np.asarray(x, dtype=float)  # noqa: E731  (None -> nan)
    pos, actors = as_float(traj["positions"]), as_float(traj["actors"])
    size = as_float(traj["actor_size"]).reshape(-1, 2)
    speed, actor_speed = as_float(traj["ego_speed"]), as_float(traj["actor_speed"])
    replans, plans = np.asarray(traj["replans"], int), as_float(traj["plans"])
    predicted, failsafe = as_float(traj["predicted"]), np.asarray(traj["failsafe"], bool)
    path_ = scenario.reference_path
    to_xy = lambda sd: np.asarray(frenet.to_cartesian(jnp.asarray(sd, jnp.float32), path_))  # noqa: E731
    ego_xy = to_xy(pos)
    ego_size = np.asarray(scenario.ego_size, float)
    lead, gap = (np.zeros(actors.shape[:2], bool), np.zeros(actors.shape[:2]))
    if actors.shape[1]:
        valid = np.isfinite(actors[..., 0])
        lead, gap = safety.leads(
            jnp.asarray(pos, jnp.float32), jnp.asarray(ego_size, jnp.float32),
            jnp.asarray(np.nan_to_num(actors, nan=-1e6), jnp.float32),
            jnp.asarray(size, jnp.float32), jnp.asarray(valid),
        )  # fmt: skip
        lead, gap = np.asarray(lead) & valid, np.asarray(gap, float)
    fig, (ax, ax_v) = plt.subplots(
        2, 1, figsize=(9, 4.2), height_ratios=(2.2, 1), layout="constrained"
    )
    centres = np.asarray(scenario.lane_centers)[np.asarray(scenario.lane_valid)]
    half = float(scenario.lane_width) / 2
    t = np.arange(len(pos)) * 0.1
    ax_v.plot(t, speed * 3.6, color="tab:blue", lw=1.2, label="ego")
    ax_v.set_xlabel("time [s]")
    ax_v.set_ylabel("speed [km/h]")
    ax_v.grid(alpha=0.3)
    cursor = ax_v.axvline(0.0, color="k", lw=0.8)

    def frame(k):
        ax.clear()
        x0 = ego_xy[k, 0]
        edges = []
        for c in (*(centres - half), centres.max() + half):
            line = to_xy(np.stack([np.linspace(pos[k, 0] - 80, pos[k, 0] + 100, 2),
                                   np.full(2, c)], -1))  # fmt: skip
            ax.plot(line[:, 0], line[:, 1], color="0.6", lw=0.8)
            edges.append(line[:, 1])
        r = int(np.searchsorted(replans, k, side="right")) - 1
        if r >= 0 and plans.size:
            plan_xy = to_xy(plans[r])
            label = "fail-safe (braking)" if failsafe[r] else "plan"
            ax.plot(plan_xy[:, 0], plan_xy[:, 1], color="tab:red" if failsafe[r] else "tab:blue",
                    lw=1.2, label=label)  # fmt: skip
            if predicted.size:
                for a in range(predicted.shape[2]):
                    p = predicted[r, :, a]
                    if np.isfinite(p[:, 0]).any():
                        pxy = to_xy(np.nan_to_num(p))
                        ax.plot(pxy[:, 0], pxy[:, 1], ":", color="0.3", lw=0.8,
                                label="prediction" if a == 0 else None)  # fmt: skip
        ax.add_patch(Rectangle(ego_xy[k] - ego_size / 2, *ego_size, color="tab:blue",
                               label="ego"))  # fmt: skip
        ok = np.isfinite(actors[k, :, 0])
        i_lead = int(np.argmin(np.where(lead[k], gap[k], np.inf))) if lead[k].any() else None
        if ok.any():
            xy = to_xy(np.nan_to_num(actors[k]))
            for a in np.flatnonzero(ok):
                ax.add_patch(Rectangle(xy[a] - size[a] / 2, size[a, 0], size[a, 1], color="0.5",
                                       ec="tab:red" if a == i_lead else None, lw=1.5))  # fmt: skip
        text = f"t = {k * 0.1:.1f} s, ego {speed[k] * 3.6:.0f} km/h"
        if i_lead is not None:
            need = float(safety.safe_distance(speed[k], actor_speed[k, i_lead], scenario.limits))
            text += f"; lead gap {gap[k, i_lead]:.1f} m (safe distance {need:.1f} m)"
        ax.set_title(f"{result['planner']} in closed loop, {result['density']} "
                     f"#{result['index']}: {text}", fontsize=9)  # fmt: skip
        ax.set_xlim(x0 - 60, x0 + 100)
        ax.set_ylim(np.min(edges) - 1.5, np.max(edges) + 3.5)  # the road, room for the legend
        ax.set_aspect(2.0)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m] (stretched x2)")
        ax.legend(loc="upper left", fontsize=7, ncol=4)
        cursor.set_xdata([k * 0.1, k * 0.1])

    anim = FuncAnimation(fig, frame, frames=range(0, len(pos), every))
    with atomic.replacing(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=10))
    plt.close(fig)
    return path
