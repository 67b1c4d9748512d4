"""The authorised pipeline in the secure mode: `deepipc launch --secure DIR` starts the router with mutual TLS
and the generated access control, every process with its own certificate; the operator engages, the actuator
logs the request with its source and the sender's identity, the WHILL applies the actuator's commands; the
tools (nodes, hz, echo, record, swap) work against the secure router with their own identities. Also: real
devices without --secure are refused with a message that says how to make certificates."""

from __future__ import annotations

import json
import re
import sys
import time
from pathlib import Path

import pytest

from conftest import free_port
from bus import keys as K
from bus.codec import decode, encode
from secure_fixtures import make_certs, secure_session


def _process_list(tmp_path: Path) -> Path:
    py = sys.executable
    mock = lambda mod: f"['{py}', '-m', 'drivers_mock.{mod}', '--route', 'test_01']"
    text = f"""
[[process]]
name = "router"
command = ['{py}', '-m', 'nodes', 'router']
[[process]]
name = "routes"
oneshot = true
command = ['{py}', '-m', 'drivers_mock.world_cmd', '--export-routes', '{{run_dir}}/routes.geojson']
[[process]]
name = "whill"
device = "whill"
keys = ["whill.state"]
mock = {mock('whill')}
real = ['{py}', '-m', 'drivers.whill', '--port', '/dev/null-no-such-whill']
[[process]]
name = "gnss"
device = "gnss"
keys = ["gnss.fix"]
mock = {mock('gnss')}
[[process]]
name = "imu"
device = "imu"
keys = ["imu.heading"]
mock = {mock('imu')}
[[process]]
name = "camera"
device = "camera"
keys = ["camera.rgbd"]
mock = {mock('camera')}
[[process]]
name = "localization"
command = ['{py}', '-m', 'nodes.localization', '--route-file', '{{run_dir}}/routes.geojson', '--route', 'test_01']
[[process]]
name = "inference"
command = ['{py}', '-m', 'nodes.inference', '--untrained', 'tiny', '--backend', 'eager']
ready_timeout_s = 120
[[process]]
name = "actuator"
command = ['{py}', '-m', 'nodes.actuator']
"""
    p = tmp_path / "procs.toml"
    p.write_text(text)
    return p


def _wait_file(path: Path, pattern: str, timeout: float) -> re.Match:
    t_end = time.monotonic() + timeout
    rx = re.compile(pattern)
    while time.monotonic() < t_end:
        if path.is_file():
            m = rx.search(path.read_text(errors="replace"))
            if m:
                return m
        time.sleep(0.1)  # polling a log file for a line, with a deadline
    raise AssertionError(f"no /{pattern}/ in {path} within {timeout} s")


def test_real_device_without_secure_is_refused(tmp_path, children):
    procs = _process_list(tmp_path)
    c = children([sys.executable, "-m", "nodes", "launch", "--processes", str(procs), "--device", "whill=real",
                  "--port", str(free_port()), "--run-dir", str(tmp_path / "runs")])
    assert c.popen.wait(120) == 2
    out = "\n".join(c.lines)
    assert "refusing to start real device bridge(s) whill" in out and "deploy/make_certs.sh" in out
    assert "--insecure-loopback" in out


@pytest.mark.timeout(900)  # the whole pipeline starts (tiny model): ~40 s quiet, minutes on a loaded 2-core box
def test_secure_pipeline_drives_and_tools_work(tmp_path, children):
    certs = make_certs(tmp_path / "certs")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    runs = tmp_path / "runs"
    launch = children([sys.executable, "-m", "nodes", "launch", "--processes", str(_process_list(tmp_path)),
                       "--secure", str(certs), "--port", str(port), "--run-dir", str(runs)])
    launch.wait_for(r"mutual TLS", timeout=30)
    launch.wait_for(r"actuator: ready", timeout=180)
    run_dir = next(runs.iterdir())
    router_log = (run_dir / "router.log").read_text()
    assert "--secure" in router_log and "acl=built" in router_log

    # The operator engages (the actuator starts disengaged), with its own certificate.
    op = secure_session(certs, "operator", ep)
    # The WHILL applies the actuator's commands (zeros) while it is disengaged too, so what says the request
    # got through is the actuator's own state: no longer "disengaged" (engaged, or held for another reason such
    # as a stale plan). A first request can be lost while the new session's routes are still being set up, so
    # it is re-sent until then.
    applied, states = [], []
    wsub = op.declare_subscriber(K.key("whill.state"), lambda s: applied.append(decode(s.payload.to_bytes())))
    asub = op.declare_subscriber(K.key("control.actuator"), lambda s: states.append(decode(s.payload.to_bytes())))
    pub = op.declare_publisher(K.key("control.engage"))
    t_end = time.monotonic() + 60

    def accepted() -> bool:
        return any(m["reason"] != "disengaged" for m in states[-5:])

    while time.monotonic() < t_end and not accepted():
        pub.put(encode("EngageRequest", {"engage": True, "requester": "test-operator"}, seq=0,
                       stamp_ns=time.time_ns(), source="operator-console", gen=7)[0])
        time.sleep(0.5)  # re-send the request until the actuator has taken it (deadline 60 s)
    assert accepted(), f"the actuator never took the engage request: {states[-1:] or 'no state'}"
    assert any(m["applied_source"] == "cmd" for m in applied), "the WHILL never applied an actuator command"
    line = _wait_file(run_dir / "actuator.log", r"ENGAGE request .*", 10).group(0)
    assert "source 'operator-console'" in line and "requester 'test-operator'" in line
    assert "role operator (mutual TLS" in line
    print("actuator log:", line)

    sec = ["--secure", str(certs), "-e", ep]
    nodes = children([sys.executable, "-m", "nodes", "nodes", *sec, "--json"])
    assert nodes.popen.wait(120) == 0, "\n".join(nodes.lines)
    listed = {n["node"] for n in json.loads(nodes.lines[-1])}
    assert {"mock_whill", "mock_camera", "mock_gnss", "mock_imu", "actuator", "inference", "localization"} <= listed, \
        listed
    hz = children([sys.executable, "-m", "nodes", "hz", "whill.state", "control.cmd", *sec, "--duration", "3",
                   "--json"])
    assert hz.popen.wait(120) == 0, "\n".join(hz.lines)
    rates = json.loads(hz.lines[-1])
    assert all(r["count"] > 10 for r in rates.values()), rates
    echo = children([sys.executable, "-m", "nodes", "echo", "control.actuator", "-n", "1", *sec])
    assert echo.popen.wait(120) == 0 and '"engaged"' in "\n".join(echo.lines), "\n".join(echo.lines)
    rec = children([sys.executable, "-m", "nodes", "record", "whill.state", "-o", str(tmp_path / "rec.mcap"),
                    "--duration", "3", *sec])
    assert rec.popen.wait(120) == 0, "\n".join(rec.lines)
    assert (tmp_path / "rec.mcap").stat().st_size > 1000
    # A swap asks the launcher (operator's query); the new process keeps the device's identity.
    sw = children([sys.executable, "-m", "nodes", "swap", "gnss", "--to", "mock", "--timeout", "60", *sec])
    assert sw.popen.wait(180) == 0, "\n".join(sw.lines)
    # The observer is read-only: its swap request is not even delivered.
    sw2 = children([sys.executable, "-m", "nodes", "swap", "gnss", "--to", "mock", "--timeout", "5", *sec,
                    "--identity", "observer"])
    assert sw2.popen.wait(120) != 0
    print("observer swap:", sw2.lines[-1:])
    wsub.undeclare()
    asub.undeclare()
    pub.undeclare()
    op.close()
    launch.stop(timeout=30)
