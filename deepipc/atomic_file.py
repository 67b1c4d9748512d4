"""One way to write a file that a reader, a crash or a power cut never sees half written: into a temporary file
beside it, flushed and fsynced, then renamed over it (``os.replace`` is atomic on one file system). What the
library writes this way: checkpoints, training states, the prepared-start entries and the precision verdicts.

Standard library only (torch-free: a cached start must not import torch to write its verdict).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import IO, Callable


def write_file_atomic(path: str | os.PathLike, write: Callable[[IO], None], *, binary: bool = False) -> Path:
    """Makes ``path``'s folder, calls ``write(f)`` on a temporary file there and renames it into place; on any error
    (raised from ``write`` too) the temporary file is removed and the old file, if any, stays as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
