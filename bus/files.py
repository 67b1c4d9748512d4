"""Small file helpers shared by tools: writes that a reader never sees half done."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from atomic_file import write_text_atomic

# Set by the launcher for every process it starts: the run's folder (logs, summaries, the nodes' RunState files).
RUN_DIR_ENV = "DEEPIPC_RUN_DIR"


def new_run_dir(parent: str | Path, prefix: str = "") -> Path:
    """Makes and returns a new folder ``parent/<prefix><YYYYmmdd-HHMMSS>`` (``.1``, ``.2`` ... when one of that
    second exists already): every launch and evaluation gets its own, so none overwrites another's files. Made with
    ``mkdir`` so two started in the same second cannot both take one name."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    base = prefix + time.strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        path = parent / (base if n == 0 else f"{base}.{n}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"{parent}: no free run folder name for {base} after 1000 tries")


def write_json_atomic(path: Path, obj) -> None:
    """Writes JSON via a temporary file in the same folder and a rename: a reader sees the old file or the new."""
    write_text_atomic(path, json.dumps(obj, indent=1))


class RunState:
    """A node's small JSON state in the launcher's run folder (``DEEPIPC_RUN_DIR``), for its next life after a
    restart: the localization's route point, the mock WHILL's pose. A run folder is one run, so what an earlier
    life left there is ours to resume; outside a launcher there is none (:meth:`of_run`)."""

    def __init__(self, path: Path, log) -> None:
        self.path = Path(path)
        self.log = log

    @classmethod
    def of_run(cls, name: str, log) -> "RunState | None":
        run_dir = os.environ.get(RUN_DIR_ENV)
        return cls(Path(run_dir) / name, log) if run_dir else None

    def load(self) -> dict | None:
        """The saved object, or None when there is none or it cannot be read (logged with the reason)."""
        if not self.path.is_file():
            return None
        try:
            saved = json.loads(self.path.read_text())
            if not isinstance(saved, dict):
                raise ValueError(f"a JSON {type(saved).__name__}, not an object")
            return saved
        except (OSError, ValueError) as e:
            self.log.warning("not resuming from %s: %s", self.path, e)
            return None

    def save(self, obj: dict) -> None:
        write_json_atomic(self.path, obj)
