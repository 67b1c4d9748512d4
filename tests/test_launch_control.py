"""The launcher's control endpoint starts only what the process list declares: a request with an argv (or any
field the op does not take) is refused with the reason, over the bus as in the pure check; list shows no commands."""

from __future__ import annotations

import sys
import time

import msgpack
import pytest

from conftest import PROCS, free_port
from bus import keys as K
from bus.session import BusArgs, open_session
from bus.codec import decode, encode
from nodes.launch_request import (ListProcesses, RequestRefused, StartVariant, StopProcess, check_request)
from bus.mcap_io import MAGIC
from bus.recording_check import mcap_problem

VARIANTS = {"gnss": ("mock", "real", "replay"), "camera": ("mock",)}
PROCESSES = ("router", "gnss", "camera")


def _check(req, **kw):
    return check_request(req, variants=VARIANTS, processes=PROCESSES, **kw)


@pytest.fixture
def recording(tmp_path):
    p = tmp_path / "rec.mcap"
    p.write_bytes(MAGIC + b"\x01" * 64)
    return p


def test_valid_requests_name_declared_things_only(recording):
    assert _check({"op": "list"}) == ListProcesses()
    assert _check({"op": "stop", "name": "gnss"}) == StopProcess("gnss")
    assert _check({"op": "start", "device": "gnss", "variant": "real"}) == StartVariant("gnss", "real")
    a = _check({"op": "start", "device": "gnss", "variant": "replay", "recording": str(recording)})
    assert a == StartVariant("gnss", "replay", str(recording.resolve()))


@pytest.mark.parametrize("req, reason", [
    ({"op": "start", "device": "gnss", "variant": "mock", "command": ["/bin/sh", "-c", "id"]},
     r"field\(s\) command not allowed .* never a command"),
    ({"op": "start", "device": "gnss", "variant": "mock", "args": ["--port", "/dev/sda"]}, r"field\(s\) args"),
    ({"op": "list", "command": ["ps"]}, r"list: field\(s\) command not allowed \(allowed: none\)"),
    ({"op": "stop", "name": "gnss", "env": {"LD_PRELOAD": "x"}}, r"field\(s\) env not allowed"),
    ({"op": "exec"}, r"unknown op 'exec'"),
    ({"op": "start", "device": "lidar", "variant": "mock"},
     r"no device 'lidar' in this launch \(known: camera, gnss\)"),
    ({"op": "start", "device": "camera", "variant": "real"}, r"device 'camera' has no 'real' variant .*declared: mock"),
    ({"op": "start", "device": "gnss"}, r"needs a variant"),
    ({"op": "start", "variant": "mock"}, r"needs a device"),
    ({"op": "start", "device": "gnss", "variant": "replay"}, r"replay variant of 'gnss' needs a recording"),
    ({"op": "start", "device": "gnss", "variant": "real", "recording": "/x.mcap"}, r"replay variant only"),
    ({"op": "stop", "name": "sshd"}, r"no process 'sshd' in this launch"),
    ({"op": "stop"}, r"needs the name"),
])
def test_requests_beyond_the_process_list_are_refused_with_the_reason(req, reason):
    with pytest.raises(RequestRefused, match=reason):
        _check(req)


def test_a_replay_recording_must_be_an_existing_mcap_file(tmp_path):
    empty, garbage, folder = tmp_path / "empty.mcap", tmp_path / "garbage.mcap", tmp_path / "dir.mcap"
    empty.write_bytes(b"")
    garbage.write_bytes(b"PK\x03\x04 not a recording" * 10)
    folder.mkdir()
    for path, why in ((tmp_path / "missing.mcap", "no such file"), (empty, "empty file"),
                      (garbage, r"not an MCAP file \(it does not start with the MCAP magic"),
                      (folder, "not a regular file")):
        with pytest.raises(RequestRefused, match=f"recording {path}: {why}"):
            _check({"op": "start", "device": "gnss", "variant": "replay", "recording": str(path)})
    assert mcap_problem(tmp_path / "missing.mcap") == "no such file"


def _request(session, fields: dict, version: int = 2):
    """A LaunchRequest as any client on the bus could send it (v1 built by hand: the codec no longer knows it)."""
    if version == 2:
        payload, _ = encode("LaunchRequest", fields, seq=1, stamp_ns=time.time_ns(), source="anyone", gen=0)
    else:
        payload = msgpack.packb({"header": {"type": "LaunchRequest", "ver": version, "seq": 1,
                                            "stamp_ns": time.time_ns(), "source": "anyone", "gen": 0},
                                 "valid": True, "fields": fields}, use_bin_type=True)
    for reply in session.get(K.key("launch.control"), payload=payload, timeout=10.0):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expect=("LaunchReply", 2)).fields
    raise AssertionError("no launcher answered")


def test_launch_request_with_an_argv_is_refused_over_the_bus(tmp_path, children):
    port = free_port()
    marker = tmp_path / "pwned"
    plist = tmp_path / "procs.toml"
    plist.write_text(
        "[[process]]\nname = 'router'\ncommand = ['{python}', '-m', 'nodes', 'router']\n"
        "[[process]]\nname = 'gnss'\ndevice = 'gnss'\nkeys = ['gnss.fix']\n"
        f"mock = ['{{python}}', '{PROCS / 'toy_gnss.py'}', '--label', 'mock']\n")
    launch = children([sys.executable, "-m", "nodes", "launch", "--processes", str(plist), "--port", str(port),
                       "--run-dir", str(tmp_path / "runs")])
    launch.wait_for(r"control endpoint up")
    s = open_session(BusArgs(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        evil = ["/bin/sh", "-c", f"touch {marker}"]
        rep = _request(s, {"op": "start", "device": "gnss", "variant": "mock", "command": evil})
        assert not rep["ok"] and "field(s) command not allowed" in rep["error"]
        rep = _request(s, {"op": "start", "device": "gnss", "variant": "mock", "command": evil}, version=1)
        assert not rep["ok"] and "this message is LaunchRequest v1" in rep["error"]  # the old format, refused
        rep = _request(s, {"op": "start", "device": "gnss", "variant": "real"})
        assert not rep["ok"] and "has no 'real' variant" in rep["error"]
        rep = _request(s, {"op": "list"})
        assert rep["ok"]
        # names, variants, states and PIDs; no command lines
        assert [(p["name"], p["variant"], p["state"]) for p in rep["processes"]] == [
            ("router", None, "running"), ("gnss", "mock", "running")]
        assert all(set(p) == {"name", "device", "variant", "state", "pid", "restarts", "keys", "standby"}
                   and isinstance(p["pid"], int) for p in rep["processes"])
        assert str(PROCS) not in repr(rep)
    finally:
        s.close()
    launch.stop(timeout=20)
    assert not marker.exists(), "the launcher ran a command it was sent"
    assert any("control request refused: start: field(s) command not allowed" in ln for ln in launch.lines)
