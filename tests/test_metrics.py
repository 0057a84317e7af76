"""Metrics against analytic trajectories (paper §IV-C)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import T, constant_speed_actors

import stgjax
from stgjax.core import metrics

CFG = stgjax.PlannerConfig()
evaluate = jax.jit(stgjax.evaluate, static_argnums=2)


def test_constant_velocity_has_zero_jerk_and_known_distance():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    positions = jnp.asarray(np.stack([20 * T, 0 * T], 1), jnp.float32)
    m = evaluate(positions, sc, CFG)
    np.testing.assert_allclose(m.discomfort, 0.0, atol=1e-3)
    np.testing.assert_allclose(m.distance, 100.0, rtol=1e-6)
    assert bool(m.feasible) and not bool(m.collision)
    np.testing.assert_allclose(m.risk, 0.0, atol=1e-12)
    assert np.isinf(float(m.ttc_min))


def test_quintic_gives_the_analytic_mean_jerk():
    # s = 15 t + c t^5: jerk = 60 c t^2, (1/T) * integral_0^T |J| dt = 20 c T^2 = 0.5
    c = 1e-3
    sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0])
    positions = jnp.asarray(np.stack([15 * T + c * T**5, 0 * T], 1), jnp.float32)
    m = evaluate(positions, sc, CFG)
    # backward differences evaluate J at t - 1.5 dt: (1/50) sum 60 c (t_k - 0.15)^2
    discrete = np.mean(60 * c * (T[1:] - 0.15) ** 2)
    np.testing.assert_allclose(discrete, 0.5, rtol=0.07)
    np.testing.assert_allclose(m.discomfort, discrete, rtol=0.02)


def test_lateral_jerk_counts_in_the_norm():
    # d = c t^3 -> lateral jerk 6c everywhere after the start
    c = 0.01
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    positions = jnp.asarray(np.stack([20 * T, c * T**3], 1), jnp.float32)
    _, _, jerk = metrics.kinematics(positions, sc, 0.1)
    np.testing.assert_allclose(jerk[3:, 1], 6 * c, rtol=1e-2)


def test_head_on_overlap_is_a_collision():
    actors, speed = constant_speed_actors([80.0], [0.0], [-20.0])
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed)
    positions = jnp.asarray(np.stack([20 * T, 0 * T], 1), jnp.float32)
    m = evaluate(positions, sc, CFG)
    assert bool(m.collision) and not bool(m.feasible)
    # they meet at t = 2 s; the gap at t = 0 is 80 - 4.5 at a closing speed of 40
    np.testing.assert_allclose(m.ttc_min, 0.0, atol=1e-6)


def test_side_by_side_in_the_next_lane_is_no_collision():
    actors, speed = constant_speed_actors([0.0], [3.2], [20.0])
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed)
    positions = jnp.asarray(np.stack([20 * T, 0 * T], 1), jnp.float32)
    assert not bool(evaluate(positions, sc, CFG).collision)


def test_speed_above_the_window_is_a_kinematic_violation():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])  # v_max = 22.2, a_max_long = 3
    jump = np.stack([25 * T, 0 * T], 1)  # 20 -> 25 m/s in one step
    m = evaluate(jnp.asarray(jump, jnp.float32), sc, CFG)
    assert not bool(m.kinematic_ok) and not bool(m.feasible)
    # from the speed at k = 0 to the first step's mean in half a step: 5 / 0.05
    np.testing.assert_allclose(m.max_accel_long, 100.0, rtol=1e-3)


def _lateral_pulse(v: float, pulse: float) -> jnp.ndarray:
    """Driving at v m/s along s; the lateral acceleration is ``pulse`` for the
    one step k = 10 -> 11 and 0 otherwise (the lateral speed is then held)."""
    acc = np.zeros(51)
    acc[11] = pulse  # acc[k]: the change of the step mean speed into step k, over dt
    d_dot = np.cumsum(acc) * 0.1
    d = np.concatenate([[0.0], np.cumsum(d_dot[1:]) * 0.1])
    return jnp.asarray(np.stack([v * T, d], 1), jnp.float32)


def test_the_steering_bounds_the_change_of_lateral_acceleration():
    # curvature rate 0.1 / (m s) at 5 m/s: lateral jerk <= 25 * 0.1 = 2.5 m/s^3,
    # so the lateral acceleration changes by at most 0.25 m/s^2 per 0.1 s step
    limits = stgjax.Limits.create(curvature_rate_max=0.1)
    sc = stgjax.make_scenario([0.0, 0.0, 5.0, 0.0], limits=limits, instantaneous=False)
    ok = metrics.kinematic_violations(_lateral_pulse(5.0, 0.2), sc, CFG)
    assert not bool(ok.any())
    bad = metrics.kinematic_violations(_lateral_pulse(5.0, 0.4), sc, CFG)  # tolerance 0.05
    # the pulse's rise (into step 11) and fall (into step 12): k -> k+1 at k = 10, 11
    assert np.flatnonzero(np.asarray(bad)).tolist() == [10, 11]
    # without a curvature-rate bound (the default) the same pulse is feasible
    free = stgjax.make_scenario([0.0, 0.0, 5.0, 0.0], instantaneous=False)
    assert not bool(metrics.kinematic_violations(_lateral_pulse(5.0, 0.4), free, CFG).any())


def test_curvature_rate_limit_values():
    assert np.isinf(float(stgjax.Limits.create().curvature_rate_max))
    for bad in (0.0, -1.0, float("nan")):
        try:
            stgjax.Limits.create(curvature_rate_max=bad)
        except ValueError as err:
            assert "curvature_rate_max" in str(err)
        else:
            raise AssertionError(f"curvature_rate_max={bad} was accepted")


def _from_accelerations(sc, acc, dt=0.1):
    """(N+1, 2) positions whose step-mean speeds change by acc (N, 2) over
    each step's interval (``types.step_intervals``), from the ego's speed."""
    from stgjax.core.types import step_intervals

    reach = np.asarray(step_intervals(sc.instantaneous, acc.shape[0], dt))
    vel = np.asarray(sc.ego[2:4]) + np.cumsum(acc * reach[:, None], axis=0)
    return jnp.asarray(np.concatenate([[[0.0, 0.0]], np.cumsum(vel * dt, axis=0)]), jnp.float32)


def test_smoothing_keeps_a_constant_acceleration_and_averages_a_wobble():
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    k = np.arange(1, 51)
    # step 1 at -2 m/s^2, then a constant 1 m/s^2 along s and -0.2 along d
    steady = np.stack([np.where(k == 1, -2.0, 1.0), np.full(50, -0.2)], 1)
    pos = _from_accelerations(sc, steady)
    np.testing.assert_allclose(metrics.smoothed(pos, sc, 0.1, 5), pos, atol=1e-4)
    # a wobble of +-0.3 m/s^2 on it: the mean of 5 alternating steps is +-0.3 / 5
    wobble = steady + np.where(k >= 2, 0.3 * (-1.0) ** k, 0.0)[:, None] * [1, 0]
    out = metrics.smoothed(_from_accelerations(sc, wobble), sc, 0.1, 5)
    _, acc, jerk = metrics.kinematics(out, sc, 0.1)
    np.testing.assert_allclose(out[:2], pos[:2], atol=1e-5)  # step 1 kept
    want = 1.0 + 0.06 * (-1.0) ** k[4:-3]  # steps 5..47, away from the held ends
    np.testing.assert_allclose(acc[5:-3, 0], want, atol=2e-3)
    np.testing.assert_allclose(acc[1:, 1], -0.2, atol=2e-3)  # d untouched
    rough = metrics.kinematics(_from_accelerations(sc, wobble), sc, 0.1)[2]
    # interior jerk 0.12 / 0.1 = 1.2 m/s^3 against the wobble's 6
    np.testing.assert_allclose(np.abs(jerk[6:-3, 0]), 1.2, atol=0.05)
    np.testing.assert_allclose(np.abs(rough[6:-3, 0]), 6.0, atol=0.05)


def test_the_smoothing_window_is_checked():
    for bad in (-1, 1, 2, 4):
        with pytest.raises(ValueError, match="PlannerConfig.smooth"):
            stgjax.PlannerConfig(smooth=bad)
    assert stgjax.PlannerConfig(smooth=5).smooth == 5
