"""What the scenario cache holds (``python -m stgjax.scenarios inspect``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from stgjax.scenarios.cache import CACHE_VERSION, cache_dir, read_chunk
from stgjax.scenarios.generate import DENSITIES


def inspect(cache_path: str | Path | None = None) -> dict[str, Any]:
    """Describes the cache.

    Returns:
      ``{"cache": folder, "tasks": {task: recordings}, "corrupt": [paths],
      "stale": count, density: {"n", "seeds": {seed: n}, "histogram":
      {actors: scenarios}, "ego_speed": (min, max) m/s or None}}``. Corrupt
      (unreadable or truncated) files and stale ones (an older cache version)
      are listed apart and counted nowhere else; each is regenerated on use.
    """
    root = cache_dir(cache_path)
    report: dict[str, Any] = {"cache": str(root), "tasks": {}, "corrupt": [], "stale": 0}

    def readable(path: Path) -> dict[str, np.ndarray] | None:
        arrays = read_chunk(path)
        if arrays is None:
            report["corrupt"].append(str(path))
        elif int(arrays["version"]) != CACHE_VERSION:
            report["stale"] += 1
            return None
        return arrays

    for name in ("merge", "exit"):
        files = sorted((root / "tasks").glob(f"{name}-*.npz"))
        report["tasks"][name] = sum(readable(p) is not None for p in files)
    for density in DENSITIES:
        counts, speeds, seeds = [], [], {}
        for path in sorted((root / "traffic").glob(f"{density}-*.npz")):
            arrays = readable(path)
            if arrays is None:
                continue
            ego = arrays["ego"]
            seed = json.loads(str(arrays["meta"]))[0]["seed"]
            seeds[seed] = seeds.get(seed, 0) + ego.shape[0]
            counts += arrays["actor_valid"].any(axis=1).sum(axis=1).tolist()
            speeds += ego[:, 2].tolist()
        report[density] = dict(
            n=sum(seeds.values()),
            seeds=dict(sorted(seeds.items())),
            histogram={
                int(k): int(v) for k, v in zip(*np.unique(counts, return_counts=True), strict=True)
            },
            ego_speed=(min(speeds), max(speeds)) if speeds else None,
        )
    return report
