"""The merging and exit tasks: recorded from real SUMO (libsumo), set up as in
the paper's §IV-A, and driven in closed loop along the path the ego must follow."""

import jax
import numpy as np
import pytest
import sumolib
from conftest import SMALL

import stgjax.scenarios
from stgjax.core import frenet, metrics
from stgjax.scenarios import networks, tasks

pytestmark = pytest.mark.slow  # end to end: SUMO, the bench, closed loop

KMH = 1 / 3.6


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("task-cache")


@pytest.fixture(scope="module")
def merge(cache):
    return stgjax.scenarios.merge(cache_path=cache)


@pytest.fixture(scope="module")
def exit_ramp(cache):
    return stgjax.scenarios.exit_ramp(cache_path=cache)


def _polyline_distance(points, lane_shapes):
    """Distance [m] of each point to the nearest of the lane centre lines."""
    segs = np.concatenate(
        [np.stack([s[:-1], s[1:]], 1) for s in map(np.asarray, lane_shapes)]
    )  # (S, 2, 2)
    a, ab = segs[:, 0], segs[:, 1] - segs[:, 0]
    p = np.asarray(points)[:, None]
    t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1).min(axis=1)


def _lanes(scenario, ids):
    net = sumolib.net.readNet(dict(scenario.meta)["net_file"], withInternal=True)
    return [net.getLane(i).getShape() for i in ids]


def test_lane_change_path_is_a_quintic_blend():
    # two parallel straight lanes 3.2 m apart; blend over s in [100, 180]
    x = np.array([0.0, 400.0])
    start, target = np.stack([x, 0 * x], 1), np.stack([x, 3.2 + 0 * x], 1)
    xy = tasks.lane_change_path(start, target, (100.0, 180.0), spacing=0.5)
    assert np.all(np.diff(xy[:, 0]) > 0)
    y = np.interp([50.0, 100.0, 140.0, 180.0, 300.0], xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(y, [0.0, 0.0, 1.6, 3.2, 3.2], atol=1e-6)  # w(1/2) = 1/2
    # the smoothstep's steepest slope is w'(1/2) = 30/16 = 1.875 per unit u
    slope = np.max(np.diff(xy[:, 1]) / np.diff(xy[:, 0]))
    np.testing.assert_allclose(slope, 1.875 * 3.2 / 80.0, rtol=1e-2)
    with pytest.raises(ValueError, match="change"):
        tasks.lane_change_path(start, target, (180.0, 100.0))


def test_on_ramp_acceleration_lane_ends_about_100_m_after_the_merge_point(cache):
    net = sumolib.net.readNet(str(networks.on_ramp(cache)), withInternal=True)
    merge_x = net.getLane("ramp_0").getShape()[-1][0]  # where the ramp meets the highway
    end_x = net.getLane("acc_0").getShape()[-1][0]
    assert 90.0 <= end_x - merge_x <= 110.0
    assert not net.getLane("acc_0").getOutgoing()  # the lane ends: no way on


def test_merge_set_up(merge):
    names = dict(merge.meta)["actors"]
    target, nxt = names.index("target_lane"), names.index("next_lane")
    assert merge.actors.shape == (251, 24, 2)  # 25 s recorded
    assert int(merge.task) == stgjax.core.types.FSPS
    np.testing.assert_allclose(float(merge.limits.v_rec), 60 * KMH, rtol=1e-6)
    np.testing.assert_allclose(float(merge.ego[2]), 50 * KMH, rtol=1e-6)
    speed = np.asarray(merge.actor_speed)
    np.testing.assert_allclose(speed[:, target], 70 * KMH, atol=0.05)  # SUMO kept them
    np.testing.assert_allclose(speed[:, nxt], 75 * KMH, atol=0.05)
    valid = np.asarray(merge.actor_valid)
    assert valid[:, :2].all() and not valid[:, 2:].any()
    d = np.asarray(merge.actors[..., 1])
    # past the lane change the target-lane actor drives on the path, the other one lane left
    np.testing.assert_allclose(d[150:, target], 0.0, atol=0.2)
    np.testing.assert_allclose(d[150:, nxt], float(merge.lane_width), atol=0.2)
    # the road is the path's lane, less half the ego's width each side
    np.testing.assert_allclose([float(merge.d_lower), float(merge.d_upper)], [-0.7, 0.7], atol=1e-6)


def test_merge_reference_path_leaves_the_ramp_for_the_target_lane(merge):
    xy = np.asarray(frenet.to_cartesian(np.array([[0.0, 0.0], [150.0, 0.0], [450.0, 0.0]]),
                                        merge.reference_path))  # fmt: skip
    ramp, target = _lanes(merge, ["ramp_0"]), _lanes(merge, ["acc_1", "out_0"])
    assert _polyline_distance(xy[:2], ramp).max() < 0.05
    assert _polyline_distance(xy[2:], target).max() < 0.05


def test_exit_set_up(exit_ramp):
    names = dict(exit_ramp.meta)["actors"]
    lead, through = names.index("exit_lead"), names.index("through")
    np.testing.assert_allclose(float(exit_ramp.ego[2]), 80 * KMH, rtol=1e-6)
    np.testing.assert_allclose(float(exit_ramp.limits.v_rec), 50 * KMH, rtol=1e-6)
    s = np.asarray(exit_ramp.actors[..., 0])
    d = np.asarray(exit_ramp.actors[..., 1])
    speed = np.asarray(exit_ramp.actor_speed)
    np.testing.assert_allclose(s[0, lead] - float(exit_ramp.ego[0]), 25.0, atol=0.01)
    np.testing.assert_allclose(speed[0, lead], 55 * KMH, atol=0.05)
    np.testing.assert_allclose(speed[-1, lead], 50 * KMH, atol=0.05)  # slowed on the exit
    # the lead ends on the exit (on the path), the other car stays on the highway
    xy = np.asarray(frenet.to_cartesian(exit_ramp.actors[-1, :2], exit_ramp.reference_path))
    assert _polyline_distance(xy[lead : lead + 1], _lanes(exit_ramp, ["exit_0"]))[0] < 0.3
    assert _polyline_distance(xy[through : through + 1], _lanes(exit_ramp, ["main2_1"]))[0] < 0.3
    assert abs(d[-1, through]) > 20.0


@pytest.mark.parametrize("name", ["merge", "exit_ramp"])
def test_sl2015_starts_at_the_ego_state(name, request):
    sc = request.getfixturevalue(name)
    np.testing.assert_allclose(np.asarray(sc.recorded[0]), np.asarray(sc.ego[:2]), atol=1e-5)
    assert bool(sc.recorded_valid)
    # SUMO's ego keeps to max(start speed, v_rec): finite differences of s, with 1 %
    # for the frame (off the path, ds/dt = v / (1 - curvature * d) on the blend)
    v = np.diff(np.asarray(sc.recorded[:, 0])) / 0.1
    assert v.max() <= 1.01 * max(float(sc.ego[2]), float(sc.limits.v_rec))


def test_recordings_are_reproducible_and_cached(cache, merge):
    again = stgjax.scenarios.merge(cache_path=cache, cache=False)  # a fresh SUMO run
    for a, b in zip(jax.tree.leaves(merge), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(list((cache / "tasks").glob("merge-*.npz"))) == 1
    assert stgjax.scenarios.inspect(cache)["tasks"]["merge"] == 1
    with pytest.raises(ValueError, match="duration"):
        stgjax.scenarios.merge(duration=4.0, cache_path=cache)


def _executed(task, d):
    k = d.positions.shape[0]
    return task.replace(actors=task.actors[:k], actor_valid=task.actor_valid[:k])


def test_merge_in_closed_loop(merge):
    d = stgjax.drive(merge, SMALL, jax.random.key(0), execute=10, replan_iters=3)
    pos = np.asarray(d.positions)
    # a step at k needs the recording's k..k+50 (250 steps): k = 0..200
    assert pos.shape[0] == 202
    assert np.asarray(d.feasible).all()
    assert not np.asarray(metrics.collisions(d.positions, _executed(merge, d))).any()
    assert np.all(np.abs(pos[:, 1]) <= 0.7 + 1e-3)  # stayed on the path's lane
    speed = np.diff(pos[:, 0]) / 0.1
    assert speed.max() <= 60 * KMH + 0.1  # at most v_rec
    assert speed[-50:].min() >= 60 * KMH - 1.0  # reached it
    xy = np.asarray(frenet.to_cartesian(d.positions[-1:], merge.reference_path))
    assert _polyline_distance(xy, _lanes(merge, ["acc_1", "out_0"]))[0] < 1.0  # merged
    target = dict(merge.meta)["actors"].index("target_lane")
    assert pos[-1, 0] < float(merge.actors[pos.shape[0] - 1, target, 0])  # behind it


def test_exit_in_closed_loop(exit_ramp):
    d = stgjax.drive(exit_ramp, SMALL, jax.random.key(0), execute=10, replan_iters=3)
    pos = np.asarray(d.positions)
    # the ego starts 20.5 m (bumper gap) behind a lead 15.28 m/s fast, itself at
    # 22.22 m/s: stopping behind the lead's worst case (8 m/s^2 to a stop) needs
    # 22.22^2 / (2 (20.5 - 3.52 + 15.28^2 / 16)) = 7.8 m/s^2, more than the
    # planner's 6: the fail-safe brakes first; no infeasible plan is executed
    assert bool(d.failsafe[0]) and not bool(d.feasible[0])
    assert np.asarray(d.feasible | d.failsafe).all()
    assert np.asarray(d.feasible[~d.failsafe]).all() and int(np.sum(~d.failsafe)) >= 3
    executed = _executed(exit_ramp, d)
    assert not np.asarray(metrics.collisions(d.positions, executed)).any()
    assert np.all(np.abs(pos[:, 1]) <= 0.7 + 1e-3)
    speed = np.diff(pos[:, 0]) / 0.1
    assert speed[-50:].max() <= 50 * KMH + 0.1  # slowed to v_rec
    lead = dict(exit_ramp.meta)["actors"].index("exit_lead")
    gap = np.asarray(executed.actors[:, lead, 0]) - pos[:, 0]
    assert gap.min() > 4.5  # stayed behind the lead, bumpers apart
    xy = np.asarray(frenet.to_cartesian(d.positions[-1:], exit_ramp.reference_path))
    assert _polyline_distance(xy, _lanes(exit_ramp, ["exit_0"]))[0] < 1.0  # took the exit
