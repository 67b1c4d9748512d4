"""One way to write a file that a reader never sees half written: into a temporary file beside it, then renamed
over it (``os.replace`` is atomic on one file system), so a reader sees the old file or the new one, and a failed
write leaves the old one as it was. Every layer writes this way: checkpoints, training states and precision
verdicts (fsynced, so a power cut cannot leave a renamed but empty file), run summaries and node states, the
simulator's world and raster caches, reports.

Standard library only (it imports nothing of the project), so every package can import it
(``tests/test_import_rules.py``); torch-free, so a cached start does not import torch to write its verdict.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import IO, Callable

READABLE = 0o644  # what a plain open() gives under the usual umask; mkstemp's own is 0o600


def write_file_atomic(path: str | os.PathLike, write: Callable[[IO], None], *, binary: bool = False,
                      fsync: bool = True, mode: int | None = None) -> Path:
    """Makes ``path``'s folder, calls ``write(f)`` on a temporary file there and renames it into place; on any error
    (raised from ``write`` too) the temporary file is removed and the old file, if any, stays as it was.

    ``fsync`` flushes the data to the disk before the rename (worth it for what is costly to redo; a cache or a
    summary rewritten often is not). ``mode``: the new file's permission bits; ``None`` keeps the temporary
    file's private 0o600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """``text`` into ``path`` atomically, readable by everyone, not fsynced: summaries, reports, node states."""
    return write_file_atomic(path, lambda f: f.write(text), fsync=False, mode=READABLE)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """``data`` into ``path`` atomically, readable by everyone, not fsynced: caches that processes starting
    together may each write (with the same contents)."""
    return write_file_atomic(path, lambda f: f.write(data), binary=True, fsync=False, mode=READABLE)
