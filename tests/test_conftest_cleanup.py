"""The test harness itself: a pytest killed by SIGTERM stops the children its tests started (each runs in its own
session, so nothing else would reach them and a launched pipeline would outlive the run, holding ports and CPU)."""

from __future__ import annotations

import os
import signal
import sys
import textwrap
from pathlib import Path

from conftest import Child

TESTS = Path(__file__).resolve().parent


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in state


def test_a_sigtermed_pytest_stops_the_children_its_tests_started(tmp_path):
    inner = tmp_path / "test_holds_a_child.py"
    inner.write_text(textwrap.dedent("""
        import sys, threading
        from conftest import Child

        def test_hold():
            c = Child([sys.executable, "-c", "import time; print('child up', flush=True); time.sleep(600)"])
            c.wait_for("child up")
            print(f"CHILD_PID {c.pid}", flush=True)
            threading.Event().wait()  # until pytest is killed
    """))
    run = Child([sys.executable, "-m", "pytest", "-q", "-s", "-p", "conftest", "-p", "no:cacheprovider",
                 "--rootdir", str(tmp_path), str(inner)],
                env={"PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])})
    try:
        pid = int(run.wait_for(r"CHILD_PID (\d+)", timeout=60)[1])
        assert _alive(pid)
        run.signal(signal.SIGTERM)  # pytest's process group only: the child is in a session of its own
        assert run.popen.wait(timeout=30) == -signal.SIGTERM
        assert not _alive(pid), "the child outlived the pytest that started it"
    finally:
        run.stop()
