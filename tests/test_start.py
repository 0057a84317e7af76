"""The amortised start: the weights file, its checks, the planner starting from
it, and a short training run (``stgjax.core.start``, ``stgjax.train``)."""

import dataclasses

import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, traffic_scenario

import stgjax
from stgjax import train
from stgjax.core import objective, optimise, planner, start


def _batch(seeds):
    return stgjax.stack([traffic_scenario(s) for s in seeds]).replace(meta=())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Weights for SMALL's network from a short training run, and its curve."""
    tc = train.TrainConfig(
        steps=40, batch=4, learning_rate=1e-2, validation=0.0, eval_every=10, starts=2
    )
    variables, curve = train.fit(_batch(range(8)), tc, SMALL)
    path = tmp_path_factory.mktemp("w") / "small.msgpack"
    start.save(path, variables, SMALL.model, {"steps": 40})
    return path, variables, curve


def test_the_shipped_weights_load_for_the_default_network():
    blob = start.read(start.SHIPPED)
    assert blob["format"] == start.FORMAT
    variables = start.load(start.SHIPPED, stgjax.ModelConfig())
    sc = stgjax.make_scenario([0.0, 0.0, 20.0, 0.0])
    shapes, _ = planner.init(
        sc, stgjax.PlannerConfig(optimiser=stgjax.OptimiserConfig(start="random"))
    )
    assert jax.tree.structure(variables) == jax.tree.structure(shapes)
    m = {w.shape[0] for w in jax.tree.leaves(variables)}
    assert len(m) == 1  # M networks, stacked
    for w, p in zip(jax.tree.leaves(variables), jax.tree.leaves(shapes), strict=True):
        assert w.shape[1:] == p.shape and np.all(np.isfinite(w))
    # trained on seeds that no benchmark or test uses
    assert not set(blob["info"]["train"]["seeds"]) & {0, 5, 7, 11, 21, 100, 200, 303}


def test_weights_of_another_network_are_refused_by_name(trained):
    path, _, _ = trained
    with pytest.raises(start.WeightsError, match="mlp_hidden=32 .planner: 64."):
        start.load(path, stgjax.ModelConfig())
    # the planner refuses them on the host, before anything compiles
    cfg = stgjax.PlannerConfig(optimiser=stgjax.OptimiserConfig(weights=str(path)))
    with pytest.raises(start.WeightsError, match="another ModelConfig"):
        stgjax.plan(traffic_scenario(0), cfg)
    with pytest.raises(start.WeightsError, match="no weights file"):
        start.load(path.parent / "missing.msgpack", SMALL.model)
    bad = path.parent / "bad.msgpack"
    bad.write_bytes(b"not msgpack")
    with pytest.raises(start.WeightsError, match="not a"):
        start.load(bad, SMALL.model)


def test_weights_round_trip_and_serve_every_padding(trained):
    path, variables, _ = trained
    loaded = start.load(path, SMALL.model)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(variables), strict=True):
        np.testing.assert_array_equal(a, b)
    # the parameters depend on the ModelConfig alone, not on the actors' padding
    for pad in (20, 40):
        sc = traffic_scenario(1, max_actors=pad)
        shapes, _ = planner.init(sc, SMALL)
        want = jax.tree.map(lambda x: (2, *np.shape(x)), shapes)
        assert jax.tree.map(np.shape, loaded) == want


def test_a_short_training_run_lowers_the_objective_from_the_neutral_plan(trained):
    _, variables, curve = trained
    batch = _batch(range(8))
    cfg = train.planner_config(SMALL)
    neutral, _ = planner.init(traffic_scenario(0), cfg, jax.random.key(0))
    neutral = jax.tree.map(lambda x: x[None], optimise.neutral(neutral, True))
    before = np.mean(np.asarray(train.batch_loss(neutral, batch, cfg)))
    after = np.mean(np.asarray(train.batch_loss(variables, batch, cfg)))
    assert after < before
    assert len(curve["train"]) == 40 and np.all(np.isfinite(curve["train"]))


def test_the_trained_start_is_the_best_trained_network(trained):
    # with a vanishing step size every iterate is the start: the plan is the
    # rollout of the best saved network (feasible first, then the lower
    # objective; objective.rollout and evaluate, independent of the loop),
    # unsmoothed (smooth=0; test_optimiser checks the smoothing) and unrefined
    # (polish=0; test_polish checks the refinement)
    path, variables, _ = trained
    sc = traffic_scenario(3)
    opt = dataclasses.replace(
        SMALL.optimiser,
        start="trained",
        weights=str(path),
        learning_rate=1e-12,
        restarts=0,
        polish=0,
    )
    cfg = SMALL.replace(optimiser=opt, smooth=0)
    p = stgjax.plan(sc, cfg)
    shifted, s0 = objective.shift(sc)
    outs = [
        objective.rollout(jax.tree.map(lambda x, m=m: jnp.asarray(x[m]), variables), shifted, cfg)
        for m in range(2)
    ]
    ok = [bool(stgjax.evaluate(o.positions, shifted, cfg).feasible) for o in outs]
    rank = [(not f, float(o.loss)) for f, o in zip(ok, outs, strict=True)]
    want = outs[int(np.argmin([r[0] * 1e9 + r[1] for r in rank]))].positions
    np.testing.assert_allclose(
        np.asarray(p.positions), np.asarray(want.at[:, 0].add(s0)), atol=1e-3
    )
    # and the random start is another plan
    other = stgjax.plan(sc, cfg.replace(optimiser=dataclasses.replace(opt, start="random")))
    assert np.max(np.abs(np.asarray(other.positions) - np.asarray(p.positions))) > 1e-2


def test_the_second_start_is_the_neutral_plan_of_the_trained_network_and_draws_nothing(trained):
    # attempt 1 takes attempt 0's network (the best trained one) with its output
    # layer zeroed (eq. 14: uniform softmax weights), so neither the start seed
    # nor the key moves a default plan
    path, variables, _ = trained
    sc = traffic_scenario(3)
    opt = dataclasses.replace(
        SMALL.optimiser, start="trained", weights=str(path), starts=2, restarts=0
    )
    first, _ = optimise.attempt_start(
        jnp.int32(0), sc, SMALL.replace(optimiser=opt), jax.random.key(0)
    )
    flat = flax.traverse_util.flatten_dict(first)
    for seed, key in ((0, 0), (5, 9)):
        cfg = SMALL.replace(optimiser=dataclasses.replace(opt, start_seed=seed))
        second, _ = optimise.attempt_start(jnp.int32(1), sc, cfg, jax.random.key(key))
        for name, leaf in flax.traverse_util.flatten_dict(second).items():
            want = np.zeros_like(flat[name]) if "mlp1" in name else flat[name]
            np.testing.assert_array_equal(np.asarray(leaf), want)
    # the first start is one of the saved networks
    saved = [jax.tree.map(lambda x, m=m: np.asarray(x[m]), variables) for m in range(2)]
    leaves = jax.tree.leaves(first)
    assert any(
        all(np.array_equal(a, b) for a, b in zip(leaves, jax.tree.leaves(v), strict=True))
        for v in saved
    )
    plans = [
        stgjax.plan(sc, SMALL.replace(optimiser=dataclasses.replace(opt, start_seed=seed)))
        for seed in (0, 5)
    ]
    assert int(plans[0].attempts) == 2
    np.testing.assert_array_equal(np.asarray(plans[0].positions), np.asarray(plans[1].positions))


def test_train_config_refuses_bad_fields():
    with pytest.raises(ValueError, match="TrainConfig.steps"):
        train.TrainConfig(steps=0)
    with pytest.raises(ValueError, match="TrainConfig.validation"):
        train.TrainConfig(validation=1.0)
    with pytest.raises(ValueError, match="OptimiserConfig.start"):
        stgjax.OptimiserConfig(start="mfp")
    with pytest.raises(ValueError, match="edge_weight"):
        stgjax.PlannerConfig(edge_weight=-1.0)
    with pytest.raises(ValueError, match="TrainConfig.starts"):
        train.TrainConfig(starts=0)
