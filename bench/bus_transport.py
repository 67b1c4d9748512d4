"""Bus latency between two OS processes through the router: a small message and a 1280x720 RGBD frame,
with and without shared memory, against raw Zenoh carrying the same bytes through the same router in the same
run (and a raw local copy of the frame).

The project's latency is end to end as a node sees it: from before ``encode`` in the publisher process to after
``decode`` (validation included) in the subscriber process, on the shared monotonic clock; the publisher puts
as ``bus.shell.NodeShell`` does (``bus.shm.SharedPayloads``), the subscriber copies the sample out as its
callback does. Raw Zenoh is
zenoh-python's own put-to-callback of a payload of the same size, already built: the publisher puts it (with
shared memory: into a buffer of one provider made before the first put, as Zenoh's examples do), the callback
takes the bytes (``to_bytes``: zenoh-python 1.10 gives a Python consumer no other access to a payload) and reads
the stamp from an 8-byte attachment. The ratios ``frame_shm_ratio``, ``frame_ratio`` and ``small_ratio`` are the
project's medians over raw's.

    .venv/bin/python bench/bus_transport.py [--small N] [--frames N] [--json]

With ``--json`` the last line is one JSON object: ``small_ms_median, small_ms_p99, frame_ms_median, frame_ms_p99,
frame_shm_ms_median`` (+ p99, copy baseline), ``raw_small_ms_median, raw_frame_ms_median,
raw_frame_shm_ms_median`` (+ p99), the three ratios and ``cpu`` (the CPU's model name).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
import zenoh.shm

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bus.session import BusArgs, init_logging, open_session  # noqa: E402
from bus.codec import decode, encode  # noqa: E402
from bus.messages import example  # noqa: E402
from bus.shm import SharedPayloads  # noqa: E402
from bus.session import SHM_POOL_BYTES  # noqa: E402
from study.compare import cpu_model  # noqa: E402
from units import NS  # noqa: E402

KEY = "bench/bus/{kind}"


def _frame() -> tuple[dict, dict]:
    rng = np.random.default_rng(0)
    f, _ = example("RGBD")
    f.update(width=1280, height=720)
    return f, {"rgb": rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8),
               "depth": (rng.random((720, 1280), dtype=np.float32) * 40)}


def _payload_size(kind: str) -> int:
    """The payload size of the project's message of ``kind``, which raw Zenoh carries as plain bytes."""
    if kind == "frame":
        (f, a), t = _frame(), "RGBD"
    else:
        (f, a), t = example("DriveCommand"), "DriveCommand"
    return len(encode(t, f, a, seq=0, stamp_ns=0, source="bench", gen=1)[0])


def raw_publisher(pub, kind: str, n: int, hz: float, shm: bool) -> None:
    """Raw Zenoh: the same number of bytes, built before the clock starts; the stamp rides in the attachment."""
    size = _payload_size(kind)
    payload = np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8).tobytes()
    provider = zenoh.shm.ShmProvider.default_backend(SHM_POOL_BYTES) if shm else None
    policy = zenoh.shm.BlockOn(zenoh.shm.GarbageCollect()) if shm else None
    period = 1.0 / hz
    for _ in range(n):
        t0 = time.monotonic_ns()
        if provider is not None:
            buf = provider.alloc(size, policy)
            buf[0:size] = payload
            pub.put(zenoh.ZBytes(buf), attachment=t0.to_bytes(8, "little"))
        else:
            pub.put(payload, attachment=t0.to_bytes(8, "little"))
        time.sleep(max(0.0, period - (time.monotonic_ns() - t0) / NS))


def publisher(args) -> int:
    init_logging("error")
    s = open_session(BusArgs(connect=[args.endpoint], shm=args.shm == "on"))
    pub = s.declare_publisher(KEY.format(kind=args.kind))
    # Start only when the subscriber is matched, so no message is lost to discovery.
    t_end = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < t_end:
        time.sleep(0.01)
    if args.kind.startswith("raw_"):
        raw_publisher(pub, args.kind[4:], args.n, args.hz, args.shm == "on")
        pub.undeclare()
        s.close()
        return 0
    if args.kind == "small":
        fields, arrays, t = example("DriveCommand")[0], None, "DriveCommand"
    else:
        (fields, arrays), t = _frame(), "RGBD"
    # As bus.shell.NodeShell publishes: a large payload through the process's one shared-memory provider.
    payloads = SharedPayloads(enabled=args.shm == "on")
    payloads.prepare()
    period = 1.0 / args.hz
    for i in range(args.n):
        t0 = time.monotonic_ns()
        payload, att = encode(t, fields, arrays, seq=i, stamp_ns=t0, source="bench", gen=1)
        pub.put(payloads.wrap(payload), attachment=att)
        time.sleep(max(0.0, period - (time.monotonic_ns() - t0) / NS))
    pub.undeclare()
    s.close()
    return 0


def measure(endpoint: str, kind: str, n: int, hz: float, shm: bool, warmup: int = 5) -> list[float]:
    s = open_session(BusArgs(connect=[endpoint], shm=shm))
    q: queue.Queue = queue.Queue()

    def cb(sample):
        att = sample.attachment
        m = decode(sample.payload.to_bytes(), None if att is None else att.to_bytes())
        q.put((time.monotonic_ns() - m.stamp_ns) / 1e6)

    def raw_cb(sample):
        sample.payload.to_bytes()
        q.put((time.monotonic_ns() - int.from_bytes(sample.attachment.to_bytes(), "little")) / 1e6)

    sub = s.declare_subscriber(KEY.format(kind=kind), raw_cb if kind.startswith("raw_") else cb)
    child = subprocess.Popen([sys.executable, __file__, "--role", "pub", "--endpoint", endpoint, "--kind", kind,
                              "--n", str(n + warmup), "--hz", str(hz), "--shm", "on" if shm else "off"])
    out = []
    try:
        for _ in range(n + warmup):
            out.append(q.get(timeout=30))
    except queue.Empty:
        pass
    child.wait(30)
    sub.undeclare()
    s.close()
    return out[warmup:]


def copy_ms(repeats: int = 30) -> float:
    _, arrays = _frame()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for a in arrays.values():
            a.copy()
        times.append((time.perf_counter_ns() - t0) / 1e6)
    return statistics.median(times)


def p99(v: list[float]) -> float:
    return float(np.percentile(v, 99))


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    ap.add_argument("--role", default="bench", choices=("bench", "pub"))
    ap.add_argument("--endpoint")
    ap.add_argument("--kind", default="small")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--hz", type=float, default=100.0)
    ap.add_argument("--shm", default="on")
    ap.add_argument("--small", type=int, default=300, help="small messages to time (default 300)")
    ap.add_argument("--frames", type=int, default=60, help="frames to time per mode (default 60)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.role == "pub":
        return publisher(args)
    init_logging("error")
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "nodes", "router", "-l", endpoint, "--log-level", "WARNING"],
                              cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        if not router.stdout.readline().startswith("READY"):
            print("router did not start", file=sys.stderr)
            return 1
        # Project and raw alternate, so that a change in the machine's load falls on both alike.
        small = measure(endpoint, "small", args.small, 200.0, shm=True)
        raw_small = measure(endpoint, "raw_small", args.small, 200.0, shm=True)
        frame = measure(endpoint, "frame", args.frames, 15.0, shm=False)
        raw_frame = measure(endpoint, "raw_frame", args.frames, 15.0, shm=False)
        frame_shm = measure(endpoint, "frame", args.frames, 15.0, shm=True)
        raw_frame_shm = measure(endpoint, "raw_frame", args.frames, 15.0, shm=True)
    finally:
        router.terminate()
        router.wait(10)
    base = copy_ms()
    res = {
        "small_ms_median": round(statistics.median(small), 3), "small_ms_p99": round(p99(small), 3),
        "frame_ms_median": round(statistics.median(frame), 3), "frame_ms_p99": round(p99(frame), 3),
        "frame_shm_ms_median": round(statistics.median(frame_shm), 3), "frame_shm_ms_p99": round(p99(frame_shm), 3),
        "frame_copy_ms_median": round(base, 3),
        "frame_vs_copy": round(statistics.median(frame) / base, 2),
        "frame_shm_vs_copy": round(statistics.median(frame_shm) / base, 2),
        "raw_small_ms_median": round(statistics.median(raw_small), 3), "raw_small_ms_p99": round(p99(raw_small), 3),
        "raw_frame_ms_median": round(statistics.median(raw_frame), 3), "raw_frame_ms_p99": round(p99(raw_frame), 3),
        "raw_frame_shm_ms_median": round(statistics.median(raw_frame_shm), 3),
        "raw_frame_shm_ms_p99": round(p99(raw_frame_shm), 3),
        "small_ratio": round(statistics.median(small) / statistics.median(raw_small), 2),
        "frame_ratio": round(statistics.median(frame) / statistics.median(raw_frame), 2),
        "frame_shm_ratio": round(statistics.median(frame_shm) / statistics.median(raw_frame_shm), 2),
        "n_small": len(small), "n_frame": len(frame), "n_frame_shm": len(frame_shm),
        "cpus": os.cpu_count(), "cpu": cpu_model(),
    }
    print(f"small message (DriveCommand): median {res['small_ms_median']} ms, p99 {res['small_ms_p99']} ms "
          f"({len(small)} messages)")
    print(f"RGBD 1280x720 frame, no shm: median {res['frame_ms_median']} ms, p99 {res['frame_ms_p99']} ms")
    print(f"RGBD 1280x720 frame, shm:    median {res['frame_shm_ms_median']} ms, p99 {res['frame_shm_ms_p99']} ms")
    print(f"raw local copy of the frame arrays: {res['frame_copy_ms_median']} ms; ratios no-shm "
          f"{res['frame_vs_copy']}x, shm {res['frame_shm_vs_copy']}x")
    print(f"raw Zenoh, same bytes: small {res['raw_small_ms_median']} ms, frame no shm {res['raw_frame_ms_median']} "
          f"ms, frame shm {res['raw_frame_shm_ms_median']} ms; ratios small {res['small_ratio']}x, frame no shm "
          f"{res['frame_ratio']}x, frame shm {res['frame_shm_ratio']}x ({res['cpu']}, {res['cpus']} CPUs)")
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
