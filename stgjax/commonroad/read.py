"""A CommonRoad scenario and planning problem as a ``Scenario`` (``read``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from commonroad.common.file_reader import CommonRoadFileReader
from commonroad.common.solution import VehicleType
from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

import stgjax
from stgjax.core import frenet
from stgjax.core.types import Scenario

VEHICLE = VehicleType.BMW_320i  # CommonRoad's vehicle type 2
BEHIND = 60.0  # m of reference path kept behind the ego (for the actors behind it)
SPACING = 2.0  # m between the reference path's vertices
SMOOTHING = 4.0  # m, the Gaussian that smooths a recorded centre line
MAX_POINTS = 512  # the path's padding: every file of one padding shares one compile


@dataclasses.dataclass(frozen=True)
class Problem:
    """What ``read`` knows of the file besides the ``Scenario``.

    Attributes:
      file: the CommonRoad file; benchmark_id: its benchmark id.
      scenario, planning_problems: commonroad-io's objects, for the checks.
      planning_problem_id: the planned problem's id.
      lanelets: the reference path's lanelet ids, from behind the ego on.
      v_max: the speed limit read from the map [m/s] (None: none found,
        ``Limits``' default applies).
      notes: what the reader had to approximate or report.
    """

    file: Path
    benchmark_id: str
    scenario: Any
    planning_problems: Any
    planning_problem_id: int
    lanelets: tuple[int, ...]
    v_max: float | None
    notes: tuple[str, ...]


def _value(x: Any) -> Any:
    """A state's value: a shape's centre, an interval's middle, else itself."""
    if hasattr(x, "center"):
        return np.asarray(x.center, np.float64)
    if hasattr(x, "start") and hasattr(x, "end"):
        return 0.5 * (float(x.start) + float(x.end))
    return x


def smooth(xy: np.ndarray, sigma: float = SMOOTHING) -> np.ndarray:
    """(P, 2) polyline -> the same line smoothed along its arc length by a
    Gaussian of ``sigma`` metres [m], sampled every ``SPACING`` / 4 m.

    Recorded maps draw a lane's centre with vertex noise (NGSIM US-101's
    heading wanders by a few hundredths of a radian within 10 m); a vehicle
    that follows it exactly must steer faster than its steering rate allows.
    Smoothing over a few metres moves a highway's centre line by
    sigma^2 kappa / 2 (a few centimetres at a 200 m radius)."""
    dense = frenet.resample(xy, SPACING / 4)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    # keep the ends in place: mirror the line through its end points
    lo, hi = 2 * dense[0] - dense[::-1], 2 * dense[-1] - dense[::-1]
    ext = np.concatenate([lo[:-1], dense, hi[1:]])
    s_ext = np.concatenate([-s[::-1][:-1], s, 2 * s[-1] - s[::-1][1:]])
    w = np.exp(-0.5 * ((s[:, None] - s_ext[None, :]) / sigma) ** 2)
    return (w @ ext) / w.sum(axis=1, keepdims=True)


def _chain(
    net: Any, first: int, position: np.ndarray, ahead: float
) -> tuple[list[int], np.ndarray]:
    """The ego's lanelet with predecessors up to ``BEHIND`` m behind the ego
    and successors up to ``ahead`` m ahead of it (the first of each): their
    ids and centre line."""
    lanelet = net.find_lanelet_by_id(first)
    into = float(
        lanelet.distance[np.argmin(np.linalg.norm(lanelet.center_vertices - position, axis=1))]
    )
    ids, back = [first], into
    while lanelet.predecessor and back < BEHIND:
        lanelet = net.find_lanelet_by_id(lanelet.predecessor[0])
        if lanelet.lanelet_id in ids:
            break
        ids.insert(0, lanelet.lanelet_id)
        back += lanelet.distance[-1]
    lanelet = net.find_lanelet_by_id(first)
    on = float(lanelet.distance[-1]) - into
    while lanelet.successor and on < ahead:
        lanelet = net.find_lanelet_by_id(lanelet.successor[0])
        if lanelet.lanelet_id in ids:
            break
        ids.append(lanelet.lanelet_id)
        on += lanelet.distance[-1]
    return ids, np.concatenate([net.find_lanelet_by_id(i).center_vertices for i in ids])


def _window(line: np.ndarray, position: np.ndarray, ahead: float) -> np.ndarray:
    """The part of a (P, 2) path of vertices ``SPACING`` apart from ``BEHIND``
    m behind the vertex nearest ``position`` to ``ahead`` m ahead of it, at
    most ``MAX_POINTS`` vertices (a longer path ends there: a closed loop's
    "end of road")."""
    k = int(np.argmin(np.linalg.norm(line - position, axis=1)))
    lo = max(0, k - int(np.ceil(BEHIND / SPACING)))
    hi = k + int(np.ceil(ahead / SPACING)) + 1
    return line[lo:hi][:MAX_POINTS]


def _drop_own_recording(scenario: Any, position: np.ndarray, t0: int) -> list[int]:
    """Removes from ``scenario`` the dynamic obstacles that are the ego's own
    recording (some files keep the recorded vehicle the planning problem
    replaces: its state at the initial step lies within 0.1 m of the ego's);
    returns their ids."""
    own = []
    for ob in list(scenario.dynamic_obstacles):
        state = ob.state_at_time(t0)
        if state is not None and np.linalg.norm(_value(state.position) - position) < 0.1:
            scenario.remove_obstacle(ob)
            own.append(ob.obstacle_id)
    return own


def _ego_lanelet(net: Any, position: np.ndarray, heading: float) -> int:
    """The lanelet under the ego whose direction is nearest its heading."""
    ids = net.find_lanelet_by_position([position])[0]
    if not ids:
        raise ValueError(f"the planning problem's initial position {position} is on no lanelet")

    def misalignment(i: int) -> float:
        c = net.find_lanelet_by_id(i).center_vertices
        k = int(np.argmin(np.linalg.norm(c - position, axis=1)))
        k = min(k, len(c) - 2)
        d = c[k + 1] - c[k]
        return abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - heading))))

    return min(ids, key=misalignment)


def _frenet_line(xy: np.ndarray, path: frenet.ReferencePath) -> np.ndarray:
    """(P, 2) Cartesian polyline -> its (Q, 2) (s, d) on ``path``, resampled and
    padded to ``MAX_POINTS`` first so that every call shares one compile."""
    xy = frenet.resample(xy, SPACING)[:MAX_POINTS]
    padded = np.concatenate([xy, np.repeat(xy[-1:], MAX_POINTS - len(xy), 0)])
    return np.asarray(frenet.to_frenet(jnp.asarray(padded, jnp.float32), path))[: len(xy)]


def _at(sd: np.ndarray, s: np.ndarray) -> np.ndarray:
    """d of a Frenet line at ``s`` (held beyond its ends)."""
    order = np.argsort(sd[:, 0])
    return np.interp(s, sd[order, 0], sd[order, 1])


def _lanes(net: Any, ego_lanelet: int, path: frenet.ReferencePath, s0: float, reach: float):
    """The road beside the ego: lane centres' d at the ego's s, their mean
    width there, and the road's (right, left) edges, the narrowest over
    [s0 - 10, s0 + reach] m (the outer lanelets' bounds), from the ego's
    lanelet and those beside it in the same direction."""
    lane = net.find_lanelet_by_id(ego_lanelet)
    found = [lane]
    for side, same in (
        ("adj_left", "adj_left_same_direction"),
        ("adj_right", "adj_right_same_direction"),
    ):
        cur = lane
        while getattr(cur, side) is not None and getattr(cur, same):
            cur = net.find_lanelet_by_id(getattr(cur, side))
            if cur in found:
                break
            found.append(cur)
    centres = [float(_at(_frenet_line(la.center_vertices, path), s0)) for la in found]
    lefts = [_frenet_line(la.left_vertices, path) for la in found]
    rights = [_frenet_line(la.right_vertices, path) for la in found]
    widths = [float(_at(lo, s0) - _at(ri, s0)) for lo, ri in zip(lefts, rights, strict=True)]

    def narrowest(sd: np.ndarray, pick: Any) -> float:
        inside = np.linspace(max(s0 - 10.0, sd[:, 0].min()), min(s0 + reach, sd[:, 0].max()), 64)
        return float(pick(_at(sd, inside)))

    left = narrowest(lefts[int(np.argmax(centres))], np.min)
    right = narrowest(rights[int(np.argmin(centres))], np.max)
    return np.sort(np.asarray(centres)), float(np.mean(widths)), (right, left)


def _speed_limit(net: Any, ids: list[int]) -> float | None:
    """The lowest MAX_SPEED sign on the path's lanelets [m/s], or None."""
    limits = []
    for i in ids:
        for sign_id in net.find_lanelet_by_id(i).traffic_signs:
            for element in net.find_traffic_sign_by_id(sign_id).traffic_sign_elements:
                if (
                    element.traffic_sign_element_id.name == "MAX_SPEED"
                    and element.additional_values
                ):
                    limits.append(float(element.additional_values[0]))
    return min(limits) if limits else None


def _actors(scenario: Any, t0: int, horizon: int, dt: float) -> tuple[np.ndarray, ...]:
    """Every obstacle's centre (N+1, M, 2) [m], orientation and speed (N+1, M),
    valid (N+1, M) and size (M, 2), resampled from the recording's dt to
    ``dt`` (linear between recorded steps; outside the recording invalid)."""
    obstacles = list(scenario.dynamic_obstacles) + list(scenario.static_obstacles)
    n1, m = horizon + 1, len(obstacles)
    xy, yaw = np.zeros((n1, m, 2)), np.zeros((n1, m))
    speed, valid = np.zeros((n1, m)), np.zeros((n1, m), bool)
    size = np.zeros((m, 2))
    for j, ob in enumerate(obstacles):
        shape = ob.obstacle_shape
        size[j] = (getattr(shape, "length", 4.5), getattr(shape, "width", 1.8))
        for k in range(n1):
            step = t0 + k * dt / scenario.dt
            lo, hi = int(np.floor(step + 1e-9)), int(np.ceil(step - 1e-9))
            a, b = ob.state_at_time(lo), ob.state_at_time(hi)
            if a is None or b is None:
                continue
            w = step - lo
            pa, pb = _value(a.position), _value(b.position)
            xy[k, j] = (1 - w) * pa + w * pb
            ya, yb = float(_value(a.orientation)), float(_value(b.orientation))
            yaw[k, j] = ya + w * np.angle(np.exp(1j * (yb - ya)))
            va, vb = (float(_value(getattr(s, "velocity", 0.0) or 0.0)) for s in (a, b))
            speed[k, j] = (1 - w) * va + w * vb
            valid[k, j] = True
    return xy, yaw, speed, valid, size


def tracks(
    scenario: Any, path: frenet.ReferencePath, t0: int, steps: int, dt: float
) -> tuple[np.ndarray, ...]:
    """Every obstacle's recorded track on ``path`` from the file's time step
    ``t0``, resampled to ``dt`` [s] (``_actors``): (steps+1, M, 2) Frenet
    centres [m], (steps+1, M) speed along s [m/s], (steps+1, M) valid (recorded
    then, and within the path's length: gaps and the ends are invalid), (M, 2)
    size [m] and (M,) obstacle ids."""
    xy, yaw, speed, valid, size = _actors(scenario, t0, steps, dt)
    sd, valid = frenet.track(np.where(valid[..., None], xy, np.nan), path)
    s_heading = np.asarray(frenet.heading(jnp.asarray(sd[..., 0], jnp.float32), path))
    along = np.where(valid, speed * np.cos(yaw - s_heading), 0.0)
    ids = np.asarray(
        [ob.obstacle_id for ob in [*scenario.dynamic_obstacles, *scenario.static_obstacles]], int
    )
    return sd, along, valid, size, ids


def recording_steps(scenario: Any, t0: int, dt: float) -> int:
    """How many steps of ``dt`` [s] the file's obstacles are recorded for
    after its time step ``t0``."""
    last = max(
        (ob.prediction.final_time_step for ob in scenario.dynamic_obstacles if ob.prediction),
        default=t0,
    )
    return int(np.floor((last - t0) * scenario.dt / dt + 1e-9))


def read(
    file: str | Path,
    *,
    horizon: int = 50,
    dt: float = 0.1,
    max_actors: int = 24,
    planning_problem_id: int | None = None,
    duration: float = 0.0,
) -> tuple[Scenario, Problem]:
    """A CommonRoad file's planning problem as a ``Scenario`` (instantaneous
    initial speed) and the ``Problem`` that writes and checks its solutions.

    Actors are the ``max_actors`` obstacles nearest the ego over the horizon
    whose centre lies on the road (within a lane width of the outer lanes).
    ``duration`` [s]: how long a closed loop drives along the recording
    (``drive``); the reference path reaches that much farther.

    Raises:
      ValueError: the file's planning problem cannot be read as a lane-based
        scene (no lanelet under the ego, an unknown planning problem id).
    """
    file = Path(file)
    cr, problems = CommonRoadFileReader(str(file)).open()
    pps = problems.planning_problem_dict
    pid = next(iter(pps)) if planning_problem_id is None else planning_problem_id
    if pid not in pps:
        raise ValueError(f"planning_problem_id={pid}: the file has {sorted(pps)}")
    init = pps[pid].initial_state
    position, heading = np.asarray(init.position, np.float64), float(init.orientation)
    v0, a0 = float(init.velocity), float(getattr(init, "acceleration", 0.0) or 0.0)
    net = cr.lanelet_network
    first = _ego_lanelet(net, position, heading)
    ahead = max(v0, 10.0) * (horizon * dt + duration) * 1.5 + 50.0
    ids, centre = _chain(net, first, position, ahead)
    line = _window(frenet.resample(smooth(centre), SPACING), position, ahead)
    path = frenet.ReferencePath.from_polyline(line, max_points=MAX_POINTS)
    s0, d0 = (float(x) for x in frenet.to_frenet(jnp.asarray(position, jnp.float32), path))
    rel = heading - float(frenet.heading(jnp.float32(s0), path))
    reach = max(v0, 10.0) * horizon * dt
    centres, width, edges = _lanes(net, first, path, s0, reach)
    notes = []
    for own in _drop_own_recording(cr, position, int(init.time_step)):
        notes.append(f"obstacle {own} is the ego's own recording: removed")
    v_max = _speed_limit(net, ids)
    vd = VehicleDynamics.KS(VEHICLE).parameters
    # the steering rate over the wheelbase bounds the rate of the path's
    # curvature; the drive's power, a_max v_switch, the acceleration at speed
    vehicle = dict(
        curvature_rate_max=float(vd.steering.v_max) / float(vd.a + vd.b),
        accel_power=float(vd.longitudinal.a_max) * float(vd.longitudinal.v_switch),
    )
    limits = stgjax.Limits.create(**vehicle, **({} if v_max is None else dict(v_max=v_max)))
    if v0 > float(limits.v_max):
        notes.append(f"the ego starts at {v0:.2f} m/s, above the limit {float(limits.v_max):.2f}")
    sd, s_speed, valid, size, _ = tracks(cr, path, int(init.time_step), horizon, dt)
    road = (centres.min() - 1.5 * width, centres.max() + 1.5 * width)
    valid &= (sd[..., 1] > road[0]) & (sd[..., 1] < road[1])
    near = np.where(valid, np.abs(sd[..., 0] - s0), np.inf).min(axis=0)
    keep = [j for j in np.argsort(near) if np.isfinite(near[j])][:max_actors]
    meta = dict(source="commonroad", benchmark_id=str(cr.scenario_id), file=str(file))
    scenario = stgjax.make_scenario(
        ego=[s0, d0, v0 * np.cos(rel), v0 * np.sin(rel)],
        actors=np.where(valid[..., keep, None], sd[:, keep], 0.0),
        actor_speed=np.where(valid[:, keep], s_speed[:, keep], 0.0),
        actor_size=size[keep].reshape(-1, 2),
        actor_valid=valid[:, keep],
        ego_accel=[a0 * np.cos(rel), a0 * np.sin(rel)],
        ego_size=(vd.l, vd.w),
        lane_centers=centres,
        lane_width=width,
        road_edges=edges,
        limits=limits,
        reference_path=path,
        horizon=horizon,
        dt=dt,
        instantaneous=True,
        max_actors=max_actors,
        meta=meta,
    )
    problem = Problem(file, str(cr.scenario_id), cr, problems, pid, tuple(ids), v_max, tuple(notes))
    return scenario, problem
