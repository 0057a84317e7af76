"""The paper's scripted tasks (§IV-A), recorded from SUMO: merging from an
on-ramp and taking an exit, both "follow a specific path and speed" (FSPS).

Each task is a set of vehicles inserted at t = 0 exactly where given, on the
networks of ``networks.on_ramp`` / ``networks.off_ramp``. The actors are
recorded without the ego (they replay their recording and do not react to the
planner); a second run adds the ego, driven by SL2015, for the baseline. The
reference path is the path the ego must follow: its start lane, then a smooth
lane change (a quintic blend between the two lanes' centre lines) into the
target lane. The road the planner sees is that one lane around the path.

The recording covers ``duration`` seconds (default 25 s, 250 steps), so
``stgjax.drive`` can run it in closed loop for ``duration - horizon`` seconds.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pickle
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stgjax.core.types import DEFAULT_MAX_ACTORS
from stgjax.scenarios import networks, simulate
from stgjax.scenarios.cache import (
    CACHE_VERSION,
    cache_dir,
    checksum,
    load_chunk,
    network_folder,
    save_chunk,
)
from stgjax.scenarios.generate import terminate_as_exit
from stgjax.scenarios.simulate import Vehicle

TASK_VERSION = 1
MAX_POINTS = 128  # reference-path vertices
KMH = 1 / 3.6


@dataclasses.dataclass(frozen=True)
class Task:
    """A scripted FSPS task.

    Attributes:
      name: cache name.
      network: builds the task's net in a cache folder.
      ego, actors: the vehicles at t = 0 (``simulate.Vehicle``).
      v_rec: the recommended speed [m/s].
      before, after: lane ids (internal lanes included) of the ego's start lane
        and of its target lane, in driving order.
      change: (s0, s1) arc lengths along ``before`` [m] where the path blends
        from the start lane into the target lane.
    """

    name: str
    network: Callable[[Path], Path]
    ego: Vehicle
    actors: tuple[Vehicle, ...]
    v_rec: float
    before: tuple[str, ...]
    after: tuple[str, ...]
    change: tuple[float, float]


MERGE = Task(
    name="merge",
    network=networks.on_ramp,
    # the ego on the ramp at 50 km/h, ~65 m before the acceleration lane
    ego=Vehicle("ego", ("ramp", "acc", "out"), 0, 170.0, 50 * KMH, 60 * KMH),
    actors=(
        # in the lane the ego merges into, timed to be beside it at the lane change
        Vehicle("target_lane", ("main", "acc", "out"), 0, 262.0, 70 * KMH, 70 * KMH),
        Vehicle("next_lane", ("main", "acc", "out"), 1, 225.0, 75 * KMH, 75 * KMH),
    ),
    v_rec=60 * KMH,
    before=("ramp_0", ":M_0_0", "acc_0"),
    after=(":M_1_0", "acc_1", ":E_0_0", "out_0"),
    change=(252.0, 330.0),  # x ~ 350..430 m; the acceleration lane ends at x ~ 436 m
)

EXIT = Task(
    name="exit",
    network=networks.off_ramp,
    ego=Vehicle("ego", ("main", "dec", "exit"), 0, 300.0, 80 * KMH, 50 * KMH),
    actors=(
        # 25 m ahead at 55 km/h, also exits and slows to the exit's 50 km/h
        Vehicle("exit_lead", ("main", "dec", "exit"), 0, 325.0, 55 * KMH, 55 * KMH),
        Vehicle("through", ("main", "dec", "main2"), 1, 290.0, 75 * KMH, 75 * KMH),
    ),
    v_rec=50 * KMH,
    before=("main_0", ":D_0_0", "dec_1"),
    after=("dec_0", ":S_0_0", "exit_0"),
    change=(420.0, 540.0),  # on the 164 m exit lane (x 404..568 m)
)


# --------------------------------------------------------------------------- geometry


def _arc(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def _lanes(net, lanes: tuple[str, ...]) -> np.ndarray:
    """Concatenated centre lines of ``lanes`` (P, 2), duplicates dropped."""
    pts = np.concatenate([np.asarray(net.getLane(lane).getShape()) for lane in lanes])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-3])
    return pts[keep]


def _project(xy: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float]:
    """The point of polyline ``xy`` nearest to ``p`` and its arc length."""
    a, seg = xy[:-1], np.diff(xy, axis=0)
    t = np.clip(np.einsum("ij,ij->i", p - a, seg) / np.einsum("ij,ij->i", seg, seg), 0.0, 1.0)
    q = a + t[:, None] * seg
    i = int(np.argmin(np.linalg.norm(q - p, axis=1)))
    return q[i], float(_arc(xy)[i] + t[i] * np.linalg.norm(seg[i]))


def lane_change_path(
    start: np.ndarray, target: np.ndarray, change: tuple[float, float], spacing: float = 2.0
) -> np.ndarray:
    """A path along ``start`` that moves onto ``target`` over arc lengths
    ``change = (s0, s1)`` of ``start``.

    Between s0 and s1 each point is ``(1 - w) a + w b``: ``a`` on ``start``,
    ``b`` its projection on ``target``, ``w`` the quintic smoothstep
    10u^3 - 15u^4 + 6u^5 of u = (s - s0) / (s1 - s0), so heading and curvature
    are continuous at both ends.

    Args:
      start, target: (P, 2) polylines [m]; change: (s0, s1) [m], s0 < s1.
      spacing: vertex spacing of the blend [m].

    Returns:
      (Q, 2) vertices.
    """
    s0, s1 = change
    sa = _arc(start)
    if not 0.0 < s0 < s1 < sa[-1]:
        raise ValueError(f"change={change} must satisfy 0 < s0 < s1 < {sa[-1]:.1f} m")
    s = np.linspace(s0, s1, int(np.ceil((s1 - s0) / spacing)) + 1)
    a = np.stack([np.interp(s, sa, start[:, 0]), np.interp(s, sa, start[:, 1])], 1)
    b = np.stack([_project(target, p)[0] for p in a])
    u = (s - s0) / (s1 - s0)
    w = (u**3 * (10 - 15 * u + 6 * u**2))[:, None]
    tail_from = _project(target, b[-1])[1]
    tail = target[_arc(target) > tail_from + 0.5]
    return np.concatenate([start[sa < s0 - 0.5], (1 - w) * a + w * b, tail])


# --------------------------------------------------------------------------- recording


@functools.lru_cache(maxsize=4)
def _net_with_internal(path: str):
    import sumolib

    return sumolib.net.readNet(path, withInternal=True)


def _simulate(job: simulate.TaskJob) -> dict:
    """Runs the job in its own process (libsumo: one simulation per process)."""
    with tempfile.TemporaryDirectory() as tmp:
        spec, out = Path(tmp) / "task.json", Path(tmp) / "task.pkl"
        spec.write_text(json.dumps(dataclasses.asdict(job)))
        proc = subprocess.run(
            [sys.executable, simulate.__file__, str(spec), str(out)],
            capture_output=True,
            text=True,
            env=dict(os.environ, TMPDIR=tmp),  # its files go when ours do
        )
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"SUMO failed on the task (exit {proc.returncode}): {proc.stderr}")
        with open(out, "rb") as f:
            return pickle.load(f)


def _record(task: Task, duration: float, cache: bool, root: Path, net: Path) -> dict:
    """The task's Cartesian recording (from the cache or SUMO) on ``net``."""
    steps = int(round(duration / simulate.STEP))
    spec = dict(
        version=TASK_VERSION, task=dataclasses.asdict(dataclasses.replace(task, network=None)),
        steps=steps, net=networks.digest(net), sumo=networks.sumo_version(),
    )  # fmt: skip
    key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:20]
    path = root / "tasks" / f"{task.name}-{key}.npz"
    arrays = load_chunk(path, key) if cache else None
    if arrays is None:
        job = simulate.TaskJob(str(net), task.actors, task.ego, steps, networks.sumo_binary("sumo"))
        with terminate_as_exit():
            result = _simulate(job)
        if result["error"]:
            raise RuntimeError(f"SUMO failed on the {task.name} task: {result['error']}")
        ids = [v.id for v in task.actors]
        actors = result["actors"]
        arrays = dict(
            actors_xy=np.stack([actors[i]["centre"] for i in ids], 1),
            actor_speed=np.stack([actors[i]["speed"] for i in ids], 1),
            actor_size=np.asarray([actors[i]["size"] for i in ids]),
            ego_xy=result["ego"]["centre"],
            ego_speed=result["ego"]["speed"],
            key=np.asarray(key),
            version=np.asarray(CACHE_VERSION),
        )
        arrays["checksum"] = np.asarray(checksum(arrays))
        if cache:
            save_chunk(path, arrays)
    return arrays


def build(
    task: Task,
    duration: float = 25.0,
    *,
    cache: bool = True,
    cache_path: str | Path | None = None,
    max_actors: int = DEFAULT_MAX_ACTORS,
):
    """A scripted task as one ``Scenario`` covering ``duration`` seconds.

    Returns:
      A ``Scenario`` (no batch axis) with T + 1 = duration / 0.1 + 1 steps,
      ``task`` = FSPS, ``limits.v_rec`` the task's recommended speed, the
      road one lane around the reference path, ``recorded`` the ego driven by
      SUMO's SL2015 (free to change lanes where SUMO decides; it is not held
      to the path). ``meta`` names the actors in slot order.
    """
    import jax
    import jax.numpy as jnp

    from stgjax.core import builders, frenet, types

    if not duration > simulate.HORIZON * simulate.STEP:
        raise ValueError(
            f"duration={duration} s must exceed the 5 s horizon to drive the task in closed loop"
        )

    root = cache_dir(cache_path)
    with network_folder(root, cache) as net_root:
        net_file = task.network(net_root)
        arrays = _record(task, duration, cache, root, net_file)
        net = _net_with_internal(str(net_file))
    xy = lane_change_path(_lanes(net, task.before), _lanes(net, task.after), task.change)
    path = frenet.ReferencePath.from_polyline(xy, MAX_POINTS)
    to_frenet = jax.jit(frenet.to_frenet)
    actors = np.asarray(to_frenet(jnp.asarray(arrays["actors_xy"]), path))
    sl2015 = np.asarray(to_frenet(jnp.asarray(arrays["ego_xy"]), path))
    width = net.getLane(task.before[0]).getWidth()
    ego = [sl2015[0, 0], sl2015[0, 1], task.ego.speed, 0.0]
    return builders.make_scenario(
        ego,
        actors,
        arrays["actor_speed"],
        arrays["actor_size"],
        ego_size=(task.ego.length, task.ego.width),
        lane_centers=(0.0,),
        lane_width=width,
        limits=types.Limits.create(v_max=networks.SPEED_LIMIT, v_rec=task.v_rec),
        task="FSPS",
        reference_path=path,
        recorded=sl2015,
        horizon=actors.shape[0] - 1,
        dt=simulate.STEP,
        instantaneous=False,  # recorded from SUMO: the last step's mean speed
        max_actors=max_actors,
        meta=dict(task=task.name, actors=tuple(v.id for v in task.actors), net_file=str(net_file)),
    )


def merge(duration: float = 25.0, *, cache: bool = True, cache_path: str | Path | None = None):
    """The merging task (paper §IV-A): the ego on an on-ramp at 50 km/h, whose
    acceleration lane ends ~100 m after the merge point, merges at
    v_rec = 60 km/h; an actor at 70 km/h in the target lane arrives beside it
    at the lane change, another drives at 75 km/h in the next lane.
    See ``build`` for the returned ``Scenario``."""
    return build(MERGE, duration, cache=cache, cache_path=cache_path)


def exit_ramp(duration: float = 25.0, *, cache: bool = True, cache_path: str | Path | None = None):
    """The exit task (paper §IV-A): the ego at 80 km/h takes an exit at
    v_rec = 50 km/h; a lead actor 25 m ahead at 55 km/h also exits and slows to
    the exit's 50 km/h; another at 75 km/h in the adjacent lane stays on the
    highway. See ``build`` for the returned ``Scenario``."""
    return build(EXIT, duration, cache=cache, cache_path=cache_path)
