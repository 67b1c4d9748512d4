"""Forged messages against the running pipeline: every crafted case (tests/crafted.py) is sent to every key the
pipeline's nodes consume, and every process is still the same process afterwards (same PID, same generation), still
running, with each of its inputs' rejections counted in its heartbeat.

One launch of the pipeline's nodes (the mock devices but the camera, whose rendering would only add CPU load:
its input, sim.pose, is attacked in the GNSS and IMU mocks, the safety driver and the monitor), then rounds of a few
cases each: a node's input queue holds 4 samples, so a round is at most 3 cases and the next round starts when
every node's heartbeat shows the round's rejections (a condition, not a sleep). A round that a busy node's queue
dropped a sample of (its heartbeat says so) is sent again."""

from __future__ import annotations

import queue
import signal
import sys
import time
from pathlib import Path

import pytest
import zenoh

import crafted
from bus import keys as K
from bus.codec import MessageError, decode

zenoh = pytest.importorskip("zenoh")
VEH = K.DEFAULT_VEHICLE
ROUND = 3  # cases per round: with the publishers' own traffic, at most a node input queue's length (4) at once
ROUTE = ["--route", "test_01"]


def _processes(out_dir) -> dict[str, list[str]]:
    """node name -> argv after the interpreter (the nodes of deploy/processes.toml, the camera aside)."""
    from drivers_mock.world import world_for_seed
    from drivers_mock.world_cmd import export_routes

    routes = export_routes(world_for_seed(), Path(out_dir) / "routes.geojson")  # the launcher's "routes" step
    return {
        "mock_whill": ["-m", "drivers_mock.whill", *ROUTE],
        "mock_gnss": ["-m", "drivers_mock.gnss", *ROUTE],
        "mock_imu": ["-m", "drivers_mock.imu", *ROUTE],
        "localization": ["-m", "nodes.localization", "--route-file", str(routes), *ROUTE],
        "inference": ["-m", "nodes.inference", "--untrained", "tiny", "--backend", "eager", "--threads", "1"],
        "actuator": ["-m", "nodes.actuator", "--engage"],
        "safety": ["-m", "drivers_mock.safety", *ROUTE],
        "monitor": ["-m", "nodes.monitor", "--out-dir", str(out_dir), "--no-video"],
    }


def _heartbeats(session):
    q: queue.Queue = queue.Queue()

    def cb(sample):
        try:
            q.put(decode(sample.payload.to_bytes(), key=K.spec("node.status")))
        except MessageError:
            pass

    return session.declare_subscriber(K.spec("node.status").pattern(VEH), cb), q


def _alive(procs: dict) -> None:
    dead = [n for n, c in procs.items() if c.popen.poll() is not None]
    assert not dead, "\n\n".join(f"{n} exited ({procs[n].popen.returncode}):\n" + "\n".join(procs[n].lines[-15:])
                                   for n in dead)


def _wait_for_counts(q, latest: dict, want, procs: dict, timeout: float = 20.0) -> None:
    """Reads heartbeats into ``latest`` (node -> fields) until ``want(latest)`` holds; fails at once if a
    process exits."""
    t_end = time.monotonic() + timeout
    while not want(latest):
        _alive(procs)
        left = t_end - time.monotonic()
        if left <= 0:
            raise AssertionError("heartbeats did not show the rejections in time:\n" + "\n".join(
                f"{n}: {st['counters']}" for n, st in sorted(latest.items())))
        try:
            m = q.get(timeout=min(left, 0.25))
        except queue.Empty:
            continue
        latest[m["node"]] = {"gen": m.gen, **m.fields}


def test_no_process_dies_of_any_crafted_message_on_any_key(children, router, session, tmp_path):
    sub, beats = _heartbeats(session)
    procs = {}
    for name, argv in _processes(tmp_path).items():  # all started at once, then each waited for
        procs[name] = children([sys.executable, *argv, "--name", name, "-e", router.endpoint,
                                "--log-level", "WARNING"])
    gens = {name: int(c.wait_for(rf"^READY {name} gen=(\d+)", timeout=120).group(1)) for name, c in procs.items()}
    latest: dict[str, dict] = {}
    _wait_for_counts(beats, latest, lambda st: set(procs) <= set(st), procs)
    inputs = {name: sorted(latest[name]["inputs"]) for name in procs}
    before = {name: {i: latest[name]["counters"].get(f"rejected.{i}", 0) for i in inputs[name]} for name in procs}

    keys = [s for s in K.TABLE if not s.placeholders and s.name != "launch.control"]
    # Blocking congestion control: the default drops a sample when the test's own send queue is full (a loaded
    # machine), and a case lost before it left this process would never be counted by any node.
    pubs = {s.name: session.declare_publisher(s.key(VEH), congestion_control=zenoh.CongestionControl.BLOCK)
            for s in keys}
    cases = sorted(crafted.CASES)
    built = {(c, s.name): crafted.build(c, s.msg_type, s.version) for c in cases for s in keys}

    def dropped(st):
        return sum(v for name in procs for k, v in st[name]["counters"].items() if k.startswith("dropped."))

    def send(round_cases):
        for c in round_cases:
            for s in keys:
                payload, att = built[c, s.name]
                pubs[s.name].put(payload, attachment=att)

    resent = 0
    for start in range(0, len(cases), ROUND):
        round_cases = cases[start:start + ROUND]
        n = start + len(round_cases)

        def done(st, n=n):
            return all(st[name]["counters"].get(f"rejected.{i}", 0) - before[name][i] >= n
                       for name in procs for i in inputs[name])

        send(round_cases)
        while True:
            drops = dropped(latest)
            _wait_for_counts(beats, latest, lambda st: done(st) or dropped(st) > drops, procs)
            if done(latest):
                break
            # A node busy with a step when the round came let its input queue drop a sample (its heartbeat counts
            # it): the round goes again, so that every case reaches every input.
            resent += 1
            assert resent <= 10, "input queues keep dropping samples"
            send(round_cases)

    _alive(procs)
    for name, c in procs.items():
        st = latest[name]
        assert (st["pid"], st["gen"]) == (c.pid, gens[name]), name  # the same process, never restarted
        assert st["state"] in ("running", "degraded"), (name, st["state"])
        assert st["counters"].get("step_errors", 0) == 0, (name, st["counters"])
        for i in inputs[name]:
            assert st["counters"][f"rejected.{i}"] - before[name][i] >= len(cases), (name, i)
    for p in pubs.values():
        p.undeclare()
    sub.undeclare()
    for c in procs.values():  # all at once: one by one, the fixture would wait for each in turn
        c.signal(signal.SIGTERM)
    for name, c in procs.items():
        assert c.popen.wait(20) == 0, f"{name} did not stop cleanly:\n" + "\n".join(c.lines[-15:])
