"""SUMO recordings (Cartesian, per ego) -> Frenet arrays -> a batched ``Scenario``.

``to_frenet_arrays`` turns the raw recordings of one SUMO run into stacked,
padded numpy arrays in the Frenet frame of each ego's lane sequence (what the
cache stores); ``assemble`` turns such arrays into a validated ``Scenario``.
"""

from __future__ import annotations

import functools

import numpy as np

from stgjax.core import types
from stgjax.scenarios import simulate


@functools.lru_cache(maxsize=8)
def _net(path: str):
    import sumolib

    return sumolib.net.readNet(path)


FIELDS = (
    "ego", "ego_accel", "ego_size", "actors", "actor_speed", "actor_valid", "actor_size",
    "lane_centers", "lane_width", "sl2015", "path_xy", "v_max",
)  # fmt: skip


def to_frenet_arrays(raw: list[dict], net_file: str, max_actors: int) -> dict[str, np.ndarray]:
    """Raw Cartesian recordings -> stacked Frenet arrays (host numpy)."""
    import jax
    import jax.numpy as jnp

    from stgjax.core import frenet

    net = _net(net_file)
    out: dict[str, list] = {k: [] for k in FIELDS}
    to_frenet = jax.jit(frenet.to_frenet)
    max_points = 64
    for r in raw:
        lane = net.getLane(r["ego_lane"]) if not r["ego_lane"].startswith(":") else None
        route = list(r["ego_route"])
        if lane is None:  # on a junction: use the next edge of its route
            edge_id = route[0]
            idx = 0
        else:
            edge_id, idx = lane.getEdge().getID(), lane.getIndex()
        pos = route.index(edge_id) if edge_id in route else 0
        edges = [net.getEdge(e) for e in route[max(pos - 1, 0) :]]
        pts: list[tuple[float, float]] = []
        for e in edges:
            lanes = e.getLanes()
            pts += lanes[min(idx, len(lanes) - 1)].getShape()
        xy = _resample(np.asarray(pts), max_points)
        path = frenet.ReferencePath.from_polyline(xy, max_points)
        here = net.getEdge(edge_id).getLanes()
        width = here[min(idx, len(here) - 1)].getWidth()
        centres = np.array([(i - idx) * width for i in range(len(here))])
        n = r["actors_xy"].shape[1]
        valid = np.isfinite(r["actors_xy"][..., 0])
        actors_sd = np.asarray(to_frenet(jnp.asarray(np.nan_to_num(r["actors_xy"])), path))
        ego_sd = np.asarray(to_frenet(jnp.asarray(r["ego_xy"]), path))
        d_dot0 = (ego_sd[1, 1] - ego_sd[0, 1]) / simulate.STEP
        pad = max_actors - n
        out["ego"].append([ego_sd[0, 0], ego_sd[0, 1], r["ego_speed"][0], d_dot0])
        out["ego_accel"].append([r["ego_accel"], 0.0])
        out["ego_size"].append(r["ego_size"])
        out["actors"].append(
            np.pad(np.where(valid[..., None], actors_sd, 0.0), ((0, 0), (0, pad), (0, 0)))
        )
        out["actor_speed"].append(
            np.pad(np.where(valid, r["actor_speed"], 0.0), ((0, 0), (0, pad)))
        )
        out["actor_valid"].append(np.pad(valid, ((0, 0), (0, pad))))
        out["actor_size"].append(
            np.concatenate([r["actor_size"], np.tile(types.DEFAULT_CAR_SIZE, (pad, 1))])
        )
        out["lane_centers"].append(
            np.pad(centres, (0, types.DEFAULT_MAX_LANES - len(centres)), constant_values=np.nan)
        )
        out["lane_width"].append(width)
        out["sl2015"].append(ego_sd)
        # fixed shape for the npz: pad the vertices with NaN rows
        out["path_xy"].append(
            np.pad(xy, ((0, max_points - len(xy)), (0, 0)), constant_values=np.nan)
        )
        out["v_max"].append(net.getEdge(edge_id).getSpeed())
    return {k: np.asarray(v) for k, v in out.items()}


def _resample(xy: np.ndarray, max_points: int) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
    xy = xy[keep]
    if len(xy) <= max_points:
        return xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], max_points)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], 1)


def assemble(arrays: dict[str, np.ndarray], metas: list[dict], task: int = 0):
    """Stacked Frenet arrays -> a batched, validated ``Scenario`` (validated once)."""
    import jax
    import jax.numpy as jnp

    from stgjax.core import frenet, types

    n = arrays["ego"].shape[0]
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    centres = arrays["lane_centers"]
    lane_valid = np.isfinite(centres)
    half = arrays["lane_width"] / 2
    ego_half_width = arrays["ego_size"][:, 1] / 2
    paths = [
        frenet.ReferencePath.from_polyline(xy[np.isfinite(xy[:, 0])], xy.shape[0])
        for xy in arrays["path_xy"]
    ]
    base = types.Limits.create()
    limits = jax.tree.map(lambda x: jnp.full((n,), x, jnp.float32), base)
    limits = limits.replace(v_max=f32(arrays["v_max"]), v_rec=f32(arrays["v_max"]))
    batch = types.Scenario(
        ego=f32(arrays["ego"]),
        ego_accel=f32(arrays["ego_accel"]),
        ego_size=f32(arrays["ego_size"]),
        actors=f32(arrays["actors"]),
        actor_speed=f32(arrays["actor_speed"]),
        actor_valid=jnp.asarray(arrays["actor_valid"], bool),
        actor_size=f32(arrays["actor_size"]),
        d_lower=f32(np.nanmin(centres, axis=1) - half + ego_half_width),
        d_upper=f32(np.nanmax(centres, axis=1) + half - ego_half_width),
        lane_width=f32(arrays["lane_width"]),
        lane_centers=f32(np.where(lane_valid, centres, 0.0)),
        lane_valid=jnp.asarray(lane_valid),
        limits=limits,
        task=jnp.full((n,), task, jnp.int32),
        reference_path=jax.tree.map(lambda *x: jnp.stack(x), *paths),
        recorded=f32(arrays["sl2015"]),
        recorded_valid=jnp.ones((n,), bool),
        dt=jnp.full((n,), simulate.STEP, jnp.float32),
        # SUMO's Euler update: a reported speed is the mean over the last step
        instantaneous=jnp.zeros((n,), bool),
        meta=(("items", tuple(tuple(sorted(m.items())) for m in metas)),),
    )
    return batch.validate()
