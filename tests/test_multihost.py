"""The pipeline split across three hosts, each a network namespace that this test creates (veth pairs on
private addresses, nothing in the machine's own namespace; removed at the end, also on failure):

    vehicle  (router, WHILL, GNSS, IMU, camera, localization, actuator)  10.201.1.1 --- 10.201.1.2  compute
    vehicle                                                              10.201.2.1 --- 10.201.2.2  operator
    compute  (its own router connected router-to-router, inference)
    operator (recorder, monitor: clients of the vehicle's router)

It drives; cutting the vehicle-compute link makes the actuator stop within the plan's staleness budget;
restoring it resumes driving with no human action; the recorder on the operator host loses no message of the
vehicle host's keys (its own link stays up). Plain TCP and the secure mode (mutual TLS, per-process identities,
router-to-router with the compute router's own certificate). Skipped where network namespaces are not
permitted (not root, or a container without CAP_NET_ADMIN)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from conftest import REPO, free_port
from bus import keys as K
from secure_fixtures import NAMES, make_certs
from units import NS

VEHICLE_KEYS = ("whill.state", "gnss.fix", "imu.heading", "imu.raw", "route.local", "control.cmd",
                "control.actuator", "sim.pose")


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class Hosts:
    def __init__(self, tag: str):
        self.ns = {h: f"dp{h[0]}{tag}" for h in ("vehicle", "compute", "operator")}
        self.cut_link = f"vc{tag}"  # the vehicle's end of the vehicle-compute pair
        self.addr = {"vehicle-c": "10.201.1.1", "compute": "10.201.1.2", "vehicle-o": "10.201.2.1",
                     "operator": "10.201.2.2"}

    def exec(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def link(self, up: bool) -> None:
        _ip("-n", self.ns["vehicle"], "link", "set", self.cut_link, "up" if up else "down")


@pytest.fixture
def hosts():
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    tag = uuid.uuid4().hex[:6]
    h = Hosts(tag)
    made = []
    try:
        for ns in h.ns.values():
            r = _ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"network namespaces are not permitted here ({r.stderr.strip()})")
            made.append(ns)
        v, c, o = h.ns["vehicle"], h.ns["compute"], h.ns["operator"]
        _ip("link", "add", f"vc{tag}", "netns", v, "type", "veth", "peer", "name", f"cv{tag}", "netns", c)
        _ip("link", "add", f"vo{tag}", "netns", v, "type", "veth", "peer", "name", f"ov{tag}", "netns", o)
        for ns, dev, addr in ((v, f"vc{tag}", "10.201.1.1/24"), (c, f"cv{tag}", "10.201.1.2/24"),
                              (v, f"vo{tag}", "10.201.2.1/24"), (o, f"ov{tag}", "10.201.2.2/24")):
            _ip("-n", ns, "addr", "add", addr, "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        for ns in (v, c, o):
            _ip("-n", ns, "link", "set", "lo", "up")
        yield h
    finally:
        for ns in made:
            # Whatever this test started in its namespaces (the `children` fixture stops them too, later).
            for pid in _ip("netns", "pids", ns, check=False).stdout.split():
                try:
                    os.kill(int(pid), signal.SIGTERM)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)  # removes the veth pairs with it


def _lists(tmp_path: Path) -> tuple[Path, Path]:
    py = sys.executable
    mock = lambda mod: f"['{py}', '-m', 'drivers_mock.{mod}', '--route', 'test_01']"
    vehicle = f"""
[[process]]
name = "router"
command = ['{py}', '-m', 'nodes', 'router']
restart = "always"
[[process]]
name = "routes"
oneshot = true
command = ['{py}', '-m', 'drivers_mock.world_cmd', '--export-routes', '{{run_dir}}/routes.geojson']
""" + "".join(f"""
[[process]]
name = "{d}"
device = "{d}"
mock = {mock(d)}
restart = "always"
""" for d in ("whill", "gnss", "imu", "camera")) + f"""
[[process]]
name = "localization"
command = ['{py}', '-m', 'nodes.localization', '--route-file', '{{run_dir}}/routes.geojson', '--route', 'test_01']
restart = "always"
[[process]]
name = "actuator"
command = ['{py}', '-m', 'nodes.actuator', '--engage']
restart = "always"
"""
    compute = f"""
[[process]]
name = "router"
command = ['{py}', '-m', 'nodes', 'router']
restart = "always"
[[process]]
name = "inference"
command = ['{py}', '-m', 'nodes.inference', '--untrained', 'tiny', '--backend', 'eager']
ready_timeout_s = 240
restart = "always"
"""
    pv, pc = tmp_path / "vehicle.toml", tmp_path / "compute.toml"
    pv.write_text(vehicle)
    pc.write_text(compute)
    return pv, pc


def _t(line: str) -> int:
    return int(line.split()[-1])


@pytest.mark.slow  # two launchers and three hosts: ~1.5 min on a quiet 2-core machine, several when it is busy
@pytest.mark.timeout(900)
@pytest.mark.parametrize("secure", [False, True], ids=["tcp", "secure"])
def test_three_hosts_cut_and_restore(tmp_path, children, hosts, secure):
    pv, pc = _lists(tmp_path)
    port, port_c = free_port(), free_port()
    a = hosts.addr
    proto = "tls" if secure else "tcp"
    sec: list[str] = []
    if secure:
        certs = make_certs(tmp_path / "certs", NAMES + ("router-compute",),
                           router_hosts=f"{a['vehicle-c']},{a['vehicle-o']}")
        sec = ["--secure", str(certs)]
    py = sys.executable
    launch = [py, "-m", "nodes", "launch", "--run-dir", str(tmp_path / "runs")]
    vehicle = children(hosts.exec("vehicle", [
        *launch, "--processes", str(pv), "--port", str(port), *sec,
        "-l", f"{proto}/{a['vehicle-c']}:{port}", "-l", f"{proto}/{a['vehicle-o']}:{port}",
        *(["--peer-router", "router-compute=inference"] if secure else [])]))
    vehicle.wait_for(r"actuator: ready", timeout=300)
    compute = children(hosts.exec("compute", [
        *launch, "--processes", str(pc), "--port", str(port_c), *sec,
        "-e", f"{proto}/{a['vehicle-c']}:{port}",
        *(["--router-identity", "router-compute", "--peer-router", "router"] if secure else [])]))
    probe = children(hosts.exec("vehicle", [py, str(REPO / "tests" / "procs" / "mh_probe.py"), *sec,
                                            "-e", f"{proto}/127.0.0.1:{port}"]))
    probe.wait_for(r"^READY probe", timeout=120)
    on_op = [*sec, "-e", f"{proto}/{a['vehicle-o']}:{port}"]
    rec = children(hosts.exec("operator", [py, "-m", "nodes", "record", *VEHICLE_KEYS, "-o",
                                           str(tmp_path / "op.mcap"), "--json", "--quiet", *on_op]))
    rec.wait_for(r"^READY recorder", timeout=120)
    monitor = children(hosts.exec("operator", [py, "-m", "nodes.monitor", "--no-video", "--out-dir",
                                               str(tmp_path / "mon"), *on_op]))
    monitor.wait_for(r"^READY", timeout=120)
    compute.wait_for(r"inference: ready", timeout=300)
    t_drive = _t(probe.wait_for(r"^DRIVING \d+", timeout=300).group(0))
    # It drives on plans for 2 s (40 commands at 20 Hz) before the cut. (The tiny random model keeps up even on a
    # loaded 2-core machine; how far it gets is reported, not asserted: it is not trained to drive.)
    probe.wait_for(r"^DRIVEN 40 \d+", timeout=60)

    t_cut = time.monotonic_ns()
    hosts.link(False)
    t_stop = _t(probe.wait_for(r"^STOPPED \d+", timeout=30).group(0))
    probe.wait_for(r"^INFERENCE down", timeout=30)  # the vehicle's router has dropped the compute router
    t_restore = time.monotonic_ns()
    hosts.link(True)
    try:
        t_resume = _t(probe.wait_for(r"^DRIVING \d+", timeout=120).group(0))
    except AssertionError as e:  # say where the chain broke: the inference's inputs, the actuator's plan
        tails = [f"--- {p.parent.name}/{p.name}:\n" + "\n".join(p.read_text(errors="replace").splitlines()[-8:])
                 for p in sorted((tmp_path / "runs").glob("*/*.log")) if p.stem in ("inference", "actuator")]
        raise AssertionError(f"{e}\n" + "\n".join(tails)) from None
    moved = max([int(x.split()[1]) for x in probe.lines if x.startswith("MOVED ")] or [0])

    rec.signal(2)  # SIGINT: the recorder closes its file and prints its summary
    assert rec.popen.wait(60) == 0, "\n".join(rec.lines[-20:])
    summary = json.loads(rec.lines[-1])
    stop_s, resume_s = (t_stop - t_cut) / NS, (t_resume - t_restore) / NS
    budget = K.spec("plan.prediction").stale_s
    vk = {k: v for k, v in summary["keys"].items() if K.match(k) and K.match(k).name in VEHICLE_KEYS}
    print(f"multihost[{proto}]: drove on plans {(t_cut - t_drive) / NS:.1f} s before the cut; cut -> stop "
          f"{stop_s:.3f} s (plan budget {budget} s + one 50 ms cycle); restore -> driving {resume_s:.2f} s, "
          f"{moved} m travelled; recorder on the operator host: {sum(v['messages'] for v in vk.values())} messages "
          f"of {len(vk)} vehicle keys, gaps {sum(v['seq_gaps'] for v in vk.values())}, "
          f"drops {sum(v['drops'] for v in vk.values())}")
    assert 0 < stop_s <= budget + 0.35, f"stopped {stop_s:.3f} s after the cut"
    assert resume_s < 60
    assert set(vk) == {K.key(n) for n in VEHICLE_KEYS}, sorted(vk)
    for k, v in vk.items():
        assert v["seq_gaps"] == 0 and v["drops"] == 0, (k, v)
    for c in (monitor, compute, vehicle):
        c.stop(timeout=30)
    # The cut link held neither router (a message that may not be dropped, waiting on it, stalls every process of
    # that router's host; bus.session: a router sends to other hosts best effort), and no router's task panicked.
    # Read once the launchers stopped: what a router wrote last is in its log by then.
    for log in sorted((tmp_path / "runs").glob("*/router.log")):
        bad = [x for x in log.read_text(errors="replace").splitlines()
               if "Unable to push non droppable" in x or "panicked" in x]
        assert not bad, f"{log.parent.name}/{log.name}:\n" + "\n".join(bad)
