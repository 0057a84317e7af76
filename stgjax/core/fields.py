"""Checks of a config's fields on construction, each naming the field at
fault (``ValueError``: ``ModelConfig.width=0 must be > 0``). Values that are
tracers pass; they are checked where concrete.
"""

from __future__ import annotations

import numbers
from typing import Any

import jax
import numpy as np


def concrete(value: Any) -> np.ndarray | None:
    """``value`` as a numpy array, or None for a tracer (checked where concrete)."""
    if isinstance(value, jax.core.Tracer):
        return None
    return np.asarray(value, dtype=np.float64)


def integer(obj: Any, name: str, least: int, below: int | None = None) -> None:
    """Raises unless ``obj.name`` is an int (not a bool) in [least, below)."""
    value = getattr(obj, name)
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= least
    if not ok or (below is not None and value >= below):
        bound = f">= {least}" if below is None else f"in [{least}, {below})"
        raise ValueError(f"{type(obj).__name__}.{name}={value!r} must be an int {bound}")


def choice(obj: Any, name: str, options: tuple[str, ...]) -> None:
    """Raises unless ``obj.name`` is one of ``options``."""
    value = getattr(obj, name)
    if value not in options:
        use = " or ".join(map(repr, options))
        raise ValueError(f"{type(obj).__name__}.{name}={value!r}: use {use}")


def positive(obj: Any, name: str, minimum: float | None = None) -> None:
    value = getattr(obj, name)
    x = concrete(value)
    if x is None:
        return
    ok = np.all(np.isfinite(x)) and np.all(x >= minimum if minimum is not None else x > 0)
    if not ok:
        bound = f">= {minimum}" if minimum is not None else "> 0"
        raise ValueError(f"{type(obj).__name__}.{name}={value} must be {bound}")
