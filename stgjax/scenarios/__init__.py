"""Real SUMO scenarios: driving through traffic (paper §IV-A) on any SUMO network,
and the merging and exit tasks (``merge()``, ``exit_ramp()``; see ``tasks``).

``traffic(density, n, seed)`` simulates traffic with the SL2015 sublane model
through ``libsumo`` (one simulation per process, a pool of processes), draws
egos from the traffic, records the actors around each ego over the 5 s horizon
and returns a batched ``Scenario`` (leading axis n) in the Frenet frame of the
ego's lane sequence. The ego's own SUMO trajectory is the SL2015 baseline.

Generation happens in chunks of ``CHUNK`` scenarios, one SUMO run each, cached
as versioned ``.npz`` files written atomically: a crash in one run loses only
that run, a fixed seed gives bit-identical scenarios, and a stale or corrupt
file is regenerated.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from stgjax.scenarios import networks, simulate

CACHE_VERSION = 3  # 3: networks keyed by their content without netconvert's header
CHUNK = 25  # scenarios per SUMO run
DENSITIES = {  # actors around the ego over the horizon, and the flow that yields them
    "low": (1, 5, 1200.0),
    "medium": (10, 14, 5000.0),
    "high": (15, 20, 8000.0),
}
MAX_RETRIES = 3


def cache_dir(path: str | Path | None = None) -> Path:
    """The cache folder: ``path``, else ``$STGJAX_CACHE``, else ``~/.cache/stgjax``."""
    if path is not None:
        return Path(path)
    env = os.environ.get("STGJAX_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "stgjax"


@contextlib.contextmanager
def _network_folder(root: Path, cache: bool):
    """Where networks are built: the cache folder, or with ``cache=False`` a
    temporary folder that lives as long as the block."""
    if cache:
        yield root
    else:
        with tempfile.TemporaryDirectory(prefix="stgjax-net-") as tmp:
            yield Path(tmp)


@contextlib.contextmanager
def _terminate_as_exit():
    """Turns SIGTERM into ``SystemExit`` inside the block (main thread, default
    handler only), so that ``finally`` clauses end SUMO child processes and
    remove temporary folders as they do on Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@functools.lru_cache(maxsize=8)
def _net(path: str):
    import sumolib

    return sumolib.net.readNet(path)


# --------------------------------------------------------------------------- cache


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        if name == "checksum":
            continue
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    return h.hexdigest()


def _read_chunk(path: Path) -> dict[str, np.ndarray] | None:
    """A cache file's arrays, or None when it is missing, truncated or corrupt
    (unreadable, or its checksum does not match); the version is not checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if str(arrays["checksum"]) != _checksum(arrays):
            return None
        return arrays
    except Exception:  # missing file, truncated zip, bad header, missing field
        return None


def _load_chunk(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The chunk's arrays, or None when missing, stale, truncated or corrupt."""
    arrays = _read_chunk(path)
    if arrays is None or str(arrays["key"]) != key or int(arrays["version"]) != CACHE_VERSION:
        return None
    return arrays


# --------------------------------------------------------------------------- conversion

_FIELDS = (
    "ego", "ego_accel", "ego_size", "actors", "actor_speed", "actor_valid", "actor_size",
    "lane_centers", "lane_width", "sl2015", "path_xy", "v_max",
)  # fmt: skip


def _to_frenet_arrays(raw: list[dict], net_file: str, max_actors: int) -> dict[str, np.ndarray]:
    """Raw Cartesian recordings -> stacked Frenet arrays (host numpy)."""
    import jax
    import jax.numpy as jnp

    from stgjax import frenet

    net = _net(net_file)
    out: dict[str, list] = {k: [] for k in _FIELDS}
    to_frenet = jax.jit(frenet.to_frenet)
    max_points = 64
    for r in raw:
        lane = net.getLane(r["ego_lane"]) if not r["ego_lane"].startswith(":") else None
        route = list(r["ego_route"])
        if lane is None:  # on a junction: use the next edge of its route
            edge_id = route[0]
            idx = 0
        else:
            edge_id, idx = lane.getEdge().getID(), lane.getIndex()
        pos = route.index(edge_id) if edge_id in route else 0
        edges = [net.getEdge(e) for e in route[max(pos - 1, 0) :]]
        pts: list[tuple[float, float]] = []
        for e in edges:
            lanes = e.getLanes()
            pts += lanes[min(idx, len(lanes) - 1)].getShape()
        xy = _resample(np.asarray(pts), max_points)
        path = frenet.ReferencePath.from_polyline(xy, max_points)
        here = net.getEdge(edge_id).getLanes()
        width = here[min(idx, len(here) - 1)].getWidth()
        centres = np.array([(i - idx) * width for i in range(len(here))])
        n = r["actors_xy"].shape[1]
        valid = np.isfinite(r["actors_xy"][..., 0])
        actors_sd = np.asarray(to_frenet(jnp.asarray(np.nan_to_num(r["actors_xy"])), path))
        ego_sd = np.asarray(to_frenet(jnp.asarray(r["ego_xy"]), path))
        d_dot0 = (ego_sd[1, 1] - ego_sd[0, 1]) / simulate.STEP
        pad = max_actors - n
        out["ego"].append([ego_sd[0, 0], ego_sd[0, 1], r["ego_speed"][0], d_dot0])
        out["ego_accel"].append([r["ego_accel"], 0.0])
        out["ego_size"].append(r["ego_size"])
        out["actors"].append(
            np.pad(np.where(valid[..., None], actors_sd, 0.0), ((0, 0), (0, pad), (0, 0)))
        )
        out["actor_speed"].append(
            np.pad(np.where(valid, r["actor_speed"], 0.0), ((0, 0), (0, pad)))
        )
        out["actor_valid"].append(np.pad(valid, ((0, 0), (0, pad))))
        out["actor_size"].append(np.concatenate([r["actor_size"], np.tile([4.5, 1.8], (pad, 1))]))
        out["lane_centers"].append(np.pad(centres, (0, 6 - len(centres)), constant_values=np.nan))
        out["lane_width"].append(width)
        out["sl2015"].append(ego_sd)
        # fixed shape for the npz: pad the vertices with NaN rows
        out["path_xy"].append(
            np.pad(xy, ((0, max_points - len(xy)), (0, 0)), constant_values=np.nan)
        )
        out["v_max"].append(net.getEdge(edge_id).getSpeed())
    return {k: np.asarray(v) for k, v in out.items()}


def _resample(xy: np.ndarray, max_points: int) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
    xy = xy[keep]
    if len(xy) <= max_points:
        return xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], max_points)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], 1)


def _assemble(arrays: dict[str, np.ndarray], metas: list[dict], task: int = 0):
    """Stacked Frenet arrays -> a batched, validated ``Scenario`` (validated once)."""
    import jax
    import jax.numpy as jnp

    from stgjax import frenet, types

    n = arrays["ego"].shape[0]
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    centres = arrays["lane_centers"]
    lane_valid = np.isfinite(centres)
    half = arrays["lane_width"] / 2
    ego_half_width = arrays["ego_size"][:, 1] / 2
    paths = [
        frenet.ReferencePath.from_polyline(xy[np.isfinite(xy[:, 0])], xy.shape[0])
        for xy in arrays["path_xy"]
    ]
    base = types.Limits.create()
    limits = jax.tree.map(lambda x: jnp.full((n,), x, jnp.float32), base)
    limits = limits.replace(v_max=f32(arrays["v_max"]), v_rec=f32(arrays["v_max"]))
    batch = types.Scenario(
        ego=f32(arrays["ego"]),
        ego_accel=f32(arrays["ego_accel"]),
        ego_size=f32(arrays["ego_size"]),
        actors=f32(arrays["actors"]),
        actor_speed=f32(arrays["actor_speed"]),
        actor_valid=jnp.asarray(arrays["actor_valid"], bool),
        actor_size=f32(arrays["actor_size"]),
        d_lower=f32(np.nanmin(centres, axis=1) - half + ego_half_width),
        d_upper=f32(np.nanmax(centres, axis=1) + half - ego_half_width),
        lane_width=f32(arrays["lane_width"]),
        lane_centers=f32(np.where(lane_valid, centres, 0.0)),
        lane_valid=jnp.asarray(lane_valid),
        limits=limits,
        task=jnp.full((n,), task, jnp.int32),
        reference_path=jax.tree.map(lambda *x: jnp.stack(x), *paths),
        sl2015=f32(arrays["sl2015"]),
        sl2015_valid=jnp.ones((n,), bool),
        meta=(("items", tuple(tuple(sorted(m.items())) for m in metas)),),
    )
    return batch.validate()


# --------------------------------------------------------------------------- traffic


def _chunk_key(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:20]


def _chunk_seed(seed: int, density: str, chunk: int) -> int:
    digest = hashlib.sha256(f"{seed}/{density}/{chunk}".encode()).digest()
    return int.from_bytes(digest[:4], "little") % (2**31 - 1)


def _check_density(density: str) -> None:
    if density not in DENSITIES:
        raise ValueError(f"density={density!r}: use one of {sorted(DENSITIES)}")


def traffic(
    density: str,
    n: int,
    seed: int = 0,
    net_file: str | Path | None = None,
    cache: bool = True,
    *,
    cache_path: str | Path | None = None,
    workers: int | None = None,
    progress: bool = True,
    max_actors: int = 24,
):
    """Driving-through-traffic scenarios from real SUMO traffic.

    Args:
      density: ``"low"`` (1-5 actors around the ego over the horizon),
        ``"medium"`` (10-14) or ``"high"`` (15-20).
      n: number of scenarios.
      seed: the same seed gives bit-identical scenarios.
      net_file: a SUMO ``.net.xml``; default a straight 3-lane 80 km/h highway.
        Traffic drives its longest drivable edge sequence.
      cache: read and write the ``.npz`` cache.
      cache_path: cache folder (default ``cache_dir()``).
      workers: SUMO processes (default: the number of CPUs, at most 4).
      progress: show a progress bar.
      max_actors: A, the padding budget.

    Returns:
      A ``Scenario`` with a leading axis n; ``meta`` holds per-scenario items
      (ego id, start time, SUMO seed, net file) under ``"items"``.

    Raises:
      ValueError: unknown density, n <= 0, a missing / unreadable net or one
        with no drivable route.
      RuntimeError: SUMO failed ``MAX_RETRIES`` times in a row (its message).
    """
    _check_density(density)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0:
        raise ValueError(f"n={n} must be a positive number of scenarios")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 1
    ):
        raise ValueError(
            f"workers={workers} must be a positive number of SUMO processes "
            "(or None: the number of CPUs, at most 4)"
        )
    root = cache_dir(cache_path)
    with _network_folder(root, cache) as net_root:
        net = Path(net_file) if net_file is not None else networks.highway(net_root)
        return _traffic(density, n, seed, net, root, cache, workers, progress, max_actors)


def _traffic(density, n, seed, net, root, cache, workers, progress, max_actors):
    """``traffic`` once its network exists."""
    route = tuple(networks.longest_route(net))
    lo, hi, flow = DENSITIES[density]
    params = dict(
        version=CACHE_VERSION, density=density, seed=seed, net=networks.digest(net), route=route,
        flow=flow, lo=lo, hi=hi, chunk=CHUNK, max_actors=max_actors, around=simulate.AROUND,
        sumo=networks.sumo_version(), per_window=simulate.PER_WINDOW,
        vtypes=hashlib.sha256(simulate.VTYPES.encode()).hexdigest()[:12],
    )  # fmt: skip
    folder = root / "traffic"

    def chunk_path(c: int) -> tuple[Path, str]:
        key = _chunk_key(dict(params, chunk_index=c))
        return folder / f"{density}-s{seed}-c{c}-{key}.npz", key

    results: dict[int, dict[str, np.ndarray]] = {}
    have = 0
    c = 0
    while have < n:  # cached chunks first
        path, key = chunk_path(c)
        arrays = _load_chunk(path, key) if cache else None
        if arrays is None:
            break
        results[c] = arrays
        have += arrays["ego"].shape[0]
        c += 1
    if have < n:
        _generate(
            results, c, n - have, density, seed, str(net), route, chunk_path, cache, workers,
            progress, max_actors,
        )  # fmt: skip
    merged: dict[str, list] = {}
    metas: list[dict] = []
    for c in sorted(results):
        arrays = results[c]
        for k in _FIELDS:
            merged.setdefault(k, []).append(arrays[k])
        metas += json.loads(str(arrays["meta"]))
    stacked = {k: np.concatenate(v)[:n] for k, v in merged.items()}
    return _assemble(stacked, metas[:n])


def _generate(
    results, first_chunk, missing, density, seed, net, route, chunk_path, cache, workers,
    progress, max_actors,
) -> None:  # fmt: skip
    """Runs SUMO chunks from ``first_chunk`` on until ``missing`` more scenarios exist."""
    from tqdm.auto import tqdm

    lo, hi, flow = DENSITIES[density]
    workers = workers or min(os.cpu_count() or 1, 4)
    bar = tqdm(total=missing, desc=f"SUMO {density}", unit="scenario", disable=not progress)
    failures: list[str] = []
    got, next_chunk = 0, first_chunk
    sumo = networks.sumo_binary("sumo")

    def job(c):
        return simulate.Job(
            net, route, flow, lo, hi, CHUNK, _chunk_seed(seed, density, c), max_actors, sumo
        )

    with tempfile.TemporaryDirectory() as tmp, _terminate_as_exit():
        pending: dict[int, tuple[subprocess.Popen, Path]] = {}
        try:
            while True:
                while len(pending) < workers and got + len(pending) * CHUNK < missing:
                    c = next_chunk
                    next_chunk += 1
                    spec, out = Path(tmp) / f"{c}.json", Path(tmp) / f"{c}.pkl"
                    spec.write_text(json.dumps(dataclasses.asdict(job(c))))
                    with open(out.with_suffix(".err"), "w") as err:
                        proc = subprocess.Popen(
                            [sys.executable, simulate.__file__, str(spec), str(out)],
                            stdout=subprocess.DEVNULL, stderr=err,
                            env=dict(os.environ, OMP_NUM_THREADS="1"),
                        )  # fmt: skip
                    pending[c] = (proc, out)
                if not pending:
                    break
                c, (proc, out) = _wait_any(pending)
                del pending[c]
                err_file = out.with_suffix(".err")
                stderr = err_file.read_text() if err_file.exists() else ""
                if proc.returncode != 0 or not out.exists():
                    failures.append(
                        f"run {c} (SUMO seed {job(c).seed}, exit {proc.returncode}): "
                        f"{stderr.strip()[-500:]}"
                    )
                    if len(failures) >= MAX_RETRIES:
                        raise RuntimeError(
                            f"SUMO failed {len(failures)} times; the successful runs are cached. "
                            + " | ".join(failures)
                        )
                    continue
                with open(out, "rb") as f:
                    raw = pickle.load(f)["scenarios"]
                if not raw:
                    continue
                arrays = _to_frenet_arrays(raw, net, max_actors)
                metas = [
                    dict(density=density, seed=seed, chunk=c, ego_id=r["ego_id"], t0=r["t0"],
                         actor_ids=",".join(r["actor_ids"]), net_file=net, sumo_seed=job(c).seed)
                    for r in raw
                ]  # fmt: skip
                arrays["meta"] = np.asarray(json.dumps(metas))
                path, key = chunk_path(c)
                arrays["key"], arrays["version"] = np.asarray(key), np.asarray(CACHE_VERSION)
                arrays["checksum"] = np.asarray(_checksum(arrays))
                if cache:
                    _atomic_savez(path, arrays)
                results[c] = arrays
                got += len(raw)
                bar.update(min(len(raw), missing - bar.n))
        finally:  # an error, Ctrl-C or SIGTERM: no SUMO run outlives this call
            for proc, _ in pending.values():
                proc.kill()
                proc.wait()
            bar.close()


def _wait_any(pending: dict) -> tuple[int, tuple]:
    """The first finished (chunk, (process, output path)) of ``pending``."""
    while True:
        for c, item in pending.items():
            if item[0].poll() is not None:
                return c, item
        time.sleep(0.02)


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
        arrays = _read_chunk(path)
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


# tasks uses the cache helpers above
from stgjax.scenarios.tasks import exit_ramp, merge  # noqa: E402

__all__ = ["cache_dir", "exit_ramp", "inspect", "merge", "networks", "traffic"]
