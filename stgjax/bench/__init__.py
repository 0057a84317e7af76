"""Benchmarks and their reports (the ``sumo`` extra; ``highway`` for highway-env).

- ``python -m stgjax.bench``: Table II on SUMO scenarios (``table``, with
  ``plan``: how it plans and times, ``report``: its tables and figures);
- ``python -m stgjax.bench.sumo``: the closed loop in SUMO (``sumo``);
- ``python -m stgjax.bench.highway``: the closed loop in highway-env (``highway``);
- ``cli``: the command-line convention they share; ``loop_report``: the
  closed-loop reports; ``stats``: bootstrap intervals and paired tests.
"""

__all__ = ["cli", "highway", "loop_report", "plan", "report", "stats", "sumo", "table"]
