"""stgjax: a JAX-native online Spatial-Temporal Graph trajectory planner.

Public API (re-exports only)::

    cfg = stgjax.PlannerConfig()
    plan = stgjax.plan(scenario, cfg, jax.random.key(0))
    plans = stgjax.plan_batch(batch, cfg, jax.random.key(0))
    m = stgjax.evaluate(plan.positions, scenario, cfg)

    # closed loop in your own simulator: a template of the road, a scene each step
    ctrl = stgjax.Controller("STG")            # stgjax.closed_loop_config() by default
    template = stgjax.road(lane_centers=(-4.0, 0.0, 4.0), lane_width=4.0)
    state, command = ctrl.step(ctrl.init(0), stgjax.scene_at(template, ego, accel, sd, speed))
"""

from stgjax import (
    baselines,
    builders,
    closed_loop,
    control,
    frenet,
    objective,
    parallel,
    planner,
    potentials,
    predict,
    runs,
    safety,
    scenarios,
)
from stgjax.builders import index, make_scenario, road, scene_at, stack
from stgjax.closed_loop import drive
from stgjax.config import ModelConfig, OptimiserConfig, PlannerConfig, PotentialConfig, Tolerance
from stgjax.control import Command, Controller, closed_loop_config
from stgjax.metrics import evaluate
from stgjax.objective import rollout
from stgjax.parallel import plan_batch
from stgjax.planner import init, plan
from stgjax.replanning import plan_warm, replan
from stgjax.types import DTT, FSPS, Limits, Metrics, Plan, Scenario, Task

__all__ = [
    "Command",
    "Controller",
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
    "builders",
    "closed_loop",
    "closed_loop_config",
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
    "predict",
    "replan",
    "road",
    "rollout",
    "runs",
    "safety",
    "scenarios",
    "scene_at",
    "stack",
]
