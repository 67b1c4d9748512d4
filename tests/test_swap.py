"""Make-before-break swap of a device driver in a running launch."""

from __future__ import annotations

import json
import sys
import time

import psutil

from conftest import PROCS, free_port


def test_swap_replaces_the_driver_make_before_break(tmp_path, children):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    plist = tmp_path / "procs.toml"
    plist.write_text(
        "[[process]]\nname = 'router'\ncommand = ['{python}', '-m', 'nodes', 'router']\n"
        "[[process]]\nname = 'gnss'\ndevice = 'gnss'\nkeys = ['gnss.fix']\nrestart = 'always'\n"
        f"mock = ['{{python}}', '{PROCS / 'toy_gnss.py'}', '--label', 'mock']\n"
        f"real = ['{{python}}', '{PROCS / 'toy_gnss.py'}', '--label', 'real']\n"
        "replay = ['{python}', '-m', 'nodes', 'replay', '{recording}', '--stand-in', 'gnss', '--loop']\n")
    # --insecure-loopback: the toy's "real" variant is no device, and bench work may swap one in without certificates
    launch = children([sys.executable, "-m", "nodes", "launch", "--processes", str(plist), "--port", str(port),
                       "--run-dir", str(tmp_path / "runs"), "--insecure-loopback"])
    launch.wait_for(r"gnss: ready")
    sw = children([sys.executable, "-m", "nodes", "swap", "gnss", "--to", "real", "-e", ep, "--timeout", "20"])
    assert sw.popen.wait(60) == 0, "\n".join(sw.lines)
    rep = json.loads(sw.lines[-1])
    assert rep["new_process"] == "gnss-real-2" and rep["stopped"] == ["gnss"]
    assert rep["overlap_s"] >= 0 and rep["new_generation"] is not None
    # the launcher stopped the old one for good (no restart) and runs the new one
    launch.wait_for(r"gnss: stopped")
    echo = children([sys.executable, "-m", "nodes", "echo", "gnss.fix", "-n", "3", "-e", ep, "--duration", "10"])
    assert echo.popen.wait(20) == 0
    sources = {json.loads(line)["header"]["source"] for line in echo.lines if line.startswith("{")}
    assert sources == {"gnss-real-2"}
    # an unknown device or variant is refused with the reason
    bad = children([sys.executable, "-m", "nodes", "swap", "lidar", "--to", "real", "-e", ep])
    assert bad.popen.wait(30) == 1
    assert any("no device 'lidar'" in line for line in bad.lines)
    # a stand-in's recording is checked by the launcher before anything starts
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a recording" * 10)
    bad = children([sys.executable, "-m", "nodes", "swap", "gnss", "--to", "replay", "--file", str(garbage), "-e", ep])
    assert bad.popen.wait(30) == 1
    assert bad.lines[-1] == (f"error: launcher refused start: start: recording {garbage}: not an MCAP file (it does "
                             "not start with the MCAP magic bytes)"), bad.lines
    launch.stop(timeout=20)
    assert launch.popen.returncode == 0
    leftover = [p for p in psutil.process_iter(["cmdline"]) if "toy_gnss.py" in " ".join(p.info["cmdline"] or [])
                and str(tmp_path) in " ".join(p.info["cmdline"] or []) or
                ("toy_gnss.py" in " ".join(p.info["cmdline"] or []) and ep in " ".join(p.info["cmdline"] or []))]
    assert not [p for p in leftover if p.status() != psutil.STATUS_ZOMBIE]
