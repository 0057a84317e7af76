"""Closed loop in SUMO with reactive traffic: a planner drives a SUMO vehicle.

``run(scenario, planner)`` replays the SUMO simulation a traffic scenario was
recorded from (the same network, routes and seed, from ``scenario.meta``) up
to the scenario's start, takes the ego out of SUMO's hands and, every
``execute`` steps, reads the actors around it (a context subscription),
converts them to the scenario's Frenet frame, predicts their motion over the
horizon (``DEFAULT_PREDICTOR``: the acceleration of the last 0.5 s held for
2 s), plans, passes the plan through the fail-safe (``control.safeguard``:
an infeasible plan is never executed), and moves the ego along the
first ``execute`` steps of the plan with ``vehicle.moveToXY`` (position and
heading; ``keepRoute=2`` lets the ego stand anywhere, so a plan's sublane
position is kept exactly) and ``vehicle.setSpeed`` (what SUMO's drivers see as
its speed). The other drivers are SUMO's SL2015 / Krauss models: they see the
ego and react to it.

Scripted actor events (``Event``: a lead that brakes, a car that cuts in)
make stress runs. Planners: ``"STG"`` (warm replans from the previous
weights, a plan from scratch when a warm one is infeasible, as
``closed_loop.drive``), ``"MFP"``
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
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from stgjax import control, frenet, planner, predict, safety
from stgjax.config import PlannerConfig
from stgjax.scenarios import generate, networks, simulate
from stgjax.types import DEFAULT_CAR_SIZE, Scenario

TTC_BOUND = 1.5  # s, nuPlan's time-to-collision bound
Predictor = predict.Predictor
DEFAULT_PREDICTOR = predict.held_acceleration(2.0)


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
class Event:
    """A scripted actor event of a closed-loop run.

    Attributes:
      time: when it starts, after the scenario's start [s].
      kind: ``"brake"``: the ego's lead (``safety.leads``) brakes at ``decel``
        down to ``speed`` and holds it (SUMO's own checks off for it, so it
        brakes exactly so); ``"cut_in"``: the nearest actor ahead in a lane
        next to the ego whose gap to the ego is within ``gap`` moves into the
        ego's lane (SUMO's sublane change, its safety checks off). Both are
        armed from ``time`` on and act at the first step an actor fits.
      decel: [m/s^2]; speed: the braking's final speed [m/s].
      gap: (min, max) bumper-to-bumper gap of a cut-in [m].
    """

    time: float
    kind: Literal["brake", "cut_in"] = "brake"
    decel: float = 8.0
    speed: float = 0.0
    gap: tuple[float, float] = (5.0, 8.0)

    def __post_init__(self):
        if self.kind not in ("brake", "cut_in"):
            raise ValueError(f"Event.kind={self.kind!r}: use 'brake' or 'cut_in'")
        if not (np.isfinite(self.time) and self.time >= 0):
            raise ValueError(f"Event.time={self.time} must be >= 0 s")
        if not (np.isfinite(self.decel) and self.decel > 0):
            raise ValueError(f"Event.decel={self.decel} must be > 0 m/s^2")
        if not (np.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"Event.speed={self.speed} must be >= 0 m/s")
        lo, hi = self.gap
        if not 0 <= lo <= hi:
            raise ValueError(f"Event.gap={self.gap} must be (min, max) with 0 <= min <= max")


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


def _centres(results: dict, ids: list[str]) -> dict[str, np.ndarray]:
    """Context-subscription results -> centre (n, 2), speed (n,), accel (n,),
    heading (n,) [rad, math convention], size (n, 2)."""
    from libsumo import constants as c

    rows = [results[i] for i in ids]
    front = np.asarray([r[c.VAR_POSITION] for r in rows], np.float64).reshape(-1, 2)
    angle = np.deg2rad(np.asarray([r[c.VAR_ANGLE] for r in rows], np.float64))
    size = np.asarray([(r[c.VAR_LENGTH], r[c.VAR_WIDTH]) for r in rows], np.float64).reshape(-1, 2)
    direction = np.stack([np.sin(angle), np.cos(angle)], -1)  # SUMO: 0 = north, clockwise
    return dict(
        centre=front - direction * size[:, :1] / 2,
        speed=np.asarray([r[c.VAR_SPEED] for r in rows], np.float64),
        accel=np.asarray([r[c.VAR_ACCELERATION] for r in rows], np.float64),
        heading=np.pi / 2 - angle,
        size=size,
    )


@functools.lru_cache(maxsize=1)
def _frenet_fns():
    to_frenet = jax.jit(frenet.to_frenet)
    to_xy = jax.jit(frenet.to_cartesian)
    heading = jax.jit(frenet.heading)
    return to_frenet, to_xy, heading


def _bucketed(fn, x: np.ndarray, path) -> np.ndarray:
    """``fn(x, path)`` of a jitted map over the rows of ``x`` (n, ...), with n
    padded to a power of two (at least 8): the number of actors around the
    ego changes step by step, and each new count would compile anew."""
    n = x.shape[0]
    m = max(8, 1 << (n - 1).bit_length())
    padded = np.concatenate([x, np.repeat(x[:1], m - n, axis=0)])
    return np.asarray(fn(jnp.asarray(padded, jnp.float32), path), np.float64)[:n]


@functools.lru_cache(maxsize=1)
def _feasible_jit():
    from stgjax.metrics import is_feasible

    return jax.jit(is_feasible, static_argnums=2)


@dataclasses.dataclass
class _Observation:
    """The ego and the actors around it now, in the scenario's Frenet frame."""

    ego_sd: np.ndarray  # (2,) [m]
    ego_speed: float  # [m/s]
    ids: list[str]
    sd: np.ndarray  # (n, 2) [m]
    along: np.ndarray  # (n,) speed along the path [m/s]
    accel: np.ndarray  # (n,) acceleration along the path [m/s^2]
    size: np.ndarray  # (n, 2) [m]


def _observe(ego_id: str, path) -> _Observation:
    import libsumo

    v = libsumo.vehicle
    to_frenet, _, heading_at = _frenet_fns()
    ego = _centres({ego_id: v.getSubscriptionResults(ego_id)}, [ego_id])
    ego_sd = np.asarray(to_frenet(jnp.asarray(ego["centre"], jnp.float32), path), np.float64)[0]
    around = v.getContextSubscriptionResults(ego_id)
    ids = sorted(i for i in around if i != ego_id)
    if not ids:
        empty = np.zeros(0)
        return _Observation(
            ego_sd, float(ego["speed"][0]), ids, np.zeros((0, 2)), empty, empty, np.zeros((0, 2))
        )
    a = _centres(around, ids)
    sd = _bucketed(to_frenet, a["centre"], path)
    cos = np.cos(a["heading"] - _bucketed(heading_at, sd[:, 0], path))
    return _Observation(
        ego_sd, float(ego["speed"][0]), ids, sd, a["speed"] * cos, a["accel"] * cos, a["size"]
    )


# --------------------------------------------------------------------------- events


class _Events:
    """Applies scripted ``Event``s to SUMO's vehicles, step by step, and
    records what each met."""

    def __init__(self, events, scenario: Scenario, dt: float):
        self.events = tuple(events)
        self.dt = dt
        self.ego_size = np.asarray(scenario.ego_size, np.float64)
        self.limits = scenario.limits
        self.lane_width = float(scenario.lane_width)
        self.records = [dict(kind=e.kind, time=e.time, actor=None) for e in self.events]
        self.braking: dict[str, tuple[float, float]] = {}  # actor -> (decel, final speed)

    def _path_actors(self, obs: _Observation) -> tuple[np.ndarray, np.ndarray]:
        return _lead_gaps(obs.ego_sd, self.ego_size, obs.sd, obs.size)

    def _engage(self, rec: dict, i: int, gap: float, obs: _Observation, step: int) -> None:
        v_e, v_a = obs.ego_speed, float(obs.along[i])
        b = float(self.limits.a_brake)
        if rec["kind"] == "brake":  # the lead stops: the ego must stop behind it
            need = v_e**2 / (2 * b) - v_a**2 / (2 * float(self.limits.a_brake_lead))
        else:  # the cut-in car holds its speed
            need = max(v_e - v_a, 0.0) ** 2 / (2 * b)
        rec.update(step=step, gap=gap, v_ego=v_e, v_actor=v_a, avoidable=bool(gap > need))

    def step(self, k: int, obs: _Observation) -> None:
        """Before SUMO's step k -> k+1, with the observation of step k."""
        import libsumo

        v = libsumo.vehicle
        lead, gap = self._path_actors(obs) if obs.ids else (np.zeros(0, bool), np.zeros(0))
        for e, rec in zip(self.events, self.records, strict=True):
            if k * self.dt < e.time - 1e-9 or rec["actor"] is not None:
                pass
            elif e.kind == "brake" and lead.any():  # armed until the ego has a lead
                i = int(np.argmin(np.where(lead, gap, np.inf)))
                rec["actor"] = obs.ids[i]
                self.braking[obs.ids[i]] = (e.decel, e.speed)
                v.setSpeedMode(obs.ids[i], 0)
                v.setLaneChangeMode(obs.ids[i], 0)
                self._engage(rec, i, float(gap[i]), obs, k)
            elif e.kind == "cut_in" and obs.ids:  # armed until a car fits the gap
                dd = obs.sd[:, 1] - obs.ego_sd[1]
                side = (~lead) & (np.abs(dd) < 1.5 * self.lane_width) & (gap >= e.gap[0])
                side &= gap <= e.gap[1]
                if side.any():
                    i = int(np.argmin(np.where(side, gap, np.inf)))
                    rec["actor"] = obs.ids[i]
                    rec["started"] = k
                    v.setLaneChangeMode(obs.ids[i], 0)
                    v.changeSublane(obs.ids[i], float(-dd[i]))
            if e.kind == "cut_in" and rec["actor"] in obs.ids and "step" not in rec:
                i = obs.ids.index(rec["actor"])
                if lead[i]:
                    self._engage(rec, i, float(gap[i]), obs, k)
        for actor, (decel, final) in self.braking.items():
            if actor in obs.ids:
                now = float(obs.along[obs.ids.index(actor)])
                v.setSpeed(actor, max(now - decel * self.dt, final))


# --------------------------------------------------------------------------- planners


class _Policy:
    """Plans the next horizon from a scene; remembers what a warm start needs."""

    def __init__(self, name: str | Callable, cfg: PlannerConfig, cc: CosimConfig, key):
        self.name, self.cfg, self.key = name, cfg, key
        self.few = cfg.replace(iters=cc.replan_iters)
        self.params = self.opt_state = None

    def plan(self, scene: Scenario) -> tuple[jax.Array, jax.Array, bool]:
        """(N+1, 2) positions, feasible against the prediction, from scratch."""
        from stgjax.baselines import frenet as mfp

        feasible = _feasible_jit()
        if callable(self.name):
            pos = jnp.asarray(np.asarray(self.name(scene), np.float64), jnp.float32)
            if pos.shape != (self.cfg.horizon + 1, 2):
                raise ValueError(
                    f"the planner function returned shape {pos.shape}; it must return "
                    f"({self.cfg.horizon + 1}, 2) Frenet positions"
                )
            return pos, feasible(pos, scene, self.cfg), False
        if self.name == "MFP":
            p = mfp.frenet_plan(scene, self.cfg)
            return p.positions, feasible(p.positions, scene, self.cfg) & p.found, False
        p = None
        if self.params is not None:
            p = planner.replan(scene, self.few, self.params, self.opt_state)
        cold = p is None or not bool(p.feasible)
        if cold:
            self.key, sub = jax.random.split(self.key)
            p = planner.plan(scene, self.cfg, sub)
        self.params, self.opt_state = p.params, p.opt_state
        return p.positions, p.feasible, cold

    def __call__(self, scene: Scenario) -> tuple[np.ndarray, bool, bool, bool]:
        """(N+1, 2) positions to execute, the plan was feasible, from scratch,
        the fail-safe took over (``control.safeguard``)."""
        pos, ok, cold = self.plan(scene)
        safe, failsafe = control.safeguard(pos, ok, scene, self.cfg)
        return np.asarray(safe, np.float64), bool(ok), cold, bool(failsafe)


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
        as the change of speed over the last ``ACCEL_WINDOW`` steps: SUMO's
        own per-step acceleration carries its drivers' dawdling (-3 m/s^2
        spikes of cars that keep their speed).
      events: scripted actor events (``Event``).

    Raises:
      ValueError: a scenario without its SUMO origin, an unknown planner, an
        ego that is not in the simulation at the scenario's start, a network
        without the route, a run shorter than one step, or a libsumo
        simulation already running here.
    """
    import libsumo
    import sumolib
    from libsumo import constants as c

    cfg = PlannerConfig() if cfg is None else cfg
    cc = CosimConfig() if cc is None else cc
    if not (callable(planner_name) or planner_name in ("STG", "MFP", "SL2015")):
        raise ValueError(f"planner={planner_name!r}: use 'STG', 'MFP', 'SL2015' or a function")
    if not all(isinstance(e, Event) for e in events):
        raise ValueError("events must be a tuple of stgjax.cosim.Event")
    planner.check_inputs(scenario, cfg, batched=False)
    meta = _origin(scenario)
    if cc.execute > cfg.horizon:
        raise ValueError(f"CosimConfig.execute={cc.execute} exceeds the horizon {cfg.horizon}")
    dt = cfg.dt
    steps = int(round(cc.duration / dt))
    if steps < 1:
        raise ValueError(f"CosimConfig.duration={cc.duration} s is shorter than one step of {dt} s")
    if libsumo.simulation.isLoaded():
        raise ValueError(
            "a libsumo simulation is already running in this process (one per process)"
        )
    job = _job(meta)
    net = sumolib.net.readNet(job.net_file)
    route_length = sum(net.getEdge(e).getLength() for e in job.route)
    path = scenario.reference_path
    path_end = float(np.asarray(path.s)[np.asarray(path.valid)][-1])
    ego_id = meta["ego_id"]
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
    script = _Events(events, scenario, dt)
    rec = _Recorder()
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
            variables = [
                c.VAR_POSITION,
                c.VAR_SPEED,
                c.VAR_ACCELERATION,
                c.VAR_ANGLE,
                c.VAR_LENGTH,
                c.VAR_WIDTH,
            ]
            v.subscribeContext(ego_id, c.CMD_GET_VEHICLE_VARIABLE, cc.around, variables)
            v.subscribe(ego_id, variables)
            if policy is not None:
                v.setSpeedMode(ego_id, 0)
                v.setLaneChangeMode(ego_id, 0)
            ended = _loop(
                rec, policy, script, scenario, cfg, cc, ego_id, path, path_end, steps, predictor
            )
        finally:
            libsumo.close()
    return rec.run(name, dt, ended, script.records)


class _Recorder:
    """What a run saw, step by step; ``run`` packs it into a ``Run``."""

    def __init__(self):
        self.positions, self.commanded, self.speed = [], [], []
        self.seen, self.speeds, self.sizes, self.collided = [], [], {}, []
        self.replans, self.cold, self.feasible, self.ms = [], [], [], []
        self.conflict, self.failsafe, self.plans, self.predicted = [], [], [], []

    def observed(self, obs: _Observation, commanded: np.ndarray) -> None:
        self.positions.append(obs.ego_sd)
        self.commanded.append(commanded)
        self.speed.append(obs.ego_speed)
        self.seen.append(dict(zip(obs.ids, map(tuple, obs.sd), strict=True)))
        self.speeds.append(dict(zip(obs.ids, obs.along.tolist(), strict=True)))
        self.sizes.update(zip(obs.ids, map(tuple, obs.size), strict=True))

    def run(self, name: str, dt: float, ended: str, events: list[dict]) -> Run:
        all_ids = tuple(sorted({i for row in self.seen for i in row}))
        slot = {i: m for m, i in enumerate(all_ids)}
        actors = np.full((len(self.seen), len(all_ids), 2), np.nan)
        actor_speed = np.full((len(self.seen), len(all_ids)), np.nan)
        for t, (row, sp_row) in enumerate(zip(self.seen, self.speeds, strict=True)):
            for i, xy in row.items():
                actors[t, slot[i]] = xy
                actor_speed[t, slot[i]] = sp_row[i]
        return Run(
            planner=name,
            positions=np.asarray(self.positions),
            commanded=np.asarray(self.commanded),
            actors=actors,
            actor_ids=all_ids,
            actor_size=np.asarray([self.sizes[i] for i in all_ids]).reshape(-1, 2),
            actor_speed=actor_speed,
            sumo_collision=np.asarray(self.collided, bool),
            replans=np.asarray(self.replans, int),
            cold=np.asarray(self.cold, bool),
            feasible=np.asarray(self.feasible, bool),
            replan_ms=np.asarray(self.ms),
            conflict=np.asarray(self.conflict, bool),
            failsafe=np.asarray(self.failsafe, bool),
            plans=np.asarray(self.plans) if self.plans else np.zeros((0, 0, 2)),
            predicted=np.asarray(self.predicted) if self.predicted else np.zeros((0, 0, 0, 2)),
            ego_speed=np.asarray(self.speed),
            events=tuple(events),
            dt=dt,
            ended=ended,
        )


def _move_ego(ego_id: str, plan_pos: np.ndarray, j: int, path, ego_len: float, dt: float):
    """Puts SUMO's ego at step j of the plan: position, heading and speed."""
    import libsumo

    _, to_xy, heading_at = _frenet_fns()
    target = plan_pos[j]
    vel = (plan_pos[j] - plan_pos[j - 1]) / dt
    s_head = float(heading_at(jnp.float32(target[0]), path))
    # heading from the velocity; near standstill the lateral rounding of a stopped
    # plan would swing it (and the front bumper SUMO places) sideways: damp it
    theta = s_head + np.arctan2(vel[1], max(vel[0], 1.0))
    centre = np.asarray(to_xy(jnp.asarray(target, jnp.float32), path), np.float64)
    front = centre + np.array([np.cos(theta), np.sin(theta)]) * ego_len / 2
    angle = float(np.degrees(np.pi / 2 - theta) % 360.0)
    libsumo.vehicle.moveToXY(
        ego_id, "", -1, float(front[0]), float(front[1]), angle=angle, keepRoute=2
    )
    libsumo.vehicle.setSpeed(ego_id, float(np.hypot(*vel)))


ACCEL_WINDOW = 5  # steps (0.5 s) over which an actor's acceleration is measured


def _measured_accel(rec: _Recorder, obs: _Observation, dt: float) -> np.ndarray:
    """(n,) each actor's change of speed over the last ``ACCEL_WINDOW`` steps
    [m/s^2]; SUMO's per-step value for an actor seen for less long."""
    if len(rec.speeds) <= ACCEL_WINDOW:
        return obs.accel
    then = rec.speeds[-1 - ACCEL_WINDOW]
    return np.asarray(
        [
            (obs.along[i] - then[a]) / (ACCEL_WINDOW * dt) if a in then else obs.accel[i]
            for i, a in enumerate(obs.ids)
        ],
        np.float64,
    )


def _loop(rec, policy, script, scenario, cfg, cc, ego_id, path, path_end, steps, predictor) -> str:
    """The closed loop proper: observe, (re)plan, move, step; returns why it ended."""
    import libsumo

    v = libsumo.vehicle
    dt, n = cfg.dt, cfg.horizon
    ego_len = float(scenario.ego_size[0])
    obs = _observe(ego_id, path)  # the first state: the scenario's (subscriptions report at once)
    state = np.array([obs.ego_sd[0], obs.ego_sd[1], obs.ego_speed, 0.0])
    accel = np.asarray(scenario.ego_accel, np.float64)
    rec.observed(obs, obs.ego_sd)
    plan_pos = None
    k = 0
    while k < steps:
        if state[0] + state[2] * n * dt > path_end or ego_id not in v.getIDList():
            return "end of road"
        if policy is not None:
            obs = dataclasses.replace(obs, accel=_measured_accel(rec, obs, dt))
            scene = _scene(scenario, state, accel, obs, predictor, n, dt)
            t0 = time.perf_counter()
            plan_pos, ok, cold, failsafe = policy(scene)
            rec.ms.append(1e3 * (time.perf_counter() - t0))
            rec.replans.append(k)
            rec.cold.append(cold)
            rec.feasible.append(ok)
            rec.failsafe.append(failsafe)
            rec.plans.append(plan_pos)
            rec.predicted.append(
                np.where(np.asarray(scene.actor_valid)[..., None], np.asarray(scene.actors), np.nan)
            )
        conflict = False
        for j in range(1, cc.execute + 1):
            if k >= steps:
                break
            script.step(k, obs)
            if policy is not None:
                _move_ego(ego_id, plan_pos, j, path, ego_len, dt)
            libsumo.simulationStep()
            k += 1
            rec.collided.append(ego_id in libsumo.simulation.getCollidingVehiclesIDList())
            if ego_id not in v.getIDList():
                return "end of road"
            obs = _observe(ego_id, path)
            rec.observed(obs, plan_pos[j] if policy is not None else obs.ego_sd)
            if policy is not None:
                conflict |= _conflict(obs, scenario, cfg)
        if policy is not None:
            rec.conflict.append(conflict and rec.feasible[-1] and not rec.failsafe[-1])
            j = min(j, cc.execute)
            vel = (plan_pos[j] - plan_pos[j - 1]) / dt
            prev = (plan_pos[j - 1] - plan_pos[j - 2]) / dt if j >= 2 else state[2:]
            state = np.array([plan_pos[j, 0], plan_pos[j, 1], vel[0], vel[1]])
            accel = (vel - prev) / dt
        else:
            prev_speed = state[2]
            state = np.array([obs.ego_sd[0], obs.ego_sd[1], obs.ego_speed, 0.0])
            accel = np.array([(obs.ego_speed - prev_speed) / dt, 0.0])
    return "duration"


def _scene(
    template: Scenario, state, accel, obs: _Observation, predictor, n: int, dt: float
) -> Scenario:
    """The planner's scenario now: the ego's state, the nearest ``max_actors``
    actors as predicted."""
    a = template.max_actors
    sd = obs.sd
    order = np.argsort(np.abs(sd[:, 0] - state[0]))[:a] if len(sd) else np.zeros(0, int)
    sd, along, acc, size = sd[order], obs.along[order], obs.accel[order], obs.size[order]
    m = len(order)
    actors = np.zeros((n + 1, a, 2), np.float32)
    speed = np.zeros((n + 1, a), np.float32)
    if m:
        pred = np.asarray(predictor(sd, along, acc, n, dt), np.float32)
        if pred.shape != (n + 1, m, 2):
            name = getattr(predictor, "__name__", "predictor")
            raise ValueError(
                f"predictor {name} returned shape {pred.shape} for {m} actors; it must "
                f"return ({n + 1}, {m}, 2) = (horizon + 1, actors, (s, d))"
            )
        actors[:, :m] = pred
        speed[:, :m] = np.asarray(predict.speeds(jnp.asarray(pred), dt))
    valid = np.zeros((n + 1, a), bool)
    valid[:, :m] = True
    sizes = np.tile(np.float32(DEFAULT_CAR_SIZE), (a, 1))
    sizes[:m] = size
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return template.replace(
        ego=f32(np.asarray([state[0], state[1], max(state[2], 0.0), state[3]])),
        ego_accel=f32(accel),
        actors=f32(actors),
        actor_speed=f32(speed),
        actor_valid=jnp.asarray(valid),
        actor_size=f32(sizes),
        sl2015=f32(np.repeat(state[None, :2], n + 1, 0)),
        sl2015_valid=jnp.asarray(False),
        meta=(),
    )


def _lead_gaps(ego_sd, ego_size, sd, size) -> tuple[np.ndarray, np.ndarray]:
    """``safety.leads`` on host arrays of any leading shape: (lead, gap)."""
    valid = np.isfinite(sd[..., 0])
    lead, gap = safety.leads(
        jnp.asarray(np.nan_to_num(ego_sd), jnp.float32),
        jnp.asarray(ego_size, jnp.float32),
        jnp.asarray(np.nan_to_num(sd, nan=-1e6), jnp.float32),
        jnp.asarray(size, jnp.float32),
        jnp.asarray(valid),
    )
    return np.asarray(lead) & valid, np.asarray(gap, np.float64)


def _conflict(obs: _Observation, scenario: Scenario, cfg: PlannerConfig) -> bool:
    """The ego overlaps an actor, or is inside a lead's safe distance (``safety``)."""
    if not len(obs.sd):
        return False
    ego_size = np.asarray(scenario.ego_size, np.float64)
    reach = (ego_size + obs.size) / 2
    delta = obs.sd - obs.ego_sd
    overlap = np.any((np.abs(delta[:, 0]) < reach[:, 0]) & (np.abs(delta[:, 1]) < reach[:, 1]))
    lead, gap = _lead_gaps(obs.ego_sd, ego_size, obs.sd, obs.size)
    inside = np.asarray(
        safety.inside(
            jnp.asarray(gap, jnp.float32),
            jnp.float32(obs.ego_speed),
            jnp.asarray(obs.along, jnp.float32),
            scenario.limits,
            cfg.safety,
        )
    )
    return bool(overlap or np.any(lead & inside))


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
        lead, gap = _lead_gaps(pos, ego_size, r.actors, r.actor_size)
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
