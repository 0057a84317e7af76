"""Scores and feasibility of a trajectory (paper §IV-C; docs/design.md).

The same functions score STG, MFP and the SUMO SL2015 trajectory, so the
planners are compared on identical terms.

Feasibility: finite positions, no collision (the ego's and a valid actor's
rectangles, centred on their positions, overlap in (s, d) at some k >= 1) and
no step deeper into a lead's safe distance, or a follower's that a lane change
moves in front of (``distance_violations``), and
every step k -> k+1 kinematically allowed: the speed in the reachable window
of ``graph.longitudinal_window`` (Routine 1's window with the safety-gap speed
``v_gap``, intersected with its acceleration limits; a ride at the full allowed
rate towards a window it cannot yet reach counts as allowed), |lateral
acceleration| <= Routine 1's d_ddot_max, the heading bound, and the body,
turned to the step's heading, on the road, or no farther off it than at
the start (``off_road``), with
``PlannerConfig.tolerance``. The first step's acceleration is the physical
one for the scene's kind of initial speed (``types.step_intervals``).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import behavior, graph, potentials, road, safety
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Metrics, Scenario, step_intervals


def kinematics(
    positions: jax.Array, scenario: Scenario, dt: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Velocities, accelerations and jerks by backward finite differences.

    They start from the ego's initial velocity and acceleration, so a plan
    that begins with a jump pays for it. Velocities are step means; the
    first step's acceleration acts over half a step from an instantaneous
    initial speed (``types.step_intervals``), so it is the physical one.

    Args:
      positions: (N+1, 2) (s, d) [m].

    Returns:
      (velocities, accelerations, jerk), each (N+1, 2); row 0 holds the
      initial velocity, the initial acceleration and zero jerk.
    """
    vel = jnp.concatenate([scenario.ego[None, 2:], jnp.diff(positions, axis=0) / dt])
    reach = step_intervals(scenario.instantaneous, positions.shape[0] - 1, dt)
    acc = jnp.concatenate([scenario.ego_accel[None], jnp.diff(vel, axis=0) / reach[:, None]])
    jerk = jnp.concatenate([jnp.zeros((1, 2)), jnp.diff(acc, axis=0) / dt])
    return vel, acc, jerk


def smoothed(positions: jax.Array, scenario: Scenario, dt: float, steps: int) -> jax.Array:
    """(N+1, 2) the plan with its accelerations after the first step averaged
    over ``steps`` (odd) centred steps, the ends held, and the positions
    integrated again from the ego's speed (the inverse of ``kinematics``).

    Step 1's acceleration, so position 1, is kept; a plan of constant
    acceleration is unchanged. It removes the step-to-step wobble of a
    plan's acceleration, which the mean |J| (discomfort) counts in full.
    """
    vel, acc, _ = kinematics(positions, scenario, dt)
    h = steps // 2
    tail = jnp.concatenate([acc[2:3].repeat(h, 0), acc[2:], acc[-1:].repeat(h, 0)])
    total = jnp.cumsum(jnp.concatenate([jnp.zeros_like(tail[:1]), tail]), axis=0)
    mean = (total[steps:] - total[:-steps]) / steps  # each window's sum, one op for any width
    return integrated(jnp.concatenate([acc[1:2], mean]), positions[0], vel[0], scenario, dt)


def integrated(
    accelerations: jax.Array, start: jax.Array, speed: jax.Array, scenario: Scenario, dt: float
) -> jax.Array:
    """(N+1, 2) the positions [m] of a plan from its accelerations of steps
    1..N ((N, 2) [m/s^2]), its start ((2,) [m]) and the ego's speed ((2,)
    [m/s]): the inverse of ``kinematics`` (each step's acceleration over its
    ``types.step_intervals`` reach, each step's mean velocity over dt)."""
    reach = step_intervals(scenario.instantaneous, accelerations.shape[0], dt)
    vel = speed + jnp.cumsum(accelerations * reach[:, None], axis=0)
    return jnp.concatenate([start[None], start + jnp.cumsum(vel * dt, axis=0)])


def better(
    feasible: jax.Array, loss: jax.Array, than_feasible: jax.Array, than_loss: jax.Array
) -> jax.Array:
    """() bool: the planner's order of two plans, feasibility first, then the
    lower loss (NaN never wins)."""
    return (feasible & ~than_feasible) | ((feasible == than_feasible) & (loss < than_loss))


def speeds_at_steps(positions: jax.Array, scenario: Scenario, dt: float) -> jax.Array:
    """(N+1, 2) the ego's velocity at each step k = 0..N [m/s].

    Row 0 is the scene's. After it, with a step-mean initial speed (SUMO)
    the mean of the step that ends at k, as SUMO reports its speeds; with an
    instantaneous one, the speed at k of the motion whose step means are the
    speeds at the steps' midpoints: halfway between the means of the steps
    either side of k (the last step's acceleration held at N).
    """
    vel, _, _ = kinematics(positions, scenario, dt)
    mean = vel[1:]
    after = jnp.concatenate([mean[1:], 2 * mean[-1:] - mean[-2:-1]], axis=0)
    now = jnp.where(scenario.instantaneous, (mean + after) / 2, mean)
    return jnp.concatenate([vel[:1], now], axis=0)


def collisions(positions: jax.Array, scenario: Scenario) -> jax.Array:
    """(N,) bool, rectangle overlap with a valid actor at k = 1..N."""
    delta = jnp.abs(scenario.actors[1:] - positions[1:, None, :])  # (N, A, 2)
    reach = (scenario.ego_size + scenario.actor_size) / 2  # (A, 2)
    hit = (delta[..., 0] < reach[:, 0]) & (delta[..., 1] < reach[:, 1])
    return jnp.any(hit & scenario.actor_valid[1:], axis=-1)


def kinematic_violations(positions: jax.Array, scenario: Scenario, cfg: PlannerConfig) -> jax.Array:
    """(N,) bool, step k -> k+1 breaks a speed, acceleration, steering or
    road limit.

    Routine 1's limits jump where a gap crosses a safe distance (inside it,
    the lead's speed caps the window and braking may double), so within
    ``tolerance.gap`` of that edge, on either side of it, a step keeps the
    limits of either side: float32 rounding of the positions (s measured
    from the ego or not) must not decide feasibility. With
    ``PlannerConfig.safety_margin`` a step may also keep the limits the
    planner applied (every gap shorter by it: inside the margin it may brake
    harder).
    """
    vel, acc, _ = kinematics(positions, scenario, cfg.dt)
    reach = step_intervals(scenario.instantaneous, cfg.horizon, cfg.dt)
    tol = cfg.tolerance

    def bad(pos, v, act, spd, val, v_next, a_next, reach_dt, slack):
        c = behavior.constraints_at(
            pos, act, spd, val, scenario, ego_speed=v[0], rule=cfg.safety, slack=slack
        )
        lo, hi = graph.longitudinal_window(v[0], c, scenario.task, reach_dt)
        speed_bad = (v_next[0] < lo - tol.speed) | (v_next[0] > hi + tol.speed)
        long_bad = (a_next[0] > c.s_ddot_acc_max + tol.accel) | (
            a_next[0] < -c.s_ddot_dec_max - tol.accel
        )
        lat_bad = jnp.abs(a_next[1]) > c.d_ddot_max + tol.accel
        if cfg.heading_max is not None:  # above the heading bound, unless slowing at full rate
            cap = graph.heading_bound(v[0], cfg.heading_max)
            slowest = jnp.maximum(jnp.abs(v[1]) - c.d_ddot_max * reach_dt, cap)
            lat_bad |= jnp.abs(v_next[1]) > slowest + tol.speed
        return speed_bad | long_bad | lat_bad

    def step(pos, v, a, act, spd, val, v_next, a_next, reach_dt, pos_next):
        # bad only if bad at every slack: the gaps as they are, either side of a
        # safe distance's edge, and the planner's own gaps (shorter by the margin)
        slacks = (0.0, tol.gap, -tol.gap) + ((-cfg.safety_margin,) if cfg.safety_margin else ())
        limits_bad = functools.reduce(
            jnp.logical_and,
            (bad(pos, v, act, spd, val, v_next, a_next, reach_dt, x) for x in slacks),
        )
        # the steering: the lateral acceleration changes by at most its jerk
        jerk = graph.steering_jerk(v[0], scenario.limits)
        steering_bad = jnp.abs(a_next[1] - a[1]) > jerk * cfg.dt + tol.accel
        return limits_bad | steering_bad | off_road(pos_next, v_next, scenario, tol.road)

    return jax.vmap(step)(
        positions[:-1],
        vel[:-1],
        acc[:-1],
        scenario.actors[:-1],
        scenario.actor_speed[:-1],
        scenario.actor_valid[:-1],
        vel[1:],
        acc[1:],
        reach,
        positions[1:],
    )


def off_road(
    position: jax.Array, velocity: jax.Array, scenario: Scenario, tol: jax.Array | float = 0.0
) -> jax.Array:
    """(...) bool: the ego's body, turned to the heading of ``velocity``,
    reaches beyond a road edge by more than ``tol`` [m] and farther than it
    does beyond that edge at k = 0 (``road.beyond_road``,
    ``road.start_beyond_road``).

    A start with its body over an edge (a recording's car a few centimetres
    over a lanelet's bound) may move back onto the road or keep its depth,
    not go deeper; moving back, the rear corners swing out as the body turns
    (``road.body_extent``), so while the step moves toward the road only
    its unturned body's depth counts (the planner's ``graph.lateral_window``
    keeps the same rule). Without this every plan from such a
    start breaks the rule at its first step, and the closed loop's fail-safe
    brakes to a stop for it (the ``distance`` rule treats a start inside a
    lead's safe distance alike). A start on the road keeps the plain rule.

    Args:
      position: (..., 2) (s, d) [m]; velocity: (..., 2) (s_dot, d_dot), the
        step's mean [m/s].
    """
    start = road.start_beyond_road(scenario)  # (2,): the lower edge, the upper
    allowed = start + tol
    # away from each edge: the lower one's is +d, the upper one's -d
    toward_road = jnp.stack([velocity[..., 1] > 0.0, velocity[..., 1] < 0.0], -1)
    unturned = road.beyond_road(position, None, scenario)
    swinging_back = (start > 0.0) & toward_road & (unturned <= allowed)
    over = (road.beyond_road(position, velocity, scenario) > allowed) & ~swinging_back
    return jnp.any(over, axis=-1)


def distance_violations(positions: jax.Array, scenario: Scenario, cfg: PlannerConfig) -> jax.Array:
    """(N,) bool, step k -> k+1 takes the ego deeper into a lead's safe
    distance, or into the safe distance of a follower it moves in front of.

    ``safety.shortfall`` (how far inside its worst lead's safe distance the
    ego is) may not grow by more than ``tolerance.gap``: a plan cannot enter a
    lead's safe distance, by closing in or by a lateral move into another
    lane's gap, and one that starts inside (a lead cut in or braked) must
    brake at least as fast as the shortfall would grow. The same holds for
    ``safety.follower_shortfall`` over the actors that would not be in the
    path of an ego that kept its start lateral position: a lane change may not
    cut in front of the target lane's follower inside its safe distance (an
    actor that changes into the ego's lane behind it is not the ego's to keep
    away). The ego's speed at step k is ``speeds_at_steps``'s, at the time of
    its position.
    """
    vel = speeds_at_steps(positions, scenario, cfg.dt)
    # (N+1, A) the actors in the path of an ego that kept its start lateral
    # position: the others come behind it only by the ego's own lateral move
    kept = safety.is_lead(
        scenario.actors[..., 1] - positions[0, 1], scenario.ego_size[1], scenario.actor_size[:, 1]
    )

    def one(fn, pos, v, act, spd, val):
        return fn(
            pos,
            v,
            scenario.ego_size,
            act,
            spd,
            val,
            scenario.actor_size,
            scenario.limits,
            cfg.safety,
        )

    def grows(fn, valid):
        short = jax.vmap(functools.partial(one, fn))(
            positions, vel[:, 0], scenario.actors, scenario.actor_speed, valid
        )
        return short[1:] > short[:-1] + cfg.tolerance.gap

    return grows(safety.shortfall, scenario.actor_valid) | grows(
        safety.follower_shortfall, scenario.actor_valid & ~kept
    )


RULES = ("finite", "collision", "road", "kinematic", "distance")


def violations(positions: jax.Array, scenario: Scenario, cfg: PlannerConfig) -> dict:
    """(N,) bool per rule of the feasibility test, step k -> k+1 at index k:
    ``collision`` (``collisions``), ``road`` (the turned body off the road,
    ``off_road``), ``kinematic`` (``kinematic_violations``, the road
    included), ``distance`` (``distance_violations``) and ``finite``."""
    vel, _, _ = kinematics(positions, scenario, cfg.dt)
    return dict(
        finite=~jnp.all(jnp.isfinite(positions[1:]), axis=-1),
        collision=collisions(positions, scenario),
        road=off_road(positions[1:], vel[1:], scenario, cfg.tolerance.road),
        kinematic=kinematic_violations(positions, scenario, cfg),
        distance=distance_violations(positions, scenario, cfg),
    )


def explain(
    positions: Any, scenario: Scenario, cfg: PlannerConfig
) -> tuple[str | None, int | None]:
    """Why a trajectory is infeasible, on the host: (the first rule of
    ``RULES`` that fails, the first step k of k -> k+1 where it does), or
    (None, None) for a feasible one. ``road`` is named before ``kinematic``,
    which includes it."""
    bad = jax.device_get(violations(jnp.asarray(positions, jnp.float32), scenario, cfg))
    first = {rule: np.flatnonzero(bad[rule]) for rule in RULES}
    failing = [(int(k[0]), RULES.index(rule), rule) for rule, k in first.items() if k.size]
    if not failing:
        return None, None
    step, _, rule = min(failing)
    return rule, step


def is_feasible(positions: jax.Array, scenario: Scenario, cfg: PlannerConfig) -> jax.Array:
    """() bool: finite, no collision, no kinematic violation and no step
    deeper into a lead's safe distance over the horizon."""
    bad = (
        collisions(positions, scenario)
        | kinematic_violations(positions, scenario, cfg)
        | distance_violations(positions, scenario, cfg)
    )
    return ~jnp.any(bad) & jnp.all(jnp.isfinite(positions))


def min_time_to_collision(positions: jax.Array, scenario: Scenario, dt: float) -> jax.Array:
    """() smallest gap / closing speed to an actor ahead that overlaps the
    ego laterally, over k = 0..N [s]; inf when the ego never closes in."""
    vel, _, _ = kinematics(positions, scenario, dt)
    delta = scenario.actors - positions[:, None, :]  # (N+1, A, 2)
    reach = (scenario.ego_size + scenario.actor_size) / 2
    gap = delta[..., 0] - reach[:, 0]
    closing = vel[:, None, 0] - scenario.actor_speed
    ahead = (
        scenario.actor_valid
        & (delta[..., 0] > 0)
        & (jnp.abs(delta[..., 1]) < reach[:, 1])
        & (closing > 0)
    )
    ttc = jnp.where(ahead, jnp.maximum(gap, 0.0) / jnp.where(ahead, closing, 1.0), jnp.inf)
    return jnp.min(ttc)


@jax.named_scope("evaluate")
def evaluate(positions: jax.Array, scenario: Scenario, cfg: PlannerConfig) -> Metrics:
    """Scores one trajectory; jit- and vmap-compatible.

    Args:
      positions: (N+1, 2) (s, d) [m], k = 0 the ego's start.
      scenario: the scenario it was planned in.
      cfg: supplies dt, the potential constants and the tolerances.

    Returns:
      ``Metrics``: risk = mean of U_o over k = 1..N; discomfort = mean |J| over
      k = 1..N [m/s^3]; distance = s_N - s_0 [m]; collision, kinematic_ok,
      feasible; ttc_min [s]; max |accelerations| [m/s^2] and max |J|.
    """
    n1 = scenario.actors.shape[-3]
    if positions.shape != (n1, 2):
        raise ValueError(
            f"positions has shape {positions.shape}; evaluate scores one (N+1, 2) = ({n1}, 2) "
            "trajectory of (s, d) that starts at the ego (k = 0); vmap it for a batch"
        )
    if cfg.horizon + 1 != n1:
        raise ValueError(
            f"PlannerConfig.horizon={cfg.horizon} but the scenario has {n1 - 1} steps: use "
            f"PlannerConfig(horizon={n1 - 1}) or a scenario of that horizon"
        )
    u_o, _ = potentials.trajectory_potentials(positions, scenario, cfg)
    _, acc, jerk = kinematics(positions, scenario, cfg.dt)
    jerk_norm = jnp.linalg.norm(jerk[1:], axis=-1)
    collision = jnp.any(collisions(positions, scenario))
    kinematic_ok = ~jnp.any(kinematic_violations(positions, scenario, cfg))
    keeps_distance = ~jnp.any(distance_violations(positions, scenario, cfg))
    return Metrics(
        risk=jnp.mean(u_o),
        discomfort=jnp.mean(jerk_norm),
        distance=positions[-1, 0] - positions[0, 0],
        collision=collision,
        kinematic_ok=kinematic_ok,
        keeps_distance=keeps_distance,
        feasible=kinematic_ok & keeps_distance & ~collision & jnp.all(jnp.isfinite(positions)),
        ttc_min=min_time_to_collision(positions, scenario, cfg.dt),
        max_accel_long=jnp.max(jnp.abs(acc[1:, 0])),
        max_accel_lat=jnp.max(jnp.abs(acc[1:, 1])),
        max_jerk=jnp.max(jerk_norm),
    )
