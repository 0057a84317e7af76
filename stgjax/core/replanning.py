"""Replanning: warm starts from a previous plan's weights, in receding horizon.

``replan`` continues one optimisation from the previous weights and Adam
state (differentiable with ``differentiable=True``); ``plan_warm`` is the
receding-horizon decision in one compiled program: a warm replan, and a plan
from scratch when the warm plan is infeasible (``control.Controller`` runs
it). ``check_warm_start`` names a warm start that does not fit the config.

Not for: the optimisation itself (``planner``).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from stgjax.core import checks
from stgjax.core.config import PlannerConfig
from stgjax.core.optimise import init_params, optimise, polished
from stgjax.core.planner import Warm, plan_scenario, split
from stgjax.core.types import Plan, Scenario


def _optimise_numbers(params, opt_state, scenario, numbers, cfg, differentiable):
    cfg = cfg.with_numbers(numbers)
    plan = optimise(params, opt_state, scenario, cfg, differentiable)
    # a derivative through the plan is the network's: no refinement after it
    return plan if differentiable else polished(plan, scenario, cfg)


optimise_jit = jax.jit(_optimise_numbers, static_argnames=("cfg", "differentiable"))


def _shapes(tree: Any) -> Any:
    return jax.tree.map(lambda x: tuple(jnp.shape(x)), tree)


_WARM_START_SHAPES: dict = {}


def _warm_start_shapes(static: PlannerConfig, layout: tuple, scene: Scenario) -> Any:
    """The (params, opt_state) shapes ``init`` makes, once per config and padding."""
    if (static, layout) not in _WARM_START_SHAPES:
        _WARM_START_SHAPES[static, layout] = jax.eval_shape(
            lambda sc, k: init_params(sc, static, k), scene, jax.random.key(0)
        )
    return _WARM_START_SHAPES[static, layout]


def check_warm_start(scenario: Scenario, cfg: PlannerConfig, params: Any, opt_state: Any) -> None:
    """Names a warm start that does not fit ``cfg``: weights of another
    ``ModelConfig``, weights and optimiser state swapped, or None.

    The weights do not depend on the padding (the network's weights are per
    node and edge type, not per actor slot), so weights fitted on a scenario
    padded to another ``max_actors`` are a valid start.
    """
    scene = scenario.replace(meta=())
    layout = tuple(jnp.shape(x) for x in jax.tree.leaves(scene))
    want_params, want_state = _warm_start_shapes(cfg.static(), layout, scene)
    for name, got, want in (("params", params, want_params), ("opt_state", opt_state, want_state)):
        if got is None:
            raise ValueError(
                f"replan: {name} is None; pass the previous plan's .params and .opt_state "
                "(or stgjax.init(scenario, cfg) for a first plan)"
            )
        if jax.tree.structure(got) != jax.tree.structure(want):
            swapped = jax.tree.structure(got) == jax.tree.structure(
                want_state if name == "params" else want_params
            )
            hint = (
                "params and opt_state are swapped: replan(scenario, cfg, plan.params, "
                "plan.opt_state)"
                if swapped
                else f"it was not made for this config's {type(cfg.model).__name__}"
            )
            raise ValueError(f"replan: {name} does not have the planner's structure: {hint}")
        if _shapes(got) != _shapes(want):
            raise ValueError(
                f"replan: {name} has other shapes than cfg.model={cfg.model} makes: the weights "
                "come from another ModelConfig; replan with the config they were planned with"
            )


def replan(
    scenario: Scenario,
    cfg: PlannerConfig,
    params: Any,
    opt_state: Any,
    *,
    differentiable: bool = False,
) -> Plan:
    """Warm-started plan: continues from previous weights and optimiser state.

    For receding-horizon replanning; use a config with few optimiser steps
    (``cfg.replace(iters=5)``) for an online budget.

    ``differentiable=True`` takes exactly K steps (no early stop), so that
    ``jax.grad`` of a plan metric with respect to the config's numbers (say
    ``potential.b1``, passed as a tracer), the scenario or the weights goes
    through it. ``plan`` is not reverse-differentiable: its restarts and
    early stop are ``while_loop``s.
    """
    checks.check_inputs(scenario, cfg, batched=False)
    check_warm_start(scenario, cfg, params, opt_state)
    static, traced = split(cfg)
    numbers = cfg.numbers() if traced else {}
    return optimise_jit(
        params, opt_state, scenario.replace(meta=()), numbers, static, differentiable
    )


@functools.lru_cache(maxsize=32)
def warm_program(static: PlannerConfig):
    def one(scenario, data, numbers, warm):
        cfg = static.with_numbers(numbers) if numbers else static
        return plan_scenario(scenario, cfg, jax.random.wrap_key_data(data), warm)

    return jax.jit(one)


def warm_off(scenario: Scenario, cfg: PlannerConfig) -> Warm:
    """A ``Warm`` that is off: zero weights of the shapes ``init`` makes."""
    scene = scenario.replace(meta=())
    layout = tuple(jnp.shape(x) for x in jax.tree.leaves(scene))
    params, opt_state = jax.tree.map(
        lambda x: jnp.zeros(x.shape, x.dtype), _warm_start_shapes(cfg.static(), layout, scene)
    )
    return Warm(params, opt_state, jnp.bool_(False), jnp.int32(0))


def plan_warm(
    scenario: Scenario,
    cfg: PlannerConfig,
    key: jax.Array | None = None,
    params: Any = None,
    opt_state: Any = None,
    iters: int | None = None,
) -> Plan:
    """A receding-horizon plan in one compiled program: ``iters`` optimiser
    steps warm from ``params`` and ``opt_state`` (``replan``), and a plan from
    scratch with ``key`` (``plan``'s attempts, all K steps) when that warm
    plan is infeasible or there is no warm start (``params`` None).

    The warm attempt's step count is traced, so every call with one config
    and padding runs one compiled function, warm or cold (``cfg.replace(
    iters=5)`` for ``replan`` compiles a second). ``Plan.attempts`` counts
    the attempts from scratch: 0 when the warm plan was feasible.

    Raises:
      ValueError: ``iters`` outside 1..K, or a warm start that does not fit
        ``cfg`` (``check_warm_start``).
    """
    checks.check_inputs(scenario, cfg, batched=False)
    k = cfg.optimiser.iters
    iters = k if iters is None else iters
    if isinstance(iters, bool) or not isinstance(iters, int) or not 1 <= iters <= k:
        raise ValueError(
            f"plan_warm: iters={iters!r} must be an int in 1..{k} (cfg.optimiser.iters)"
        )
    if params is None:
        warm = warm_off(scenario, cfg)
    else:
        check_warm_start(scenario, cfg, params, opt_state)
        warm = Warm(params, opt_state, jnp.bool_(True), jnp.int32(iters))
    static, traced = split(cfg)
    numbers = cfg.numbers() if traced else {}
    run = warm_program(static)
    return run(scenario.replace(meta=()), checks.key_data(key), numbers, warm)
