"""The receding-horizon controller: plan, execute, replan warm, and a
fail-safe that brakes in lane when the plan cannot be trusted.

``Controller(planner, cfg, execute, replan_iters)`` is stepped once per
simulation step (``dt``) with the scene of that moment (``step(state,
scene) -> (state, Command)``); its ``State`` is an explicit pytree, so any
loop can step it. ``loop(world, controller, ...)`` is that loop for any
``World`` (a replay of a recording, ``replay.drive``; SUMO,
``sumo_drive.drive``; highway-env, ``highway.drive``): all three drive through one
implementation.

What a step decides, in order:

1. **Critical** (``critical``): inside the RSS distance without a response
   time, or stopping behind the lead's worst case needs more than the
   planner may brake; the lead includes a car predicted to move into the
   ego's path (``failsafe.lead``). Checked every step, not only at replans: a lead that
   brakes hard between two replans is met at the next step (0.1 s), not at
   the next replan (up to ``execute`` steps). The fail-safe (``fail_safe``)
   is derived anew from the scene and executed; no plan is made.
2. **Replan due** (no plan yet, or ``execute`` steps of it executed): STG
   replans warm from the previous weights (``replan_iters`` steps) and plans
   from scratch (all of ``cfg``'s iterations: the starts of
   ``cfg.optimiser.start_seed``, and a fresh key for any restart) when the
   warm plan is infeasible, in one compiled program
   (``replanning.plan_warm``); ``"MFP"`` and a user's function
   ``Scenario -> (N+1, 2)`` plan from scratch. The plan goes
   through ``safeguard``: an infeasible plan is never executed.
3. Otherwise the next step of the plan being executed. A scene whose frame
   moved (its ego more than ``FRAME_JUMP`` from where the plan put it: an
   adapter that measures s from the ego every step, or a world that did not
   put the ego where it was told) re-bases the rest of the plan on the ego
   (``Controller._rebase``), so ``Command.target`` is always in the frame of
   the scene just given, one plan step from its ego.

The fail-safe brakes in lane, as hard as stopping behind the lead's worst
case needs, at least the comfort ``a_max_long`` and at most the emergency
``limits.a_brake``.

Not for: planning itself (``planner``), or building a scene from a world's
state (``scenes.scene_at``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, Protocol

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import checks, failsafe, metrics, replanning
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario

# m, the planners' margin beyond the safe distance in closed loop, where the
# prediction is not the actors' future (tuned on SUMO seed 5, 8 scenarios per
# density, margins 0 / 1 / 2 m)
CLOSED_LOOP_MARGIN = 1.0
# K per start in closed loop: without the position-space refinement (the margin),
# fewer network steps lose plan quality (docs/notes/research-log.md)
CLOSED_LOOP_ITERS = 10
# m, a scene whose ego is farther than this from where the plan put it has moved
# its frame (or the world moved the ego): float round-off of a world that puts
# the ego where it is told stays below it
FRAME_JUMP = 0.01


def closed_loop_config(**changes: Any) -> PlannerConfig:
    """The planner's config for closed loop, the default of ``Controller``:
    ``PlannerConfig`` with the ``CLOSED_LOOP_MARGIN`` beyond the safe distance
    (its heading bound is the default's). With the margin there is no
    position-space refinement (``optimise.polished``), so each start keeps
    K = 10 network steps (``CLOSED_LOOP_ITERS``). With the scenes of ``scene_at``'s
    defaults (the acceleration and lateral speed held for 2 s), these are the
    settings every closed-loop benchmark drives with; ``changes`` are
    ``PlannerConfig.replace``'s."""
    cfg = PlannerConfig(safety_margin=CLOSED_LOOP_MARGIN).replace(iters=CLOSED_LOOP_ITERS)
    return cfg.replace(**changes)


critical_jit = jax.jit(failsafe.critical)
fail_safe_jit = jax.jit(failsafe.fail_safe, static_argnums=(1, 2))
_feasible_jit = jax.jit(metrics.is_feasible, static_argnums=2)


def _no_attention(scene: Scenario, cfg: PlannerConfig) -> jax.Array:
    return jnp.zeros((cfg.horizon, scene.max_actors), jnp.float32)


PlannerLike = str | Callable[[Scenario], Any]


@flax.struct.dataclass
class State:
    """The controller between two steps (a pytree; ``Controller.init``).

    Attributes:
      key: PRNG key of the restarts of STG's plans from scratch (their
        starts draw from ``cfg.optimiser.start_seed``).
      params, opt_state: the last STG plan's weights and Adam state (None
        before the first, and for other planners): the warm start.
      plan: (N+1, 2) the positions being executed, row 0 where it was made
        [m] (None before the first step).
      start: (4,) the ego's (s, d, v_s, v_d) when ``plan`` was made [m, m/s];
        start_accel: (2,) its acceleration then [m/s^2].
      attention: (N, A) STG's ego<-actor attention of ``plan`` (zeros for
        other planners and the fail-safe).
      age: steps of ``plan`` executed.
      failsafe: ``plan`` is the fail-safe's.
      instantaneous: the scene of ``plan`` had an instantaneous speed
        (``Scenario.instantaneous``): ``Controller.ego`` reports one too.
    """

    key: jax.Array
    params: Any = None
    opt_state: Any = None
    plan: Any = None
    start: Any = None
    start_accel: Any = None
    attention: Any = None
    age: int = flax.struct.field(pytree_node=False, default=0)
    failsafe: bool = flax.struct.field(pytree_node=False, default=False)
    instantaneous: bool = flax.struct.field(pytree_node=False, default=False)


@dataclasses.dataclass(frozen=True)
class Command:
    """What a step decided (host numpy).

    Attributes:
      target: (2,) where the ego is after this step [m]; velocity: (2,) its
        velocity over the step [m/s].
      decided: a new plan (or fail-safe) was made this step; the fields below
        describe it and are False / 0 otherwise.
      plan: (N+1, 2) the positions being executed (the plan or the
        fail-safe's), row 0 where it was made [m].
      feasible: the planner's plan was feasible against the prediction.
      cold: STG planned from scratch (the first plan, and every warm replan
        that was infeasible; False for other planners, which have no warm
        start).
      failsafe: the fail-safe replaced it; critical: the step was critical
        (``critical``), so no plan was made.
      attention: (A,) the attention of the plan's step executed now.
      ms: wall time of the decision [ms].
    """

    target: np.ndarray
    velocity: np.ndarray
    decided: bool
    plan: np.ndarray
    attention: np.ndarray
    feasible: bool = False
    cold: bool = False
    failsafe: bool = False
    critical: bool = False
    ms: float = 0.0


@dataclasses.dataclass(frozen=True)
class Controller:
    """A receding-horizon controller (see the module docstring).

    Attributes:
      planner: ``"STG"``, ``"MFP"`` or a function ``Scenario -> (N+1, 2)``
        Frenet positions.
      cfg: the planner's config (horizon, dt, limits of the feasibility test);
        default ``closed_loop_config()``.
      execute: plan steps executed before each replan.
      replan_iters: optimiser steps of a warm STG replan.
    """

    planner: PlannerLike = "STG"
    cfg: PlannerConfig = dataclasses.field(default_factory=closed_loop_config)
    execute: int = 5
    replan_iters: int = 5

    def __post_init__(self):
        if not (callable(self.planner) or self.planner in ("STG", "MFP")):
            raise ValueError(f"planner={self.planner!r}: use 'STG', 'MFP' or a function")
        if not isinstance(self.cfg, PlannerConfig):
            raise ValueError(f"cfg must be a stgjax.PlannerConfig, got {type(self.cfg).__name__}")
        for name in ("execute", "replan_iters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"Controller.{name}={value!r} must be an int >= 1")
        if self.replan_iters > self.cfg.optimiser.iters:
            raise ValueError(
                f"Controller.replan_iters={self.replan_iters} exceeds cfg.optimiser.iters="
                f"{self.cfg.optimiser.iters}: a warm replan takes at most the plan's steps"
            )
        if self.execute > self.cfg.horizon:
            raise ValueError(
                f"Controller.execute={self.execute} exceeds the horizon {self.cfg.horizon}"
            )

    @property
    def name(self) -> str:
        p = self.planner
        return p if isinstance(p, str) else getattr(p, "__name__", "custom")

    def init(self, key: jax.Array | int | None = None) -> State:
        """The state before the first step; ``key`` seeds the restarts of STG's
        plans from scratch."""
        return State(key=checks.default_key(key))

    def _plan(self, state: State, scene: Scenario) -> tuple[State, jax.Array, jax.Array, bool]:
        """A plan from the planner: (state with its attention, (N+1, 2)
        positions, feasible, cold: STG from scratch)."""
        from stgjax.baselines import mfp

        cfg = self.cfg
        state = state.replace(attention=_no_attention(scene, cfg))
        if callable(self.planner):
            pos = jnp.asarray(np.asarray(self.planner(scene), np.float64), jnp.float32)
            if pos.shape != (cfg.horizon + 1, 2):
                raise ValueError(
                    f"the planner function returned shape {pos.shape}; it must return "
                    f"({cfg.horizon + 1}, 2) Frenet positions"
                )
            return state, pos, _feasible_jit(pos, scene, cfg), False
        if self.planner == "MFP":
            p = mfp.mfp_plan(scene, cfg)
            return state, p.positions, _feasible_jit(p.positions, scene, cfg) & p.found, False
        key, sub = jax.random.split(state.key)
        p = replanning.plan_warm(
            scene, cfg, sub, state.params, state.opt_state, iters=self.replan_iters
        )
        cold = int(p.attempts) > 0  # planned from scratch: the fresh key is used up
        state = state.replace(key=key if cold else state.key, params=p.params)
        state = state.replace(opt_state=p.opt_state, attention=p.attention)
        return state, p.positions, p.feasible, cold

    def step(self, state: State, scene: Scenario) -> tuple[State, Command]:
        """One step of ``dt`` from ``scene`` (the ego and the predicted actors now)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        start = (scene.ego, scene.ego_accel)
        state = state.replace(instantaneous=bool(scene.instantaneous))
        if bool(critical_jit(scene)):
            positions = fail_safe_jit(scene, cfg.horizon, cfg.dt)
            state = state.replace(plan=positions, start=start[0], start_accel=start[1])
            state = state.replace(age=0, failsafe=True, attention=_no_attention(scene, cfg))
            decision = dict(decided=True, failsafe=True, critical=True)
        elif state.plan is None or state.age >= self.execute:
            state, positions, feasible, cold = self._plan(state, scene)
            positions, braked = failsafe.safeguard(positions, feasible, scene, cfg)
            state = state.replace(plan=positions, start=start[0], start_accel=start[1])
            state = state.replace(age=0, failsafe=bool(braked))
            if braked:
                state = state.replace(attention=_no_attention(scene, cfg))
            decision = dict(decided=True, feasible=bool(feasible), cold=cold, failsafe=bool(braked))
        else:
            state = self._rebase(state, scene)
            decision = dict(decided=False)
        plan = np.asarray(state.plan, np.float64)
        j = state.age + 1
        state = state.replace(age=j)
        return state, Command(
            target=plan[j],
            velocity=(plan[j] - plan[j - 1]) / cfg.dt,
            plan=plan,
            attention=np.asarray(state.attention[j - 1]),
            ms=1e3 * (time.perf_counter() - t0) if decision["decided"] else 0.0,
            **decision,
        )

    def _rebase(self, state: State, scene: Scenario) -> State:
        """The plan moved with the scene's frame: when the scene's ego is more
        than ``FRAME_JUMP`` from where the plan put it, the rest of the plan
        continues from the ego as the scene has it."""
        here = np.asarray(state.plan, np.float64)[state.age]
        jump = np.asarray(scene.ego[:2], np.float64) - here
        if np.hypot(*jump) <= FRAME_JUMP:
            return state
        start = np.asarray(state.start, np.float64).copy()
        start[:2] += jump
        return state.replace(
            plan=np.asarray(state.plan, np.float64) + jump, start=jnp.asarray(start, jnp.float32)
        )

    def warmup(self, template: Scenario, key: jax.Array | int | None = None) -> float:
        """Compiles what ``step`` runs for scenes of ``template``'s shapes
        (the planner, its feasibility test, the fail-safe) by stepping once
        on it; returns the seconds it took. The first ``step`` of a run is
        then as fast as the others (STG compiles for about a minute on a
        2-core CPU, less from JAX's persistent cache)."""
        t0 = time.perf_counter()
        state, _ = self.step(self.init(key), template)
        fail_safe_jit(template, self.cfg.horizon, self.cfg.dt).block_until_ready()
        jax.block_until_ready(state.plan)
        return time.perf_counter() - t0

    def ego(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """The commanded ego after the executed steps: (4,) (s, d, v_s, v_d)
        [m, m/s] and (2,) acceleration [m/s^2], from the plan's differences.

        The speed means what the plan's scene meant (``State.instantaneous``):
        the last step's mean, or the speed now, between the means of the
        steps before and after (their midpoints lie half a step either side),
        with the acceleration between them.
        """
        plan, j, dt = np.asarray(state.plan, np.float64), state.age, self.cfg.dt
        start = np.asarray(state.start, np.float64)
        vel = (plan[j] - plan[j - 1]) / dt
        if state.instantaneous:
            if j + 1 < len(plan):
                after = (plan[j + 1] - plan[j]) / dt
            else:  # the plan's last step: the acceleration of the step before held
                before = (plan[j - 1] - plan[j - 2]) / dt if j >= 2 else start[2:]
                after = 2 * vel - before
            return np.concatenate([plan[j], (vel + after) / 2]), (after - vel) / dt
        prev = (plan[j - 1] - plan[j - 2]) / dt if j >= 2 else start[2:]
        return np.concatenate([plan[j], vel]), (vel - prev) / dt


class World(Protocol):
    """A simulator that ``loop`` drives, one step of ``dt`` at a time."""

    def scene(self, ego: np.ndarray, ego_accel: np.ndarray) -> Scenario | None:
        """The planner's scene now, the ego at ``ego`` (4,) [m, m/s] with
        ``ego_accel`` (2,) [m/s^2]; None once the world cannot go on."""

    def advance(self, command: Command) -> bool:
        """Puts the ego at ``command.target`` and steps the world by ``dt``;
        False once it cannot go on."""


@dataclasses.dataclass(frozen=True)
class Trace:
    """What ``loop`` commanded (host numpy).

    Attributes:
      commands: (T,) one ``Command`` per executed step.
      steps: (R,) the step index of each decision; decisions: (R,) their
        ``Command``s; scenes: (R,) the scene each was made from.
    """

    commands: tuple[Command, ...]
    steps: np.ndarray
    decisions: tuple[Command, ...]
    scenes: tuple[Scenario, ...]

    def field(self, name: str) -> np.ndarray:
        """(R,) one field of every decision (``feasible``, ``cold``, ...)."""
        return np.asarray([getattr(c, name) for c in self.decisions])


def loop(
    world: World,
    controller: Controller,
    ego: np.ndarray,
    ego_accel: np.ndarray,
    steps: int,
    key: jax.Array | int | None = None,
) -> Trace:
    """Drives ``world`` for up to ``steps`` steps from the ego's ``ego`` (4,)
    and ``ego_accel`` (2,): the world's scene, a controller step, the world's
    step; the ego's next state is the commanded one (``Controller.ego``).
    Ends early when the world cannot go on."""
    state = controller.init(key)
    ego, ego_accel = np.asarray(ego, np.float64), np.asarray(ego_accel, np.float64)
    commands, at, decisions, scenes = [], [], [], []
    for k in range(steps):
        scene = world.scene(ego, ego_accel)
        if scene is None:
            break
        state, command = controller.step(state, scene)
        if command.decided:
            at.append(k)
            decisions.append(command)
            scenes.append(scene)
        commands.append(command)
        ego, ego_accel = controller.ego(state)
        if not world.advance(command):
            break
    return Trace(tuple(commands), np.asarray(at, int), tuple(decisions), tuple(scenes))
