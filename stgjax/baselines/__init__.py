"""Baseline planners scored against STG."""
