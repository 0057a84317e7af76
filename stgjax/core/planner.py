"""The online STG planner: the online optimisation, one scenario's plan.

What it minimises, the rollout of the network and its loss, is
``stgjax.core.objective``'s. ``plan`` optimises the network's weights for one
scenario with up to K optax steps inside one jit-compiled function (a
``while_loop`` that stops once the objective has converged) and returns the
best feasible iterate.
``plan_scenario`` is that function traceable; ``parallel.plan_batch`` runs it
over a batch and ``replay.drive`` in receding horizon.

"Online" means each scenario's plan is optimised for that scenario: the
weights start from the trained start (``stgjax.core.start``: networks fitted
offline to the same objective over many SUMO scenarios, the best of them on
this scenario) and the neutral plan of that network, or with
``start="random"`` from drawn weights as in the paper
(``optimise.attempt_start``; the starts' draws come from ``start_seed``,
not from the caller's key, which draws only the restarts),
and are fitted to that scenario's own rollout. Replanning warm-starts from
the previous weights (``replanning``).
"""

from __future__ import annotations

import functools
from typing import Any, Literal

import flax.struct
import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import checks, metrics, optimise
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Plan, Scenario

Mode = Literal["map", "vmap"]  # a batch per device: lax.map (CPU) or vmap (accelerators)


@flax.struct.dataclass
class Warm:
    """A warm start of ``plan_scenario`` (a pytree: one compiled program
    whether it is on or off).

    Attributes:
      params, opt_state: the previous plan's weights and Adam state.
      on: () bool, start from them (False: plan from scratch; the weights
        are then only shapes, e.g. ``warm_off``).
      iters: () int32, the warm attempt's optimiser steps (<= K).
    """

    params: Any
    opt_state: Any
    on: jax.Array
    iters: jax.Array


def plan_scenario(
    scenario: Scenario, cfg: PlannerConfig, key: jax.Array, warm: Warm | None = None
) -> Plan:
    """The planner for one scenario, traceable (no host checks; ``plan`` and
    ``parallel.plan_batch`` jit, map and shard it).

    Optimises from ``starts`` initialisations, and while no iterate is
    feasible from more, up to ``1 + restarts`` in all, keeping the best plan
    (feasible first, then the lower objective). Attempt 0 starts from the
    best trained network (``optimise.trained_start``; with ``start="random"`` from random
    weights, or with ``pull > 0`` from the neutral plan pulled toward the
    best MFP candidate's plan, ``optimise.pull_target``), attempt 1 from the neutral
    plan (``neutral``: the middle of every window, lane- and speed-keeping; of
    attempt 0's network with the trained start, so no draw enters),
    the others from random weights (``optimise.attempt_start``). The starts' random weights
    are drawn from ``cfg.optimiser.start_seed``, the restarts' from ``key``
    (``optimise.attempt_key``): a plan that a start makes feasible does not depend
    on ``key``.

    With ``warm`` on, a warm attempt (``warm.iters`` steps from its weights)
    comes first, and the attempts from scratch follow only when its plan is
    infeasible; ``Plan.attempts`` then counts those (0: the warm plan held).

    One loop holds the single copy of the optimisation (compile time); under
    ``lax.map`` a restart costs only the scenarios that need it.
    """
    o = cfg.optimiser

    def attempt(r, start0=None):
        params, opt_state = optimise.attempt_start(r, scenario, cfg, key, start0)
        pull = optimise.pull_target(r, scenario, cfg) if o.pull > 0 else None  # else no MFP
        start = params  # attempt 0's, for attempt 1 (optimise.attempt_start's ``first``)
        if warm is None:
            out = optimise.optimise(params, opt_state, scenario, cfg, pull=pull)
            return out.replace(attempts=r + 1), start
        hot = warm.on & (r < 0)
        params, opt_state = optimise.pick(hot, (warm.params, warm.opt_state), (params, opt_state))
        budget = jnp.where(hot, warm.iters, o.iters)
        out = optimise.optimise(params, opt_state, scenario, cfg, budget=budget, pull=pull)
        return out.replace(attempts=r + 1), start

    def needed(carry):
        r, plan, held, _ = carry
        more = (r < o.starts) | ((~plan.feasible) & (r <= max(o.restarts, o.starts - 1)))
        return (r < 0) | (more & ~held)

    def again(carry):
        r, plan, held, start0 = carry
        new, start = attempt(r, start0)
        kept = optimise.pick(
            metrics.better(new.feasible, new.objective, plan.feasible, plan.objective), new, plan
        )
        held |= (r < 0) & new.feasible  # the warm plan is feasible: no plan from scratch
        start0 = optimise.pick(r == 0, start, start0)
        return r + 1, kept.replace(steps=plan.steps + new.steps, attempts=r + 1), held, start0

    shapes, like = jax.eval_shape(attempt, jnp.int32(0))
    empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    inf = jnp.full((), jnp.inf, shapes.objective.dtype)  # float32, or float64 under x64
    empty = empty.replace(objective=inf, feasible=jnp.bool_(False))
    first = jnp.int32(0) if warm is None else jnp.where(warm.on, -1, 0).astype(jnp.int32)
    start = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), like)
    carry = (first, empty, jnp.bool_(False), start)
    _, plan, _, _ = jax.lax.while_loop(needed, again, carry)
    return optimise.polished(plan, scenario, cfg)


init_jit = jax.jit(optimise.init_params, static_argnames="cfg")


def per_device(cfg: PlannerConfig, mode: Mode = "map"):
    """The body every device runs: (batch, key data, numbers) -> Plan for the
    batch, ``plan_scenario`` under ``lax.map`` (``mode="map"``) or
    ``jax.vmap``. ``cfg`` is the static part; ``numbers`` (``per_scenario``)
    hold one value of every traced number per scenario."""

    def one(sc: Scenario, nums: dict, key: jax.Array) -> Plan:
        return plan_scenario(sc, cfg.with_numbers(nums), key)

    def run(batch: Scenario, data: jax.Array, numbers: dict) -> Plan:
        key = jax.random.wrap_key_data(data)
        if mode == "vmap":
            return jax.vmap(one, in_axes=(0, 0, None))(batch, numbers, key)
        return jax.lax.map(lambda xs: one(*xs, key), (batch, numbers))

    return run


def split(cfg: PlannerConfig) -> tuple[PlannerConfig, bool]:
    """(what to compile on, whether the numbers are traced).

    Plain Python numbers stay compile-time constants, as they always were:
    the program, and so every plan, is the same to the bit (the rollout
    amplifies any rounding difference). Once a number is an array (a sweep)
    or a tracer (a gradient), all numbers are traced and the program is
    compiled on ``cfg.static()``.
    """
    traced = any(
        isinstance(v, jax.Array | np.ndarray | jax.core.Tracer) for v in cfg.numbers().values()
    )
    return (cfg.static(), True) if traced else (cfg, False)


def per_scenario(cfg: PlannerConfig, n: int) -> dict[str, jax.Array]:
    """The numbers to pass ``per_device``: with traced numbers (``split``) each
    of ``cfg.numbers()`` broadcast to (n,) float32 (a scalar, or one value per
    scenario); otherwise none.

    Raises:
      ValueError: a number whose shape is neither () nor (n,).
    """
    if not split(cfg)[1]:
        return {}
    out = {}
    for name, value in cfg.numbers().items():
        x = jnp.asarray(value, jnp.float32)
        if x.shape not in ((), (n,)):
            raise ValueError(
                f"PlannerConfig number {name} has shape {x.shape}; give one value, or one "
                f"per scenario ({n},)"
            )
        out[name] = jnp.broadcast_to(x, (n,))
    return out


@functools.lru_cache(maxsize=32)
def single_device(static: PlannerConfig):
    return jax.jit(per_device(static, "map"))


def init(
    scenario: Scenario, cfg: PlannerConfig | None = None, key: jax.Array | None = None
) -> tuple[Any, Any]:
    """Initial network weights and optimiser state for ``scenario``'s padding."""
    cfg = PlannerConfig() if cfg is None else cfg
    checks.check_inputs(scenario, cfg, batched=False)
    return init_jit(scenario.replace(meta=()), cfg.static(), checks.default_key(key))


def plan(
    scenario: Scenario, cfg: PlannerConfig | None = None, key: jax.Array | None = None
) -> Plan:
    """Plans one scenario: init from ``key``, K optimiser steps, best feasible iterate.

    Jit-compiled once per (config, padding); a second scenario with the same
    padding reuses the compiled function. Callable inside the user's own jit.

    Args:
      scenario: one ``Scenario`` (no leading axis).
      cfg: the frozen ``PlannerConfig`` (default ``PlannerConfig()``).
      key: PRNG key of the restarts' weights (``fold_in(key, r)``; default
        ``key(0)``), which run only when no start is feasible: the starts
        draw theirs from ``cfg.optimiser.start_seed`` (``optimise.attempt_key``).

    Returns:
      ``Plan`` with positions (N+1, 2), velocities, attention (N, A), loss,
      loss_history (K,), feasible, and the weights for warm starts.

    Not reverse-differentiable (the starts, restarts and early stop are
    ``while_loop``s); differentiate through ``replan(..., differentiable=True)``.
    Numbers given as arrays or tracers (``config.NUMBERS``) are traced, so
    configs that differ only in those share one compiled function (``split``).
    """
    cfg = PlannerConfig() if cfg is None else cfg
    checks.check_inputs(scenario, cfg, batched=False)
    # the body of plan_batch's lax.map, so that plan() and plan_batch() agree to
    # the bit: Adam's normalised steps amplify float differences of two
    # differently compiled programs into different plans
    one = jax.tree.map(lambda x: x[None], scenario.replace(meta=()))
    out = single_device(split(cfg)[0])(one, checks.key_data(key), per_scenario(cfg, 1))
    return jax.tree.map(lambda x: x[0], out)
