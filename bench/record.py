"""Recording bench: the full pipeline's keys at their table rates into ``deepipc record``, for M minutes.

Starts a router on a free loopback port, the recorder as its own process, and two publisher processes
(``tests/procs/rec_pub.py``): a "camera" one with 1280x720 RGBD frames (uint8 colour + float32 depth, ~6.5 MB) and
the ground-truth SegLabels at 10 Hz each, and a "sensors" one with every other recorded key at its table rate
(IMU 100 Hz, heading and true pose 50 Hz, WHILL state / commands 20 Hz, GNSS / route / actuator / safety 10 Hz,
prediction with 128x256 seg and BEV maps 4 Hz, seven node heartbeats 1 Hz). Frames are image-like (sky,
buildings, a road with lane marks, sensor noise; depth of a ground plane with noise), not random bytes.

It prints the recorder's own report (messages, bytes, drops and sequence gaps per key), its CPU (psutil: percent
of one core, all its threads), input and written MB/s, and what the publishers sent against what was recorded.
Closed parts of a split recording are deleted as it goes (a 10-minute run writes ~30 GB) unless ``--keep``.

    .venv/bin/python bench/record.py [--minutes 1] [--level 1] [--keep] [--out DIR] [--json]

With ``--json`` the last line is one JSON object: ``minutes, messages, drops, seq_gaps, mb_per_s, cpu_percent``
(+ ``written_mb_per_s, sent, missing, publisher_cpu_percent, router_cpu_percent, system_cpu_percent, level``).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
PY = sys.executable

from bus import keys as K  # noqa: E402
CAMERA_KEYS = "camera.rgbd,sim.labels"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    def __init__(self, name: str, argv: list[str], echo=None):
        self.name = name
        self.lines: list[str] = []
        self.q: queue.Queue = queue.Queue()
        self.echo = echo
        self.p = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                  start_new_session=True)
        self.ps = psutil.Process(self.p.pid)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for raw in iter(self.p.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            self.q.put(line)
            if self.echo is not None:
                self.echo(self, line)
        self.q.put(None)

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        rx, t_end = re.compile(pattern), time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                line = self.q.get(timeout=max(0.01, t_end - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                raise RuntimeError(f"{self.name} exited before /{pattern}/:\n" + "\n".join(self.lines[-20:]))
            m = rx.search(line)
            if m:
                return m
        raise RuntimeError(f"{self.name}: no /{pattern}/ within {timeout} s:\n" + "\n".join(self.lines[-20:]))

    def cpu_s(self) -> float:
        try:
            t = self.ps.cpu_times()
            return t.user + t.system
        except psutil.Error:
            return 0.0

    def signal(self, sig) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 10.0) -> None:
        if self.p.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.p.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--level", type=int, default=1, help="zstd level of the recorder (default 1)")
    ap.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    ap.add_argument("--chunk-size", type=float, default=4.0, help="recorder chunk size, MB")
    ap.add_argument("--split-size", type=float, default=1024.0, help="recorder split size, MB (default 1024)")
    ap.add_argument("--size", default="720x1280", help="camera frame HxW")
    ap.add_argument("--out", default=None, help="folder for the recording (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep every part of the recording")
    ap.add_argument("--no-shm", action="store_true", help="no shared memory between processes")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    out_dir = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="deepipc-bench-record-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    shm = ["--no-shm"] if a.no_shm else []
    procs: list[Proc] = []
    live = {"n": 0}

    def echo_rec(p: Proc, line: str) -> None:
        if line.startswith("rec "):
            live["n"] += 1
            if live["n"] % 10 == 0 and not a.json:
                print(line, flush=True)

    try:
        router = Proc("router", [PY, "-m", "nodes", "router", "-l", ep, "--log-level", "WARNING", *shm])
        procs.append(router)
        router.wait_for(r"^READY router", 30)
        rec = Proc("recorder", [PY, "-m", "nodes.recorder", "-e", ep, "-o", str(out_dir / "bench.mcap"), "--json",
                                "--level", str(a.level), "--compression", a.compression, "--chunk-size",
                                str(a.chunk_size), "--split-size", str(a.split_size), *shm], echo=echo_rec)
        procs.append(rec)
        rec.wait_for(r"^READY recorder", 30)
        others = ",".join(s.name for s in K.recorded() if s.name not in CAMERA_KEYS.split(","))
        pubs = [Proc("camera", [PY, "tests/procs/rec_pub.py", "-e", ep, "--keys", CAMERA_KEYS, "--size", a.size,
                                "--wait-match", "20", "--source", "camera", *shm]),
                Proc("sensors", [PY, "tests/procs/rec_pub.py", "-e", ep, "--keys", others, "--wait-match", "20",
                                 "--source", "sensors", *shm])]
        procs.extend(pubs)
        for p in pubs:
            p.wait_for(r"^READY recpub", 60)
        psutil.cpu_percent(None)
        t0 = time.monotonic()
        cpu0 = {p.name: p.cpu_s() for p in procs}
        if not a.json:
            print(f"recording for {a.minutes:g} min into {out_dir} (level {a.level}, chunk {a.chunk_size:g} MB)",
                  flush=True)
        t_end = t0 + a.minutes * 60
        while time.monotonic() < t_end:
            time.sleep(min(2.0, max(0.0, t_end - time.monotonic())))
            if not a.keep:  # closed parts: every part but the newest
                parts = sorted(out_dir.glob("bench_*.mcap"))
                for p in parts[:-1]:
                    p.unlink(missing_ok=True)
            for p in procs:
                if p.p.poll() is not None:
                    raise RuntimeError(f"{p.name} exited ({p.p.returncode}):\n" + "\n".join(p.lines[-20:]))
        wall = time.monotonic() - t0
        cpu1 = {p.name: p.cpu_s() for p in procs}
        system_cpu = psutil.cpu_percent(None)
        sent: dict[str, int] = {}
        for p in pubs:
            p.signal(signal.SIGTERM)
        for p in pubs:
            sent.update(json.loads(p.wait_for(r"^SENT (.*)", 30).group(1)))
        total_sent = sum(sent.values())
        try:  # let the recorder take in what is still in flight
            rec.wait_for(rf"\| {total_sent} msgs", 30)
        except RuntimeError:
            pass
        rec.signal(signal.SIGINT)
        rec.p.wait(120)
        time.sleep(0.2)
        report = json.loads(rec.lines[-1])
    finally:
        for p in reversed(procs):
            p.stop()
    # The last part is a complete MCAP file (summary, statistics, the recorder's final summary record).
    last_part_ok = False
    try:
        from mcap.reader import make_reader

        with open(report["files"][-1], "rb") as f:
            r = make_reader(f)
            st = r.get_summary().statistics
            final = [m for m in r.iter_metadata() if m.name == "deepipc.summary"]
            last_part_ok = st.message_count > 0 and bool(final) and final[-1].metadata.get("final") == "true"
    except Exception as e:
        print(f"last part unreadable: {e}", flush=True)
    table = [ln for ln in rec.lines if not ln.startswith(("rec ", "READY", "{"))]
    recorded = report["messages"]
    cpu = lambda n: round(100 * (cpu1[n] - cpu0[n]) / wall, 1)  # noqa: E731
    res = {
        "minutes": round(wall / 60, 3), "messages": recorded, "drops": report["drops"],
        "seq_gaps": report["seq_gaps"], "mb_per_s": round(report["bytes"] / report["duration_s"] / 1e6, 1),
        "cpu_percent": cpu("recorder"),
        "written_mb_per_s": round(report["written_bytes"] / report["duration_s"] / 1e6, 1),
        "compression_ratio": round(report["bytes"] / max(1, report["written_bytes"]), 2),
        "sent": total_sent, "missing": total_sent - recorded,
        "queue_peak_mb": round(report["queue_peak_bytes"] / 1e6, 1),
        "publisher_cpu_percent": {p.name: cpu(p.name) for p in pubs}, "router_cpu_percent": cpu("router"),
        "system_cpu_percent": system_cpu, "cores": psutil.cpu_count(), "level": a.level, "compression": a.compression,
        "frame": a.size, "files": len(report["files"]), "last_part_ok": last_part_ok,
    }
    if not a.keep:
        if a.out is None:
            shutil.rmtree(out_dir, ignore_errors=True)
        else:
            for p in out_dir.glob("bench_*.mcap"):
                p.unlink(missing_ok=True)
    print("\n".join(table), flush=True)
    print(f"recorder: {recorded} messages ({total_sent} sent, {res['missing']} missing), drops {res['drops']}, "
          f"sequence gaps {res['seq_gaps']}, {res['mb_per_s']} MB/s in"
          + f", {res['written_mb_per_s']} MB/s written (x{res['compression_ratio']})"
          + f", CPU {res['cpu_percent']}% of one core; publishers {res['publisher_cpu_percent']}, router "
            f"{res['router_cpu_percent']}%, whole machine {system_cpu}% of {res['cores']} cores", flush=True)
    if a.json:
        print(json.dumps(res), flush=True)
    return 0 if res["drops"] == 0 and res["seq_gaps"] == 0 and res["missing"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
