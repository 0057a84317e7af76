"""stgjax: a JAX-native online Spatial-Temporal Graph trajectory planner.

Public API (re-exports only)::

    cfg = stgjax.PlannerConfig()
    plan = stgjax.plan(scenario, cfg, jax.random.key(0))
    plans = stgjax.plan_batch(batch, cfg, jax.random.key(0))
    m = stgjax.evaluate(plan.positions, scenario, cfg)
"""

from stgjax import (
    baselines,
    closed_loop,
    control,
    frenet,
    objective,
    parallel,
    planner,
    potentials,
    scenarios,
)
from stgjax.builders import index, make_scenario, stack
from stgjax.closed_loop import drive
from stgjax.config import ModelConfig, OptimiserConfig, PlannerConfig, PotentialConfig, Tolerance
from stgjax.metrics import evaluate
from stgjax.objective import rollout
from stgjax.parallel import plan_batch
from stgjax.planner import init, plan
from stgjax.replanning import plan_warm, replan
from stgjax.types import DTT, FSPS, Limits, Metrics, Plan, Scenario, Task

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
    "Task",
    "Tolerance",
    "baselines",
    "closed_loop",
    "control",
    "drive",
    "evaluate",
    "frenet",
    "index",
    "init",
    "make_scenario",
    "objective",
    "parallel",
    "plan",
    "plan_warm",
    "plan_batch",
    "planner",
    "potentials",
    "replan",
    "rollout",
    "scenarios",
    "stack",
]
