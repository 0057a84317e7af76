"""Bad input raises ValueError naming the field, on the host."""

import jax
import numpy as np
import pytest
from conftest import constant_speed_actors

import stgjax

ACTORS, SPEED = constant_speed_actors([30.0, -20.0], [0.0, 3.2], [15.0, 20.0])


def make(**kw):
    args = dict(ego=[0.0, 0.0, 20.0, 0.0], actors=ACTORS, actor_speed=SPEED)
    args.update(kw)
    return stgjax.make_scenario(**args)


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(ego=[0.0, 0.0, 20.0]), "ego"),
        (dict(actors=ACTORS[:10]), "actors"),
        (dict(actor_speed=SPEED[:, :1]), "actor_speed"),
        (dict(ego=[0.0, np.nan, 20.0, 0.0]), "ego"),
        (dict(actors=np.where(np.isfinite(ACTORS), ACTORS, 0) + np.inf), "actors"),
        (dict(ego_size=[-4.5, 1.8]), "ego_size"),
        (dict(actor_size=np.array([[4.5, 1.8], [0.0, 1.8]])), "actor_size"),
        (dict(lane_width=-3.2), "lane_width"),
        (dict(task="merge"), "task"),
        (dict(max_actors=10), "max_actors"),
        (dict(actors=np.zeros((51, 25, 2)), actor_speed=np.zeros((51, 25))), "max_actors"),
    ],
)
def test_make_scenario_rejects(kw, field):
    with pytest.raises(ValueError, match=field):
        make(**kw)


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(v_min=30.0), "v_min"),
        (dict(a_max_long=-1.0), "a_max_long"),
        (dict(s_safe=np.inf), "s_safe"),
        (dict(v_max=0.0), "v_max"),
    ],
)
def test_limits_reject(kw, field):
    with pytest.raises(ValueError, match=field):
        stgjax.Limits.create(**kw)


@pytest.mark.parametrize(
    "make_cfg, field",
    [
        (lambda: stgjax.PlannerConfig(dt=0.0), "dt"),
        (lambda: stgjax.PlannerConfig(dt=-0.1), "dt"),
        (lambda: stgjax.PlannerConfig(horizon=0), "horizon"),
        (lambda: stgjax.PlannerConfig(virtual_nodes="exact"), "virtual_nodes"),
        (lambda: stgjax.ModelConfig(width=30, heads=4), "width"),
        (lambda: stgjax.ModelConfig(n_virtual=1), "n_virtual"),
        (lambda: stgjax.PotentialConfig(c2=0.5), "c2"),
        (lambda: stgjax.OptimiserConfig(iters=0), "iters"),
        (lambda: stgjax.OptimiserConfig(iters=2.5), "iters"),
        (lambda: stgjax.OptimiserConfig(starts=0), "starts"),
        (lambda: stgjax.OptimiserConfig(patience=0), "patience"),
        (lambda: stgjax.PlannerConfig(horizon=2.5), "horizon"),
        (lambda: stgjax.PlannerConfig(comfort=-1.0), "comfort"),
        (lambda: stgjax.ModelConfig(logit_norm=0.0), "logit_norm"),
        (lambda: stgjax.Tolerance(road=float("nan")), "road"),
        (lambda: stgjax.Tolerance(speed=-0.1), "speed"),
    ],
)
def test_configs_reject(make_cfg, field):
    with pytest.raises(ValueError, match=field):
        make_cfg()


def test_config_fields_of_the_wrong_type_are_named():
    with pytest.raises(TypeError, match="PlannerConfig.model"):
        stgjax.PlannerConfig(model="x")


def test_empty_batch_is_rejected_before_any_work():
    empty = jax.tree.map(lambda x: x[:0], stgjax.stack([make()]))
    with pytest.raises(ValueError, match="empty batch"):
        stgjax.plan_batch(empty, stgjax.PlannerConfig())


def test_plan_rejects_mismatched_horizon_and_batches():
    sc = make()
    with pytest.raises(ValueError, match="horizon"):
        stgjax.plan(sc, stgjax.PlannerConfig(horizon=40))
    with pytest.raises(ValueError, match="leading axis"):
        stgjax.plan_batch(sc, stgjax.PlannerConfig())
    with pytest.raises(ValueError, match="v_min"):
        bad = sc.replace(limits=sc.limits.replace(v_min=sc.limits.v_max + 1))
        stgjax.plan(bad)
