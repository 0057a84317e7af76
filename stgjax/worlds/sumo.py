"""The SUMO side of the closed loop: a ``control.World`` of a live libsumo
simulation (``SumoWorld``), the observation of the actors around the ego in
the scenario's Frenet frame, moving the ego, and scripted actor events
(``base.Event``).

``sumo_drive.drive`` loads the simulation and drives a ``SumoWorld`` with the
controller of ``stgjax.core.control``.

Not for: starting SUMO (``sumo_drive.drive``), scoring a run (``scores.score``).
"""

from __future__ import annotations

from stgjax import extras

extras.need("sumo", "stgjax.worlds.sumo (the SUMO closed loop)")

import functools

import jax
import jax.numpy as jnp
import numpy as np

from stgjax.core import control, frenet, predict
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario
from stgjax.worlds import base

DEFAULT_PREDICTOR = predict.held_acceleration(predict.ACCEL_HOLD)


def _centres(results: dict, ids: list[str]) -> dict[str, np.ndarray]:
    """Context-subscription results -> centre (n, 2), speed (n,), accel (n,),
    heading (n,) [rad, math convention], size (n, 2)."""
    from libsumo import constants as c

    rows = [results[i] for i in ids]
    front = np.asarray([r[c.VAR_POSITION] for r in rows], np.float64).reshape(-1, 2)
    angle = np.deg2rad(np.asarray([r[c.VAR_ANGLE] for r in rows], np.float64))
    size = np.asarray([(r[c.VAR_LENGTH], r[c.VAR_WIDTH]) for r in rows], np.float64).reshape(-1, 2)
    direction = np.stack([np.sin(angle), np.cos(angle)], -1)  # SUMO: 0 = north, clockwise
    return dict(
        centre=front - direction * size[:, :1] / 2,
        speed=np.asarray([r[c.VAR_SPEED] for r in rows], np.float64),
        accel=np.asarray([r[c.VAR_ACCELERATION] for r in rows], np.float64),
        heading=np.pi / 2 - angle,
        size=size,
    )


@functools.lru_cache(maxsize=1)
def _frenet_fns():
    to_frenet = jax.jit(frenet.to_frenet)
    to_xy = jax.jit(frenet.to_cartesian)
    heading = jax.jit(frenet.heading)
    return to_frenet, to_xy, heading


def _bucketed(fn, x: np.ndarray, path) -> np.ndarray:
    """``fn(x, path)`` of a jitted map over the rows of ``x`` (n, ...), with n
    padded to a power of two (at least 8): the number of actors around the
    ego changes step by step, and each new count would compile anew."""
    n = x.shape[0]
    m = max(8, 1 << (n - 1).bit_length())
    padded = np.concatenate([x, np.repeat(x[:1], m - n, axis=0)])
    return np.asarray(fn(jnp.asarray(padded, jnp.float32), path), np.float64)[:n]


@functools.lru_cache(maxsize=1)
def _feasible_jit():
    from stgjax.core.metrics import is_feasible

    return jax.jit(is_feasible, static_argnums=2)


def _observe(ego_id: str, path) -> base.Observation:
    import libsumo

    v = libsumo.vehicle
    to_frenet, _, heading_at = _frenet_fns()
    ego = _centres({ego_id: v.getSubscriptionResults(ego_id)}, [ego_id])
    ego_sd = np.asarray(to_frenet(jnp.asarray(ego["centre"], jnp.float32), path), np.float64)[0]
    around = v.getContextSubscriptionResults(ego_id)
    ids = sorted(i for i in around if i != ego_id)
    if not ids:
        empty = np.zeros(0)
        return base.Observation(
            ego_sd, float(ego["speed"][0]), ids, np.zeros((0, 2)), empty, empty, np.zeros((0, 2))
        )
    a = _centres(around, ids)
    sd = _bucketed(to_frenet, a["centre"], path)
    cos = np.cos(a["heading"] - _bucketed(heading_at, sd[:, 0], path))
    return base.Observation(
        ego_sd, float(ego["speed"][0]), ids, sd, a["speed"] * cos, a["accel"] * cos, a["size"]
    )


class _Events:
    """Applies scripted ``base.Event``s to SUMO's vehicles, step by step, and
    records what each met."""

    def __init__(self, events, scenario: Scenario, dt: float):
        self.events = tuple(events)
        self.dt = dt
        self.ego_size = np.asarray(scenario.ego_size, np.float64)
        self.limits = scenario.limits
        self.lane_width = float(scenario.lane_width)
        self.records = [dict(kind=e.kind, time=e.time, actor=None) for e in self.events]
        self.braking: dict[str, tuple[float, float]] = {}  # actor -> (decel, final speed)

    def _path_actors(self, obs: base.Observation) -> tuple[np.ndarray, np.ndarray]:
        return base.lead_gaps(obs.ego_sd, self.ego_size, obs.sd, obs.size)

    def step(self, k: int, obs: base.Observation) -> None:
        """Before SUMO's step k -> k+1, with the observation of step k."""
        import libsumo

        v = libsumo.vehicle
        lead, gap = self._path_actors(obs) if obs.ids else (np.zeros(0, bool), np.zeros(0))
        for e, rec in zip(self.events, self.records, strict=True):
            if k * self.dt < e.time - 1e-9 or rec["actor"] is not None:
                pass
            elif e.kind == "brake" and lead.any():  # armed until the ego has a lead
                i = int(np.argmin(np.where(lead, gap, np.inf)))
                rec["actor"] = obs.ids[i]
                self.braking[obs.ids[i]] = (e.decel, e.speed)
                v.setSpeedMode(obs.ids[i], 0)
                v.setLaneChangeMode(obs.ids[i], 0)
                base.engage(rec, i, float(gap[i]), obs, k, self.limits)
            elif e.kind == "cut_in" and obs.ids:  # armed until a car fits the gap
                i = base.cut_in_candidate(obs, lead, gap, self.lane_width, e.gap)
                if i is not None:
                    dd = obs.sd[:, 1] - obs.ego_sd[1]
                    rec["actor"] = obs.ids[i]
                    rec["started"] = k
                    v.setLaneChangeMode(obs.ids[i], 0)
                    v.changeSublane(obs.ids[i], float(-dd[i]))
            if e.kind == "cut_in" and rec["actor"] in obs.ids and "step" not in rec:
                i = obs.ids.index(rec["actor"])
                if lead[i]:
                    base.engage(rec, i, float(gap[i]), obs, k, self.limits)
        for actor, (decel, final) in self.braking.items():
            if actor in obs.ids:
                now = float(obs.along[obs.ids.index(actor)])
                v.setSpeed(actor, max(now - decel * self.dt, final))


def _move_ego(ego_id: str, target: np.ndarray, vel: np.ndarray, path, ego_len: float):
    """Puts SUMO's ego at ``target`` (2,) [m] moving at ``vel`` (2,) [m/s]:
    position, heading and speed."""
    import libsumo

    _, to_xy, heading_at = _frenet_fns()
    s_head = float(heading_at(jnp.float32(target[0]), path))
    # heading from the velocity; near standstill the lateral rounding of a stopped
    # plan would swing it (and the front bumper SUMO places) sideways: damp it
    theta = s_head + np.arctan2(vel[1], max(vel[0], 1.0))
    centre = np.asarray(to_xy(jnp.asarray(target, jnp.float32), path), np.float64)
    front = centre + np.array([np.cos(theta), np.sin(theta)]) * ego_len / 2
    angle = float(np.degrees(np.pi / 2 - theta) % 360.0)
    libsumo.vehicle.moveToXY(
        ego_id, "", -1, float(front[0]), float(front[1]), angle=angle, keepRoute=2
    )
    libsumo.vehicle.setSpeed(ego_id, float(np.hypot(*vel)))


class SumoWorld(base.LiveWorld):
    """A ``control.World`` of the libsumo simulation loaded in this process,
    the ego ``ego_id`` in it (``sumo_drive.drive`` loads it).

    Each step it records what it observed (``base.LiveWorld``: SUMO's
    collisions among it), and applies the scripted ``events`` before SUMO's
    step.
    """

    def __init__(
        self,
        ego_id: str,
        scenario: Scenario,
        cfg: PlannerConfig,
        predictor: predict.Predictor,
        events: tuple[base.Event, ...],
        around: float,
        lateral_hold: float = predict.LATERAL_HOLD,
    ):
        """Subscribes to the ego and to the vehicles within ``around`` [m] of it."""
        import libsumo
        from libsumo import constants as c

        variables = [c.VAR_POSITION, c.VAR_SPEED, c.VAR_ACCELERATION, c.VAR_ANGLE,
                     c.VAR_LENGTH, c.VAR_WIDTH]  # fmt: skip
        libsumo.vehicle.subscribeContext(ego_id, c.CMD_GET_VEHICLE_VARIABLE, around, variables)
        libsumo.vehicle.subscribe(ego_id, variables)
        self.ego_id, self.scenario, self.cfg, self.predictor = ego_id, scenario, cfg, predictor
        self.lateral_hold = lateral_hold
        self.template = scenario
        path = scenario.reference_path
        self.path = path
        self.path_end = float(np.asarray(path.s)[np.asarray(path.valid)][-1])
        self.ego_size = np.asarray(scenario.ego_size, np.float64)
        self.script = _Events(events, scenario, cfg.dt)
        self.k = 0
        self.obs = _observe(ego_id, path)  # subscriptions report at once
        super().__init__(self.obs)
        self.events = self.script.records

    def ended_at(self, ego: np.ndarray) -> bool:
        """The ego's horizon would run past the road's end, or SUMO dropped it."""
        import libsumo

        n, dt = self.cfg.horizon, self.cfg.dt
        gone = self.ego_id not in libsumo.vehicle.getIDList()
        if gone or ego[0] + ego[2] * n * dt > self.path_end:
            self.ended = "end of road"
            return True
        return False

    def advance(self, command: control.Command | None) -> bool:
        """One SUMO step with the ego at ``command.target`` (None: SUMO drives it)."""
        import libsumo

        self.script.step(self.k, self.obs)
        if command is not None:
            _move_ego(self.ego_id, command.target, command.velocity, self.path, self.ego_size[0])
        libsumo.simulationStep()
        self.k += 1
        collided = self.ego_id in libsumo.simulation.getCollidingVehiclesIDList()
        if self.ego_id not in libsumo.vehicle.getIDList():
            self.collided.append(collided)
            self.ended = "end of road"
            return False
        self.obs = _observe(self.ego_id, self.path)
        met = command is not None and base.conflict(
            self.obs, self.ego_size, self.scenario, self.cfg
        )
        self.record(self.obs, None if command is None else command.target, collided, met)
        return True
