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

Lanes keep one width and one offset along s (the mean at the ego's
position): a lane that narrows or bends away from the reference path within
the horizon is approximated, and stgjax's road test is then only as good as
that approximation; CommonRoad's checker sees the real map.

``python -m stgjax.commonroad FILE... --planners STG,MFP --out DIR`` runs it
over files. Needs the ``commonroad`` extra (docs/installation.md says how to
install it next to ``dev``).
"""

from __future__ import annotations

import os

# commonroad-io's generated protobuf modules need the pure-Python protobuf
# runtime under the protobuf that jax and flax install
os.environ.setdefault("PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION", "python")

from stgjax import extras

extras.need("commonroad", "stgjax.commonroad")

from stgjax.commonroad.read import VEHICLE, Problem, read
from stgjax.commonroad.solve import check, plan, solution, verdict, write

__all__ = ["VEHICLE", "Problem", "check", "plan", "read", "solution", "verdict", "write"]
