"""Worlds the controller drives in, each closing the loop around ``core.control``.

- ``base``: what every live world shares (``LiveWorld``, the ``Run`` record);
- ``scores``: a run's scores (collisions, gaps, lane keeping, progress);
- ``replay``: receding horizon along a recording, whose actors do not react;
- ``sumo`` and ``sumo_drive``: SUMO with reactive traffic (the ``sumo`` extra);
- ``highway``: highway-env with IDM/MOBIL traffic (the ``highway`` extra).

Only ``base``, ``scores`` and ``replay`` import without an extra.
"""

__all__ = ["base", "highway", "replay", "scores", "sumo", "sumo_drive"]
