"""The position-space refinement of a plan (``stgjax.core.polish``)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, traffic_scenario

import stgjax
from stgjax.core import metrics, objective, optimise, polish, potentials

UNPOLISHED = SMALL  # (conftest's SMALL has no refinement)
REFINED = SMALL.replace(optimiser=dataclasses.replace(SMALL.optimiser, polish=100))


def _integrate(acc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed change and displacement of an acceleration sequence held over
    steps of dt (rectangle rule, as a plan's step means integrate)."""
    v = np.cumsum(acc) * dt
    return v, np.cumsum(v) * dt


def test_the_candidates_by_hand():
    c = polish.candidates(50, 0.1)
    assert c.shape == (9, 49, 2)
    np.testing.assert_array_equal(c[0], 0.0)  # the plan itself
    # a speed ramp of 1 m/s^2: 2 m/s faster after RAMP = 2 s, back to the plan's speed
    # after 4 s, and no lateral change
    v, _ = _integrate(c[4, :, 0], 0.1)
    np.testing.assert_allclose(v[19], 2.0, atol=1e-9)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-9)
    np.testing.assert_array_equal(c[4, :, 1], 0.0)
    # a lateral shift of 2 m/s^2 for 0.5 s and back: a T^2 = 0.5 m to the side, then
    # held (no lateral speed left), by a second-order integration by hand
    v, d = _integrate(c[8, :, 1], 0.1)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(d[-1], 2.0 * 0.5**2, atol=1e-9)
    # the candidates come in opposite pairs
    np.testing.assert_array_equal(c[1:5], -c[1:5][::-1])
    np.testing.assert_array_equal(c[5:], -c[5:][::-1])


def test_the_basis_is_piecewise_linear_and_sums_to_one():
    b = polish.basis(50)
    # 49 steps, knots about 5 apart, both ends: ceil(48 / 5) + 1 = 11
    assert b.shape == (49, 11)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-12)
    # each hat rises and falls linearly: second differences vanish away from its knot
    z = np.random.default_rng(0).normal(size=11)
    f = b @ z
    knots = np.arange(11) * 48 / 10
    second = np.abs(np.diff(f, 2))
    away = np.min(np.abs(np.arange(1, 48)[:, None] - knots[None]), axis=1) >= 1
    np.testing.assert_allclose(second[away], 0.0, atol=1e-12)
    np.testing.assert_allclose(f[[0, -1]], z[[0, -1]])


def test_the_objective_from_positions_is_the_rollouts():
    # the refinement optimises the rollout's own objective, recomputed from the
    # plan's positions: for a rollout's positions the two agree
    sc, _ = objective.shift(traffic_scenario(5))
    params, _ = optimise.init_params(sc, SMALL, jax.random.key(1))
    out = objective.rollout(params, sc, SMALL)
    loss, u_total, _ = objective.loss_of_positions(out.positions, sc, SMALL)
    np.testing.assert_allclose(u_total, out.u_total, rtol=1e-5)
    np.testing.assert_allclose(loss, out.loss, rtol=1e-5)


@pytest.mark.parametrize("seed", [3, 8])
def test_the_refined_plan_is_never_worse_and_what_it_reports(seed):
    sc = traffic_scenario(seed)
    raw = stgjax.plan(sc, UNPOLISHED)
    plan = stgjax.plan(sc, REFINED)
    assert bool(raw.feasible)
    assert bool(plan.feasible) and bool(metrics.is_feasible(plan.positions, sc, REFINED))
    assert float(plan.objective) <= float(raw.objective)
    # what it reports is the returned positions': U_total and the kinematics
    u_total = potentials.u_total(plan.positions, sc, REFINED)
    np.testing.assert_allclose(plan.loss, u_total, rtol=1e-4)
    np.testing.assert_allclose(plan.jerk, metrics.kinematics(plan.positions, sc, REFINED.dt)[2])
    # step 1 is kept (Routine 1's first reach)
    np.testing.assert_allclose(plan.positions[:2], raw.positions[:2], atol=1e-4)


def test_no_refinement_with_a_safety_margin():
    # the closed loop keeps a margin beyond the safe distance, which the plain
    # feasibility test of the refinement would spend: there the plan is the network's
    # (the plan given back as it is, where without the margin this scene's is refined)
    sc = traffic_scenario(3)
    raw = stgjax.plan(sc, UNPOLISHED)
    assert optimise.polished(raw, sc, REFINED.replace(safety_margin=1.0)) is raw
    assert not np.allclose(optimise.polished(raw, sc, REFINED).positions, raw.positions)


def test_a_refinement_no_better_than_the_plan_is_not_taken():
    sc = traffic_scenario(3)
    plan = stgjax.plan(sc, REFINED)
    worse = plan.replace(objective=jnp.float32(-jnp.inf))
    same = optimise.polished(worse, sc, REFINED)
    np.testing.assert_array_equal(same.positions, plan.positions)


@pytest.mark.parametrize(
    "field, value",
    [("polish", -1), ("polish", 1.5), ("polish_rate", 0.0), ("polish_comfort", -0.1)],
)
def test_bad_refinement_settings_are_named(field, value):
    with pytest.raises(ValueError, match=f"OptimiserConfig.{field}="):
        stgjax.OptimiserConfig(**{field: value})


def test_replace_sets_k_on_the_optimiser_it_is_given():
    # iters= and optimiser= together: K lands on the given optimiser, whose other
    # fields (here polish) are kept, not on the config's own optimiser
    cfg = SMALL.replace(iters=3, optimiser=dataclasses.replace(SMALL.optimiser, polish=7))
    assert (cfg.optimiser.iters, cfg.optimiser.polish) == (3, 7)


def test_a_refined_batch_is_a_loop_of_refined_plans():
    # the refinement runs inside plan_batch's lax.map as inside plan: equal plans
    scenarios = [traffic_scenario(s) for s in (3, 8)]
    batch = stgjax.plan_batch(stgjax.stack(scenarios), REFINED, jax.random.key(0))
    for i, sc in enumerate(scenarios):
        one = stgjax.plan(sc, REFINED, jax.random.key(0))
        np.testing.assert_allclose(batch.positions[i], one.positions, rtol=0, atol=1e-5)
        assert bool(batch.feasible[i]) == bool(one.feasible)


def _priced(weight: float):
    return REFINED.replace(optimiser=dataclasses.replace(REFINED.optimiser, polish_comfort=weight))


def test_the_refinement_pays_its_own_comfort_weight():
    # polish returns the refinement's objective: the objective plus polish_comfort *
    # sum |J_k|^2 over steps 2..N, worked again here from the positions it returns
    sc = traffic_scenario(8)
    raw = stgjax.plan(sc, UNPOLISHED)
    shifted, s0 = objective.shift(sc)
    positions, value, loss, _, _ = polish.polish(raw.positions.at[:, 0].add(-s0), shifted, REFINED)
    jerk = metrics.kinematics(positions, shifted, REFINED.dt)[2]
    price = REFINED.optimiser.polish_comfort
    np.testing.assert_allclose(loss, objective.loss_of_positions(positions, shifted, REFINED)[0])
    np.testing.assert_allclose(value, loss + price * jnp.sum(jerk[2:] ** 2), rtol=1e-5)
    # a manoeuvre is taken only where it gains more than its jerk costs: without the
    # price this scene's plan is refined, at a prohibitive one it is the network's
    assert not np.allclose(optimise.polished(raw, sc, _priced(0.0)).positions, raw.positions)
    same = optimise.polished(raw, sc, _priced(1e6)).positions
    np.testing.assert_array_equal(same, raw.positions)
