"""The Frenet polynomial baseline (MFP)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, T, constant_speed_actors, traffic_scenario

import stgjax
from stgjax.baselines import mfp

CFG = stgjax.PlannerConfig()


@pytest.mark.parametrize("t_end", [2.0, 3.5, 5.0])
def test_polynomials_meet_their_boundary_conditions(t_end):
    t_end = jnp.float32(t_end)
    lat = mfp.quintic_coeffs(0.3, -0.2, 0.1, 3.2, 0.0, 0.0, t_end)
    lon = mfp.quartic_coeffs(10.0, 18.0, -0.5, 22.0, t_end)
    zero = jnp.float32(0.0)
    ev = lambda c, t, k: float(mfp.poly_eval(c, t, k))  # noqa: E731
    np.testing.assert_allclose([ev(lat, zero, k) for k in range(3)], [0.3, -0.2, 0.1], atol=1e-6)
    np.testing.assert_allclose([ev(lat, t_end, k) for k in range(3)], [3.2, 0, 0], atol=2e-4)
    np.testing.assert_allclose([ev(lon, zero, k) for k in range(3)], [10, 18, -0.5], atol=1e-6)
    np.testing.assert_allclose([ev(lon, t_end, k) for k in (1, 2)], [22.0, 0.0], atol=2e-4)


def test_empty_road_keeps_lane_and_reaches_the_target_speed():
    sc = stgjax.make_scenario([0.0, 0.0, 15.0, 0.0])
    plan = mfp.mfp_plan(sc, CFG)
    assert bool(plan.found)
    np.testing.assert_allclose(plan.positions[:, 1], 0.0, atol=1e-4)  # lane kept
    np.testing.assert_allclose(plan.velocities[-1, 0], float(sc.limits.v_max), rtol=1e-3)


def test_road_blocked_at_close_range_finds_nothing():
    actors, speed = constant_speed_actors([9.0, 9.0, 9.0], [-3.2, 0.0, 3.2], [0.0, 0.0, 0.0])
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0], actors, speed)
    plan = mfp.mfp_plan(sc, CFG)
    assert not bool(plan.found) and int(plan.n_feasible) == 0
    assert int(plan.n_candidates) == 3 * 3 * 8 * 4


def test_found_plans_are_feasible_and_vmap_equals_loop():
    scenarios = [traffic_scenario(s) for s in range(30, 36)]
    batch = stgjax.stack(scenarios)
    plans = mfp.mfp_plan_batch(batch, CFG)
    for i, sc in enumerate(scenarios):
        one = mfp.mfp_plan(sc, CFG)
        np.testing.assert_allclose(plans.positions[i], one.positions, rtol=1e-6)
        assert bool(plans.found[i]) == bool(one.found)
        m = stgjax.evaluate(one.positions, sc, CFG)
        assert bool(m.feasible) == bool(one.found)
    assert np.mean(np.asarray(plans.found)) > 0.5


def test_jit_equals_eager():
    sc = traffic_scenario(40)
    jitted = mfp.mfp_plan(sc, SMALL)
    with jax.disable_jit():
        eager = mfp.best_candidate(sc, SMALL)
    np.testing.assert_allclose(jitted.positions, eager.positions, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(jitted.cost, eager.cost, rtol=1e-5)


# --- an independent NumPy implementation of candidate generation and cost ----------


def np_poly(x0, v0, a0, t_end, x_t=None, v_t=0.0):
    """Coefficients by solving the boundary conditions as a linear system."""
    rows = [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0]]
    rhs = [x0, v0, a0]
    tt = t_end
    if x_t is not None:  # quintic: position, velocity and acceleration at T
        rows += [[tt**i for i in range(6)]]
        rhs += [x_t]
    rows += [
        [i * tt ** (i - 1) if i else 0 for i in range(6)],
        [i * (i - 1) * tt ** (i - 2) if i > 1 else 0 for i in range(6)],
    ]
    rhs += [v_t, 0.0]
    if x_t is None:  # quartic: c5 = 0
        rows += [[0, 0, 0, 0, 0, 1]]
        rhs += [0.0]
    return np.linalg.solve(np.asarray(rows, float), np.asarray(rhs, float))


def np_sample(c, t_end, t, hold_velocity):
    poly = np.polynomial.polynomial
    inside = poly.polyval(np.minimum(t, t_end), c)
    if hold_velocity:
        return inside + np.where(t > t_end, (t - t_end) * poly.polyval(t_end, poly.polyder(c)), 0)
    return inside


PC = stgjax.PotentialConfig()


def np_cost(pos, sc, p=PC):
    actors, valid = np.asarray(sc.actors, float), np.asarray(sc.actor_valid)
    speed_a, size = np.asarray(sc.actor_speed, float), np.asarray(sc.actor_size, float)
    lim = sc.limits
    total = 0.0
    rho, a_acc, b, b_lead, s_stop = (
        float(x)
        for x in (lim.t_response, lim.a_max_long, lim.a_brake, lim.a_brake_lead, lim.s_stop)
    )
    for k in range(50):
        # Routine 1 at step k (DTT): the speed cap is v_lead when the ego is inside its
        # lead's RSS distance; a lead overlaps the ego's width plus a 0.6 m margin
        ds = actors[k, :, 0] - pos[k, 0]
        reach = (float(sc.ego_size[1]) + size[:, 1]) / 2 + 0.6
        lane = valid[k] & (np.abs(actors[k, :, 1] - pos[k, 1]) < reach) & (ds > 0)
        gaps = np.where(lane, ds - (float(sc.ego_size[0]) + size[:, 0]) / 2, np.inf)
        j = np.argmin(gaps)
        v_k = float(sc.ego[2]) if k == 0 else (pos[k, 0] - pos[k - 1, 0]) / 0.1
        v_l = speed_a[k, j]
        d_rss = v_k * rho + a_acc * rho**2 / 2 + (v_k + a_acc * rho) ** 2 / (2 * b)
        d_safe = s_stop + max(d_rss - v_l**2 / (2 * b_lead), 0.0)
        v_cap = v_l if gaps[j] < d_safe else float(lim.v_max)
        delta = actors[k + 1] - pos[k + 1]
        x = np.abs(delta[:, 0]) - (float(sc.ego_size[0]) + size[:, 0]) / 2
        gap = 0.5 * (x + np.sqrt(x**2 + 0.25))
        u_long = p.b1 / (p.b2 * gap + p.eps1) ** 2
        u_o = np.sum(
            np.where(valid[k + 1], p.b3 * u_long / (p.b4 * np.abs(delta[:, 1]) + p.eps1) ** 2, 0)
        )
        v = max((pos[k + 1, 0] - pos[k, 0]) / 0.1, p.speed_floor)
        total += u_o + p.c1 * (p.c2 / (u_o + p.eps2)) ** (v_cap / v)
    return total


@pytest.mark.parametrize("seed", [50, 51, 52])
def test_agrees_with_an_independent_numpy_implementation(seed):
    sc = traffic_scenario(seed, n_actors=5)
    positions, ok, terminal = mfp.candidates(sc, CFG)
    s0, d0, v0, dv0 = np.asarray(sc.ego, float)
    a0, da0 = np.asarray(sc.ego_accel, float)
    rng = np.random.default_rng(seed)
    picks = rng.choice(np.flatnonzero(np.asarray(ok)), 12, replace=False)
    for i in picks:
        d_t, v_t, t_end = np.asarray(terminal[i], float)
        lat = np_sample(np_poly(d0, dv0, da0, t_end, x_t=d_t), t_end, T, False)
        lon = np_sample(np_poly(s0, v0, a0, t_end, v_t=v_t), t_end, T, True)
        ref = np.stack([lon, lat], 1)
        np.testing.assert_allclose(positions[i], ref, atol=2e-3)
        jax_cost = float(stgjax.core.potentials.u_total(positions[i], sc, CFG))
        np.testing.assert_allclose(jax_cost, np_cost(ref, sc), rtol=2e-3)
