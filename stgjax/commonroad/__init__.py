"""CommonRoad scenarios, planned by stgjax and checked by CommonRoad's own tools.

``read(file)`` turns a CommonRoad scenario and its planning problem into a
``Scenario``: the reference path is the centre line of the ego's lanelet and
its successors (and predecessors behind), the lanes are the lanelets beside
it in the same direction, and the obstacles' recorded trajectories become
Frenet actors resampled to the planner's dt (a step outside the recording is
an invalid step). ``plan`` plans it with STG or MFP, ``solution`` writes the
plan as a CommonRoad solution (a kinematic single-track, "KS", state
trajectory of a named vehicle: position, orientation, speed, steering angle)
and ``check`` runs CommonRoad's collision, kinematic-feasibility and
road-boundary checks on it, beside stgjax's own verdict.

``drive`` drives the ego in closed loop along the recording (the recorded
traffic replays and does not react) and checks the executed trajectory.

Lanes keep one offset along s (at the ego's position) and the road its
narrowest edges over the plan's reach (the outer lanelets' bounds): a lane
that bends away from the reference path within the horizon is approximated;
CommonRoad's checker sees the real map.

``python -m stgjax.commonroad FILE... --planners STG,MFP --out DIR
[--closed-loop SECONDS]`` runs it over files. Needs the ``commonroad``
extra (docs/installation.md says how to install it next to ``dev``).
"""

from __future__ import annotations

import os

# commonroad-io's generated protobuf modules need the pure-Python protobuf
# runtime under the protobuf that jax and flax install
os.environ.setdefault("PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION", "python")

from stgjax import extras

extras.need("commonroad", "stgjax.commonroad")

from stgjax.commonroad.drive import Drive, drive
from stgjax.commonroad.read import VEHICLE, Problem, read
from stgjax.commonroad.solve import check, plan, solution, verdict, write

__all__ = [
    "VEHICLE", "Drive", "Problem", "check", "drive", "plan", "read", "solution", "verdict", "write",
]  # fmt: skip
