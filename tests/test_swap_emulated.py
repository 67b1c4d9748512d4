"""Swapping an emulated device (``--emulate``): an emulator lives and dies with the bridge that reads it. The
WHILL, emulated, swapped to its mock and back to ``real`` (in an emulating launch: the bridge on a fresh
emulator), make-before-break each way, never leaves a second plant running."""

from __future__ import annotations

import json
import sys

import psutil

from conftest import PROCS, free_port
from bus import keys as K
from bus.codec import decode
from bus.session import BusArgs, open_session
from nodes.swap import launcher_request


def _process_list(tmp_path):
    py = sys.executable
    link = tmp_path / "emu" / "whill"
    text = f"""
[[process]]
name = "router"
command = ['{py}', '-m', 'nodes', 'router']
[[process]]
name = "whill"
device = "whill"
keys = ["whill.state"]
restart = "always"
mock = ['{py}', '{PROCS / "toy_plant.py"}']
[process.emulate]
emulator = ['{py}', '-m', 'emulators.whill', '--link', '{link}']
bridge = ['{py}', '-m', 'drivers.whill', '--port', '{link}']
"""
    p = tmp_path / "procs.toml"
    p.write_text(text)
    return p


def _emulators(tmp_path) -> list[psutil.Process]:
    out = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if "emulators.whill" in cmd and str(tmp_path) in cmd and p.status() != psutil.STATUS_ZOMBIE:
            out.append(p)
    return out


def test_an_emulator_lives_and_dies_with_its_bridge(tmp_path, children):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    launch = children([sys.executable, "-m", "nodes", "launch", "--processes", str(_process_list(tmp_path)),
                       "--port", str(port), "--run-dir", str(tmp_path / "runs"), "--insecure-loopback",
                       "--emulate", "whill"])
    launch.wait_for(r"whill: ready", timeout=90)
    s = open_session(BusArgs(connect=[ep]))
    plants: list[str] = []  # who publishes sim.pose, in order
    sub = s.declare_subscriber(K.key("sim.pose"), lambda x: plants.append(decode(
        x.payload.to_bytes(), None if x.attachment is None else x.attachment.to_bytes(), key=K.spec("sim.pose")).source))

    def swap(to: str) -> dict:
        sw = children([sys.executable, "-m", "nodes", "swap", "whill", "--to", to, "-e", ep, "--timeout", "60"])
        assert sw.popen.wait(120) == 0, "\n".join(sw.lines)
        return json.loads(sw.lines[-1])

    def states() -> dict[str, str]:
        return {p["name"]: p["state"] for p in launcher_request(s, {"op": "list"}, None)["processes"]}

    try:
        assert len(_emulators(tmp_path)) == 1
        # to the mock: the bridge goes, and its emulator with it (the emulated WHILL is a plant)
        rep = swap("mock")
        assert rep["new_process"] == "whill-mock-2" and rep["stopped"] == ["whill"], rep
        launch.wait_for(r"whill_emu: stopping with whill, the bridge that reads it")
        launch.wait_for(r"whill_emu: stopped", timeout=20)
        st = states()
        assert st["whill"] == "stopped" and st["whill_emu"] == "stopped" and st["whill-mock-2"] == "running", st
        assert _emulators(tmp_path) == []
        # back to real: in this emulating launch, the real bridge on a fresh emulator; the mock stops once the
        # bridge publishes a valid whill.state, so the emulator was up before the bridge
        n_before = len(plants)
        rep = swap("real")
        assert rep["new_process"] == "whill-real-2" and rep["stopped"] == ["whill-mock-2"], rep
        launch.wait_for(r"whill-real-2_emu: started on request")
        launch.wait_for(r"whill-real-2: started on request \(its emulator is ready\)")
        st = states()
        assert st["whill-real-2_emu"] == "running" and st["whill-real-2"] == "running", st
        assert len(_emulators(tmp_path)) == 1
        assert "emu_whill" in plants[n_before:]  # the new emulator is the plant
        # and to the mock again: that emulator goes with its bridge too
        rep = swap("mock")
        assert rep["stopped"] == ["whill-real-2"], rep
        launch.wait_for(r"whill-real-2_emu: stopped", timeout=20)
        assert _emulators(tmp_path) == []
    finally:
        sub.undeclare()
        s.close()
        launch.stop(timeout=30)
    assert launch.popen.returncode == 0
