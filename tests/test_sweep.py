"""Static structure and traced numbers: sweeps in one compiled call, gradients
with respect to a constant through ``replan``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, traffic_scenario

import stgjax
from stgjax.core import config, parallel, planner

# one GAT layer: these tests are about the numbers, not the network (compiles faster)
TINY = SMALL.replace(
    model=stgjax.ModelConfig(n_virtual=5, width=8, heads=1, layers=1, mlp_hidden=16)
)
CFG = TINY.replace(iters=5)


def to_float64(tree):
    """The tree with its floating-point leaves cast to float64 (under x64)."""
    return jax.tree.map(
        lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )


def test_numbers_round_trip_and_static_ignores_them():
    cfg = CFG.with_numbers({"potential.b1": 50.0, "comfort": 2e-3, "optimiser.learning_rate": 1e-3})
    assert cfg.potential.b1 == 50.0 and cfg.comfort == 2e-3
    assert cfg.optimiser.learning_rate == 1e-3 and cfg.optimiser.iters == CFG.optimiser.iters
    assert cfg.static() == CFG.static() and hash(cfg.static()) == hash(CFG.static())
    assert set(cfg.numbers()) == set(config.NUMBERS)
    assert cfg.static().with_numbers(cfg.numbers()) == cfg
    with pytest.raises(ValueError, match="not numbers"):
        CFG.with_numbers({"horizon": 40})
    with pytest.raises(ValueError, match="PotentialConfig.b1"):
        CFG.with_numbers({"potential.b1": np.array([1.0, -1.0])})


def test_a_sweep_of_eight_values_is_one_compiled_call_and_each_value_plans_alone():
    sc = traffic_scenario(3)
    batch = stgjax.stack([sc] * 8)
    b1 = np.linspace(25.0, 200.0, 8).astype(np.float32)
    fn = parallel.batched(CFG.static(), (jax.local_devices()[0],), "map")
    before = fn._cache_size()
    sweep = stgjax.plan_batch(batch, CFG.with_numbers({"potential.b1": b1}), devices=1)
    flipped = stgjax.plan_batch(batch, CFG.with_numbers({"potential.b1": b1[::-1]}), devices=1)
    assert fn._cache_size() - before <= 1  # both sweeps: one compilation
    assert len(set(np.asarray(sweep.loss).tolist())) > 1  # the values did reach the planner
    # a value gives the same plan in whichever slot of the batch it sits
    np.testing.assert_array_equal(flipped.positions[::-1], sweep.positions)
    np.testing.assert_array_equal(flipped.loss[::-1], sweep.loss)


def test_plain_numbers_stay_compile_time_constants():
    static, traced = planner.split(CFG.with_numbers({"potential.b1": 50.0}))
    assert not traced and static.potential.b1 == 50.0  # the default program, to the bit
    static, traced = planner.split(CFG.with_numbers({"potential.b1": np.array([50.0, 60.0])}))
    assert traced and static == CFG.static()


def test_a_number_of_the_wrong_shape_is_named():
    batch = stgjax.stack([traffic_scenario(3)] * 2)
    with pytest.raises(ValueError, match="potential.b1 has shape"):
        stgjax.plan_batch(batch, CFG.with_numbers({"potential.b1": np.ones(3)}))


def test_gradient_with_respect_to_a_constant_through_replan_matches_finite_differences():
    # in float64: in float32 the 3 Adam steps of 50 chained rollout steps make
    # U_total(c1) rough at the 0.5% level (central differences with eps from
    # 1e-3 to 3e-2 range over 78.5-79.7 around a gradient of 78.8), so a float32
    # comparison tests the rounding, not the derivative
    with jax.enable_x64(True):
        sc = to_float64(traffic_scenario(3))
        # no edge term: its max(e, 0)^2 has a jump in its second derivative at the
        # outer lane centre, which an Adam iterate crosses here, and central
        # differences then converge only to first order (measured: relative
        # errors 4e-3 / 4e-5 / 4e-7 at eps 1e-3 / 1e-4 / 1e-5); its slope is
        # hand-tested in test_optimiser
        cfg = SMALL.replace(iters=3, edge_weight=0.0)
        params, opt_state = to_float64(stgjax.init(sc, cfg, jax.random.key(0)))

        def u_total(c1):
            new = cfg.with_numbers({"potential.c1": c1})
            return stgjax.replan(sc, new, params, opt_state, differentiable=True).loss

        one = jnp.float64(1.0)
        assert u_total(one).dtype == jnp.float64
        grad = float(jax.grad(u_total)(one))
        eps = 1e-4
        fd = float((u_total(one + eps) - u_total(one - eps)) / (2 * eps))
    assert np.isfinite(grad) and grad != 0.0
    assert grad == pytest.approx(fd, rel=1e-5)


def test_plan_runs_in_float64():
    # plan's attempt loop starts from an infinite objective of the plan's own
    # dtype: under x64 a float32 one was a carry of another type (TypeError)
    with jax.enable_x64(True):
        sc = to_float64(traffic_scenario(3))
        p = stgjax.plan(sc, SMALL.replace(iters=3))
        assert p.positions.dtype == jnp.float64 and p.objective.dtype == jnp.float64
        assert np.all(np.isfinite(np.asarray(p.positions)))
