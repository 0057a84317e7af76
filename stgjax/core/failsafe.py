"""The fail-safe: when a scene is critical, and how to brake in lane.

``critical(scene)`` says when only the fail-safe can still stop the ego
behind its lead's worst case; ``fail_safe(scene, horizon, dt)`` brakes in
lane, as hard as stopping behind the lead's worst case needs, at least the
comfort ``a_max_long`` and at most the emergency ``limits.a_brake``;
``safeguard`` swaps an untrusted plan for it. ``lead`` is the controller's
lead: the nearest car in or predicted to move into the ego's lane.

Not for: when to replan (``control``), or the planners' safe distance
(``safety``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from stgjax.core import behavior, predict, safety
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario

# s, how far ahead the fail-safe looks for a car moving into the ego's path: the
# prediction's lateral hold, after which a predicted actor keeps its d
LEAD_LOOKAHEAD = predict.LATERAL_HOLD


def in_ego_lane(scene: Scenario, d: jax.Array, width: jax.Array) -> jax.Array:
    """(A,) bool: bodies at lateral offsets ``d`` (A,) of widths ``width`` (A,)
    [m] overlap a lane that the ego's body overlaps now (its lane, or both
    lanes of a lane change)."""
    half_lane = scene.lane_width / 2
    ego_on = scene.lane_valid & (
        jnp.abs(scene.ego[1] - scene.lane_centers) < half_lane + scene.ego_size[1] / 2
    )  # (L,)
    on = jnp.abs(d[:, None] - scene.lane_centers[None]) < half_lane + width[:, None] / 2  # (A, L)
    return jnp.any(on & ego_on[None], axis=1)


def lead(scene: Scenario) -> tuple[jax.Array, jax.Array]:
    """Gap [m] and speed [m/s] now of the ego's nearest lead
    (``behavior.lead_and_rear``; ``NO_ACTOR_GAP``, 0 without), each actor at
    its s now and at the predicted d nearest the ego's of its valid steps
    within ``LEAD_LOOKAHEAD``: a car predicted to move into the ego's path
    (``predict.lateral_shift``) is a lead before its body overlaps the ego's;
    one that moves in later is the planner's to meet. Only an actor whose
    body there enters the ego's lane (``in_ego_lane``) counts: one in the
    next lane is not a lead of an ego riding near the lane's edge."""
    soon = jnp.arange(scene.actors.shape[0]) * scene.dt <= LEAD_LOOKAHEAD + 1e-6  # (N+1,)
    seen = soon[:, None] & scene.actor_valid  # (N+1, A)
    off = jnp.where(seen, jnp.abs(scene.actors[..., 1] - scene.ego[1]), jnp.inf)
    d_near = jnp.take_along_axis(scene.actors[..., 1], jnp.argmin(off, 0)[None], 0)[0]  # (A,)
    entering = in_ego_lane(scene, d_near, scene.actor_size[:, 1])
    s_lead, v_lead, _, _ = behavior.lead_and_rear(
        scene.ego[:2],
        scene.ego_size,
        jnp.stack([scene.actors[0, :, 0], d_near], -1),
        scene.actor_speed[0],
        scene.actor_valid[0] & entering,
        scene.actor_size,
    )
    return s_lead, v_lead


def stopping_decel(scene: Scenario) -> jax.Array:
    """() the deceleration [m/s^2] that stops the ego behind its lead's worst
    case (the lead brakes at ``a_brake_lead`` to a stop) with the safe
    distance of a standing ego left, braking from now (unclipped)."""
    lim = scene.limits
    s_lead, v_lead = lead(scene)
    hold = safety.safe_distance(jnp.float32(0.0), jnp.float32(0.0), lim)
    room = s_lead - hold + v_lead**2 / (2.0 * lim.a_brake_lead)
    return jnp.maximum(scene.ego[2], 0.0) ** 2 / (2.0 * jnp.maximum(room, 0.1))


def critical(scene: Scenario) -> jax.Array:
    """() bool: only the fail-safe can still stop the ego behind its lead's
    worst case: the ego is inside the RSS distance with zero response time,
    or stopping needs more than the planner may brake (Routine 1's doubled
    ``2 a_max_long`` inside a safe distance)."""
    s_lead, v_lead = lead(scene)
    lim = scene.limits
    now = lim.replace(t_response=jnp.zeros_like(lim.t_response))
    inside = safety.inside(s_lead, scene.ego[2], v_lead, now, "rss")
    return inside | (stopping_decel(scene) > 2.0 * lim.a_max_long)


def fail_safe_decel(scene: Scenario) -> jax.Array:
    """() the fail-safe's deceleration [m/s^2]: ``stopping_decel`` clipped to
    [a_max_long, a_brake]."""
    lim = scene.limits
    return jnp.clip(stopping_decel(scene), lim.a_max_long, lim.a_brake)


def fail_safe(scene: Scenario, horizon: int, dt: float) -> jax.Array:
    """(N+1, 2) brake in lane: the speed falls at ``fail_safe_decel`` to a
    stop, the lateral speed to 0 at ``a_max_lat``; k = 0 the ego's start [m].

    Positions are the running sum of the step speeds (s_k = s_{k-1} + v_k dt),
    the discrete motion whose backward differences are the speeds
    (``metrics.kinematics``), and every step brakes at exactly the rate: from
    a step-mean initial speed (SUMO) the step speeds are v_0 - a k dt; from an
    instantaneous one (``Scenario.instantaneous``) they are the means of the
    continuous v_0 - a t, v_0 - a (k - 1/2) dt, so the first step does not
    brake at twice the rate.
    """
    s0, d0, v0, vd0 = scene.ego
    a = fail_safe_decel(scene)
    a_lat = scene.limits.a_max_lat
    back = jnp.where(scene.instantaneous, 0.5, 0.0)
    k = (jnp.arange(1, horizon + 1, dtype=jnp.float32) - back) * dt
    v = jnp.maximum(jnp.maximum(v0, 0.0) - a * k, 0.0)
    vd = jnp.sign(vd0) * jnp.maximum(jnp.abs(vd0) - a_lat * k, 0.0)
    zero = jnp.zeros((1,), jnp.float32)
    s = s0 + jnp.concatenate([zero, jnp.cumsum(v) * dt])
    d = d0 + jnp.concatenate([zero, jnp.cumsum(vd) * dt])
    return jnp.stack([s, d], -1)


@functools.partial(jax.jit, static_argnames="cfg")
def safeguard(
    positions: jax.Array, feasible: jax.Array, scene: Scenario, cfg: PlannerConfig
) -> tuple[jax.Array, jax.Array]:
    """The positions to execute and whether the fail-safe took over.

    Args:
      positions: (N+1, 2) a planner's plan [m]; feasible: () bool, its
        feasibility against the prediction (``metrics.is_feasible``).
      scene: the scene it was planned in; cfg: horizon and dt.

    Returns:
      ((N+1, 2) positions, () bool fail-safe).
    """
    ok = feasible & jnp.all(jnp.isfinite(positions)) & ~critical(scene)
    safe = fail_safe(scene, cfg.horizon, cfg.dt)
    return jnp.where(ok, positions, safe), ~ok
