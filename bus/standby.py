"""Warm standby: a second copy of a node, loaded and waiting, that takes over the moment the running one dies.

Why: a node's restart after ``kill -9`` is mostly loading, not work. The mock IMU's filterpy import pulls in
SciPy (1.5 s on a quiet 2-core machine, 2-4 s beside a running pipeline), the inference node maps its compiled
model (~1 s). The vehicle stands still for all of it. A standby has done all of that before it is needed, so the
launcher's restart becomes one line on a pipe.

The protocol, between the launcher (``nodes/supervisor.py``) and ``bus.shell.node_main``:

1. The launcher starts the process's own command with ``DEEPIPC_STANDBY=1`` in its environment and a pipe on its
   stdin.
2. The node parses its options and builds its core (imports, model, world) as on any start, then prints
   ``STANDBY <name>`` and waits. It has opened no Zenoh session yet: it publishes nothing, declares no
   liveliness token, takes no input and, in the secure mode, is no second client of its identity until it runs.
3. When the running copy has died (the launcher saw its exit: never a guess from the bus, which could be a
   partition), the launcher writes ``promote`` on the pipe. The node opens its session, declares everything under
   a new generation, prints its ``READY`` line and runs, exactly as a fresh start would.
4. End of file on stdin (the launcher is gone or dropped it), SIGTERM or SIGINT: the standby exits 0 without
   having run.

A standby is for what can be built twice without harm. A real bridge owns its serial port or camera, so the
launcher never doubles one (``ProcessSpec.standby`` is kept only for a command or a device's ``mock`` variant).
"""

from __future__ import annotations

import os
import sys
import threading

STANDBY_ENV = "DEEPIPC_STANDBY"
STANDBY_LINE = "STANDBY"  # what the node prints once built and waiting: "STANDBY <name>"
PROMOTE = b"promote\n"  # what the launcher writes to make it run


def is_standby(environ: dict[str, str] | None = None) -> bool:
    return (os.environ if environ is None else environ).get(STANDBY_ENV) == "1"


def wait_for_promotion(stop: threading.Event, stdin_fd: int | None = None) -> bool:
    """Blocks until the launcher promotes this standby (True), or until ``stop`` is set or stdin ends (False).

    Reads stdin on a daemon thread so that the signal handlers (which set ``stop``) run on the main thread. With
    ``os.read`` on the descriptor, not ``sys.stdin``: a daemon thread blocked inside a buffered reader at
    interpreter exit aborts the process (it holds the reader's lock), and a stopped standby must exit 0."""
    fd = sys.stdin.fileno() if stdin_fd is None else stdin_fd
    promoted = threading.Event()
    done = threading.Event()

    def read() -> None:
        buf = b""
        try:
            while True:
                chunk = os.read(fd, 256)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                if any(ln + b"\n" == PROMOTE for ln in lines):
                    promoted.set()
                    break
                buf = buf[-256:]
        except OSError:
            pass  # a closed or broken stdin is the launcher going away
        done.set()

    threading.Thread(target=read, name="standby-promotion", daemon=True).start()
    # Wakes at once on the reader's event; ``stop`` (set by a signal handler) is looked at every 50 ms.
    while not (done.wait(0.05) or stop.is_set()):
        pass
    return promoted.is_set() and not stop.is_set()
