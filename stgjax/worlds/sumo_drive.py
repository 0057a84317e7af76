"""Closed loop in SUMO with reactive traffic: a planner drives a SUMO vehicle.

``run(scenario, planner)`` replays the SUMO simulation a traffic scenario was
recorded from (the same network, routes and seed, from ``scenario.meta``) up
to the scenario's start, takes the ego out of SUMO's hands and drives it with
the controller of ``stgjax.core.control`` in a ``sumo.SumoWorld``: every
step it reads the actors around the ego (a context subscription), converts
them to the scenario's Frenet frame, predicts their motion over the horizon
(``DEFAULT_PREDICTOR``: the acceleration of the last 0.5 s held for 2 s,
and the lateral speed of the last 0.5 s for ``predict.LATERAL_HOLD``);
the controller replans every ``execute`` steps (warm STG replans, a plan
from stgjax import extras

extras.need("sumo", "stgjax.worlds.sumo_drive (the SUMO closed loop)")

from scratch when a warm one is infeasible) and brakes with its fail-safe
when no plan is feasible or the ego is critically close to its lead
(checked every step); the ego is moved with ``vehicle.moveToXY`` (position
and heading; ``keepRoute=2`` lets the ego stand anywhere, so a plan's
sublane position is kept exactly) and ``vehicle.setSpeed`` (what SUMO's
drivers see as its speed). The other drivers are SUMO's SL2015 / Krauss
models: they see the ego and react to it.

Scripted actor events (``Event``: a lead that brakes, a car that cuts in)
make stress runs. Planners: ``"STG"``, ``"MFP"``, ``"SL2015"`` (SUMO
drives its own ego: the reference), or any function ``Scenario -> (N+1, 2)``
positions.

One libsumo simulation per process: ``run`` refuses to start while another is
loaded in the process. ``python -m stgjax.bench.sumo`` runs the closed-loop
benchmark over parallel processes (``benchmark``).
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from stgjax.core import checks, control, predict
from stgjax.core.config import PlannerConfig
from stgjax.core.types import Scenario
from stgjax.scenarios import generate, networks, simulate
from stgjax.worlds.base import Event, Run, pack
from stgjax.worlds.sumo import DEFAULT_PREDICTOR, SumoWorld

__all__ = ["DEFAULT_PREDICTOR", "CosimConfig", "Event", "drive"]

Predictor = predict.Predictor


@dataclasses.dataclass(frozen=True)
class CosimConfig:
    """One closed-loop run.

    Attributes:
      duration: simulated time after the scenario's start [s]; a run ends
        earlier when the ego reaches the end of its road.
      execute: plan steps executed before each replan.
      replan_iters: optimiser steps of a warm STG replan.
      around: actors are read from SUMO within this distance of the ego [m].
    """

    duration: float = 20.0
    execute: int = 5
    replan_iters: int = 5
    around: float = simulate.AROUND

    def __post_init__(self):
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"CosimConfig.duration={self.duration} must be > 0 s")
        for name in ("execute", "replan_iters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"CosimConfig.{name}={value!r} must be an int >= 1")
        if not self.around > 0:
            raise ValueError(f"CosimConfig.around={self.around} must be > 0 m")


# --------------------------------------------------------------------------- SUMO side


def _origin(scenario: Scenario) -> dict:
    """The SUMO run a traffic scenario was recorded from (``scenarios.traffic``)."""
    meta = dict(scenario.meta)
    need = ("ego_id", "t0", "sumo_seed", "density", "net_file")
    missing = [k for k in need if k not in meta]
    if scenario.ego.ndim != 1:
        raise ValueError("sumo_drive.drive takes one scenario: use stgjax.index(batch, i)")
    if missing:
        raise ValueError(
            f"scenario.meta lacks {missing}: closed loop replays the SUMO run of a scenario "
            "from stgjax.scenarios.traffic(...) (index it with stgjax.index)"
        )
    if not Path(meta["net_file"]).is_file():
        raise ValueError(f"scenario.meta net_file={meta['net_file']!r} does not exist")
    return meta


def _job(meta: dict) -> simulate.Job:
    """The ``simulate.Job`` that recorded the scenario (``generate.job``)."""
    route = tuple(networks.longest_route(meta["net_file"]))
    return generate.job(meta["net_file"], route, meta["density"], meta["sumo_seed"])


def drive(
    scenario: Scenario,
    planner_name: str | Callable[[Scenario], Any] = "STG",
    cfg: PlannerConfig | None = None,
    cc: CosimConfig | None = None,
    key: jax.Array | None = None,
    *,
    predictor: Predictor = DEFAULT_PREDICTOR,
    lateral_hold: float = predict.LATERAL_HOLD,
    events: tuple[Event, ...] = (),
) -> Run:
    """Drives ``scenario``'s ego in closed loop in SUMO (see the module docstring).

    Args:
      scenario: one scenario of ``stgjax.scenarios.traffic`` (``stgjax.index``).
      planner_name: ``"STG"``, ``"MFP"``, ``"SL2015"`` or a function from a
        ``Scenario`` to (N+1, 2) positions.
      cfg: the planner's config (default ``control.closed_loop_config()``).
      cc: the run's ``CosimConfig``.
      key: PRNG key of the restarts of STG's plans from scratch.
      predictor: ``predict.Predictor``, ``(sd (n, 2), speed (n,), accel (n,),
        horizon, dt) -> (N+1, n, 2)``; by default the measured acceleration held
        for 2 s (``predict.held_acceleration``). The acceleration is measured
        as the change of speed over the last ``base.ACCEL_WINDOW`` steps.
      lateral_hold: how long an actor keeps its lateral speed (its change of d
        over the same steps) in the prediction [s]; 0: actors keep their d.
      events: scripted actor events (``Event``).

    Raises:
      ValueError: a scenario without its SUMO origin, an unknown planner, an
        ego that is not in the simulation at the scenario's start, a network
        without the route, a run shorter than one step, or a libsumo
        simulation already running here.
    """
    import libsumo
    import sumolib

    cfg = control.closed_loop_config() if cfg is None else cfg
    cc = CosimConfig() if cc is None else cc
    if not (callable(planner_name) or planner_name in ("STG", "MFP", "SL2015")):
        raise ValueError(f"planner={planner_name!r}: use 'STG', 'MFP', 'SL2015' or a function")
    if not all(isinstance(e, Event) for e in events):
        raise ValueError("events must be a tuple of stgjax.worlds.base.Event")
    predict.check_lateral_hold(lateral_hold)
    checks.check_inputs(scenario, cfg, batched=False)
    meta = _origin(scenario)
    if cc.execute > cfg.horizon:
        raise ValueError(f"CosimConfig.execute={cc.execute} exceeds the horizon {cfg.horizon}")
    steps = int(round(cc.duration / cfg.dt))
    if steps < 1:
        raise ValueError(
            f"CosimConfig.duration={cc.duration} s is shorter than one step of {cfg.dt} s"
        )
    if libsumo.simulation.isLoaded():
        raise ValueError(
            "a libsumo simulation is already running in this process (one per process)"
        )
    controller = (
        None
        if planner_name == "SL2015"
        else control.Controller(planner_name, cfg, cc.execute, cc.replan_iters)
    )
    job = _job(meta)
    net = sumolib.net.readNet(job.net_file)
    route_length = sum(net.getEdge(e).getLength() for e in job.route)
    ego_id = meta["ego_id"]
    k0 = int(round(meta["t0"] / simulate.STEP))
    with tempfile.TemporaryDirectory() as tmp:
        routes = Path(tmp) / "r.rou.xml"
        routes.write_text(simulate.routes_xml(job, route_length))
        end = (k0 + 2) * simulate.STEP + cc.duration + 1.0
        libsumo.start(simulate.sumo_args(job.sumo, job.net_file, routes, end, seed=job.seed))
        try:
            for _ in range(k0 + 1):  # the recording's row k0 is the state after k0 + 1 steps
                libsumo.simulationStep()
            if ego_id not in libsumo.vehicle.getIDList():
                raise ValueError(
                    f"ego_id={ego_id!r} is not in the simulation at t0={meta['t0']} s: the "
                    "scenario's meta does not match its SUMO run"
                )
            world = SumoWorld(ego_id, scenario, cfg, predictor, events, cc.around, lateral_hold)
            if controller is None:
                world.drive_itself(steps)
                trace = None
            else:
                libsumo.vehicle.setSpeedMode(ego_id, 0)
                libsumo.vehicle.setLaneChangeMode(ego_id, 0)
                start = world.observed_ego()
                trace = control.loop(world, controller, start, scenario.ego_accel, steps, key)
        finally:
            libsumo.close()
    name = "SL2015" if controller is None else controller.name
    return pack(name, cfg.dt, world, trace)
