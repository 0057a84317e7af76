"""The online optimisation of one attempt: where it starts and how it steps.

``attempt_start`` gives attempt r's weights: the best trained network
(``trained_start``, from ``stgjax.core.start``), the neutral plan
(``neutral``, of that network or of random weights) or random weights
drawn from ``attempt_key``; ``optimise`` takes up to K Adam steps
(``optimiser``) from them, keeps the best iterate (``metrics.better``: feasible
first, then the lower objective), stops once the objective has converged
and, with ``PlannerConfig.smooth``, returns it smoothed (``smoothed``);
``polished`` refines the best attempt's plan in position space
(``stgjax.core.polish``).
``planner.plan_scenario`` runs the attempts.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from stgjax.baselines import mfp
from stgjax.core import metrics, objective, polish, potentials, start
from stgjax.core.config import PlannerConfig
from stgjax.core.model import STGNet
from stgjax.core.types import Plan, Scenario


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


def init_params(
    scenario: Scenario, cfg: PlannerConfig, key: jax.Array, centred: jax.Array | bool = False
) -> tuple[Any, Any]:
    variables = STGNet(cfg.model).init(key, *objective.first_graph(scenario, cfg))
    params = neutral({"params": variables["params"]}, centred)
    return params, optimiser(cfg).init(params)


def attempt_key(r: jax.Array, cfg: PlannerConfig, key: jax.Array) -> jax.Array:
    """The key of attempt ``r``'s weights: ``fold_in(key(start_seed), r)`` for
    the starts (r < ``starts``), so that they are the same whatever the
    caller's key, and ``fold_in(key, r)`` for the restarts after them."""
    o = cfg.optimiser
    impl = jax.random.key_impl(key)
    seed = jax.random.key_data(jax.random.key(o.start_seed, impl=impl))
    data = jnp.where(r < o.starts, seed, jax.random.key_data(key))
    return jax.random.fold_in(jax.random.wrap_key_data(data, impl=impl), jnp.maximum(r, 0))


def attempt_start(
    r: jax.Array, scenario: Scenario, cfg: PlannerConfig, key: jax.Array, first: Any = None
) -> tuple[Any, Any]:
    """The weights and Adam state attempt ``r`` starts from (``plan_scenario``):
    r = 0 the best trained start (``start="trained"``: ``trained_start``), else the
    neutral plan with ``pull > 0`` (pulled toward MFP's, ``optimise``), else
    random weights; r = 1 the neutral plan (``neutral``): with
    ``start="trained"`` of r = 0's network, so that no draw moves a default
    plan, else of random weights; r >= 2 random weights; the random weights
    all drawn from ``attempt_key``. (r < 0, a warm attempt, takes
    r = 0's shapes.)

    ``first``: attempt 0's weights when they are already made
    (``plan_scenario`` carries them), so that r = 1 does not roll the
    trained networks out again; None: made here."""
    o = cfg.optimiser
    trained = o.start == "trained"
    centred = (r == 1) | ((r == 0) & (o.pull > 0) & (not trained))
    params, _ = init_params(scenario, cfg, attempt_key(r, cfg, key), centred)
    if trained:  # r = 1: the neutral plan of the trained start's network, no draw
        again = r == 1 if first is None else False
        on = (r == 0) | again
        params = jax.lax.cond(on, lambda: trained_start(scenario, cfg, params), lambda: params)
        if first is not None:
            params = pick(r == 1, first, params)
        params = neutral(params, r == 1)
    return params, optimiser(cfg).init(params)


def trained_start(scenario: Scenario, cfg: PlannerConfig, like: Any) -> Any:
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


def pull_target(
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


def pick(take_new: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``take_new`` else ``old``, leaf by leaf (same pytree structure)."""
    return jax.tree.map(lambda a, c: jnp.where(take_new, a, c), new, old)


@flax.struct.dataclass
class Best:
    """The best iterate so far of one optimisation."""

    params: Any
    positions: jax.Array
    attention: jax.Array
    loss: jax.Array
    u_total: jax.Array
    feasible: jax.Array
    it: jax.Array


@jax.named_scope("optimise")
def optimise(
    params: Any,
    opt_state: Any,
    scenario: Scenario,
    cfg: PlannerConfig,
    differentiable: bool = False,
    budget: jax.Array | int | None = None,
    pull: tuple[jax.Array, jax.Array] | None = None,
) -> Plan:
    """Up to K Adam steps from ``params``; keeps the best iterate (``metrics.better``).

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
        best = Best(p, out.positions, out.attention, out.loss, out.u_total, feasible, it)
        if pull is None:
            return out.loss, (best, sown)
        fade = weight * jnp.maximum(0.0, 1.0 - it / o.pull_steps)
        return out.loss + fade * jnp.sum((out.positions - target) ** 2), (best, sown)

    def grad(p, it):
        if differentiable:  # plain autodiff: the deferred gradient's stop_gradient would
            # hide the weights' uses from a derivative through the optimisation
            return jax.value_and_grad(evaluate, has_aux=True)(p, it)
        return objective.value_and_grad(lambda p, pr: evaluate(p, it, pr), p, shifted, cfg)

    def keep(new: Best, old: Best) -> Best:
        return pick(metrics.better(new.feasible, new.loss, old.feasible, old.loss), new, old)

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
        anchor = pick(moved, (best.loss, best.feasible), anchor)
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
    best = smoothed(keep(evaluate(p, it)[1][0], best), shifted, cfg)
    return _as_plan(best, it, s, history, scenario, s0, cfg)


def polished(plan: Plan, scenario: Scenario, cfg: PlannerConfig) -> Plan:
    """``plan`` refined in position space (``polish.polish``, with
    ``optimiser.polish`` > 0) and smoothed again (``metrics.smoothed`` over
    ``polish.SMOOTH`` steps, with ``PlannerConfig.smooth`` > 0, where it
    stays feasible), where that is better (``metrics.better``: the
    refinement's objective, the objective plus ``optimiser.polish_comfort``
    on its jerk, against the plan's objective) and feasible in the
    scenario's own frame too (float32 rounding of s must not make a plan at
    a limit infeasible). ``planner.plan_scenario`` and ``replan`` call it
    once, on the plan of the best attempt.

    Not with a ``safety_margin`` (the closed loop's): the refinement's test
    is the plain feasibility test, and would spend the margin."""
    if not cfg.optimiser.polish or cfg.safety_margin:
        return plan
    shifted, s0 = objective.shift(scenario)
    positions, value, loss, u_total, ok = polish.polish(
        plan.positions.at[:, 0].add(-s0), shifted, cfg
    )
    positions, u_total = calmed(positions, ok, u_total, shifted, cfg, polish.SMOOTH)
    positions = positions.at[:, 0].add(s0)
    ok &= metrics.is_feasible(positions, scenario, cfg)
    take = metrics.better(ok, value, plan.feasible, plan.objective)
    vel, acc, jerk = metrics.kinematics(positions, scenario, cfg.dt)
    new = plan.replace(
        positions=positions, velocities=vel, accelerations=acc, jerk=jerk, loss=u_total,
        objective=loss, feasible=ok,
    )  # fmt: skip
    return pick(take, new, plan)


def calmed(
    positions: jax.Array, feasible: jax.Array, u_total: jax.Array, scenario: Scenario,
    cfg: PlannerConfig, steps: int,
) -> tuple[jax.Array, jax.Array]:  # fmt: skip
    """(positions (N+1, 2), U_total ()) of a plan smoothed over ``steps``
    (``metrics.smoothed``, with ``cfg.smooth`` > 0) where it is feasible and
    stays so; else the plan's own."""
    if not cfg.smooth:
        return positions, u_total
    calm = metrics.smoothed(positions, scenario, cfg.dt, steps)
    ok = feasible & metrics.is_feasible(calm, scenario, cfg)
    return (
        jnp.where(ok, calm, positions),
        jnp.where(ok, potentials.u_total(calm, scenario, cfg), u_total),
    )


def smoothed(best: Best, scenario: Scenario, cfg: PlannerConfig) -> Best:
    """``best`` smoothed over ``cfg.smooth`` steps (``calmed``); its
    objective stays the rollout's."""
    positions, u_total = calmed(
        best.positions, best.feasible, best.u_total, scenario, cfg, cfg.smooth
    )
    return best.replace(positions=positions, u_total=u_total)


def _as_plan(
    best: Best, steps: jax.Array, opt_state: Any, history: jax.Array, scenario: Scenario,
    s0: jax.Array, cfg: PlannerConfig,
) -> Plan:  # fmt: skip
    """The ``Plan`` of the best iterate, back in the scenario's frame (``s0``)."""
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
        steps=steps,
        params=best.params,
        opt_state=opt_state,
        attempts=jnp.int32(1),
    )
