"""The launcher: process list checks, restart with back-off, clean stop with no orphans, duration summary."""

from __future__ import annotations

import json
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


SHIPPED = REPO / "deploy" / "processes.toml"


def test_the_shipped_process_list_loads_with_every_device_mock(tmp_path):
    specs = load_process_list(SHIPPED, run_dir=tmp_path)
    assert specs[0].name == "router"
    devices = {s.device: s.variant for s in specs if s.device}
    assert devices == {"whill": "mock", "gnss": "mock", "imu": "mock", "camera": "mock"}
    assert all("{" not in c for s in specs for c in s.command)
    deepipc = {s.name for s in load_process_list(SHIPPED, profile="deepipc", run_dir=tmp_path)}
    expert = {s.name for s in load_process_list(SHIPPED, profile="expert", run_dir=tmp_path)}
    assert {"inference", "actuator", "safety"} <= deepipc and "expert" not in deepipc
    assert "expert" in expert and not {"inference", "actuator", "safety"} & expert
    # The viewer is optional: started by --view only, reading as the observer.
    assert "view" not in {s.name for s in specs}
    view = [s for s in load_process_list(SHIPPED, include={"view"}, run_dir=tmp_path) if s.name == "view"]
    assert view and view[0].command[-3:] == ["view", "--port", "8765"] and view[0].nice == 10
    with pytest.raises(ProcessListError, match="no optional process nope"):
        load_process_list(SHIPPED, include={"nope"}, run_dir=tmp_path)


@pytest.mark.parametrize("text, match", [
    ("", "no \\[\\[process\\]\\]"),
    ("[[process]]\nname = 'a b'\ncommand = ['x']\n", "not a plain word"),
    ("[[process]]\nname = 'a'\ncommand = 'x'\n", "non-empty list"),
    ("[[process]]\nname = 'a'\ncommand = ['{nope}']\n", "unknown variable"),
    ("[[process]]\nname = 'a'\ncommand = ['x']\nrestart = 'sometimes'\n", "restart must be"),
    ("[[process]]\nname = 'a'\ndevice = 'cam'\nmock = ['x']\n[[process]]\nname = 'a'\ncommand = ['y']\n", "duplicate"),
    ("[[process]\n", "not valid TOML"),
    ("[[process]]\nname = 'a'\ncommand = ['x']\noptional = 'yes'\n", "optional must be true or false"),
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
    rates = json.loads((run_dir / "rates.json").read_text())  # the summary's rates, for scripts
    state = rates["keys"]["ipc/v1/whill0/sensor/whill/state"]
    assert 19 <= state["hz"] < 22 and state["expected_hz"] == 20 and state["count"] > 0, rates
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

    from deepipc.route_file import RouteFileError
    from nodes.localization import load_route

    bad = tmp_path / "town.json"
    bad.write_text('{"routes": [')
    specs = load_process_list(SHIPPED, variables={"world": str(bad)}, run_dir=tmp_path / "run")
    uses_world = {s.name for s in specs if any(a == "--world-seed" for a in s.command)}
    assert {"routes", "whill", "gnss", "imu", "camera", "safety"} <= uses_world
    for s in specs:
        if s.name in uses_world:
            assert s.command[s.command.index("--world") + 1] == str(bad), s.name
    # the localization node follows the routes of the same world: the file its "routes" step exports first
    by_name = {s.name: s for s in specs}
    route_file = str(tmp_path / "run" / "routes.geojson")
    assert by_name["routes"].oneshot and by_name["routes"].command[-2:] == ["--export-routes", route_file]
    loc = by_name["localization"].command
    assert loc[loc.index("--route-file") + 1] == route_file and loc[loc.index("--route") + 1] == "test_01"
    args = argparse.Namespace(route_file=route_file, route="test_01")
    with pytest.raises(RouteFileError, match=f"route file not found: {route_file}"):
        load_route(args)


# -- a oneshot step (the simulated town's routes, exported before the nodes start) ---------------------------------
def _marker_cmd(path: Path, rc: int = 0, line: str = "exported") -> str:
    """A step that writes ``path`` (what the next process needs), prints ``line`` and exits ``rc``."""
    return (f"['{{python}}', '-c', 'import pathlib, sys; pathlib.Path(\"{path}\").write_text(\"x\"); "
            f"print(\"{line}\"); sys.exit({rc})']")


def _needs(path: Path) -> str:
    """A process that is READY only when ``path`` exists at its start, else it dies at once."""
    return (f"['{{python}}', '-c', 'import pathlib, sys, time; pathlib.Path(\"{path}\").is_file() or sys.exit(9); "
            f"print(\"READY after\", flush=True); time.sleep(120)']")


def test_a_oneshot_runs_to_its_end_before_the_next_process_and_is_not_a_dead_node(tmp_path):
    marker = tmp_path / "routes.geojson"
    p = _write(tmp_path, f"[[process]]\nname = 'routes'\noneshot = true\ncommand = {_marker_cmd(marker)}\n"
                         f"[[process]]\nname = 'after'\ncommand = {_needs(marker)}\nrestart = 'always'\n")
    specs = load_process_list(p)
    assert specs[0].oneshot and specs[0].restart == "never" and not specs[0].standby
    sup = Supervisor(specs, tmp_path / "run", out=open("/dev/null", "w"))
    sup.start_all()
    try:
        assert sup.failure is None and sup.procs["after"].ready.is_set(), "after started before the file existed"
        for _ in range(5):
            sup.poll()
        table = {r["name"]: r for r in sup.process_table()}
        assert table["routes"]["state"] == "done" and table["routes"]["restarts"] == 0
        assert table["routes"]["pid"] is None and table["routes"]["standby"] is None
        assert table["after"]["state"] == "running"
        assert sup.procs["routes"].standby_next is None  # no standby is ever scheduled for it
        log = (tmp_path / "run" / "supervisor.log").read_text()
        assert re.search(r"routes: done in [\d.]+ s", log) and "routes: died" not in log
        assert "routes: exited" not in log and "restarting" not in log
        assert "exported" in (tmp_path / "run" / "routes.log").read_text()
        assert [e["oneshot"] for e in __import__("json").loads((tmp_path / "run" / "processes.json").read_text())] \
            == [True, False]
    finally:
        sup.stop_all()
    assert re.search(r"^routes\s+-\s+0\s+0\s+routes.log$", sup.summary(), re.M)


def test_a_failing_oneshot_stops_the_start_with_its_last_line_and_is_not_restarted(tmp_path):
    marker = tmp_path / "routes.geojson"
    p = _write(tmp_path, f"[[process]]\nname = 'routes'\noneshot = true\n"
                         f"command = {_marker_cmd(marker, 2, 'deepipc world: town.json: not valid JSON')}\n"
                         f"[[process]]\nname = 'after'\ncommand = {STAYS_UP}\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    sup.start_all()
    try:
        assert sup.failure == (f"routes (a oneshot step) failed with exit 2; last line: deepipc world: town.json: "
                               f"not valid JSON (see {tmp_path / 'run' / 'routes.log'})")
        assert sup.stop_event.is_set() and sup.procs["after"].popen is None, "nothing after it was started"
        for _ in range(5):
            sup.poll()
        assert sup.procs["routes"].restarts == 0 and sup.procs["routes"].popen is None
        assert sup.procs["routes"].next_start is None and sup.procs["routes"].gave_up  # no restart is scheduled
        assert (tmp_path / "run" / "routes.log").read_text().count("--- start") == 1
    finally:
        sup.stop_all()


def test_a_oneshot_that_does_not_finish_in_time_is_killed_and_stops_the_start(tmp_path):
    p = _write(tmp_path, "[[process]]\nname = 'slow'\noneshot = true\nready_timeout_s = 0.5\n"
                         "command = ['{python}', '-c', 'import time; print(\"working\", flush=True); time.sleep(60)']\n"
                         f"[[process]]\nname = 'after'\ncommand = {STAYS_UP}\n")
    sup = Supervisor(load_process_list(p), tmp_path / "run", out=open("/dev/null", "w"))
    t0 = time.monotonic()
    sup.start_all()
    try:
        assert sup.failure.startswith("slow (a oneshot step) failed with exit -9; last line: did not finish "
                                      "within 0.5 s"), sup.failure
        assert time.monotonic() - t0 < 20 and sup.procs["after"].popen is None
    finally:
        sup.stop_all()


@pytest.mark.parametrize("extra, match", [
    ("standby = true\n", "a oneshot step takes no standby"),
    ("restart = 'always'\n", "a oneshot step takes no restart"),
    ("device = 'gnss'\n", "a oneshot step takes no device"),
    ("ready = false\n", "a oneshot step takes no ready"),
    ("oneshot = 'yes'\n", "oneshot must be true or false"),
])
def test_a_oneshot_refuses_what_keeps_a_process_alive(tmp_path, extra, match):
    text = "[[process]]\nname = 'o'\ncommand = ['x']\n" + ("" if "oneshot" in extra else "oneshot = true\n") + extra
    with pytest.raises(ProcessListError, match=match):
        load_process_list(_write(tmp_path, text))


def test_run_dir_is_a_variable_of_commands_and_of_vars(tmp_path):
    p = _write(tmp_path, "[vars]\nf = '{run_dir}/a.json'\n"
                         "[[process]]\nname = 'a'\ncommand = ['x', '{f}', '{run_dir}', '{python}']\n")
    assert load_process_list(p, run_dir="/r", python="py")[0].command == ["x", "/r/a.json", "/r", "py"]
    assert load_process_list(p, run_dir="/r", variables={"f": "{run_dir}/b"})[0].command[1] == "/r/b"
    with pytest.raises(ProcessListError, match="\\{run_dir\\} in its value is the run folder, known only to a launch"):
        load_process_list(p)
    _write(tmp_path, "[vars]\nrun_dir = 'x'\n[[process]]\nname = 'a'\ncommand = ['x']\n")
    with pytest.raises(ProcessListError, match="\\[vars\\] run_dir is set by the launcher"):
        load_process_list(p, run_dir="/r")


def test_a_real_gnss_is_refused_while_the_route_file_is_the_simulated_towns(tmp_path):
    with pytest.raises(ProcessListError, match=f"--device gnss=real: route_file is still the simulated world's "
                                               f"\\({tmp_path}/routes.geojson\\); give --set route_file="):
        load_process_list(SHIPPED, devices={"gnss": "real"}, run_dir=tmp_path)
    mine = tmp_path / "campus.geojson"
    specs = {s.name: s for s in load_process_list(SHIPPED, devices={"gnss": "real"}, run_dir=tmp_path,
                                                  variables={"route_file": str(mine), "route": "loop"})}
    assert specs["gnss"].variant == "real"
    loc = specs["localization"].command
    assert loc[loc.index("--route-file") + 1:] == [str(mine), "--route", "loop"]
    # the mocks take the town's routes whatever the GNSS: only the real receiver needs a real route
    assert load_process_list(SHIPPED, devices={"camera": "real"}, run_dir=tmp_path)
    p = _write(tmp_path, "[vars]\nr = 'a'\n[[process]]\nname = 'g'\ndevice = 'gnss'\nmock = ['x']\nreal = ['y']\n"
                         "real_needs = ['r']\n")
    with pytest.raises(ProcessListError, match="real_needs must map \\[vars\\] names to what to give"):
        load_process_list(p, devices={"gnss": "real"})


def test_a_swap_to_a_real_gnss_is_refused_while_the_route_file_is_the_simulated_towns(tmp_path):
    p = _write(tmp_path, "[vars]\nroute_file = '{run_dir}/routes.geojson'\n"
                         f"[[process]]\nname = 'gnss'\ndevice = 'gnss'\nmock = {STAYS_UP}\nreal = {STAYS_UP}\n"
                         "real_needs = { route_file = 'a real route' }\n")
    sup = Supervisor(load_process_list(p, run_dir=tmp_path / "run"), tmp_path / "run", out=open("/dev/null", "w"))
    sup.start_all()
    try:
        rep = sup.control({"op": "start", "device": "gnss", "variant": "real"})
        assert not rep["ok"] and rep["error"] == (f"gnss=real: route_file is still the simulated world's "
                                                  f"({tmp_path / 'run'}/routes.geojson); give --set route_file=... "
                                                  f"(a real route) when launching")
        assert [r["name"] for r in rep["processes"]] == ["gnss"]  # nothing was started
    finally:
        sup.stop_all()
    given = load_process_list(p, run_dir=tmp_path / "run", variables={"route_file": "campus.geojson"})
    assert given[0].real_refused is None


def test_launch_refuses_a_real_gnss_on_the_simulated_route_at_load_time(tmp_path, children):
    c = children([sys.executable, "-m", "nodes", "launch", "--device", "gnss=real", "--insecure-loopback",
                  "--port", str(free_port()), "--run-dir", str(tmp_path / "runs")])
    assert c.popen.wait(60) == 2
    c.stop()
    assert "give --set route_file=" in c.lines[-1] and c.lines[-1].startswith("error: --device gnss=real: ")
    assert not (tmp_path / "runs").exists(), "nothing was started"
