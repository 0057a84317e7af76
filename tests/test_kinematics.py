"""What a scene's initial speed means, and the road test of the turned body.

Golden values by hand; the physical first-step acceleration is computed
independently of ``metrics`` from p_1 = p_0 + v_0 dt + a dt^2 / 2 (constant
acceleration over the first step, the least peak acceleration of any motion
through p_0 at v_0 and p_1).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DT, SMALL, T, constant_speed_actors, traffic_scenario

import stgjax
from stgjax.core import control, failsafe, metrics, road, types


def test_step_intervals_by_hand():
    np.testing.assert_allclose(types.step_intervals(True, 3, 0.1), [0.05, 0.1, 0.1], rtol=1e-6)
    np.testing.assert_allclose(types.step_intervals(False, 3, 0.1), [0.1, 0.1, 0.1], rtol=1e-6)


@pytest.mark.parametrize("instantaneous, a_first", [(True, -3.0), (False, -1.5)])
def test_the_first_steps_acceleration_follows_the_speeds_meaning(instantaneous, a_first):
    # v_0 = 20 m/s; the first step moves 1.985 m: its mean speed is 19.85 m/s.
    # Instantaneous: (19.85 - 20) / 0.05 = -3 m/s^2; a step mean: (19.85 - 20) / 0.1
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], instantaneous=instantaneous)
    s = np.concatenate([[0.0], 1.985 + 1.985 * np.arange(50)])
    pos = jnp.asarray(np.stack([s, 0 * s], 1), jnp.float32)
    _, acc, jerk = metrics.kinematics(pos, sc, DT)
    np.testing.assert_allclose(float(acc[1, 0]), a_first, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(acc[2:, 0]), 0.0, atol=1e-3)
    # the jerk of the first step is (a_1 - a_0) / dt either way
    np.testing.assert_allclose(float(jerk[1, 0]), a_first / DT, rtol=1e-3)


def test_a_scene_says_what_its_speed_means():
    assert bool(stgjax.make_scenario([0.0, 0.0, 20.0, 0.0]).instantaneous)
    with pytest.raises(ValueError, match="instantaneous"):
        stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], instantaneous=1)
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    with pytest.raises(TypeError, match="instantaneous"):
        sc.replace(instantaneous=jnp.float32(1.0)).validate()


def _physical_first_accel(pos, sc):
    """(2,) the constant acceleration over the first step through p_0 at v_0 and p_1."""
    p = np.asarray(pos, np.float64)
    v0 = np.asarray(sc.ego[2:], np.float64)
    return 2.0 * (p[1] - p[0] - v0 * DT) / DT**2


def test_from_an_instantaneous_speed_every_plans_first_step_is_within_the_limits():
    # a property over random scenes: STG's first step is within Routine 1's
    # largest limits (2 a_max, doubled inside a safety gap) in every plan, feasible
    # or not, and MFP's in every plan it calls feasible
    scenes = [traffic_scenario(seed) for seed in range(24)]
    batch = stgjax.stack(scenes)
    plans = stgjax.plan_batch(batch, SMALL, jax.random.key(0))
    mfp = stgjax.baselines.mfp_plan_batch(batch, SMALL)
    lim = scenes[0].limits
    bound = np.array([2 * float(lim.a_max_long), 2 * float(lim.a_max_lat)]) + 0.05
    for i, sc in enumerate(scenes):
        a = _physical_first_accel(plans.positions[i], sc)
        assert np.all(np.abs(a) <= bound), (i, a)
        if bool(stgjax.evaluate(mfp.positions[i], sc, SMALL).feasible):
            a = _physical_first_accel(mfp.positions[i], sc)
            assert np.all(np.abs(a) <= bound), (i, "MFP", a)


@pytest.mark.parametrize("instantaneous", [True, False])
def test_the_fail_safe_never_brakes_harder_than_its_rate(instantaneous):
    # a lead 6 m ahead at 10 m/s: the fail-safe brakes at a_brake (8 m/s^2)
    sd = np.array([[10.5, 0.0]])
    template = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], instantaneous=instantaneous)
    scene = stgjax.scene_at(template, [0.0, 0.0, 20.0, 0.0], [0.0, 0.0], sd, [10.0])
    a = float(failsafe.fail_safe_decel(scene))
    assert a == pytest.approx(8.0)
    pos = np.asarray(failsafe.fail_safe(scene, 50, DT), np.float64)
    v = np.diff(pos[:, 0]) / DT
    if instantaneous:  # the step means of v_0 - a t: v_0 - a (k - 1/2) dt
        assert _physical_first_accel(pos, scene)[0] == pytest.approx(-8.0, abs=1e-2)
        np.testing.assert_allclose(v[:3], 20.0 - 8.0 * (np.arange(3) + 0.5) * DT, atol=1e-4)
    else:  # from the last step's mean, a full a dt per step
        np.testing.assert_allclose(v[:3], 20.0 - 8.0 * (np.arange(3) + 1.0) * DT, atol=1e-4)
    np.testing.assert_allclose(np.diff(v[:20]), -8.0 * DT, atol=1e-4)


def test_the_controller_reports_the_speed_the_scene_means():
    # a plan at constant acceleration a = -2 from v_0 = 20: s = v_0 t + a t^2 / 2.
    # Instantaneous: the speed after j steps is v_0 + a j dt exactly (the mean of
    # the step means either side); a step mean: the last step's mean, v_0 + a (j - 1/2) dt
    def constant_accel(scene):
        return np.stack([20.0 * T - T**2, 0 * T], 1)

    ctrl = control.Controller(planner=constant_accel)
    for instantaneous in (True, False):
        sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], instantaneous=instantaneous)
        state, _ = ctrl.step(ctrl.init(0), sc)
        state, _ = ctrl.step(state, sc.replace(ego=jnp.asarray([1.99, 0.0, 19.8, 0.0])))
        ego, accel = ctrl.ego(state)  # after j = 2 steps
        want = 20.0 - 2.0 * (2.0 if instantaneous else 1.5) * DT
        assert ego[2] == pytest.approx(want, abs=1e-3), instantaneous
        assert accel[0] == pytest.approx(-2.0, abs=1e-2)


def test_body_extent_by_hand():
    # L = 4.5, W = 1.8 at a heading of 0.1 rad: 2.25 sin 0.1 + 0.9 (cos 0.1 - 1)
    want = 2.25 * np.sin(0.1) + 0.9 * (np.cos(0.1) - 1.0)
    v = jnp.asarray([np.cos(0.1), np.sin(0.1)]) * 20.0
    assert float(road.body_extent(v, jnp.asarray([4.5, 1.8]))) == pytest.approx(want, rel=1e-5)
    assert float(road.body_extent(jnp.asarray([20.0, 0.0]), jnp.asarray([4.5, 1.8]))) == 0.0
    assert float(road.body_extent(jnp.zeros(2), jnp.asarray([4.5, 1.8]))) == 0.0


def test_the_road_test_turns_the_body():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    near_edge = jnp.asarray([10.0, float(sc.d_upper) - 0.1])
    parallel = jnp.asarray([20.0, 0.0])
    turned = jnp.asarray([20.0, 2.0])  # 0.0997 rad: reaches 0.22 m farther
    assert not bool(metrics.off_road(near_edge, parallel, sc))
    assert bool(metrics.off_road(near_edge, turned, sc))
    assert bool(metrics.off_road(near_edge * jnp.asarray([1.0, -1.0]), turned, sc))


def test_stg_plans_keep_the_turned_body_on_the_road():
    # feasible by construction: every step of every plan, near either edge
    scenes = [
        stgjax.make_scenario([0.0, d, v, d_dot])
        for d, v, d_dot in [(3.8, 20.0, -0.5), (-3.8, 15.0, 0.0), (3.5, 3.0, 0.3), (-3.7, 8.0, 0.0)]
    ]
    plans = stgjax.plan_batch(stgjax.stack(scenes), SMALL, jax.random.key(0))
    for i, sc in enumerate(scenes):
        pos = plans.positions[i]
        vel, _, _ = metrics.kinematics(pos, sc, DT)
        off = metrics.off_road(pos[1:], vel[1:], sc, SMALL.tolerance.road)
        assert not bool(jnp.any(off)), (i, np.where(off)[0])


def test_explain_names_the_first_rule_that_fails_and_its_step():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    cruise = np.stack([20.0 * T, 0 * T], 1)
    assert metrics.explain(cruise, sc, SMALL) == (None, None)
    # from k = 10 on the ego slides 2 m/s toward the left edge (d_upper 3.9 m):
    # the turned body reaches past it first, then the lateral acceleration of
    # k = 10 -> 11 is 20 m/s^2: kinematic at step 10, the road later
    slide = cruise.copy()
    slide[11:, 1] = 0.2 * np.arange(1, 41)
    rule, step = metrics.explain(slide, sc, SMALL)
    assert (rule, step) == ("kinematic", 10)
    v = metrics.violations(jnp.asarray(slide, jnp.float32), sc, SMALL)
    first_road = int(np.flatnonzero(np.asarray(v["road"]))[0])
    # d + 2.25 sin(atan(0.1)) > 3.9 + 0.01 from d_k = 0.2 (k - 10): k - 10 >= 19
    assert first_road == 10 + 18
    # a car alongside in the next lane that jumps onto the ego at k = 5: a
    # collision at step 4 -> 5, nothing before it
    actors, speed = constant_speed_actors([0.0], [3.2], [20.0])
    actors[5:, 0, 1] = 0.0
    blocked = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed)
    assert metrics.explain(cruise, blocked, SMALL) == ("collision", 4)


def test_a_start_over_the_edge_may_keep_its_depth_but_not_go_deeper():
    # the body 0.1 m over the upper edge at k = 0, parallel to the road (by hand:
    # d_upper bounds the centre of an unturned body, so d_upper + 0.1 reaches 0.1 m over)
    sc = stgjax.make_scenario([0.0, 4.8 - 0.9 + 0.1, 20.0, 0.0], lane_width=3.2)
    assert float(sc.d_upper) == pytest.approx(4.8 - 0.9)
    np.testing.assert_allclose(road.start_beyond_road(sc), [0.0, 0.1], atol=1e-5)
    parallel = jnp.asarray([20.0, 0.0])
    at = lambda dd: jnp.asarray([10.0, float(sc.d_upper) + dd])  # noqa: E731
    np.testing.assert_allclose(road.beyond_road(at(0.05), parallel, sc), [0.0, 0.05], atol=1e-5)
    assert not bool(metrics.off_road(at(0.05), parallel, sc))  # back toward the road
    assert not bool(metrics.off_road(at(0.1), parallel, sc))  # as deep as the start
    assert bool(metrics.off_road(at(0.15), parallel, sc))  # deeper
    # the allowance is the upper edge's alone: 1 cm over the lower edge is off the road
    assert bool(metrics.off_road(jnp.asarray([10.0, float(sc.d_lower) - 0.01]), parallel, sc))
    # a start on the road keeps the plain rule: 1 cm over is off the road
    on = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], lane_width=3.2)
    assert bool(metrics.off_road(at(0.01), parallel, on))
    # steering back toward the road, the turned body's swing is allowed while
    # the unturned body keeps within the start's depth
    back = jnp.asarray([8.0, -1.0])  # 0.124 rad toward the road at 8 m/s
    assert float(road.beyond_road(at(0.1), back, sc)[1]) > 0.1 + 0.1  # swings out
    assert not bool(metrics.off_road(at(0.1), back, sc))
    assert bool(metrics.off_road(at(0.1), back * jnp.asarray([1.0, -1.0]), sc))  # outward


def test_a_plan_from_a_start_over_the_edge_is_feasible_and_returns_to_the_road():
    # before the rule allowed the start's depth, every plan from here broke the road
    # rule at its first step and the closed loop's fail-safe braked to a stop
    sc = stgjax.make_scenario([0.0, 4.8 - 0.9 + 0.1, 20.0, 0.0], lane_width=3.2)
    p = stgjax.plan(sc, SMALL)
    assert metrics.explain(p.positions, sc, SMALL) == (None, None)
    assert bool(p.feasible)
    vel, _, _ = metrics.kinematics(p.positions, sc, DT)
    np.testing.assert_allclose(road.beyond_road(p.positions[-1], vel[-1], sc), 0.0)
