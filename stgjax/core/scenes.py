"""A live world's scenes: ``road``, the template of its road (lanes,
reference path, limits), and ``scene_at``, the scene of one moment from the
world's state (the ego, and the actors it sees, predicted over the horizon).

A closed loop calls ``scene_at`` every step and gives its scene to
``control.Controller.step``. Not for: a scenario from recorded arrays
(``builders.make_scenario``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import builders, frenet, predict
from stgjax.core.types import (
    DEFAULT_CAR_SIZE,
    DEFAULT_MAX_ACTORS,
    DEFAULT_MAX_LANES,
    Limits,
    Scenario,
)


@functools.lru_cache(maxsize=8)
def _predict_jit(predictor, horizon: int, dt: float):
    """A predictor, the lateral shift and ``predict.speeds``, jitted for fixed shapes."""

    def go(sd, speed, accel, lateral_speed, lateral_hold, lane_centers, lane_valid):
        pred = predictor(sd, speed, accel, horizon, dt)
        a = sd.shape[0]
        if pred.shape != (horizon + 1, a, 2):  # shapes are static: raised while tracing
            name = getattr(predictor, "__name__", "predictor")
            raise ValueError(
                f"predictor {name} returned shape {pred.shape} for {a} actors; it must "
                f"return ({horizon + 1}, {a}, 2) = (horizon + 1, actors, (s, d))"
            )
        shift = predict.lateral_shift(
            lateral_speed, horizon, dt, lateral_hold, sd[:, 1], lane_centers, lane_valid
        )
        pred = pred.at[..., 1].add(shift)
        return pred, predict.speeds(pred, dt)

    return jax.jit(go)


def road(
    lane_centers: Sequence[float] = (-3.2, 0.0, 3.2),
    lane_width: float = 3.2,
    *,
    reference_path: frenet.ReferencePath | np.ndarray | None = None,
    limits: Limits | None = None,
    ego_size: Sequence[float] = DEFAULT_CAR_SIZE,
    task: str | int = "DTT",
    horizon: int = 50,
    dt: float = 0.1,
    instantaneous: bool = True,
    max_actors: int = DEFAULT_MAX_ACTORS,
    max_lanes: int = DEFAULT_MAX_LANES,
    meta: Mapping[str, Any] | None = None,
) -> Scenario:
    """The template of a live world's scenes (``scene_at``): its road, limits,
    padding, horizon and what its speeds mean, with no actors and the ego at
    rest at the path's start on the first lane (``scene_at`` replaces both).

    Args: as ``make_scenario``'s.
    """
    path = builders.as_path(reference_path)
    s = np.asarray(path.s)[np.asarray(path.valid)]
    centres = builders.as_array("lane_centers", lane_centers)
    return builders.make_scenario(
        [float(s.min()), float(centres.ravel()[0]) if centres.size else 0.0, 0.0, 0.0],
        ego_size=ego_size,
        lane_centers=lane_centers,
        lane_width=lane_width,
        limits=limits,
        task=task,
        reference_path=path,
        horizon=horizon,
        dt=dt,
        instantaneous=instantaneous,
        max_actors=max_actors,
        max_lanes=max_lanes,
        meta=meta,
    )


def _on_path(template: Scenario, s: float) -> None:
    """A ValueError unless the ego's ``s`` [m] lies on the template's path."""
    path = template.reference_path
    arc = np.asarray(path.s)[np.asarray(path.valid)]
    if not arc.min() <= s <= arc.max():
        raise ValueError(
            f"ego s={s:.6g} m lies outside the template's reference path [{arc.min():.6g}, "
            f"{arc.max():.6g}] m: extend the path (road(reference_path=...)) or keep the ego on it"
        )


def scene_at(
    template: Scenario,
    ego: Sequence[float],
    ego_accel: Sequence[float],
    sd: Any,
    speed: Any,
    accel: Any = None,
    size: Any = None,
    predictor: predict.Predictor = predict.held_acceleration(predict.ACCEL_HOLD),
    lateral_speed: Any = None,
    lateral_hold: float = predict.LATERAL_HOLD,
) -> Scenario:
    """The planner's scene from a world's state now (for a live simulator).

    Keeps the ``template``'s road, limits, padding and horizon (its
    ``actors``' N); puts the ego at ``ego`` (4,) (s, d, v_s, v_d) [m, m/s]
    with ``ego_accel`` (2,) [m/s^2], and the ``template.max_actors`` actors
    nearest the ego along s (the others are dropped), predicted over the
    horizon by ``predictor`` (``predict``), their lateral speeds held for
    ``lateral_hold`` seconds into the lane they head for
    (``predict.lateral_shift``). The defaults are the closed loop's: the
    measured acceleration held for ``predict.ACCEL_HOLD`` s and the lateral
    speed for ``predict.LATERAL_HOLD`` s. A slightly negative ego speed (a
    stopped plan's float round-off) is clamped to 0. The ego's speed means
    what the template's does (``Scenario.instantaneous``; ``road``).

    Args:
      template: the road (``road``, or any scenario of it).
      sd: (n, 2) actors' centres (s, d) [m]; speed: (n,) and accel: (n,)
        along the path [m/s, m/s^2] (None: 0, as for constant velocity);
        size: (n, 2) (length, width) [m] (None: 4.5 x 1.8 m each);
      lateral_speed: (n,) d_dot [m/s] (None: 0); lateral_hold: [s] >= 0.

    Raises:
      ValueError: an input of the wrong shape or not finite (named), an ego
        off the template's reference path, or a predictor that returns
        another shape than (N+1, n, 2).
    """
    ego = builders.as_array("ego", ego, (4,))
    ego_accel = builders.as_array("ego_accel", ego_accel, (2,))
    sd = builders.as_array("sd", sd)
    sd = sd.reshape(0, 2) if sd.size == 0 else sd
    if sd.ndim != 2 or sd.shape[1] != 2:
        raise ValueError(f"sd has shape {sd.shape}, expected (n, 2) actor centres (s, d)")
    n_all = sd.shape[0]
    accel = np.zeros(n_all) if accel is None else accel
    size = np.tile(np.float64(DEFAULT_CAR_SIZE), (n_all, 1)) if size is None else size
    size = builders.as_array("size", size)
    size = size.reshape(0, 2) if size.size == 0 else size
    speed, accel = (
        builders.as_array("speed", speed, (n_all,)),
        builders.as_array("accel", accel, (n_all,)),
    )
    lateral = np.zeros(n_all) if lateral_speed is None else lateral_speed
    lateral = builders.as_array("lateral_speed", lateral, (n_all,))
    lateral_hold = predict.check_lateral_hold(lateral_hold)
    if size.shape != (n_all, 2):
        raise ValueError(f"size has shape {size.shape}, expected ({n_all}, 2) (length, width)")
    named = (("ego", ego), ("ego_accel", ego_accel), ("sd", sd), ("speed", speed))
    for name, x in (*named, ("lateral_speed", lateral)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} is not finite: {x}")
    _on_path(template, float(ego[0]))
    a, n = template.max_actors, template.horizon
    dt = float(template.dt)
    keep = np.argsort(np.abs(sd[:, 0] - ego[0]), kind="stable")[:a]
    m = len(keep)
    pad = lambda x: np.concatenate([x[keep], np.zeros((a - m,) + x.shape[1:])])  # noqa: E731
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    pred, pred_speed = _predict_jit(predictor, n, dt)(
        f32(pad(sd)),
        f32(pad(speed)),
        f32(np.nan_to_num(pad(accel))),
        f32(pad(lateral)),
        f32(lateral_hold),
        template.lane_centers,
        template.lane_valid,
    )
    valid = np.zeros((n + 1, a), bool)
    valid[:, :m] = True
    sizes = np.tile(np.float32(DEFAULT_CAR_SIZE), (a, 1))
    sizes[:m] = size[keep]
    return template.replace(
        ego=f32([ego[0], ego[1], max(ego[2], 0.0), ego[3]]),
        ego_accel=f32(ego_accel),
        actors=pred,
        actor_speed=pred_speed,
        actor_valid=jnp.asarray(valid),
        actor_size=f32(sizes),
        recorded=f32(np.repeat(ego[None, :2], n + 1, 0)),
        recorded_valid=jnp.asarray(False),
        meta=(),
    )
