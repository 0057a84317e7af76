"""The behavioural layer: Routine 1 of the paper (appendix) and lead/rear detection.

Evaluated at every rollout step from the ego's current state and the actors at
that step. Everything is elementwise on scalars, so it jit-compiles and vmaps.

Not for: deciding manoeuvres. The routine only sets kinematic constraints; the
planner decides lane changes and speeds.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from stgjax.core import safety
from stgjax.core.types import FSPS, Limits, Scenario

NO_ACTOR_GAP = 1e6  # m: the gap reported when there is no lead / rear actor


@flax.struct.dataclass
class Constraints:
    """Output of Routine 1 for one step (scalars).

    Attributes:
      s_ddot_dec_max: allowed deceleration magnitude [m/s^2].
      s_ddot_acc_max: allowed acceleration [m/s^2].
      s_dot_max, s_dot_min: speed window [m/s] (DTT output).
      d_ddot_max: allowed lateral acceleration magnitude [m/s^2].
      v_rec: recommended speed [m/s] (FSPS output).
      v_gap: the fastest speed whose safe distance fits in the gap to the lead
        [m/s] (``safety.safe_speed``; large without a lead). Not in the paper:
        our safety rule (README, "Our choices").
    """

    s_ddot_dec_max: jax.Array
    s_ddot_acc_max: jax.Array
    s_dot_max: jax.Array
    s_dot_min: jax.Array
    d_ddot_max: jax.Array
    v_rec: jax.Array
    v_gap: jax.Array


def lead_and_rear(
    ego_sd: jax.Array,
    ego_size: jax.Array,
    actors_sd: jax.Array,
    actor_speed: jax.Array,
    actor_valid: jax.Array,
    actor_size: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Nearest valid actor ahead and behind in the ego's path.

    The one definition of a lead is ``safety.leads`` (ahead, and in the path:
    ``safety.is_lead``, the bodies overlap laterally, with SUMO's lateral
    safety gap); the rear is its mirror image behind. Gaps are bumper to
    bumper, |s_actor - s_ego| minus half of both lengths.

    Args:
      ego_sd: (2,) ego centre [m]; ego_size: (2,) (length, width) [m].
      actors_sd: (A, 2) actor centres [m]; actor_speed: (A,) [m/s];
      actor_valid: (A,) bool; actor_size: (A, 2) [m].

    Returns:
      (s_lead, v_lead, s_rear, v_rear): gaps [m] (``NO_ACTOR_GAP`` when
      there is none) and speeds [m/s] (0 when there is none).
    """
    ahead, gap_ahead = safety.leads(ego_sd, ego_size, actors_sd, actor_size, actor_valid)
    ds = actors_sd[:, 0] - ego_sd[0]
    in_path = safety.is_lead(actors_sd[:, 1] - ego_sd[1], ego_size[1], actor_size[:, 1])
    behind = actor_valid & in_path & (ds <= 0)
    gap_lead = jnp.where(ahead, gap_ahead, NO_ACTOR_GAP)
    gap_rear = jnp.where(behind, -ds - (ego_size[0] + actor_size[:, 0]) / 2, NO_ACTOR_GAP)
    i_lead, i_rear = jnp.argmin(gap_lead), jnp.argmin(gap_rear)
    has_lead, has_rear = jnp.any(ahead), jnp.any(behind)
    return (
        jnp.where(has_lead, gap_lead[i_lead], NO_ACTOR_GAP),
        jnp.where(has_lead, actor_speed[i_lead], 0.0),
        jnp.where(has_rear, gap_rear[i_rear], NO_ACTOR_GAP),
        jnp.where(has_rear, actor_speed[i_rear], 0.0),
    )


def power_bound(v_ego: jax.Array | float, limits: Limits) -> jax.Array:
    """The forward acceleration the vehicle's drive allows at ``v_ego``
    [m/s^2]: ``limits.accel_power`` / v (v at least 1 m/s); inf without a bound."""
    bounded = jnp.isfinite(limits.accel_power)
    power = jnp.where(bounded, limits.accel_power, 0.0)  # no inf * 0 in the gradient
    return jnp.where(bounded, power / jnp.maximum(v_ego, 1.0), jnp.inf)


def routine1(
    s_lead: jax.Array,
    s_rear: jax.Array,
    v_lead: jax.Array,
    v_rear: jax.Array,
    limits: Limits,
    task: jax.Array,
    *,
    v_ego: jax.Array | float = 0.0,
    rule: safety.Rule = "rss",
) -> Constraints:
    """Routine 1 ("Kinematic Constraints"), line by line.

    "Inside the safety gap" (lines 1, 7, 12, 17) is ``safety.inside``: with
    ``rule="paper"`` the paper's s_lead < s_safe; with ``"rss"`` the gap is
    below the safe distance of the follower (the ego behind its lead, the rear
    actor behind the ego).

    Args:
      s_lead, s_rear: gaps to the lead / rear actor [m].
      v_lead, v_rear: their speeds [m/s].
      limits: a_max_long, a_max_lat, v_max, v_min, v_rec, the safety limits
        and the drive's power (``power_bound``).
      task: ``DTT`` (0) or ``FSPS`` (1).
      v_ego: the ego's speed [m/s] (the ``rss`` rule's follower speed).
      rule: the safe distance, ``safety.RULES``.

    Returns:
      All six constraints; DTT uses the speed window, FSPS ``v_rec``
      (see ``speed_window``).
    """
    a_long, a_lat = limits.a_max_long, limits.a_max_lat
    v_gap = safety.safe_speed(s_lead, v_lead, limits, rule)
    if rule == "paper":
        lead = s_lead < limits.s_safe  # line 7
        rear = s_rear < limits.s_safe  # line 12
    else:
        lead = safety.inside(s_lead, v_ego, v_lead, limits, rule)
        rear = safety.inside(s_rear, v_rear, v_ego, limits, rule)
    fsps = task == FSPS
    # lines 1-6: nobody inside the safety gap -> comfort limits
    dec = jnp.where(lead, 2 * a_long, a_long)  # line 8
    s_dot_max = jnp.where(lead, v_lead, limits.v_max)  # line 9
    v_rec = jnp.where(lead & fsps, v_lead, limits.v_rec)  # lines 10-11
    acc = jnp.where(rear, 2 * a_long, a_long)  # line 13
    acc = jnp.minimum(acc, power_bound(v_ego, limits))  # what the vehicle's drive can do
    s_dot_min = jnp.where(rear, v_rear, limits.v_min)  # line 14
    v_rec = jnp.where(rear & fsps & (v_rec < s_dot_min), s_dot_min, v_rec)  # lines 15-16
    both = lead & rear  # line 17
    d_ddot_max = jnp.where(both, 2 * a_lat, a_lat)  # line 18
    s_dot_max = jnp.where(both & (s_dot_min > s_dot_max), s_dot_min, s_dot_max)  # lines 19-20
    if rule == "rss":
        # the lead's safe speed outranks a rear actor's floor: a follower that is
        # too close is its own driver's problem, a lead the ego runs into is ours
        s_dot_min = jnp.minimum(s_dot_min, jnp.minimum(v_gap, s_dot_max))
        v_rec = jnp.where(fsps, jnp.minimum(v_rec, jnp.maximum(v_gap, 0.0)), v_rec)
    return Constraints(
        s_ddot_dec_max=dec,
        s_ddot_acc_max=acc,
        s_dot_max=s_dot_max,
        s_dot_min=s_dot_min,
        d_ddot_max=d_ddot_max,
        v_rec=v_rec,
        v_gap=v_gap,
    )


def speed_window(c: Constraints, task: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The (s_dot_min, s_dot_max) the planner targets for the task.

    DTT uses Routine 1's speed window. FSPS returns only v_rec; our choice
    (docs/design.md, "FSPS") is to drive at most v_rec: window [min(s_dot_min, v_rec), v_rec].
    """
    fsps = task == FSPS
    hi = jnp.where(fsps, c.v_rec, c.s_dot_max)
    lo = jnp.where(fsps, jnp.minimum(c.s_dot_min, c.v_rec), c.s_dot_min)
    return lo, hi


def constraints_at(
    ego_sd: jax.Array,
    actors_sd: jax.Array,
    actor_speed: jax.Array,
    actor_valid: jax.Array,
    scenario: Scenario,
    *,
    ego_speed: jax.Array,
    rule: safety.Rule = "rss",
    slack: jax.Array | float = 0.0,
) -> Constraints:
    """Routine 1 for the ego at ``ego_sd`` among the actors of one step.

    Args:
      ego_sd: (2,) [m]; actors_sd: (A, 2) [m]; actor_speed: (A,) [m/s];
      actor_valid: (A,) bool; scenario: supplies sizes, limits, task;
      ego_speed: () the ego's s_dot [m/s]; rule: ``PlannerConfig.safety``;
      slack: added to both gaps [m] (the feasibility test's tolerance at the
        edge of a safe distance, ``metrics.kinematic_violations``).
    """
    s_lead, v_lead, s_rear, v_rear = lead_and_rear(
        ego_sd,
        scenario.ego_size,
        actors_sd,
        actor_speed,
        actor_valid,
        scenario.actor_size,
    )
    return routine1(
        s_lead + slack,
        s_rear + slack,
        v_lead,
        v_rear,
        scenario.limits,
        scenario.task,
        v_ego=ego_speed,
        rule=rule,
    )
