"""Helpers of the secure-mode tests: certificates made by deploy/make_certs.sh into a temporary folder (never
committed), and sessions that connect with a given identity."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

# The roles of the tests' process lists, the people, and one name the router's ACL does not know.
NAMES = ("router", "whill", "gnss", "imu", "camera", "localization", "inference", "actuator", "safety", "monitor",
         "operator", "observer", "recorder", "launcher", "stranger")


def make_certs(folder: Path, names=NAMES, router_hosts: str = "") -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed (deploy/make_certs.sh needs it)")
    env = {**os.environ, "ROUTER_HOSTS": router_hosts, "PYTHON_BIN": sys.executable}
    r = subprocess.run(["bash", str(REPO / "deploy" / "make_certs.sh"), str(folder), *names], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return folder


def secure_session(folder: Path, identity: str | None, endpoint: str, timeout_s: float = 5.0):
    """A client session with ``identity``'s certificate; ``identity=None`` presents none."""
    from bus.session import BusArgs, open_session

    if identity is not None:
        return open_session(BusArgs(connect=[endpoint], secure_dir=str(folder), identity=identity,
                                    connect_timeout_s=timeout_s))
    import json

    import zenoh

    from bus.session import BusError, make_config

    conf = make_config(BusArgs(connect=[endpoint], connect_timeout_s=timeout_s))
    conf.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(folder / "ca.pem"),
                                                        "enable_mtls": True}))
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise BusError(str(e)) from None
