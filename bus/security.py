"""The secure mode: certificates on disk, the TLS settings of a session, and the rule that real devices need it.

A *certificate folder* (made by ``deploy/make_certs.sh DIR``) holds ``ca.pem`` and, per identity, ``NAME.pem``
and ``NAME-key.pem``. ``--secure DIR`` on any tool (or ``$DEEPIPC_SECURE_DIR``) makes its session a mutual-TLS
client of the router with the identity ``--identity NAME`` (or ``$DEEPIPC_IDENTITY``, or the tool's default);
the launcher gives every process it starts its own identity that way (the role of its process-list entry).

Settings verified with eclipse-zenoh 1.10.2: both sides set ``transport/link/tls/enable_mtls: true`` (a client
without it sends no certificate and the router refuses the link); the router checks clients against
``root_ca_certificate``; the client checks the router's name (``verify_name_on_connect``), so the router's
certificate carries the addresses clients dial (``ROUTER_HOSTS`` of make_certs.sh).
"""

from __future__ import annotations

import ipaddress
import os
import tomllib
from pathlib import Path

SECURE_DIR_ENV = "DEEPIPC_SECURE_DIR"
IDENTITY_ENV = "DEEPIPC_IDENTITY"
MAKE_CERTS = "deploy/make_certs.sh"
REPO = Path(__file__).resolve().parent.parent
DEFAULT_PROCESSES = REPO / "deploy" / "processes.toml"


class SecurityError(ValueError):
    """A certificate folder, identity or endpoint that cannot make a secure session."""


def identity_files(cert_dir: str | Path, identity: str) -> dict[str, str]:
    """Paths of the CA, the certificate and the key of ``identity``; a clear error naming what is missing."""
    from bus.acl import AclError, check_identity

    d = Path(cert_dir)
    try:
        check_identity(identity)
    except AclError as e:
        raise SecurityError(str(e)) from None
    if not d.is_dir():
        raise SecurityError(f"certificate folder {d} not found; make one with `{MAKE_CERTS} {d}`")
    files = {"ca": d / "ca.pem", "cert": d / f"{identity}.pem", "key": d / f"{identity}-key.pem"}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        have = sorted(p.name[:-4] for p in d.glob("*.pem") if not p.name.endswith("-key.pem") and p.name != "ca.pem")
        raise SecurityError(f"identity {identity!r}: missing {', '.join(missing)} (this folder has: "
                            f"{', '.join(have) or 'no identities'}); make it with `{MAKE_CERTS} {d} {identity}`")
    return {k: str(v) for k, v in files.items()}


def tls_section(cert_dir: str | Path, identity: str, *, router: bool = False) -> dict:
    """``transport/link/tls`` of a session: a client presents its certificate; a router also listens with it
    (and presents it when it connects to another router)."""
    f = identity_files(cert_dir, identity)
    tls = {"root_ca_certificate": f["ca"], "enable_mtls": True, "verify_name_on_connect": True,
           "connect_certificate": f["cert"], "connect_private_key": f["key"]}
    if router:
        tls.update(listen_certificate=f["cert"], listen_private_key=f["key"])
    return tls


def to_tls(endpoint: str) -> str:
    """``tcp/HOST:PORT`` -> ``tls/HOST:PORT`` (the secure default of an endpoint given as tcp)."""
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


def check_secure_endpoints(endpoints: list[str], what: str) -> None:
    """In the secure mode nothing may be reachable without a certificate: TLS (or QUIC, also TLS) only."""
    plain = [e for e in endpoints if not (e.startswith("tls/") or e.startswith("quic/"))]
    if plain:
        raise SecurityError(f"secure mode: {what} endpoint(s) {', '.join(plain)} are not TLS; use tls/HOST:PORT")


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether ``proto/HOST:PORT`` names a loopback address (127.0.0.0/8, ::1, localhost)."""
    try:
        rest = endpoint.split("/", 1)[1].split("#", 1)[0]
    except IndexError:
        return False
    host = rest.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def insecure_real_refusal(real_devices: list[str], cert_hint: str = "DIR") -> str:
    """The message that refuses real devices on an unauthenticated bus."""
    return (f"refusing to start real device bridge(s) {', '.join(real_devices)} on an unauthenticated bus: "
            f"anyone who reaches it could drive the vehicle. Make certificates and run securely:\n"
            f"  {MAKE_CERTS} {cert_hint}\n  deploy/run_all.sh --secure {cert_hint} ...\n"
            f"(bench work on this machine only: add --insecure-loopback; the router then listens on loopback only)")


def read_processes(path: str | Path | None = None) -> list[dict]:
    """The raw ``[[process]]`` entries of a process list (names, devices, roles), for the ACL."""
    p = Path(path) if path else DEFAULT_PROCESSES
    try:
        doc = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SecurityError(f"process list {p}: {e}") from None
    entries = doc.get("process")
    if not isinstance(entries, list):
        raise SecurityError(f"process list {p}: no [[process]] entries")
    return [e for e in entries if isinstance(e, dict)]


def default_cert_dir() -> str | None:
    return os.environ.get(SECURE_DIR_ENV) or None


def default_identity(fallback: str) -> str:
    return os.environ.get(IDENTITY_ENV) or fallback


def engage_authority(secure_dir: str | None = None) -> str:
    """What the actuator can say about who sent an engage request: on the secure bus the router admits
    control.engage only from the identities whose role publishes it (bus.acl); otherwise anyone."""
    from bus.acl import GRANTS

    if not (secure_dir or default_cert_dir()):
        return "unauthenticated bus: any client could have sent it"
    roles = sorted(r for r, g in GRANTS.items() if "control.engage" in g.publish)
    return f"a certificate of role {' or '.join(roles)} (mutual TLS; the router's ACL admits no other)"


def config_file_endpoints(path: str | Path) -> tuple[list[str], list[str]]:
    """(listen, connect) endpoints of a router's Zenoh configuration file."""
    import json

    import zenoh

    if not Path(path).is_file():
        raise SecurityError(f"zenoh config file not found: {path}")
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as e:
        raise SecurityError(f"zenoh config file {path} is not valid: {e}") from None
    out = []
    for what in ("listen", "connect"):
        eps = json.loads(conf.get_json(f"{what}/endpoints"))
        out.append(list((eps.get("router") if isinstance(eps, dict) else eps) or []))
    return out[0], out[1]


# -- the launcher ------------------------------------------------------------------------------------------------
class LaunchBus:
    """How ``deepipc launch`` sets up the bus: the router's endpoints and flags, each child's identity, and the
    refusals (real devices on an unauthenticated bus; an insecure router reachable from other hosts with real
    devices). ``apply(specs)`` changes the process specs in place; ``watch_args()`` is the launcher's own
    session (identity ``launcher``)."""

    def __init__(self, args, specs, processes_path=None):
        cert_dir = getattr(args, "secure", None) or default_cert_dir()
        self.secure_dir = str(Path(cert_dir).resolve()) if cert_dir else None
        self.port = int(args.port)
        # an emulated device runs its real bridge: the same rule
        real = sorted(s.device for s in specs if s.device and s.variant in ("real", "emulate"))
        self.real = real
        listen = list(getattr(args, "listen", None) or [])
        connect = list(getattr(args, "connect", None) or [])
        if getattr(args, "config", None):  # the router's -c file: its endpoints count as if given as -l/-e
            file_listen, file_connect = config_file_endpoints(args.config)
            listen, connect = file_listen + listen, file_connect + connect
        if getattr(args, "mode", None) not in (None, "router"):
            raise SecurityError(f"launch: -m {args.mode}: the launcher's router is a router (-m router or none)")
        self.notes: list[str] = []
        self.insecure_loopback = bool(getattr(args, "insecure_loopback", False))
        if self.secure_dir:
            if getattr(args, "insecure_loopback", False):
                raise SecurityError("--secure and --insecure-loopback exclude each other")
            self.endpoint = f"tls/127.0.0.1:{self.port}"
            check_secure_endpoints(listen, "listen (-l)")
            check_secure_endpoints(connect, "connect (-e)")
        else:
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
            if real and not getattr(args, "insecure_loopback", False):
                raise SecurityError(insecure_real_refusal(real))
            outside = [e for e in listen if not is_loopback_endpoint(e)]
            if outside and (real or self.insecure_loopback):
                raise SecurityError(f"--insecure-loopback: the router may listen on loopback only, not "
                                    f"{', '.join(outside)}; use --secure DIR to serve other hosts")
            if outside:
                self.notes.append(f"WARNING: unauthenticated router reachable from other hosts on "
                                  f"{', '.join(outside)} (simulated devices only; use --secure DIR on a vehicle)")
        self.router_args = []
        for e in [self.endpoint] + listen:
            self.router_args += ["-l", e]
        for e in connect:
            self.router_args += ["-e", e]
        if getattr(args, "config", None):
            self.router_args += ["-c", str(Path(args.config).resolve())]
        for c in getattr(args, "cfg", None) or []:
            self.router_args += ["--cfg", c]
        if getattr(args, "vehicle", None):
            self.router_args += ["--vehicle", args.vehicle]
        self.identities: dict[str, str] = {}
        if self.secure_dir:
            from bus.acl import roles_of

            # each entry's process and, for an emulated device, its emulator (<name>_emu: a role of its own)
            roles = {n: r for e in read_processes(processes_path) for n, r in roles_of(e).items()}
            router_id = getattr(args, "router_identity", None) or "router"
            self.router_args += ["--secure", self.secure_dir, "--identity", router_id]
            if processes_path:
                self.router_args += ["--processes", str(Path(processes_path).resolve())]
            for peer in getattr(args, "peer_router", None) or []:
                self.router_args += ["--peer-router", peer]
            devices = [s for s in specs if s.device]
            if devices and all(s.variant == "real" for s in devices):
                self.router_args.append("--no-sim")
            for s in specs:
                if not s.oneshot:  # a oneshot step holds no bus session: no certificate to find or give
                    self.identities[s.name] = router_id if s.name == "router" else roles.get(s.name, s.name)
            missing = []
            for ident in sorted(set(self.identities.values()) | {"launcher"}):
                try:
                    identity_files(self.secure_dir, ident)
                except SecurityError:
                    missing.append(ident)
            if missing:
                raise SecurityError(f"--secure {self.secure_dir}: no certificate for {', '.join(missing)}; make "
                                    f"them with `{MAKE_CERTS} {self.secure_dir} {' '.join(missing)}` "
                                    f"(or `{MAKE_CERTS} {self.secure_dir}` for every role)")

    def apply(self, specs) -> None:
        for s in specs:
            if s.name == "router":
                s.command = list(s.command) + self.router_args
            if self.secure_dir and s.name in self.identities:
                s.env = {**s.env, SECURE_DIR_ENV: self.secure_dir, IDENTITY_ENV: self.identities[s.name]}
            else:  # a certificate folder in the user's environment must not turn children to TLS
                s.env = {**s.env, SECURE_DIR_ENV: ""}

    def refuse_real_swap(self) -> str | None:
        """Why a swap to a real bridge is refused on this bus (None: allowed)."""
        if self.secure_dir or self.insecure_loopback:
            return None
        return insecure_real_refusal(["(swap to real)"])

    def watch_args(self):
        from bus.session import BusArgs

        return BusArgs(connect=[self.endpoint], connect_timeout_s=5.0, secure_dir=self.secure_dir,
                       identity="launcher")

    def describe(self) -> str:
        if self.secure_dir:
            return (f"bus {self.endpoint} (mutual TLS, access control; certificates {self.secure_dir}; "
                    f"identities " + ", ".join(f"{n}={i}" for n, i in self.identities.items()) + ")")
        return f"bus {self.endpoint} (unauthenticated, loopback)"
