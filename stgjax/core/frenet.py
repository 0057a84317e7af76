"""Frenet frame of a polyline reference path: Cartesian (x, y) <-> Frenet (s, d).

The frame is piecewise linear with *miter* normals at the vertices: the normal
at vertex i bisects the two segments meeting there and is scaled so that the
line d = const is exactly the polyline offset by d. Inside segment j a point is
``p = a_j + t e_j + d ((1 - t) m_j + t m_{j+1})`` with t in [0, 1], so the map
is continuous across vertices (no gaps on the convex side, unlike nearest-
segment projection) and ``to_cartesian(to_frenet(p)) == p`` to float precision
for points within the curvature radius. s is arc length along the polyline,
d the signed offset, positive to the left of the direction of travel.

Not for: curvature-aware dynamics (headings and curvature of the path are not
used by the planner, which plans in (s, d)).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@flax.struct.dataclass
class ReferencePath:
    """A padded Cartesian polyline with its arc lengths and miter normals.

    Attributes:
      xy: (P, 2) vertices [m]; padded vertices repeat the last valid one.
      s: (P,) arc length at each vertex [m], starting at 0.
      normals: (P, 2) miter normals (unit on straight parts, 1/cos(half the
        turn angle) long at a bend).
      valid: (P,) bool, vertex is part of the path.
    """

    xy: jax.Array
    s: jax.Array
    normals: jax.Array
    valid: jax.Array

    @classmethod
    def from_polyline(cls, xy: np.ndarray, max_points: int | None = None) -> ReferencePath:
        """Builds the path on the host from (P, 2) vertices, padded to ``max_points``.

        Consecutive duplicate vertices are dropped.

        Raises:
          ValueError: fewer than two distinct vertices, NaN/inf, or more
            vertices than ``max_points``.
        """
        xy = np.asarray(xy, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"reference_path must be (P, 2) vertices, got shape {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("reference_path contains NaN or inf")
        if xy.shape[0] < 2:
            raise ValueError(
                f"reference_path has {xy.shape[0]} vertices; it needs at least two distinct ones"
            )
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        xy = xy[keep]
        p = xy.shape[0]
        if p < 2:
            raise ValueError("reference_path needs at least two distinct vertices")
        max_points = p if max_points is None else max_points
        if p > max_points:
            raise ValueError(
                f"reference_path has {p} vertices, more than max_points={max_points}: "
                "resample it (frenet.resample) or raise max_points"
            )
        seg = np.diff(xy, axis=0)
        length = np.linalg.norm(seg, axis=1)
        s = np.concatenate([[0.0], np.cumsum(length)])
        u = seg / length[:, None]
        n_seg = np.stack([-u[:, 1], u[:, 0]], axis=1)  # left normal of each segment
        normals = np.empty_like(xy)
        normals[0], normals[-1] = n_seg[0], n_seg[-1]
        bis = n_seg[:-1] + n_seg[1:]
        cos_full = np.sum(n_seg[:-1] * n_seg[1:], axis=1)
        if np.any(cos_full < -0.5):
            raise ValueError("reference_path turns by more than 120 degrees at a vertex")
        normals[1:-1] = bis / (1.0 + cos_full)[:, None]  # miter: |m| = 1 / cos(theta / 2)
        pad = max_points - p
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(
            xy=f32(np.concatenate([xy, np.repeat(xy[-1:], pad, axis=0)])),
            s=f32(np.concatenate([s, np.repeat(s[-1:], pad)])),
            normals=f32(np.concatenate([normals, np.repeat(normals[-1:], pad, axis=0)])),
            valid=jnp.asarray(np.arange(max_points) < p),
        )

    @property
    def length(self) -> jax.Array:
        """Total arc length [m]."""
        return jnp.max(jnp.where(self.valid, self.s, 0.0), axis=-1)


def to_frenet(xy: jax.Array, path: ReferencePath) -> jax.Array:
    """Cartesian points to Frenet coordinates of ``path``.

    Args:
      xy: (..., 2) points [m].
      path: one (unbatched) ``ReferencePath``; vmap for batches of paths.

    Returns:
      (..., 2) (s, d) [m]. Points before the start or after the end are
      extrapolated along the first / last segment.
    """
    shape = xy.shape
    q_all = xy.reshape(-1, 1, 2)
    a, b = path.xy[:-1], path.xy[1:]
    m_a, m_b = path.normals[:-1], path.normals[1:]
    seg_valid = path.valid[:-1] & path.valid[1:]
    n_seg = jnp.sum(seg_valid)
    j = jnp.arange(a.shape[0])
    e = b - a
    dm = m_b - m_a
    q = q_all - a  # (M, S, 2)
    # (q - t e) x (m_a + t dm) = 0 is quadratic in t; take the root near -C/B
    # in the cancellation-free form (exact when the path is straight, A = 0).
    qa = _cross(q, m_a)
    cb = _cross(q, dm) - _cross(e, m_a)
    ca = -_cross(e, dm)
    disc = jnp.sqrt(jnp.maximum(cb**2 - 4.0 * ca * qa, 0.0))
    denom = cb + jnp.where(cb >= 0, disc, -disc)
    denom = jnp.where(jnp.abs(denom) > 1e-12, denom, 1e-12)
    t = -2.0 * qa / denom
    normal = m_a + t[..., None] * dm
    d = jnp.sum((q - t[..., None] * e) * normal, -1) / jnp.maximum(jnp.sum(normal**2, -1), 1e-12)
    lo = jnp.where(j == 0, -jnp.inf, 0.0)
    hi = jnp.where(j == n_seg - 1, jnp.inf, 1.0)
    outside = jnp.maximum(lo - t, 0.0) + jnp.maximum(t - hi, 0.0)
    score = jnp.where(seg_valid, jnp.abs(d) + 1e3 * outside, jnp.inf)
    best = jnp.argmin(score, axis=-1)
    pick = lambda x: jnp.take_along_axis(x, best[:, None], axis=-1)[:, 0]  # noqa: E731
    seg_len = jnp.linalg.norm(e, axis=-1)
    s = path.s[best] + pick(t) * seg_len[best]
    return jnp.stack([s, pick(d)], axis=-1).reshape(shape)


def to_cartesian(sd: jax.Array, path: ReferencePath) -> jax.Array:
    """Frenet coordinates of ``path`` to Cartesian points.

    Args:
      sd: (..., 2) (s, d) [m].
      path: one (unbatched) ``ReferencePath``.

    Returns:
      (..., 2) (x, y) [m]; s outside [0, length] extrapolates linearly.
    """
    s, d = sd[..., 0], sd[..., 1]
    n_valid = jnp.sum(path.valid)
    count = jnp.sum((path.s <= s[..., None]) & path.valid, axis=-1)
    j = jnp.clip(count - 1, 0, n_valid - 2)
    a, b = path.xy[j], path.xy[j + 1]
    seg_len = jnp.maximum(path.s[j + 1] - path.s[j], 1e-9)
    t = (s - path.s[j]) / seg_len
    normal = path.normals[j] + t[..., None] * (path.normals[j + 1] - path.normals[j])
    return a + t[..., None] * (b - a) + d[..., None] * normal


def heading(s: jax.Array, path: ReferencePath) -> jax.Array:
    """Heading of the path at arc length ``s`` [rad], for drawing vehicles."""
    n_valid = jnp.sum(path.valid)
    count = jnp.sum((path.s <= s[..., None]) & path.valid, axis=-1)
    j = jnp.clip(count - 1, 0, n_valid - 2)
    e = path.xy[j + 1] - path.xy[j]
    return jnp.arctan2(e[..., 1], e[..., 0])


def resample(xy: np.ndarray, spacing: float = 2.0) -> np.ndarray:
    """(P, 2) polyline -> vertices every ``spacing`` metres along it [m], the
    last vertex kept (host numpy).

    A map draws its lines as densely as it likes; resampled, a path of length
    L has ceil(L / spacing) + 1 vertices, so ``ReferencePath.from_polyline``'s
    ``max_points`` = L_max / spacing + 1 fits every path up to L_max and all
    of them share one compiled program (2 m: 512 points for about 1 km)."""
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"resample needs a (P >= 2, 2) polyline, got shape {xy.shape}")
    if not spacing > 0:
        raise ValueError(f"spacing={spacing} must be > 0 m")
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    xy, s = xy[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    at = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])], -1)


def track(xy: np.ndarray, path: ReferencePath) -> tuple[np.ndarray, np.ndarray]:
    """Cartesian tracks -> Frenet tracks with their gaps as invalid steps.

    Args:
      xy: (..., 2) recorded centres [m], NaN where a track has no sample
        (before it starts, after it ends, a gap).
      path: the Frenet frame.

    Returns:
      (sd (..., 2) [m], 0 where invalid; valid (...) bool: recorded, and
      within the path's length, 0 < s < length).
    """
    xy = np.asarray(xy, np.float64)
    seen = np.all(np.isfinite(xy), axis=-1)
    sd = np.asarray(to_frenet(jnp.asarray(np.where(seen[..., None], xy, 0.0), jnp.float32), path))
    valid = seen & (sd[..., 0] > 0.0) & (sd[..., 0] < float(path.length))
    return np.where(valid[..., None], sd, 0.0).astype(np.float64), valid
