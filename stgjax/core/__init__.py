"""The planner core: everything needed to plan, score and drive, with no SUMO.

Modules, from the data up:

- ``types``: the data contracts (``Scenario``, ``Limits``, ``Plan``, ``Metrics``);
- ``config``: the frozen configurations (``PlannerConfig`` and its parts);
- ``frenet``, ``builders``, ``scenes``: the Frenet frame, scenarios from arrays,
  and a live world's scene each step;
- ``predict``: actor predictors over the horizon;
- ``safety``, ``behavior``: the safe distance, the lead, and Routine 1's windows;
- ``graph``, ``model``: the spatial-temporal graph and the STG network;
- ``potentials``, ``objective``: the paper's potentials and the optimised loss;
- ``start``, ``optimise``, ``planner``, ``replanning``, ``parallel``: the online optimisation,
  warm replans and batched planning;
- ``metrics``, ``checks``, ``validate``: scores, feasibility and host-side
  input checks;
- ``failsafe``, ``control``: the receding-horizon controller and its fail-safe;
- ``atomic``: atomic file writes; ``fields``: the configs' field checks.
"""

__all__ = [
    "atomic",
    "behavior",
    "builders",
    "checks",
    "config",
    "control",
    "failsafe",
    "fields",
    "frenet",
    "graph",
    "metrics",
    "model",
    "objective",
    "optimise",
    "parallel",
    "planner",
    "potentials",
    "predict",
    "replanning",
    "safety",
    "scenes",
    "start",
    "types",
    "validate",
]
