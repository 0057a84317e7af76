"""A closed-loop run in a live world (SUMO: ``cosim``; highway-env:
``highway``): what a world observes each step (``Observation``) and records
(``LiveWorld``), the run it makes with the controller's decisions (``Run``,
``pack``; ``from_arrays`` for any other world's trace), and its scores
(``score``).

"Lead" and "safe distance" are ``stgjax.safety``'s everywhere here, as in the
planner and its feasibility test.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from stgjax import control, safety
from stgjax.config import PlannerConfig
from stgjax.types import Scenario

TTC_BOUND = 1.5  # s, nuPlan's time-to-collision bound
PHANTOM_WINDOW = 2.0  # s after a fail-safe decision in which a real lead must show
ACCEL_WINDOW = 5  # steps (0.5 s) over which an actor's acceleration is measured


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


def conflict(obs: Observation, ego_size, scenario: Scenario, cfg: PlannerConfig) -> bool:
    """The ego overlaps an actor, or is inside a lead's safe distance (``safety``)."""
    if not len(obs.sd):
        return False
    reach = (ego_size + obs.size) / 2
    delta = obs.sd - obs.ego_sd
    overlap = np.any((np.abs(delta[:, 0]) < reach[:, 0]) & (np.abs(delta[:, 1]) < reach[:, 1]))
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
    """Records in ``record`` the step a scripted event (``cosim.Event``) met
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
    ``lateral_hold`` (``builders.scene_at``) and ``cfg``, and implements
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
        from stgjax import builders

        if self.ended_at(ego):
            return None
        seen, o, dt = self.observations, self.observations[-1], self.cfg.dt
        return builders.scene_at(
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
        sim_collision=np.asarray(world.collided, bool),
        ego_speed=np.asarray([o.ego_speed for o in obs]),
        events=tuple(world.events),
        dt=dt,
        ended=world.ended,
        **decisions,
    )


def from_arrays(
    positions: Any,
    actors: Any,
    actor_speed: Any,
    actor_size: Any,
    dt: float,
    *,
    ego_speed: Any = None,
    commands: Any = (),
    planner: str = "custom",
) -> Run:
    """A ``Run`` of any world's trace, for ``score``: what a user's own loop
    recorded, with no ``LiveWorld``.

    Args:
      positions: (T+1, 2) the ego's (s, d) as the world had it [m], k = 0 the start.
      actors: (T+1, M) x 2 every other vehicle's (s, d), NaN where absent [m];
        actor_speed: (T+1, M) along s [m/s]; actor_size: (M, 2) [m]; dt: [s].
      ego_speed: (T+1,) [m/s] (default: the positions' step means, row 0 the first's).
      commands: the ``control.Command`` of every executed step (the decisions'
        fields: fail-safes, replans, their times); () when there are none.

    Raises:
      ValueError: naming an array whose shape does not fit ``positions``.
    """
    pos = np.asarray(positions, np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2 or len(pos) < 2:
        raise ValueError(f"positions has shape {pos.shape}, expected (T+1, 2) with T >= 1")
    n1 = len(pos)
    sd = np.asarray(actors, np.float64).reshape(n1, -1, 2)
    m = sd.shape[1]
    speed = np.asarray(actor_speed, np.float64)
    size = np.asarray(actor_size, np.float64).reshape(-1, 2)
    if speed.shape != (n1, m) or size.shape != (m, 2):
        raise ValueError(
            f"actor_speed {speed.shape} and actor_size {size.shape} must be ({n1}, {m}) and "
            f"({m}, 2) for actors of shape {sd.shape}"
        )
    if ego_speed is None:
        v = np.diff(pos[:, 0]) / dt
        ego_speed = np.concatenate([v[:1], v])
    ego_speed = np.asarray(ego_speed, np.float64)
    if ego_speed.shape != (n1,):
        raise ValueError(f"ego_speed has shape {ego_speed.shape}, expected ({n1},)")
    decided = [(k, c) for k, c in enumerate(commands) if c.decided]
    field = lambda name: np.asarray([getattr(c, name) for _, c in decided], bool)  # noqa: E731
    plans = np.asarray([c.plan for _, c in decided]) if decided else np.zeros((0, 0, 2))
    return Run(
        planner=planner,
        positions=pos,
        commanded=pos,
        actors=sd,
        actor_ids=tuple(f"a{i}" for i in range(m)),
        actor_size=size,
        actor_speed=speed,
        sim_collision=np.zeros(n1 - 1, bool),
        replans=np.asarray([k for k, _ in decided], int),
        cold=field("cold"),
        feasible=field("feasible"),
        replan_ms=np.asarray([c.ms for _, c in decided], float),
        conflict=np.zeros(len(decided), bool),
        failsafe=field("failsafe"),
        plans=plans,
        predicted=np.zeros((len(decided), 0, 0, 2)),
        ego_speed=ego_speed,
        events=(),
        dt=float(dt),
        ended="duration",
    )


def phantom_failsafes(r: Run, scenario: Scenario, in_lane: np.ndarray) -> int:
    """Fail-safe decisions that no real lead called for: within
    ``PHANTOM_WINDOW`` seconds of the decision in the run as it went, no
    actor ahead of the ego with its body in a lane the ego's body is in
    (``in_lane`` (T+1, M) bool) came inside the ego's safe distance.

    Args:
      r: the run; scenario: its limits and lanes; in_lane: as above.
    """
    if not len(r.actor_ids) or not r.failsafe.size:
        return 0
    ego_size = np.asarray(scenario.ego_size, np.float64)
    lead_any, gap = lead_gaps(r.positions, ego_size, r.actors, r.actor_size)
    ahead = np.isfinite(r.actors[..., 0]) & (r.actors[..., 0] > r.positions[:, None, 0])
    need = np.asarray(
        safety.safe_distance(
            jnp.asarray(r.ego_speed[:, None], jnp.float32),
            jnp.asarray(np.nan_to_num(r.actor_speed), jnp.float32),
            scenario.limits,
        )
    )
    real = (ahead & in_lane & (gap < need)).any(axis=1)  # (T+1,)
    window = int(round(PHANTOM_WINDOW / r.dt))
    steps = r.replans[r.failsafe.astype(bool)]
    return int(sum(not real[k : k + window + 1].any() for k in steps))


def lanes_entered(r: Run, scenario: Scenario) -> np.ndarray:
    """(T+1, M) bool: each actor's body overlaps a lane that the ego's body
    overlaps at that step (``control.in_ego_lane``'s test on the run)."""
    centres = np.asarray(scenario.lane_centers)[np.asarray(scenario.lane_valid)]
    half = float(scenario.lane_width) / 2
    ego_w = float(scenario.ego_size[1])
    ego_on = np.abs(r.positions[:, 1:2] - centres[None]) < half + ego_w / 2  # (T+1, L)
    d = np.nan_to_num(r.actors[..., 1], nan=1e9)
    width = r.actor_size[:, 1] if len(r.actor_ids) else np.zeros(0)
    on = np.abs(d[..., None] - centres) < half + width[None, :, None] / 2  # (T+1, M, L)
    return (on & ego_on[:, None]).any(axis=-1)


def score(r: Run, scenario: Scenario, rule: safety.Rule = "rss") -> dict[str, float]:
    """Closed-loop metrics of a run (nuPlan's names where they mean the same).

    "Lead" and "safe distance" are ``stgjax.safety``'s (``rule``), as in the
    planner and its feasibility test.

    Returns:
      collision_sim (the simulator's own detection), collision (rectangle overlap in
      the Frenet frame; nuPlan: no_ego_at_fault_collisions, here any),
      ttc_min [s] to a lead and time_ttc_below_1_5_s [s] (nuPlan:
      time_to_collision_within_bound), time_in_safety_gap [s] (inside a
      lead's safe distance), progress [m] (nuPlan:
      ego_progress_along_expert_route, here along the path), discomfort
      [m/s^3] (the paper's mean |jerk|), max_accel_long, max_accel_lat
      [m/s^2], max_jerk [m/s^3] (nuPlan: ego_is_comfortable), lane_offset [m]
      (mean |d - nearest lane centre|), lane_changes, fallbacks (warm replans
      replaced by plans from scratch), failsafes (decisions the fail-safe
      took), emergency_steps (steps braking harder than Routine 1's doubled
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
        collision_sim=bool(r.sim_collision.any()),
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
        phantom_failsafes=phantom_failsafes(r, scenario, lanes_entered(r, scenario)),
        emergency_steps=int(np.sum(acc[:, 0] < -hard)) if acc.size else 0,
        conflicts=int(np.sum(r.conflict)),
        driven_s=float((len(pos) - 1) * dt),
    )
