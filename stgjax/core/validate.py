"""The checks of ``Scenario.validate``, one rule each, on the host: shapes
and dtypes (``shapes``), finite values and positive sizes (``values``), the
ego on the road and on its reference path (``on_road``), and Routine 1's
limits and the task (``limits``). Each raises naming the field at fault and
the fix.
"""

from __future__ import annotations

import jax
import numpy as np

from stgjax.core.types import LIMIT_FIELDS, MIN_MAX_ACTORS, S_LIMIT, TASKS, UNBOUNDED, Scenario


def scenario(sc: Scenario) -> None:
    """Every check, in the order of the fields (one scenario or a batch)."""
    shapes(sc)
    values(sc)
    on_road(sc)
    limits(sc)


def shapes(sc: Scenario) -> None:
    """Every field's shape against the actors' (N+1, A) and the leading axes."""
    lead = sc.ego.shape[:-1]
    n1 = sc.actors.shape[-3] if sc.actors.ndim >= 3 else None
    if n1 is None or n1 < 2:
        raise ValueError(f"Scenario.actors must be (N+1, A, 2), got {sc.actors.shape}")
    a = sc.actors.shape[-2]
    path_p = sc.reference_path.xy.shape[-2]
    lanes = sc.lane_centers.shape[-1]
    expected = {
        "ego": lead + (4,),
        "ego_accel": lead + (2,),
        "ego_size": lead + (2,),
        "actors": lead + (n1, a, 2),
        "actor_speed": lead + (n1, a),
        "actor_valid": lead + (n1, a),
        "actor_size": lead + (a, 2),
        "d_lower": lead,
        "d_upper": lead,
        "lane_width": lead,
        "lane_centers": lead + (lanes,),
        "lane_valid": lead + (lanes,),
        "task": lead,
        "recorded": lead + (n1, 2),
        "recorded_valid": lead,
        "dt": lead,
        "instantaneous": lead,
    }
    for name, shape in expected.items():
        got = np.shape(getattr(sc, name))
        if got != shape:
            raise ValueError(f"Scenario.{name} has shape {got}, expected {shape}")
    for name in LIMIT_FIELDS:
        got = np.shape(getattr(sc.limits, name))
        if got != lead:
            raise ValueError(f"Scenario.limits.{name} has shape {got}, expected {lead}")
    if np.shape(sc.reference_path.xy) != lead + (path_p, 2):
        raise ValueError(
            f"Scenario.reference_path.xy has shape {np.shape(sc.reference_path.xy)}, "
            f"expected {lead + (path_p, 2)}"
        )
    if a < MIN_MAX_ACTORS:
        raise ValueError(
            f"Scenario.actors has {a} slots; the padding budget must be >= {MIN_MAX_ACTORS}"
        )
    if np.asarray(sc.actor_valid).dtype != np.bool_:
        raise TypeError(
            f"Scenario.actor_valid has dtype {np.asarray(sc.actor_valid).dtype}; it is a "
            "mask and must be bool (e.g. np.isfinite(x) or an explicit .astype(bool))"
        )
    if np.asarray(sc.instantaneous).dtype != np.bool_:
        raise TypeError(
            f"Scenario.instantaneous has dtype {np.asarray(sc.instantaneous).dtype}; it "
            "must be bool: True for a speed at k = 0, False for the last step's mean"
        )


def values(sc: Scenario) -> None:
    """Finite values where valid, positive sizes, time step and lane width."""
    valid = np.asarray(sc.actor_valid, bool)
    finite = ("ego", "ego_accel", "ego_size", "actor_speed", "actor_size", "d_lower",
              "d_upper", "lane_width", "recorded")  # fmt: skip
    for name in finite:
        value = np.asarray(getattr(sc, name))
        if name == "actor_speed":
            value = np.where(valid, value, 0.0)
        if not np.all(np.isfinite(value)):
            raise ValueError(f"Scenario.{name} contains NaN or inf")
    if not np.all(np.isfinite(np.where(valid[..., None], np.asarray(sc.actors), 0.0))):
        raise ValueError("Scenario.actors contains NaN or inf in a valid slot")
    if np.any(np.asarray(sc.ego_size) <= 0):
        raise ValueError("Scenario.ego_size must be positive (length, width) in m")
    used = valid.any(axis=-2)
    if np.any(np.where(used[..., None], np.asarray(sc.actor_size), 1.0) <= 0):
        raise ValueError("Scenario.actor_size must be positive for every used actor slot")
    dt = np.asarray(sc.dt)
    if not (np.all(np.isfinite(dt)) and np.all(dt > 0)):
        raise ValueError(f"Scenario.dt={dt} must be a positive time step in s")
    if np.any(np.asarray(sc.lane_width) <= 0):
        raise ValueError("Scenario.lane_width must be > 0 m")
    if np.any(np.asarray(sc.d_lower) > np.asarray(sc.d_upper)):
        raise ValueError("Scenario.d_lower exceeds d_upper: the road is narrower than the ego")


def on_road(sc: Scenario) -> None:
    """The ego drives forward, on the road, on a lane, on its reference path,
    within float32's millimetre range of s."""
    ego = np.asarray(sc.ego)
    if np.any(ego[..., 2] < 0):
        raise ValueError(
            f"Scenario.ego speed s_dot={ego[..., 2].min():.3g} m/s is negative: the planner "
            "drives forwards along the reference path; reverse the path or give speed >= 0"
        )
    half_width = np.asarray(sc.ego_size)[..., 1] / 2
    off = (ego[..., 1] < np.asarray(sc.d_lower) - half_width) | (
        ego[..., 1] > np.asarray(sc.d_upper) + half_width
    )
    if np.any(off):
        raise ValueError(
            f"Scenario.ego d={ego[..., 1][off].ravel()[0]:.3g} m puts the ego's centre off "
            "the road (outside its lanes); start it on a lane or widen lane_centers"
        )
    centres = np.asarray(sc.lane_centers)
    lane_valid = np.asarray(sc.lane_valid, bool)
    off_lane = np.abs(ego[..., 1:2] - centres) > (
        np.asarray(sc.lane_width)[..., None] / 2 + half_width[..., None]
    )
    if np.any(np.all(off_lane | ~lane_valid, axis=-1)):
        raise ValueError(
            "Scenario.ego d is on no lane (its body touches none of lane_centers at "
            "lane_width): start it on a lane, or give lane_centers that cover it"
        )
    path_s = np.where(np.asarray(sc.reference_path.valid), np.asarray(sc.reference_path.s), np.nan)
    s_lo, s_hi = np.nanmin(path_s, axis=-1), np.nanmax(path_s, axis=-1)
    outside = (ego[..., 0] < s_lo) | (ego[..., 0] > s_hi)
    if np.any(outside):
        raise ValueError(
            f"Scenario.ego s={ego[..., 0][outside].ravel()[0]:.6g} m lies outside the "
            f"reference path's arc lengths [{np.min(s_lo):.6g}, {np.max(s_hi):.6g}] m: "
            "extend the path (reference_path) or start the ego on it"
        )
    far = np.abs(ego[..., 0]) >= S_LIMIT
    if np.any(far):
        raise ValueError(
            f"Scenario.ego s={ego[..., 0][far].ravel()[0]:.6g} m: float32 positions are "
            f"coarser than 1 mm beyond |s| = {S_LIMIT:g} m; measure s from a nearer "
            "origin (a path that starts closer to the ego)"
        )


def limits(sc: Scenario) -> None:
    """Routine 1's limits finite and >= 0 with v_min <= v_max; a known task."""
    lim = jax.tree.map(np.asarray, sc.limits)
    if np.any(lim.v_min > lim.v_max):
        raise ValueError("Scenario.limits.v_min exceeds limits.v_max: swap them")
    for name in LIMIT_FIELDS:
        value = getattr(lim, name)
        if name in UNBOUNDED:
            if np.any(np.isnan(value)) or np.any(value <= 0):
                raise ValueError(f"Scenario.limits.{name} must be > 0 (inf: no bound)")
        elif not np.all(np.isfinite(value)) or np.any(value < 0):
            raise ValueError(f"Scenario.limits.{name} must be finite and >= 0")
    if not np.all(np.isin(np.asarray(sc.task), list(TASKS.values()))):
        raise ValueError("Scenario.task must be 0 (DTT) or 1 (FSPS)")
