"""Data contracts of stgjax: the scenario, limit, plan and metric pytrees.

Arrays are float32 and shapes are given for one scenario; a batch adds a
leading axis to every array leaf. Positions are Frenet (s, d) in metres of the
scenario's reference path (d positive to the left), speeds m/s, time step
``PlannerConfig.dt`` seconds, ``N = PlannerConfig.horizon`` steps.

Validation happens here, on the host, before anything is traced: every bad
input raises ``ValueError`` naming the field and what to do about it.

Where a pytree lives: the contracts that cross modules (what users pass in and
get back) live here; a pytree used by one producer and its callers lives with
that producer (``objective.Rollout``, ``behavior.Constraints``,
``frenet.ReferencePath``, ``baselines.mfp.MFPPlan``, ``replay.Drive``).
The configs are in ``config``, the host builders in ``builders``.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import frenet


class Task(enum.IntEnum):
    """The paper's two tasks (§IV-A), stored as ``Scenario.task`` (int32)."""

    DTT = 0  # driving through traffic
    FSPS = 1  # follow a specific path and speed


DTT, FSPS = Task.DTT, Task.FSPS
TASKS = {t.name: int(t) for t in Task}

DEFAULT_MAX_ACTORS = 24  # A, actor slots
DEFAULT_CAR_SIZE = (4.5, 1.8)  # (length, width) [m], also of empty slots
MIN_MAX_ACTORS = 20
DEFAULT_MAX_LANES = 6
# m: beyond it float32 spacing exceeds 1 mm (np.spacing(np.float32(16384)) = 2e-3)
S_LIMIT = 16384.0


# Limits that may be inf: no bound
UNBOUNDED = ("curvature_rate_max", "accel_power")


@flax.struct.dataclass
class Limits:
    """Safety, comfort and road-regulation parameters of Routine 1 (scalars, float32).

    Attributes:
      v_max, v_min: road speed limits [m/s].
      v_rec: recommended speed [m/s] (the FSPS target).
      a_max_long, a_max_lat: comfort accelerations [m/s^2].
      s_safe: the paper's safety gap to the lead / rear actor, bumper to
        bumper [m] (``safety`` rule ``"paper"``).
      t_response: rho, the response time of the RSS safe distance [s]: the
        closed loop replans every 0.5 s, so a lead's braking is seen and
        answered within it.
      a_brake: the ego's braking the safe distance counts on [m/s^2]: the
        fail-safe's emergency deceleration, 8 m/s^2, in the range of automatic
        emergency braking on a dry road.
      a_brake_lead: a lead's maximum braking [m/s^2], 8 m/s^2 (SUMO's
        default emergencyDecel of a passenger car is 9; 8 is the stress
        events' braking).
      s_stop: the standstill gap of the safe distance [m]: SUMO reports a
        collision below a vehicle's minGap (2.5 m by default), plus 0.5 m.
      curvature_rate_max: how fast the vehicle can change the curvature of
        its path [1/(m s)]: a single-track vehicle's steering rate over its
        wheelbase (about 0.4 rad/s / 2.6 m = 0.155 for a passenger car). At
        speed v it bounds the lateral jerk by v^2 curvature_rate_max, which
        binds at low speed. inf (the default): no bound, as for SUMO's
        vehicles, which have no steering; a world that knows its vehicle's
        steering sets it (``stgjax.commonroad`` from the vehicle model).
      accel_power: the vehicle's drive power per mass [m^2/s^3]: at speed v
        its forward acceleration is at most accel_power / v, also when
        Routine 1 doubles a_max_long (CommonRoad's vehicle models: a_max
        v_switch, 84 for the BMW 320i, so 3.4 m/s^2 at 25 m/s). inf (the
        default): no bound.
    """

    v_max: jax.Array
    v_min: jax.Array
    v_rec: jax.Array
    a_max_long: jax.Array
    a_max_lat: jax.Array
    s_safe: jax.Array
    t_response: jax.Array
    a_brake: jax.Array
    a_brake_lead: jax.Array
    s_stop: jax.Array
    curvature_rate_max: jax.Array
    accel_power: jax.Array

    @classmethod
    def create(
        cls,
        v_max: float = 80 / 3.6,
        v_min: float = 0.0,
        v_rec: float | None = None,
        a_max_long: float = 3.0,
        a_max_lat: float = 1.5,
        s_safe: float = 10.0,
        t_response: float = 0.5,
        a_brake: float = 8.0,
        a_brake_lead: float = 8.0,
        s_stop: float = 3.0,
        curvature_rate_max: float = float("inf"),
        accel_power: float = float("inf"),
    ) -> Limits:
        """Validated limits; ``v_rec`` defaults to ``v_max``."""
        v_rec = v_max if v_rec is None else v_rec
        values = dict(
            v_max=v_max,
            v_min=v_min,
            v_rec=v_rec,
            a_max_long=a_max_long,
            a_max_lat=a_max_lat,
            s_safe=s_safe,
            t_response=t_response,
            a_brake=a_brake,
            a_brake_lead=a_brake_lead,
            s_stop=s_stop,
            curvature_rate_max=curvature_rate_max,
            accel_power=accel_power,
        )
        for name, value in values.items():
            if np.isnan(value) or (not np.isfinite(value) and name not in UNBOUNDED):
                raise ValueError(f"limits.{name}={value} must be finite")
            if value < 0:
                raise ValueError(f"limits.{name}={value} must be >= 0")
        for name in ("v_max", "a_max_long", "a_max_lat", "a_brake", "a_brake_lead", *UNBOUNDED):
            if values[name] <= 0:
                raise ValueError(f"limits.{name}={values[name]} must be > 0")
        if v_min > v_max:
            raise ValueError(f"limits.v_min={v_min} exceeds limits.v_max={v_max}: swap them")
        if v_rec > v_max:
            raise ValueError(
                f"limits.v_rec={v_rec} exceeds limits.v_max={v_max}: the recommended speed "
                "must be legal; lower v_rec or raise v_max"
            )
        return cls(**{k: jnp.float32(v) for k, v in values.items()})


LIMIT_FIELDS = tuple(f.name for f in dataclasses.fields(Limits))


@flax.struct.dataclass
class Scenario:
    """One planning problem in the Frenet frame of ``reference_path``.

    Attributes:
      ego: (4,) (s, d, s_dot, d_dot) at k = 0 [m, m, m/s, m/s].
      ego_accel: (2,) (s_ddot, d_ddot) at k = 0 [m/s^2].
      ego_size: (2,) (length, width) [m].
      actors: (N+1, A, 2) (s, d) of each actor slot's centre at k = 0..N [m].
      actor_speed: (N+1, A) longitudinal speed [m/s].
      actor_valid: (N+1, A) bool, the slot holds a real actor at that step.
      actor_size: (A, 2) (length, width) [m].
      d_lower, d_upper: () bounds of the ego centre's d, so that its body stays
        on the road [m].
      lane_width: () [m].
      lane_centers: (L,) d of each lane centre [m]; lane_valid: (L,) bool.
      limits: Routine 1 parameters.
      task: () int32, ``DTT`` (0) or ``FSPS`` (1).
      reference_path: the Frenet frame's polyline.
      recorded: (N+1, 2) the ego's recorded trajectory [m] (in the SUMO
        scenarios SUMO's own SL2015 driver);
        recorded_valid: () bool, False when the scenario has none.
      dt: () the time step of the recording [s]; it must equal
        ``PlannerConfig.dt`` (checked when planning).
      instantaneous: () bool, what the ego's speed ``ego[2:]`` means: True,
        the speed at k = 0 (a vehicle's speedometer, CommonRoad's states,
        highway-env); False, the mean over the last step (SUMO's default
        Euler update moves a vehicle by the speed it reports). Every step
        after the first is a mean over its step, so from an instantaneous
        speed the first step's acceleration acts over half a step
        (``step_intervals``).
      meta: host-side description (density, seed, SUMO ids, net file), a tuple
        of (key, value) pairs; not a pytree leaf.
    """

    ego: jax.Array
    ego_accel: jax.Array
    ego_size: jax.Array
    actors: jax.Array
    actor_speed: jax.Array
    actor_valid: jax.Array
    actor_size: jax.Array
    d_lower: jax.Array
    d_upper: jax.Array
    lane_width: jax.Array
    lane_centers: jax.Array
    lane_valid: jax.Array
    limits: Limits
    task: jax.Array
    reference_path: frenet.ReferencePath
    recorded: jax.Array
    recorded_valid: jax.Array
    dt: jax.Array
    instantaneous: jax.Array
    meta: tuple = flax.struct.field(pytree_node=False, default=())

    @property
    def horizon(self) -> int:
        """N, the number of planning steps the actor arrays cover."""
        return self.actors.shape[-3] - 1

    @property
    def max_actors(self) -> int:
        """A, the padding budget of actor slots."""
        return self.actors.shape[-2]

    @property
    def info(self) -> dict:
        """``meta`` as a dict."""
        return dict(self.meta)

    def validate(self) -> Scenario:
        """Checks shapes, finiteness, sizes and the ego's place on the road, on
        the host (``validate.scenario``); returns self.

        Works for one scenario and for a batch (any leading axes).

        Raises:
          ValueError: naming the field at fault.
        """
        from stgjax.core import validate

        validate.scenario(self)
        return self


def step_intervals(instantaneous: jax.Array, horizon: int, dt: float) -> jax.Array:
    """(N,) the time over which each step's change of speed acts [s].

    A plan's speeds are step means, (p_k - p_{k-1}) / dt, the speeds at the
    steps' midpoints, so between two of them lies one dt. An instantaneous
    initial speed (``Scenario.instantaneous``) is the speed at k = 0, half a
    step before the first midpoint: the first step's acceleration is
    (v_1 - v_0) / (dt / 2), the mean speed of the first step v_0 + a_1 dt / 2,
    as for any continuous motion with constant acceleration over it. A step
    mean (SUMO) is a full dt before it.

    Args:
      instantaneous: () bool; horizon: N; dt: [s].
    """
    first = jnp.where(instantaneous, 0.5 * dt, dt)
    return jnp.full((horizon,), dt, jnp.float32).at[0].set(first)


@flax.struct.dataclass
class Plan:
    """A planned trajectory of the ego.

    Attributes:
      positions: (N+1, 2) (s, d), k = 0 is the ego's start [m]: the best
        iterate's rollout (smoothed with ``PlannerConfig.smooth``).
      velocities: (N+1, 2) (s_dot, d_dot) [m/s], by finite differences.
      accelerations: (N+1, 2) [m/s^2]; jerk: (N+1, 2) [m/s^3].
      attention: (N, A) ego<-actor attention coefficients (last layer, mean
        over heads), 0 on empty slots.
      loss: () U_total of the returned plan (eq. 21).
      objective: () what the optimiser minimised for it: U_total plus the
        comfort term (``PlannerConfig.comfort``).
      loss_history: (K,) the objective at each optimiser step of the attempt
        the plan comes from; NaN after an early stop.
      feasible: () bool, the returned plan passed ``metrics.evaluate``.
      best_iter: () int32, the optimiser step the plan comes from (``steps``
        of its attempt = the final weights).
      steps: () int32, optimiser steps taken, over all attempts.
      params: the network weights that produced the plan (for warm starts).
      opt_state: the optimiser state after the last step (for warm starts).
      attempts: () int32, initialisations tried (``starts`` + restarts used;
        ``plan_warm``: those from scratch, 0 when its warm plan was feasible).
    """

    positions: jax.Array
    velocities: jax.Array
    accelerations: jax.Array
    jerk: jax.Array
    attention: jax.Array
    loss: jax.Array
    objective: jax.Array
    loss_history: jax.Array
    feasible: jax.Array
    best_iter: jax.Array
    steps: jax.Array
    params: Any
    opt_state: Any
    attempts: jax.Array


@flax.struct.dataclass
class Metrics:
    """Scores of one trajectory (paper §IV-C; docs/design.md, "Feasibility").

    Attributes:
      risk: time mean of U_o over k = 1..N.
      discomfort: time mean of |J| [m/s^3].
      distance: s_N - s_0 [m].
      collision: bool, a rectangle overlap with a valid actor at some k >= 1.
      kinematic_ok: bool, speed window, accelerations and road bounds hold.
      keeps_distance: bool, no step takes the ego deeper into a lead's safe
        distance (``metrics.distance_violations``).
      feasible: bool, no collision, kinematic_ok and keeps_distance.
      ttc_min: smallest time-to-collision with an actor ahead in the ego's
        path [s] (inf when never closing).
      max_accel_long, max_accel_lat: max |s_ddot|, |d_ddot| [m/s^2].
      max_jerk: max |J| [m/s^3].
    """

    risk: jax.Array
    discomfort: jax.Array
    distance: jax.Array
    collision: jax.Array
    kinematic_ok: jax.Array
    keeps_distance: jax.Array
    feasible: jax.Array
    ttc_min: jax.Array
    max_accel_long: jax.Array
    max_accel_lat: jax.Array
    max_jerk: jax.Array
