"""The amortised start: network weights trained offline on the planner's own
objective across many SUMO scenarios (``python -m stgjax.train``) and shipped
with the package as the online optimisation's default start.

The paper optimises a freshly drawn network for every scenario, so a plan
depends on the draw and needs many steps. One set of weights fitted to the
same unsupervised loss (``objective.rollout``'s, no labels) over many
scenarios is already a good plan for a new one: the online steps then only
refine it, and the start is the same for every call.

A file holds M networks (their variables stacked on a leading axis),
trained together as multiple choice (``stgjax.train``: each scenario's loss
is that of its best network), so that they learn different manoeuvres; the
planner rolls each out once and refines the best (``optimise.attempt_start``).

The network's parameters depend on ``ModelConfig`` alone (actors are
sum-pooled, the virtual nodes are ``n_virtual`` per direction), not on a
scenario's padding, so one file serves every padding of its model.

File format: flax's msgpack of ``{"format": FORMAT, "model": {ModelConfig
field: value}, "info": {...}, "variables": {"params": ...}}``, every array
with the leading axis M.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from stgjax.core import atomic
from stgjax.core.config import ModelConfig

SHIPPED = Path(__file__).parent / "weights" / "start.msgpack"
FORMAT = 1
# fields that change the parameters' meaning; "attention" picks one of two
# kernels computing the same function on the same parameters
MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(ModelConfig) if f.name != "attention")


class WeightsError(ValueError):
    """A weights file that does not fit the planner's ``ModelConfig``, or is not one."""


def _model_dict(model: ModelConfig) -> dict[str, Any]:
    return {name: getattr(model, name) for name in MODEL_FIELDS}


def save(path: str | Path, variables: Any, model: ModelConfig, info: dict | None = None) -> Path:
    """Writes ``variables`` (``{"params": ...}``, each array (M, ...): M
    networks of ``model``) to ``path`` atomically, with ``info`` (how they
    were trained)."""
    host = jax.tree.map(np.asarray, variables)
    blob = {"format": FORMAT, "model": _model_dict(model), "info": info or {}, "variables": host}
    return atomic.write_bytes(path, flax.serialization.msgpack_serialize(blob))


def read(path: str | Path) -> dict[str, Any]:
    """The whole file: format, model, info and variables.

    Raises:
      WeightsError: a missing file, or one that is not a weights file.
    """
    path = Path(path)
    try:
        blob = flax.serialization.msgpack_restore(path.read_bytes())
    except FileNotFoundError:
        raise WeightsError(
            f"OptimiserConfig.weights: no weights file {path}; train one with "
            "`python -m stgjax.train --out FILE`, or use start='random'"
        ) from None
    except Exception as e:  # truncated or not msgpack
        raise WeightsError(f"OptimiserConfig.weights: {path} is not a weights file ({e})") from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(
            f"OptimiserConfig.weights: {path} is not a stgjax weights file of format {FORMAT}"
        )
    return blob


def load(path: str | Path, model: ModelConfig) -> Any:
    """The variables (``{"params": ...}``, numpy arrays (M, ...)) in ``path``,
    checked against ``model``.

    Raises:
      WeightsError: the file's network is another ``ModelConfig`` (names each
        field that differs and the fix), or the file is missing or not one.
    """
    blob = read(path)
    saved, want = blob["model"], _model_dict(model)
    differ = [
        f"{k}={saved.get(k)!r} (planner: {want[k]!r})" for k in want if saved.get(k) != want[k]
    ]
    if differ:
        raise WeightsError(
            f"OptimiserConfig.weights: {path} holds a network of another ModelConfig: "
            f"{', '.join(differ)}; plan with that ModelConfig, train weights for this one "
            "(`python -m stgjax.train`), or use start='random'"
        )
    return blob["variables"]


@functools.lru_cache(maxsize=8)
def _cached(path: str, model: ModelConfig) -> Any:
    return load(path, model)


def variables(path: str | Path | None, model: ModelConfig) -> Any:
    """The start's variables for ``model``: from ``path``, or the shipped file
    when None; read once per (path, model)."""
    return _cached(str(SHIPPED if path is None else Path(path)), model)
