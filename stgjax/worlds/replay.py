"""Receding-horizon driving along a recording (``drive``): the controller of
``stgjax.core.control`` in a ``Replay`` world.

The actors replay their recording; they do not react to the ego.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import control
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario


@flax.struct.dataclass
class Drive:
    """A closed-loop, receding-horizon run.

    Attributes:
      positions: (T+1, 2) executed (s, d) [m]; velocities: (T+1, 2) [m/s].
      attention: (T, A) ego<-actor attention of the plan each step came from.
      feasible: (R,) bool, each decision's plan was feasible (R decisions:
        the replans and the steps found critical, ``control.Command``).
      cold: (R,) bool, the plan came from scratch (the first one, and every
        warm replan that was not feasible).
      failsafe: (R,) bool, no feasible plan (or the ego critically close to
        its lead): the fail-safe's braking was executed instead.
      replan_ms: (R,) wall time of each decision [ms].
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
        recorded=task.recorded[sl],
        meta=(),
    )


@dataclasses.dataclass
class Replay:
    """A ``control.World`` of a recording: the actors replay it (they do not
    react to the ego); ends when the next step's window would run past it."""

    task: Scenario
    horizon: int
    k: int = 0

    def scene(self, ego: np.ndarray, ego_accel: np.ndarray) -> Scenario | None:
        if self.k + self.horizon > self.task.actors.shape[0] - 1:
            return None
        return window(self.task, self.k, ego, ego_accel, self.horizon)

    def advance(self, command: control.Command) -> bool:
        self.k += 1
        return True


def drive(
    task: Scenario,
    cfg: PlannerConfig | None = None,
    key: jax.Array | None = None,
    *,
    execute: int = 5,
    replan_iters: int = 5,
) -> Drive:
    """Receding-horizon STG along a recording longer than the horizon.

    ``control.loop`` of ``control.Controller("STG", cfg, execute,
    replan_iters)`` over a ``Replay`` of ``task``: a plan from scratch, then
    every ``execute`` steps a warm replan from the previous weights (a plan
    from scratch when it is infeasible), the fail-safe when no plan is
    feasible or the ego is critically close to its lead (checked every step).
    The run ends at the last step whose horizon the recording still covers.

    Args:
      task: a ``Scenario`` covering T > horizon steps (``scenarios.merge()``).
    """
    cfg = control.closed_loop_config() if cfg is None else cfg
    if not isinstance(cfg, PlannerConfig):
        raise ValueError(f"cfg must be a stgjax.PlannerConfig, got {type(cfg).__name__}")
    n = cfg.horizon
    total = task.actors.shape[0] - 1
    if total < n:
        raise ValueError(f"task covers {total} steps, fewer than the horizon {n}")
    if not 1 <= execute <= n:
        raise ValueError(f"execute={execute} must be in 1..{n}")
    controller = control.Controller("STG", cfg, execute, replan_iters)
    trace = control.loop(
        Replay(task, n), controller, np.asarray(task.ego), np.asarray(task.ego_accel), total, key
    )
    targets = np.asarray([c.target for c in trace.commands], np.float32)
    velocities = np.asarray([c.velocity for c in trace.commands], np.float32)
    attention = np.asarray([c.attention for c in trace.commands], np.float32)
    return Drive(
        positions=jnp.concatenate([task.ego[None, :2], jnp.asarray(targets)]),
        velocities=jnp.concatenate([task.ego[None, 2:], jnp.asarray(velocities)]),
        attention=jnp.asarray(attention),
        feasible=jnp.asarray(trace.field("feasible")),
        cold=jnp.asarray(trace.field("cold")),
        failsafe=jnp.asarray(trace.field("failsafe")),
        replan_ms=jnp.asarray(trace.field("ms")),
    )
