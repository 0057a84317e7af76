"""The scenario cache: its folder, versioned ``.npz`` files written atomically
and checked on reading (checksum, key, version), and the folder networks are
built in.

A file that is missing, truncated, corrupt, stale (an older ``CACHE_VERSION``)
or keyed differently reads as None, and its producer regenerates it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

from stgjax.core import atomic

CACHE_VERSION = 3  # 3: networks keyed by their content without netconvert's header


def cache_dir(path: str | Path | None = None) -> Path:
    """The cache folder: ``path``, else ``$STGJAX_CACHE``, else ``~/.cache/stgjax``."""
    if path is not None:
        return Path(path)
    env = os.environ.get("STGJAX_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "stgjax"


@contextlib.contextmanager
def network_folder(root: Path, cache: bool):
    """Where networks are built: the cache folder, or with ``cache=False`` a
    temporary folder that lives as long as the block."""
    if cache:
        yield root
    else:
        with tempfile.TemporaryDirectory(prefix="stgjax-net-") as tmp:
            yield Path(tmp)


def save_chunk(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Writes a cache file atomically (``atomic.replacing``)."""
    with atomic.replacing(path) as tmp:
        np.savez(tmp, **arrays)


def checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        if name == "checksum":
            continue
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    return h.hexdigest()


def read_chunk(path: Path) -> dict[str, np.ndarray] | None:
    """A cache file's arrays, or None when it is missing, truncated or corrupt
    (unreadable, or its checksum does not match); the version is not checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if str(arrays["checksum"]) != checksum(arrays):
            return None
        return arrays
    except Exception:  # missing file, truncated zip, bad header, missing field
        return None


def load_chunk(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The chunk's arrays, or None when missing, stale, truncated or corrupt."""
    arrays = read_chunk(path)
    if arrays is None or str(arrays["key"]) != key or int(arrays["version"]) != CACHE_VERSION:
        return None
    return arrays
