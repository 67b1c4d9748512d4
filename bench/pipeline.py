"""End-to-end latency of the running pipeline: camera capture stamp -> the actuator's drive command at the WHILL.

Starts the real multi-process pipeline with ``deepipc launch`` (router, the four mock devices, localization,
inference, actuator; the shipped checkpoint or, without one, an untrained lite model: timing does not depend on
the weights), subscribes to ``plan.prediction`` and ``control.cmd`` like the WHILL driver does, and for every
command that carries a new plan computes

* e2e      = arrival of the command here - capture stamp of the camera frame behind it (wall clock, one host);
* compute  = the inference node's own compute time for that plan (preprocessing + network + BEV + control);
* transport = e2e - compute: the camera's rendering, the bus hops and every wait between them, printed split into
  its parts: frame age when inference starts (rendering, the frame's encode, hop and decode; the inference node
  plans as a frame arrives, 4 Hz on average), plan -> command (the plan's hop: the actuator commands a new plan as
  it arrives), command transport.

    .venv/bin/python bench/pipeline.py [--seconds 40] [--backend fast] [--json]

With ``--json`` the last line is one JSON object: ``e2e_ms_median, e2e_ms_p99, transport_ms_median,
compute_ms_median`` and the parts.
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
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bus import keys as K  # noqa: E402
from bus.session import BusArgs, init_logging, open_session  # noqa: E402
from bus.codec import decode  # noqa: E402

PROCESSES = "router,whill,gnss,imu,camera,localization,inference,actuator"


def p99(v):
    return float(np.percentile(v, 99)) if v else float("nan")


def med(v):
    return float(statistics.median(v)) if v else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    ap.add_argument("--seconds", type=float, default=40.0, help="measuring time after the first plan (default 40)")
    ap.add_argument("--backend", default="fast")
    ap.add_argument("--checkpoint", default="", help="default: the shipped one, else an untrained lite model")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    run_dir = Path(os.environ.get("TMPDIR", "/tmp")) / "deepipc-bench-pipeline"
    launch = subprocess.Popen(
        [sys.executable, "-m", "nodes", "launch", "--only", PROCESSES, "--port", str(port), "--run-dir",
         str(run_dir), "--set", f"backend={args.backend}", "--set", f"checkpoint={args.checkpoint}"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    init_logging("error")
    session = open_session(BusArgs(connect=[endpoint], connect_timeout_s=60))
    q: queue.Queue = queue.Queue()

    def on(name):
        def cb(sample):
            att = sample.attachment
            q.put((name, time.time_ns(), sample.payload.to_bytes(), None if att is None else att.to_bytes()))
        return cb

    subs = [session.declare_subscriber(K.key("plan.prediction"), on("plan")),
            session.declare_subscriber(K.key("control.cmd"), on("cmd"))]
    plans: dict[int, dict] = {}  # plan seq -> what we know of it
    e2e, compute, frame_age, pickup, cmd_transport = [], [], [], [], []
    seen_plans = set()
    t_first = None
    t_give_up = time.monotonic() + 300  # startup: model export and warm-up can take a while
    try:
        while True:
            now = time.monotonic()
            if t_first is None and now > t_give_up:
                print("no plan reached the actuator within 300 s; see the logs in", run_dir, file=sys.stderr)
                return 1
            if t_first is not None and now - t_first > args.seconds:
                break
            try:
                name, recv_ns, payload, att = q.get(timeout=1.0)
            except queue.Empty:
                continue
            m = decode(payload, att)
            if name == "plan":
                plans[m.seq] = {"camera_ns": m["camera_stamp_ns"], "start_ns": m.stamp_ns,
                                "compute_ms": m["compute_ms"], "gen": m.gen}
                continue
            seq = m["plan_seq"]
            if seq < 0 or seq in seen_plans or seq not in plans:
                continue  # a stop command, or a plan already counted (the actuator repeats it at 20 Hz)
            seen_plans.add(seq)
            if t_first is None:
                t_first = time.monotonic()
                print("plans flowing; measuring", flush=True)
            p = plans[seq]
            e2e.append((recv_ns - p["camera_ns"]) / 1e6)
            compute.append(p["compute_ms"])
            frame_age.append((p["start_ns"] - p["camera_ns"]) / 1e6)
            pickup.append((m.stamp_ns - p["start_ns"]) / 1e6 - p["compute_ms"])
            cmd_transport.append((recv_ns - m.stamp_ns) / 1e6)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        launch.terminate()
        try:
            out, _ = launch.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            launch.kill()
            out = ""
    transport = [a - b for a, b in zip(e2e, compute)]
    res = {"e2e_ms_median": round(med(e2e), 2), "e2e_ms_p99": round(p99(e2e), 2),
           "transport_ms_median": round(med(transport), 2), "transport_ms_p99": round(p99(transport), 2),
           "compute_ms_median": round(med(compute), 2), "compute_ms_p99": round(p99(compute), 2),
           "frame_age_at_inference_ms_median": round(med(frame_age), 2),
           "plan_to_command_ms_median": round(med(pickup), 2),
           "command_transport_ms_median": round(med(cmd_transport), 3),
           "plans": len(e2e), "backend": args.backend}
    model = next((line.split("inference running", 1)[-1] for line in (out or "").splitlines()
                  if "UNTRAINED" in line), "")
    print(f"{len(e2e)} plans: camera capture -> WHILL command median {res['e2e_ms_median']} ms, "
          f"p99 {res['e2e_ms_p99']} ms")
    print(f"  compute (inference node) median {res['compute_ms_median']} ms, p99 {res['compute_ms_p99']} ms")
    print(f"  transport and waits median {res['transport_ms_median']} ms = frame age when inference starts "
          f"{res['frame_age_at_inference_ms_median']} ms (camera rendering and the frame's hop included) "
          f"+ plan -> command {res['plan_to_command_ms_median']} ms + command transport "
          f"{res['command_transport_ms_median']} ms")
    if model:
        print("  (an untrained model ran: timing only)")
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
