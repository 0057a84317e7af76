"""Host-side builders of scenarios: ``make_scenario`` from plain arrays,
``stack`` into a batch, ``index`` back out of one, ``road`` (a live
world's template) and ``scene_at`` from a live world's state.

They run on the host with numpy, pad to the fixed budgets (actors, lanes,
reference-path vertices) and end with ``Scenario.validate()``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import frenet, predict
from stgjax.core.types import (
    DEFAULT_CAR_SIZE,
    DEFAULT_MAX_ACTORS,
    DEFAULT_MAX_LANES,
    MIN_MAX_ACTORS,
    TASKS,
    Limits,
    Scenario,
)


def _array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be numeric: {err}") from None
    if shape is not None and out.shape != shape:
        raise ValueError(f"{name} has shape {out.shape}, expected {shape}")
    return out


def _actor_arrays(actors, actor_speed, actor_size, actor_valid, n1: int, dt: float, max_actors):
    """``make_scenario``'s actor arguments, coerced and checked (unpadded)."""
    if actors is None:
        actors = np.zeros((n1, 0, 2))
    actors = _array("actors", actors)
    if actors.ndim != 3 or actors.shape[0] != n1 or actors.shape[2] != 2:
        raise ValueError(f"actors has shape {actors.shape}, expected ({n1}, n_actors, 2)")
    n = actors.shape[1]
    if n > max_actors:
        raise ValueError(
            f"actors holds {n} actors, more than the padding budget max_actors={max_actors}: "
            "raise max_actors or drop distant actors"
        )
    if actor_valid is None:
        actor_valid = np.ones((n1, n), bool)
    actor_valid = np.asarray(actor_valid)
    if actor_valid.dtype != np.bool_:
        raise TypeError(
            f"actor_valid has dtype {actor_valid.dtype}; it is a mask and must be bool "
            "(e.g. np.isfinite(x) or an explicit .astype(bool))"
        )
    if actor_valid.shape != (n1, n):
        raise ValueError(f"actor_valid has shape {actor_valid.shape}, expected {(n1, n)}")
    if actor_speed is None:
        actor_speed = np.gradient(actors[..., 0], axis=0) / dt
    actor_speed = _array("actor_speed", actor_speed, (n1, n))
    if actor_size is None:
        actor_size = np.tile(DEFAULT_CAR_SIZE, (n, 1))
    actor_size = _array("actor_size", actor_size, (n, 2))
    return actors, actor_speed, actor_size, actor_valid


def _padded(actors, actor_speed, actor_size, actor_valid, max_actors: int) -> dict:
    """The actor fields of a ``Scenario``, padded to ``max_actors`` slots (empty
    slots zero, default-sized, invalid)."""
    n1, n = actor_valid.shape
    pad = max_actors - n
    valid = np.pad(actor_valid, ((0, 0), (0, pad)))
    actors_p = np.where(valid[..., None], np.concatenate([actors, np.zeros((n1, pad, 2))], 1), 0.0)
    speed = np.pad(np.where(actor_valid, actor_speed, 0.0), ((0, 0), (0, pad)))
    size = np.concatenate([actor_size, np.tile(DEFAULT_CAR_SIZE, (pad, 1))])
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return dict(
        actors=f32(actors_p), actor_speed=f32(speed), actor_valid=jnp.asarray(valid),
        actor_size=f32(size),
    )  # fmt: skip


def _path(reference_path) -> frenet.ReferencePath:
    """A ``ReferencePath``: as given, from a (P, 2) polyline, or by default a
    straight line along x from -500 to 2000 m (SUMO's scenarios)."""
    if reference_path is None:
        reference_path = np.array([[-500.0, 0.0], [2000.0, 0.0]])
    if not isinstance(reference_path, frenet.ReferencePath):
        reference_path = frenet.ReferencePath.from_polyline(reference_path)
    return reference_path


def _road(lane_centers, lane_width, task, max_lanes: int) -> tuple[np.ndarray, float, int]:
    """``make_scenario``'s lanes and task, coerced and checked."""
    lane_centers = _array("lane_centers", lane_centers)
    if lane_centers.ndim != 1 or not 1 <= lane_centers.size <= max_lanes:
        raise ValueError(f"lane_centers must hold 1..{max_lanes} lane centres [m]")
    if not np.all(np.isfinite(lane_centers)):
        raise ValueError("lane_centers contains NaN or inf")
    lane_width = float(_array("lane_width", lane_width, ()))
    if isinstance(task, str):
        if task not in TASKS:
            raise ValueError(f"task={task!r}: use one of {sorted(TASKS)}")
        task = TASKS[task]
    if task not in TASKS.values():
        raise ValueError(f"task={task}: use 0 (DTT) or 1 (FSPS)")
    return lane_centers, lane_width, task


def make_scenario(
    ego: Sequence[float],
    actors: np.ndarray | None = None,
    actor_speed: np.ndarray | None = None,
    actor_size: np.ndarray | None = None,
    *,
    actor_valid: np.ndarray | None = None,
    ego_accel: Sequence[float] = (0.0, 0.0),
    ego_size: Sequence[float] = DEFAULT_CAR_SIZE,
    lane_centers: Sequence[float] = (-3.2, 0.0, 3.2),
    lane_width: float = 3.2,
    limits: Limits | None = None,
    task: str | int = "DTT",
    reference_path: frenet.ReferencePath | np.ndarray | None = None,
    sl2015: np.ndarray | None = None,
    horizon: int = 50,
    dt: float = 0.1,
    instantaneous: bool = True,
    max_actors: int = DEFAULT_MAX_ACTORS,
    max_lanes: int = DEFAULT_MAX_LANES,
    meta: Mapping[str, Any] | None = None,
) -> Scenario:
    """Builds a padded, validated ``Scenario`` from plain arrays, on the host.

    It coerces and pads; ``Scenario.validate()`` then checks values (finite,
    positive sizes, on the road, ...), so every rule is written once.

    Args:
      ego: (4,) (s, d, s_dot, d_dot) [m, m, m/s, m/s].
      actors: (N+1, n, 2) actor centres (s, d) over the horizon, or None.
      actor_speed: (N+1, n) longitudinal speeds [m/s]; by default the finite
        difference of ``actors[..., 0]``.
      actor_size: (n, 2) (length, width) [m]; default 4.5 x 1.8 m.
      actor_valid: (N+1, n) bool; default: all True.
      ego_accel: (2,) initial (s_ddot, d_ddot) [m/s^2]; ego_size: (2,) [m].
      lane_centers: d of every lane centre [m]; the road spans the lanes'
        outer edges.
      lane_width: [m].
      limits: Routine 1 parameters; ``Limits.create()`` by default.
      task: "DTT" / "FSPS" or 0 / 1.
      reference_path: a ``frenet.ReferencePath`` or a (P, 2) Cartesian
        polyline; default a straight line along x through the origin.
      sl2015: (N+1, 2) the ego's SUMO trajectory, if there is one.
      horizon: N.
      dt: the time step of the arrays [s] (``PlannerConfig.dt`` must match).
      instantaneous: True (default) when ``ego``'s speeds are the speeds at
        k = 0, as a vehicle, CommonRoad or highway-env reports them; False
        when they are the mean over the last step, as SUMO reports them
        (``Scenario.instantaneous``).
      max_actors: A, the padding budget (>= 20).
      max_lanes: L, the lane padding budget.
      meta: host-side description kept in ``Scenario.meta``.

    Returns:
      A ``Scenario`` with A actor slots, empty slots masked.

    Raises:
      ValueError: naming the field at fault.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon <= 0:
        raise ValueError(f"horizon={horizon!r} must be a positive int (steps)")
    if max_actors < MIN_MAX_ACTORS:
        raise ValueError(f"max_actors={max_actors} must be >= {MIN_MAX_ACTORS}")
    if not (isinstance(dt, int | float | np.floating) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt} must be a positive time step in s")
    if not isinstance(instantaneous, bool | np.bool_):
        raise ValueError(
            f"instantaneous={instantaneous!r} must be a bool: True for the ego's speed at "
            "k = 0, False for the mean over the last step (SUMO)"
        )
    n1 = horizon + 1
    ego = _array("ego", ego, (4,))
    actors, actor_speed, actor_size, actor_valid = _actor_arrays(
        actors, actor_speed, actor_size, actor_valid, n1, dt, max_actors
    )
    ego_accel = _array("ego_accel", ego_accel, (2,))
    ego_size = _array("ego_size", ego_size, (2,))
    lane_centers, lane_width, task = _road(lane_centers, lane_width, task, max_lanes)
    if limits is None:
        limits = Limits.create()
    reference_path = _path(reference_path)
    if sl2015 is None:
        sl2015_arr, sl2015_valid = np.repeat(ego[None, :2], n1, axis=0), False
    else:
        sl2015_arr, sl2015_valid = _array("sl2015", sl2015, (n1, 2)), True

    half = lane_width / 2
    d_lower = lane_centers.min() - half + ego_size[1] / 2
    d_upper = lane_centers.max() + half - ego_size[1] / 2

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    scenario = Scenario(
        ego=f32(ego),
        ego_accel=f32(ego_accel),
        ego_size=f32(ego_size),
        **_padded(actors, actor_speed, actor_size, actor_valid, max_actors),
        d_lower=f32(d_lower),
        d_upper=f32(d_upper),
        lane_width=f32(lane_width),
        lane_centers=f32(np.pad(lane_centers, (0, max_lanes - lane_centers.size))),
        lane_valid=jnp.asarray(np.arange(max_lanes) < lane_centers.size),
        limits=limits,
        task=jnp.int32(task),
        reference_path=reference_path,
        sl2015=f32(sl2015_arr),
        sl2015_valid=jnp.asarray(sl2015_valid),
        dt=f32(dt),
        instantaneous=jnp.asarray(bool(instantaneous)),
        meta=tuple(sorted((meta or {}).items())),
    )
    return scenario.validate()


def stack(scenarios: Sequence[Scenario], meta: Mapping[str, Any] | None = None) -> Scenario:
    """Stacks scenarios of one padding into a batch with a leading axis.

    Their ``meta`` are kept as ``("items", (meta_0, meta_1, ...))``, next to ``meta``.
    """
    if not scenarios:
        raise ValueError("stack needs at least one scenario")
    stripped = [s.replace(meta=()) for s in scenarios]
    first = jax.tree_util.tree_flatten_with_path(stripped[0])[0]
    for i, other in enumerate(stripped[1:], 1):
        for (path, a), b in zip(first, jax.tree.leaves(other), strict=True):
            if np.shape(a) != np.shape(b):
                raise ValueError(
                    f"stack: scenario {i} has Scenario{jax.tree_util.keystr(path)} of shape "
                    f"{np.shape(b)}, scenario 0 {np.shape(a)}; build them with the same "
                    "horizon, max_actors, max_lanes and reference-path max_points"
                )
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *stripped)
    items = tuple(s.meta for s in scenarios)
    return batch.replace(meta=tuple(sorted((meta or {}).items())) + (("items", items),))


def index(batch: Scenario, i: int) -> Scenario:
    """Scenario ``i`` of a batch (its own ``meta`` restored when the batch has them)."""
    one = jax.tree.map(lambda x: x[i], batch.replace(meta=()))
    items = dict(batch.meta).get("items")
    return one.replace(meta=items[i] if items is not None else ())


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
    path = _path(reference_path)
    s = np.asarray(path.s)[np.asarray(path.valid)]
    centres = _array("lane_centers", lane_centers)
    return make_scenario(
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
    ego = _array("ego", ego, (4,))
    ego_accel = _array("ego_accel", ego_accel, (2,))
    sd = _array("sd", sd)
    sd = sd.reshape(0, 2) if sd.size == 0 else sd
    if sd.ndim != 2 or sd.shape[1] != 2:
        raise ValueError(f"sd has shape {sd.shape}, expected (n, 2) actor centres (s, d)")
    n_all = sd.shape[0]
    accel = np.zeros(n_all) if accel is None else accel
    size = np.tile(np.float64(DEFAULT_CAR_SIZE), (n_all, 1)) if size is None else size
    size = _array("size", size)
    size = size.reshape(0, 2) if size.size == 0 else size
    speed, accel = _array("speed", speed, (n_all,)), _array("accel", accel, (n_all,))
    lateral = np.zeros(n_all) if lateral_speed is None else lateral_speed
    lateral = _array("lateral_speed", lateral, (n_all,))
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
        sl2015=f32(np.repeat(ego[None, :2], n + 1, 0)),
        sl2015_valid=jnp.asarray(False),
        meta=(),
    )
