"""Atomic file writes: a file appears whole under its name or not at all.

Every writer in stgjax (the bench's reports, the scenario cache, networks,
figures) goes through ``replacing``: the content is written to a hidden
temporary file in the target's folder and renamed over the target, which is
atomic on POSIX file systems; on an error the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """Yields a temporary path to write; on success it replaces ``path``.

    The temporary name keeps ``path``'s suffix (tools such as ``savefig`` or
    ``np.savez`` pick the format from it) and starts with a dot, so globs over
    the folder never see it. The folder is created if missing; the file gets
    mode 0644.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=f".part{path.suffix}"
    )
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: str | Path, text: str) -> Path:
    """Writes ``text`` to ``path`` atomically; returns the path."""
    with replacing(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically; returns the path."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def unwritable(folder: str | Path) -> str | None:
    """Why files cannot be written into ``folder`` (created if missing), or
    None: what the command lines check before any work."""
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        return err.strerror or type(err).__name__
    return None
