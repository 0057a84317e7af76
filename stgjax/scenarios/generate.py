"""Driving-through-traffic scenarios (paper §IV-A) from real SUMO traffic.

``traffic(density, n, seed)`` simulates traffic with the SL2015 sublane model
through ``libsumo`` (one simulation per process, a pool of processes), draws
egos from the traffic, records the actors around each ego over the 5 s horizon
and returns a batched ``Scenario`` (leading axis n) in the Frenet frame of the
ego's lane sequence. The ego's own SUMO trajectory is the SL2015 baseline.

Generation happens in chunks of ``CHUNK`` scenarios, one SUMO run each, cached
(``cache``): a crash in one run loses only that run, a fixed seed gives
bit-identical scenarios, concurrent runs write the same file names, and a stale
or corrupt file is regenerated. The SUMO processes are started with ``Popen``
and polled (not ``concurrent.futures``) so that an error, Ctrl-C or SIGTERM can
end every one of them before the call returns.
"""

from __future__ import annotations

import contextlib
import dataclasses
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
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stgjax.core.types import DEFAULT_MAX_ACTORS
from stgjax.scenarios import networks, simulate
from stgjax.scenarios.cache import (
    CACHE_VERSION,
    cache_dir,
    checksum,
    load_chunk,
    network_folder,
    save_chunk,
)
from stgjax.scenarios.convert import FIELDS, assemble, to_frenet_arrays

CHUNK = 25  # scenarios per SUMO run
DENSITIES = {  # actors around the ego over the horizon, and the flow that yields them
    "low": (1, 5, 1200.0),
    "medium": (10, 14, 5000.0),
    "high": (15, 20, 8000.0),
}
MAX_RETRIES = 3


@contextlib.contextmanager
def terminate_as_exit():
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


def _chunk_key(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:20]


def _chunk_seed(seed: int, density: str, chunk: int) -> int:
    digest = hashlib.sha256(f"{seed}/{density}/{chunk}".encode()).digest()
    return int.from_bytes(digest[:4], "little") % (2**31 - 1)


def job(
    net: str,
    route: tuple[str, ...],
    density: str,
    sumo_seed: int,
    max_actors: int = DEFAULT_MAX_ACTORS,
) -> simulate.Job:
    """The SUMO run of one chunk (``sumo_drive`` replays it from a scenario's meta)."""
    lo, hi, flow = DENSITIES[density]
    sumo = networks.sumo_binary("sumo")
    return simulate.Job(net, route, flow, lo, hi, CHUNK, sumo_seed, max_actors, sumo)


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
    max_actors: int = DEFAULT_MAX_ACTORS,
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
    with network_folder(root, cache) as net_root:
        net = Path(net_file) if net_file is not None else networks.highway(net_root)
        return _traffic(density, n, seed, net, root, cache, workers, progress, max_actors)


@dataclasses.dataclass(frozen=True)
class _Run:
    """One ``traffic`` call: what its chunks are simulated from and where they go."""

    density: str
    seed: int
    net: str
    route: tuple[str, ...]
    max_actors: int
    cache: bool
    workers: int | None
    progress: bool
    chunk_path: Callable[[int], tuple[Path, str]]  # chunk index -> (file, key)

    def job(self, c: int) -> simulate.Job:
        seed = _chunk_seed(self.seed, self.density, c)
        return job(self.net, self.route, self.density, seed, self.max_actors)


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

    run = _Run(density, seed, str(net), route, max_actors, cache, workers, progress, chunk_path)
    results: dict[int, dict[str, np.ndarray]] = {}
    have = 0
    c = 0
    while have < n:  # cached chunks first
        path, key = chunk_path(c)
        arrays = load_chunk(path, key) if cache else None
        if arrays is None:
            break
        results[c] = arrays
        have += arrays["ego"].shape[0]
        c += 1
    if have < n:
        _generate(run, results, c, n - have)
    merged: dict[str, list] = {}
    metas: list[dict] = []
    for c in sorted(results):
        arrays = results[c]
        for k in FIELDS:
            merged.setdefault(k, []).append(arrays[k])
        metas += json.loads(str(arrays["meta"]))
    # the chunks were simulated on this network (their keys hold its content), but
    # a cache that moved since holds it under another path: point at today's
    metas = [{**m, "net_file": str(net)} for m in metas[:n]]
    stacked = {k: np.concatenate(v)[:n] for k, v in merged.items()}
    return assemble(stacked, metas)


def _generate(run: _Run, results: dict, first_chunk: int, missing: int) -> None:
    """Runs SUMO chunks from ``first_chunk`` on until ``missing`` more scenarios
    exist, adding each chunk's arrays to ``results`` (and the cache)."""
    from tqdm.auto import tqdm

    workers = run.workers or min(os.cpu_count() or 1, 4)
    bar = tqdm(total=missing, desc=f"SUMO {run.density}", unit="scenario", disable=not run.progress)
    failures: list[str] = []
    got, next_chunk = 0, first_chunk
    job = run.job

    with tempfile.TemporaryDirectory() as tmp, terminate_as_exit():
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
                            env=dict(os.environ, OMP_NUM_THREADS="1", TMPDIR=tmp),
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
                arrays = to_frenet_arrays(raw, run.net, run.max_actors)
                metas = [
                    dict(density=run.density, seed=run.seed, chunk=c, ego_id=r["ego_id"],
                         t0=r["t0"], actor_ids=",".join(r["actor_ids"]), net_file=run.net,
                         sumo_seed=job(c).seed)
                    for r in raw
                ]  # fmt: skip
                arrays["meta"] = np.asarray(json.dumps(metas))
                path, key = run.chunk_path(c)
                arrays["key"], arrays["version"] = np.asarray(key), np.asarray(CACHE_VERSION)
                arrays["checksum"] = np.asarray(checksum(arrays))
                if run.cache:
                    save_chunk(path, arrays)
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
