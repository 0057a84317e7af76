"""The fail-safe of a receding-horizon controller: what the ego executes when
its planner's answer cannot be trusted.

``safeguard(positions, feasible, scene, cfg)`` passes a plan through when it is
feasible against the prediction and the ego is not already critically close
to its lead; otherwise it replaces the plan with ``fail_safe``: brake in lane,
as hard as stopping behind the lead's worst case needs, at least the comfort
``a_max_long`` and at most the emergency ``limits.a_brake``. "Critically
close" (``critical``) is inside the RSS distance without a response time, or
so close that stopping behind a lead braking at its maximum needs more than
the planner's own braking limit: only braking now, at up to the emergency
deceleration, keeps the ego behind that lead. An infeasible plan is never executed.

Both closed loops (``closed_loop.drive`` over a recording, ``cosim.run`` in
SUMO) call it, so a fallback means the same thing in both.

Not for: planning (``planner``), or deciding when to replan.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from stgjax import behavior, safety
from stgjax.config import PlannerConfig
from stgjax.types import Scenario


def _lead(scene: Scenario) -> tuple[jax.Array, jax.Array]:
    """Gap [m] and speed [m/s] of the ego's lead at k = 0 (``NO_ACTOR_GAP``, 0 without)."""
    s_lead, v_lead, _, _ = behavior.lead_and_rear(
        scene.ego[:2],
        scene.ego_size,
        scene.actors[0],
        scene.actor_speed[0],
        scene.actor_valid[0],
        scene.actor_size,
    )
    return s_lead, v_lead


def stopping_decel(scene: Scenario) -> jax.Array:
    """() the deceleration [m/s^2] that stops the ego behind its lead's worst
    case (the lead brakes at ``a_brake_lead`` to a stop) with the safe
    distance of a standing ego left, braking from now (unclipped)."""
    lim = scene.limits
    s_lead, v_lead = _lead(scene)
    hold = safety.safe_distance(jnp.float32(0.0), jnp.float32(0.0), lim)
    room = s_lead - hold + v_lead**2 / (2.0 * lim.a_brake_lead)
    return jnp.maximum(scene.ego[2], 0.0) ** 2 / (2.0 * jnp.maximum(room, 0.1))


def critical(scene: Scenario) -> jax.Array:
    """() bool: only the fail-safe can still stop the ego behind its lead's
    worst case: the ego is inside the RSS distance with zero response time,
    or stopping needs more than the planner may brake (Routine 1's doubled
    ``2 a_max_long`` inside a safe distance)."""
    s_lead, v_lead = _lead(scene)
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
    """(N+1, 2) brake in lane: the speed falls at ``fail_safe_decel`` to a stop,
    the lateral speed to 0 at ``a_max_lat``; k = 0 the ego's start [m]."""
    s0, d0, v0, vd0 = scene.ego
    a = fail_safe_decel(scene)
    a_lat = scene.limits.a_max_lat
    t = jnp.arange(horizon + 1, dtype=jnp.float32) * dt
    v0 = jnp.maximum(v0, 0.0)
    tc = jnp.minimum(t, v0 / a)
    s = s0 + v0 * tc - 0.5 * a * tc**2
    tl = jnp.minimum(t, jnp.abs(vd0) / a_lat)
    d = d0 + vd0 * tl - 0.5 * jnp.sign(vd0) * a_lat * tl**2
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
