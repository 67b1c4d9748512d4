"""Zenoh sessions with loopback-safe, tuned defaults, and the zenoh-python convention flags.

Why these defaults (measured with eclipse-zenoh 1.10.2, see DESIGN.md):

* Zenoh's own defaults listen on every interface and scout by multicast; on a vehicle or a CI box that means
  talking to whatever else is on the network. Here every process is a *client* of one router on
  ``tcp/127.0.0.1:7447`` unless told otherwise, and multicast scouting is off.
* Reconnect after a router restart follows 1/2/4 s back-off by default; we retry every 50 ms doubling up to
  200 ms, so a restarted router (the launcher brings it back in ~0.5 s) is rejoined within 0.2 s of it listening:
  a retry is one loopback TCP connect, nothing next to the traffic it restores.
* A frozen process is noticed when its lease expires (default 10 s); lease 1000 ms with 4 keep-alives per lease
  makes that ~1 s at a cost of 4 tiny messages per second per link.
* A client's ``open()`` fails at once when no router is up; we wait ``connect_timeout_s`` (default 10 s, so a
  launcher can start router and nodes together) and then fail with an error that says which endpoint was tried.
* A message that must not be dropped (congestion control BLOCK: commands, sensor data) waits for room in a full
  link queue at most one keep-alive interval (250 ms), not Zenoh's 5 s, and then the link is closed as
  unresponsive. The wait holds the thread that routes it, so in a router a link that stopped draining (a cable
  pulled, the other host frozen: its queue fills before its lease expires) held every routing thread and stalled
  the whole router, local traffic included (measured: a cut vehicle-compute link stalled the vehicle's router for
  5.0 s, the actuator's local inputs went stale, and the operator's recorder lost every message of those 5 s, on
  every vehicle key). A stall longer than the lease is also past the lease timers of the router's healthy links,
  which then race the data waiting on those links (the likely way it was lost). Zenoh's own flush timeout already
  gives up on a link after the same 250 ms.
* A router sends to other hosts best effort under congestion: on a link of any interface but loopback, a message
  that finds the link's queue full is dropped (``qos/network``: congestion control DROP on egress) instead of
  waiting for room. A remote link is the one that can stop draining (cut, or slower than the traffic), and a BLOCK
  message waiting on it holds the router for everyone (above). Local processes keep BLOCK: a command or a sensor
  sample is never dropped between two processes of the vehicle. A healthy remote link is not full (its queue is
  drained as fast as it is written), so a remote recorder loses nothing unless the link itself is congested;
  ``--cfg 'qos/network:[]'`` restores BLOCK everywhere. The interfaces are those present when the router starts.
  Measured with a cut router-to-router link: the vehicle's router then closes the link when its lease expires,
  as the other router does; when it closed the link earlier instead (a BLOCK message given up after 250 ms) and
  the link came back before the other router's lease had expired, its receive task for the new link panicked in
  Zenoh 1.10.2 (``unregister_token``: a resource without context; 1 run in 5): the two routers stayed connected
  and exchanged nothing, so driving never resumed.
* The shared-memory pool is raised from 16 MiB to 48 MiB: a 1280x720 RGBD frame is ~6.5 MiB and a few are in
  flight at once (camera -> inference, recorder).

Everything can be overridden with the same flags as the zenoh-python examples:
``-m/--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--config FILE`` and ``--cfg KEY:VALUE`` (JSON5 value).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from dataclasses import dataclass, field

from bus.keys import MAX_SAMPLE_BYTES, Qos

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENDPOINT_ENV = "DEEPIPC_ZENOH_ENDPOINT"  # lets a launcher move the whole system to another port
SHM_POOL_BYTES = 48 * 1024 * 1024
LEASE_MS = 1000
KEEP_ALIVE = 4
# How long a BLOCK message may wait for room in a link's queue before the link is closed (microseconds).
BLOCK_WAIT_US = LEASE_MS * 1000 // KEEP_ALIVE
# The largest sample of the key table (a camera frame: payload plus msgpack part) and room for Zenoh's framing.
RX_MAX_MESSAGE_BYTES = MAX_SAMPLE_BYTES + (1 << 20)
RETRY = {"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 2}


class BusError(RuntimeError):
    """The bus could not be set up (bad flag, bad config file, no router reachable)."""


@dataclass
class BusArgs:
    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config: str | None = None
    cfg: list[str] = field(default_factory=list)
    connect_timeout_s: float = 10.0
    shm: bool = True
    # The secure mode (bus.security): a certificate folder and the identity to connect with.
    secure_dir: str | None = None
    identity: str | None = None

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> "BusArgs":
        from bus.security import default_cert_dir, default_identity

        return cls(mode=ns.mode, connect=list(ns.connect or []), listen=list(ns.listen or []),
                   config=ns.config, cfg=list(ns.cfg or []),
                   connect_timeout_s=getattr(ns, "connect_timeout", 10.0), shm=not getattr(ns, "no_shm", False),
                   secure_dir=getattr(ns, "secure", None) or default_cert_dir(),
                   identity=getattr(ns, "identity", None)
                   or default_identity(getattr(ns, "default_identity", None) or "observer"))


def add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=("client", "peer", "router"),
                   help="session mode (default: client of the router)")
    g.add_argument("-e", "--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT} or ${ENDPOINT_ENV})")
    g.add_argument("-l", "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("-c", "--config", metavar="FILE", help="a Zenoh JSON5 configuration file (applied first)")
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE",
                   help="set one configuration key to a JSON5 value, e.g. --cfg 'transport/link/tx/lease:2000'")
    g.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the router before giving up (default 10)")
    g.add_argument("--no-shm", action="store_true", help="disable shared memory transport")
    g.add_argument("--secure", metavar="DIR", default=None,
                   help="connect with mutual TLS using the certificates in DIR (deploy/make_certs.sh DIR; "
                        "default $DEEPIPC_SECURE_DIR); endpoints default to tls/")
    g.add_argument("--identity", metavar="NAME", default=None,
                   help="the certificate (DIR/NAME.pem) to connect with (default $DEEPIPC_IDENTITY or the "
                        "tool's own: observer, recorder, operator)")


def default_endpoint() -> str:
    return os.environ.get(ENDPOINT_ENV) or DEFAULT_ENDPOINT


def remote_interfaces() -> list[str]:
    """The network interfaces of this host other than loopback (present now: one added later is not among them)."""
    import socket

    names = []
    for _, name in socket.if_nameindex():
        try:
            with open(f"/sys/class/net/{name}/flags") as f:
                loopback = int(f.read().strip(), 16) & 0x8  # IFF_LOOPBACK
        except (OSError, ValueError):
            loopback = name.startswith("lo")
        if not loopback:
            names.append(name)
    return sorted(names)


def _insert(conf, key: str, value_json5: str, origin: str) -> None:
    try:
        conf.insert_json5(key, value_json5)
    except Exception as e:  # zenoh raises ZError with a Rust message; name the key and where it came from
        raise BusError(f"zenoh config {origin}: cannot set {key!r} to {value_json5}: {e}") from None


def make_config(a: BusArgs | None = None):
    """A ``zenoh.Config``: our defaults, then the config file, then -m/-e/-l, then every --cfg."""
    import zenoh

    a = a or BusArgs()
    if a.config:
        if not os.path.isfile(a.config):
            raise BusError(f"zenoh config file not found: {a.config}")
        try:
            conf = zenoh.Config.from_file(a.config)
        except Exception as e:
            raise BusError(f"zenoh config file {a.config} is not valid: {e}") from None
    else:
        conf = zenoh.Config()
    mode = a.mode or (json.loads(conf.get_json("mode")) if a.config else None) or "client"
    defaults = {
        "mode": json.dumps(mode),
        "scouting/multicast/enabled": "false",
        "connect/retry": json.dumps(RETRY),
        "listen/retry": json.dumps(RETRY),
        "transport/link/tx/lease": str(LEASE_MS),
        "transport/link/tx/keep_alive": str(KEEP_ALIVE),
        "transport/link/tx/queue/congestion_control/block/wait_before_close": str(BLOCK_WAIT_US),
        "transport/shared_memory/enabled": "true" if a.shm else "false",
        "transport/shared_memory/transport_optimization/pool_size": str(SHM_POOL_BYTES),
        # Zenoh reassembles a message of up to 1 GiB before any callback can refuse it: a forged sample far
        # above the largest key's limit is refused by the transport (the router, for every client) instead.
        "transport/link/rx/max_message_size": str(RX_MAX_MESSAGE_BYTES),
    }
    if mode == "router":
        remote = remote_interfaces()
        if remote:
            defaults["qos/network"] = json.dumps(json.loads(conf.get_json("qos/network")) + [
                {"id": "remote-best-effort", "interfaces": remote, "flows": ["egress"],
                 "messages": ["put", "delete", "query"], "overwrite": {"congestion_control": "drop"}}])
    if not a.config:
        if mode == "router":
            defaults["listen/endpoints"] = json.dumps(a.listen or [default_endpoint()])
            if a.connect:  # another router to connect to (router-to-router across hosts)
                defaults["connect/endpoints"] = json.dumps(a.connect)
        else:
            defaults["connect/endpoints"] = json.dumps(a.connect or [default_endpoint()])
            # A peer or client does not need to listen; by default it would open tcp/[::]:0 on all interfaces.
            defaults["listen/endpoints"] = json.dumps(a.listen or [])
        if mode == "client":
            defaults["connect/timeout_ms"] = str(int(a.connect_timeout_s * 1000))
    for k, v in defaults.items():
        _insert(conf, k, v, "default")
    if a.config:
        if a.connect:
            _insert(conf, "connect/endpoints", json.dumps(a.connect), "--connect")
        if a.listen:
            _insert(conf, "listen/endpoints", json.dumps(a.listen), "--listen")
    if a.secure_dir:
        _apply_secure(conf, a, mode)
    for item in a.cfg:
        if ":" not in item:
            raise BusError(f"--cfg {item!r}: expected KEY:VALUE, e.g. 'transport/link/tx/lease:2000'")
        k, v = item.split(":", 1)
        _insert(conf, k.strip(), v.strip(), f"--cfg {item!r}")
    if a.secure_dir:
        _check_secure(conf, mode)
    return conf


def _apply_secure(conf, a: BusArgs, mode: str) -> None:
    """Mutual TLS with this process's own certificate; default endpoints become tls/ (bus.security)."""
    from bus.security import SecurityError, tls_section, to_tls

    try:
        tls = tls_section(a.secure_dir, a.identity or "observer", router=mode == "router")
    except SecurityError as e:
        raise BusError(str(e)) from None
    _insert(conf, "transport/link/tls", json.dumps(tls), "--secure")
    if not a.config:
        if mode == "router" and not a.listen:
            _insert(conf, "listen/endpoints", json.dumps([to_tls(default_endpoint())]), "--secure")
        if mode != "router" and not a.connect:
            _insert(conf, "connect/endpoints", json.dumps([to_tls(default_endpoint())]), "--secure")


def _check_secure(conf, mode: str) -> None:
    from bus.security import SecurityError, check_secure_endpoints

    for what in ("listen", "connect"):
        eps = json.loads(conf.get_json(f"{what}/endpoints"))
        if isinstance(eps, dict):
            eps = eps.get(mode) or []
        try:
            check_secure_endpoints(list(eps or []), what)
        except SecurityError as e:
            raise BusError(str(e)) from None


def open_session(a: BusArgs | None = None):
    """Opens a session; a client that finds no router fails with a clear ``BusError``."""
    import zenoh

    a = a or BusArgs()
    conf = make_config(a)
    try:
        return zenoh.open(conf)
    except Exception as e:
        eps = conf.get_json("connect/endpoints")
        raise BusError(f"cannot open a zenoh session (connect endpoints {eps}): {e}. "
                       f"Is the router running? Start it with `deepipc router`.") from None


def open_tool_session(args: argparse.Namespace):
    """For a command-line tool (view, swap, replay, inspect, record): a session from its bus flags, or ``None``
    after one ``error: ...`` line on stderr, on which the tool exits 2. Zenoh's own log stays at errors only, so
    the tool's output is its own."""
    init_logging("error")
    try:
        return open_session(BusArgs.from_namespace(args))
    except BusError as e:
        print(f"error: {e}", file=sys.stderr)
        return None


_CONGESTION = {"block": "BLOCK", "drop": "DROP"}
_PRIORITY = {"real_time": "REAL_TIME", "interactive_high": "INTERACTIVE_HIGH", "interactive_low": "INTERACTIVE_LOW",
             "data_high": "DATA_HIGH", "data": "DATA", "data_low": "DATA_LOW", "background": "BACKGROUND"}


def publisher_options(q: Qos) -> dict:
    """Keyword arguments of ``Session.declare_publisher`` for a key-table QoS."""
    import zenoh

    return {
        "congestion_control": getattr(zenoh.CongestionControl, _CONGESTION[q.congestion]),
        "priority": getattr(zenoh.Priority, _PRIORITY[q.priority]),
        "express": q.express,
        "reliability": zenoh.Reliability.RELIABLE if q.reliable else zenoh.Reliability.BEST_EFFORT,
    }


def init_logging(level: str = "error") -> None:
    """Zenoh's Rust log to stdout at ``level`` unless RUST_LOG says otherwise (once per process)."""
    global _log_initialised
    with _log_lock:
        if _log_initialised:
            return
        import zenoh

        zenoh.init_log_from_env_or(level)
        _log_initialised = True


_log_lock = threading.Lock()
_log_initialised = False
