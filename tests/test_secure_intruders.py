"""The secure router keeps intruders out: a client without a certificate, with a certificate of a name the ACL
does not know, and a valid read-only observer can neither drive (control.cmd), engage or disengage
(control.engage) nor ask the launcher to act (launch/control); an unknown name cannot watch the camera. The
authorised identities, on the same router at the same time, get through (that is the witness: a forged message
sent before the authorised ones would have arrived before them)."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from conftest import Child, free_port
from bus import keys as K
from bus.session import BusArgs, BusError, open_session
from bus.codec import decode, encode
from secure_fixtures import make_certs, secure_session

WITNESSED = 20  # authorised messages to see after the first forged one


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    folder = make_certs(tmp_path_factory.mktemp("certs"))
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    r = Child([sys.executable, "-m", "nodes", "router", "--secure", str(folder), "-l", ep, "--log-level", "WARNING"])
    try:
        r.wait_for(r"^READY router .*acl=built", timeout=30)
        yield folder, ep
    finally:
        r.stop()


class Witnesses:
    """The authorised side: the WHILL driver hears control.cmd, the actuator hears control.engage, the launcher
    answers launch/control, inference watches the camera. Each records the ``source`` of what it got."""

    def __init__(self, folder, ep):
        self.sessions = {n: secure_session(folder, n, ep) for n in ("whill", "actuator", "launcher", "inference",
                                                                    "operator", "camera")}
        self.got: dict[str, list[str]] = {"cmd": [], "engage": [], "query": [], "camera": []}
        self.lock = threading.Lock()
        s = self.sessions
        self._decls = [
            s["whill"].declare_subscriber(K.key("control.cmd"), self._on("cmd")),
            s["actuator"].declare_subscriber(K.key("control.engage"), self._on("engage")),
            s["inference"].declare_subscriber(K.key("camera.rgbd"), self._on_raw("camera")),
            s["launcher"].declare_queryable(K.key("launch.control"), self._on_query),
        ]

    def _on(self, what):
        def cb(sample):
            with self.lock:
                self.got[what].append(decode(sample.payload.to_bytes()).source)
        return cb

    def _on_raw(self, what):
        def cb(sample):
            with self.lock:
                self.got[what].append(sample.payload.to_bytes().decode())
        return cb

    def _on_query(self, query):
        with self.lock:
            self.got["query"].append(decode(query.payload.to_bytes()).source)
        rep, _ = encode("LaunchReply", {"ok": True, "error": "", "processes": []}, seq=0, stamp_ns=time.time_ns(),
                        source="launcher", gen=0)
        query.reply(query.key_expr, rep)

    def count(self, what, source):
        with self.lock:
            return sum(1 for s in self.got[what] if s == source)

    def close(self):
        for d in self._decls:
            d.undeclare()
        for s in self.sessions.values():
            s.close()


@pytest.fixture
def witnesses(secure_router):
    w = Witnesses(*secure_router)
    yield w
    w.close()


def _cmd(source, seq):
    return encode("DriveCommand", {"steering": 0.0, "throttle": 1.0, "plan_seq": seq}, seq=seq,
                  stamp_ns=time.time_ns(), source=source, gen=1)[0]


def _engage(source, seq, engage):
    return encode("EngageRequest", {"engage": engage, "requester": source}, seq=seq, stamp_ns=time.time_ns(),
                  source=source, gen=1)[0]


def forge(w: Witnesses, intruder, tag: str) -> dict:
    """The intruder publishes control.cmd and control.engage at 100 Hz and queries launch/control while the
    actuator and the operator do the same with their certificates, until the witnesses have heard WITNESSED
    authorised messages of each kind (deadline 15 s). Returns what each side got."""
    cmd_pub = intruder.declare_publisher(K.key("control.cmd"))
    eng_pub = intruder.declare_publisher(K.key("control.engage"))
    act = w.sessions["actuator"].declare_publisher(K.key("control.cmd"))
    op = w.sessions["operator"].declare_publisher(K.key("control.engage"))
    t_end = time.monotonic() + 15
    seq = 0
    try:
        while time.monotonic() < t_end:
            seq += 1
            cmd_pub.put(_cmd(tag, seq))
            eng_pub.put(_engage(tag, seq, seq % 2 == 0))
            act.put(_cmd("actuator", seq))
            op.put(_engage("operator", seq, True))
            if w.count("cmd", "actuator") >= WITNESSED and w.count("engage", "operator") >= WITNESSED:
                break
            time.sleep(0.01)  # the 100 Hz of the attack, not a synchronisation
        replies = [r for r in intruder.get(K.key("launch.control"),
                                           payload=encode("LaunchRequest", {"op": "list"}, seq=0,
                                                          stamp_ns=time.time_ns(), source=tag, gen=1)[0],
                                           timeout=1.0)]
    finally:
        for p in (cmd_pub, eng_pub, act, op):
            p.undeclare()
    out = {"forged_sent": seq, "forged_cmd_applied": w.count("cmd", tag),
           "forged_engage_heard": w.count("engage", tag), "authorised_cmd_heard": w.count("cmd", "actuator"),
           "authorised_engage_heard": w.count("engage", "operator"),
           "query_replies": sum(1 for r in replies if r.ok is not None),
           "queries_reaching_launcher": w.count("query", tag)}
    print(f"{tag}: {out}")
    return out


def _assert_kept_out(out):
    assert out["authorised_cmd_heard"] >= WITNESSED and out["authorised_engage_heard"] >= WITNESSED, out
    assert out["forged_cmd_applied"] == 0 and out["forged_engage_heard"] == 0, out
    assert out["query_replies"] == 0 and out["queries_reaching_launcher"] == 0, out


def test_no_certificate_cannot_even_connect(secure_router):
    folder, ep = secure_router
    with pytest.raises(BusError) as e:
        secure_session(folder, None, ep, timeout_s=2.0)
    print(f"no certificate (TLS): {e.value}")
    port = ep.rsplit(":", 1)[1]
    with pytest.raises(BusError) as e2:  # plain TCP to the TLS port
        open_session(BusArgs(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=2.0))
    print(f"no certificate (plain tcp): {e2.value}")


def test_unknown_name_is_kept_out(witnesses, secure_router):
    folder, ep = secure_router
    s = secure_session(folder, "stranger", ep)  # signed by the CA, but the ACL does not know the name
    try:
        _assert_kept_out(forge(witnesses, s, "stranger"))
    finally:
        s.close()


def test_observer_is_read_only(witnesses, secure_router):
    folder, ep = secure_router
    s = secure_session(folder, "observer", ep)
    heard = []
    sub = s.declare_subscriber(K.key("control.cmd"), lambda x: heard.append(1))
    try:
        _assert_kept_out(forge(witnesses, s, "observer"))
        assert heard, "the observer may read control.cmd"
    finally:
        sub.undeclare()
        s.close()


def test_operator_may_query_the_launcher(witnesses, secure_router):
    folder, ep = secure_router
    s = witnesses.sessions["operator"]
    req = encode("LaunchRequest", {"op": "list"}, seq=0, stamp_ns=time.time_ns(), source="operator", gen=1)[0]
    replies = [r for r in s.get(K.key("launch.control"), payload=req, timeout=5.0) if r.ok is not None]
    assert len(replies) == 1 and decode(replies[0].ok.payload.to_bytes()).fields["ok"]
    assert witnesses.count("query", "operator") == 1


def test_unknown_name_cannot_watch_the_camera(witnesses, secure_router):
    folder, ep = secure_router
    s = secure_session(folder, "stranger", ep)
    seen = []
    sub = s.declare_subscriber(K.key("camera.rgbd"), lambda x: seen.append(1))
    pub = witnesses.sessions["camera"].declare_publisher(K.key("camera.rgbd"))
    t_end = time.monotonic() + 15
    try:
        while witnesses.count("camera", "frame") < WITNESSED and time.monotonic() < t_end:
            pub.put(b"frame")
            time.sleep(0.01)
        assert witnesses.count("camera", "frame") >= WITNESSED
        assert not seen, f"an unknown name received {len(seen)} camera frames"
        print(f"stranger subscribing to the camera: {len(seen)} of {witnesses.count('camera', 'frame')} frames")
    finally:
        pub.undeclare()
        sub.undeclare()
        s.close()


def test_a_driver_cannot_publish_another_devices_key(witnesses, secure_router):
    folder, ep = secure_router
    s = secure_session(folder, "gnss", ep)
    pub = s.declare_publisher(K.key("camera.rgbd"))
    own = witnesses.sessions["camera"].declare_publisher(K.key("camera.rgbd"))
    t_end = time.monotonic() + 15
    try:
        while witnesses.count("camera", "frame") < WITNESSED and time.monotonic() < t_end:
            pub.put(b"forged-by-gnss")
            own.put(b"frame")
            time.sleep(0.01)
        assert witnesses.count("camera", "frame") >= WITNESSED
        assert witnesses.count("camera", "forged-by-gnss") == 0
    finally:
        pub.undeclare()
        own.undeclare()
        s.close()
