"""Writes the process-replay input log ``drive.mcap`` (deterministic: same bytes on every run).

A scripted 6 s drive in the recorder's format (``bus.mcap_io.RecordingWriter``), with the things a replay test
should see: control.cmd at 20 Hz (steering sine, throttle ramp) with a 0.6 s dropout (the command goes stale) and
one malformed sample; gnss.fix at 10 Hz moving north-east; imu.heading at 50 Hz turning slowly, with a burst of
invalid readings; receive jitter of a few ms.

    .venv/bin/python tests/data/process_replay/make_logs.py [OUT_DIR]   # then: python -m study.process_replay --update
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

from bus import keys as K  # noqa: E402
from bus.codec import encode  # noqa: E402
from bus.mcap_io import McapWriter, RecordingWriter  # noqa: E402
from units import NS  # noqa: E402

T0 = 1_700_000_000 * NS
VEH = "whill0"
DURATION_S = 6.0


def events():
    rng = np.random.default_rng(6)
    out = []  # (log_ns, key name, payload, attachment)

    def add(name, t_s, fields, seq, valid=True):
        log_ns = T0 + int(t_s * NS) + int(rng.integers(0, 3_000_000))
        s = K.spec(name)
        payload, att = encode(s.msg_type, fields, seq=seq, stamp_ns=log_ns - 4_000_000, source=name.split(".")[0],
                              gen=42, valid=valid)
        out.append((log_ns, name, payload, att))

    seq = 0
    for i in range(int(DURATION_S * 20)):
        t = i / 20
        if 2.0 <= t < 2.6:
            continue  # dropout: the actuator stopped publishing
        add("control.cmd", t, {"steering": round(0.6 * math.sin(t), 6), "throttle": round(min(1.0, t / 4), 6),
                               "plan_seq": i // 5}, seq)
        seq += 1
    out.append((T0 + int(4.01 * NS), "control.cmd", b"\x93\x01\x02", None))  # malformed: rejected, counted
    for i in range(int(DURATION_S * 10)):
        t = i / 10
        add("gnss.fix", t, {"lat_deg": 35.0 + 2e-6 * i, "lon_deg": 139.0 + 1.5e-6 * i, "alt_m": 40.0,
                            "fix_quality": 4, "rtk": "fixed", "h_acc_m": 0.02, "v_acc_m": 0.04, "num_sv": 20}, i)
    for i in range(int(DURATION_S * 50)):
        t = i / 50
        bearing = math.remainder(0.3 + 0.2 * t, 2 * math.pi)
        add("imu.heading", t, {"bearing_rad": bearing, "yaw_rate_radps": -0.2, "std_rad": 0.01,
                               "mag_ok": True}, i, valid=not (3.0 <= t < 3.5))
    out.sort(key=lambda e: e[0])
    return out


def main() -> int:
    path = (Path(sys.argv[1]) if len(sys.argv) > 1 else HERE) / "drive.mcap"
    w = McapWriter(path, level=3, chunk_bytes=64 * 1024, chunk_seconds=1.0, library="deepipc-test-generator")
    rw = RecordingWriter(w)
    w.add_metadata("deepipc.run", {"generator": "tests/data/process_replay/make_logs.py", "vehicle": VEH,
                                   "duration_s": DURATION_S})
    for log_ns, name, payload, att in events():
        rw.write(K.key(name, VEH), payload, att, log_ns)
    w.close()
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
