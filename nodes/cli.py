"""``deepipc``: one command with subcommands. Only the subcommand that runs has its arguments built and its module
imported, so ``deepipc hz`` does not pay for importing torch, the launcher or the simulator
(``tests/test_cli.py`` checks what ``deepipc keys`` and ``deepipc hz --help`` import)."""

from __future__ import annotations

import argparse
import importlib
import sys

from bus.session import add_bus_args
from bus import keys as K


def _vehicle_args(p: argparse.ArgumentParser, any_ok: bool = False) -> None:
    p.add_argument("--vehicle", default=None, help=f"vehicle id (default ${K.VEHICLE_ENV} or {K.DEFAULT_VEHICLE})"
                   + ("; '*' for every vehicle" if any_ok else ""))
    p.add_argument("--prefix", default=K.PREFIX, help=f"key prefix (default {K.PREFIX})")


def _router(p):
    from bus.router import add_acl_args

    add_bus_args(p)
    _vehicle_args(p)
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_acl_args(p)


def _nodes(p):
    add_bus_args(p)
    _vehicle_args(p, any_ok=True)
    p.add_argument("--wait", type=float, default=1.5, help="seconds to wait for heartbeats (default 1.5)")
    p.add_argument("--json", action="store_true", help="print one JSON list")


def _hz(p):
    add_bus_args(p)
    _vehicle_args(p)
    p.add_argument("keys", nargs="+", metavar="KEY", help="key-table name (camera.rgbd) or key expression")
    p.add_argument("--window", type=float, default=2.0, help="averaging window in seconds (default 2)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--check", action="store_true", help="decode and validate each message, count rejects")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")


def _echo(p):
    add_bus_args(p)
    _vehicle_args(p)
    p.add_argument("keys", nargs="+", metavar="KEY", help="key-table name (gnss.fix) or key expression")
    p.add_argument("-n", "--count", type=int, default=0, help="exit after N messages")
    p.add_argument("--duration", type=float, default=None, help="exit after S seconds")
    p.add_argument("--fields", default=None, help="comma-separated fields to show (default all)")
    p.add_argument("--json", action="store_true",
                   help="one decoded message per line as JSON (the output format; kept for scripts that ask)")


def _keys(p):
    p.add_argument("--json", action="store_true")


def _launch(p):
    from bus.security import DEFAULT_PROCESSES

    p.add_argument("--processes", default=str(DEFAULT_PROCESSES), help="the process list (TOML)")
    p.add_argument("--duration", type=float, default=None, help="run headless for S seconds, then stop all")
    p.add_argument("--device", action="append", metavar="DEVICE=mock|real", help="pick a device variant")
    p.add_argument("--real", default=None, metavar="DEVICES",
                   help="comma-separated devices to start with their real bridge, e.g. camera,gnss")
    p.add_argument("--emulate", default=None, metavar="DEVICES",
                   help="comma-separated devices to start as an emulator on a pty read by the real bridge, e.g. "
                        "gnss,imu,whill")
    p.add_argument("--set", action="append", metavar="VAR=VALUE", help="override a [vars] entry of the list")
    p.add_argument("--only", default=None, help="comma-separated process names to start (router always)")
    p.add_argument("--view", action="store_true",
                   help="also start `deepipc view`: watch in Foxglove at ws://127.0.0.1:8765")
    p.add_argument("--run-dir", default="runs", help="where run folders go (default runs/)")
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default 7447)")
    p.add_argument("--vehicle", default=None)
    g = p.add_argument_group("the drive (shorthands for --set)")
    g.add_argument("--driver", default=None, help="who drives: deepipc (default) or expert")
    g.add_argument("--route", default=None,
                   help="route name, of the simulated world or of --set route_file=FILE (default: the list's)")
    g.add_argument("--condition", default=None, choices=("noon", "evening"))
    g.add_argument("--world-seed", default=None, help="world seed of the simulated town")
    g.add_argument("--world", metavar="FILE", default=None,
                   help="a world file (JSON) instead of the town of --world-seed")
    g.add_argument("--checkpoint", default=None, help="model checkpoint for the inference node")
    g.add_argument("--summary-json", default=None, help="also write the drive summary here")
    # The bus: the zenoh flags go to the launcher's router (-l: more listen endpoints beside the loopback one
    # the processes use, -e: another host's router to connect to, -c/--cfg: its configuration).
    add_bus_args(p)
    s = p.add_argument_group("security")
    s.add_argument("--insecure-loopback", action="store_true",
                   help="allow real devices without --secure (bench work: the router listens on loopback only)")
    s.add_argument("--peer-router", action="append", default=[], metavar="NAME[=ROLE+ROLE]",
                   help="with --secure: another host's router identity and the roles it carries, e.g. "
                        "router-compute=inference (repeatable)")
    s.add_argument("--router-identity", default="router", metavar="NAME",
                   help="with --secure: the certificate of this host's router (default router; e.g. "
                        "router-compute on a second host)")


def _run_keys(args) -> int:
    import json

    if args.json:
        print(json.dumps([{"name": s.name, "suffix": s.suffix, "type": s.msg_type, "version": s.version,
                           "rate_hz": s.rate_hz, "stale_s": s.stale_s, "recorded": s.recorded,
                           "sim_only": s.sim_only, "qos": vars(s.qos)} for s in K.TABLE]))
    else:
        print(K.markdown())
    return 0


# name -> (help, argument builder, "module:function" run with the parsed args)
COMMANDS: dict[str, tuple[str, object, str]] = {
    "router": ("run a Zenoh router (a Python session in router mode)", _router, "bus.router:run"),
    "nodes": ("list live processes with their generation and status", _nodes, "nodes.inspect:run_nodes"),
    "hz": ("print measured rates of keys", _hz, "nodes.inspect:run_hz"),
    "echo": ("print decoded messages (arrays summarised)", _echo, "nodes.inspect:run_echo"),
    "keys": ("print the key table", _keys, "nodes.cli:_run_keys"),
    "launch": ("start the router and every process of the process list", _launch, "nodes.launch:run"),
}

# Subcommands whose arguments live with their module (later issues register theirs here).
PLUGINS: dict[str, tuple[str, str]] = {
    "world": ("write pictures of the simulated town and a rendered frame", "drivers_mock.world_cmd"),
    "swap": ("replace a running device driver, make-before-break", "nodes.swap"),
    "record": ("record keys of a running pipeline to MCAP", "nodes.recorder"),
    "replay": ("publish a recording back, under a prefix or standing in for devices", "nodes.replay"),
    "export-foxglove": ("write an MCAP with Foxglove's well-known schemas", "nodes.foxglove"),
    "view": ("watch the vehicle live in Foxglove (a WebSocket server on port 8765)", "nodes.view"),
    "collect": ("the expert drives the simulated routes in lockstep, recorded as MCAP", "study.collect"),
    "train": ("train DeepIPC from recordings (AdamW, MGN, plateau, early stop; resumable)", "study.train_cmd"),
    "eval-offline": ("the paper's offline test (Table 3) on test recordings", "study.eval_offline"),
    "eval-online": ("the paper's online test (Table 4): closed-loop drives with the safety driver",
                    "study.eval_online"),
    "compare": ("models side by side: Tables 2, 3 and 4 on the same test drives", "study.compare"),
    "authors-parity": ("our paper-size baselines against the DeepIPC authors' model code, same weights and input",
                       "study.authors_parity"),
}


# The identity a tool connects with in the secure mode unless --identity says otherwise (least privilege:
# the read-only observer for everything that only reads).
DEFAULT_IDENTITY = {"router": "router", "launch": "launcher", "record": "recorder", "swap": "operator",
                    "replay": "operator"}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command`` given, only that subcommand's arguments are built, importing what they need
    (a plugin's module may import torch, ~2-6 s here: ``deepipc router`` restarted by the launcher must not wait
    for that), and every other subcommand gets its help line only; ``""`` builds none (``deepipc --help``),
    ``None`` all of them."""
    # allow_abbrev=False here and in every subcommand: argparse would take --world for --world-seed, or --dur for
    # --duration; an option is spelled out or refused.
    p = argparse.ArgumentParser(
        prog="deepipc", description="DeepIPC end-to-end driving: tools and nodes", allow_abbrev=False)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_, builder, _) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_, allow_abbrev=False)
        if command is not None and command != name:
            continue  # not the one that runs: its help line is enough
        builder(sp)
        sp.set_defaults(default_identity=DEFAULT_IDENTITY.get(name, "observer"))
    for name, (help_, module) in PLUGINS.items():
        sp = sub.add_parser(name, help=help_, description=help_, allow_abbrev=False)
        if command is not None and command != name:
            continue
        try:
            importlib.import_module(module).add_arguments(sp)
            sp.set_defaults(default_identity=DEFAULT_IDENTITY.get(name, "observer"))
        except ImportError as e:
            sp.set_defaults(_unavailable=f"{name} is not available: {e}")
    return p


# The project's "this input is bad" errors: each names the file or option and what is wrong with it, so a
# subcommand that lets one through prints that one line (exit 2) instead of a traceback. Looked up only in modules
# already imported (``deepipc hz`` does not import torch to check for a checkpoint error); anything else is a bug
# and keeps its traceback.
INPUT_ERRORS = ("deepipc.checkpoint:CheckpointError", "deepipc.dataset:DatasetError", "drivers_mock.world:WorldError",
                "deepipc.route_file:RouteFileError", "study.compare:CompareError",
                "nodes.supervisor:ProcessListError", "bus.session:BusError", "drivers.link:PortError")


def input_error(e: BaseException) -> str | None:
    """The one-line message for an input error, or None for anything else."""
    for name in INPUT_ERRORS:
        mod, cls = name.split(":")
        t = getattr(sys.modules.get(mod), cls, None)
        if t is not None and isinstance(e, t):
            return str(e)
    if isinstance(e, (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)) and e.filename:
        return f"{e.filename}: {e.strerror}"
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv[0] if argv and not argv[0].startswith("-") else "")
    args, extra = parser.parse_known_args(argv)
    if extra:  # refused by the subcommand's own parser, so the message names it: "deepipc launch: error: ..."
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub.choices[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "_unavailable", None):
        print(f"error: {args._unavailable}", file=sys.stderr)
        return 2
    if args.command in COMMANDS:
        target = COMMANDS[args.command][2]
    else:
        target = PLUGINS[args.command][1] + ":run"
    mod, fn = target.split(":")
    try:
        return int(getattr(importlib.import_module(mod), fn)(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as e:
        msg = input_error(e)
        if msg is None:
            raise
        print(f"error: deepipc {args.command}: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
