"""Actor predictors: where the actors seen now will be over the horizon.

Every predictor has one signature, ``(sd, speed, accel, horizon, dt) ->
(horizon + 1, n, 2)`` predicted centres (s, d) [m], row 0 = now, from the
actors' centres ``sd`` (n, 2) [m], their speeds along the path ``speed`` (n,)
[m/s] and accelerations along it ``accel`` (n,) [m/s^2]. They are pure jnp
functions of arrays (jit-able, vmap-able); ``horizon`` and ``dt`` are static.

- ``constant_velocity``: the usual baseline; ignores ``accel``.
- ``constant_acceleration``: the measured acceleration held, never driving
  backwards (a braking actor stops and stays).
- ``held_acceleration(hold)``: the measured acceleration for ``hold`` seconds,
  then the speed reached (the closed loop's default, ``hold`` = 2 s).
- ``braking``: the worst case for a follower, every actor brakes at
  ``a_brake`` from now to a stop (the future behind the RSS safe distance of
  ``stgjax.core.safety``: a plan outside that distance can still stop behind it).

``futures`` stacks several into (F, horizon + 1, n, 2), a small set of futures
to check a plan against in one ``vmap``.

Lateral motion is one rule for every predictor (``lateral_shift``): an actor
keeps its measured lateral speed for ``hold`` seconds (``LATERAL_HOLD`` in
closed loop), then its d, and a lane change ends at the centre of the lane it
heads for; ``scenes.scene_at`` adds it to the predictor's output. A car
that has started a lane change into the ego's path is then in it within the
horizon, not only once its body overlaps the ego's, and one that changes
into the lane beside the ego is not predicted through it.

The parameterised predictors (``held_acceleration``, ``braking``) are frozen
dataclasses: equal when their parameters are, so a compiled scene builder is
shared by every instance with the same parameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

Predictor = Callable[[jax.Array, jax.Array, jax.Array, int, float], jax.Array]
# s, how long the closed loop holds an actor's measured lateral speed: about a
# lane change in SUMO (3.2 m lanes at 1 m/s); 2 s against 0 on seed 5's stress
# runs (README, "Stress")
LATERAL_HOLD = 2.0
# s, how long the closed loop holds an actor's measured acceleration (``held_acceleration``)
ACCEL_HOLD = 2.0


def _times(horizon: int, dt: float) -> jax.Array:
    return jnp.arange(horizon + 1, dtype=jnp.float32)[:, None] * dt  # (N+1, 1) [s]


def _along(sd: jax.Array, s: jax.Array) -> jax.Array:
    sd = jnp.asarray(sd, jnp.float32)
    return jnp.stack([s, jnp.broadcast_to(sd[None, :, 1], s.shape)], -1)


def _stop_at_zero(sd: jax.Array, speed: jax.Array, accel: jax.Array, t: jax.Array) -> jax.Array:
    """s(t) = s0 + v t + a t^2 / 2 until the speed reaches 0, then held."""
    speed = jnp.maximum(jnp.asarray(speed, jnp.float32), 0.0)
    accel = jnp.asarray(accel, jnp.float32)
    braking = accel < 0
    t_stop = jnp.where(braking, speed / jnp.where(braking, -accel, 1.0), jnp.inf)
    tc = jnp.minimum(t, t_stop[None])
    return jnp.asarray(sd, jnp.float32)[None, :, 0] + speed[None] * tc + 0.5 * accel[None] * tc**2


def constant_velocity(
    sd: jax.Array, speed: jax.Array, accel: jax.Array, horizon: int, dt: float
) -> jax.Array:
    """Every actor keeps its speed along the path and its lateral offset."""
    del accel
    s = jnp.asarray(sd, jnp.float32)[None, :, 0] + jnp.asarray(speed, jnp.float32)[None] * _times(
        horizon, dt
    )
    return _along(sd, s)


def constant_acceleration(
    sd: jax.Array, speed: jax.Array, accel: jax.Array, horizon: int, dt: float
) -> jax.Array:
    """Every actor holds its measured acceleration; a braking actor stops and stays."""
    return _along(sd, _stop_at_zero(sd, speed, accel, _times(horizon, dt)))


@dataclasses.dataclass(frozen=True)
class held_acceleration:  # noqa: N801 - a predictor, called like the functions above
    """Every actor holds its measured acceleration for ``hold`` seconds, then its
    speed (a braking actor that stops before stays stopped): a measured
    acceleration says little about the far end of a 5 s horizon.

    A value: two with the same ``hold`` are equal and hash alike, so
    ``scene_at(..., predictor=held_acceleration(2.0))`` written inline
    compiles once.
    """

    hold: float = 2.0

    @property
    def __name__(self) -> str:
        return f"held_acceleration_{self.hold:g}"

    def __call__(self, sd, speed, accel, horizon, dt):
        hold = self.hold
        t = _times(horizon, dt)
        speed = jnp.maximum(jnp.asarray(speed, jnp.float32), 0.0)
        accel = jnp.asarray(accel, jnp.float32)
        s_held = _stop_at_zero(sd, speed, accel, jnp.minimum(t, hold))  # (N+1, n)
        braking = accel < 0
        t_stop = jnp.where(braking, speed / jnp.where(braking, -accel, 1.0), jnp.inf)
        v_held = jnp.maximum(speed + accel * jnp.minimum(hold, t_stop), 0.0)
        return _along(sd, s_held + v_held[None] * jnp.maximum(t - hold, 0.0))


@dataclasses.dataclass(frozen=True)
class braking:  # noqa: N801 - a predictor, called like the functions above
    """The worst case: every actor brakes at ``a_brake`` [m/s^2] from now to a
    stop. A value, equal by ``a_brake`` (as ``held_acceleration``)."""

    a_brake: float = 8.0

    @property
    def __name__(self) -> str:
        return f"braking_{self.a_brake:g}"

    def __call__(self, sd, speed, accel, horizon, dt):
        del accel
        decel = jnp.full(jnp.shape(speed), -self.a_brake, jnp.float32)
        return _along(sd, _stop_at_zero(sd, speed, decel, _times(horizon, dt)))


def check_lateral_hold(hold: float) -> float:
    """``hold`` as a float; a ValueError naming it unless it is finite and >= 0."""
    if not (np.isfinite(hold) and hold >= 0):
        raise ValueError(f"lateral_hold={hold} must be >= 0 s (0: actors keep their d)")
    return float(hold)


# m: an actor this close to a lane centre is in that lane; moving, it heads for the next
IN_LANE = 0.05


def lateral_shift(
    lateral_speed: jax.Array,
    horizon: int,
    dt: float,
    hold: float,
    d: jax.Array | None = None,
    lane_centers: jax.Array | None = None,
    lane_valid: jax.Array | None = None,
) -> jax.Array:
    """(horizon + 1, n) each actor's predicted change of d [m]: its lateral
    speed ``lateral_speed`` (n,) [m/s] held for ``hold`` [s] (0: none), then
    its d kept; row 0 = 0.

    With the road's lanes (``d`` (n,) the actors' offsets now, ``lane_centers``
    (L,) and ``lane_valid`` (L,)), a lane change ends at the centre of the
    lane it heads for: the nearest centre more than ``IN_LANE`` beyond its d
    in the direction it moves (its d where there is none). A car two lanes
    away that starts a fast lane change (highway-env's 3-5 m/s) is then
    predicted into the lane between, not through the ego's; SUMO's slow ones
    (about 1 m/s) reach it within the hold anyway.
    """
    t = jnp.minimum(_times(horizon, dt), jnp.maximum(hold, 0.0))
    v = jnp.asarray(lateral_speed, jnp.float32)
    shift = t * v[None]
    if lane_centers is None:
        return shift
    d = jnp.asarray(d, jnp.float32)[:, None]  # (n, 1)
    up = lane_valid & (lane_centers > d + IN_LANE)
    down = lane_valid & (lane_centers < d - IN_LANE)
    reach_up = jnp.min(jnp.where(up, lane_centers, jnp.inf), axis=1) - d[:, 0]
    reach_down = jnp.max(jnp.where(down, lane_centers, -jnp.inf), axis=1) - d[:, 0]
    reach_up = jnp.where(jnp.isfinite(reach_up), reach_up, 0.0)
    reach_down = jnp.where(jnp.isfinite(reach_down), reach_down, 0.0)
    return jnp.where(
        v[None] > 0, jnp.minimum(shift, reach_up[None]), jnp.maximum(shift, reach_down[None])
    )


def futures(
    predictors: Sequence[Predictor],
    sd: jax.Array,
    speed: jax.Array,
    accel: jax.Array,
    horizon: int,
    dt: float,
) -> jax.Array:
    """(F, horizon + 1, n, 2): each predictor's future, stacked."""
    return jnp.stack([p(sd, speed, accel, horizon, dt) for p in predictors])


def speeds(predicted: jax.Array, dt: float) -> jax.Array:
    """(N+1, n) speeds along s [m/s] of predicted centres (N+1, n, 2), by
    central differences (one-sided at the ends)."""
    return jnp.gradient(predicted[..., 0], dt, axis=0)
