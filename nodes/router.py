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

from nodes import keys as K
from nodes.bus import BusArgs, BusError, init_logging, make_config
from nodes.shell import install_stop_handlers, setup_logging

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
    except BusError as e:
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
          f"zid={session.zid()}", flush=True)
    log.info("router listening on %s", endpoints)
    try:
        stop.wait()
    finally:
        token.undeclare()
        session.close()
    log.info("router stopped")
    return 0
