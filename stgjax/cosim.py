"""Closed loop in SUMO with reactive traffic: a planner drives a SUMO vehicle.

``run(scenario, planner)`` replays the SUMO simulation a traffic scenario was
recorded from (the same network, routes and seed, from ``scenario.meta``) up
to the scenario's start, takes the ego out of SUMO's hands and drives it with
the controller of ``stgjax.control`` in a ``sumo_world.SumoWorld``: every
step it reads the actors around the ego (a context subscription), converts
them to the scenario's Frenet frame, predicts their motion over the horizon
(``DEFAULT_PREDICTOR``: the acceleration of the last 0.5 s held for 2 s);
the controller replans every ``execute`` steps (warm STG replans, a plan
from scratch when a warm one is infeasible) and brakes with its fail-safe
when no plan is feasible or the ego is critically close to its lead
(checked every step); the ego is moved with ``vehicle.moveToXY`` (position
and heading; ``keepRoute=2`` lets the ego stand anywhere, so a plan's
sublane position is kept exactly) and ``vehicle.setSpeed`` (what SUMO's
drivers see as its speed). The other drivers are SUMO's SL2015 / Krauss
models: they see the ego and react to it.

Scripted actor events (``Event``: a lead that brakes, a car that cuts in)
make stress runs. Planners: ``"STG"``, ``"MFP"``, ``"SL2015"`` (SUMO
drives its own ego: the reference), or any function ``Scenario -> (N+1, 2)``
positions.

One libsumo simulation per process: ``run`` refuses to start while another is
loaded in the process. ``python -m stgjax.cosim_bench`` runs the closed-loop
benchmark over parallel processes (``benchmark``).
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax import checks, control, predict, safety
from stgjax.config import PlannerConfig
from stgjax.scenarios import generate, networks, simulate
from stgjax.sumo_world import DEFAULT_PREDICTOR, Event, SumoWorld, lead_gaps
from stgjax.types import Scenario

__all__ = ["DEFAULT_PREDICTOR", "CosimConfig", "Event", "Run", "run", "score"]

TTC_BOUND = 1.5  # s, nuPlan's time-to-collision bound
Predictor = predict.Predictor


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
        conflict (overlap, or the ego inside a lead's safe distance,
        ``safety``) in its executed steps.
      failsafe: (R,) the fail-safe (``control.safeguard``) replaced the plan.
      plans: (R, N+1, 2) the positions executed from each replan (the plan,
        or the fail-safe's) [m]; predicted: (R, N+1, A, 2) the actors as the
        planner saw them at each replan, NaN in empty slots [m].
      ego_speed: (T+1,) the ego's speed as SUMO reports it [m/s].
      events: one dict per scripted ``Event``: its kind and time, the actor
        (None when no actor fitted), the step it engaged (the braking's start;
        the first step the cut-in car is the ego's lead), the gap [m] and the
        ego's and the actor's speeds [m/s] then, and whether braking at the
        emergency ``limits.a_brake`` from then avoids a collision.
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
    failsafe: np.ndarray
    plans: np.ndarray
    predicted: np.ndarray
    ego_speed: np.ndarray
    events: tuple[dict, ...]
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


def run(
    scenario: Scenario,
    planner_name: str | Callable[[Scenario], Any] = "STG",
    cfg: PlannerConfig | None = None,
    cc: CosimConfig | None = None,
    key: jax.Array | None = None,
    *,
    predictor: Predictor = DEFAULT_PREDICTOR,
    events: tuple[Event, ...] = (),
) -> Run:
    """Drives ``scenario``'s ego in closed loop in SUMO (see the module docstring).

    Args:
      scenario: one scenario of ``stgjax.scenarios.traffic`` (``stgjax.index``).
      planner_name: ``"STG"``, ``"MFP"``, ``"SL2015"`` or a function from a
        ``Scenario`` to (N+1, 2) positions.
      cfg: the planner's config (default ``PlannerConfig()``).
      cc: the run's ``CosimConfig``.
      key: PRNG key of STG's plans from scratch.
      predictor: ``predict.Predictor``, ``(sd (n, 2), speed (n,), accel (n,),
        horizon, dt) -> (N+1, n, 2)``; by default the measured acceleration held
        for 2 s (``predict.held_acceleration``). The acceleration is measured
        as the change of speed over the last ``sumo_world.ACCEL_WINDOW`` steps.
      events: scripted actor events (``Event``).

    Raises:
      ValueError: a scenario without its SUMO origin, an unknown planner, an
        ego that is not in the simulation at the scenario's start, a network
        without the route, a run shorter than one step, or a libsumo
        simulation already running here.
    """
    import libsumo
    import sumolib

    cfg = PlannerConfig() if cfg is None else cfg
    cc = CosimConfig() if cc is None else cc
    if not (callable(planner_name) or planner_name in ("STG", "MFP", "SL2015")):
        raise ValueError(f"planner={planner_name!r}: use 'STG', 'MFP', 'SL2015' or a function")
    if not all(isinstance(e, Event) for e in events):
        raise ValueError("events must be a tuple of stgjax.cosim.Event")
    checks.check_inputs(scenario, cfg, batched=False)
    meta = _origin(scenario)
    if cc.execute > cfg.horizon:
        raise ValueError(f"CosimConfig.execute={cc.execute} exceeds the horizon {cfg.horizon}")
    steps = int(round(cc.duration / cfg.dt))
    if steps < 1:
        raise ValueError(
            f"CosimConfig.duration={cc.duration} s is shorter than one step of {cfg.dt} s"
        )
    if libsumo.simulation.isLoaded():
        raise ValueError(
            "a libsumo simulation is already running in this process (one per process)"
        )
    controller = (
        None
        if planner_name == "SL2015"
        else control.Controller(planner_name, cfg, cc.execute, cc.replan_iters)
    )
    job = _job(meta)
    net = sumolib.net.readNet(job.net_file)
    route_length = sum(net.getEdge(e).getLength() for e in job.route)
    ego_id = meta["ego_id"]
    k0 = int(round(meta["t0"] / simulate.STEP))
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
            world = SumoWorld(ego_id, scenario, cfg, predictor, events, cc.around)
            if controller is None:
                world.drive_itself(steps)
                trace = None
            else:
                libsumo.vehicle.setSpeedMode(ego_id, 0)
                libsumo.vehicle.setLaneChangeMode(ego_id, 0)
                o = world.obs
                start = np.array([o.ego_sd[0], o.ego_sd[1], o.ego_speed, 0.0])
                trace = control.run(world, controller, start, scenario.ego_accel, steps, key)
        finally:
            libsumo.close()
    name = "SL2015" if controller is None else controller.name
    return _pack(name, cfg.dt, world, trace)


def _pack(name: str, dt: float, world: SumoWorld, trace: control.Trace | None) -> Run:
    """A ``Run`` from what the world observed and the controller decided."""
    obs = world.observations
    all_ids = tuple(sorted({i for o in obs for i in o.ids}))
    slot = {i: m for m, i in enumerate(all_ids)}
    actors = np.full((len(obs), len(all_ids), 2), np.nan)
    actor_speed = np.full((len(obs), len(all_ids)), np.nan)
    sizes = {}
    for t, o in enumerate(obs):
        cols = [slot[i] for i in o.ids]
        actors[t, cols] = o.sd
        actor_speed[t, cols] = o.along
        sizes.update(zip(o.ids, map(tuple, o.size), strict=True))
    if trace is None:
        decisions = dict(replans=np.zeros(0, int), conflict=np.zeros(0, bool))
        for f in ("cold", "feasible", "failsafe"):
            decisions[f] = np.zeros(0, bool)
        decisions.update(replan_ms=np.zeros(0), plans=np.zeros((0, 0, 2)))
        decisions.update(predicted=np.zeros((0, 0, 0, 2)))
    else:
        at = trace.steps
        bounds = np.append(at, len(world.conflict))
        met = [any(world.conflict[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        feasible, failsafe = trace.field("feasible"), trace.field("failsafe")
        decisions = dict(
            replans=at,
            cold=trace.field("cold"),
            feasible=feasible,
            failsafe=failsafe,
            replan_ms=trace.field("ms").astype(float),
            conflict=np.asarray(met, bool) & feasible & ~failsafe,
            plans=np.asarray([d.plan for d in trace.decisions]),
            predicted=np.asarray(
                [
                    np.where(np.asarray(sc.actor_valid)[..., None], np.asarray(sc.actors), np.nan)
                    for sc in trace.scenes
                ]
            ),
        )
    return Run(
        planner=name,
        positions=np.asarray([o.ego_sd for o in obs]),
        commanded=np.asarray(world.commanded),
        actors=actors,
        actor_ids=all_ids,
        actor_size=np.asarray([sizes[i] for i in all_ids]).reshape(-1, 2),
        actor_speed=actor_speed,
        sumo_collision=np.asarray(world.collided, bool),
        ego_speed=np.asarray([o.ego_speed for o in obs]),
        events=tuple(world.script.records),
        dt=dt,
        ended=world.ended,
        **decisions,
    )


# --------------------------------------------------------------------------- metrics


def score(r: Run, scenario: Scenario, rule: safety.Rule = "rss") -> dict[str, float]:
    """Closed-loop metrics of a run (nuPlan's names where they mean the same).

    "Lead" and "safe distance" are ``stgjax.safety``'s (``rule``), as in the
    planner and its feasibility test.

    Returns:
      collision_sumo (SUMO's own detection), collision (rectangle overlap in
      the Frenet frame; nuPlan: no_ego_at_fault_collisions, here any),
      ttc_min [s] to a lead and time_ttc_below_1_5_s [s] (nuPlan:
      time_to_collision_within_bound), time_in_safety_gap [s] (inside a
      lead's safe distance), progress [m] (nuPlan:
      ego_progress_along_expert_route, here along the path), discomfort
      [m/s^3] (the paper's mean |jerk|), max_accel_long, max_accel_lat
      [m/s^2], max_jerk [m/s^3] (nuPlan: ego_is_comfortable), lane_offset [m]
      (mean |d - nearest lane centre|), lane_changes, fallbacks (warm replans
      replaced by plans from scratch), failsafes (replans the fail-safe took
      over), emergency_steps (steps braking harder than Routine 1's doubled
      2 a_max_long), conflicts (plans feasible against the prediction that met
      a real conflict), driven_s [s].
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
    speed = r.ego_speed
    if len(r.actor_ids):
        lead, gap = lead_gaps(pos, ego_size, r.actors, r.actor_size)
        v_lead = np.nan_to_num(r.actor_speed)
        inside = np.asarray(
            safety.inside(
                jnp.asarray(gap, jnp.float32),
                jnp.asarray(speed[:, None], jnp.float32),
                jnp.asarray(v_lead, jnp.float32),
                scenario.limits,
                rule,
            )
        )
        closing = speed[:, None] - v_lead
        ttc = np.where(
            lead & (closing > 0), np.maximum(gap, 0) / np.where(closing > 0, closing, 1), np.inf
        )
        ttc_t = ttc.min(axis=1)
        in_gap = (lead & inside).any(axis=1)
    else:
        ttc_t = np.full(len(pos), np.inf)
        in_gap = np.zeros(len(pos), bool)
    centres = np.asarray(scenario.lane_centers)[np.asarray(scenario.lane_valid)]
    lane = np.argmin(np.abs(pos[:, 1:2] - centres[None]), axis=1)
    offset = np.abs(pos[:, 1] - centres[lane])
    jn = np.linalg.norm(jerk, axis=-1)
    hard = 2 * float(scenario.limits.a_max_long) + 0.1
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
        failsafes=int(np.sum(r.failsafe)),
        emergency_steps=int(np.sum(acc[:, 0] < -hard)) if acc.size else 0,
        conflicts=int(np.sum(r.conflict)),
        driven_s=float((len(pos) - 1) * dt),
    )
