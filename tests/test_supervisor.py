"""The launcher: process list checks, restart with back-off, clean stop with no orphans, duration summary."""

from __future__ import annotations

import re
import signal
import sys
import time
from pathlib import Path

import psutil
import pytest

from conftest import PROCS, REPO, free_port
from nodes.supervisor import ProcessListError, Supervisor, load_process_list


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "procs.toml"
    p.write_text(text)
    return p


def test_the_shipped_process_list_loads_with_every_device_mock():
    specs = load_process_list(REPO / "deploy" / "processes.toml")
    assert specs[0].name == "router"
    devices = {s.device: s.variant for s in specs if s.device}
    assert devices == {"whill": "mock", "gnss": "mock", "imu": "mock", "camera": "mock"}
    assert all("{" not in c for s in specs for c in s.command)
    deepipc = {s.name for s in load_process_list(REPO / "deploy" / "processes.toml", profile="deepipc")}
    expert = {s.name for s in load_process_list(REPO / "deploy" / "processes.toml", profile="expert")}
    assert {"inference", "actuator", "safety"} <= deepipc and "expert" not in deepipc
    assert "expert" in expert and not {"inference", "actuator", "safety"} & expert


@pytest.mark.parametrize("text, match", [
    ("", "no \\[\\[process\\]\\]"),
    ("[[process]]\nname = 'a b'\ncommand = ['x']\n", "not a plain word"),
    ("[[process]]\nname = 'a'\ncommand = 'x'\n", "non-empty list"),
    ("[[process]]\nname = 'a'\ncommand = ['{nope}']\n", "unknown variable"),
    ("[[process]]\nname = 'a'\ncommand = ['x']\nrestart = 'sometimes'\n", "restart must be"),
    ("[[process]]\nname = 'a'\ndevice = 'cam'\nmock = ['x']\n[[process]]\nname = 'a'\ncommand = ['y']\n", "duplicate"),
    ("[[process]\n", "not valid TOML"),
])
def test_bad_process_lists_are_named(tmp_path, text, match):
    with pytest.raises(ProcessListError, match=match):
        load_process_list(_write(tmp_path, text))


def test_device_selection_errors(tmp_path):
    p = _write(tmp_path, "[[process]]\nname = 'cam'\ndevice = 'camera'\nmock = ['x']\n")
    with pytest.raises(ProcessListError, match="no 'real' command for device 'camera'"):
        load_process_list(p, devices={"camera": "real"})
    with pytest.raises(ProcessListError, match="unknown devices: lidar"):
        load_process_list(p, devices={"lidar": "real"})
    with pytest.raises(ProcessListError, match="not found"):
        load_process_list(tmp_path / "missing.toml")


def _wait(pred, timeout=20.0, sup=None):
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError("condition not reached")
        if sup is not None:
            sup.poll()
        time.sleep(0.02)


def test_crashed_process_restarts_with_backoff(tmp_path):
    p = _write(tmp_path, f"[[process]]\nname = 'crasher'\ncommand = ['{{python}}', '{PROCS / 'crasher.py'}']\n"
                         "restart = 'on-failure'\nready = false\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    sup.start_all()
    _wait(lambda: sup.procs["crasher"].restarts >= 3, sup=sup)
    sup.stop_all()
    log = (tmp_path / "run" / "supervisor.log").read_text()
    delays = [float(x) for x in re.findall(r"restarting in ([\d.]+) s", log)]
    assert delays[:3] == [0.1, 0.2, 0.4]  # exponential back-off from BACKOFF_FIRST_S
    assert "exited with 3" in log
    assert (tmp_path / "run" / "crasher.log").read_text().count("READY crasher") >= 3


def test_stop_all_leaves_no_orphans(tmp_path):
    p = _write(tmp_path, f"[[process]]\nname = 'forker'\ncommand = ['{{python}}', '{PROCS / 'forker.py'}']\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    sup.start_all()
    log = tmp_path / "run" / "forker.log"
    m = re.search(r"pid=(\d+) child=(\d+)", log.read_text())
    pid, child = int(m.group(1)), int(m.group(2))
    assert psutil.pid_exists(child)
    sup.stop_all()
    for q in (pid, child):
        assert not psutil.pid_exists(q) or psutil.Process(q).status() == psutil.STATUS_ZOMBIE


def test_launch_duration_runs_and_summarises(tmp_path, children):
    port = free_port()
    p = _write(tmp_path, "[[process]]\nname = 'router'\ncommand = ['{python}', '-m', 'nodes', 'router']\n"
                         f"[[process]]\nname = 'toyplant'\ncommand = ['{{python}}', '{PROCS / 'toy_plant.py'}']\n")
    c = children([sys.executable, "-m", "nodes", "launch", "--processes", str(p), "--duration", "4",
                  "--port", str(port), "--run-dir", str(tmp_path / "runs")])
    assert c.popen.wait(40) == 0
    out = "\n".join(c.lines)
    assert re.search(r"ipc/v1/whill0/sensor/whill/state\s+(19|20|21)\.\d+\s+20", out), out
    assert re.search(r"toyplant\s+running", out), out
    run_dir = next((tmp_path / "runs").iterdir())
    assert (run_dir / "summary.txt").is_file() and (run_dir / "toyplant.log").is_file()
    assert "READY toyplant" in (run_dir / "toyplant.log").read_text()
    # Nothing the launcher started is left behind.
    leftovers = [q for q in psutil.process_iter(["cmdline"]) if str(p) in " ".join(q.info["cmdline"] or [])
                 or f"127.0.0.1:{port}" in " ".join(q.info["cmdline"] or [])]
    assert not [q for q in leftovers if q.pid != c.pid and q.status() != psutil.STATUS_ZOMBIE]


def test_launch_sigterm_stops_everything(tmp_path, children):
    port = free_port()
    p = _write(tmp_path, "[[process]]\nname = 'router'\ncommand = ['{python}', '-m', 'nodes', 'router']\n"
                         f"[[process]]\nname = 'forker'\ncommand = ['{{python}}', '{PROCS / 'forker.py'}']\n")
    c = children([sys.executable, "-m", "nodes", "launch", "--processes", str(p), "--port", str(port),
                  "--run-dir", str(tmp_path / "runs")])
    c.wait_for(r"forker: ready")
    run_dir = next((tmp_path / "runs").iterdir())
    m = re.search(r"pid=(\d+) child=(\d+)", (run_dir / "forker.log").read_text())
    c.popen.send_signal(signal.SIGTERM)
    assert c.popen.wait(20) == 0
    for q in map(int, m.groups()):
        assert not psutil.pid_exists(q) or psutil.Process(q).status() == psutil.STATUS_ZOMBIE
