"""A closed-loop run in a live world (SUMO: ``sumo_drive``; highway-env:
``highway``): what a world observes each step (``Observation``) and records
(``LiveWorld``), the run it makes with the controller's decisions (``Run``,
``pack``; ``scores.from_arrays`` for any other world's trace), and ``scores``
scores it.

"Lead" and "safe distance" are ``stgjax.core.safety``'s everywhere here, as in the
planner and its feasibility test.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Literal

import jax.numpy as jnp
import numpy as np

from stgjax.core import control, safety, scenes
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario

ACCEL_WINDOW = 5  # steps (0.5 s) over which an actor's acceleration is measured


@dataclasses.dataclass(frozen=True)
class Event:
    """A scripted actor event of a closed-loop run.

    Attributes:
      time: when it starts, after the scenario's start [s].
      kind: ``"brake"``: the ego's lead (``safety.leads``) brakes at ``decel``
        down to ``speed`` and holds it (the world's own checks off for it,
        so it brakes exactly so); ``"cut_in"``: the nearest actor ahead in a lane
        next to the ego whose gap to the ego is within ``gap`` moves into the
        ego's lane (its safety checks off). Both are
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


@dataclasses.dataclass
class Observation:
    """The ego and the actors around it now, in the scenario's Frenet frame."""

    ego_sd: np.ndarray  # (2,) [m]
    ego_speed: float  # [m/s]
    ids: list[str]
    sd: np.ndarray  # (n, 2) [m]
    along: np.ndarray  # (n,) speed along the path [m/s]
    accel: np.ndarray  # (n,) acceleration along the path [m/s^2]
    size: np.ndarray  # (n, 2) [m]


def _rate(seen: list[Observation], obs: Observation, dt: float, value, fallback) -> np.ndarray:
    """(n,) the change of ``value(o)`` (n,) per actor over the last
    ``ACCEL_WINDOW`` steps [per s]; ``fallback`` (n,) for an actor seen for
    less long."""
    if len(seen) <= ACCEL_WINDOW:
        return np.asarray(fallback, np.float64)
    earlier = seen[-1 - ACCEL_WINDOW]
    then = dict(zip(earlier.ids, value(earlier), strict=True))
    now = value(obs)
    return np.asarray(
        [
            (now[i] - then[a]) / (ACCEL_WINDOW * dt) if a in then else fallback[i]
            for i, a in enumerate(obs.ids)
        ],
        np.float64,
    )


def measured_accel(seen: list[Observation], obs: Observation, dt: float) -> np.ndarray:
    """(n,) each actor's change of speed over the last ``ACCEL_WINDOW`` steps
    [m/s^2]; the world's own value (``obs.accel``) for an actor seen for
    less long. (SUMO's per-step acceleration carries its drivers' dawdling:
    -3 m/s^2 spikes of cars that keep their speed.)"""
    return _rate(seen, obs, dt, lambda o: o.along, obs.accel)


def measured_lateral(seen: list[Observation], obs: Observation, dt: float) -> np.ndarray:
    """(n,) each actor's lateral speed, its change of d over the last
    ``ACCEL_WINDOW`` steps [m/s]; 0 for an actor seen for less long."""
    return _rate(seen, obs, dt, lambda o: o.sd[:, 1], np.zeros(len(obs.ids)))


def lead_gaps(ego_sd, ego_size, sd, size) -> tuple[np.ndarray, np.ndarray]:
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


def overlaps(obs: Observation, ego_size) -> bool:
    """The ego's rectangle overlaps an actor's in the Frenet frame."""
    reach = (np.asarray(ego_size) + obs.size) / 2
    delta = np.abs(obs.sd - obs.ego_sd)
    return bool(np.any((delta[:, 0] < reach[:, 0]) & (delta[:, 1] < reach[:, 1])))


def conflict(obs: Observation, ego_size, scenario: Scenario, cfg: PlannerConfig) -> bool:
    """The ego overlaps an actor, or is inside a lead's safe distance (``safety``)."""
    if not len(obs.sd):
        return False
    overlap = overlaps(obs, ego_size)
    lead, gap = lead_gaps(obs.ego_sd, ego_size, obs.sd, obs.size)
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


def engage(record: dict, i: int, gap: float, obs: Observation, step: int, limits: Any) -> None:
    """Records in ``record`` the step a scripted event (``Event``) met
    the ego with actor ``i`` of ``obs`` at bumper gap ``gap`` [m], the speeds
    then, and whether braking at the emergency ``limits.a_brake`` from then
    avoids a collision: behind a lead braking to a stop (``"brake"``), or
    behind a cut-in car that holds its speed."""
    v_e, v_a = obs.ego_speed, float(obs.along[i])
    b = float(limits.a_brake)
    if record["kind"] == "brake":  # the lead stops: the ego must stop behind it
        need = v_e**2 / (2 * b) - v_a**2 / (2 * float(limits.a_brake_lead))
    else:  # the cut-in car holds its speed
        need = max(v_e - v_a, 0.0) ** 2 / (2 * b)
    record.update(step=step, gap=gap, v_ego=v_e, v_actor=v_a, avoidable=bool(gap > need))


def cut_in_candidate(
    obs: Observation, lead: np.ndarray, gap: np.ndarray, lane_width: float, window: tuple
) -> int | None:
    """The actor of ``obs`` that a cut-in event takes: the nearest one in a
    next lane (not a lead, within 1.5 lane widths) whose bumper gap lies in
    ``window`` (lo, hi) [m]; None when none fits."""
    dd = obs.sd[:, 1] - obs.ego_sd[1]
    side = (~lead) & (np.abs(dd) < 1.5 * lane_width) & (gap >= window[0]) & (gap <= window[1])
    return int(np.argmin(np.where(side, gap, np.inf))) if side.any() else None


class LiveWorld(abc.ABC):
    """The base of a ``control.World`` of a live simulator: what it saw, step
    by step (its observations, the positions commanded, its own collision
    flag, whether the ego met a real conflict (``conflict``), scripted events,
    why the run ended), and the scene from its last observation (``scene``).

    A subclass sets ``template`` (the road's ``Scenario``), ``predictor``,
    ``lateral_hold`` (``scenes.scene_at``) and ``cfg``, and implements
    ``ended_at(ego) -> bool`` and ``advance``.
    """

    template: Scenario
    predictor: Any
    lateral_hold: float
    cfg: PlannerConfig

    def __init__(self, first: Observation):
        self.observations = [first]
        self.commanded = [first.ego_sd]
        self.collided: list[bool] = []
        self.conflict: list[bool] = []
        self.events: list[dict] = []
        self.ended = "duration"

    def record(self, obs: Observation, target, collided: bool, met: bool) -> None:
        """One step's observation; ``target`` the commanded position (None:
        the world drove its own ego)."""
        self.observations.append(obs)
        self.commanded.append(obs.ego_sd if target is None else target)
        self.collided.append(collided)
        self.conflict.append(met)

    @abc.abstractmethod
    def ended_at(self, ego: np.ndarray) -> bool:
        """The world cannot go on with the ego at ``ego`` (4,) (and says why in ``ended``)."""

    @abc.abstractmethod
    def advance(self, command: control.Command | None) -> bool:
        """``control.World.advance``; None: the world drives its own ego."""

    def observed_ego(self) -> np.ndarray:
        """(4,) the ego's (s, d, v_s, 0) as last observed [m, m/s]."""
        o = self.observations[-1]
        return np.array([o.ego_sd[0], o.ego_sd[1], o.ego_speed, 0.0])

    def drive_itself(self, steps: int) -> None:
        """The world's own driver keeps the ego for up to ``steps`` steps."""
        for _ in range(steps):
            if self.ended_at(self.observed_ego()) or not self.advance(None):
                return

    def scene(self, ego: np.ndarray, ego_accel: np.ndarray) -> Scenario | None:
        """``control.World.scene``: the actors of the last observation (their
        acceleration and lateral speed measured over ``ACCEL_WINDOW``),
        predicted; None once ``ended_at(ego)``."""

        if self.ended_at(ego):
            return None
        seen, o, dt = self.observations, self.observations[-1], self.cfg.dt
        return scenes.scene_at(
            self.template, ego, ego_accel, o.sd, o.along, measured_accel(seen, o, dt), o.size,
            self.predictor, lateral_speed=measured_lateral(seen, o, dt),
            lateral_hold=self.lateral_hold,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Run:
    """A closed-loop run, host numpy.

    Attributes:
      planner: its name.
      positions: (T+1, 2) the ego's (s, d) [m] as the world reports it, k = 0 the start.
      commanded: (T+1, 2) the positions the controller sent (= positions where
        the world drove its own ego).
      actors: (T+1, M, 2) (s, d) of every vehicle that came within ``around``,
        NaN when out of range; actor_ids: (M,); actor_size: (M, 2) [m];
        actor_speed: (T+1, M) [m/s].
      sim_collision: (T,) bool, the simulator's own collision detection lists the
        ego (SUMO's, within its drivers' minGap; highway-env's crash).
      replans: (R,) step index of each decision (``control.Command``); cold: (R,) from scratch;
        feasible: (R,) feasible against the prediction; replan_ms: (R,).
      conflict: (R,) a plan feasible against the prediction met a real
        conflict (overlap, or the ego inside a lead's safe distance,
        ``safety``) in its executed steps.
      failsafe: (R,) the fail-safe (``control``) replaced the plan.
      plans: (R, N+1, 2) the positions executed from each replan (the plan,
        or the fail-safe's) [m]; predicted: (R, N+1, A, 2) the actors as the
        planner saw them at each replan, NaN in empty slots [m].
      ego_speed: (T+1,) the ego's speed as the world reports it [m/s].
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
    sim_collision: np.ndarray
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


def pack(name: str, dt: float, world: LiveWorld, trace: control.Trace | None) -> Run:
    """A ``Run`` from what a world recorded (``LiveWorld``) and the controller
    decided (None where the world drove its own ego)."""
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
    if trace is None or not trace.decisions:  # the world drove, or ended before a decision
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
        sim_collision=np.asarray(world.collided, bool),
        ego_speed=np.asarray([o.ego_speed for o in obs]),
        events=tuple(world.events),
        dt=dt,
        ended=world.ended,
        **decisions,
    )
