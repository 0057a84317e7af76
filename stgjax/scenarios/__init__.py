"""Real SUMO scenarios: driving through traffic (paper §IV-A) on any SUMO network
(``traffic``), and the merging and exit tasks (``merge()``, ``exit_ramp()``).

Modules: ``generate`` (``traffic``: generation in SUMO processes), ``tasks`` (the scripted
FSPS tasks), ``simulate`` (one libsumo run per process), ``networks`` (SUMO
networks built with netconvert), ``convert`` (recordings -> Frenet
``Scenario``), ``cache`` (versioned, atomic, checked cache files) and
``describe`` (``inspect``: what the cache holds).
"""

from stgjax import extras

extras.need("sumo", "stgjax.scenarios (SUMO scenarios)")

from stgjax.scenarios import networks
from stgjax.scenarios.cache import CACHE_VERSION, cache_dir
from stgjax.scenarios.describe import inspect
from stgjax.scenarios.generate import CHUNK, DENSITIES, traffic
from stgjax.scenarios.tasks import exit_ramp, merge

__all__ = [
    "CACHE_VERSION",
    "CHUNK",
    "DENSITIES",
    "cache_dir",
    "exit_ramp",
    "inspect",
    "merge",
    "networks",
    "traffic",
]
