"""``deepipc router``: a Zenoh router as a Python session (PyPI has no zenohd; the wheel routes fine).

Listens on ``tcp/127.0.0.1:7447`` by default (loopback only; pass ``-l tcp/0.0.0.0:7447`` or a config from
``deploy/zenoh/`` to serve other hosts), prints ``READY router <endpoints>`` once it accepts connections, and
runs until SIGINT/SIGTERM. It declares a liveliness token like every other process, so ``deepipc nodes`` lists it.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time

from bus import keys as K
from bus.session import BusArgs, BusError, init_logging, make_config
from bus.shell import install_stop_handlers, setup_logging

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    import zenoh

    setup_logging(args.log_level, "router")
    init_logging("error")
    a = BusArgs.from_namespace(args)
    if a.mode not in (None, "router"):
        log.error("router: --mode must be router (got %s)", a.mode)
        return 2
    a.mode = "router"
    try:
        conf = make_config(a)
        acl_note = _apply_acl(conf, args, a)
    except (BusError, ValueError) as e:
        log.error("router: %s", e)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        session = zenoh.open(conf)
    except Exception as e:
        log.error("router: cannot listen on %s: %s (is another router already running there?)",
                  conf.get_json("listen/endpoints"), e)
        return 2
    gen = time.time_ns()
    token = session.liveliness().declare_token(K.liveliness_key("router", gen, args.vehicle, args.prefix))
    endpoints = json.loads(conf.get_json("listen/endpoints"))
    print(f"READY router {' '.join(endpoints) if isinstance(endpoints, list) else endpoints} "
          f"zid={session.zid()}{acl_note}", flush=True)
    log.info("router listening on %s", endpoints)
    try:
        stop.wait()
    finally:
        token.undeclare()
        session.close()
    log.info("router stopped")
    return 0


def add_acl_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("access control (the secure mode)")
    g.add_argument("--acl", metavar="FILE", default=None,
                   help="the access_control section (JSON5) to enforce; with --secure and no --acl it is built "
                        "from the process list and bus/acl.py")
    g.add_argument("--processes", default=None, help="the process list the ACL is built from "
                                                     "(default deploy/processes.toml)")
    g.add_argument("--peer-router", action="append", default=[], metavar="NAME[=ROLE+ROLE]",
                   help="another router's identity this one exchanges with, and the roles it carries "
                        "(e.g. router-compute=inference; a bare name carries every role); repeatable")
    g.add_argument("--no-sim", action="store_true", help="leave the simulated world's roles out of the ACL")


def _apply_acl(conf, args: argparse.Namespace, a: BusArgs) -> str:
    """Puts the access control into the router's config; returns a note for the READY line."""
    from pathlib import Path

    from bus import acl as A
    from bus.security import read_processes

    if getattr(args, "acl", None):
        text = Path(args.acl).read_text() if Path(args.acl).is_file() else None
        if text is None:
            raise BusError(f"--acl {args.acl}: file not found")
        try:
            conf.insert_json5("access_control", text)
        except Exception as e:
            raise BusError(f"--acl {args.acl}: not a valid access_control section: {e}") from None
        return f" acl={args.acl}"
    if not a.secure_dir:
        return ""
    sim = not getattr(args, "no_sim", False)
    ids = A.identities_of(read_processes(getattr(args, "processes", None)), sim=sim)
    section = A.router_acl(ids, args.vehicle, args.prefix, sim=sim, peers=getattr(args, "peer_router", []))
    conf.insert_json5("access_control", json.dumps(section))
    return f" acl=built({len(section['subjects'])} subjects)"
