"""Batched planning: one jit-compiled call over a batch of scenarios, split over
the local devices (``shard_map``) or over the devices of every
``jax.distributed`` process.

Each device runs ``planner.per_device``: ``planner.plan_scenario`` under
``lax.map`` (CPU) or ``vmap`` (accelerators). ``prepare`` exposes the compiled
function and its arguments so that compile time can be measured apart.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from stgjax.core import checks, planner
from stgjax.core.config import PlannerConfig
from stgjax.core.planner import Mode
from stgjax.core.types import Plan, Scenario


@functools.lru_cache(maxsize=32)
def batched(cfg: PlannerConfig, devices: tuple, mode: Mode):
    """The jitted batch planner on ``devices`` (a 1-D mesh):
    (batch, key data, per-scenario numbers) -> Plan; ``cfg`` is static."""

    per_shard = planner.per_device(cfg, mode)
    if len(devices) == 1:
        return jax.jit(per_shard)
    mesh = Mesh(np.asarray(devices), ("batch",))
    spec = PartitionSpec("batch")
    return jax.jit(
        jax.shard_map(
            per_shard,
            mesh=mesh,
            in_specs=(spec, PartitionSpec(), spec),
            out_specs=spec,
            check_vma=False,
        )
    )


def plan_batch(
    scenarios: Scenario,
    cfg: PlannerConfig | None = None,
    key: jax.Array | None = None,
    *,
    devices: int | None = None,
    mode: Mode = "map",
) -> Plan:
    """Plans a batch of scenarios (leading axis n) in one jit-compiled call.

    Every scenario starts from the same initial weights (those of
    ``cfg.optimiser.start_seed``; ``key`` draws the restarts), so the result
    equals a loop of ``plan(scenarios[i], cfg, key)``. The batch is split
    over ``devices`` local devices (default: all) with ``shard_map``;
    each device runs its share with ``lax.map`` (``mode="map"``, fastest on
    CPU) or ``jax.vmap`` (``mode="vmap"``, better on accelerators).

    Under ``jax.distributed`` (after ``jax.distributed.initialize``; on CPU
    with ``jax_cpu_collectives_implementation="gloo"``) every process calls
    it with the same batch, the batch is split over the devices of all
    processes, and every process gets the whole result.

    A sweep in one call: the config's numbers (``config.NUMBERS``: potential
    constants, tolerances, learning rate, comfort, path and lane weights) may hold
    one value per scenario, e.g. ``cfg.with_numbers({"potential.b1": b1})``
    with ``b1`` an array of shape (n,); once a number is an array all of them
    are traced, and configs that differ only in numbers share one compiled
    function (``planner.split``).

    Returns:
      ``Plan`` with a leading axis n on every leaf.
    """
    cfg = PlannerConfig() if cfg is None else cfg
    if mode not in ("map", "vmap"):
        raise ValueError(f"mode={mode!r}: use 'map' or 'vmap'")
    checks.check_inputs(scenarios, cfg, batched=True)
    if scenarios.ego.shape[0] == 0:
        raise ValueError("plan_batch got an empty batch (scenarios.ego.shape[0] == 0)")
    fn, args, finish = prepare(scenarios, cfg, key, devices, mode)
    return finish(fn(*args))


def prepare(
    scenarios: Scenario, cfg: PlannerConfig, key: jax.Array | None, devices: int | None, mode: Mode
) -> tuple[Any, tuple, Any]:
    """``plan_batch`` in parts, unchecked: ``(fn, args, finish)`` with
    ``finish(fn(*args))`` the Plan, so that callers can time
    ``fn.lower(*args).compile()`` apart (``python -m stgjax.bench`` does).

    One process: the batch padded to a multiple of the devices used. Under
    ``jax.distributed``: every process's devices; each process places its
    own devices' shards of the (same) full batch, and ``finish`` gathers the
    whole result onto every process.
    """
    n = scenarios.ego.shape[0]
    batch = scenarios.replace(meta=())
    data = checks.key_data(key)
    numbers = planner.per_scenario(cfg, n)
    static = planner.split(cfg)[0]
    if jax.process_count() == 1:
        local = jax.local_devices()
        n_dev = len(local) if devices is None else devices
        if not 1 <= n_dev <= len(local):
            raise ValueError(f"devices={devices}: this host has {len(local)} local devices")
        n_dev = min(n_dev, n)
        fn = batched(static, tuple(local[:n_dev]), mode)
        args = (pad(batch, n, n_dev), data, pad(numbers, n, n_dev))
        return fn, args, lambda out: jax.tree.map(lambda x: x[:n], out)
    if devices is not None:
        raise ValueError(
            f"devices={devices} selects local devices of one process; under "
            "jax.distributed every device of every process is used: leave it None"
        )
    every = tuple(jax.devices())  # every process's, in the same order everywhere
    mesh = Mesh(np.asarray(every), ("batch",))
    host = jax.tree.map(np.asarray, pad(batch, n, len(every)))
    host_numbers = jax.tree.map(np.asarray, pad(numbers, n, len(every)))

    def place(x: np.ndarray, spec: PartitionSpec) -> jax.Array:
        return jax.make_array_from_callback(x.shape, NamedSharding(mesh, spec), lambda i: x[i])

    args = (
        jax.tree.map(lambda x: place(x, PartitionSpec("batch")), host),
        place(np.asarray(data), PartitionSpec()),
        jax.tree.map(lambda x: place(x, PartitionSpec("batch")), host_numbers),
    )

    def finish(out: Plan) -> Plan:
        out = multihost_utils.process_allgather(out, tiled=True)
        return jax.tree.map(lambda x: jnp.asarray(x[:n]), out)

    return batched(static, every, mode), args, finish


def pad(batch: Any, n: int, n_dev: int) -> Any:
    """Repeats the last entry of every leaf so that ``n_dev`` divides the batch."""
    pad = (-n) % n_dev
    if not pad:
        return batch
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), batch)
