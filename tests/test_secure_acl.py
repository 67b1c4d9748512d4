"""The access control built from the key table and the process list (bus/acl.py): who may publish,
subscribe and query what, checked on the generated rules; and the rules against the code, so the two cannot
drift (every node core's inputs and outputs are within its role's grants)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from conftest import REPO
from bus import acl as A
from bus import keys as K
from bus.security import read_processes

V = K.DEFAULT_VEHICLE
READERS = {"operator", "observer", "recorder", "monitor", "launcher"}


@pytest.fixture(scope="module")
def acl():
    return A.router_acl(A.identities_of(read_processes()), V)


@pytest.fixture(scope="module")
def acl_real():
    return A.router_acl(A.identities_of(read_processes(), sim=False), V, sim=False)


def who(acl, message, flow, key):
    idents = {n for s in acl["subjects"] for n in s["cert_common_names"]} | {"stranger"}
    return {i for i in idents if A.allowed(acl, i, message, flow, key)}


def test_only_the_actuator_drives_and_only_the_whill_applies(acl, acl_real):
    cmd = K.key("control.cmd")
    assert who(acl, "put", "ingress", cmd) == {"actuator"}
    assert who(acl_real, "put", "ingress", cmd) == {"actuator"}
    # Receivers: the WHILL driver, the readers, and in the simulated world the safety driver who watches it.
    assert who(acl_real, "declare_subscriber", "ingress", cmd) == {"whill"} | READERS
    assert who(acl, "declare_subscriber", "ingress", cmd) == {"whill", "safety"} | READERS
    assert who(acl_real, "put", "egress", cmd) == {"whill"} | READERS


def test_only_the_operator_engages_drives_by_hand_and_asks_the_launcher(acl, acl_real):
    assert who(acl_real, "put", "ingress", K.key("control.engage")) == {"operator"}
    assert who(acl, "put", "ingress", K.key("control.engage")) == {"operator"}
    assert who(acl_real, "put", "ingress", K.key("control.manual")) == {"operator"}
    assert who(acl, "put", "ingress", K.key("control.manual")) == {"operator", "expert", "safety"}
    assert who(acl, "query", "ingress", K.key("launch.control")) == {"operator"}
    assert who(acl, "declare_queryable", "ingress", K.key("launch.control")) == {"launcher"}
    assert who(acl, "query", "egress", K.key("launch.control")) == {"launcher"}


def test_sensor_keys_come_only_from_their_device(acl):
    owner = {"camera.rgbd": {"camera"}, "gnss.fix": {"gnss"}, "imu.raw": {"imu"}, "imu.heading": {"imu"},
             "whill.state": {"whill"}, "sim.labels": {"camera"},
             "sim.pose": {"whill", "emu_whill"}}  # the plant: the mock WHILL, or the WHILL emulator (--emulate)
    for name, devs in owner.items():
        assert who(acl, "put", "ingress", K.key(name)) == devs, name


def test_an_emulator_has_its_mocks_part_of_the_simulated_world_and_none_of_its_devices_keys(acl, acl_real):
    """The ACL the router gets from the process list: each device with an emulate table brings its emulator's
    role; the WHILL emulator is the plant, the bridge on its wire keeps the device's keys."""
    ids = A.identities_of(read_processes())
    assert {"emu_whill", "emu_gnss", "emu_imu"} <= set(ids)
    assert not {"emu_whill", "emu_gnss", "emu_imu"} & set(A.identities_of(read_processes(), sim=False))
    assert not any(i.startswith("emu_") for s in acl_real["subjects"] for i in s["cert_common_names"])
    assert A.allowed(acl, "emu_whill", "put", "ingress", K.key("sim.pose"))
    assert A.allowed(acl, "emu_whill", "declare_subscriber", "ingress", K.key("sim.reset"))
    assert A.allowed(acl, "emu_whill", "put", "ingress", K.key("node.status", node="emu_whill"))
    assert A.allowed(acl, "emu_whill", "liveliness_token", "ingress", K.liveliness_key("emu_whill", 3, V))
    assert not A.allowed(acl, "emu_whill", "put", "ingress", K.key("whill.state"))
    assert not A.allowed(acl, "emu_whill", "declare_subscriber", "ingress", K.key("control.cmd"))
    assert not A.allowed(acl, "emu_whill", "put", "ingress", K.key("node.status", node="whill"))
    for emu in ("emu_gnss", "emu_imu"):
        assert A.allowed(acl, emu, "put", "egress", K.key("sim.pose")), emu
        assert not A.allowed(acl, emu, "put", "ingress", K.key("sim.pose")), emu
    assert who(acl, "put", "ingress", K.key("gnss.fix")) == {"gnss"}  # the bridge reading the emulator's bytes
    assert A.roles_of({"name": "whill", "device": "whill", "emulate": {}}) == {"whill": "whill",
                                                                               "whill_emu": "emu_whill"}
    with pytest.raises(A.AclError, match="process 'camera_emu': role 'emu_camera' has no grants"):
        A.identities_of([{"name": "camera", "device": "camera", "emulate": {"emulator": ["x"]}}])


def test_readers_publish_nothing_but_their_heartbeat(acl):
    for reader in ("observer", "recorder"):
        for s in K.TABLE:
            key = s.key(V, node="x") if s.placeholders else s.key(V)
            assert not A.allowed(acl, reader, "put", "ingress", key), (reader, s.name)
        assert A.allowed(acl, reader, "put", "ingress", K.key("node.status", node=reader))
        assert not A.allowed(acl, reader, "put", "ingress", K.key("node.status", node="actuator"))
        assert A.allowed(acl, reader, "declare_subscriber", "ingress", f"{K.PREFIX}/{V}/**")
        assert not A.allowed(acl, reader, "query", "ingress", K.key("launch.control"))


def test_an_unknown_name_gets_nothing(acl):
    for s in K.TABLE:
        key = s.key(V, node="x") if s.placeholders else s.key(V)
        for m in ("put", "declare_subscriber", "query", "declare_queryable"):
            assert not A.allowed(acl, "stranger", m, "ingress", key)


def test_another_vehicle_is_not_granted(acl):
    assert not A.allowed(acl, "actuator", "put", "ingress", K.key("control.cmd", "other"))


def test_a_swapped_in_driver_keeps_its_device_identity(acl):
    assert A.allowed(acl, "camera", "put", "ingress", K.key("node.status", node="camera-real-2"))
    assert A.allowed(acl, "camera", "liveliness_token", "ingress",
                     K.liveliness_key("camera-real-2", 5, V))
    assert A.allowed(acl, "camera", "liveliness_token", "ingress", K.liveliness_key("mock_camera", 5, V))
    assert not A.allowed(acl, "camera", "liveliness_token", "ingress", K.liveliness_key("actuator", 5, V))


def test_peer_router_carries_only_its_roles():
    ids = A.identities_of([{"name": "actuator"}, {"name": "whill", "device": "whill"}])
    acl = A.router_acl(ids, V, peers=["router-compute=inference"])
    assert A.allowed(acl, "router-compute", "put", "ingress", K.key("plan.prediction"))
    assert A.allowed(acl, "router-compute", "put", "egress", K.key("camera.rgbd"))
    assert not A.allowed(acl, "router-compute", "put", "ingress", K.key("control.cmd"))
    assert not A.allowed(acl, "router-compute", "put", "ingress", K.key("control.engage"))
    with pytest.raises(A.AclError, match="unknown role"):
        A.router_acl(ids, V, peers=["router-x=pilot"])


def test_every_process_of_the_list_has_a_role():
    ids = A.identities_of(read_processes())
    assert {"whill", "camera", "gnss", "imu", "localization", "inference", "actuator", "monitor"} <= set(ids)
    with pytest.raises(A.AclError, match="no grants"):
        A.identities_of([{"name": "mystery"}])


def test_rules_are_valid_for_zenoh(acl):
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(acl))  # zenoh checks the section's shape
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    assert all(r["key_exprs"] for r in acl["rules"])


# -- the rules against the code ------------------------------------------------------------------------------
CORES = {  # module file -> role of the process that runs it
    "drivers_mock/whill.py": "whill", "drivers/whill.py": "whill",
    "drivers_mock/camera.py": "camera", "drivers/zed.py": "camera",
    "drivers_mock/gnss.py": "gnss", "drivers/ublox.py": "gnss",
    "drivers_mock/imu.py": "imu", "drivers/witmotion.py": "imu",
    "nodes/localization.py": "localization", "nodes/inference.py": "inference", "nodes/actuator.py": "actuator",
    "nodes/monitor.py": "monitor", "drivers_mock/expert.py": "expert", "drivers_mock/safety.py": "safety",
}


def _core_io(path: Path) -> tuple[set[str], set[str]]:
    """The ``inputs`` and ``outputs`` class attributes of the core classes in a module (read, not imported)."""
    ins, outs = set(), set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ClassDef):
            for st in node.body:
                if isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name):
                    if st.targets[0].id == "inputs":
                        ins |= set(ast.literal_eval(st.value).values())
                    elif st.targets[0].id == "outputs":
                        outs |= set(ast.literal_eval(st.value))
    return ins, outs


@pytest.mark.parametrize("module", sorted(CORES))
def test_core_io_is_within_its_roles_grants(module):
    ins, outs = _core_io(REPO / module)
    assert ins or outs, f"no core found in {module}"
    g = A.GRANTS[CORES[module]]
    assert outs <= set(g.publish), f"{module} publishes {outs - set(g.publish)} beyond the role's grants"
    assert A.ALL in g.subscribe or ins <= set(g.subscribe), \
        f"{module} subscribes {ins - set(g.subscribe)} beyond the role's grants"


@pytest.mark.parametrize("device,module,cls", [("whill", "emulators.whill", "WhillEmulator"),
                                               ("gnss", "emulators.ublox", "UbloxEmulator"),
                                               ("imu", "emulators.witmotion", "WitmotionEmulator")])
def test_emulator_io_is_within_its_roles_grants(device, module, cls):
    """An emulator's inputs are its mock's (imported: they are not literals in its module)."""
    import importlib

    core = getattr(importlib.import_module(module), cls)
    entry = next(p for p in read_processes() if p.get("device") == device)
    role = A.roles_of(entry)[A.emulator_process(entry["name"])]
    assert role == core.name  # its node's name: its heartbeat and liveliness token are its own
    g = A.GRANTS[role]
    assert set(core.outputs) <= set(g.publish), set(core.outputs) - set(g.publish)
    assert set(core.inputs.values()) <= set(g.subscribe), set(core.inputs.values()) - set(g.subscribe)


def test_engage_requests_are_logged_with_source_and_identity(monkeypatch):
    from nodes.actuator import engage_log_line
    from bus.codec import Message
    from bus.security import SECURE_DIR_ENV, engage_authority

    req = Message("EngageRequest", 1, 4, 0, "operator-console", 9, True, {"engage": False, "requester": "alice"})
    monkeypatch.delenv(SECURE_DIR_ENV, raising=False)
    line = engage_log_line(req, engage_authority(None))
    assert line.startswith("DISENGAGE request seq 4: source 'operator-console' gen 9 requester 'alice'")
    assert "unauthenticated bus" in line
    secure = engage_log_line(req, engage_authority("/some/certs"))
    assert "a certificate of role operator" in secure


# -- the launcher's bus: secure mode, refusals -------------------------------------------------------------------
def _launch_bus(tmp_path, *argv, real=()):
    from nodes.cli import build_parser
    from bus.security import LaunchBus
    from nodes.supervisor import ProcessSpec

    args = build_parser().parse_args(["launch", "--port", "7500", *argv])
    specs = [ProcessSpec("router", ["r"]), ProcessSpec("actuator", ["a"])] + [
        ProcessSpec(d, [d], device=d, variant="real" if d in real else "mock") for d in ("whill", "camera")]
    return LaunchBus(args, specs, None), specs


def test_real_devices_need_the_secure_mode(tmp_path, monkeypatch):
    from bus.security import SECURE_DIR_ENV, SecurityError

    monkeypatch.delenv(SECURE_DIR_ENV, raising=False)
    with pytest.raises(SecurityError, match=r"(?s)refusing to start real device bridge\(s\) camera.*make_certs"):
        _launch_bus(tmp_path, real=("camera",))
    bus, _ = _launch_bus(tmp_path, "--insecure-loopback", real=("camera",))
    assert bus.endpoint == "tcp/127.0.0.1:7500" and bus.refuse_real_swap() is None
    with pytest.raises(SecurityError, match="loopback only"):
        _launch_bus(tmp_path, "--insecure-loopback", "-l", "tcp/192.168.1.5:7447", real=("camera",))
    bus, specs = _launch_bus(tmp_path)  # simulated devices: loopback, and no swap to a real bridge
    bus.apply(specs)
    assert bus.router_args[:2] == ["-l", "tcp/127.0.0.1:7500"] and "refusing" in bus.refuse_real_swap()
    assert specs[1].env[SECURE_DIR_ENV] == ""


def test_secure_launch_gives_every_process_its_identity(tmp_path, monkeypatch):
    from bus.security import IDENTITY_ENV, SECURE_DIR_ENV, SecurityError
    from secure_fixtures import make_certs

    monkeypatch.delenv(SECURE_DIR_ENV, raising=False)
    with pytest.raises(SecurityError, match=r"no certificate for .*make_certs.sh"):
        _launch_bus(tmp_path, "--secure", str(tmp_path / "none"))
    certs = make_certs(tmp_path / "c", ("router", "actuator", "whill", "camera", "launcher"))
    with pytest.raises(SecurityError, match="not TLS"):
        _launch_bus(tmp_path, "--secure", str(certs), "-l", "tcp/0.0.0.0:7447")
    bus, specs = _launch_bus(tmp_path, "--secure", str(certs), "-l", "tls/10.0.0.1:7447", real=("camera",))
    bus.apply(specs)
    assert bus.endpoint == "tls/127.0.0.1:7500"
    assert {s.name: s.env[IDENTITY_ENV] for s in specs} == {"router": "router", "actuator": "actuator",
                                                           "whill": "whill", "camera": "camera"}
    assert "--secure" in specs[0].command and "tls/10.0.0.1:7447" in specs[0].command
    assert bus.watch_args().identity == "launcher"


def test_a_secure_launch_gives_an_emulator_its_own_identity(tmp_path, monkeypatch):
    from nodes.cli import build_parser
    from bus.security import IDENTITY_ENV, SECURE_DIR_ENV, LaunchBus, SecurityError
    from nodes.supervisor import ProcessSpec
    from secure_fixtures import make_certs

    monkeypatch.delenv(SECURE_DIR_ENV, raising=False)
    specs = [ProcessSpec("router", ["r"]), ProcessSpec("whill_emu", ["e"]),
             ProcessSpec("whill", ["w"], device="whill", variant="emulate")]
    certs = make_certs(tmp_path / "c", ("router", "whill", "launcher"))
    args = build_parser().parse_args(["launch", "--port", "7500", "--secure", str(certs)])
    with pytest.raises(SecurityError, match=r"no certificate for emu_whill; make them with .*make_certs.sh"):
        LaunchBus(args, specs, None)
    make_certs(certs, ("emu_whill",))
    bus = LaunchBus(args, specs, None)
    bus.apply(specs)
    assert {s.name: s.env[IDENTITY_ENV] for s in specs} == {"router": "router", "whill_emu": "emu_whill",
                                                           "whill": "whill"}
    assert "--no-sim" not in bus.router_args  # an emulated device is the simulated world's: its roles stay


def test_a_oneshot_step_holds_no_session_so_it_gets_no_identity(tmp_path, monkeypatch):
    """The process list's 'routes' step exports a file and exits: no role in the ACL, no certificate asked for, and
    its environment names no certificate folder (a session it opened by mistake would be refused by the router)."""
    from nodes.cli import build_parser
    from bus.security import IDENTITY_ENV, SECURE_DIR_ENV, LaunchBus
    from nodes.supervisor import ProcessSpec
    from secure_fixtures import make_certs

    assert "routes" in {p["name"] for p in read_processes()} and "routes" not in A.identities_of(read_processes())
    assert A.identities_of([{"name": "prep", "oneshot": True}]) == A.identities_of([])
    with pytest.raises(A.AclError, match="no grants"):  # a process that runs on needs its role, as before
        A.identities_of([{"name": "prep", "oneshot": False}])
    monkeypatch.delenv(SECURE_DIR_ENV, raising=False)
    certs = make_certs(tmp_path / "c", ("router", "actuator", "launcher"))  # none for "routes"
    args = build_parser().parse_args(["launch", "--port", "7500", "--secure", str(certs)])
    specs = [ProcessSpec("router", ["r"]), ProcessSpec("routes", ["x"], restart="never", oneshot=True),
             ProcessSpec("actuator", ["a"])]
    bus = LaunchBus(args, specs, None)
    bus.apply(specs)
    assert bus.identities == {"router": "router", "actuator": "actuator"}
    assert specs[1].env == {SECURE_DIR_ENV: ""} and specs[2].env[IDENTITY_ENV] == "actuator"
