"""What each optional part of stgjax needs beyond the core, and one clear
error when it is missing (``need``).

The core (``stgjax``, ``stgjax.core``, ``stgjax.baselines``,
``stgjax.worlds.replay``) needs jax, flax, optax, jraph and numpy only. The
extras of ``pyproject.toml``:

- ``sumo``: SUMO scenarios (``stgjax.scenarios``), the bench
  (``python -m stgjax.bench``), the SUMO closed loop and training the start;
- ``highway``: the closed loop in highway-env;
- ``plot``: figures (``stgjax.viz``);
- ``commonroad``: CommonRoad scenarios and CommonRoad's checks
  (``stgjax.commonroad``).
"""

from __future__ import annotations

import importlib

EXTRAS = {
    "sumo": ("libsumo", "sumolib", "matplotlib", "tqdm", "scipy"),
    "highway": ("highway_env", "matplotlib", "scipy"),
    "plot": ("matplotlib",),
    "commonroad": ("commonroad", "commonroad_dc", "matplotlib"),
}


def need(extra: str, what: str) -> None:
    """Raises ImportError, naming ``what`` needs, the missing package and the
    pip command, unless every package of ``extra`` imports."""
    for package in EXTRAS[extra]:
        try:
            importlib.import_module(package)
        except ImportError as err:
            raise ImportError(
                f'{what} needs the "{extra}" extra ({package} is missing): '
                f'pip install -e ".[{extra}]" in a clone, or pip install "stgjax[{extra}]"'
            ) from err
