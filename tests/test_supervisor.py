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
from nodes.start_failures import StartFailures
from nodes.supervisor import ProcessListError, Supervisor, load_process_list

# A process that cannot start: it logs why (as node_main does) and exits before its READY line.
FAILING = ("['{python}', '-c', 'import sys; print(\"starting\"); "
           "print(\"12:00:00 bad ERROR bad: cannot start: checkpoint not found: /nonexistent.pt\"); "
           "print(\"bye\"); sys.exit(2)']")
STAYS_UP = "['{python}', '-c', 'import time; print(\"READY up\", flush=True); time.sleep(120)']"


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
    # it was READY each time: the fail-operational path, restarted as long as it takes, never a start failure
    assert sup.failure is None and "before its READY line" not in log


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
    c = children([sys.executable, "-m", "nodes", "launch", "--processes", str(p), "--duration", "8",
                  "--port", str(port), "--run-dir", str(tmp_path / "runs")])
    assert c.popen.wait(120) == 0  # a ceiling for a loaded machine (starting Python processes there took ~30 s)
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


def test_the_start_failure_rule_counts_failed_starts_in_a_row():
    f = StartFailures(limit=3)
    assert [f.exited("a", came_up=False) for _ in range(2)] == [1, 2] and not f.exhausted("a")
    assert [f.exited("b", came_up=False) for _ in range(3)] == [1, 2, 3] and f.exhausted("b")
    # once up in this run, a process is restarted however its restarts end (fail-operational)
    assert f.exited("a", came_up=True) == 0
    assert [f.exited("a", came_up=False) for _ in range(5)] == [0] * 5 and not f.exhausted("a")
    assert not f.exhausted("c")
    assert f.reason("a", 3, None) == "a died 3 times before its READY line; last error: (no output)"


def test_a_process_failing_at_start_stops_the_run_with_its_last_error(tmp_path):
    p = _write(tmp_path, f"[[process]]\nname = 'bad'\ncommand = {FAILING}\nrestart = 'always'\n"
                         f"[[process]]\nname = 'after'\ncommand = {STAYS_UP}\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    t0 = time.monotonic()
    sup.start_all()  # returns: it does not loop on the failing process
    try:
        assert sup.failure == ("bad died 3 times before its READY line; last error: "
                               "12:00:00 bad ERROR bad: cannot start: checkpoint not found: /nonexistent.pt")
        assert sup.stop_event.is_set() and sup.procs["bad"].restarts == 2
        assert sup.procs["after"].popen is None, "nothing after it was started"
        log = (tmp_path / "run" / "supervisor.log").read_text()
        assert log.count("bad: died (exit 2) before its READY line; last output: 12:00:00 bad ERROR bad: cannot "
                         "start: checkpoint not found: /nonexistent.pt | bye") == 3
        assert "not ready within" not in log
        assert time.monotonic() - t0 < 30
    finally:
        sup.stop_all()


def test_launch_exits_non_zero_when_a_process_keeps_failing_at_start(tmp_path, children):
    port = free_port()
    p = _write(tmp_path, "[[process]]\nname = 'router'\ncommand = ['{python}', '-m', 'nodes', 'router']\n"
                         f"[[process]]\nname = 'bad'\ncommand = {FAILING}\nrestart = 'always'\n")
    # no --duration: without the rule this would restart 'bad' forever
    c = children([sys.executable, "-m", "nodes", "launch", "--processes", str(p), "--port", str(port),
                  "--run-dir", str(tmp_path / "runs")])
    assert c.popen.wait(60) == 1, "\n".join(c.lines)
    c.stop()
    assert c.lines[-1] == ("error: bad died 3 times before its READY line; last error: "
                           "12:00:00 bad ERROR bad: cannot start: checkpoint not found: /nonexistent.pt")
    run_dir = next((tmp_path / "runs").iterdir())
    assert c.lines[-1] in (run_dir / "summary.txt").read_text()
    assert re.search(r"^bad\s+-\s+2\s+2\s+bad.log$", (run_dir / "summary.txt").read_text(), re.M)


def test_a_requested_variant_failing_at_start_is_given_up_alone(tmp_path):
    p = _write(tmp_path, f"[[process]]\nname = 'gnss'\ndevice = 'gnss'\nrestart = 'always'\nmock = {STAYS_UP}\n"
                         f"real = {FAILING}\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    sup.start_all()
    try:
        rep = sup.control({"op": "start", "device": "gnss", "variant": "real"})
        assert rep["ok"] and rep["name"] == "gnss-real-2"
        state = lambda: {r["name"]: r["state"] for r in sup.control({"op": "list"})["processes"]}
        _wait(lambda: state()["gnss-real-2"] == "failed", sup=sup)
        assert state()["gnss"] == "running" and sup.failure is None and not sup.stop_event.is_set()
        assert "gnss-real-2 died 3 times before its READY line; last error: 12:00:00 bad ERROR" in \
            (tmp_path / "run" / "supervisor.log").read_text()
        # one replacement at a time per slot: requests cannot pile up processes
        assert sup.control({"op": "start", "device": "gnss", "variant": "mock"})["ok"]
        rep = sup.control({"op": "start", "device": "gnss", "variant": "mock"})
        assert not rep["ok"] and "already has gnss, gnss-mock-2: a swap is under way" in rep["error"]
        # once the old one is asked to stop, the next swap may start (a stopping process does not hold the slot)
        assert sup.control({"op": "stop", "name": "gnss"})["ok"]
        rep = sup.control({"op": "start", "device": "gnss", "variant": "mock"})
        assert rep["ok"] and rep["name"] == "gnss-mock-3", rep
    finally:
        sup.stop_all()


def test_a_refused_variant_is_not_started_and_an_undeclared_one_gets_the_lists_refusal(tmp_path):
    """The launcher on an unauthenticated bus refuses a swap to a real bridge (nodes/launch.py sets the reason)."""
    p = _write(tmp_path, f"[[process]]\nname = 'gnss'\ndevice = 'gnss'\nmock = {STAYS_UP}\nreal = {STAYS_UP}\n"
                         f"[[process]]\nname = 'imu'\ndevice = 'imu'\nmock = {STAYS_UP}\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    sup.refused_variants["real"] = "no real bridge on an unauthenticated bus"
    sup.start_all()
    try:
        rep = sup.control({"op": "start", "device": "gnss", "variant": "real"})
        assert not rep["ok"] and rep["error"] == "no real bridge on an unauthenticated bus"
        assert [r["name"] for r in rep["processes"]] == ["gnss", "imu"]  # nothing was started
        rep = sup.control({"op": "start", "device": "imu", "variant": "real"})
        assert not rep["ok"] and "device 'imu' has no 'real' variant" in rep["error"]
        assert "control request refused: no real bridge on an unauthenticated bus" in \
            (tmp_path / "run" / "supervisor.log").read_text()
    finally:
        sup.stop_all()


def test_world_file_reaches_every_process_of_the_simulated_world(tmp_path):
    import argparse

    from drivers_mock.world import WorldError
    from nodes.localization import load_route

    bad = tmp_path / "town.json"
    bad.write_text('{"routes": [')
    specs = load_process_list(REPO / "deploy" / "processes.toml", variables={"world": str(bad)})
    uses_world = {s.name for s in specs if any(a == "--world-seed" for a in s.command)}
    assert {"whill", "gnss", "imu", "camera", "localization", "safety"} <= uses_world
    for s in specs:
        if s.name in uses_world:
            assert s.command[s.command.index("--world") + 1] == str(bad), s.name
    # the localization node reads it too (it used to take only --world-seed), and names the file when it is bad
    args = argparse.Namespace(route_file=None, sim_route="test_01", world_seed=0, world=str(bad))
    with pytest.raises(WorldError, match=f"{bad}: not valid JSON"):
        load_route(args)
