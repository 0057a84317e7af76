"""One safe distance and one definition of "lead", for every part of stgjax.

The planner's speed window (``behavior.routine1``), the feasibility test of
every planner (``metrics``), the closed loop's conflict test and its scores
(``sumo_drive``) all call these functions, so "inside the safety distance" and
"the lead" mean the same thing wherever they are counted.

**Lead.** An actor ahead of the ego (centre ahead, ``ds > 0``) whose body
overlaps the ego's lateral extent widened by ``LATERAL_MARGIN`` on each side:
``|dd| < (w_ego + w_actor) / 2 + LATERAL_MARGIN``. It is the set of actors the
ego would run into if it kept its lateral position, plus SUMO's lateral
safety gap, so a wide truck half in the next lane is a lead and a car centred
in the next lane is not; during a lane change the leads of both lanes count
(the gap a lane change enters). Rear actors are defined the same way behind.
Gaps are bumper to bumper: ``|ds| - (l_ego + l_actor) / 2``.

**Followers.** A lane change also enters the gap in front of the target
lane's follower: a plan may not move the ego into the safe distance of an
actor behind it that an ego keeping its start lateral position would not
have behind it (``follower_shortfall``, the follower at its speed behind the
ego at its own). A follower behind the ego in its lane, or one that changes into
it, is its driver's to keep (braking would only bring it closer,
accelerating is not always allowed).

**Safe distance** (``rule="rss"``, the default): the RSS safe longitudinal
distance (Shalev-Shwartz, Shammah and Shashua 2017, "On a Formal Model of
Safe and Scalable Self-driving Cars", Definition 1) plus a standstill gap::

    d_safe = s_stop + v rho + a_acc rho^2 / 2 + (v + a_acc rho)^2 / (2 b_ego)
             - v_lead^2 / (2 b_lead),       floored at s_stop

with rho = ``limits.t_response``, a_acc = ``limits.a_max_long`` (the worst
acceleration during the response), b_ego = ``limits.a_brake`` (the braking the
ego can count on: the fail-safe's emergency deceleration), b_lead =
``limits.a_brake_lead`` (the lead's maximum braking) and s_stop =
``limits.s_stop``. A follower at d_safe can stop behind a lead that brakes at
b_lead from now, by responding within rho and then braking at b_ego.
``rule="paper"`` is the paper's Routine 1: a constant gap ``limits.s_safe``,
and the speed cap of our earlier rule (closing in on the lead only as fast as
braking at a_max_long can undo before the gap reaches s_safe).

Not for: lateral safety (the potentials and the collision test handle it).
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

from stgjax.core.types import Limits

Rule = Literal["rss", "paper"]
RULES = ("rss", "paper")
# m, SUMO's default lateral safety gap of the sublane model (vType minGapLat)
LATERAL_MARGIN = 0.6


def _check_rule(rule: str) -> None:
    if rule not in RULES:
        raise ValueError(f"safety rule={rule!r}: use 'rss' or 'paper'")


def is_lead(dd: jax.Array, ego_width: jax.Array, actor_width: jax.Array) -> jax.Array:
    """Bool, the actor is in the ego's path laterally (the lead / rear test).

    Args:
      dd: (...) lateral offset d_actor - d_ego [m]; ego_width: () [m];
        actor_width: (...) [m].
    """
    return jnp.abs(dd) < (ego_width + actor_width) / 2 + LATERAL_MARGIN


def safe_distance(v: jax.Array, v_lead: jax.Array, limits: Limits, rule: Rule = "rss") -> jax.Array:
    """Bumper-to-bumper gap a follower at ``v`` needs behind a lead at ``v_lead`` [m].

    Args:
      v, v_lead: (...) speeds of the follower and the lead [m/s].
      limits: t_response, a_max_long, a_brake, a_brake_lead, s_stop (``rss``)
        or s_safe (``paper``).
    """
    _check_rule(rule)
    if rule == "paper":
        return jnp.broadcast_to(limits.s_safe, jnp.shape(v))
    rho, a_acc = limits.t_response, limits.a_max_long
    v = jnp.maximum(v, 0.0)
    u = v + a_acc * rho  # the follower's speed at the end of its response
    d = (
        v * rho
        + 0.5 * a_acc * rho**2
        + u**2 / (2.0 * limits.a_brake)
        - jnp.maximum(v_lead, 0.0) ** 2 / (2.0 * limits.a_brake_lead)
    )
    return limits.s_stop + jnp.maximum(d, 0.0)


def rss_speed(gap: jax.Array, v_lead: jax.Array, limits: Limits) -> jax.Array:
    """The inverse of the ``rss`` ``safe_distance`` in v: the fastest follower
    speed whose safe distance fits in ``gap`` [m/s]; 0 when even a standing
    follower is too close (a gap below s_stop).

    Args:
      gap: (...) bumper-to-bumper gap to the lead [m]; v_lead: (...) [m/s].
    """
    rho, a_acc, b = limits.t_response, limits.a_max_long, limits.a_brake
    # with u = v + a_acc rho: u^2 / (2 b) + u rho - c = 0
    c = (
        gap
        - limits.s_stop
        + 0.5 * a_acc * rho**2
        + jnp.maximum(v_lead, 0.0) ** 2 / (2.0 * limits.a_brake_lead)
    )
    disc = rho**2 + 2.0 * jnp.maximum(c, 0.0) / b
    u = b * (jnp.sqrt(jnp.where(disc > 0, disc, 1.0)) - rho)
    v = jnp.where(disc > 0, u - a_acc * rho, 0.0)
    return jnp.where(gap >= limits.s_stop, jnp.maximum(v, 0.0), 0.0)


def _approach_speed(gap: jax.Array, v_lead: jax.Array, a: jax.Array, hold: jax.Array):
    """v_lead + sqrt(2 a (gap - hold)): braking at ``a`` from it reaches the
    lead's speed as the gap shrinks to ``hold``; v_lead once there."""
    room = gap - hold
    safe_room = jnp.where(room > 0, room, 1.0)  # sqrt has no gradient at 0
    return v_lead + jnp.where(room > 0, jnp.sqrt(2.0 * a * safe_room), 0.0)


def safe_speed(gap: jax.Array, v_lead: jax.Array, limits: Limits, rule: Rule = "rss") -> jax.Array:
    """The planner's speed cap behind a lead ``gap`` metres ahead [m/s].

    ``rss``: the smaller of ``rss_speed`` (the safe distance holds now) and the
    approach speed from which braking at the comfort a_max_long brings the ego
    to the lead's speed no closer than the safe distance at equal speeds: a
    follower below the cap stays outside the safe distance braking at comfort
    rates, instead of slipping inside it while it closes in. ``paper``: the
    approach speed to the paper's gap s_safe (v_lead inside it, Routine 1's
    line 9). Differentiable in ``gap`` away from those corners.

    Args:
      gap: (...) bumper-to-bumper gap to the lead [m]; v_lead: (...) [m/s].
    """
    _check_rule(rule)
    a = limits.a_max_long
    if rule == "paper":
        return _approach_speed(gap, v_lead, a, limits.s_safe)
    hold = safe_distance(v_lead, v_lead, limits, rule)
    return jnp.minimum(rss_speed(gap, v_lead, limits), _approach_speed(gap, v_lead, a, hold))


def inside(
    gap: jax.Array, v: jax.Array, v_lead: jax.Array, limits: Limits, rule: Rule = "rss"
) -> jax.Array:
    """Bool, a follower at ``v`` is inside its safe distance behind the lead."""
    return gap < safe_distance(v, v_lead, limits, rule)


def leads(
    ego_sd: jax.Array,
    ego_size: jax.Array,
    actors_sd: jax.Array,
    actor_size: jax.Array,
    valid: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Which actors are leads of the ego, and their gaps.

    Args:
      ego_sd: (..., 2) [m]; ego_size: (2,) (length, width) [m];
      actors_sd: (..., A, 2) [m]; actor_size: (A, 2) [m]; valid: (..., A) bool.

    Returns:
      (lead, gap): (..., A) bool and bumper-to-bumper gap [m] (meaningful
      where ``lead``; negative when the bodies overlap longitudinally).
    """
    delta = actors_sd - ego_sd[..., None, :]
    lead = valid & (delta[..., 0] > 0) & is_lead(delta[..., 1], ego_size[1], actor_size[..., 1])
    gap = delta[..., 0] - (ego_size[0] + actor_size[..., 0]) / 2
    return lead, gap


def shortfall(
    ego_sd: jax.Array,
    v_ego: jax.Array,
    ego_size: jax.Array,
    actors_sd: jax.Array,
    actor_speed: jax.Array,
    valid: jax.Array,
    actor_size: jax.Array,
    limits: Limits,
    rule: Rule = "rss",
) -> jax.Array:
    """() how far the ego is inside the safe distance of its worst lead [m], 0
    outside every lead's.

    Args:
      ego_sd: (2,) [m]; v_ego: () [m/s]; ego_size: (2,) [m];
      actors_sd: (A, 2) [m]; actor_speed: (A,) [m/s]; valid: (A,) bool;
      actor_size: (A, 2) [m].
    """
    lead, gap = leads(ego_sd, ego_size, actors_sd, actor_size, valid)
    need = safe_distance(v_ego, actor_speed, limits, rule)
    return jnp.max(jnp.where(lead, jnp.maximum(need - gap, 0.0), 0.0))


def follower_shortfall(
    ego_sd: jax.Array,
    v_ego: jax.Array,
    ego_size: jax.Array,
    actors_sd: jax.Array,
    actor_speed: jax.Array,
    valid: jax.Array,
    actor_size: jax.Array,
    limits: Limits,
    rule: Rule = "rss",
) -> jax.Array:
    """() how far the ego is inside the safe distance of its worst follower
    [m]: an actor in ``valid`` behind it in its path, at ``actor_speed``
    behind the ego at ``v_ego``; 0 when every follower is outside its own.

    Args: as ``shortfall``; ``valid`` (A,) selects the followers that count
      (``metrics.distance_violations``: those a lane change moves in front of).
    """
    back = jnp.array([-1.0, 1.0])  # s mirrored: the actors behind are the leads
    rear, gap = leads(ego_sd * back, ego_size, actors_sd * back, actor_size, valid)
    need = safe_distance(actor_speed, v_ego, limits, rule)
    return jnp.max(jnp.where(rear, jnp.maximum(need - gap, 0.0), 0.0))
