"""Who may publish, subscribe and query what: the roles, and the router's access control built from them.

On a vehicle every process connects to the router with its own certificate (mutual TLS), and the certificate's
common name is its *identity*. The router's access control (Zenoh's ``access_control`` with
``cert_common_names`` subjects) allows each identity exactly what its role needs and denies everything else, so
the authority to move the vehicle is a credential, not a key name:

* only the actuator publishes ``control.cmd``, and only the WHILL driver (and, in the simulated world, the
  safety driver that watches it) subscribes to it;
* only the operator publishes ``control.engage`` and ``control.manual`` (in the simulated world also the expert
  and the safety driver, who stand for the human) and queries ``launch/control``; only the launcher serves it;
* each sensor key is published only by its device's driver (mock or real bridge: the same identity);
* readers (observer, recorder, monitor, launcher) subscribe to every key and read liveliness, and publish
  nothing but their own heartbeat;
* a device's emulator (``--emulate``: the process ``<name>_emu``, ``emulators/``) has a role of its own,
  ``emu_<device>`` (its node's name), with what its mock has for the simulated world and nothing of the device's
  keys, which its real bridge publishes: the WHILL emulator is the plant (``sim.pose``, ``sim.reset``), the GNSS
  and IMU emulators read ``sim.pose``. They exist only in the simulated world.

The grants below are the one place where this is written. They are spelled with key-table names
(``bus.keys``), and the process list gives each process its role (its ``role`` field, else its device, else
its name). ``tests/test_secure_acl.py`` checks that every node core's inputs and outputs are within its role's
grants, so code and rules cannot drift apart.

This module is pure (no Zenoh, no files): ``router_acl`` returns the ``access_control`` section as a dict that
``bus.security`` puts into the router's configuration. ``python -m bus.acl identities`` lists the identities a
deployment needs (used by ``deploy/make_certs.sh``); ``python -m bus.acl show`` prints the ACL as JSON5.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass

from bus import keys as K

ALL = "*"  # in a grant: every key of the vehicle


@dataclass(frozen=True)
class Grant:
    publish: tuple[str, ...] = ()  # key-table names this role puts
    subscribe: tuple[str, ...] = ()  # key-table names (or ALL) it receives
    query: tuple[str, ...] = ()  # queryables it may ask
    serve: tuple[str, ...] = ()  # queryables it may declare (and answer)
    liveliness_read: bool = False  # may list live processes (deepipc nodes)
    replay_publish: bool = False  # may publish under the replay prefix (deepipc replay without --stand-in)
    sim_only: bool = False  # exists only in the simulated world
    doc: str = ""


_READ = dict(subscribe=(ALL,), liveliness_read=True)

GRANTS: dict[str, Grant] = {
    # -- device drivers: a mock and its real bridge share the identity of their device ---------------------------
    "whill": Grant(publish=("whill.state", "sim.pose"), subscribe=("control.cmd", "control.manual", "sim.reset"),
                   doc="WHILL driver: the only one that applies drive commands"),
    "camera": Grant(publish=("camera.rgbd", "sim.labels"), subscribe=("sim.pose",), doc="camera driver"),
    "gnss": Grant(publish=("gnss.fix",), subscribe=("sim.pose",), doc="GNSS driver"),
    "imu": Grant(publish=("imu.raw", "imu.heading"), subscribe=("sim.pose",), doc="IMU driver"),
    # -- the pipeline --------------------------------------------------------------------------------------------
    "localization": Grant(publish=("route.local",), subscribe=("gnss.fix", "imu.heading"), doc="localization"),
    "inference": Grant(publish=("plan.prediction",), subscribe=("camera.rgbd", "route.local", "whill.state"),
                       doc="DeepIPC inference"),
    "actuator": Grant(publish=("control.cmd", "control.actuator"),
                      subscribe=("plan.prediction", "whill.state", "route.local", "control.engage"),
                      doc="the actuator: the only publisher of control.cmd"),
    # -- people and their tools ---------------------------------------------------------------------------------
    "operator": Grant(publish=("control.engage", "control.manual"), query=("launch.control",), replay_publish=True,
                      **_READ, doc="a human operator: engages, drives by hand, swaps devices, replays"),
    "observer": Grant(**_READ, doc="read-only: deepipc nodes/hz/echo"),
    "recorder": Grant(**_READ, doc="deepipc record"),
    "monitor": Grant(**_READ, doc="the drive monitor (summary, pictures)"),
    "launcher": Grant(serve=("launch.control",), **_READ,
                      doc="deepipc launch: its bus watcher and the launch/control queryable"),
    # -- the simulated world's humans ------------------------------------------------------------------------------
    "expert": Grant(publish=("control.manual",), subscribe=("sim.pose",), sim_only=True,
                    doc="the simulated expert driver"),
    "safety": Grant(publish=("control.manual", "sim.safety", "sim.reset"), subscribe=("sim.pose", "control.cmd"),
                    sim_only=True, doc="the simulated safety driver"),
    # -- the emulated devices' wire ends (emulators/): the simulated world's part of their mock --------------------
    "emu_whill": Grant(publish=("sim.pose",), subscribe=("sim.reset",), sim_only=True,
                       doc="the WHILL emulator: the plant, driven only from its wire"),
    "emu_gnss": Grant(subscribe=("sim.pose",), sim_only=True, doc="the GNSS emulator"),
    "emu_imu": Grant(subscribe=("sim.pose",), sim_only=True, doc="the IMU emulator"),
}

ROUTER_PREFIX = "router"  # an identity whose name starts with this is a router's (see deploy/make_certs.sh)
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


class AclError(ValueError):
    """A role, identity or peer router that the rules do not know."""


def check_identity(name: str) -> str:
    if not _NAME.match(name or ""):
        raise AclError(f"identity {name!r}: letters, digits, '_' and '-' only")
    return name


def role_of(process: dict) -> str:
    """The role of one process-list entry: its ``role`` field, else its device, else its name."""
    return str(process.get("role") or process.get("device") or process.get("name"))


def emulator_process(name: str) -> str:
    """The process that runs device process ``name``'s emulator under ``--emulate`` (started before its bridge)."""
    return f"{name}_emu"


def emulator_role(role: str) -> str:
    """An emulator's role: ``emu_<device role>``, also its core's node name, so its heartbeat is its own."""
    return f"emu_{role}"


def roles_of(process: dict) -> dict[str, str]:
    """process name -> role for one process-list entry: its own (``role_of``) and, when it has a
    ``[process.emulate]`` table, its emulator's (``emulator_process`` -> ``emulator_role``)."""
    name, role = str(process.get("name")), role_of(process)
    out = {name: role}
    if isinstance(process.get("emulate"), dict):
        out[emulator_process(name)] = emulator_role(role)
    return out


def _key_exprs(names, vehicle: str, prefix: str, what: str) -> list[str]:
    out = []
    for n in names:
        if n == ALL:
            out.append(f"{prefix}/{vehicle}/**")
            continue
        if n not in K.BY_NAME:
            raise AclError(f"{what}: unknown key {n!r} (see `deepipc keys`)")
        out.append(K.spec(n).pattern(vehicle, prefix))
    return out


def _own_keys(node_names, vehicle: str, prefix: str) -> tuple[list[str], list[str]]:
    """(status keys, liveliness keys) an identity may use: its own heartbeat and token, under any node name
    that contains its name (a mock calls itself mock_whill, a swapped-in replacement whill-real-2)."""
    status, alive = [], []
    for n in sorted(set(node_names)):
        status.append(f"{prefix}/{vehicle}/node/$*{n}$*/status")
        alive.append(f"{prefix}/{vehicle}/alive/$*{n}$*/*")
    return status, alive


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow",
            "key_exprs": sorted(set(key_exprs))}


def grant_rules(rid: str, grants: list[Grant], node_names, vehicle: str, prefix: str) -> list[dict]:
    """The allow rules of one subject. Zenoh filters each message on the router twice, as it comes in from its
    sender (ingress) and as it goes out to a receiver (egress), so both sides are spelled: a publisher's puts
    come in, a subscriber's go out; declarations flow the other way (a publisher must see the subscribers'
    declarations to send at all)."""
    pub = [k for g in grants for k in _key_exprs(g.publish, vehicle, prefix, rid)]
    sub = [k for g in grants for k in _key_exprs(g.subscribe, vehicle, prefix, rid)]
    qry = [k for g in grants for k in _key_exprs(g.query, vehicle, prefix, rid)]
    srv = [k for g in grants for k in _key_exprs(g.serve, vehicle, prefix, rid)]
    if any(g.replay_publish for g in grants):
        pub.append(f"replay/{prefix}/{vehicle}/**")
    if any(g.liveliness_read for g in grants) and f"{prefix}/{vehicle}/**" in sub:
        sub.append(f"replay/{prefix}/{vehicle}/**")
    status, alive = _own_keys(node_names, vehicle, prefix)
    pub += status
    rules = []

    def add(suffix, messages, flow, kes):
        if kes:
            rules.append(_rule(f"{rid}.{suffix}", messages, flow, kes))

    add("publish", ["put", "delete"], "ingress", pub)
    # A publisher sends only where it has seen a subscriber's declaration, and the ACL matches a declaration
    # by inclusion: a reader's `ipc/v1/<vehicle>/**` is not inside `.../sensor/imu/raw`, so every publisher sees
    # every declaration of the vehicle (a declaration carries no data).
    if pub:
        add("publish-sees-subscribers", ["declare_subscriber"], "egress",
            [f"{prefix}/{vehicle}/**"] + ([f"replay/{prefix}/{vehicle}/**"] if any(g.replay_publish for g in grants)
                                          else []))
    add("subscribe", ["declare_subscriber"], "ingress", sub)
    add("subscribe-receives", ["put", "delete"], "egress", sub)
    add("query", ["query"], "ingress", qry)
    add("query-sees-queryables", ["declare_queryable"], "egress", qry)
    add("query-receives-replies", ["reply"], "egress", qry)
    add("serve", ["declare_queryable", "reply"], "ingress", srv)
    add("serve-receives-queries", ["query"], "egress", srv)
    add("liveliness", ["liveliness_token"], "ingress", alive)
    if any(g.liveliness_read for g in grants):
        every = [f"{prefix}/{vehicle}/alive/**"]
        add("liveliness-read", ["liveliness_query", "declare_liveliness_subscriber"], "ingress", every)
        add("liveliness-receives", ["liveliness_token", "reply"], "egress", every)
    return rules


def parse_peer(spec: str) -> tuple[str, tuple[str, ...] | None]:
    """``router-compute=inference+monitor`` -> (identity, roles); a bare name carries every role."""
    name, _, roles = spec.partition("=")
    check_identity(name.strip())
    if not roles.strip():
        return name.strip(), None
    rs = tuple(r.strip() for r in roles.split("+") if r.strip())
    for r in rs:
        if r not in GRANTS:
            raise AclError(f"peer router {spec!r}: unknown role {r!r} (known: {', '.join(GRANTS)})")
    return name.strip(), rs


def router_acl(identities: dict[str, str], vehicle: str | None = None, prefix: str = K.PREFIX, *,
               sim: bool = True, peers: list[str] | tuple[str, ...] = ()) -> dict:
    """The ``access_control`` section of a router's configuration.

    ``identities`` maps identity (certificate common name) -> role; ``sim`` keeps the simulated world's roles
    (leave it False on a vehicle with real devices only); ``peers`` are other routers this one exchanges with
    (``NAME`` or ``NAME=role+role``): each is granted the union of the roles it carries, because it forwards
    for processes whose own router checks their identities. Default permission: deny."""
    v = K._vehicle(vehicle)
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    by_role: dict[str, list[str]] = {}
    for ident, role in identities.items():
        check_identity(ident)
        if role not in GRANTS:
            raise AclError(f"identity {ident!r}: unknown role {role!r} (known: {', '.join(GRANTS)})")
        if GRANTS[role].sim_only and not sim:
            continue
        by_role.setdefault(role, []).append(ident)
    for role, idents in sorted(by_role.items()):
        rid = f"role-{role}"
        names = set(idents) | {role}
        rr = grant_rules(rid, [GRANTS[role]], names, v, prefix)
        rules += rr
        subjects.append({"id": rid, "cert_common_names": sorted(idents)})
        policies.append({"id": rid, "rules": [r["id"] for r in rr], "subjects": [rid]})
    for spec in peers:
        name, roles = parse_peer(spec)
        carried = [r for r in (roles or GRANTS) if sim or not GRANTS[r].sim_only]
        rid = f"peer-{name}"
        rr = grant_rules(rid, [GRANTS[r] for r in carried], set(carried) | {name}, v, prefix)
        rules += rr
        subjects.append({"id": rid, "cert_common_names": [name]})
        policies.append({"id": rid, "rules": [r["id"] for r in rr], "subjects": [rid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def identities_of(processes: list[dict], extra: tuple[str, ...] = ("operator", "observer", "recorder", "launcher"),
                  sim: bool = True) -> dict[str, str]:
    """identity -> role for a process list (the identity is the role's name: one certificate per role), plus
    the people and tools that are not in the list. The router's own identity is not a client's."""
    out: dict[str, str] = {}
    for p in processes:
        if role_of(p) == "router" or p.get("oneshot") is True:
            continue  # the router's identity is not a client's; a oneshot step holds no bus session
        for name, role in roles_of(p).items():  # the entry's process, and its emulator's when it has one
            if role not in GRANTS:
                raise AclError(f"process {name!r}: role {role!r} has no grants in bus/acl.py "
                               f"(known: {', '.join(GRANTS)}); give it a `role = ...` in the process list")
            if GRANTS[role].sim_only and not sim:
                continue
            out[role] = role
    for r in extra:
        out[r] = r
    return out


def allowed(acl: dict, identity: str, message: str, flow: str, key: str) -> bool:
    """Whether ``acl`` lets ``identity`` send (ingress) or receive (egress) ``message`` on the concrete ``key``:
    a small model of Zenoh's matching (exact keys, ``*``, ``$*`` within a chunk, trailing ``**``), for tests and
    for `python -m bus.acl check`."""
    subjects = {s["id"] for s in acl["subjects"] if identity in s.get("cert_common_names", [])}
    rule_ids = {r for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    for r in acl["rules"]:
        if r["id"] in rule_ids and message in r["messages"] and flow in r["flows"]:
            if any(_ke_matches(ke, key) for ke in r["key_exprs"]):
                return r["permission"] == "allow"
    return acl["default_permission"] == "allow"


def _ke_matches(ke: str, key: str) -> bool:
    return _chunks_match(ke.split("/"), key.split("/"))


def _chunks_match(ke: list[str], key: list[str]) -> bool:
    if not ke:
        return not key
    if ke[0] == "**":
        return any(_chunks_match(ke[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if ke[0] == "*":
        ok = bool(key[0])
    else:
        ok = re.fullmatch("[^/]*".join(re.escape(p) for p in ke[0].split("$*")), key[0]) is not None
    return ok and _chunks_match(ke[1:], key[1:])


def main(argv: list[str] | None = None) -> int:
    import argparse

    from bus.security import read_processes

    p = argparse.ArgumentParser(prog="python -m bus.acl", allow_abbrev=False,
                                description="the roles and the router's access control")
    p.add_argument("what", choices=("identities", "show"))
    p.add_argument("--processes", default=None, help="the process list (default deploy/processes.toml)")
    p.add_argument("--vehicle", default=None)
    p.add_argument("--no-sim", action="store_true", help="leave out the simulated world's roles")
    a = p.parse_args(argv)
    procs = read_processes(a.processes)
    ids = identities_of(procs, sim=not a.no_sim)
    if a.what == "identities":
        print("router")
        for i in ids:
            print(i)
        return 0
    print(json.dumps(router_acl(ids, a.vehicle, sim=not a.no_sim), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
