"""Closed loop in SUMO with reactive traffic: a planner drives a SUMO vehicle.

``run(scenario, planner)`` replays the SUMO simulation a traffic scenario was
recorded from (the same network, routes and seed, from ``scenario.meta``) up
to the scenario's start, takes the ego out of SUMO's hands and, every
``execute`` steps, reads the actors around it (a context subscription),
converts them to the scenario's Frenet frame, predicts their motion over the
horizon (``constant_velocity`` by default), plans, and moves the ego along the
first ``execute`` steps of the plan with ``vehicle.moveToXY`` (position and
heading; ``keepRoute=2`` lets the ego stand anywhere, so a plan's sublane
position is kept exactly) and ``vehicle.setSpeed`` (what SUMO's drivers see as
its speed). The other drivers are SUMO's SL2015 / Krauss models: they see the
ego and react to it.

Planners: ``"STG"`` (warm replans from the previous weights, a plan from
scratch when a warm one is infeasible, as ``closed_loop.drive``), ``"MFP"``
(replanned the same way), ``"SL2015"`` (SUMO drives its own ego: the
reference), or any function ``Scenario -> (N+1, 2)`` positions.

One libsumo simulation per process: ``run`` refuses to start while another is
loaded in the process. ``python -m stgjax.cosim_bench`` runs the closed-loop
benchmark over parallel processes (``benchmark``).
"""

from __future__ import annotations

import dataclasses
import functools
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax import frenet, planner
from stgjax.config import PlannerConfig
from stgjax.scenarios import generate, networks, simulate
from stgjax.types import DEFAULT_CAR_SIZE, Scenario

TTC_BOUND = 1.5  # s, nuPlan's time-to-collision bound
Predictor = Callable[[np.ndarray, np.ndarray, int, float], np.ndarray]


@dataclasses.dataclass(frozen=True)
class CosimConfig:
    """One closed-loop run.

    Attributes:
      duration: simulated time after the scenario's start [s]; a run ends
        earlier when the ego reaches the end of its road.
      execute: plan steps executed before each replan.
      replan_iters: optimiser steps of a warm STG replan.
      around: actors are read from SUMO within this distance of the ego [m].
    """

    duration: float = 20.0
    execute: int = 5
    replan_iters: int = 5
    around: float = simulate.AROUND

    def __post_init__(self):
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"CosimConfig.duration={self.duration} must be > 0 s")
        for name in ("execute", "replan_iters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"CosimConfig.{name}={value!r} must be an int >= 1")
        if not self.around > 0:
            raise ValueError(f"CosimConfig.around={self.around} must be > 0 m")


def constant_velocity(sd: np.ndarray, speed: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """The usual baseline prediction: every actor keeps its speed along the
    path and its lateral offset.

    Args:
      sd: (n, 2) actor centres (s, d) now [m]; speed: (n,) along s [m/s].

    Returns:
      (horizon + 1, n, 2) predicted centres, row 0 = now.
    """
    t = np.arange(horizon + 1)[:, None] * dt
    s = sd[None, :, 0] + speed[None] * t
    return np.stack([s, np.broadcast_to(sd[None, :, 1], s.shape)], -1)


@dataclasses.dataclass(frozen=True)
class Run:
    """A closed-loop run, host numpy.

    Attributes:
      planner: its name.
      positions: (T+1, 2) the ego's (s, d) [m] as SUMO reports it, k = 0 the start.
      commanded: (T+1, 2) the positions the planner sent (SL2015: = positions).
      actors: (T+1, M, 2) (s, d) of every vehicle that came within ``around``,
        NaN when out of range; actor_ids: (M,); actor_size: (M, 2) [m];
        actor_speed: (T+1, M) [m/s].
      sumo_collision: (T,) bool, SUMO's own collision detection lists the ego.
      replans: (R,) step index of each (re)plan; cold: (R,) from scratch;
        feasible: (R,) feasible against the prediction; replan_ms: (R,).
      conflict: (R,) a plan feasible against the prediction met a real
        conflict (overlap, or a lead's safety gap entered by the ego) in its
        executed steps.
      dt: [s]; ended: why the run stopped ("duration", "end of road").
    """

    planner: str
    positions: np.ndarray
    commanded: np.ndarray
    actors: np.ndarray
    actor_ids: tuple[str, ...]
    actor_size: np.ndarray
    actor_speed: np.ndarray
    sumo_collision: np.ndarray
    replans: np.ndarray
    cold: np.ndarray
    feasible: np.ndarray
    replan_ms: np.ndarray
    conflict: np.ndarray
    dt: float
    ended: str


# --------------------------------------------------------------------------- SUMO side


def _origin(scenario: Scenario) -> dict:
    """The SUMO run a traffic scenario was recorded from (``scenarios.traffic``)."""
    meta = dict(scenario.meta)
    need = ("ego_id", "t0", "sumo_seed", "density", "net_file")
    missing = [k for k in need if k not in meta]
    if scenario.ego.ndim != 1:
        raise ValueError("cosim.run takes one scenario: use stgjax.index(batch, i)")
    if missing:
        raise ValueError(
            f"scenario.meta lacks {missing}: closed loop replays the SUMO run of a scenario "
            "from stgjax.scenarios.traffic(...) (index it with stgjax.index)"
        )
    if not Path(meta["net_file"]).is_file():
        raise ValueError(f"scenario.meta net_file={meta['net_file']!r} does not exist")
    return meta


def _job(meta: dict) -> simulate.Job:
    """The ``simulate.Job`` that recorded the scenario (``generate.job``)."""
    route = tuple(networks.longest_route(meta["net_file"]))
    return generate.job(meta["net_file"], route, meta["density"], meta["sumo_seed"])


def _centres(
    results: dict, ids: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Context-subscription results -> centres (n, 2), speed (n,), heading
    (n,) [rad, math convention], size (n, 2)."""
    from libsumo import constants as c

    rows = [results[i] for i in ids]
    front = np.asarray([r[c.VAR_POSITION] for r in rows], np.float64).reshape(-1, 2)
    angle = np.deg2rad(np.asarray([r[c.VAR_ANGLE] for r in rows], np.float64))
    size = np.asarray([(r[c.VAR_LENGTH], r[c.VAR_WIDTH]) for r in rows], np.float64).reshape(-1, 2)
    direction = np.stack([np.sin(angle), np.cos(angle)], -1)  # SUMO: 0 = north, clockwise
    centre = front - direction * size[:, :1] / 2
    heading = np.pi / 2 - angle
    speed = np.asarray([r[c.VAR_SPEED] for r in rows], np.float64)
    return centre, speed, heading, size


@functools.lru_cache(maxsize=1)
def _frenet_fns():
    to_frenet = jax.jit(frenet.to_frenet)
    to_xy = jax.jit(frenet.to_cartesian)
    heading = jax.jit(frenet.heading)
    return to_frenet, to_xy, heading


@functools.lru_cache(maxsize=1)
def _feasible_jit():
    from stgjax.metrics import is_feasible

    return jax.jit(is_feasible, static_argnums=2)


# --------------------------------------------------------------------------- planners


class _Policy:
    """Plans the next horizon from a scene; remembers what a warm start needs."""

    def __init__(self, name: str | Callable, cfg: PlannerConfig, cc: CosimConfig, key):
        self.name, self.cfg, self.key = name, cfg, key
        self.few = cfg.replace(iters=cc.replan_iters)
        self.params = self.opt_state = None

    def __call__(self, scene: Scenario) -> tuple[np.ndarray, bool, bool]:
        """(N+1, 2) positions, feasible against the prediction, from scratch."""
        from stgjax.baselines import frenet as mfp

        feasible = _feasible_jit()
        if callable(self.name):
            pos = np.asarray(self.name(scene), np.float64)
            return pos, bool(feasible(jnp.asarray(pos, jnp.float32), scene, self.cfg)), False
        if self.name == "MFP":
            p = mfp.frenet_plan(scene, self.cfg)
            ok = bool(feasible(p.positions, scene, self.cfg)) and bool(p.found)
            return np.asarray(p.positions, np.float64), ok, False
        p = None
        if self.params is not None:
            p = planner.replan(scene, self.few, self.params, self.opt_state)
        cold = p is None or not bool(p.feasible)
        if cold:
            self.key, sub = jax.random.split(self.key)
            p = planner.plan(scene, self.cfg, sub)
        self.params, self.opt_state = p.params, p.opt_state
        return np.asarray(p.positions, np.float64), bool(p.feasible), cold


def run(
    scenario: Scenario,
    planner_name: str | Callable[[Scenario], Any] = "STG",
    cfg: PlannerConfig | None = None,
    cc: CosimConfig | None = None,
    key: jax.Array | None = None,
    *,
    predictor: Predictor = constant_velocity,
) -> Run:
    """Drives ``scenario``'s ego in closed loop in SUMO (see the module docstring).

    Args:
      scenario: one scenario of ``stgjax.scenarios.traffic`` (``stgjax.index``).
      planner_name: ``"STG"``, ``"MFP"``, ``"SL2015"`` or a function from a
        ``Scenario`` to (N+1, 2) positions.
      cfg: the planner's config (default ``PlannerConfig()``).
      cc: the run's ``CosimConfig``.
      key: PRNG key of STG's plans from scratch.
      predictor: ``(sd (n, 2), speed (n,), horizon, dt) -> (N+1, n, 2)``.

    Raises:
      ValueError: a scenario without its SUMO origin, an unknown planner, an
        ego that is not in the simulation at the scenario's start, a network
        without the route, or a libsumo simulation already running here.
    """
    import libsumo
    import sumolib
    from libsumo import constants as c

    cfg = PlannerConfig() if cfg is None else cfg
    cc = CosimConfig() if cc is None else cc
    if not (callable(planner_name) or planner_name in ("STG", "MFP", "SL2015")):
        raise ValueError(f"planner={planner_name!r}: use 'STG', 'MFP', 'SL2015' or a function")
    planner.check_inputs(scenario, cfg, batched=False)
    meta = _origin(scenario)
    if cc.execute > cfg.horizon:
        raise ValueError(f"CosimConfig.execute={cc.execute} exceeds the horizon {cfg.horizon}")
    if libsumo.simulation.isLoaded():
        raise ValueError(
            "a libsumo simulation is already running in this process (one per process)"
        )
    job = _job(meta)
    net = sumolib.net.readNet(job.net_file)
    route_length = sum(net.getEdge(e).getLength() for e in job.route)
    to_frenet, to_xy, heading_at = _frenet_fns()
    path = scenario.reference_path
    path_end = float(np.asarray(path.s)[np.asarray(path.valid)][-1])
    dt, n = cfg.dt, cfg.horizon
    ego_id = meta["ego_id"]
    steps = int(round(cc.duration / dt))
    k0 = int(round(meta["t0"] / simulate.STEP))
    name = (
        planner_name
        if isinstance(planner_name, str)
        else getattr(planner_name, "__name__", "custom")
    )
    policy = (
        None
        if planner_name == "SL2015"
        else _Policy(planner_name, cfg, cc, planner.default_key(key))
    )
    ego_len = float(scenario.ego_size[0])

    positions, commanded, speeds, seen, collided = [], [], [], [], []
    replans, colds, feas, times, conflicts = [], [], [], [], []
    ended = "duration"
    with tempfile.TemporaryDirectory() as tmp:
        routes = Path(tmp) / "r.rou.xml"
        routes.write_text(simulate.routes_xml(job, route_length))
        end = (k0 + 2) * simulate.STEP + cc.duration + 1.0
        libsumo.start(simulate.sumo_args(job.sumo, job.net_file, routes, end, seed=job.seed))
        try:
            for _ in range(k0 + 1):  # the recording's row k0 is the state after k0 + 1 steps
                libsumo.simulationStep()
            if ego_id not in libsumo.vehicle.getIDList():
                raise ValueError(
                    f"ego_id={ego_id!r} is not in the simulation at t0={meta['t0']} s: the "
                    "scenario's meta does not match its SUMO run"
                )
            v = libsumo.vehicle
            variables = [c.VAR_POSITION, c.VAR_SPEED, c.VAR_ANGLE, c.VAR_LENGTH, c.VAR_WIDTH]
            v.subscribeContext(ego_id, c.CMD_GET_VEHICLE_VARIABLE, cc.around, variables)
            v.subscribe(ego_id, variables)
            if policy is not None:
                v.setSpeedMode(ego_id, 0)
                v.setLaneChangeMode(ego_id, 0)
            state = np.asarray(scenario.ego, np.float64)  # (s, d, s_dot, d_dot)
            accel = np.asarray(scenario.ego_accel, np.float64)
            plan_pos = None
            k = 0

            def observe():
                ego_row = v.getSubscriptionResults(ego_id)
                xy, spd, _, _ = _centres({ego_id: ego_row}, [ego_id])
                around = v.getContextSubscriptionResults(ego_id)
                ids = sorted(i for i in around if i != ego_id)
                sd_ego = np.asarray(to_frenet(jnp.asarray(xy, jnp.float32), path), np.float64)[0]
                if not ids:
                    return (
                        sd_ego,
                        float(spd[0]),
                        ids,
                        np.zeros((0, 2)),
                        np.zeros(0),
                        np.zeros((0, 2)),
                        np.zeros(0),
                    )
                cen, sp, head, size = _centres(around, ids)
                sd = np.asarray(to_frenet(jnp.asarray(cen, jnp.float32), path), np.float64)
                path_head = np.asarray(heading_at(jnp.asarray(sd[:, 0], jnp.float32), path))
                along = sp * np.cos(head - path_head)
                return sd_ego, float(spd[0]), ids, sd, along, size, sp

            # the first state: the scenario's (subscriptions report at once)
            sd_ego, spd, ids, sd, along, size, _ = observe()
            state = np.array([sd_ego[0], sd_ego[1], spd, 0.0])
            positions.append(sd_ego)
            commanded.append(sd_ego)
            seen.append(dict(zip(ids, map(tuple, sd), strict=True)))
            speeds.append(dict(zip(ids, along.tolist(), strict=True)))
            sizes = dict(zip(ids, map(tuple, size), strict=True))
            while k < steps:
                if state[0] + state[2] * n * dt > path_end or ego_id not in v.getIDList():
                    ended = "end of road"
                    break
                if policy is not None:
                    scene = _scene(scenario, state, accel, sd, along, size, predictor, n, dt)
                    t0 = time.perf_counter()
                    plan_pos, ok, cold = policy(scene)
                    times.append(1e3 * (time.perf_counter() - t0))
                    replans.append(k)
                    colds.append(cold)
                    feas.append(ok)
                conflict = False
                for j in range(1, cc.execute + 1):
                    if k >= steps:
                        break
                    if policy is not None:
                        target = plan_pos[j]
                        vel = (plan_pos[j] - plan_pos[j - 1]) / dt
                        s_head = float(heading_at(jnp.float32(target[0]), path))
                        theta = s_head + np.arctan2(vel[1], max(vel[0], 1e-3))
                        centre = np.asarray(
                            to_xy(jnp.asarray(target, jnp.float32), path), np.float64
                        )
                        front = centre + np.array([np.cos(theta), np.sin(theta)]) * ego_len / 2
                        angle = float(np.degrees(np.pi / 2 - theta) % 360.0)
                        v.moveToXY(
                            ego_id,
                            "",
                            -1,
                            float(front[0]),
                            float(front[1]),
                            angle=angle,
                            keepRoute=2,
                        )
                        v.setSpeed(ego_id, float(np.hypot(*vel)))
                    libsumo.simulationStep()
                    k += 1
                    collided.append(ego_id in libsumo.simulation.getCollidingVehiclesIDList())
                    if ego_id not in v.getIDList():
                        ended = "end of road"
                        break
                    sd_ego, spd, ids, sd, along, size, _ = observe()
                    positions.append(sd_ego)
                    commanded.append(plan_pos[j] if policy is not None else sd_ego)
                    seen.append(dict(zip(ids, map(tuple, sd), strict=True)))
                    speeds.append(dict(zip(ids, along.tolist(), strict=True)))
                    sizes.update(zip(ids, map(tuple, size), strict=True))
                    if policy is not None:
                        conflict |= _conflict(positions[-1], sd, size, scenario, cfg)
                if ended != "duration":
                    break
                if policy is not None:
                    conflicts.append(conflict and feas[-1])
                    j = min(j, cc.execute)
                    vel = (plan_pos[j] - plan_pos[j - 1]) / dt
                    prev = (plan_pos[j - 1] - plan_pos[j - 2]) / dt if j >= 2 else state[2:]
                    state = np.array([plan_pos[j, 0], plan_pos[j, 1], vel[0], vel[1]])
                    accel = (vel - prev) / dt
                else:
                    prev_speed = state[2]
                    state = np.array([sd_ego[0], sd_ego[1], spd, 0.0])
                    accel = np.array([(spd - prev_speed) / dt, 0.0])
        finally:
            libsumo.close()
    all_ids = tuple(sorted({i for row in seen for i in row}))
    slot = {i: m for m, i in enumerate(all_ids)}
    actors = np.full((len(seen), len(all_ids), 2), np.nan)
    actor_speed = np.full((len(seen), len(all_ids)), np.nan)
    for t, (row, sp_row) in enumerate(zip(seen, speeds, strict=True)):
        for i, xy in row.items():
            actors[t, slot[i]] = xy
            actor_speed[t, slot[i]] = sp_row[i]
    return Run(
        planner=name,
        positions=np.asarray(positions),
        commanded=np.asarray(commanded),
        actors=actors,
        actor_ids=all_ids,
        actor_size=np.asarray([sizes[i] for i in all_ids]).reshape(-1, 2),
        actor_speed=actor_speed,
        sumo_collision=np.asarray(collided, bool),
        replans=np.asarray(replans, int),
        cold=np.asarray(colds, bool),
        feasible=np.asarray(feas, bool),
        replan_ms=np.asarray(times),
        conflict=np.asarray(conflicts, bool),
        dt=dt,
        ended=ended,
    )


def _scene(
    template: Scenario, state, accel, sd, along, size, predictor, n: int, dt: float
) -> Scenario:
    """The planner's scenario now: the ego's state, the actors as predicted."""
    a = template.max_actors
    order = np.argsort(np.abs(sd[:, 0] - state[0]))[:a] if len(sd) else np.zeros(0, int)
    sd, along, size = sd[order], along[order], size[order]
    m = len(order)
    pred = predictor(sd, along, n, dt) if m else np.zeros((n + 1, 0, 2))
    actors = np.zeros((n + 1, a, 2), np.float32)
    actors[:, :m] = pred
    speed = np.zeros((n + 1, a), np.float32)
    speed[:, :m] = np.gradient(pred[..., 0], dt, axis=0) if m else 0.0
    valid = np.zeros((n + 1, a), bool)
    valid[:, :m] = True
    sizes = np.tile(np.float32(DEFAULT_CAR_SIZE), (a, 1))
    sizes[:m] = size
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return template.replace(
        ego=f32(state),
        ego_accel=f32(accel),
        actors=f32(actors),
        actor_speed=f32(speed),
        actor_valid=jnp.asarray(valid),
        actor_size=f32(sizes),
        sl2015=f32(np.repeat(state[None, :2], n + 1, 0)),
        sl2015_valid=jnp.asarray(False),
        meta=(),
    )


def _conflict(ego_sd, sd, size, scenario: Scenario, cfg: PlannerConfig) -> bool:
    """The ego overlaps an actor, or is inside a same-lane lead's safety gap."""
    if not len(sd):
        return False
    ego_size = np.asarray(scenario.ego_size, np.float64)
    reach = (ego_size + size) / 2
    delta = sd - ego_sd
    overlap = np.any((np.abs(delta[:, 0]) < reach[:, 0]) & (np.abs(delta[:, 1]) < reach[:, 1]))
    lead = (delta[:, 0] > 0) & (np.abs(delta[:, 1]) < reach[:, 1])
    gap = delta[:, 0] - reach[:, 0]
    s_safe = float(scenario.limits.s_safe)
    return bool(overlap or np.any(lead & (gap < s_safe)))


# --------------------------------------------------------------------------- metrics


def score(r: Run, scenario: Scenario) -> dict[str, float]:
    """Closed-loop metrics of a run (nuPlan's names where they mean the same).

    Returns:
      collision_sumo (SUMO's own detection), collision (rectangle overlap in
      the Frenet frame; nuPlan: no_ego_at_fault_collisions, here any),
      ttc_min [s] and time_ttc_below_1_5_s [s] (nuPlan:
      time_to_collision_within_bound), time_in_safety_gap [s], progress [m]
      (nuPlan: ego_progress_along_expert_route, here along the path),
      discomfort [m/s^3] (the paper's mean |jerk|), max_accel_long,
      max_accel_lat [m/s^2], max_jerk [m/s^3] (nuPlan: ego_is_comfortable),
      lane_offset [m] (mean |d - nearest lane centre|), lane_changes,
      fallbacks (warm replans replaced by plans from scratch), conflicts
      (plans feasible against the prediction that met a real conflict),
      driven_s [s].
    """
    dt = r.dt
    pos = r.positions
    vel = np.diff(pos, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    jerk = np.diff(acc, axis=0) / dt
    ego_size = np.asarray(scenario.ego_size, np.float64)
    reach = (ego_size + r.actor_size) / 2 if len(r.actor_ids) else np.zeros((0, 2))
    delta = r.actors - pos[:, None]
    near = np.isfinite(delta[..., 0])
    overlap = (
        near
        & (np.abs(np.nan_to_num(delta[..., 0], nan=1e9)) < reach[:, 0])
        & (np.abs(np.nan_to_num(delta[..., 1], nan=1e9)) < reach[:, 1])
    )
    ahead = (
        near
        & (np.nan_to_num(delta[..., 0], nan=-1) > 0)
        & (np.abs(np.nan_to_num(delta[..., 1], nan=1e9)) < reach[:, 1])
    )
    gap = np.nan_to_num(delta[..., 0], nan=1e9) - reach[:, 0]
    ego_speed = np.concatenate([[vel[0, 0] if len(vel) else 0.0], vel[:, 0]])
    closing = ego_speed[:, None] - np.nan_to_num(r.actor_speed)
    ttc = np.where(
        ahead & (closing > 0), np.maximum(gap, 0) / np.where(closing > 0, closing, 1), np.inf
    )
    ttc_t = ttc.min(axis=1) if ttc.size else np.full(len(pos), np.inf)
    s_safe = float(scenario.limits.s_safe)
    in_gap = (ahead & (gap < s_safe)).any(axis=1) if ahead.size else np.zeros(len(pos), bool)
    centres = np.asarray(scenario.lane_centers)[np.asarray(scenario.lane_valid)]
    lane = np.argmin(np.abs(pos[:, 1:2] - centres[None]), axis=1)
    offset = np.abs(pos[:, 1] - centres[lane])
    jn = np.linalg.norm(jerk, axis=-1)
    return dict(
        collision_sumo=bool(r.sumo_collision.any()),
        collision=bool(overlap.any()),
        ttc_min=float(ttc_t.min()),
        time_ttc_below_1_5_s=float(np.sum(ttc_t < TTC_BOUND) * dt),
        time_in_safety_gap=float(np.sum(in_gap) * dt),
        progress=float(pos[-1, 0] - pos[0, 0]),
        discomfort=float(jn.mean()) if jn.size else 0.0,
        max_accel_long=float(np.abs(acc[:, 0]).max()) if acc.size else 0.0,
        max_accel_lat=float(np.abs(acc[:, 1]).max()) if acc.size else 0.0,
        max_jerk=float(jn.max()) if jn.size else 0.0,
        lane_offset=float(offset.mean()),
        lane_changes=int(np.sum(np.diff(lane) != 0)),
        fallbacks=int(np.sum(r.cold[1:])) if r.cold.size else 0,
        conflicts=int(np.sum(r.conflict)),
        driven_s=float((len(pos) - 1) * dt),
    )
