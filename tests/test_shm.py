"""Shared-memory publishing (bus/shm.py): one provider per process, reused for every large payload; small
payloads, a full pool and a process without shared memory put the payload as it is."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh

from bus import messages as M
from bus.codec import decode, encode
from bus.core import Core, Out
from bus.shell import NodeShell
from bus.shm import SHM_MIN_BYTES, SharedPayloads

MIB = 1 << 20


def _payload(n: int, seed: int = 0) -> bytearray:
    return bytearray(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes())


def test_one_provider_serves_every_large_payload():
    sp = SharedPayloads(pool_bytes=4 * MIB)
    provider = None
    for k in range(20):  # 20 x 1 MiB through a 4 MiB pool: each buffer goes back when its sample is dropped
        p = _payload(MIB, seed=k)
        z = sp.wrap(p)
        assert isinstance(z, zenoh.ZBytes) and z.as_shm() is not None and z.to_bytes() == bytes(p)
        provider = provider or sp._provider
        assert sp._provider is provider
        del z
    assert sp.providers_made == 1 and sp.shared == 20 and sp.fallbacks == 0


def test_small_payloads_pass_untouched_and_make_no_provider():
    sp = SharedPayloads()
    p = bytes(SHM_MIN_BYTES - 1)
    assert sp.wrap(p) is p
    assert sp.providers_made == 0 and sp.shared == 0


def test_a_full_pool_puts_the_payload_as_it_is_instead_of_blocking():
    sp = SharedPayloads(pool_bytes=4 * MIB)
    held = []  # buffers that subscribers still hold: the pool fills (its chunk sizes are Zenoh's to choose)
    while not held or isinstance(held[-1], zenoh.ZBytes):
        assert len(held) < 8, "a 4 MiB pool took more than seven 1 MiB payloads"
        held.append(sp.wrap(_payload(MIB, seed=len(held))))
    assert sp.fallbacks == 1 and sp.shared == len(held) - 1 >= 1
    assert isinstance(held[-1], bytearray) and bytes(held[-1]) == bytes(_payload(MIB, seed=len(held) - 1))
    too_big = _payload(5 * MIB)
    assert sp.wrap(too_big) is too_big and sp.fallbacks == 2
    held.clear()
    assert isinstance(sp.wrap(_payload(MIB)), zenoh.ZBytes)  # released buffers are collected and reused
    assert sp.providers_made == 1


def test_without_shared_memory_nothing_is_wrapped():
    sp = SharedPayloads(enabled=False)
    p = _payload(MIB)
    assert sp.wrap(p) is p and sp.providers_made == 0


def test_a_pool_or_threshold_that_is_not_positive_is_refused():
    with pytest.raises(ValueError, match="must be positive"):
        SharedPayloads(pool_bytes=0)
    with pytest.raises(ValueError, match="must be positive"):
        SharedPayloads(min_bytes=-1)


class Session:
    def __init__(self):
        self.sent: list = []

    def liveliness(self):
        return self

    def declare_token(self, key):
        return self

    def undeclare(self):
        pass

    def declare_publisher(self, key, **_):
        session = self

        class Publisher:
            def put(self, payload, attachment=None):
                session.sent.append((key, payload, attachment))

            def undeclare(self):
                pass

        return Publisher()

    def declare_subscriber(self, key, cb):
        return self


class Camera(Core):
    name = "camera"
    outputs = ("camera.rgbd",)
    rate_hz = 0.0

    def step(self, inp, now_ns):
        f, a = M.example("RGBD", height=64, width=96)
        return [Out("camera.rgbd", f, a)]


def test_the_shell_makes_the_provider_at_start_and_puts_frames_through_it():
    session = Session()
    shell = NodeShell(Camera(), session, gen=7)
    shell.start()
    try:
        assert shell.payloads.providers_made == 1  # before the first frame, not on it
        for k in range(3):
            assert shell._step(k)
        frames = [(p, att) for key, p, att in session.sent if key.endswith("sensor/camera/rgbd")]
        assert len(frames) == 3 and all(isinstance(p, zenoh.ZBytes) and p.as_shm() is not None for p, _ in frames)
        m = decode(frames[-1][0].to_bytes(), frames[-1][1])
        assert m.seq == 2 and m["rgb"].shape == (64, 96, 3)
        assert shell.payloads.providers_made == 1 and shell.payloads.shared == 3
        shell.publish_status()
        status = decode(next(p for key, p, _ in reversed(session.sent) if "status" in key))
        assert "shm_fallbacks" not in status["counters"]
        shell.payloads.fallbacks = 2
        shell.publish_status()
        status = decode(next(p for key, p, _ in reversed(session.sent) if "status" in key))
        assert status["counters"]["shm_fallbacks"] == 2
    finally:
        shell.close()


def test_a_shell_without_shared_memory_puts_plain_bytes():
    session = Session()
    shell = NodeShell(Camera(), session, gen=7, shm=False)
    shell.start()
    try:
        assert shell._step(0)
        (p, att), = [(p, att) for key, p, att in session.sent if key.endswith("sensor/camera/rgbd")]
        assert isinstance(p, bytes) and shell.payloads.providers_made == 0
        np.testing.assert_array_equal(decode(p, att)["rgb"], M.example("RGBD", height=64, width=96)[1]["rgb"])
    finally:
        shell.close()
