"""A recording replayed standing in for the devices drives the live inference node."""

from __future__ import annotations

import queue
import sys
import time

import pytest

from deepipc.route import GeoRoute
from drivers_mock.sim import build_sim
from drivers_mock.world import world_for_seed
from bus import keys as K
from bus.codec import decode
from nodes.localization import LocalizationCore
from bus.lockstep import Lockstep
from bus.mcap_io import McapWriter, RecordingWriter
from units import NS as S

T0 = 1_750_000_000 * S


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """3 s of the four mocks and localization in lockstep, written as a live recorder would (vehicle whill0)."""
    path = tmp_path_factory.mktemp("rec") / "drive.mcap"
    world = world_for_seed()
    name = world.route_names("test")[0]
    sim = build_sim(world, route=name, run_seed=0)
    ls = Lockstep(wall_offset_ns=T0, vehicle=K.DEFAULT_VEHICLE)
    for c in sim.cores:
        ls.add(c)
    ls.add(LocalizationCore(GeoRoute(name, sim.route.latlon)))
    w = McapWriter(path)
    rw = RecordingWriter(w)
    ls.tap(lambda m, t: rw.write(m.key, m.payload, m.attachment, T0 + t))
    ls.run_for(3.0)
    w.close()
    return path


def test_stand_in_replay_feeds_the_live_inference_node(children, router, session, recording):
    inf = children([sys.executable, "-m", "nodes.inference", "--untrained", "tiny", "--backend", "eager",
                    "-e", router.endpoint])
    inf.wait_for(r"^READY inference", timeout=120)
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(K.key("plan.prediction"),
                                     lambda s: q.put((time.time_ns(), s.payload.to_bytes(),
                                                      None if s.attachment is None else s.attachment.to_bytes())))
    rep = children([sys.executable, "-m", "nodes", "replay", str(recording), "--stand-in", "camera,whill,route.local",
                    "-e", router.endpoint])
    recv_ns, payload, att = q.get(timeout=60)
    plan = decode(payload, att, expect=("Prediction", 1))
    assert plan.valid and plan.source == "inference"
    # the replayed frames carry capture stamps shifted to now, so the plan is fresh for the actuator
    assert 0 <= (recv_ns - plan["camera_stamp_ns"]) / 1e9 < 2.0
    assert rep.popen.wait(60) == 0
    sub.undeclare()
