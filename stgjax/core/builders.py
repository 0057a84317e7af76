"""Host-side builders of scenarios: ``make_scenario`` from plain arrays,
``stack`` into a batch and ``index`` back out of one (a live world's scene
each step: ``scenes``).

They run on the host with numpy, pad to the fixed budgets (actors, lanes,
reference-path vertices) and end with ``Scenario.validate()``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import frenet
from stgjax.core.types import (
    DEFAULT_CAR_SIZE,
    DEFAULT_MAX_ACTORS,
    DEFAULT_MAX_LANES,
    MIN_MAX_ACTORS,
    TASKS,
    Limits,
    Scenario,
)


def as_array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (any shape when None); a
    ``ValueError`` naming ``name`` otherwise."""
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
    actors = as_array("actors", actors)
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
    actor_speed = as_array("actor_speed", actor_speed, (n1, n))
    if actor_size is None:
        actor_size = np.tile(DEFAULT_CAR_SIZE, (n, 1))
    actor_size = as_array("actor_size", actor_size, (n, 2))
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


def as_path(reference_path) -> frenet.ReferencePath:
    """A ``ReferencePath``: as given, from a (P, 2) polyline, or by default a
    straight line along x from -500 to 2000 m (SUMO's scenarios)."""
    if reference_path is None:
        reference_path = np.array([[-500.0, 0.0], [2000.0, 0.0]])
    if not isinstance(reference_path, frenet.ReferencePath):
        reference_path = frenet.ReferencePath.from_polyline(reference_path)
    return reference_path


def _road(lane_centers, lane_width, task, max_lanes: int) -> tuple[np.ndarray, float, int]:
    """``make_scenario``'s lanes and task, coerced and checked."""
    lane_centers = as_array("lane_centers", lane_centers)
    if lane_centers.ndim != 1 or not 1 <= lane_centers.size <= max_lanes:
        raise ValueError(f"lane_centers must hold 1..{max_lanes} lane centres [m]")
    if not np.all(np.isfinite(lane_centers)):
        raise ValueError("lane_centers contains NaN or inf")
    lane_width = float(as_array("lane_width", lane_width, ()))
    if isinstance(task, str):
        if task not in TASKS:
            raise ValueError(f"task={task!r}: use one of {sorted(TASKS)}")
        task = TASKS[task]
    if task not in TASKS.values():
        raise ValueError(f"task={task}: use 0 (DTT) or 1 (FSPS)")
    return lane_centers, lane_width, task


def _edges(road_edges, lane_centers: np.ndarray, lane_width: float) -> tuple[float, float]:
    """``make_scenario``'s (right, left) road edges [m], by default the outer
    lanes' edges."""
    if road_edges is None:
        return lane_centers.min() - lane_width / 2, lane_centers.max() + lane_width / 2
    right, left = as_array("road_edges", road_edges, (2,))
    if not right < left:
        raise ValueError(f"road_edges={tuple(road_edges)} must be (right, left), right < left [m]")
    return right, left


def _check_steps(horizon: Any, dt: Any, instantaneous: Any, max_actors: int) -> None:
    """``make_scenario``'s horizon, time step, speed meaning and padding."""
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
    road_edges: Sequence[float] | None = None,
    limits: Limits | None = None,
    task: str | int = "DTT",
    reference_path: frenet.ReferencePath | np.ndarray | None = None,
    recorded: np.ndarray | None = None,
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
        outer edges. lane_width: [m].
      road_edges: (2,) the road's (right, left) edges in d [m] where a map
        knows them; default the outer lanes' edges.
      limits: Routine 1 parameters; ``Limits.create()`` by default.
      task: "DTT" / "FSPS" or 0 / 1.
      reference_path: a ``frenet.ReferencePath`` or a (P, 2) Cartesian
        polyline; default a straight line along x through the origin.
      recorded: (N+1, 2) the ego's recorded trajectory (SUMO's SL2015 driver in
        the SUMO scenarios), if there is one.
      horizon: N; dt: the arrays' time step [s] (``PlannerConfig.dt``'s).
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
    _check_steps(horizon, dt, instantaneous, max_actors)
    n1 = horizon + 1
    ego = as_array("ego", ego, (4,))
    actors, actor_speed, actor_size, actor_valid = _actor_arrays(
        actors, actor_speed, actor_size, actor_valid, n1, dt, max_actors
    )
    ego_accel = as_array("ego_accel", ego_accel, (2,))
    ego_size = as_array("ego_size", ego_size, (2,))
    lane_centers, lane_width, task = _road(lane_centers, lane_width, task, max_lanes)
    limits = Limits.create() if limits is None else limits
    reference_path = as_path(reference_path)
    if recorded is None:
        rec, rec_valid = np.repeat(ego[None, :2], n1, axis=0), False
    else:
        rec, rec_valid = as_array("recorded", recorded, (n1, 2)), True

    right, left = _edges(road_edges, lane_centers, lane_width)
    d_lower, d_upper = right + ego_size[1] / 2, left - ego_size[1] / 2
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
        recorded=f32(rec),
        recorded_valid=jnp.asarray(rec_valid),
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
