"""A ``base.Run`` from any world's trace (``from_arrays``) and a closed-loop
run's scores (``score``): collisions, time-to-collision, time
inside a lead's safe distance, lane keeping, progress, comfort and phantom
fail-safes, for a ``base.Run`` of any world.

"Lead" and "safe distance" are ``stgjax.core.safety``'s everywhere here, as in
the planner and its feasibility test.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from stgjax.core import safety
from stgjax.core.types import Scenario
from stgjax.worlds.base import Run, lead_gaps

TTC_BOUND = 1.5  # s, nuPlan's time-to-collision bound
PHANTOM_WINDOW = 2.0  # s after a fail-safe decision in which a real lead must show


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
    overlaps at that step (``failsafe.in_ego_lane``'s test on the run)."""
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

    "Lead" and "safe distance" are ``stgjax.core.safety``'s (``rule``), as in the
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
