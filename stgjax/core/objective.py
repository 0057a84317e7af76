"""What the online optimisation minimises: the network unrolled over the
horizon and its loss.

``rollout`` unrolls the network with ``lax.scan`` (behavioural layer ->
virtual nodes -> graph -> network -> next state) in the planner's frame
(``shift``: s from the ego, the actor slots in ``actor_order``); the loss is
U_total (eq. 21) of that rollout, plus a comfort term
(``PlannerConfig.comfort``). ``value_and_grad`` is its gradient with each
weight matrix's gradient deferred past the scan; ``loss_and_grad`` one
optimiser step's.

Not for: the optimisation itself (``planner``).
"""

from __future__ import annotations

from typing import Any

import flax.struct
import flax.traverse_util
import jax
import jax.numpy as jnp

from stgjax.core import behavior, graph, metrics, potentials
from stgjax.core.config import PlannerConfig
from stgjax.core.model import STGNet
from stgjax.core.types import FSPS, Scenario, step_intervals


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


def actor_order(scenario: Scenario) -> jax.Array:
    """(A,) int32, the canonical order of the actor slots: actors present at
    some step first, by the step they appear, then by (s, d) there; empty
    slots last. Sorting by it makes a plan independent of how the slots were
    filled (float32 sums over actors then run in one order)."""
    valid = scenario.actor_valid
    first = jnp.argmax(valid, axis=0)
    where = scenario.actors[first, jnp.arange(scenario.max_actors)]
    return jnp.lexsort((where[:, 1], where[:, 0], first, ~valid.any(axis=0)))


def shift(scenario: Scenario) -> tuple[Scenario, jax.Array]:
    """The planner's frame: the origin of s at the ego (paper §II-B; float32
    keeps precision) and the actor slots in ``actor_order``."""
    s0 = scenario.ego[0]
    order = actor_order(scenario)
    shifted = scenario.replace(
        ego=scenario.ego.at[0].set(0.0),
        actors=scenario.actors[:, order].at[..., 0].add(-s0),
        actor_speed=scenario.actor_speed[:, order],
        actor_valid=scenario.actor_valid[:, order],
        actor_size=scenario.actor_size[order],
        recorded=scenario.recorded.at[:, 0].add(-s0),
    )
    return shifted, s0


@jax.named_scope("rollout")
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
    return rollout_sown(params, scenario, cfg, None)[0]


def rollout_sown(
    params: Any, scenario: Scenario, cfg: PlannerConfig, probes: Any | None
) -> tuple[Rollout, Any]:
    """``rollout``; with ``probes`` (``make_probes``: one zero perturbation per
    weight matrix and step) also the inputs of every weight matrix, (N, ...)
    per matrix, for ``value_and_grad``'s deferred weight gradient (None
    without)."""
    net = STGNet(cfg.model)
    reach_s = potentials.reach(scenario)

    def step(state, xs):
        act_next, val_next, reach_dt, probe = xs[3:]
        y, attention, s_dot_max, sown = _decide(net, params, state, xs[:6], scenario, cfg, probe)
        vel = (y - state[:2]) / cfg.dt
        acc = (vel - state[2:4]) / reach_dt
        u_o, u_v = potentials.step_potentials(
            y, vel[0], s_dot_max, act_next, val_next, reach_s, cfg.potential
        )
        jerk = (acc - state[4:]) / cfg.dt
        return jnp.concatenate([y, vel, acc]), (y, u_o, u_v, jerk, attention, sown)

    xs = (*_step_inputs(scenario, cfg.dt), probes)
    state0 = jnp.concatenate([scenario.ego, scenario.ego_accel])
    _, (ys, u_o, u_v, jerk, attention, sown) = jax.lax.scan(step, state0, xs)
    positions = jnp.concatenate([scenario.ego[None, :2], ys])
    u_total = jnp.sum(u_o + u_v)
    loss = with_penalties(u_total, ys[:, 1], jerk, scenario, cfg)
    return Rollout(positions, u_o, u_v, jerk, attention, u_total, loss), sown


def with_penalties(
    u_total: jax.Array, d: jax.Array, jerk: jax.Array, scenario: Scenario, cfg: PlannerConfig
) -> jax.Array:
    """() the objective: ``u_total`` plus, for lateral positions ``d`` (N,)
    [m] and jerks ``jerk`` (N, 2) [m/s^3] of steps 1..N, the comfort term
    and in FSPS the offset from the path, in DTT from the nearest lane
    centre (``lane_weight``) and beyond the outermost ones (``edge_weight``
    more)."""
    fsps = scenario.task == FSPS
    off_path = jnp.where(fsps, jnp.sum(d**2), 0.0)
    off_lane = jnp.where(fsps, 0.0, jnp.sum(lane_offset(d, scenario) ** 2))
    off_edge = jnp.where(fsps, 0.0, jnp.sum(beyond_lanes(d, scenario) ** 2))
    return (
        u_total
        + cfg.comfort * jnp.sum(jerk**2)
        + cfg.path_weight * off_path
        + cfg.lane_weight * off_lane
        + cfg.edge_weight * off_edge
    )


def loss_of_positions(
    positions: jax.Array, scenario: Scenario, cfg: PlannerConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(objective (), U_total (), jerk (N+1, 2) [m/s^3]) of a plan given by
    its positions (N+1, 2) [m]: the rollout's ``loss`` and ``u_total``
    recomputed from them (Routine 1 from the plan's own states,
    ``potentials.u_total``; the jerk by ``metrics.kinematics``), equal to the
    rollout's for its own positions without ``safety_margin``."""
    u_total = potentials.u_total(positions, scenario, cfg)
    _, _, jerk = metrics.kinematics(positions, scenario, cfg.dt)
    return with_penalties(u_total, positions[1:, 1], jerk[1:], scenario, cfg), u_total, jerk


def lane_offset(d: jax.Array, scenario: Scenario) -> jax.Array:
    """(...) the distance of lateral positions ``d`` (...) [m] to the nearest
    valid lane centre [m]."""
    off = jnp.abs(d[..., None] - scenario.lane_centers)
    return jnp.min(jnp.where(scenario.lane_valid, off, jnp.inf), axis=-1)


def beyond_lanes(d: jax.Array, scenario: Scenario) -> jax.Array:
    """(...) how far lateral positions ``d`` (...) [m] lie beyond the
    outermost valid lane centres, toward a road edge [m] (0 between them),
    where no lane lies to change into."""
    lo = jnp.min(jnp.where(scenario.lane_valid, scenario.lane_centers, jnp.inf))
    hi = jnp.max(jnp.where(scenario.lane_valid, scenario.lane_centers, -jnp.inf))
    return jnp.maximum(d - hi, 0.0) + jnp.maximum(lo - d, 0.0)


def _step_inputs(scenario: Scenario, dt: float) -> tuple[jax.Array, ...]:
    """What each step k = 0..N-1 reads, stacked over k: the actors' centres
    (N, A, 2), speeds (N, A) and validity (N, A) at k, centres and validity
    at k + 1, and the time the step's change of speed acts over (N,) [s]
    (``types.step_intervals``) (``_decide``'s ``xs``)."""
    n = scenario.horizon
    return (
        scenario.actors[:-1],
        scenario.actor_speed[:-1],
        scenario.actor_valid[:-1],
        scenario.actors[1:],
        scenario.actor_valid[1:],
        step_intervals(scenario.instantaneous, n, dt),
    )


def _decide(net, params, state, xs, scenario, cfg, probe=None):
    """One step of the network from ``state`` (6,) (s, d, velocities,
    accelerations): (y (2,) the next (s, d) [m], attention (A,), s_dot_max of
    the speed window, the sown inputs or None). ``xs``: the actors' (A, 2)
    centres, (A,) speeds and validity now, centres and validity next, and
    the time the step's change of speed acts over [s]."""
    act, spd, val, act_next, val_next, reach_dt = xs
    # the planner's margin beyond the safe distances (none: the same program as before)
    margin = {"slack": -cfg.safety_margin} if cfg.safety_margin else {}
    c = behavior.constraints_at(
        state[:2], act, spd, val, scenario, ego_speed=state[2], rule=cfg.safety, **margin
    )
    v_s, v_d = graph.virtual_nodes(state, c, scenario, cfg, reach_dt)
    g = graph.build_graph(state[:4], act_next, val_next, v_s, v_d, cfg.dt)
    if probe is None:
        (y, attention), sown = net.apply(params, g, v_s, v_d), None
    else:
        variables = {**params, "perturbations": probe}
        (y, attention), written = net.apply(variables, g, v_s, v_d, mutable="intermediates")
        sown = written["intermediates"]
    _, s_dot_max = behavior.speed_window(c, scenario.task)
    return y, attention, s_dot_max, sown


def make_probes(scenario: Scenario, cfg: PlannerConfig) -> Any:
    """Zero perturbations of every weight matrix's product, (N, ...) each
    (``model.matmul``): ``init(..., mutable=True)`` creates them with the
    product's shape."""
    shapes = jax.eval_shape(
        lambda: STGNet(cfg.model).init(jax.random.key(0), *first_graph(scenario, cfg), mutable=True)
    ).get("perturbations", {})
    n = cfg.horizon
    return jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype), shapes)


def value_and_grad(
    objective: Any, params: Any, scenario: Scenario, cfg: PlannerConfig
) -> tuple[tuple[jax.Array, Any], Any]:
    """``jax.value_and_grad(objective, has_aux=True)(params)`` for an
    ``objective(params, probes) -> (loss, aux)`` that rolls out with
    ``rollout_sown(params, ..., probes)`` and returns its sown inputs as
    ``aux[1]``.

    Each weight matrix's gradient is deferred (``model.matmul``): the scan's
    backward yields dL/d(x_k @ W) per step, and dL/dW = sum_k x_k^T dL/d(x_k
    @ W) is one (D_in, N rows) x (N rows, D_out) matmul after it, instead of
    an outer product and an accumulation into a carried gradient at every
    step. Equal to plain autodiff up to float rounding (tested).
    """
    probes = make_probes(scenario, cfg)
    (loss, aux), (grads, g_probes) = jax.value_and_grad(objective, argnums=(0, 1), has_aux=True)(
        params, probes
    )
    flat = flax.traverse_util.flatten_dict(grads["params"])
    sown = flax.traverse_util.flatten_dict(aux[1])
    for path, g in flax.traverse_util.flatten_dict(g_probes).items():
        x = sown[path]
        flat[path] = flat[path] + x.reshape(-1, x.shape[-1]).T @ g.reshape(-1, g.shape[-1])
    return (loss, aux), {**grads, "params": flax.traverse_util.unflatten_dict(flat)}


def loss_and_grad(params: Any, scenario: Scenario, cfg: PlannerConfig) -> tuple[jax.Array, Any]:
    """(loss, dloss/dparams) of one optimiser step: the rollout's objective
    (``Rollout.loss``) from ``scenario`` with s measured from the ego, as
    ``plan`` optimises it, through ``value_and_grad``. Traceable; jit it.
    """
    shifted, _ = shift(scenario)

    def objective(p, probes):
        out, sown = rollout_sown(p, shifted, cfg, probes)
        return out.loss, (None, sown)

    (loss, _), grads = value_and_grad(objective, params, shifted, cfg)
    return loss, grads


def first_graph(scenario: Scenario, cfg: PlannerConfig) -> tuple[Any, jax.Array, jax.Array]:
    """(G_0, V_s, V_d) of the scenario's first step: the network's input shapes."""
    shifted, _ = shift(scenario)
    state = shifted.ego
    c = behavior.constraints_at(
        state[:2],
        shifted.actors[0],
        shifted.actor_speed[0],
        shifted.actor_valid[0],
        shifted,
        ego_speed=state[2],
        rule=cfg.safety,
    )
    v_s, v_d = graph.virtual_nodes(state, c, shifted, cfg)
    g = graph.build_graph(state, shifted.actors[1], shifted.actor_valid[1], v_s, v_d, cfg.dt)
    return g, v_s, v_d
