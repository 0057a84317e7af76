"""One libsumo simulation per process: traffic with the SL2015 sublane model,
recorded every 0.1 s, cut into candidate scenarios around randomly drawn egos.

Each simulation runs in its own process, started as ``python simulate.py JOB
OUT`` (libsumo allows one simulation per process, and a crash stays in its
process). The module imports nothing of stgjax or jax. Results are plain numpy
in Cartesian coordinates (vehicle centres); ``traffic`` turns them into Frenet
``Scenario``s.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

STEP = 0.1  # s, SUMO step = planner dt
HORIZON = 50  # steps
LATERAL_RESOLUTION = 0.8  # m, SL2015 sublane width
AROUND = 75.0  # m, "around the ego": centre distance at some step of the horizon
WARMUP = 40.0  # s before the first scenario (the road starts filled, see routes_xml)
PER_WINDOW = 4  # scenarios cut from one 5 s window, egos >= 2 AROUND apart

VTYPES = """
  <vType id="car" length="4.5" width="1.8" accel="2.6" decel="3.0" sigma="0.2"
         speedFactor="normc(0.9,0.08,0.65,1.0)" laneChangeModel="SL2015" maxSpeedLat="1.0"/>
  <vType id="van" length="5.5" width="2.0" accel="2.0" decel="3.0" sigma="0.2"
         speedFactor="normc(0.85,0.08,0.6,1.0)" laneChangeModel="SL2015" maxSpeedLat="0.8"/>
  <vType id="truck" vClass="truck" length="10.0" width="2.5" accel="1.2" decel="3.0"
         sigma="0.2" speedFactor="normc(0.75,0.05,0.6,0.9)" laneChangeModel="SL2015"
         maxSpeedLat="0.6"/>
  <vTypeDistribution id="mix" vTypes="car van truck" probabilities="0.75 0.15 0.10"/>
"""


@dataclasses.dataclass(frozen=True)
class Job:
    """One simulation: ``n_wanted`` scenarios with ``lo..hi`` actors around the ego."""

    net_file: str
    route: tuple[str, ...]
    vehs_per_hour: float
    lo: int
    hi: int
    n_wanted: int
    seed: int
    max_actors: int = 24
    sumo: str = "sumo"  # path of the sumo binary


def routes_xml(job: Job, route_length: float) -> str:
    edges = " ".join(job.route)
    # vehicles on the road at t = 0 at the flow's density (about 20 m/s)
    fill = int(job.vehs_per_hour / 3600 * route_length / 20.0)
    return f"""<routes>{VTYPES}
  <route id="r" edges="{edges}"/>
  <flow id="fill" type="mix" route="r" begin="0" end="0.1" number="{fill}"
        departLane="random" departSpeed="desired" departPos="random_free"/>
  <flow id="f" type="mix" route="r" begin="0" end="100000" vehsPerHour="{job.vehs_per_hour}"
        departLane="random" departSpeed="desired" departPos="base"/>
</routes>"""


def sumo_args(
    sumo: str, net_file: str, routes: Path, end: float, seed: int | None = None
) -> list[str]:
    """The command line of every simulation here: SL2015 sublanes, 0.1 s steps."""
    args = [
        sumo, "-n", net_file, "-r", str(routes),
        "--step-length", str(STEP), "--lateral-resolution", str(LATERAL_RESOLUTION),
        "--no-step-log", "true", "--no-warnings", "true",
        "--collision.action", "warn", "--end", str(end),
    ]  # fmt: skip
    return args if seed is None else [*args, "--seed", str(seed)]


def run(job: Job) -> dict:
    """Simulates and extracts scenarios; never raises (errors come back as text).

    Returns:
      ``{"scenarios": [dict, ...], "error": None}`` or ``{"scenarios": [],
      "error": "..."}``. Each scenario dict holds Cartesian centres ``ego_xy``
      (N+1, 2), ``ego_speed`` (N+1,), ``ego_accel`` (), ``ego_size`` (2,),
      ``ego_lane`` (lane id at k = 0), ``ego_route`` (edge ids ahead),
      ``actors_xy`` (N+1, n, 2) NaN when absent, ``actor_speed`` (N+1, n),
      ``actor_size`` (n, 2), ``t0`` [s], ``ego_id``.
    """
    try:
        return {"scenarios": _run(job), "error": None}
    except Exception as err:  # libsumo raises TraCIException / FatalTraCIError
        return {"scenarios": [], "error": f"{type(err).__name__}: {err}"}


def _run(job: Job) -> list[dict]:
    import libsumo
    import sumolib

    net = sumolib.net.readNet(job.net_file)
    route_length = sum(net.getEdge(e).getLength() for e in job.route)
    windows = int(np.ceil(1.5 * job.n_wanted / PER_WINDOW)) + 1
    duration = WARMUP + windows * 6.0 + HORIZON * STEP
    with tempfile.TemporaryDirectory() as tmp:
        routes = Path(tmp) / "r.rou.xml"
        routes.write_text(routes_xml(job, route_length))
        libsumo.start(sumo_args(job.sumo, job.net_file, routes, duration, seed=job.seed))
        try:
            tracks = _record(libsumo, int(round(duration / STEP)))
        finally:
            libsumo.close()
    return _extract(tracks, job)


def _record(traci, n_steps: int, first_done: bool = False) -> dict:
    """Every vehicle each step for ``n_steps`` steps (``+ 1`` rows when
    ``first_done``: the current state is recorded first)."""
    v = traci.vehicle
    per_id: dict[str, dict] = {}
    for step in range(n_steps + first_done):
        if step or not first_done:
            traci.simulationStep()
        for vid in v.getIDList():
            rec = per_id.get(vid)
            if rec is None:
                rec = per_id[vid] = dict(
                    first=step, rows=[], size=(v.getLength(vid), v.getWidth(vid)), lanes=[]
                )
            x, y = v.getPosition(vid)
            rec["rows"].append(
                (
                    x,
                    y,
                    v.getAngle(vid),
                    v.getSpeed(vid),
                    v.getAcceleration(vid),
                    v.getLanePosition(vid),
                    v.getLateralLanePosition(vid),
                )
            )
            rec["lanes"].append(v.getLaneID(vid))
            if step == 0 or len(rec["rows"]) == 1:
                rec["route"] = tuple(v.getRoute(vid))
    tracks = {}
    for vid, rec in per_id.items():
        rows = np.asarray(rec["rows"], np.float64)
        heading = np.deg2rad(rows[:, 2])  # SUMO: 0 = north, clockwise
        direction = np.stack([np.sin(heading), np.cos(heading)], 1)
        centre = rows[:, :2] - direction * rec["size"][0] / 2  # SUMO reports the front bumper
        tracks[vid] = dict(
            first=rec["first"],
            centre=centre,
            speed=rows[:, 3],
            accel=rows[:, 4],
            lane_pos=rows[:, 5],  # SUMO's own front-bumper distance along its lane
            lat_pos=rows[:, 6],  # SUMO's lateral offset from its lane's centre
            size=rec["size"],
            lanes=rec["lanes"],
            route=rec["route"],
        )
    tracks["__n_steps__"] = n_steps
    return tracks


def _window(track: dict, k0: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Centres and speeds over k0..k0+N, NaN where the vehicle is absent."""
    first, n = track["first"], track["centre"].shape[0]
    idx = np.arange(k0, k0 + HORIZON + 1) - first
    ok = (idx >= 0) & (idx < n)
    if not ok.any():
        return None
    safe = np.clip(idx, 0, n - 1)
    xy = np.where(ok[:, None], track["centre"][safe], np.nan)
    speed = np.where(ok, track["speed"][safe], np.nan)
    return xy, speed


def _extract(tracks: dict, job: Job) -> list[dict]:
    n_steps = tracks.pop("__n_steps__")
    rng = np.random.default_rng([job.seed, 7])
    ids = sorted(tracks)
    out: list[dict] = []
    k0 = int(WARMUP / STEP)
    last = n_steps - HORIZON - 1
    while len(out) < job.n_wanted and k0 <= last:
        # egos present over the whole horizon, not on their last edge's final stretch
        present = [
            i
            for i in ids
            if tracks[i]["first"] <= k0
            and tracks[i]["first"] + tracks[i]["centre"].shape[0] > k0 + HORIZON
        ]
        rng.shuffle(present)
        taken: list[np.ndarray] = []
        candidates = present_or_near(tracks, ids, k0)
        for ego_id in present[: 8 * PER_WINDOW]:
            if len(out) >= job.n_wanted or len(taken) >= PER_WINDOW:
                break
            ego = tracks[ego_id]
            ego_xy, ego_speed = _window(ego, k0)
            if any(np.linalg.norm(ego_xy[0] - xy) < 2 * AROUND for xy in taken):
                continue
            actors = []
            for other in candidates:
                if other == ego_id:
                    continue
                w = _window(tracks[other], k0)
                if w is None:
                    continue
                dist = np.linalg.norm(w[0] - ego_xy, axis=1)
                if np.nanmin(dist) <= AROUND:
                    actors.append((other, w))
            if job.lo <= len(actors) <= job.hi and len(actors) <= job.max_actors:
                j = k0 - ego["first"]
                out.append(
                    dict(
                        ego_id=ego_id,
                        t0=k0 * STEP,
                        ego_xy=ego_xy,
                        ego_speed=ego_speed,
                        ego_accel=float(ego["accel"][j]),
                        ego_size=np.asarray(ego["size"]),
                        ego_lane=ego["lanes"][j],
                        ego_lanes=ego["lanes"][j : j + HORIZON + 1],
                        ego_lane_pos=ego["lane_pos"][j : j + HORIZON + 1],
                        ego_lat_pos=ego["lat_pos"][j : j + HORIZON + 1],
                        ego_route=ego["route"],
                        actor_ids=[a for a, _ in actors],
                        actors_xy=np.stack([w[0] for _, w in actors], 1)
                        if actors
                        else np.zeros((HORIZON + 1, 0, 2)),
                        actor_speed=np.stack([w[1] for _, w in actors], 1)
                        if actors
                        else np.zeros((HORIZON + 1, 0)),
                        actor_size=np.asarray([tracks[a]["size"] for a, _ in actors]).reshape(
                            -1, 2
                        ),
                    )
                )
                taken.append(ego_xy[0])
        k0 += int(rng.integers(40, 80))  # next window 4-8 s later
    return out


def present_or_near(tracks: dict, ids: list[str], k0: int) -> list[str]:
    """Vehicles that exist at some step of k0..k0+N."""
    end = k0 + HORIZON
    return [
        i
        for i in ids
        if tracks[i]["first"] <= end and tracks[i]["first"] + tracks[i]["centre"].shape[0] > k0
    ]


# --------------------------------------------------------------------------- tasks


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """One vehicle of a scripted task, inserted at t = 0 exactly where given.

    Attributes:
      id: SUMO id; route: edge ids.
      lane: index of the start lane on ``route[0]``; pos: front bumper along
        it [m]; speed: at t = 0 [m/s]; max_speed: the speed it keeps [m/s]
        (set after insertion, so it may differ from ``speed``).
      length, width: [m].
    """

    id: str
    route: tuple[str, ...]
    lane: int
    pos: float
    speed: float
    max_speed: float
    length: float = 4.5
    width: float = 1.8


@dataclasses.dataclass(frozen=True)
class TaskJob:
    """A scripted task: ``actors`` recorded without the ego (they replay it and
    do not react to the planner), then again with ``ego`` driven by SL2015 (its
    own trajectory is the baseline). ``steps`` + 1 rows are recorded."""

    net_file: str
    actors: tuple[Vehicle, ...]
    ego: Vehicle
    steps: int
    sumo: str = "sumo"

    @classmethod
    def from_dict(cls, d: dict) -> TaskJob:
        veh = lambda v: Vehicle(**dict(v, route=tuple(v["route"])))  # noqa: E731
        return cls(
            d["net_file"], tuple(veh(v) for v in d["actors"]), veh(d["ego"]), d["steps"], d["sumo"]
        )


def _task_routes(vehicles: list[Vehicle], ego_id: str | None) -> str:
    rows = []
    for v in vehicles:
        lc = "" if v.id == ego_id else ' lcKeepRight="0" lcSpeedGain="0"'  # actors hold lanes
        rows.append(
            f'  <vType id="t_{v.id}" length="{v.length}" width="{v.width}" accel="2.6" '
            f'decel="3.0" sigma="0" speedFactor="1" speedDev="0" '
            f'maxSpeed="{max(v.speed, v.max_speed)}" '
            f'laneChangeModel="SL2015" maxSpeedLat="1.0"{lc}/>\n'
            f'  <route id="r_{v.id}" edges="{" ".join(v.route)}"/>\n'
            f'  <vehicle id="{v.id}" type="t_{v.id}" route="r_{v.id}" depart="0" '
            f'departLane="{v.lane}" departPos="{v.pos}" departSpeed="{v.speed}" '
            'insertionChecks="none"/>'
        )
    return "<routes>\n" + "\n".join(rows) + "\n</routes>"


def _task_pass(job: TaskJob, vehicles: list[Vehicle], ego_id: str | None) -> dict:
    import libsumo

    with tempfile.TemporaryDirectory() as tmp:
        routes = Path(tmp) / "t.rou.xml"
        routes.write_text(_task_routes(vehicles, ego_id))
        libsumo.start(sumo_args(job.sumo, job.net_file, routes, (job.steps + 2) * STEP))
        try:
            libsumo.simulationStep()  # inserts everyone at their start
            for v in vehicles:
                if v.id not in libsumo.vehicle.getIDList():
                    raise RuntimeError(f"vehicle {v.id!r} could not be inserted at t = 0")
                libsumo.vehicle.setMaxSpeed(v.id, v.max_speed)
            tracks = _record(libsumo, job.steps, first_done=True)
        finally:
            libsumo.close()
    tracks.pop("__n_steps__")
    for v in vehicles:
        t = tracks.get(v.id)
        if t is None or t["first"] != 0 or t["centre"].shape[0] != job.steps + 1:
            raise RuntimeError(
                f"vehicle {v.id!r} left the network before step {job.steps}: "
                "shorten the task or start it further from the end of its route"
            )
    return tracks


def run_task(job: TaskJob) -> dict:
    """Records a scripted task; never raises (errors come back as text).

    Returns:
      ``{"actors": {id: track}, "ego": track, "error": None}``; a track holds
      ``centre`` (steps+1, 2) Cartesian centres [m], ``speed`` (steps+1,)
      [m/s], ``size`` (length, width), ``lanes`` (lane ids).
    """
    try:
        actors = _task_pass(job, list(job.actors), None)
        ego = _task_pass(job, [*job.actors, job.ego], job.ego.id)[job.ego.id]
        return {"actors": {v.id: actors[v.id] for v in job.actors}, "ego": ego, "error": None}
    except Exception as err:  # libsumo raises TraCIException / FatalTraCIError
        return {"actors": {}, "ego": None, "error": f"{type(err).__name__}: {err}"}


def exit_with_parent(period: float = 0.5) -> None:
    """Ends this process when the process that started it is gone (killed
    without the chance to end its children), so no SUMO run is orphaned."""
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def main(argv: list[str]) -> int:
    """``simulate.py JOB.json OUT.pkl``: run one job (a ``Job`` or a
    ``TaskJob``), write its result to OUT.pkl."""
    exit_with_parent()
    spec = json.loads(Path(argv[0]).read_text())
    if "actors" in spec:
        result = run_task(TaskJob.from_dict(spec))
    else:
        result = run(Job(**{k: tuple(v) if k == "route" else v for k, v in spec.items()}))
    # the parent reads the result only after this process exits cleanly, so a
    # crash half-way through the write is seen as a failed run
    with open(argv[1], "wb") as f:
        pickle.dump(result, f)
    if result["error"]:
        print(result["error"], file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
