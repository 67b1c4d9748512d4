"""The bus over real Zenoh on loopback: separate OS processes, a Python router, liveliness, restarts."""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time

import pytest

from conftest import PROCS, start_router
from bus import keys as K
from bus.codec import decode, encode

zenoh = pytest.importorskip("zenoh")
VEH = K.DEFAULT_VEHICLE


def _node(children, router, *extra):
    c = children([sys.executable, str(PROCS / "toy_plant.py"), "-e", router.endpoint, "--log-level", "INFO", *extra])
    m = c.wait_for(r"^READY toyplant gen=(\d+)")
    c.gen = int(m.group(1))
    return c


def _subscribe(session, key_expr):
    q: queue.Queue = queue.Queue()

    def cb(sample):
        att = sample.attachment
        q.put((str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes(),
               time.monotonic()))

    return session.declare_subscriber(key_expr, cb), q


def _liveliness(session):
    q: queue.Queue = queue.Queue()
    sub = session.liveliness().declare_subscriber(K.liveliness_pattern(VEH),
                                                  lambda s: q.put((str(s.key_expr), s.kind, time.monotonic())),
                                                  history=True)
    return sub, q


def _next(q, timeout=10.0, pred=lambda item: True):
    t_end = time.monotonic() + timeout
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            raise AssertionError("timed out waiting for a message")
        item = q.get(timeout=left)
        if pred(item):
            return item


def _cmd(throttle, seq):
    return encode("DriveCommand", {"steering": 0.0, "throttle": throttle, "plan_seq": -1}, seq=seq,
                  stamp_ns=time.time_ns(), source="test", gen=1)


def test_pubsub_between_processes_through_router(children, router):
    node = _node(children, router)
    # A second OS process: the echo tool, subscribed through the same router.
    echo = children([sys.executable, "-m", "nodes", "echo", "whill.state", "-n", "3", "-e", router.endpoint,
                     "--duration", "20"])
    for _ in range(3):
        echo.wait_for(r'"type": "WhillState"')
    assert echo.popen.wait(10) == 0
    node.stop()


def test_node_receives_commands_and_publishes(children, router, session):
    node = _node(children, router)
    sub, q = _subscribe(session, K.key("whill.state", VEH))
    pub = session.declare_publisher(K.key("control.cmd", VEH))
    seq = 0
    # Keep the command fresh (it is stale after 0.2 s) until the node reflects it.
    deadline = time.monotonic() + 10
    while True:
        payload, _ = _cmd(0.5, seq)
        pub.put(payload)
        seq += 1
        _, p, a, _ = _next(q)
        m = decode(p, a)
        if m["applied_throttle"] == 0.5:
            break
        assert time.monotonic() < deadline, "the node never applied the command"
    assert m.gen == node.gen and m.source == "toyplant" and m.valid
    sub.undeclare()
    pub.undeclare()


def test_malformed_input_is_rejected_with_a_reason_and_the_node_keeps_running(children, router, session):
    node = _node(children, router)
    sub, q = _subscribe(session, K.key("node.status", VEH, node="toyplant"))
    pub = session.declare_publisher(K.key("control.cmd", VEH))
    pub.put(b"\xde\xad\xbe\xef")  # not msgpack
    bad = encode("GnssFix", *_gnss(), seq=0, stamp_ns=1, source="test", gen=1)[0]  # wrong type on this key
    pub.put(bad)
    node.wait_for(r"rejected a message on cmd: malformed msgpack")
    node.wait_for(r"rejected a message on cmd: wrong type: the key carries DriveCommand v1, this message is GnssFix")

    def has_rejects(item):
        st = decode(item[1]).fields
        return st["counters"].get("rejected.cmd", 0) >= 2

    st = decode(_next(q, pred=has_rejects)[1]).fields
    assert st["state"] == "running"
    assert "rejected" in st["inputs"]["cmd"]["reason"]
    assert node.popen.poll() is None
    sub.undeclare()
    pub.undeclare()


def _gnss():
    from bus.messages import example

    return example("GnssFix")


def test_liveliness_appears_and_vanishes_when_killed(children, router, session):
    sub, q = _liveliness(session)
    node = _node(children, router)
    key = K.liveliness_key("toyplant", node.gen, VEH)
    _next(q, pred=lambda it: it[0] == key and it[1] == zenoh.SampleKind.PUT)
    node.signal(signal.SIGKILL)
    t_kill = time.monotonic()
    _, _, t_gone = _next(q, timeout=5, pred=lambda it: it[0] == key and it[1] == zenoh.SampleKind.DELETE)
    assert t_gone - t_kill < 2.0
    sub.undeclare()


def test_a_frozen_process_is_noticed_within_about_a_second(children, router, session):
    sub, q = _liveliness(session)
    node = _node(children, router)
    key = K.liveliness_key("toyplant", node.gen, VEH)
    _next(q, pred=lambda it: it[0] == key and it[1] == zenoh.SampleKind.PUT)
    node.signal(signal.SIGSTOP)
    t_stop = time.monotonic()
    _, _, t_gone = _next(q, timeout=6, pred=lambda it: it[0] == key and it[1] == zenoh.SampleKind.DELETE)
    # Lease 1 s: noticed after about a second (the default lease of 10 s would take 10).
    assert t_gone - t_stop < 2.5
    node.signal(signal.SIGCONT)
    sub.undeclare()


def test_router_restart_is_survived(children, router, session):
    node = _node(children, router)
    sub, q = _subscribe(session, K.key("whill.state", VEH))
    _next(q)
    router.signal(signal.SIGKILL)
    router.popen.wait()
    while not q.empty():
        q.get()
    t_restart = time.monotonic()
    start_router(children, router.port)
    # Both the node and this test's session reconnect by themselves; messages flow again.
    _, p, a, t_back = _next(q, timeout=10)
    assert decode(p, a).gen == node.gen  # the same process, not a restarted one
    assert t_back - t_restart < 3.0, f"rejoined after {t_back - t_restart:.2f} s"
    sub.undeclare()


def test_sigterm_stops_cleanly_with_a_last_status(children, router, session):
    node = _node(children, router)
    sub, q = _subscribe(session, K.key("node.status", VEH, node="toyplant"))
    _next(q)  # a heartbeat came: the node is up
    node.signal(signal.SIGTERM)
    assert node.popen.wait(5) == 0
    last = decode(_next(q, pred=lambda it: decode(it[1]).fields["state"] == "stopping")[1])
    assert last.gen == node.gen
    node.wait_for(r"toyplant stopped")
    sub.undeclare()


def test_client_without_router_fails_with_a_clear_error(children):
    from conftest import free_port

    port = free_port()
    c = children([sys.executable, str(PROCS / "toy_plant.py"), "-e", f"tcp/127.0.0.1:{port}",
                  "--connect-timeout", "0.5"])
    assert c.popen.wait(15) == 2
    c.wait_for(r"cannot open a zenoh session .*Is the router running")
