"""The online STG planner: rollout, online optimisation, single and batched plans.

``rollout`` unrolls the network over the horizon with ``lax.scan`` (behavioural
layer -> virtual nodes -> graph -> network -> next state); the loss is U_total
(eq. 21) of that rollout, plus a comfort term (``PlannerConfig.comfort``).
``plan`` optimises the network's weights for one scenario with up to K optax
steps inside one jit-compiled function (a ``while_loop`` that stops once the
objective has converged) and returns the best feasible iterate. ``plan_batch``
runs the same function for a batch, split over all local devices with
``shard_map``.

"Online" means there is no training set: each scenario's weights start from the
same initialisation (the key) and are fitted to that scenario's own rollout.
Replanning warm-starts from the previous weights (``replan``).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from stgjax import behavior, graph, metrics, potentials
from stgjax.model import STGNet
from stgjax.types import FSPS, Plan, PlannerConfig, Scenario


@flax.struct.dataclass
class Rollout:
    """One unrolled horizon.

    Attributes:
      positions: (N+1, 2) [m]; u_o, u_v: (N,) per-step potentials;
      jerk: (N, 2) [m/s^3]; attention: (N, A); u_total: () eq. (21);
      loss: () the optimised objective: U_total, plus the comfort term
      ``cfg.comfort`` * sum_k |J_k|^2, plus in FSPS ``cfg.path_weight`` *
      sum_k d_k^2 (the offset from the path to follow).
    """

    positions: jax.Array
    u_o: jax.Array
    u_v: jax.Array
    jerk: jax.Array
    attention: jax.Array
    u_total: jax.Array
    loss: jax.Array


def _check_config(cfg: PlannerConfig) -> None:
    if not isinstance(cfg, PlannerConfig):
        raise ValueError(f"cfg must be a stgjax.PlannerConfig, got {type(cfg).__name__}")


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


def _shift(scenario: Scenario) -> tuple[Scenario, jax.Array]:
    """Moves the origin of s to the ego (paper §II-B); float32 keeps precision."""
    s0 = scenario.ego[0]
    shifted = scenario.replace(
        ego=scenario.ego.at[0].set(0.0),
        actors=scenario.actors.at[..., 0].add(-s0),
        sl2015=scenario.sl2015.at[:, 0].add(-s0),
    )
    return shifted, s0


def rollout(params: Any, scenario: Scenario, cfg: PlannerConfig) -> Rollout:
    """Unrolls the network over N steps from the scenario's ego state.

    Args:
      params: STGNet weights.
      scenario: one scenario (s measured from the ego is fine and precise).
      cfg: static configuration.

    Returns:
      The ``Rollout``: positions k = 0..N, U_o and U_v of k = 1..N, attention,
      and loss = sum(U_o + U_v) (eq. 21).
    """
    net = STGNet(cfg.model)
    reach_s = potentials.reach(scenario)

    def step(state, xs):
        act, spd, val, act_next, val_next = xs
        c = behavior.constraints_at(state[:2], act, spd, val, scenario)
        v_s, v_d = graph.virtual_nodes(state, c, scenario, cfg)
        g = graph.build_graph(state[:4], act_next, val_next, v_s, v_d, cfg.dt)
        y, attention = net.apply(params, g, v_s, v_d)
        vel = (y - state[:2]) / cfg.dt
        acc = (vel - state[2:4]) / cfg.dt
        _, s_dot_max = behavior.speed_window(c, scenario.task)
        u_o, u_v = potentials.step_potentials(
            y, vel[0], s_dot_max, act_next, val_next, reach_s, cfg.potential
        )
        jerk = (acc - state[4:]) / cfg.dt
        return jnp.concatenate([y, vel, acc]), (y, u_o, u_v, jerk, attention)

    xs = (
        scenario.actors[:-1],
        scenario.actor_speed[:-1],
        scenario.actor_valid[:-1],
        scenario.actors[1:],
        scenario.actor_valid[1:],
    )
    state0 = jnp.concatenate([scenario.ego, scenario.ego_accel])
    _, (ys, u_o, u_v, jerk, attention) = jax.lax.scan(step, state0, xs)
    positions = jnp.concatenate([scenario.ego[None, :2], ys])
    u_total = jnp.sum(u_o + u_v)
    # FSPS follows a path: its lateral offset from the path costs path_weight d^2
    off_path = jnp.where(scenario.task == FSPS, jnp.sum(ys[:, 1] ** 2), 0.0)
    loss = u_total + cfg.comfort * jnp.sum(jerk**2) + cfg.path_weight * off_path
    return Rollout(positions, u_o, u_v, jerk, attention, u_total, loss)


def optimiser(cfg: PlannerConfig) -> optax.GradientTransformation:
    """Adam on the clipped gradient; steps with a non-finite gradient are skipped."""
    o = cfg.optimiser
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(o.clip_norm), optax.adam(o.learning_rate)), 5
    )


def _neutral(params: Any, on: jax.Array | bool) -> Any:
    """Zeroes the output layer (eq. 14) where ``on``: the softmax weights are
    then uniform, so every step takes the middle of its virtual-node windows
    (keep the lane's lateral speed, the middle of the reachable speeds)."""
    head = jax.tree.map(lambda x: jnp.where(on, jnp.zeros_like(x), x), params["params"]["mlp1"])
    return {**params, "params": {**params["params"], "mlp1": head}}


def _init(
    scenario: Scenario, cfg: PlannerConfig, key: jax.Array, neutral: jax.Array | bool = False
) -> tuple[Any, Any]:
    shifted, _ = _shift(scenario)
    state = shifted.ego
    c = behavior.constraints_at(
        state[:2], shifted.actors[0], shifted.actor_speed[0], shifted.actor_valid[0], shifted
    )
    v_s, v_d = graph.virtual_nodes(state, c, shifted, cfg)
    g = graph.build_graph(state, shifted.actors[1], shifted.actor_valid[1], v_s, v_d, cfg.dt)
    params = _neutral(STGNet(cfg.model).init(key, g, v_s, v_d), neutral)
    return params, optimiser(cfg).init(params)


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


def _optimise(params: Any, opt_state: Any, scenario: Scenario, cfg: PlannerConfig) -> Plan:
    """Up to K Adam steps from ``params``; keeps the best iterate (``better``).

    Stops early once the best loss has improved by less than ``tol`` (relative)
    over the last ``patience`` steps, so under ``lax.map`` a converged
    scenario costs no more steps.
    """
    shifted, s0 = _shift(scenario)
    tx = optimiser(cfg)
    o = cfg.optimiser

    def evaluate(p, it):
        out = rollout(p, shifted, cfg)
        feasible = metrics.is_feasible(out.positions, shifted, cfg)
        return out.loss, _Best(p, out.positions, out.attention, out.loss, out.u_total, feasible, it)

    def keep(new: _Best, old: _Best) -> _Best:
        return _pick(better(new.feasible, new.loss, old.feasible, old.loss), new, old)

    def running(carry):
        it, _, _, _, _, anchor, since = carry
        return (it < o.iters) & (since < o.patience)

    def step(carry):
        it, p, s, best, history, anchor, since = carry
        (loss, new), grads = jax.value_and_grad(evaluate, has_aux=True)(p, it)
        best = keep(new, best)
        # converged: the best (feasible) loss moved less than tol in `patience` steps
        moved = best.feasible != anchor[1]
        moved |= best.loss < anchor[0] - o.tol * jnp.abs(anchor[0])
        anchor = _pick(moved, (best.loss, best.feasible), anchor)
        since = jnp.where(moved, 0, since + 1)
        updates, s = tx.update(grads, s, p)
        history = history.at[it].set(loss)
        return it + 1, optax.apply_updates(p, updates), s, best, history, anchor, since

    _, worst = jax.eval_shape(evaluate, params, jnp.int32(0))
    worst = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), worst)
    worst = worst.replace(params=params, loss=jnp.float32(jnp.inf), it=jnp.int32(-1))
    history = jnp.full((o.iters,), jnp.nan, jnp.float32)
    anchor = (jnp.float32(jnp.inf), jnp.bool_(False))
    carry = (jnp.int32(0), params, opt_state, worst, history, anchor, jnp.int32(0))
    it, p, s, best, history, _, _ = jax.lax.while_loop(running, step, carry)
    best = keep(evaluate(p, it)[1], best)
    positions = best.positions.at[:, 0].add(s0)
    vel, acc, jerk = metrics.kinematics(positions, scenario, cfg.dt)
    return Plan(
        positions=positions,
        velocities=vel,
        accelerations=acc,
        jerk=jerk,
        attention=best.attention,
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


def _plan_one(scenario: Scenario, cfg: PlannerConfig, key: jax.Array) -> Plan:
    """Optimises from ``starts`` initialisations, and while no iterate is
    feasible from more, up to ``1 + restarts`` in all, keeping the best plan
    (feasible first, then the lower objective). Attempt 0 starts from the
    weights of ``fold_in(key, 0)``, attempt 1 from the neutral plan
    (``_neutral``: the middle of every window, lane- and speed-keeping), the
    others from ``fold_in(key, r)``.

    One loop holds the single copy of the optimisation (compile time); under
    ``lax.map`` a restart costs only the scenarios that need it.
    """

    def attempt(r):
        params, opt_state = _init(scenario, cfg, jax.random.fold_in(key, r), neutral=r == 1)
        return _optimise(params, opt_state, scenario, cfg).replace(attempts=r + 1)

    def needed(carry):
        r, plan = carry
        o = cfg.optimiser
        return (r < o.starts) | ((~plan.feasible) & (r <= max(o.restarts, o.starts - 1)))

    def again(carry):
        r, plan = carry
        new = attempt(r)
        kept = _pick(better(new.feasible, new.objective, plan.feasible, plan.objective), new, plan)
        return r + 1, kept.replace(steps=plan.steps + new.steps, attempts=r + 1)

    shapes = jax.eval_shape(attempt, jnp.int32(0))
    empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    empty = empty.replace(objective=jnp.float32(jnp.inf), feasible=jnp.bool_(False))
    _, plan = jax.lax.while_loop(needed, again, (jnp.int32(0), empty))
    return plan


_optimise_jit = jax.jit(_optimise, static_argnames="cfg")
_init_jit = jax.jit(_init, static_argnames="cfg")


def _default_key(key: jax.Array | None) -> jax.Array:
    return jax.random.key(0) if key is None else key


def _key_data(key: jax.Array | None) -> jax.Array:
    """uint32 data of a typed or legacy key (what ``_batched`` takes: plain
    arrays can be placed on every device of every process)."""
    key = _default_key(key)
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    return jax.random.key_data(key) if typed else key


def init(
    scenario: Scenario, cfg: PlannerConfig | None = None, key: jax.Array | None = None
) -> tuple[Any, Any]:
    """Initial network weights and optimiser state for ``scenario``'s padding."""
    cfg = PlannerConfig() if cfg is None else cfg
    _check_config(cfg)
    _check_scenario(scenario, cfg, batched=False)
    return _init_jit(scenario.replace(meta=()), cfg, _default_key(key))


def plan(
    scenario: Scenario, cfg: PlannerConfig | None = None, key: jax.Array | None = None
) -> Plan:
    """Plans one scenario: init from ``key``, K optimiser steps, best feasible iterate.

    Jit-compiled once per (config, padding); a second scenario with the same
    padding reuses the compiled function. Callable inside the user's own jit.

    Args:
      scenario: one ``Scenario`` (no leading axis).
      cfg: the frozen ``PlannerConfig`` (default ``PlannerConfig()``).
      key: PRNG key; attempt r initialises the weights from ``fold_in(key, r)``
        (default ``key(0)``).

    Returns:
      ``Plan`` with positions (N+1, 2), velocities, attention (N, A), loss,
      loss_history (K,), feasible, and the weights for warm starts.
    """
    cfg = PlannerConfig() if cfg is None else cfg
    _check_config(cfg)
    _check_scenario(scenario, cfg, batched=False)
    # the body of plan_batch's lax.map, so that plan() and plan_batch() agree to
    # the bit: Adam's normalised steps amplify float differences of two
    # differently compiled programs into different plans
    one = jax.tree.map(lambda x: x[None], scenario.replace(meta=()))
    out = _batched(cfg, (jax.local_devices()[0],), "map")(one, _key_data(key))
    return jax.tree.map(lambda x: x[0], out)


def replan(scenario: Scenario, cfg: PlannerConfig, params: Any, opt_state: Any) -> Plan:
    """Warm-started plan: continues from previous weights and optimiser state.

    For receding-horizon replanning; use a config with few optimiser steps
    (``cfg.replace(iters=5)``) for an online budget.
    """
    _check_config(cfg)
    _check_scenario(scenario, cfg, batched=False)
    return _optimise_jit(params, opt_state, scenario.replace(meta=()), cfg)


@functools.lru_cache(maxsize=32)
def _batched(cfg: PlannerConfig, devices: tuple, mode: str):
    """The jitted batch planner on ``devices`` (a 1-D mesh): (batch, key data) -> Plan."""

    def per_shard(batch, key_data):
        key = jax.random.wrap_key_data(key_data)
        if mode == "vmap":
            return jax.vmap(_plan_one, in_axes=(0, None, None))(batch, cfg, key)
        return jax.lax.map(lambda sc: _plan_one(sc, cfg, key), batch)

    if len(devices) == 1:
        return jax.jit(per_shard)
    mesh = Mesh(np.asarray(devices), ("batch",))
    spec = PartitionSpec("batch")
    return jax.jit(
        jax.shard_map(
            per_shard,
            mesh=mesh,
            in_specs=(spec, PartitionSpec()),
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
    mode: str = "map",
) -> Plan:
    """Plans a batch of scenarios (leading axis n) in one jit-compiled call.

    Every scenario starts from the same initial weights (``key``), so the
    result equals a loop of ``plan(scenarios[i], cfg, key)``. The batch is
    split over ``devices`` local devices (default: all) with ``shard_map``;
    each device runs its share with ``lax.map`` (``mode="map"``, fastest on
    CPU) or ``jax.vmap`` (``mode="vmap"``, better on accelerators).

    Under ``jax.distributed`` (after ``jax.distributed.initialize``; on CPU
    with ``jax_cpu_collectives_implementation="gloo"``) every process calls
    it with the same batch, the batch is split over the devices of all
    processes, and every process gets the whole result.

    Returns:
      ``Plan`` with a leading axis n on every leaf.
    """
    cfg = PlannerConfig() if cfg is None else cfg
    _check_config(cfg)
    if mode not in ("map", "vmap"):
        raise ValueError(f"mode={mode!r}: use 'map' or 'vmap'")
    _check_scenario(scenarios, cfg, batched=True)
    if scenarios.ego.shape[0] == 0:
        raise ValueError("plan_batch got an empty batch (scenarios.ego.shape[0] == 0)")
    fn, args, finish = _prepare(scenarios, cfg, key, devices, mode)
    return finish(fn(*args))


def _prepare(
    scenarios: Scenario, cfg: PlannerConfig, key: jax.Array | None, devices: int | None, mode: str
) -> tuple[Any, tuple, Any]:
    """``plan_batch`` in parts: ``(fn, args, finish)`` with ``finish(fn(*args))``
    the Plan, so that callers can time ``fn.lower(*args).compile()`` apart.

    One process: the batch padded to a multiple of the devices used. Under
    ``jax.distributed``: every process's devices; each process places its
    own devices' shards of the (same) full batch, and ``finish`` gathers the
    whole result onto every process.
    """
    n = scenarios.ego.shape[0]
    batch = scenarios.replace(meta=())
    data = _key_data(key)
    if jax.process_count() == 1:
        local = jax.local_devices()
        n_dev = len(local) if devices is None else devices
        if not 1 <= n_dev <= len(local):
            raise ValueError(f"devices={devices}: this host has {len(local)} local devices")
        n_dev = min(n_dev, n)
        fn = _batched(cfg, tuple(local[:n_dev]), mode)
        return fn, (_pad(batch, n, n_dev), data), lambda out: jax.tree.map(lambda x: x[:n], out)
    if devices is not None:
        raise ValueError(
            f"devices={devices} selects local devices of one process; under "
            "jax.distributed every device of every process is used: leave it None"
        )
    every = tuple(jax.devices())  # every process's, in the same order everywhere
    mesh = Mesh(np.asarray(every), ("batch",))
    host = jax.tree.map(np.asarray, _pad(batch, n, len(every)))

    def place(x: np.ndarray, spec: PartitionSpec) -> jax.Array:
        return jax.make_array_from_callback(x.shape, NamedSharding(mesh, spec), lambda i: x[i])

    args = (
        jax.tree.map(lambda x: place(x, PartitionSpec("batch")), host),
        place(np.asarray(data), PartitionSpec()),
    )

    def finish(out: Plan) -> Plan:
        out = multihost_utils.process_allgather(out, tiled=True)
        return jax.tree.map(lambda x: jnp.asarray(x[:n]), out)

    return _batched(cfg, every, mode), args, finish


def _pad(batch: Scenario, n: int, n_dev: int) -> Scenario:
    """Repeats the last scenario so that ``n_dev`` divides the batch."""
    pad = (-n) % n_dev
    if not pad:
        return batch
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), batch)


@flax.struct.dataclass
class Drive:
    """A closed-loop, receding-horizon run.

    Attributes:
      positions: (T+1, 2) executed (s, d) [m]; velocities: (T+1, 2) [m/s].
      attention: (T, A) ego<-actor attention of the plan each step came from.
      feasible: (R,) bool, each replan's plan was feasible.
      cold: (R,) bool, the plan came from scratch (the first one, and every
        warm replan that was not feasible).
      replan_ms: (R,) wall time of each (re)plan [ms].
    """

    positions: jax.Array
    velocities: jax.Array
    attention: jax.Array
    feasible: jax.Array
    cold: jax.Array
    replan_ms: jax.Array


def window(task: Scenario, k0: int, state: jax.Array, accel: jax.Array, horizon: int) -> Scenario:
    """The planner's scenario at step ``k0`` of a longer recording: actors of
    k0..k0+horizon, the ego at ``state`` (4,) with ``accel`` (2,)."""
    sl = slice(k0, k0 + horizon + 1)
    return task.replace(
        ego=jnp.asarray(state, jnp.float32),
        ego_accel=jnp.asarray(accel, jnp.float32),
        actors=task.actors[sl],
        actor_speed=task.actor_speed[sl],
        actor_valid=task.actor_valid[sl],
        sl2015=task.sl2015[sl],
        meta=(),
    )


def drive(
    task: Scenario,
    cfg: PlannerConfig | None = None,
    key: jax.Array | None = None,
    *,
    execute: int = 5,
    replan_iters: int = 5,
) -> Drive:
    """Receding-horizon driving along a recording longer than the horizon.

    Plans from scratch once, then every ``execute`` steps warm-starts from the
    previous weights (``replan`` with ``replan_iters`` steps) on the next
    window, and executes the first ``execute`` steps of each plan. A warm
    replan that is not feasible is replaced by a plan from scratch (``plan``
    with all of ``cfg``'s iterations and restarts, a fresh key). The actors
    replay their recording (they do not react to the ego).

    Args:
      task: a ``Scenario`` covering T > horizon steps (``scenarios.merge()``).
    """
    import time

    cfg = PlannerConfig() if cfg is None else cfg
    _check_config(cfg)
    n = cfg.horizon
    total = task.actors.shape[0] - 1
    if total < n:
        raise ValueError(f"task covers {total} steps, fewer than the horizon {n}")
    if not 1 <= execute <= n:
        raise ValueError(f"execute={execute} must be in 1..{n}")
    few = cfg.replace(iters=replan_iters)
    key = _default_key(key)
    state, accel = task.ego, task.ego_accel
    positions, velocities = [task.ego[None, :2]], [task.ego[None, 2:]]
    attention, feasible, cold, times = [], [], [], []
    params = opt_state = None
    k = 0
    while k + n <= total:
        scene = window(task, k, state, accel, n)
        t0 = time.perf_counter()
        p = None if params is None else replan(scene, few, params, opt_state)
        cold.append(p is None or not bool(p.feasible))
        if cold[-1]:  # the first plan, or the warm start got stuck
            key, sub = jax.random.split(key)
            p = plan(scene, cfg, sub)
        jax.block_until_ready(p.positions)
        times.append(1e3 * (time.perf_counter() - t0))
        params, opt_state = p.params, p.opt_state
        positions.append(p.positions[1 : execute + 1])
        velocities.append(p.velocities[1 : execute + 1])
        attention.append(p.attention[:execute])
        feasible.append(p.feasible)
        state = jnp.concatenate([p.positions[execute], p.velocities[execute]])
        accel = p.accelerations[execute]
        k += execute
    return Drive(
        positions=jnp.concatenate(positions),
        velocities=jnp.concatenate(velocities),
        attention=jnp.concatenate(attention),
        feasible=jnp.stack(feasible),
        cold=jnp.asarray(cold),
        replan_ms=jnp.asarray(times),
    )
