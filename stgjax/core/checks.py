"""Host-side checks of a planner call, before anything is traced
(``check_inputs``), and the PRNG keys the planner takes (``default_key``,
``key_data``).
"""

from __future__ import annotations

import jax
import numpy as np

from stgjax.core import start
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario


def check_inputs(scenario: Scenario, cfg: PlannerConfig, batched: bool) -> None:
    """Host-side checks of a planner call, before anything is traced: the
    config's type, the scenario's type, horizon, batch axis and (for concrete
    arrays) ``Scenario.validate()``.

    Raises:
      ValueError: naming the field at fault and the fix.
    """
    _check_config(cfg)
    _check_scenario(scenario, cfg, batched)


def _check_config(cfg: PlannerConfig) -> None:
    if not isinstance(cfg, PlannerConfig):
        raise ValueError(f"cfg must be a stgjax.PlannerConfig, got {type(cfg).__name__}")
    if cfg.optimiser.start == "trained":  # a missing or mismatched file, named before jit
        start.variables(cfg.optimiser.weights, cfg.model)


def _check_scenario(scenario: Scenario, cfg: PlannerConfig, batched: bool) -> None:
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a stgjax.Scenario, got {type(scenario).__name__}")
    if scenario.horizon != cfg.horizon:
        raise ValueError(
            f"scenario covers {scenario.horizon} steps but PlannerConfig.horizon="
            f"{cfg.horizon}: record the scenario for the config's horizon"
        )
    if (scenario.ego.ndim == 2) != batched:
        want = "a batch (leading axis)" if batched else "one scenario (no leading axis)"
        raise ValueError(f"scenario.ego has shape {scenario.ego.shape}; expected {want}")
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(scenario)):
        scenario.validate()
        dt = np.asarray(scenario.dt)
        if not np.allclose(dt, cfg.dt, rtol=1e-6):
            raise ValueError(
                f"Scenario.dt={dt.ravel()[0]:g} s but PlannerConfig.dt={cfg.dt:g} s: plan with "
                "PlannerConfig(dt=scenario.dt) or record the scenario at the config's step"
            )


def default_key(key: jax.Array | int | None) -> jax.Array:
    """``key``; ``jax.random.key(key)`` for an int seed in [0, 2**32);
    ``jax.random.key(0)`` when None."""
    if key is None:
        return jax.random.key(0)
    if isinstance(key, bool) or (isinstance(key, int | np.integer) and not 0 <= key < 2**32):
        raise ValueError(f"key={key!r}: pass a jax.random.key(...) or an int seed in [0, 2**32)")
    if isinstance(key, int | np.integer):
        return jax.random.key(int(key))
    if not hasattr(key, "dtype"):
        raise ValueError(
            f"key={key!r} ({type(key).__name__}): pass a jax.random.key(...) or an int seed"
        )
    return key


def key_data(key: jax.Array | None) -> jax.Array:
    """uint32 data of a typed or legacy key (what ``per_device`` takes: plain
    arrays can be placed on every device of every process)."""
    key = default_key(key)
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    return jax.random.key_data(key) if typed else key
