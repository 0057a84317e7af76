"""Closed loop in highway-env: real highway-env, its IDM/MOBIL drivers react to the ego."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL

from stgjax.core import control, frenet
from stgjax.worlds import base, highway, scores

DT = 0.1
GAP = 50.0  # [m], about IDM's desired gap at 25 m/s (5 + 5 m + 25 m/s x 1.5 s)


def _speed_profile(decel):
    """A planner that brakes at ``decel`` m/s^2 to a stop in its lane (0: keeps speed)."""

    def plan(scene):
        s0, d0, v0, _ = np.asarray(scene.ego, np.float64)
        v = np.maximum(v0 - decel * DT * np.arange(1, SMALL.horizon + 1), 0.0)
        s = s0 + DT * np.concatenate([[0.0], np.cumsum(v)])
        return np.stack([s, np.full_like(s, d0)], -1)

    plan.__name__ = f"brake_{decel:g}"
    return plan


def test_the_frenet_frame_is_the_middle_lanes():
    env = highway.make_env("low", 0)
    sc = highway.template(env, SMALL)
    xy = np.array([[100.0, 0.0], [2500.0, 8.0], [7000.0, 4.5]])
    world = highway.HighwayWorld(env, SMALL)
    want = np.stack([xy[:, 0], xy[:, 1] - world.y0], -1)
    got = np.asarray(frenet.to_frenet(jnp.asarray(xy, jnp.float32), sc.reference_path))
    np.testing.assert_allclose(got, want, atol=1e-2)
    np.testing.assert_allclose(np.asarray(sc.lane_centers)[:3], [-4.0, 0.0, 4.0])


def _with_follower(decel):
    """A low-density road with one IDM driver put ``GAP`` behind the ego in its
    lane at its speed, keeping its lane, the ego braking at ``decel``: (run,
    the follower's id)."""
    from highway_env.vehicle.behavior import IDMVehicle

    env = highway.make_env("low", 0)
    ego = env.vehicle
    follower = IDMVehicle(
        env.road, ego.position - [GAP + 5.0, 0.0], ego.heading, ego.speed,
        target_speed=ego.speed, enable_lane_change=False,
    )  # fmt: skip
    env.road.vehicles.append(follower)
    world = highway.HighwayWorld(env, SMALL)
    start = world.observed_ego()
    controller = control.Controller(_speed_profile(decel), SMALL, execute=5)
    control.loop(world, controller, start, np.zeros(2), 40)
    return base.pack(controller.name, DT, world, None), world._label(follower)


@pytest.mark.slow
def test_a_follower_brakes_when_the_ego_brakes():
    (keep, i_keep), (brake, i_brake) = _with_follower(0.0), _with_follower(4.0)
    # the controller's commands are where the world put the ego
    np.testing.assert_allclose(brake.positions, brake.commanded, atol=1e-6)
    # braking harder than the comfort 3 m/s^2 with no lead is not feasible: the
    # fail-safe brakes at 3 m/s^2 instead, 12 m/s in 4 s
    assert brake.ego_speed[-1] == pytest.approx(keep.ego_speed[-1] - 12.0, abs=0.1)
    # the follower brakes behind the braking ego; behind the ego that keeps its
    # speed it does not
    v_keep = keep.actor_speed[-1, keep.actor_ids.index(i_keep)]
    v_brake = brake.actor_speed[-1, brake.actor_ids.index(i_brake)]
    assert v_brake < v_keep - 3.0, (v_brake, v_keep)  # measured: 18.4 vs 22.5 m/s


@pytest.mark.slow
def test_mfp_and_the_simulators_own_driver_are_scored_alike():
    mfp, sc = highway.drive("medium", 1, "MFP", SMALL, duration=3.0, execute=5)
    idm, _ = highway.drive("medium", 1, "IDM", SMALL, duration=3.0)
    for r in (mfp, idm):
        assert r.positions.shape == (31, 2) and r.ended == "duration"
        m = scores.score(r, sc)
        assert m["driven_s"] == pytest.approx(3.0) and m["progress"] > 30.0
        assert not m["collision"] and not m["collision_sim"]
    # a decision at least every 5 steps (more where a step is critical: here the
    # ego starts 20 m behind a lead 4 m/s slower), never an infeasible plan
    assert mfp.replans[0] == 0 and np.all(np.diff(mfp.replans) <= 5)
    assert np.all(mfp.feasible | mfp.failsafe) and not idm.replans.size
    np.testing.assert_array_equal(idm.positions, idm.commanded)  # it drove itself
    # the same seed gives the same traffic: both runs start from one state
    np.testing.assert_array_equal(mfp.positions[0], idm.positions[0])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="density="):
        highway.make_env("rush", 0)
    with pytest.raises(ValueError, match="planner="):
        highway.drive("low", 0, "SL2015", SMALL)
    with pytest.raises(ValueError, match="shorter than one step"):
        highway.drive("low", 0, "MFP", SMALL, duration=0.01)
    with pytest.raises(ValueError, match="lateral_hold=-1"):
        highway.drive("low", 0, "MFP", SMALL, lateral_hold=-1.0)


def test_bench_arguments_are_named(capsys):
    from stgjax.bench import highway as highway_bench

    for argv, words in (
        (["--densities", "rush"], "--densities"),
        (["--seeds", "0"], "--seeds must be positive"),
        (["--duration", "inf"], "--duration"),
        (["--execute", "60"], "at most the horizon"),
    ):
        with pytest.raises(SystemExit):
            highway_bench.parse(argv)
        assert words in capsys.readouterr().err


@pytest.mark.slow
def test_a_stress_event_makes_highway_envs_lead_brake():
    # highway-env's own driver keeps the ego (no planner to compile); 5 s in the
    # ego's lead brakes at 8 m/s^2 to a stop

    event = base.Event(time=5.0, kind="brake", decel=8.0, speed=0.0)
    r, road = highway.drive("medium", 0, "IDM", SMALL, duration=7.0, events=(event,))
    (rec,) = r.events
    assert rec["actor"] is not None and rec["step"] == 50
    m = r.actor_ids.index(rec["actor"])
    # 0.8 m/s less each step from the engaged step on (held at 0)
    v = r.actor_speed[51:61, m]
    np.testing.assert_allclose(np.diff(v), -0.8, atol=0.05)
    # avoidability by hand: braking at 8 m/s^2 stops the ego behind the lead
    need = rec["v_ego"] ** 2 / 16 - rec["v_actor"] ** 2 / 16
    assert rec["avoidable"] == (rec["gap"] > need)
