"""stgjax: a JAX-native online Spatial-Temporal Graph trajectory planner.

Public API (re-exports only)::

    cfg = stgjax.PlannerConfig()
    plan = stgjax.plan(scenario, cfg, jax.random.key(0))
    plans = stgjax.plan_batch(batch, cfg, jax.random.key(0))
    m = stgjax.evaluate(plan.positions, scenario, cfg)
"""

from stgjax import baselines, frenet, potentials, scenarios
from stgjax.metrics import evaluate
from stgjax.planner import drive, init, plan, plan_batch, replan, rollout
from stgjax.types import (
    DTT,
    FSPS,
    Limits,
    Metrics,
    ModelConfig,
    OptimiserConfig,
    Plan,
    PlannerConfig,
    PotentialConfig,
    Scenario,
    Tolerance,
    index,
    make_scenario,
    stack,
)

__all__ = [
    "DTT",
    "FSPS",
    "Limits",
    "Metrics",
    "ModelConfig",
    "OptimiserConfig",
    "Plan",
    "PlannerConfig",
    "PotentialConfig",
    "Scenario",
    "Tolerance",
    "baselines",
    "drive",
    "evaluate",
    "frenet",
    "index",
    "init",
    "make_scenario",
    "plan",
    "plan_batch",
    "potentials",
    "replan",
    "rollout",
    "scenarios",
    "stack",
]
