"""Warm standby (bus/standby.py): the launcher keeps a loaded copy of a process waiting and promotes it the moment
the running one dies; a node started as a standby opens no session until it is promoted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from conftest import PROCS, REPO
from nodes import supervisor as S
from bus.standby import PROMOTE, STANDBY_ENV, wait_for_promotion
from nodes.supervisor import ProcessListError, Supervisor, load_process_list

TOY = PROCS / "standby_toy.py"


def _list(tmp_path: Path, extra: str = "", args: str = "") -> Path:
    p = tmp_path / "procs.toml"
    p.write_text(f"[[process]]\nname = 'toy'\ncommand = ['{{python}}', '{TOY}'{args}]\nrestart = 'always'\n"
                 f"standby = true\n{extra}")
    return p


def _until(pred, sup: Supervisor, timeout: float = 20.0) -> None:
    """Polls the launcher (as its main loop does) until ``pred`` holds."""
    t_end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < t_end, "condition not reached; supervisor.log:\n" + \
            (sup.run_dir / "supervisor.log").read_text()
        sup.poll()
        time.sleep(0.01)


@pytest.fixture
def sup_of(tmp_path, monkeypatch):
    monkeypatch.setattr(S, "STANDBY_DELAY_S", 0.2)
    made: list[Supervisor] = []

    def make(path: Path) -> Supervisor:
        s = Supervisor(load_process_list(path), tmp_path / "run", out=open(os.devnull, "w"))
        made.append(s)
        return s

    yield make
    for s in made:
        s.stop_all()


# -- the node side of the protocol ---------------------------------------------------------------------------------
def test_wait_for_promotion_runs_only_on_the_promote_line():
    r, w = os.pipe()
    result: list[bool] = []
    t = threading.Thread(target=lambda: result.append(wait_for_promotion(threading.Event(), r)))
    t.start()
    os.write(w, b"something else\npro")
    os.write(w, PROMOTE[3:])
    t.join(5)
    assert result == [True]
    os.close(w)
    os.close(r)
    r, w = os.pipe()
    os.close(w)
    assert wait_for_promotion(threading.Event(), r) is False  # stdin at its end: the launcher went away
    os.close(r)
    stop = threading.Event()
    stop.set()
    r, w = os.pipe()
    assert wait_for_promotion(stop, r) is False  # SIGTERM while waiting
    os.close(w)  # ends the reader thread


# -- the process list ----------------------------------------------------------------------------------------------
def test_standby_is_kept_for_a_command_and_a_mock_never_for_a_real_bridge(tmp_path):
    p = tmp_path / "procs.toml"
    p.write_text("[[process]]\nname = 'cam'\ndevice = 'camera'\nmock = ['m']\nreal = ['r']\nstandby = true\n"
                 "[[process]]\nname = 'n'\ncommand = ['x']\nstandby = true\n"
                 "[[process]]\nname = 'o'\ncommand = ['y']\n")
    assert [s.standby for s in load_process_list(p)] == [True, True, False]
    assert [s.standby for s in load_process_list(p, devices={"camera": "real"})] == [False, True, False]
    p.write_text("[[process]]\nname = 'n'\ncommand = ['x']\nstandby = 'yes'\n")
    with pytest.raises(ProcessListError, match="standby must be true or false"):
        load_process_list(p)


def test_the_shipped_list_keeps_standbys_for_every_node_the_vehicle_needs(tmp_path):
    specs = {s.name: s for s in load_process_list(REPO / "deploy" / "processes.toml", profile="deepipc",
                                                  run_dir=tmp_path)}
    assert {n for n, s in specs.items() if s.standby} == {"whill", "gnss", "imu", "camera", "localization",
                                                          "inference", "actuator"}
    assert not specs["router"].standby  # not a node_main process: it would be a second router


def _thread_nices(pid: int) -> list[int]:
    return [os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir(f"/proc/{pid}/task")]


# -- the launcher ----------------------------------------------------------------------------------------------------
def test_a_killed_process_hands_over_to_its_standby_at_once(sup_of, tmp_path):
    sup = sup_of(_list(tmp_path))
    sup.start_all()
    p = sup.procs["toy"]
    _until(lambda: p.standby is not None and p.standby.ready.is_set(), sup)
    active, standby = p.popen.pid, p.standby.popen.pid
    assert sup.process_table()[0]["standby"] == "ready"
    if sup.low_priority_standbys:  # it loaded at the lowest priority, every thread of it
        assert set(_thread_nices(standby)) == {S.STANDBY_NICE}
    os.kill(active, signal.SIGKILL)
    t_kill = time.monotonic()
    _until(lambda: p.popen is not None and p.popen.pid == standby and p.ready.is_set(), sup)
    took = time.monotonic() - t_kill
    assert took < 1.0, f"the promoted standby printed READY {took:.2f} s after the kill"
    assert set(_thread_nices(standby)) == {sup.own_nice}  # the process's own priority back, every thread
    assert p.restarts == 1 and sup.failure is None
    log = (sup.run_dir / "supervisor.log").read_text()
    assert f"toy: started pid {standby} (its standby, promoted), restart #1" in log
    # a new standby comes after the delay, and the next death hands over to it as well
    _until(lambda: p.standby is not None and p.standby.ready.is_set(), sup)
    second = p.standby.popen.pid
    assert second not in (active, standby)
    os.kill(standby, signal.SIGKILL)
    _until(lambda: p.popen is not None and p.popen.pid == second and p.ready.is_set(), sup)
    assert p.restarts == 2


def test_without_a_ready_standby_the_restart_is_cold(sup_of, tmp_path):
    sup = sup_of(_list(tmp_path, args=", '--standby-build-s', '30'"))  # its standby still loading when it dies
    sup.start_all()
    p = sup.procs["toy"]
    _until(lambda: p.standby is not None, sup)
    loading = p.standby.popen.pid
    os.kill(p.popen.pid, signal.SIGKILL)
    _until(lambda: p.popen is not None and p.popen.pid != loading and p.restarts == 1, sup)
    assert p.standby is not None and p.standby.popen.pid == loading  # kept for next time


def test_a_standby_that_cannot_start_is_given_up_without_stopping_the_run(sup_of, tmp_path):
    sup = sup_of(_list(tmp_path, args=", '--fail-standby'"))
    sup.start_all()
    p = sup.procs["toy"]
    _until(lambda: p.standby_failures >= S.STANDBY_MAX_FAILURES, sup)
    for _ in range(20):
        sup.poll()
    assert p.standby is None and p.standby_next is None
    assert sup.failure is None and p.popen.poll() is None  # the running one goes on
    log = (sup.run_dir / "supervisor.log").read_text()
    assert "its standby died (exit 3) before it was ready; last output: 12:00:00 toy ERROR toy: cannot start" in log
    assert "no more standbys" in log


def test_stopping_the_run_or_the_process_ends_its_standby(sup_of, tmp_path):
    sup = sup_of(_list(tmp_path))
    sup.start_all()
    p = sup.procs["toy"]
    _until(lambda: p.standby is not None and p.standby.ready.is_set(), sup)
    sb = p.standby.popen
    sup.control({"op": "stop", "name": "toy"})
    assert sb.wait(5) == 0  # it stopped without having run
    assert "standby stopped without having run" in (sup.run_dir / "toy.log").read_text()
    for _ in range(20):
        sup.poll()
    assert p.standby is None

    sup2 = sup_of(_list(tmp_path))
    sup2.start_all()
    q = sup2.procs["toy"]
    _until(lambda: q.standby is not None and q.standby.ready.is_set(), sup2)
    pids = [q.popen.pid, q.standby.popen.pid]
    sup2.stop_all()
    for pid in pids:
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


# -- a real node (the mock IMU: the one whose cold start is slowest after inference) ------------------------------------
def test_a_standby_node_is_invisible_on_the_bus_until_promoted(router, session):
    from bus import keys as K

    env = {**os.environ, "PYTHONUNBUFFERED": "1", STANDBY_ENV: "1"}
    proc = subprocess.Popen([sys.executable, "-m", "drivers_mock.imu", "-e", router.endpoint, "--route", "test_01"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO,
                            env=env, start_new_session=True)
    lines: list[str] = []
    try:
        for raw in iter(proc.stdout.readline, b""):
            lines.append(raw.decode().rstrip())
            if lines[-1].startswith("STANDBY"):
                break
        assert lines and lines[-1] == "STANDBY mock_imu", lines
        alive = K.liveliness_key("mock_imu", 0).rsplit("/", 1)[0] + "/*"
        assert [r for r in session.liveliness().get(alive, timeout=1.0) if r.ok is not None] == []
        t0 = time.monotonic()
        proc.stdin.write(PROMOTE)
        proc.stdin.flush()
        for raw in iter(proc.stdout.readline, b""):
            lines.append(raw.decode().rstrip())
            if lines[-1].startswith("READY"):
                break
        assert lines[-1].startswith("READY mock_imu gen="), lines
        took = time.monotonic() - t0
        assert took < 1.0, f"READY {took:.2f} s after the promotion"
        tokens = [r.ok.key_expr for r in session.liveliness().get(alive, timeout=2.0) if r.ok is not None]
        assert len(tokens) == 1, tokens
    finally:
        proc.terminate()
        proc.wait(10)
    assert proc.returncode == 0


def test_a_standby_node_exits_cleanly_when_the_launcher_goes(router):
    # no promotion ever comes: stdin at its end (the launcher is gone) ends the standby with 0, without running
    env = {**os.environ, "PYTHONUNBUFFERED": "1", STANDBY_ENV: "1"}
    out = subprocess.run([sys.executable, "-m", "drivers_mock.imu", "-e", router.endpoint, "--route", "test_01"],
                         stdin=subprocess.DEVNULL, capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "STANDBY mock_imu" in out.stdout and "READY" not in out.stdout
    assert "standby stopped without having run" in out.stdout


def test_a_standby_that_never_gets_ready_is_killed_and_counted(sup_of, tmp_path):
    sup = sup_of(_list(tmp_path, extra="ready_timeout_s = 0.2\n", args=", '--standby-build-s', '60'"))
    sup.start_all()
    p = sup.procs["toy"]
    _until(lambda: p.standby_failures == 1, sup)
    assert "its standby is not ready after" in (sup.run_dir / "supervisor.log").read_text()
    assert p.popen.poll() is None and sup.failure is None
