"""Closed loop along a CommonRoad recording (``drive``).

The controller (``control.Controller``, ``control.closed_loop_config()``)
drives the ego while the recorded traffic replays around it: every step the
world observes the obstacles where the recording has them (``read.tracks``),
the scene predicts them as a live world's does (``base.LiveWorld.scene``: the
measured acceleration and lateral speed held), and the ego moves to the
commanded position; it replans on the file's steps nearest 0.5 s.
The recorded traffic does not react to the ego, so a follower that drives
into it from behind is told apart from a collision the ego causes
(``collisions``). The executed trajectory is written as a CommonRoad
solution and checked with CommonRoad's tools like an open-loop plan.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from commonroad.common.solution import Solution
from commonroad.geometry.shape import Rectangle
from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
    create_collision_object,
)
from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

from stgjax.commonroad.read import VEHICLE, Problem, recording_steps, tracks
from stgjax.commonroad.solve import check, solution
from stgjax.core import control, predict
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario
from stgjax.worlds import base

DEFAULT_PREDICTOR = predict.held_acceleration(predict.ACCEL_HOLD)


class RecordingWorld(base.LiveWorld):
    """A ``control.World`` of a CommonRoad recording: the obstacles where the
    file has them, step by step; the ego where the controller puts it."""

    def __init__(
        self,
        scenario: Scenario,
        problem: Problem,
        cfg: PlannerConfig,
        steps: int,
        predictor: predict.Predictor = DEFAULT_PREDICTOR,
        lateral_hold: float = predict.LATERAL_HOLD,
    ):
        self.template, self.cfg, self.steps = scenario, cfg, steps
        self.predictor, self.lateral_hold = predictor, lateral_hold
        pp = problem.planning_problems.planning_problem_dict[problem.planning_problem_id]
        t0 = int(pp.initial_state.time_step)
        self.sd, self.along, self.valid, self.size, ids = tracks(
            problem.scenario, scenario.reference_path, t0, steps, cfg.dt
        )
        self.ids = [str(i) for i in ids]
        self.ego_sd = np.asarray(scenario.ego[:2], np.float64)
        self.ego_speed = float(scenario.ego[2])
        self.ego_size = np.asarray(scenario.ego_size, np.float64)
        self.k = 0
        super().__init__(self.observe())

    def observe(self) -> base.Observation:
        """The ego and the obstacles recorded now, in the Frenet frame."""
        k, on = self.k, self.valid[self.k]
        before = max(k - 1, 0)
        both = on & self.valid[before]
        accel = np.where(both, (self.along[k] - self.along[before]) / self.cfg.dt, 0.0)
        return base.Observation(
            ego_sd=self.ego_sd.copy(),
            ego_speed=self.ego_speed,
            ids=[i for i, v in zip(self.ids, on, strict=True) if v],
            sd=self.sd[k, on],
            along=self.along[k, on],
            accel=accel[on],
            size=self.size[on],
        )

    def ended_at(self, ego: np.ndarray) -> bool:
        """The recording ends, or the horizon would run past the path's end."""
        if self.k >= self.steps:
            self.ended = "end of recording"
            return True
        reach = ego[0] + max(ego[2], 0.0) * self.cfg.horizon * self.cfg.dt
        if reach > float(self.template.reference_path.length):
            self.ended = "end of road"
            return True
        return False

    def advance(self, command: control.Command | None) -> bool:
        """The ego to the commanded position, the recording one step on."""
        self.ego_sd = np.asarray(command.target, np.float64)
        self.ego_speed = float(command.velocity[0])
        self.k += 1
        obs = self.observe()
        met = base.conflict(obs, self.ego_size, self.template, self.cfg)
        self.record(obs, command.target, base.overlaps(obs, self.ego_size), met)
        return True


def collisions(sol: Solution, problem: Problem) -> list[dict]:
    """Every obstacle the solution's ego overlaps (CommonRoad's collision
    objects): the first time step of contact and whether the obstacle was
    behind the ego then (its centre behind the ego's along the ego's
    heading), a recorded follower that drives into an ego it cannot see."""
    shape = VehicleDynamics.KS(VEHICLE).shape
    first: dict[int, dict] = {}
    for st in sol.planning_problem_solutions[0].trajectory.state_list:
        body = Rectangle(shape.length, shape.width, center=st.position, orientation=st.orientation)
        ego = create_collision_object(body)
        heading = np.array([np.cos(st.orientation), np.sin(st.orientation)])
        for ob in problem.scenario.dynamic_obstacles:
            occupied = ob.occupancy_at_time(st.time_step)
            if ob.obstacle_id in first or occupied is None:
                continue
            if create_collision_object(occupied.shape).collide(ego):
                centre = np.asarray(ob.state_at_time(st.time_step).position, np.float64)
                behind = float((centre - st.position) @ heading) < 0.0
                first[ob.obstacle_id] = dict(
                    time_step=st.time_step, obstacle=ob.obstacle_id, behind=behind
                )
    return sorted(first.values(), key=lambda c: c["time_step"])


@dataclasses.dataclass(frozen=True)
class Drive:
    """A closed loop along a recording: the ``base.Run``, its executed
    trajectory as a CommonRoad ``solution``, CommonRoad's verdicts on it
    (``solve.check``) and its ``collisions`` (``ego_caused``: one with an
    obstacle not behind the ego)."""

    run: base.Run
    solution: Solution
    commonroad: dict
    collisions: list
    ego_caused: bool


def drive(
    scenario: Scenario,
    problem: Problem,
    planner: str = "STG",
    cfg: PlannerConfig | None = None,
    *,
    duration: float | None = None,
    execute: int | None = None,
    replan_iters: int = 5,
    key: jax.Array | int | None = None,
) -> Drive:
    """Drives the ego along the recording for ``duration`` s (None: as long as
    the obstacles are recorded) with ``planner`` ("STG", "MFP" or a function
    ``Scenario -> (N+1, 2)``), replanning every ``execute`` steps (None: the
    whole file steps nearest 0.5 s, so that a decision, and a fail-safe's
    braking, starts where a step of the solution does: KS holds its inputs
    over each of the file's steps).

    ``read(file, duration=...)`` gives a reference path long enough; ``cfg``
    defaults to ``control.closed_loop_config()`` at the scenario's horizon.
    """
    cfg = control.closed_loop_config(horizon=scenario.horizon) if cfg is None else cfg
    pp = problem.planning_problems.planning_problem_dict[problem.planning_problem_id]
    steps = recording_steps(problem.scenario, int(pp.initial_state.time_step), cfg.dt)
    if duration is not None:
        steps = min(steps, int(round(duration / cfg.dt)))
    if steps < 1:
        raise ValueError(f"the recording holds no step of {cfg.dt} s after the start")
    every = int(round(problem.scenario.dt / cfg.dt))
    if execute is None:
        execute = max(every, int(round(0.5 / cfg.dt / every)) * every)
    world = RecordingWorld(scenario, problem, cfg, steps)
    controller = control.Controller(planner, cfg, execute, replan_iters)
    ego, accel = np.asarray(scenario.ego), np.asarray(scenario.ego_accel)
    trace = control.loop(world, controller, ego, accel, steps, key)
    run = base.pack(controller.name, cfg.dt, world, trace)
    executed = run.commanded[: (len(run.commanded) - 1) // every * every + 1]
    sol = solution(executed, scenario, problem, cfg.dt)
    found = collisions(sol, problem)
    return Drive(run, sol, check(sol, problem), found, any(not c["behind"] for c in found))


__all__ = ["Drive", "RecordingWorld", "collisions", "drive"]
