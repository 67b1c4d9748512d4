"""The deepipc command: subcommands, the inspector against live processes, the shipped Zenoh configs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import PROCS, REPO
from bus.session import BusArgs, BusError, make_config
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


# What a subcommand that needs neither the model, the bus library, the launcher nor the simulator must not import.
HEAVY = ("torch", "zenoh", "deepipc", "study", "drivers_mock", "drivers", "scipy", "nodes.launch", "nodes.supervisor",
         "nodes.inspect", "bus.router")


def _imported_by(argv: list[str]) -> set[str]:
    """The modules a fresh interpreter holds after ``deepipc ARGV`` (output and help swallowed)."""
    code = ("import contextlib, io, sys\nfrom nodes.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(%r)\n    except SystemExit:\n        pass\n"
            "print(' '.join(sys.modules))" % (argv,))
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def _heavy(mods: set[str]) -> set[str]:
    return {m for m in mods for h in HEAVY if m == h or m.startswith(h + ".")}


@pytest.mark.parametrize("argv", [["keys"], ["hz", "--help"], ["--help"]], ids=" ".join)
def test_a_subcommand_imports_only_what_it_runs(argv):
    assert _heavy(_imported_by(argv)) == set()


def test_the_import_probe_sees_what_a_subcommand_does_import():
    """The router's own arguments import it (its access-control options), still without torch or the simulator."""
    mods = _heavy(_imported_by(["router", "--help"]))
    assert "bus.router" in mods and not mods & {"torch", "deepipc", "study", "drivers_mock"}


def test_default_config_is_loopback_client_without_multicast():
    c = make_config(BusArgs())
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
    r = make_config(BusArgs(mode="router"))
    assert json.loads(r.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_router_sends_best_effort_to_other_hosts_only(monkeypatch):
    """A router's links on interfaces other than loopback drop under congestion (a cut link must not stall the
    router for its local processes); local links and clients keep BLOCK; a BLOCK message waits less than a lease."""
    import bus.session as B

    assert "lo" not in B.remote_interfaces()
    monkeypatch.setattr(B, "remote_interfaces", lambda: ["eth7", "wlan3"])
    rules = json.loads(make_config(BusArgs(mode="router")).get_json("qos/network"))
    assert [(r["interfaces"], r["flows"], r["overwrite"]["congestion_control"]) for r in rules] == [
        (["eth7", "wlan3"], ["egress"], "drop")]
    assert json.loads(make_config(BusArgs()).get_json("qos/network")) == []  # a client
    assert json.loads(make_config(BusArgs(mode="router", cfg=["qos/network:[]"])).get_json("qos/network")) == []
    wait_us = json.loads(make_config(BusArgs(mode="router")).get_json(
        "transport/link/tx/queue/congestion_control/block/wait_before_close"))
    assert wait_us * 2 <= B.LEASE_MS * 1000
    monkeypatch.setattr(B, "remote_interfaces", lambda: [])
    assert json.loads(make_config(BusArgs(mode="router")).get_json("qos/network")) == []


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


def _long_options(parser) -> list[str]:
    return [o for a in parser._actions for o in a.option_strings if o.startswith("--") and o != "--help"]


def _subparsers(parser) -> dict:
    import argparse

    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_every_subcommand_refuses_abbreviated_and_unknown_options(capsys):
    """argparse would read --world as --world-seed or --dur as --duration; every subcommand refuses both."""
    p = build_parser()
    subs = _subparsers(p)
    assert {"launch", "swap", "replay", "record", "train", "world"} <= set(subs)
    checked = 0
    for name, sp in subs.items():
        options = _long_options(sp)
        for opt in options:
            abbrev = opt[:-1]
            if len(abbrev) < 4 or any(o.startswith(abbrev) and o != opt for o in options):
                continue  # too short to be read as this option, or ambiguous anyway
            # how argparse reads one argument (Python 3.11): no action for a prefix of an option
            assert sp._parse_optional(abbrev)[0] is None, f"deepipc {name} reads {abbrev} as {opt}"
            assert sp._parse_optional(opt)[0] is not None
            checked += 1
        with pytest.raises(SystemExit):
            p.parse_args([name, "--no-such-option"])
    assert checked > 100
    with pytest.raises(SystemExit) as e:
        main(["launch", "--dur", "5"])
    assert e.value.code == 2 and "deepipc launch: error: unrecognized arguments: --dur 5" in capsys.readouterr().err


def test_launch_takes_world_as_a_file_not_as_world_seed():
    a = build_parser().parse_args(["launch", "--world", "town.json"])
    assert (a.world, a.world_seed) == ("town.json", None)


def test_node_and_driver_commands_refuse_abbreviations(capsys):
    from drivers_mock import whill
    from nodes import localization

    for mod, argv in ((localization, ["--route-file", "r.geojson", "--rout", "test_01"]), (whill, ["--world-s", "1"])):
        with pytest.raises(SystemExit) as e:
            mod.main(argv)
        assert e.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err


def test_an_input_error_that_reaches_the_command_line_is_one_line_not_a_traceback(monkeypatch, capsys, tmp_path):
    """A subcommand that lets a named input error through (a bad checkpoint, world or port) exits 2 with it."""
    import nodes.inspect
    from drivers_mock.world import WorldError

    def bad(_args):
        raise WorldError(f"{tmp_path}/town.json: not valid JSON")

    monkeypatch.setattr(nodes.inspect, "run_nodes", bad)
    assert main(["nodes"]) == 2
    assert capsys.readouterr().err.strip() == f"error: deepipc nodes: {tmp_path}/town.json: not valid JSON"

    def missing(_args):
        open(tmp_path / "nope.pt", "rb")

    monkeypatch.setattr(nodes.inspect, "run_nodes", missing)
    assert main(["nodes"]) == 2
    assert capsys.readouterr().err.strip() == f"error: deepipc nodes: {tmp_path}/nope.pt: No such file or directory"

    def bug(_args):
        raise ZeroDivisionError("a bug keeps its traceback")

    monkeypatch.setattr(nodes.inspect, "run_nodes", bug)
    with pytest.raises(ZeroDivisionError):
        main(["nodes"])


def test_export_foxglove_refuses_a_file_that_is_not_mcap(tmp_path, capsys):
    empty, garbage, out = tmp_path / "empty.mcap", tmp_path / "garbage.mcap", tmp_path / "out.mcap"
    empty.write_bytes(b"")
    garbage.write_bytes(b"\x00garbage" * 100)
    assert main(["export-foxglove", str(empty), str(out)]) == 2
    assert capsys.readouterr().err.strip() == f"error: {empty}: empty file (0 bytes)"
    assert main(["export-foxglove", str(garbage), str(out)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("argv", [["nodes"], ["echo", "node.status"], ["swap", "camera", "--to", "mock"]])
def test_a_tool_that_finds_no_router_says_so_in_one_line_and_exits_2(argv, capsys):
    """The tools open their session through bus.session.open_tool_session: no traceback, one line naming the
    endpoint tried."""
    from conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    assert main(argv + ["-e", endpoint, "--connect-timeout", "0.2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: cannot open a zenoh session") and endpoint in err and "\n" not in err
