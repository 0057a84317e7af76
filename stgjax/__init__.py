"""stgjax: a JAX-native online Spatial-Temporal Graph trajectory planner.

The public API (re-exports of ``stgjax.core`` and ``stgjax.worlds.replay``)::

    cfg = stgjax.PlannerConfig()
    plan = stgjax.plan(scenario, cfg, jax.random.key(0))
    plans = stgjax.plan_batch(batch, cfg, jax.random.key(0))
    m = stgjax.evaluate(plan.positions, scenario, cfg)

    # closed loop in your own simulator: a template of the road, a scene each step
    ctrl = stgjax.Controller("STG")            # stgjax.closed_loop_config() by default
    template = stgjax.road(lane_centers=(-4.0, 0.0, 4.0), lane_width=4.0)
    state, command = ctrl.step(ctrl.init(0), stgjax.scene_at(template, ego, accel, sd, speed))

Subpackages: ``core`` (the planner, no SUMO), ``baselines`` (MFP), ``worlds``
(the closed loop's worlds: a recording's replay, SUMO, highway-env),
``scenarios`` (SUMO traffic scenarios; the ``sumo`` extra) and ``bench``
(``python -m stgjax.bench`` and the closed-loop benchmarks).
"""

from stgjax.core.builders import index, make_scenario, stack
from stgjax.core.config import (
    ModelConfig,
    OptimiserConfig,
    PlannerConfig,
    PotentialConfig,
    Tolerance,
)
from stgjax.core.control import Command, Controller, closed_loop_config
from stgjax.core.metrics import evaluate
from stgjax.core.objective import rollout
from stgjax.core.parallel import plan_batch
from stgjax.core.planner import init, plan
from stgjax.core.replanning import plan_warm, replan
from stgjax.core.scenes import road, scene_at
from stgjax.core.types import DTT, FSPS, Limits, Metrics, Plan, Scenario, Task
from stgjax.worlds.replay import drive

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
    "closed_loop_config",
    "drive",
    "evaluate",
    "index",
    "init",
    "make_scenario",
    "plan",
    "plan_warm",
    "plan_batch",
    "replan",
    "road",
    "rollout",
    "scene_at",
    "stack",
]
