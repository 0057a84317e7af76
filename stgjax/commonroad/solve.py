"""Plan a CommonRoad problem, write the plan as a solution and check it.

``plan`` gives the (N+1, 2) Frenet positions of STG or MFP; ``solution``
turns them into a CommonRoad ``Solution`` (KS states of ``read.VEHICLE``,
at the scenario's own time step); ``check`` runs CommonRoad's collision,
kinematic-feasibility and road-boundary checks on it; ``verdict`` is
stgjax's own feasibility with the rule that failed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from commonroad.common.solution import (
    CommonRoadSolutionWriter,
    CostFunction,
    PlanningProblemSolution,
    Solution,
    VehicleModel,
)
from commonroad.prediction.prediction import TrajectoryPrediction
from commonroad.scenario.state import KSState
from commonroad.scenario.trajectory import Trajectory
from commonroad_dc.boundary import boundary
from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
    create_collision_checker,
    create_collision_object,
)
from commonroad_dc.feasibility import solution_checker
from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

import stgjax
from stgjax.baselines import mfp_plan
from stgjax.commonroad.read import VEHICLE, Problem
from stgjax.core import frenet, metrics
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario

PLANNERS = ("STG", "MFP")


def plan(
    scenario: Scenario, planner: str = "STG", cfg: PlannerConfig | None = None, key: Any = None
) -> np.ndarray:
    """(N+1, 2) Frenet positions [m] of ``planner`` ("STG" or "MFP")."""
    cfg = PlannerConfig() if cfg is None else cfg
    if planner == "STG":
        return np.asarray(stgjax.plan(scenario, cfg, key).positions, np.float64)
    if planner == "MFP":
        return np.asarray(mfp_plan(scenario, cfg).positions, np.float64)
    raise ValueError(f"planner={planner!r}: use one of {PLANNERS}")


def verdict(positions: np.ndarray, scenario: Scenario, cfg: PlannerConfig | None = None) -> dict:
    """stgjax's feasibility of a plan: ``feasible``, the first rule it breaks
    (``why``: one of ``metrics.RULES``) and the first step k of k -> k+1 where
    it does (``step``)."""
    cfg = PlannerConfig() if cfg is None else cfg
    why, step = metrics.explain(positions, scenario, cfg)
    return dict(feasible=why is None, why=why, step=step)


def rear_axle(
    xy: np.ndarray, dt: float, yaw0: float, b: float, substeps: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """The heading [rad] and rear-axle speed [m/s] at each of the (P, 2)
    centre points of a kinematic single-track vehicle, whose rear axle lies
    ``b`` behind its centre and moves along its heading (no slip there).

    The centre then moves at c' = v u + b yaw' u_perp (u the heading's unit
    vector), so yaw' = (c' . u_perp) / b, integrated from ``yaw0`` with the
    centre's step velocities, and v = c' . u."""
    vel = np.diff(xy, axis=0) / dt
    yaw = np.empty(len(xy))
    yaw[0] = yaw0
    for k, (vx, vy) in enumerate(vel):
        y = yaw[k]
        for _ in range(substeps):
            y += (-vx * np.sin(y) + vy * np.cos(y)) / b * (dt / substeps)
        yaw[k + 1] = y
    at = np.concatenate([vel[:1], 0.5 * (vel[1:] + vel[:-1]), vel[-1:]])  # at each point
    speed = at[:, 0] * np.cos(yaw) + at[:, 1] * np.sin(yaw)
    return yaw, speed


def _ks_states(
    positions: np.ndarray, scenario: Scenario, problem: Problem, dt: float
) -> list[KSState]:
    """KS states of the plan at the scenario's own time step: the centre's
    position, the heading of the rear axle's motion, the rear axle's speed
    and the steering angle of the yaw rate (atan(wheelbase * yaw rate /
    speed))."""
    xy = np.asarray(
        frenet.to_cartesian(jnp.asarray(positions, jnp.float32), scenario.reference_path)
    )
    xy = xy.astype(np.float64)
    init = problem.planning_problems.planning_problem_dict[
        problem.planning_problem_id
    ].initial_state
    xy[0] = np.asarray(init.position, np.float64)  # the solution starts where the problem does
    p = VehicleDynamics.KS(VEHICLE).parameters
    yaw, speed = rear_axle(xy, dt, float(init.orientation), float(p.b))
    speed[0] = float(init.velocity)
    steer = np.arctan((p.a + p.b) * np.gradient(yaw, dt) / np.maximum(speed, 0.5))
    steer = np.clip(steer, p.steering.min, p.steering.max)
    steer[0] = 0.0  # the problem's initial state has no steering angle
    every = int(round(problem.scenario.dt / dt))
    if not np.isclose(every * dt, problem.scenario.dt):
        raise ValueError(
            f"the scenario's time step {problem.scenario.dt} s is not a multiple of the "
            f"planner's {dt} s; plan with PlannerConfig(dt=...) that divides it"
        )
    at = np.arange(0, len(xy), every)
    rear = xy[at] - p.b * np.stack([np.cos(yaw[at]), np.sin(yaw[at])], -1)
    speed = _step_speeds(rear, problem.scenario.dt, speed[at])
    t0 = int(init.time_step)
    return [
        KSState(
            time_step=t0 + i,
            position=xy[k],
            steering_angle=float(steer[k]),
            velocity=float(speed[i]),
            orientation=float(yaw[k]),
        )  # fmt: skip
        for i, k in enumerate(at)
    ]


def _step_speeds(rear: np.ndarray, dt: float, guess: np.ndarray, weight: float = 1.0) -> np.ndarray:
    """(K,) speeds at the (K, 2) rear-axle points, ``dt`` apart, that KS's
    constant acceleration over each step carries from point to point: the
    least-squares solution of (v_k + v_k+1) dt / 2 = |rear_k+1 - rear_k|, with
    v_0 = ``guess[0]`` fixed and ``weight`` pulling the others towards
    ``guess`` (central differences, which miss by a fraction of a step's
    change of acceleration: centimetres at 25 m/s, against the checker's 2 cm)."""
    n = len(rear) - 1
    chord = np.linalg.norm(np.diff(rear, axis=0), axis=1) * 2 / dt  # v_k + v_k+1
    a = np.zeros((2 * n, n))
    b = np.zeros(2 * n)
    for k in range(n):  # unknowns v_1 .. v_n
        if k > 0:
            a[k, k - 1] = 1.0
        a[k, k] = 1.0
        b[k] = chord[k] - (guess[0] if k == 0 else 0.0)
    a[n:] = weight * np.eye(n)
    b[n:] = weight * guess[1:]
    rest = np.linalg.lstsq(a, b, rcond=None)[0]
    return np.concatenate([guess[:1], rest])


def solution(
    positions: np.ndarray, scenario: Scenario, problem: Problem, dt: float = 0.1
) -> Solution:
    """The plan as a CommonRoad ``Solution``: a KS state trajectory of
    ``read.VEHICLE`` for the planned problem."""
    states = _ks_states(positions, scenario, problem, dt)
    pps = PlanningProblemSolution(
        planning_problem_id=problem.planning_problem_id,
        vehicle_model=VehicleModel.KS,
        vehicle_type=VEHICLE,
        cost_function=CostFunction.WX1,
        trajectory=Trajectory(initial_time_step=states[0].time_step, state_list=states),
    )
    return Solution(problem.scenario.scenario_id, [pps])


def _ego(sol: Solution) -> Any:
    """The solution's ego as a time-variant collision object (its KS shape)."""
    pps = sol.planning_problem_solutions[0]
    shape = VehicleDynamics.from_model(pps.vehicle_model, pps.vehicle_type).shape
    return create_collision_object(TrajectoryPrediction(trajectory=pps.trajectory, shape=shape))


def check(sol: Solution, problem: Problem) -> dict[str, bool]:
    """CommonRoad's verdicts on a solution: collision_free (no obstacle
    overlaps the ego at any step), kinematic (the KS model of the vehicle type
    reproduces every step: ``solution_checker.solution_feasible``) and on_road
    (the ego's body crosses no road boundary: the boundary's oriented
    rectangles, ``boundary.create_road_boundary_obstacle``, which needs no
    triangulation package)."""
    ego = _ego(sol)
    out = {"collision_free": not create_collision_checker(problem.scenario).collide(ego)}
    road = boundary.create_road_boundary_obstacle(
        problem.scenario, method="obb_rectangles", return_scenario_obstacle=False
    )
    out["on_road"] = not road.collide(ego)
    try:
        feasible = solution_checker.solution_feasible(
            sol, problem.scenario.dt, problem.planning_problems
        )
        out["kinematic"] = bool(all(v[0] for v in feasible.values()))
    except solution_checker.SolutionCheckerException:
        out["kinematic"] = False
    return out


def cartesian(sol: Solution) -> np.ndarray:
    """(K, 2) the centre positions of a solution's states [m]."""
    states = sol.planning_problem_solutions[0].trajectory.state_list
    return np.asarray([s.position for s in states], np.float64)


def write(sol: Solution, folder: str | Path, name: str) -> Path:
    """Writes ``sol`` as ``folder/name`` (CommonRoad's XML); returns the path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    CommonRoadSolutionWriter(sol).write_to_file(str(folder), name, overwrite=True)
    return folder / name
