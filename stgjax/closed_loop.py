"""Receding-horizon driving along a recording: plan, execute the first steps,
replan warm from the previous weights (``drive``); a plan that is not feasible
is never executed (``control.safeguard`` brakes in lane instead).

The actors replay their recording; they do not react to the ego.
"""

from __future__ import annotations

import time

import flax.struct
import jax
import jax.numpy as jnp

from stgjax import control, metrics, planner
from stgjax.config import PlannerConfig
from stgjax.types import Scenario


@flax.struct.dataclass
class Drive:
    """A closed-loop, receding-horizon run.

    Attributes:
      positions: (T+1, 2) executed (s, d) [m]; velocities: (T+1, 2) [m/s].
      attention: (T, A) ego<-actor attention of the plan each step came from.
      feasible: (R,) bool, each replan's plan was feasible.
      cold: (R,) bool, the plan came from scratch (the first one, and every
        warm replan that was not feasible).
      failsafe: (R,) bool, no feasible plan (or the ego critically close to
        its lead): the fail-safe's braking was executed instead.
      replan_ms: (R,) wall time of each (re)plan [ms].
    """

    positions: jax.Array
    velocities: jax.Array
    attention: jax.Array
    feasible: jax.Array
    cold: jax.Array
    failsafe: jax.Array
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
    with all of ``cfg``'s iterations and restarts, a fresh key); a plan from
    scratch that is still infeasible is replaced by the fail-safe
    (``control.safeguard``). The actors replay their recording (they do not
    react to the ego).

    Args:
      task: a ``Scenario`` covering T > horizon steps (``scenarios.merge()``).
    """
    cfg = PlannerConfig() if cfg is None else cfg
    if not isinstance(cfg, PlannerConfig):
        raise ValueError(f"cfg must be a stgjax.PlannerConfig, got {type(cfg).__name__}")
    n = cfg.horizon
    total = task.actors.shape[0] - 1
    if total < n:
        raise ValueError(f"task covers {total} steps, fewer than the horizon {n}")
    if not 1 <= execute <= n:
        raise ValueError(f"execute={execute} must be in 1..{n}")
    few = cfg.replace(iters=replan_iters)
    key = planner.default_key(key)
    state, accel = task.ego, task.ego_accel
    positions, velocities = [task.ego[None, :2]], [task.ego[None, 2:]]
    attention, feasible, cold, failsafes, times = [], [], [], [], []
    params = opt_state = None
    k = 0
    while k + n <= total:
        scene = window(task, k, state, accel, n)
        t0 = time.perf_counter()
        p = None if params is None else planner.replan(scene, few, params, opt_state)
        cold.append(p is None or not bool(p.feasible))
        if cold[-1]:  # the first plan, or the warm start got stuck
            key, sub = jax.random.split(key)
            p = planner.plan(scene, cfg, sub)
        jax.block_until_ready(p.positions)
        times.append(1e3 * (time.perf_counter() - t0))
        params, opt_state = p.params, p.opt_state
        pos, failsafe = control.safeguard(p.positions, p.feasible, scene, cfg)
        vel, acc, _ = metrics.kinematics(pos, scene, cfg.dt)
        positions.append(pos[1 : execute + 1])
        velocities.append(vel[1 : execute + 1])
        attention.append(p.attention[:execute])
        feasible.append(p.feasible)
        failsafes.append(failsafe)
        state = jnp.concatenate([pos[execute], vel[execute]])
        accel = acc[execute]
        k += execute
    return Drive(
        positions=jnp.concatenate(positions),
        velocities=jnp.concatenate(velocities),
        attention=jnp.concatenate(attention),
        feasible=jnp.stack(feasible),
        cold=jnp.asarray(cold),
        failsafe=jnp.stack(failsafes),
        replan_ms=jnp.asarray(times),
    )
