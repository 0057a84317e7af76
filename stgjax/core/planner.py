"""The online STG planner: the online optimisation, one scenario's plan.

What it minimises, the rollout of the network and its loss, is
``stgjax.core.objective``'s. ``plan`` optimises the network's weights for one
scenario with up to K optax steps inside one jit-compiled function (a
``while_loop`` that stops once the objective has converged) and returns the
best feasible iterate.
``plan_scenario`` is that function traceable; ``parallel.plan_batch`` runs it
over a batch and ``closed_loop.drive`` in receding horizon.

"Online" means each scenario's plan is optimised for that scenario: the
weights start from the trained start (``stgjax.core.start``: networks fitted
offline to the same objective over many SUMO scenarios, the best of them on
this scenario) and the neutral plan, or with ``start="random"`` from drawn
weights as in the paper (``_start``; the starts' draws come from
``start_seed``, not from the caller's key, which draws only the restarts),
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
import optax

from stgjax.baselines import mfp
from stgjax.core import checks, metrics, objective, start
from stgjax.core.config import PlannerConfig
from stgjax.core.model import STGNet
from stgjax.core.types import Plan, Scenario

Mode = Literal["map", "vmap"]  # a batch per device: lax.map (CPU) or vmap (accelerators)


def optimiser(cfg: PlannerConfig, eps_root: float = 0.0) -> optax.GradientTransformation:
    """Adam on the clipped gradient; steps with a non-finite gradient are skipped.

    ``eps_root`` > 0 (``replan(differentiable=True)``) keeps Adam's square root
    away from 0, where its derivative is infinite, for gradients through the
    optimisation (optax's advice for meta-gradients)."""
    o = cfg.optimiser
    adam = optax.adam(o.learning_rate, eps_root=eps_root)
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(o.clip_norm), adam), 5)


def neutral(params: Any, on: jax.Array | bool) -> Any:
    """Zeroes the output layer (eq. 14) where ``on``: the softmax weights are
    then uniform, so every step takes the middle of its virtual-node windows
    (keep the lane's lateral speed, the middle of the reachable speeds)."""
    head = jax.tree.map(lambda x: jnp.where(on, jnp.zeros_like(x), x), params["params"]["mlp1"])
    return {**params, "params": {**params["params"], "mlp1": head}}


def _init(
    scenario: Scenario, cfg: PlannerConfig, key: jax.Array, centred: jax.Array | bool = False
) -> tuple[Any, Any]:
    variables = STGNet(cfg.model).init(key, *objective.first_graph(scenario, cfg))
    params = neutral({"params": variables["params"]}, centred)
    return params, optimiser(cfg).init(params)


def _attempt_key(r: jax.Array, cfg: PlannerConfig, key: jax.Array) -> jax.Array:
    """The key of attempt ``r``'s weights: ``fold_in(key(start_seed), r)`` for
    the starts (r < ``starts``), so that they are the same whatever the
    caller's key, and ``fold_in(key, r)`` for the restarts after them."""
    o = cfg.optimiser
    impl = jax.random.key_impl(key)
    seed = jax.random.key_data(jax.random.key(o.start_seed, impl=impl))
    data = jnp.where(r < o.starts, seed, jax.random.key_data(key))
    return jax.random.fold_in(jax.random.wrap_key_data(data, impl=impl), jnp.maximum(r, 0))


def _start(r: jax.Array, scenario: Scenario, cfg: PlannerConfig, key: jax.Array) -> tuple[Any, Any]:
    """The weights and Adam state attempt ``r`` starts from (``plan_scenario``):
    r = 0 the best trained start (``start="trained"``: ``_trained``), else the
    neutral plan with ``pull > 0`` (pulled toward MFP's, ``_optimise``), else
    random weights; r = 1 the neutral plan (``neutral``); r >= 2 random
    weights, all drawn from ``_attempt_key``. (r < 0, a warm attempt, takes
    r = 0's shapes.)"""
    o = cfg.optimiser
    trained = o.start == "trained"
    centred = (r == 1) | ((r == 0) & (o.pull > 0) & (not trained))
    params, _ = _init(scenario, cfg, _attempt_key(r, cfg, key), centred)
    if trained:
        params = jax.lax.cond(r == 0, lambda: _trained(scenario, cfg, params), lambda: params)
    return params, optimiser(cfg).init(params)


def _trained(scenario: Scenario, cfg: PlannerConfig, like: Any) -> Any:
    """The best of the M trained networks (``stgjax.core.start``) on ``scenario``:
    each rolled out once, feasible first, then the lower objective."""
    stacked = start.variables(cfg.optimiser.weights, cfg.model)
    stacked = jax.tree.map(lambda w, p: jnp.asarray(w, p.dtype), stacked, like)
    shifted, _ = objective.shift(scenario)

    def score(v):
        out = objective.rollout(v, shifted, cfg)
        return metrics.is_feasible(out.positions, shifted, cfg), out.loss

    ok, loss = jax.lax.map(score, stacked)
    best = jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, loss, jnp.inf)), jnp.argmin(loss))
    return jax.tree.map(lambda x: x[best], stacked)


def _pull_target(
    r: jax.Array, scenario: Scenario, cfg: PlannerConfig
) -> tuple[jax.Array, jax.Array]:
    """(weight (), target (N+1, 2) [m]) of attempt ``r``'s pull (``pull > 0``):
    for r = 0 the best MFP candidate's positions (``frenet``: feasible first,
    then the lowest U_total) in the planner's frame (``objective.shift``),
    else weight 0. A ``cond``, so that ``lax.map`` and the attempts'
    ``while_loop`` run MFP only for attempt 0 (under ``vmap`` every attempt
    pays for it)."""
    o = cfg.optimiser
    shifted, _ = objective.shift(scenario)
    none = jnp.zeros((scenario.actors.shape[-3], 2), shifted.ego.dtype)
    on = r == 0
    target = jax.lax.cond(
        on, lambda: mfp.best_candidate(shifted, cfg, o.pull_grid).positions, lambda: none
    )
    return jnp.where(on, o.pull, 0.0).astype(none.dtype), target


def better(
    feasible: jax.Array, loss: jax.Array, than_feasible: jax.Array, than_loss: jax.Array
) -> jax.Array:
    """() bool: feasibility first, then the lower loss (NaN never wins)."""
    return (feasible & ~than_feasible) | ((feasible == than_feasible) & (loss < than_loss))


def _pick(take_new: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``take_new`` else ``old``, leaf by leaf (same pytree structure)."""
    return jax.tree.map(lambda a, c: jnp.where(take_new, a, c), new, old)


@flax.struct.dataclass
class _Best:
    """The best iterate so far of one optimisation."""

    params: Any
    positions: jax.Array
    attention: jax.Array
    loss: jax.Array
    u_total: jax.Array
    feasible: jax.Array
    it: jax.Array


@jax.named_scope("optimise")
def _optimise(
    params: Any,
    opt_state: Any,
    scenario: Scenario,
    cfg: PlannerConfig,
    differentiable: bool = False,
    budget: jax.Array | int | None = None,
    pull: tuple[jax.Array, jax.Array] | None = None,
) -> Plan:
    """Up to K Adam steps from ``params``; keeps the best iterate (``better``).

    ``budget``: at most this many steps (a traced () int32 <= K; default K),
    so that a warm replan's few steps and a plan's K share one program.

    ``pull``: (weight (), target (N+1, 2) [m] in the planner's frame): the
    gradient steps also descend weight (1 - k / pull_steps) times the squared
    distance [m^2], summed over the horizon, between the rollout and
    ``target`` (a continuation: from the start toward the target, fading to
    the plain objective by step ``pull_steps``, which the early stop waits
    for when the weight is > 0). Iterates are kept, and the early stop
    judged, on the plain objective.

    Stops early once the best loss has improved by less than ``tol`` (relative)
    over the last ``patience`` steps, so under ``lax.map`` a converged
    scenario costs no more steps. ``differentiable``: exactly K steps in a
    ``fori_loop`` (a scan), which reverse-mode differentiation goes through;
    the early stop's ``while_loop`` does not.
    """
    shifted, s0 = objective.shift(scenario)
    tx = optimiser(cfg, eps_root=1e-12 if differentiable else 0.0)
    o = cfg.optimiser
    budget = o.iters if budget is None else budget

    weight, target = (0.0, None) if pull is None else pull
    pulled_for = jnp.where(weight > 0, o.pull_steps, 0)

    def evaluate(p, it, probes=None):
        out, sown = objective.rollout_sown(p, shifted, cfg, probes)
        feasible = metrics.is_feasible(out.positions, shifted, cfg)
        best = _Best(p, out.positions, out.attention, out.loss, out.u_total, feasible, it)
        if pull is None:
            return out.loss, (best, sown)
        fade = weight * jnp.maximum(0.0, 1.0 - it / o.pull_steps)
        return out.loss + fade * jnp.sum((out.positions - target) ** 2), (best, sown)

    def grad(p, it):
        if differentiable:  # plain autodiff: the deferred gradient's stop_gradient would
            # hide the weights' uses from a derivative through the optimisation
            return jax.value_and_grad(evaluate, has_aux=True)(p, it)
        return objective.value_and_grad(lambda p, pr: evaluate(p, it, pr), p, shifted, cfg)

    def keep(new: _Best, old: _Best) -> _Best:
        return _pick(better(new.feasible, new.loss, old.feasible, old.loss), new, old)

    def running(carry):
        it, _, _, _, _, anchor, since = carry
        return (it < budget) & ((since < o.patience) | (it < pulled_for))

    def step(carry):
        it, p, s, best, history, anchor, since = carry
        (_, (new, _)), grads = grad(p, it)
        best = keep(new, best)
        # converged: the best (feasible) loss moved less than tol in `patience` steps
        moved = best.feasible != anchor[1]
        moved |= best.loss < anchor[0] - o.tol * jnp.abs(anchor[0])
        anchor = _pick(moved, (best.loss, best.feasible), anchor)
        since = jnp.where(moved, 0, since + 1)
        updates, s = tx.update(grads, s, p)
        history = history.at[it].set(new.loss)
        return it + 1, optax.apply_updates(p, updates), s, best, history, anchor, since

    _, (worst, _) = jax.eval_shape(evaluate, params, jnp.int32(0))
    worst = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), worst)
    inf = jnp.full((), jnp.inf, worst.loss.dtype)  # float32, or float64 under x64
    worst = worst.replace(params=params, loss=inf, it=jnp.int32(-1))
    history = jnp.full((o.iters,), jnp.nan, worst.loss.dtype)
    anchor = (inf, jnp.bool_(False))
    carry = (jnp.int32(0), params, opt_state, worst, history, anchor, jnp.int32(0))
    if differentiable:
        carry = jax.lax.fori_loop(0, o.iters, lambda _, c: step(c), carry)
    else:
        carry = jax.lax.while_loop(running, step, carry)
    it, p, s, best, history, _, _ = carry
    best = keep(evaluate(p, it)[1][0], best)
    positions = best.positions.at[:, 0].add(s0)
    vel, acc, jerk = metrics.kinematics(positions, scenario, cfg.dt)
    return Plan(
        positions=positions,
        velocities=vel,
        accelerations=acc,
        jerk=jerk,
        # the attention back in the caller's slot order
        attention=best.attention[:, jnp.argsort(objective.actor_order(scenario))],
        loss=best.u_total,
        objective=best.loss,
        loss_history=history,
        feasible=best.feasible,
        best_iter=best.it,
        steps=it,
        params=best.params,
        opt_state=s,
        attempts=jnp.int32(1),
    )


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
    best trained network (``_trained``; with ``start="random"`` from random
    weights, or with ``pull > 0`` from the neutral plan pulled toward the
    best MFP candidate's plan, ``_pull_target``), attempt 1 from the neutral
    plan (``neutral``: the middle of every window, lane- and speed-keeping),
    the others from random weights (``_start``). The starts' random weights
    are drawn from ``cfg.optimiser.start_seed``, the restarts' from ``key``
    (``_attempt_key``): a plan that a start makes feasible does not depend
    on ``key``.

    With ``warm`` on, a warm attempt (``warm.iters`` steps from its weights)
    comes first, and the attempts from scratch follow only when its plan is
    infeasible; ``Plan.attempts`` then counts those (0: the warm plan held).

    One loop holds the single copy of the optimisation (compile time); under
    ``lax.map`` a restart costs only the scenarios that need it.
    """
    o = cfg.optimiser

    def attempt(r):
        params, opt_state = _start(r, scenario, cfg, key)
        pull = _pull_target(r, scenario, cfg) if o.pull > 0 else None  # else no MFP
        if warm is None:
            return _optimise(params, opt_state, scenario, cfg, pull=pull).replace(attempts=r + 1)
        hot = warm.on & (r < 0)
        params, opt_state = _pick(hot, (warm.params, warm.opt_state), (params, opt_state))
        budget = jnp.where(hot, warm.iters, o.iters)
        out = _optimise(params, opt_state, scenario, cfg, budget=budget, pull=pull)
        return out.replace(attempts=r + 1)

    def needed(carry):
        r, plan, held = carry
        more = (r < o.starts) | ((~plan.feasible) & (r <= max(o.restarts, o.starts - 1)))
        return (r < 0) | (more & ~held)

    def again(carry):
        r, plan, held = carry
        new = attempt(r)
        kept = _pick(better(new.feasible, new.objective, plan.feasible, plan.objective), new, plan)
        held |= (r < 0) & new.feasible  # the warm plan is feasible: no plan from scratch
        return r + 1, kept.replace(steps=plan.steps + new.steps, attempts=r + 1), held

    shapes = jax.eval_shape(attempt, jnp.int32(0))
    empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    inf = jnp.full((), jnp.inf, shapes.objective.dtype)  # float32, or float64 under x64
    empty = empty.replace(objective=inf, feasible=jnp.bool_(False))
    first = jnp.int32(0) if warm is None else jnp.where(warm.on, -1, 0).astype(jnp.int32)
    _, plan, _ = jax.lax.while_loop(needed, again, (first, empty, jnp.bool_(False)))
    return plan


_init_jit = jax.jit(_init, static_argnames="cfg")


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
def _single_device(static: PlannerConfig):
    return jax.jit(per_device(static, "map"))


def init(
    scenario: Scenario, cfg: PlannerConfig | None = None, key: jax.Array | None = None
) -> tuple[Any, Any]:
    """Initial network weights and optimiser state for ``scenario``'s padding."""
    cfg = PlannerConfig() if cfg is None else cfg
    checks.check_inputs(scenario, cfg, batched=False)
    return _init_jit(scenario.replace(meta=()), cfg.static(), checks.default_key(key))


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
        draw theirs from ``cfg.optimiser.start_seed`` (``_attempt_key``).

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
    out = _single_device(split(cfg)[0])(one, checks.key_data(key), per_scenario(cfg, 1))
    return jax.tree.map(lambda x: x[0], out)
