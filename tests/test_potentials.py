"""Potential functions (eqs. 17-21): golden values by hand, finite gradients on empty
slots, and gradients against finite differences in float64."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import constant_speed_actors

import stgjax
from stgjax.core import potentials as P

PC = stgjax.PotentialConfig()  # b1 = 100, b2 = b3 = b4 = eps1 = 1, c1 = 1, c2 = 2, eps2 = 1


def test_golden_values():
    # eq. 17: 100 / (4 + 1)^2 = 4
    np.testing.assert_allclose(P.u_long(jnp.float32(4.0), PC), 4.0, rtol=1e-6)
    np.testing.assert_allclose(P.u_long(jnp.float32(-4.0), PC), 4.0, rtol=1e-6)
    # eq. 18: 1 * 4 / (1 + 1)^2 = 1
    np.testing.assert_allclose(P.u_lat(jnp.float32(4.0), jnp.float32(1.0), PC), 1.0, rtol=1e-6)
    # eq. 19 on bumper gaps: with reach 0 and centres 9 m behind and 4 m ahead,
    # gaps 0.5 (x + sqrt(x^2 + 0.25)): x = 9 -> 9.013878, x = 4 -> 4.0311289
    ego = jnp.array([10.0, 0.0])
    actors = jnp.array([[14.0, 1.0], [1.0, 0.0], [10.0, 0.0]])
    valid = jnp.array([True, True, False])
    g1, g2 = 0.5 * (4 + np.sqrt(16.25)), 0.5 * (9 + np.sqrt(81.25))
    want = 100 / (g1 + 1) ** 2 / 4 + 100 / (g2 + 1) ** 2
    reach0 = jnp.zeros(3)
    np.testing.assert_allclose(P.u_obstacle(ego, actors, valid, reach0, PC), want, rtol=1e-6)
    # a 4.5 m reach turns the 9 m centre distance into a 4.5 m gap
    np.testing.assert_allclose(
        P.longitudinal_gap(jnp.float32(-9.0), 4.5), 0.5 * (4.5 + np.sqrt(20.5)), rtol=1e-6
    )
    # eq. 20: (2 / (1 + 1))^(20 / 10) = 1; with U_o = 0: 2^2 = 4
    np.testing.assert_allclose(P.u_velocity(10.0, 1.0, 20.0, PC), 1.0, rtol=1e-6)
    np.testing.assert_allclose(P.u_velocity(10.0, 0.0, 20.0, PC), 4.0, rtol=1e-6)
    # a standing ego: the speed is clamped to speed_floor = 2 -> 2^(20 / 2) = 1024
    np.testing.assert_allclose(P.u_velocity(0.0, 0.0, 20.0, PC), 1024.0, rtol=1e-6)


def test_velocity_potential_prefers_speed_when_safe_and_slowing_when_risky():
    slow, fast = P.u_velocity(10.0, 0.0, 20.0, PC), P.u_velocity(20.0, 0.0, 20.0, PC)
    assert slow > fast  # low risk: slow is penalised
    slow, fast = P.u_velocity(10.0, 5.0, 20.0, PC), P.u_velocity(20.0, 5.0, 20.0, PC)
    assert slow < fast  # high risk (U_o + eps2 > c2): slowing down is cheaper


def test_u_total_on_a_hand_worked_trajectory():
    # one actor 10 m ahead in the lane, both at 20 m/s; ego keeps the gap
    actors, speed = constant_speed_actors([10.0], [0.0], [20.0])
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed)
    cfg = stgjax.PlannerConfig()
    t = np.arange(51) * 0.1
    positions = jnp.asarray(np.stack([20 * t, 0 * t], 1), jnp.float32)
    gap = 0.5 * (5.5 + np.sqrt(5.5**2 + 0.25))  # centres 10 m apart minus 4.5 m of bodies
    u_o_step = 100 / (gap + 1) ** 2  # eq. 17-18 with dd = 0
    # gap 10 - 4.5 = 5.5 < s_safe: s_dot_max = v_lead = 20, so the exponent is 1
    u_v_step = 2 / (u_o_step + 1)
    np.testing.assert_allclose(P.u_total(positions, sc, cfg), 50 * (u_o_step + u_v_step), rtol=1e-5)


def test_gradients_finite_on_empty_slots():
    ego = jnp.array([5.0, 0.0])
    actors = jnp.zeros((4, 2)).at[0].set(jnp.array([5.0, 0.0]))  # empty slots coincide with ego
    valid = jnp.array([False, False, False, False])
    g = jax.grad(lambda e: P.u_obstacle(e, actors, valid, jnp.full(4, 4.5), PC))(ego)
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g) == 0)
    g = jax.grad(lambda v: P.u_velocity(v, 0.0, 20.0, PC))(jnp.float32(0.0))
    assert np.isfinite(g)


def test_gradients_match_finite_differences_float64():
    with jax.enable_x64(True):
        actors = jnp.array([[14.0, 1.0], [1.0, -2.0], [30.0, 3.0]], jnp.float64)
        valid = jnp.array([True, True, False])

        def f(x):
            u_o = P.u_obstacle(x[:2], actors, valid, jnp.array([4.5, 4.5, 7.0]), PC)
            return u_o + P.u_velocity(x[2], u_o, 20.0, PC)

        x = jnp.array([10.0, 0.3, 12.0], jnp.float64)
        g = jax.grad(f)(x)
        eps = 1e-6
        fd = [(f(x.at[i].add(eps)) - f(x.at[i].add(-eps))) / (2 * eps) for i in range(3)]
        np.testing.assert_allclose(g, fd, rtol=1e-6)
