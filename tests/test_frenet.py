"""Cartesian <-> Frenet on straight and curved polylines."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stgjax.core import frenet

to_frenet = jax.jit(frenet.to_frenet)
to_cartesian = jax.jit(frenet.to_cartesian)


def curved_polyline(seed, n=60):
    """A random smooth curve: heading a random walk, 2-8 m segments."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.04, n)) + rng.uniform(-np.pi, np.pi)
    step = rng.uniform(2.0, 8.0, n)
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * step[:, None], 0)
    return xy + rng.uniform(-500, 500, 2)


def test_straight_path_is_exact():
    path = frenet.ReferencePath.from_polyline(np.array([[0.0, 0.0], [100.0, 0.0]]), 8)
    sd = to_frenet(jnp.array([[10.0, 2.0], [50.0, -3.0], [120.0, 1.0]]), path)
    np.testing.assert_allclose(sd, [[10, 2], [50, -3], [120, 1]], atol=1e-5)  # left is +d


def test_arc_by_hand():
    # a circle of radius 50 about the origin, counter-clockwise: left is the inside
    theta = np.linspace(0, np.pi / 2, 200)
    path = frenet.ReferencePath.from_polyline(50 * np.stack([np.cos(theta), np.sin(theta)], 1))
    sd = to_frenet(jnp.array([[0.0, 47.0]]), path)[0]  # end of the arc, 3 m inside
    # the end normal is the last chord's, tilted by half a segment angle (pi/398 rad)
    # from the radius: 3 m off the path that moves s by about 3 * pi / 398 = 0.024 m
    np.testing.assert_allclose(sd[0], float(path.length), atol=0.025)
    np.testing.assert_allclose(sd[1], 3.0, atol=2e-3)  # chord sagitta at 200 vertices ~ 1e-3 m


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_round_trip_on_curved_paths(seed):
    xy_path = curved_polyline(seed)
    path = frenet.ReferencePath.from_polyline(xy_path, max_points=80)  # 20 padded vertices
    rng = np.random.default_rng(seed + 1)
    length = float(path.length)
    sd = np.stack([rng.uniform(0, length, 200), rng.uniform(-6, 6, 200)], 1)
    xy = to_cartesian(jnp.asarray(sd, jnp.float32), path)
    back = to_frenet(xy, path)
    np.testing.assert_allclose(back, sd, atol=1e-3)
    again = to_cartesian(back, path)
    assert np.max(np.linalg.norm(np.asarray(again - xy), axis=1)) < 1e-3


def test_s_increases_along_the_path():
    xy_path = curved_polyline(7)
    path = frenet.ReferencePath.from_polyline(xy_path)
    sd = to_frenet(jnp.asarray(xy_path, jnp.float32), path)
    assert np.all(np.diff(np.asarray(sd[:, 0])) > 0)
    np.testing.assert_allclose(sd[:, 1], 0.0, atol=1e-3)


def test_vmaps_over_paths():
    paths = [frenet.ReferencePath.from_polyline(curved_polyline(s), 70) for s in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *paths)
    sd = jnp.tile(jnp.array([[20.0, 1.0]]), (3, 1, 1))
    xy = jax.vmap(frenet.to_cartesian)(sd, batch)
    for i, p in enumerate(paths):
        np.testing.assert_allclose(xy[i], frenet.to_cartesian(sd[i], p), rtol=1e-6)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((1, 2)), "two distinct"),
        (np.array([[0, 0], [np.nan, 1]]), "NaN"),
        (np.zeros((3, 3)), "shape"),
    ],
)
def test_bad_polylines(bad, match):
    with pytest.raises(ValueError, match=match):
        frenet.ReferencePath.from_polyline(bad)


def test_resample_spaces_vertices_evenly_along_the_line():
    # an L of 3 m then 4 m: 7 m of line, vertices every 2 m along it (by hand:
    # 0, 2 on the first leg, 4 and 6 on the second, and the end at 7)
    xy = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    out = frenet.resample(xy, 2.0)
    np.testing.assert_allclose(out, [[0, 0], [2, 0], [3, 1], [3, 3], [3, 4]], atol=1e-12)
    dense = np.stack([np.linspace(0, 100, 1001), np.zeros(1001)], -1)  # drawn every 0.1 m
    assert len(frenet.resample(dense, 2.0)) == 51  # 100 / 2 + 1, however densely drawn


def test_track_turns_gaps_and_the_ends_into_invalid_steps():
    path = frenet.ReferencePath.from_polyline(np.array([[0.0, 0.0], [100.0, 0.0]]))
    xy = np.array(
        [[[10.0, 1.0], [-5.0, 0.0]], [[np.nan, np.nan], [50.0, -2.0]], [[30.0, 1.0], [120.0, 0.0]]]
    )
    sd, valid = frenet.track(xy, path)
    # a gap (NaN), and points before the path's start or past its end, are invalid
    assert valid.tolist() == [[True, False], [False, True], [True, False]]
    np.testing.assert_allclose(sd[valid], [[10.0, 1.0], [50.0, -2.0], [30.0, 1.0]], atol=1e-4)
    assert np.all(sd[~valid] == 0.0)
