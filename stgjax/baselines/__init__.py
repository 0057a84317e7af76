"""Baseline planners scored against STG with the same metrics."""

from stgjax.baselines.mfp import MFPConfig, MFPPlan, mfp_plan, mfp_plan_batch

__all__ = ["MFPConfig", "MFPPlan", "mfp_plan", "mfp_plan_batch"]
