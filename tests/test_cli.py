"""The deepipc command: subcommands, the inspector against live processes, the shipped Zenoh configs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from conftest import PROCS, REPO
from nodes.bus import BusArgs, BusError, make_config
from nodes.cli import build_parser, main


def test_every_zenoh_subcommand_takes_the_convention_flags():
    p = build_parser()
    for cmd in ("router", "nodes", "hz", "echo"):
        extra = ["camera.rgbd"] if cmd in ("hz", "echo") else []
        a = p.parse_args([cmd, "-m", "peer", "-e", "tcp/127.0.0.1:1", "-l", "tcp/127.0.0.1:2", "-c", "x.json5",
                          "--cfg", "a/b:1", *extra])
        assert (a.mode, a.connect, a.listen, a.config, a.cfg) == ("peer", ["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"],
                                                                  "x.json5", ["a/b:1"])


def test_keys_prints_the_table(capsys):
    assert main(["keys", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"] for r in rows} >= {"camera.rgbd", "control.cmd", "node.status"}


def test_default_config_is_loopback_client_without_multicast():
    c = make_config(BusArgs())
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
    r = make_config(BusArgs(mode="router"))
    assert json.loads(r.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_bad_bus_flags_are_named(tmp_path):
    with pytest.raises(BusError, match="expected KEY:VALUE"):
        make_config(BusArgs(cfg=["nocolon"]))
    with pytest.raises(BusError, match="cannot set 'no/such/key'"):
        make_config(BusArgs(cfg=["no/such/key:1"]))
    with pytest.raises(BusError, match="config file not found"):
        make_config(BusArgs(config=str(tmp_path / "nope.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(BusError, match="is not valid"):
        make_config(BusArgs(config=str(bad)))


@pytest.mark.parametrize("path", sorted((REPO / "deploy" / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_shipped_zenoh_configs_load(path: Path):
    make_config(BusArgs(config=str(path)))


def test_nodes_lists_a_live_process_with_its_generation_and_state(children, router):
    node = children([sys.executable, str(PROCS / "toy_plant.py"), "-e", router.endpoint])
    gen = int(node.wait_for(r"^READY toyplant gen=(\d+)").group(1))
    c = children([sys.executable, "-m", "nodes", "nodes", "-e", router.endpoint, "--json", "--wait", "5"])
    assert c.popen.wait(20) == 0
    rows = json.loads(c.lines[-1])
    plant = [r for r in rows if r["node"] == "toyplant"]
    assert plant and plant[0]["gen"] == gen and plant[0]["state"] == "running"
    assert plant[0]["inputs_not_ok"] == ["cmd: never received"]
    assert any(r["node"] == "router" for r in rows)


def test_hz_measures_the_rate_against_the_table(children, router):
    children([sys.executable, str(PROCS / "toy_plant.py"), "-e", router.endpoint]).wait_for("^READY")
    c = children([sys.executable, "-m", "nodes", "hz", "whill.state", "-e", router.endpoint, "--duration", "3",
                  "--check", "--json"])
    assert c.popen.wait(20) == 0
    rep = json.loads(c.lines[-1])["ipc/v1/whill0/sensor/whill/state"]
    assert rep["expected_hz"] == 20 and 15 < rep["hz"] < 25 and rep["ok"] and rep["rejected"] == 0
