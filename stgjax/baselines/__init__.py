"""Baseline planners scored against STG with the same metrics."""

from stgjax.baselines.frenet import MFPConfig, MFPPlan, frenet_plan, frenet_plan_batch

__all__ = ["MFPConfig", "MFPPlan", "frenet_plan", "frenet_plan_batch"]
