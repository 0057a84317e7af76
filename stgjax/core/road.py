"""The road's edges and the ego's body turned to its heading: how far the
body reaches sideways (``body_extent``) and beyond an edge (``beyond_road``).

``graph.lateral_window`` keeps the planner's plans inside the edges by
construction and ``metrics.off_road`` tests any trajectory against them;
both allow a start over an edge its depth (``start_beyond_road``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stgjax.core.types import Scenario


def body_extent(velocity: jax.Array, size: jax.Array) -> jax.Array:
    """(...) how much farther a body heading along ``velocity`` reaches
    sideways than one parallel to the path [m].

    A (length L, width W) rectangle centred on its position and turned by the
    heading theta = atan2(d_dot, s_dot) reaches (L/2)|sin theta| + (W/2)
    cos theta either side of its centre, against W/2 unturned (the road's
    tangent for the Frenet frame's edges; the path's curvature is neglected).

    Args:
      velocity: (..., 2) (s_dot, d_dot) [m/s]; size: (2,) (L, W) [m].
    """
    speed = jnp.linalg.norm(velocity, axis=-1)
    moving = speed > 1e-6
    safe = jnp.where(moving, speed, 1.0)
    sin = jnp.where(moving, jnp.abs(velocity[..., 1]) / safe, 0.0)
    cos = jnp.where(moving, velocity[..., 0] / safe, 1.0)
    extent = 0.5 * size[0] * sin + 0.5 * size[1] * (jnp.abs(cos) - 1.0)
    return jnp.maximum(extent, 0.0)


def beyond_road(position: jax.Array, velocity: jax.Array | None, scenario: Scenario) -> jax.Array:
    """(..., 2) how far [m] the ego's body, turned to the heading of
    ``velocity`` (None: unturned), reaches beyond the lower and the upper road
    edge (0 on the road).

    The edges are d_lower - W/2 and d_upper + W/2 (``Scenario.d_lower`` and
    ``d_upper`` bound the centre of an unturned body); the turned body reaches
    ``body_extent`` farther.

    Args:
      position: (..., 2) (s, d) [m]; velocity: (..., 2) (s_dot, d_dot), the
        step's mean [m/s].
    """
    extent = 0.0 if velocity is None else body_extent(velocity, scenario.ego_size)
    d = position[..., 1]
    over = jnp.stack([scenario.d_lower - (d - extent), (d + extent) - scenario.d_upper], -1)
    return jnp.maximum(over, 0.0)


def start_beyond_road(scenario: Scenario) -> jax.Array:
    """(2,) how far [m] the ego's body at k = 0, turned to its velocity,
    reaches beyond the lower and the upper road edge (``beyond_road``; 0 on
    the road): a plan may keep that depth, not go deeper (``metrics.off_road``)."""
    return beyond_road(scenario.ego[:2], scenario.ego[2:4], scenario)
