"""Potential functions of the paper, eqs. (17)-(21): the planner's loss and MFP's cost.

Our reading of "distanced by ds and dd" (eqs. 17-18): ds is the bumper-to-bumper
gap (|s_i - s| minus half of both lengths, smoothly floored at 0, so an actor
alongside has ds ~ 0 and a truck counts by its length), dd the lateral offset
of the centres. Empty actor slots are replaced by a far sentinel before any
division ("double where"), so values and gradients stay finite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stgjax.core import behavior
from stgjax.core.config import PlannerConfig, PotentialConfig
from stgjax.core.types import Scenario

FAR = 1e3  # m, sentinel distance of an empty slot
GAP_SOFTNESS = 0.5  # m, width of the smooth floor of the longitudinal gap


def longitudinal_gap(ds: jax.Array, reach: jax.Array) -> jax.Array:
    """Bumper-to-bumper gap |ds| - reach, floored smoothly at 0 [m]:
    0.5 (x + sqrt(x^2 + GAP_SOFTNESS^2)); keeps a gradient inside an overlap."""
    x = jnp.abs(ds) - reach
    return 0.5 * (x + jnp.sqrt(x**2 + GAP_SOFTNESS**2))


def u_long(ds: jax.Array, p: PotentialConfig) -> jax.Array:
    """Eq. (17): b1 / (b2 |ds| + eps1)^2; ds [m]."""
    return p.b1 / (p.b2 * jnp.abs(ds) + p.eps1) ** 2


def u_lat(ds: jax.Array, dd: jax.Array, p: PotentialConfig) -> jax.Array:
    """Eq. (18): b3 U_long / (b4 |dd| + eps1)^2; ds, dd [m]."""
    return p.b3 * u_long(ds, p) / (p.b4 * jnp.abs(dd) + p.eps1) ** 2


def u_obstacle(
    ego_sd: jax.Array,
    actors_sd: jax.Array,
    valid: jax.Array,
    reach: jax.Array,
    p: PotentialConfig,
) -> jax.Array:
    """Eq. (19): U_o = sum of U_lat over the valid actors.

    Args:
      ego_sd: (2,) [m]; actors_sd: (A, 2) [m]; valid: (A,) bool;
      reach: (A,) half the ego's plus half each actor's length [m].
    """
    delta = jnp.where(valid[:, None], actors_sd - ego_sd, FAR)
    gap = longitudinal_gap(delta[:, 0], reach)
    return jnp.sum(jnp.where(valid, u_lat(gap, delta[:, 1], p), 0.0))


def reach(scenario: Scenario) -> jax.Array:
    """(A,) half the ego's plus half each actor's length [m]."""
    return (scenario.ego_size[0] + scenario.actor_size[:, 0]) / 2


def u_velocity(
    s_dot: jax.Array, u_o: jax.Array, s_dot_max: jax.Array, p: PotentialConfig
) -> jax.Array:
    """Eq. (20): c1 (c2 / (U_o + eps2))^(s_dot_max / s_dot).

    s_dot [m/s] is clamped to ``p.speed_floor`` in the exponent.
    """
    exponent = s_dot_max / jnp.maximum(s_dot, p.speed_floor)
    return p.c1 * (p.c2 / (u_o + p.eps2)) ** exponent


def step_potentials(
    y_next: jax.Array,
    s_dot_next: jax.Array,
    s_dot_max: jax.Array,
    actors_next: jax.Array,
    valid_next: jax.Array,
    reach_s: jax.Array,
    p: PotentialConfig,
) -> tuple[jax.Array, jax.Array]:
    """(U_o^{k+1}, U_v^{k+1}) of one step; ``s_dot_max`` from Routine 1 at step k."""
    u_o = u_obstacle(y_next, actors_next, valid_next, reach_s, p)
    return u_o, u_velocity(s_dot_next, u_o, s_dot_max, p)


def trajectory_potentials(
    positions: jax.Array, scenario: Scenario, cfg: PlannerConfig
) -> tuple[jax.Array, jax.Array]:
    """U_o^{k+1} and U_v^{k+1} for k = 0..N-1 along a given trajectory.

    Routine 1 runs at each step k from the trajectory's own state, as inside
    the STG rollout, so this equals the rollout's loss terms.

    Args:
      positions: (N+1, 2) (s, d) [m], k = 0 the ego's start.

    Returns:
      (U_o, U_v), each (N,).
    """
    speed = jnp.diff(positions[:, 0]) / cfg.dt  # s_dot at k = 1..N
    speed_k = jnp.concatenate([scenario.ego[2:3], speed[:-1]])  # s_dot at k = 0..N-1

    def one(k_pos, k_act, k_spd, k_val, next_act, next_val, next_pos, next_speed, k_speed):
        c = behavior.constraints_at(
            k_pos, k_act, k_spd, k_val, scenario, ego_speed=k_speed, rule=cfg.safety
        )
        _, hi = behavior.speed_window(c, scenario.task)
        return step_potentials(
            next_pos, next_speed, hi, next_act, next_val, reach(scenario), cfg.potential
        )

    return jax.vmap(one)(
        positions[:-1],
        scenario.actors[:-1],
        scenario.actor_speed[:-1],
        scenario.actor_valid[:-1],
        scenario.actors[1:],
        scenario.actor_valid[1:],
        positions[1:],
        speed,
        speed_k,
    )


def u_total(positions: jax.Array, scenario: Scenario, cfg: PlannerConfig) -> jax.Array:
    """Eq. (21): sum over k of U_o^{k+1} + U_v^{k+1}; positions (N+1, 2) [m]."""
    u_o, u_v = trajectory_potentials(positions, scenario, cfg)
    return jnp.sum(u_o + u_v)
