"""kill -9 during a drive: the vehicle stops, the launcher restarts the process, and DeepIPC drives again within
3 s, with no human in the loop.

One launch of the real process list (``deploy/processes.toml``, DeepIPC driving test_01 with the shipped
checkpoint), then each process in turn is killed with SIGKILL while the WHILL is driving on DeepIPC's commands
(``bench/kill_recovery.py``'s harness watches ``whill.state`` and ``control.cmd`` like the WHILL driver does).
Every node the vehicle needs hands over to its warm standby (``bus/standby.py``) instead of reloading a model,
SciPy or the world; the router (every link at once) restarts cold. The default run kills each of them; the two
that only watch (the simulated safety driver, the monitor) are ``slow``
(``deploy/test.sh -m slow tests/test_kill_recovery.py``).
"""

from __future__ import annotations

import importlib.util
import sys

import pytest

from conftest import REPO

RECOVERY_LIMIT_S = 3.0  # the requirement: driving again in under 3 s after any single process dies
DEFAULT = ("inference", "imu", "camera", "localization", "gnss", "whill", "actuator", "router")
SLOW = ("safety", "monitor")
# Processes with a warm standby: the standby can take over within the staleness budgets of their outputs, so the
# vehicle may not have had to stop.
STANDBY = ("inference", "imu", "camera", "localization", "gnss", "whill", "actuator")


def _harness():
    spec = importlib.util.spec_from_file_location("kill_recovery", REPO / "bench" / "kill_recovery.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["kill_recovery"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def drill(tmp_path_factory):
    kr = _harness()
    # no rate watching: a test subscriber of camera.rgbd would be one more consumer of 6.5 MB frames at 10 Hz
    d = kr.KillDrill(tmp_path_factory.mktemp("kill-runs"), settle_s=1.0, rate_keys=())
    try:
        d.connect(timeout_s=60)
        # first start: the launcher starts ten processes one after the other (and exports the model when
        # the cache is cold); the deadline is for that, not for a recovery
        assert d.wait_driving(240) is not None, f"DeepIPC never started driving; logs in {d.root}"
        yield d
    finally:
        d.close()


def test_the_list_is_the_one_killed(tmp_path):
    """Every process of deploy/processes.toml that runs with DeepIPC driving is covered by a test below (a oneshot
    step has ended before the drive: nothing to kill)."""
    from nodes.supervisor import load_process_list

    names = {s.name for s in load_process_list(REPO / "deploy" / "processes.toml", profile="deepipc",
                                               run_dir=tmp_path) if not s.oneshot}
    assert names == set(DEFAULT) | set(SLOW) == set(_harness().PROCESSES)


@pytest.mark.timeout(400)
@pytest.mark.parametrize("name", [*DEFAULT, *(pytest.param(n, marks=pytest.mark.slow) for n in SLOW)])
def test_kill_9_then_driving_again_within_3_s(drill, name):
    # during a steady drive: 3 s of driving first (the pipeline's own start-up, the previous recovery and the
    # monitor's first pictures are over), as a process dies on a vehicle
    assert drill.wait_driving(60, settle_ns=3_000_000_000) is not None, \
        f"not driving before killing {name}; logs in {drill.root}"
    k = drill.kill(name, timeout_s=20)
    assert k.restart_pid is not None and k.restart_pid != k.pid, f"{name} was not restarted: {k}"
    assert k.driving_s is not None, f"{name}: not driving 20 s after kill -9; logs in {drill.root}"
    if name in STANDBY:  # the drill killed it once its standby was ready: the standby took over, not a cold start
        assert k.standby, f"{name} restarted cold, not from its standby; logs in {drill.root}"
    if name not in ("monitor", "safety", *STANDBY):  # the vehicle needs every other one: it must have stopped
        assert k.stop_s is not None and k.stop_s < k.driving_s, k
    assert k.driving_s < RECOVERY_LIMIT_S, f"{name}: driving again {k.driving_s:.2f} s after kill -9; " \
                                           f"logs in {drill.root}"
