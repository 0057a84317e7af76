"""A user's own closed loop: the traps a first adapter meets, each fixed or
refused by name, and the lane-aware prediction of lane changes."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DT, T

import stgjax
from stgjax.core import control, failsafe, predict
from stgjax.worlds import scores

LANES = (-4.0, 0.0, 4.0)


def test_predictors_are_values_so_an_inline_one_compiles_once():
    assert predict.held_acceleration(2.0) == predict.held_acceleration(2.0)
    assert hash(predict.held_acceleration(2.0)) == hash(predict.held_acceleration(2.0))
    assert predict.held_acceleration(2.0) != predict.held_acceleration(1.0)
    assert predict.braking(8.0) == predict.braking(8.0)
    traces = []

    @dataclasses.dataclass(frozen=True)
    class Counted(predict.held_acceleration):
        def __call__(self, *args):
            traces.append(self.hold)  # runs only while jax traces the scene builder
            return super().__call__(*args)

    template = stgjax.road(LANES, 4.0)
    for step in range(3):
        stgjax.scene_at(
            template, [10.0 * step, 0.0, 20.0, 0.0], [0.0, 0.0], [[50.0, 4.0]], [20.0], [0.5],
            predictor=Counted(2.0),
        )  # fmt: skip
    assert traces == [2.0]  # written inline three times, traced once


def test_scene_at_needs_no_dummy_ego_or_accelerations_and_refuses_an_ego_off_the_road():
    template = stgjax.road(LANES, 4.0, reference_path=np.array([[0.0, 0.0], [500.0, 0.0]]))
    scene = stgjax.scene_at(template, [100.0, 0.0, 20.0, 0.0], [0.0, 0.0], [[130.0, 0.0]], [15.0])
    # constant velocity without accelerations: 130 + 15 t, the default size
    np.testing.assert_allclose(np.asarray(scene.actors[:, 0, 0]), 130.0 + 15.0 * T, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(scene.actor_size[0]), [4.5, 1.8])
    assert bool(scene.instantaneous)
    with pytest.raises(ValueError, match="ego s=600 m lies outside"):
        stgjax.scene_at(template, [600.0, 0.0, 20.0, 0.0], [0.0, 0.0], [[630.0, 0.0]], [15.0])


def test_a_lane_change_is_predicted_into_the_next_lane_and_no_further():
    # lanes 0, 4, 8: a car at d = 8 moving down at 4 m/s (highway-env's fast lane
    # change) for the 2 s hold: uncapped it would reach d = 0 (the ego's lane);
    # capped at the centre it heads for, d = 4
    centres, valid = jnp.asarray([0.0, 4.0, 8.0]), jnp.ones(3, bool)
    fast = predict.lateral_shift(jnp.asarray([-4.0]), 50, DT, 2.0)
    assert float(fast[-1, 0]) == pytest.approx(-8.0, rel=1e-5)
    capped = predict.lateral_shift(
        jnp.asarray([-4.0]), 50, DT, 2.0, jnp.asarray([8.0]), centres, valid
    )
    np.testing.assert_allclose(np.asarray(capped[:11, 0]), -4.0 * T[:11], atol=1e-5)
    np.testing.assert_allclose(np.asarray(capped[10:, 0]), -4.0, atol=1e-5)
    # SUMO's slow lane change (1 m/s from d = 0.5, heading up): 2 m in the hold,
    # short of the centre at 4 (3.5 m away), so as before
    slow = predict.lateral_shift(
        jnp.asarray([1.0]), 50, DT, 2.0, jnp.asarray([0.5]), centres, valid
    )
    assert float(slow[-1, 0]) == pytest.approx(2.0, rel=1e-5)
    # the outer lane has nothing beyond it: a car drifting out of it keeps its d
    out = predict.lateral_shift(jnp.asarray([1.0]), 50, DT, 2.0, jnp.asarray([8.0]), centres, valid)
    assert float(out[-1, 0]) == 0.0


def test_a_fast_lane_change_two_lanes_over_is_no_lead_of_the_fail_safe():
    # the phantom brake: ego at d = 0 and 30 m/s, a car 2 m ahead two lanes over
    # (d = 8) starting a lane change at 4 m/s toward it. Predicted into the lane
    # between, it never enters the ego's lane: no critical step. Had it been
    # projected 8 m, it would be the ego's lead 0.5 m ahead.
    template = stgjax.road((0.0, 4.0, 8.0), 4.0, ego_size=(5.0, 2.0))
    args = ([0.0, 0.0, 30.0, 0.0], [0.0, 0.0], [[5.5, 8.0]], [30.0], [0.0], [[5.0, 2.0]])
    scene = stgjax.scene_at(template, *args, lateral_speed=[-4.0])
    assert float(jnp.min(scene.actors[:, 0, 1])) == pytest.approx(4.0, abs=1e-4)
    assert not bool(failsafe.critical(scene))
    # the same car in the next lane (d = 4) changing into the ego's is its lead
    near = stgjax.scene_at(template, *args[:2], [[5.5, 4.0]], *args[3:], lateral_speed=[-4.0])
    assert bool(failsafe.critical(near))


def test_the_controller_rebases_its_plan_when_the_scenes_frame_moves():
    # an adapter that measures s from the ego every step (s = x - x_ego): the
    # targets stay one step ahead of the ego as the scene has it
    def cruise(scene):
        v = float(scene.ego[2])
        return np.stack([float(scene.ego[0]) + v * T, 0 * T + float(scene.ego[1])], 1)

    ctrl = control.Controller(planner=cruise, execute=5)
    template = stgjax.road(LANES, 4.0)
    for v in (20.0, 3.0):  # a frame that moves 2 m or 0.3 m a step
        state, x = ctrl.init(0), 0.0
        for _ in range(8):
            ego = [0.0, 0.0, v, 0.0]
            scene = stgjax.scene_at(template, ego, [0.0, 0.0], [[80.0 - x, 4.0]], [v])
            state, command = ctrl.step(state, scene)
            assert command.target[0] == pytest.approx(v * DT, abs=1e-3)  # one step ahead
            x += command.target[0]
        assert x == pytest.approx(8 * v * DT, abs=1e-2)


def test_one_closed_loop_setup_is_the_default():
    cfg = stgjax.closed_loop_config()
    assert cfg.safety_margin == control.CLOSED_LOOP_MARGIN == 1.0
    assert cfg.heading_max == stgjax.PlannerConfig().heading_max == 0.15
    assert control.Controller().cfg == cfg
    from stgjax.bench import cli

    assert cli.loop_config(cli.CLOSED_LOOP_MARGIN, 0.15) == cfg
    # scene_at predicts as the closed loop does: the acceleration and the lateral
    # speed held for 2 s (here a car braking at 2 m/s^2 stops holding at 2 s)
    template = stgjax.road(LANES, 4.0)
    scene = stgjax.scene_at(
        template, [0.0, 0.0, 20.0, 0.0], [0.0, 0.0], [[50.0, 4.0]], [20.0], [-2.0]
    )
    v_held = 20.0 - 2.0 * 2.0
    s_end = 50.0 + 20.0 * 2.0 - 0.5 * 2.0 * 2.0**2 + v_held * 3.0  # 134 m
    assert float(scene.actors[-1, 0, 0]) == pytest.approx(s_end, abs=1e-3)


def test_warmup_compiles_what_a_step_runs():
    def stand(scene):
        return np.repeat(np.asarray(scene.ego[None, :2]), 51, axis=0)

    template = stgjax.road(LANES, 4.0, max_actors=22)  # a padding no other test uses
    ctrl = control.Controller(planner=stand)
    seconds = ctrl.warmup(template)
    assert seconds > 0.0
    sizes = (control.critical_jit._cache_size(), control.fail_safe_jit._cache_size())
    scene = stgjax.scene_at(template, [5.0, 0.0, 10.0, 0.0], [0.0, 0.0], [[40.0, 4.0]], [10.0])
    ctrl.step(ctrl.init(0), scene)
    assert (control.critical_jit._cache_size(), control.fail_safe_jit._cache_size()) == sizes


def test_the_names_an_adapter_needs_are_exported():
    for name in ("Controller", "Command", "closed_loop_config", "road", "scene_at"):
        assert name in stgjax.__all__ and hasattr(stgjax, name), name
    for name in ("predict", "safety", "builders", "failsafe"):
        assert name in stgjax.core.__all__, name


def test_any_worlds_trace_is_scored_by_hand():
    # the ego at 20 m/s 30 m behind a car at 15 m/s for 2 s, 5 m cars: the bumper
    # gap closes from 25 to 15 m at 5 m/s, so the least TTC is 15 / 5 = 3 s at the end
    t = np.arange(21) * DT
    ego = np.stack([20.0 * t, 0 * t], 1)
    car = np.stack([30.0 + 15.0 * t, 0 * t], 1)[:, None]
    run = scores.from_arrays(ego, car, np.full((21, 1), 15.0), [(5.0, 2.0)], dt=DT)
    road = stgjax.road(LANES, 4.0, ego_size=(5.0, 2.0))
    s = scores.score(run, road)
    assert s["ttc_min"] == pytest.approx(3.0, rel=1e-5)
    assert s["progress"] == pytest.approx(40.0)
    assert not s["collision"] and s["lane_offset"] == 0.0
    with pytest.raises(ValueError, match="actor_speed"):
        scores.from_arrays(ego, car, np.full((20, 1), 15.0), [(5.0, 2.0)], dt=DT)
