"""Closed loop in highway-env (the gymnasium highway simulator with IDM/MOBIL
traffic): a ``control.World`` of its road (``HighwayWorld``) and ``drive``.

An optional extra: ``pip install -e ".[highway]"``. The simulator's
``highway-v0`` road is a straight multi-lane highway along x (4 m lanes,
5 x 2 m cars, 10 km long); its other vehicles are IDM drivers that change
lanes with MOBIL, and they see the ego (they brake behind it, they let it
in). ``drive`` steps the road at 10 Hz (``simulation_frequency``), moves the
ego to the controller's commanded position every step (position, heading,
speed: the way ``sumo_drive`` moves SUMO's ego), and records what it observed
(``base.LiveWorld``), so that ``scores.score`` scores it as it scores SUMO base.
Planners: ``"STG"``, ``"MFP"``, ``"IDM"`` (highway-env's own IDM/MOBIL
driver drives the ego: the reference), or a function ``Scenario -> (N+1, 2)``.

The Frenet frame is that of the middle lane: s = x, d = y - y_middle (the
road is straight; ``frenet.to_frenet`` gives the same, tested). The ego moves
from stgjax import extras

extras.need("highway", "stgjax.worlds.highway (the highway-env closed loop)")

from commanded position to commanded position at the step's mean velocity,
so its scenes' speeds are step means (``Scenario.instantaneous`` False), as
SUMO's.

Not for: SUMO (``sumo_drive``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from stgjax.core import builders, control, predict
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Limits, Scenario
from stgjax.worlds import base

LANE_WIDTH = 4.0  # highway-env's StraightLane.DEFAULT_WIDTH [m]
CAR_SIZE = (5.0, 2.0)  # its Vehicle.LENGTH, Vehicle.WIDTH [m]
V_MAX = 30.0  # [m/s], the top of highway-env's reward_speed_range: its fast IDM drivers' speed
AROUND = 100.0  # actors are observed within this distance of the ego [m]
ROAD_END = 10_000.0  # highway-v0's lanes end at x = 10 km [m]
DENSITIES = {  # highway-v0's vehicles_count and vehicles_density per density
    "low": (20, 0.6),
    "medium": (35, 1.0),
    "high": (50, 1.5),
}
PLANNERS = ("STG", "MFP", "IDM")
DEFAULT_PREDICTOR = predict.held_acceleration(predict.ACCEL_HOLD)


def make_env(density: str, seed: int, lanes: int = 3) -> Any:
    """highway-v0 at 10 Hz, reset with ``seed``; returns the unwrapped env."""
    import gymnasium
    import highway_env  # noqa: F401  (registers the environments)

    if density not in DENSITIES:
        raise ValueError(f"density={density!r}: use one of {', '.join(DENSITIES)}")
    count, spread = DENSITIES[density]
    config = dict(
        simulation_frequency=10, policy_frequency=10, lanes_count=lanes,
        vehicles_count=count, vehicles_density=spread, duration=10**6,
    )  # fmt: skip
    env = gymnasium.make("highway-v0", config=config)
    env.reset(seed=int(seed))
    return env.unwrapped


def _y_middle(env: Any) -> float:
    lanes = env.road.network.lanes_list()
    ys = sorted(float(lane.start[1]) for lane in lanes)
    return float(np.median(ys))


def template(env: Any, cfg: PlannerConfig) -> Scenario:
    """The scene template of the env's road: its lanes, car size, limits and
    the middle lane as the reference path (``scenes.scene_at`` fills it)."""
    y0 = _y_middle(env)
    centres = sorted(float(lane.start[1]) - y0 for lane in env.road.network.lanes_list())
    ego = env.vehicle
    return builders.make_scenario(
        [float(ego.position[0]), float(ego.position[1]) - y0, float(ego.speed), 0.0],
        ego_size=CAR_SIZE,
        lane_centers=centres,
        lane_width=LANE_WIDTH,
        limits=Limits.create(v_max=V_MAX),
        reference_path=np.array([[0.0, y0], [ROAD_END, y0]]),
        horizon=cfg.horizon,
        dt=cfg.dt,
        # the world moves the ego to the commanded positions and reports the
        # executed step's velocity: its speed is the last step's mean
        instantaneous=False,
        meta={"world": "highway-env"},
    )


class _Stress:
    """Scripted events (``base.Event``: a lead braking to a stop, a car in the
    next lane cutting in) applied to highway-env's vehicles, and what each
    met: the step it engaged, the gap and speeds then, and whether braking at
    the emergency ``limits.a_brake`` from then avoids a collision (as SUMO's
    ``worlds.sumo``)."""

    def __init__(self, events, template: Scenario, dt: float):
        self.events, self.dt = tuple(events), dt
        self.ego_size = np.asarray(template.ego_size, np.float64)
        self.limits, self.lane_width = template.limits, float(template.lane_width)
        self.records = [dict(kind=e.kind, time=e.time, actor=None) for e in self.events]

    @staticmethod
    def _brake(vehicle: Any, decel: float, final: float, dt: float) -> None:
        """From now on the vehicle keeps its lane and brakes at ``decel`` to ``final``."""

        def act(action: Any = None) -> None:
            steer = vehicle.steering_control(vehicle.target_lane_index)
            a = max(-decel, (final - vehicle.speed) / dt)
            vehicle.action = {"steering": float(steer), "acceleration": float(a)}

        vehicle.act = act

    def step(self, k: int, obs: base.Observation, vehicles: dict, ego: Any) -> None:
        """Before the road's step k -> k+1, with the observation of step k;
        ``vehicles`` maps the observation's ids to highway-env's vehicles."""
        if obs.ids:
            lead, gap = base.lead_gaps(obs.ego_sd, self.ego_size, obs.sd, obs.size)
        else:
            lead, gap = np.zeros(0, bool), np.zeros(0)
        for e, rec in zip(self.events, self.records, strict=True):
            if k * self.dt < e.time - 1e-9 or rec["actor"] is not None:
                pass
            elif e.kind == "brake" and lead.any():  # armed until the ego has a lead
                i = int(np.argmin(np.where(lead, gap, np.inf)))
                rec["actor"] = obs.ids[i]
                self._brake(vehicles[obs.ids[i]], e.decel, e.speed, self.dt)
                base.engage(rec, i, float(gap[i]), obs, k, self.limits)
            elif e.kind == "cut_in" and obs.ids:  # armed until a car fits the gap
                i = base.cut_in_candidate(obs, lead, gap, self.lane_width, e.gap)
                if i is not None:
                    car = vehicles[obs.ids[i]]
                    rec.update(actor=obs.ids[i], started=k)
                    car.enable_lane_change = False  # MOBIL may not take it back
                    car.target_lane_index = ego.lane_index
            if e.kind == "cut_in" and rec["actor"] in obs.ids and "step" not in rec:
                i = obs.ids.index(rec["actor"])
                if lead[i]:
                    base.engage(rec, i, float(gap[i]), obs, k, self.limits)


class HighwayWorld(base.LiveWorld):
    """A ``control.World`` of a highway-env road; with ``drives_itself`` its
    own IDM/MOBIL driver keeps the ego; ``events`` (``base.Event``) are the
    stress runs' scripted events."""

    def __init__(
        self,
        env: Any,
        cfg: PlannerConfig,
        predictor: predict.Predictor = DEFAULT_PREDICTOR,
        drives_itself: bool = False,
        lateral_hold: float = predict.LATERAL_HOLD,
        events: tuple = (),
    ):
        self.env, self.road, self.cfg, self.predictor = env, env.road, cfg, predictor
        self.lateral_hold = lateral_hold
        self.y0 = _y_middle(env)
        self.template = template(env, cfg)
        if drives_itself:
            from highway_env.vehicle.behavior import IDMVehicle

            idm = IDMVehicle.create_from(env.vehicle)
            self.road.vehicles[self.road.vehicles.index(env.vehicle)] = idm
            env.vehicle = idm
        else:  # the controller moves the ego: no action, no dynamics of its own
            env.vehicle.act = lambda *args, **kwargs: None
            env.vehicle.step = self._place
        self.ego = env.vehicle
        self._target: control.Command | None = None
        self._labels: dict[Any, str] = {}
        self._stress = _Stress(events, self.template, cfg.dt)
        self._step = 0
        super().__init__(self.observe())

    def observe(self) -> base.Observation:
        """The ego and the vehicles within ``AROUND`` of it, in the Frenet frame."""
        ego = self.ego
        others = [
            v for v in self.road.vehicles
            if v is not ego and abs(v.position[0] - ego.position[0]) < AROUND
        ]  # fmt: skip
        sd = np.asarray([(v.position[0], v.position[1] - self.y0) for v in others]).reshape(-1, 2)
        cos = np.cos([v.heading for v in others])
        along = np.asarray([v.speed for v in others]) * cos
        accel = np.asarray([v.action.get("acceleration", 0.0) for v in others]) * cos
        return base.Observation(
            ego_sd=np.array([ego.position[0], ego.position[1] - self.y0]),
            ego_speed=float(ego.speed * np.cos(ego.heading)),
            ids=[self._label(v) for v in others],
            sd=sd,
            along=np.asarray(along, np.float64).reshape(-1),
            accel=np.asarray(accel, np.float64).reshape(-1),
            size=np.asarray([(v.LENGTH, v.WIDTH) for v in others]).reshape(-1, 2),
        )

    def _label(self, vehicle: Any) -> str:
        """A vehicle's id for the run's record, stable for the whole run."""
        if vehicle not in self._labels:
            self._labels[vehicle] = f"v{len(self._labels)}"
        return self._labels[vehicle]

    def _place(self, dt: float) -> None:
        """The ego's step inside the road's: to the commanded position."""
        c = self._target
        self.ego.position = np.array([c.target[0], c.target[1] + self.y0])
        self.ego.heading = float(np.arctan2(c.velocity[1], max(c.velocity[0], 1.0)))
        self.ego.speed = float(np.hypot(*c.velocity))
        self.ego.on_state_update()

    def ended_at(self, ego: np.ndarray) -> bool:
        """The horizon would run past the road's end."""
        if ego[0] + ego[2] * self.cfg.horizon * self.cfg.dt > ROAD_END:
            self.ended = "end of road"
            return True
        return False

    def advance(self, command: control.Command | None) -> bool:
        """One road step (every driver acts, then moves); False once the ego crashed."""
        self._target = command
        if self._stress.events:
            vehicles = {label: v for v, label in self._labels.items()}
            self._stress.step(self._step, self.observations[-1], vehicles, self.ego)
            self.events = self._stress.records
        self._step += 1
        self.road.act()
        self.road.step(self.cfg.dt)
        crashed = bool(self.ego.crashed or self.ego.impact is not None)
        obs = self.observe()
        met = command is not None
        met = met and base.conflict(obs, np.asarray(CAR_SIZE), self.template, self.cfg)
        self.record(obs, None if command is None else command.target, crashed, met)
        if crashed:
            self.ended = "collision"
        return not crashed


def drive(
    density: str,
    seed: int,
    planner: str | Callable[[Scenario], Any] = "STG",
    cfg: PlannerConfig | None = None,
    *,
    duration: float = 30.0,
    execute: int = 5,
    replan_iters: int = 5,
    key: jax.Array | int | None = None,
    predictor: predict.Predictor = DEFAULT_PREDICTOR,
    lateral_hold: float = predict.LATERAL_HOLD,
    events: tuple = (),
) -> tuple[base.Run, Scenario]:
    """Drives highway-env's ego for ``duration`` s (see the module docstring).

    Returns:
      (the ``base.Run``, the road's scene template, what ``scores.score`` needs).

    ``predictor`` and ``lateral_hold`` predict the actors (``sumo_drive.drive``);
    ``cfg`` defaults to ``control.closed_loop_config()``; ``events``
    (``base.Event``) script a stress run's lead braking or cut-in.

    Raises:
      ValueError: an unknown density or planner, a run shorter than a step,
        or a negative ``lateral_hold``.
    """
    cfg = control.closed_loop_config() if cfg is None else cfg
    predict.check_lateral_hold(lateral_hold)
    steps = int(round(duration / cfg.dt))
    if steps < 1:
        raise ValueError(f"duration={duration} s is shorter than one step of {cfg.dt} s")
    if not (callable(planner) or planner in PLANNERS):
        raise ValueError(f"planner={planner!r}: use 'STG', 'MFP', 'IDM' or a function")
    env = make_env(density, seed)
    if planner == "IDM":
        world = HighwayWorld(env, cfg, predictor, True, lateral_hold, events)
        world.drive_itself(steps)
        return base.pack("IDM", cfg.dt, world, None), world.template
    controller = control.Controller(planner, cfg, execute, replan_iters)
    world = HighwayWorld(env, cfg, predictor, lateral_hold=lateral_hold, events=events)
    trace = control.loop(world, controller, world.observed_ego(), np.zeros(2), steps, key)
    return base.pack(controller.name, cfg.dt, world, trace), world.template
