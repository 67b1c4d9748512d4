"""Replay: channel selection and key mapping, timing on a simulated clock, and live runs: counts and inter-message
timing reproduced, stand-in under the live prefix consumed by a live node (the toy plant applies replayed
commands), and the prefix keeping replayed data away from live consumers."""

from __future__ import annotations

import json
import queue
import signal
import statistics
import sys
import time

import numpy as np
import pytest

from conftest import PROCS, WakeProbe
from bus import keys as K
from bus.codec import decode, encode
from bus.mcap_io import McapWriter, RecordingWriter, iter_file, list_channels
from bus.messages import example
from nodes.replay import REPLAY_PREFIX, Replayer, plan_routes, rewrite
from units import NS

VEH = K.DEFAULT_VEHICLE
T0 = 1_800_000_000 * NS
RATES = {"gnss.fix": 10, "imu.raw": 100, "camera.rgbd": 10, "control.cmd": 20}


def _fields(name):
    s = K.spec(name)
    f, a = example(s.msg_type, height=12, width=16)
    return s, f, a


def write_log(path, duration_s=2.0, names=RATES, jitter_ms=3.0, seed=0, status_nodes=("a", "b")):
    """A synthetic recording with known log times (jittered around the nominal rates). Returns
    {key: [(log_ns, payload, attachment), ...]}."""
    rng = np.random.default_rng(seed)
    w = McapWriter(path, chunk_bytes=16 * 1024)
    rw = RecordingWriter(w)
    events = []
    for name, hz in names.items():
        s, f, a = _fields(name)
        for i in range(int(duration_s * hz)):
            t = T0 + int(i * NS / hz + rng.uniform(0, jitter_ms) * 1e6)
            p, att = encode(s.msg_type, f, a, seq=i, stamp_ns=t - 2_000_000, source=name, gen=7)
            events.append((t, K.key(name, VEH), bytes(p), att))
    for node in status_nodes:
        f = dict(example("NodeStatus")[0], node=node)
        p, _ = encode("NodeStatus", f, seq=0, stamp_ns=T0, source=node, gen=7)
        events.append((T0 + 1000, K.key("node.status", VEH, node=node), p, None))
    events.sort(key=lambda e: e[0])
    out: dict[str, list] = {}
    for t, key, p, att in events:
        rw.write(key, p, att, t)
        out.setdefault(key, []).append((t, p, att))
    rw.write_stats(events[-1][0], {"messages": len(events)})
    w.close()
    return out


# -- selection and mapping (no bus) ------------------------------------------------------------------------------
def test_routes_prefix_keys_exclude_and_stand_in(tmp_path):
    path = tmp_path / "r.mcap"
    write_log(path, duration_s=0.2)
    channels, _ = list_channels(path)

    def plan(**kw):
        return {r.topic: r for r in plan_routes(channels, **kw).values()}

    every = plan()
    assert set(every) == {K.key(n, VEH) for n in RATES} | {K.key("node.status", VEH, node=n) for n in "ab"}
    for topic, r in every.items():  # the recorder's JSON stats channel is never played
        assert r.out_key == "replay/" + topic and not r.stand_in and (r.gen, r.stamps) == ("keep", "keep")
    assert set(plan(keys=["gnss.fix,imu"])) == {K.key("gnss.fix", VEH), K.key("imu.raw", VEH)}
    assert set(plan(keys=["ipc/v1/*/sensor/**"])) == {K.key(n, VEH) for n in ("gnss.fix", "imu.raw", "camera.rgbd")}
    assert not any("/node/" in t for t in plan(exclude=["node.status"]))
    assert set(plan(keys=["node.status"])) == {K.key("node.status", VEH, node=n) for n in "ab"}
    # Stand-in: only the stand-in keys, under the live prefix, with a new generation and shifted stamps.
    s = plan(stand_in=["camera"])
    assert list(s) == [K.key("camera.rgbd", VEH)]
    r = s[K.key("camera.rgbd", VEH)]
    assert r.out_key == K.key("camera.rgbd", VEH) and r.stand_in and (r.gen, r.stamps) == ("new", "shift")
    s = plan(stand_in=["control.cmd"], keys=["control.cmd", "gnss.fix"], gen="keep")
    assert s[K.key("control.cmd", VEH)].out_key == K.key("control.cmd", VEH)
    assert s[K.key("gnss.fix", VEH)].out_key == "replay/" + K.key("gnss.fix", VEH)
    assert s[K.key("control.cmd", VEH)].gen == "keep"
    assert plan(prefix="other/p", keys=["gnss.fix"])[K.key("gnss.fix", VEH)].out_key == \
        f"other/p/{VEH}/sensor/gnss/fix"
    with pytest.raises(ValueError, match="neither a key-table name"):
        plan(keys=["nonsense"])


def test_rewrite_replaces_generation_and_shifts_stamps():
    p, a = encode("DriveCommand", example("DriveCommand")[0], seq=4, stamp_ns=1000, source="x", gen=7)
    p2, a2 = rewrite(p, a, gen=99, stamp_shift_ns=500)
    m = decode(p2, a2)
    assert (m.gen, m.stamp_ns, m.seq, m.source) == (99, 1500, 4, "x")
    s, f, arr = _fields("camera.rgbd")
    p, a = encode("RGBD", f, arr, seq=1, stamp_ns=10, source="c", gen=1)
    p2, a2 = rewrite(bytes(p), a, gen=5, stamp_shift_ns=0)
    assert p2 == bytes(p) and decode(p2, a2).gen == 5  # the raw array payload is untouched
    assert rewrite(b"junk", None, gen=1, stamp_shift_ns=0) == (b"junk", None)


class FakeClock:
    def __init__(self):
        self.t = 5 * NS

    def mono(self):
        return self.t

    def sleep(self, s):
        self.t += int(round(s * NS))


def _play(path, **kw):
    channels, _ = list_channels(path)
    routes = plan_routes(channels)
    clk = FakeClock()
    got = []
    summ = Replayer([path], [routes], sleep=clk.sleep, mono=clk.mono, **kw).run(
        lambda r, p, a: got.append((clk.t, r.topic, p, a)))
    return got, summ, clk


def test_timing_on_a_simulated_clock(tmp_path):
    path = tmp_path / "t.mcap"
    rec = write_log(path, duration_s=1.0)
    got, summ, _ = _play(path)
    allmsgs = sorted((t, k, p, a) for k, v in rec.items() for t, p, a in v)
    assert len(got) == len(allmsgs) == summ.as_dict()["messages"]
    first_wall, first_log = got[0][0], allmsgs[0][0]
    for (tw, k, p, a), (tl, k2, p2, a2) in zip(got, allmsgs):
        assert (k, p, a) == (k2, p2, a2)  # bit-exact, in log-time order
        assert tw - first_wall == tl - first_log  # at the recorded offsets (a simulated clock is exact)
    # Twice as fast: every offset halves.
    got2, _, _ = _play(path, rate=2.0)
    assert [abs((a[0] - got2[0][0]) * 2 - (b[0] - first_log)) <= 1 for a, b in zip(got2, allmsgs)] == \
        [True] * len(allmsgs)
    # As fast as possible: no waiting at all.
    got0, _, _ = _play(path, rate=0)
    assert len(got0) == len(allmsgs) and got0[-1][0] == got0[0][0]
    # From 0.5 s in, until 0.8 s in.
    got3, _, _ = _play(path, start_s=0.5, until_s=0.8)
    want = [m for m in allmsgs if T0 + 0.5 * NS <= m[0] <= T0 + 0.8 * NS]
    assert [g[2] for g in got3] == [m[2] for m in want]


def test_loop_repeats_with_continuous_timing(tmp_path):
    path = tmp_path / "l.mcap"
    rec = write_log(path, duration_s=0.5, names={"gnss.fix": 10}, status_nodes=())
    n = len(rec[K.key("gnss.fix", VEH)])
    got, summ, _ = _play(path, loop=True, duration_s=1.6)
    assert summ.loops >= 3 and len(got) >= 3 * n - 1
    gaps = np.diff([g[0] for g in got]) / 1e6
    assert gaps.min() > 50 and gaps.max() < 150  # the loop seam keeps the ~100 ms rhythm


# -- live ----------------------------------------------------------------------------------------------------------
def _collect(session, expr):
    q: queue.Queue = queue.Queue()

    def cb(sample):
        att = sample.attachment
        q.put((str(sample.key_expr), time.monotonic_ns(), sample.payload.to_bytes(),
               None if att is None else att.to_bytes()))

    return session.declare_subscriber(expr, cb), q


def _drain(q, n, timeout=20.0):
    out, t_end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < t_end:
        try:
            out.append(q.get(timeout=max(0.01, t_end - time.monotonic())))
        except queue.Empty:
            break
    return out


def _replay(children, router, *args):
    c = children([sys.executable, "-m", "nodes.replay", "-e", router.endpoint, "--wait-match", "10", "--json",
                  *map(str, args)])
    c.wait_for(r"^READY replay")
    return c


HOPS = 3  # processes a replayed message waits to be woken in: the replay, the router, the subscriber


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_replay_reproduces_counts_and_timing(children, router, session, tmp_path, rate):
    """Tolerance (stated; bus latency included): inter-message intervals at a subscriber match the recorded log-time
    intervals / rate with a median error under 5 ms and a 95th percentile under 25 ms; arrival offsets from the
    first message match the recorded offsets / rate, up to a constant latency, with a median error under 5 ms and a
    95th percentile under 25 ms; the whole span is within 0.1 s. (Typical on a quiet 2-core box: medians 0.1-0.3 ms,
    95th percentiles 0.3-1.2 ms; with six busy processes beside it, medians 3 ms, 95th percentiles 5-9 ms.)

    Each bound is that budget plus what the host's scheduler added while the test ran (a WakeProbe: its mean for the
    medians, its 95th percentile for the rest), once for each of the three processes a message waits to be woken in
    (the replay, the router, the subscriber): a box loaded by other work (a median interval error of 6 ms was seen
    once in CI) is not a replay fault, and the failure message says what the host added."""
    path = tmp_path / "live.mcap"
    rec = write_log(path, duration_s=2.0, names={"gnss.fix": 10, "imu.raw": 100, "camera.rgbd": 10},
                    status_nodes=())
    sub, q = _collect(session, f"{REPLAY_PREFIX}/{VEH}/**")
    total = sum(len(v) for v in rec.values())
    with WakeProbe() as host:
        c = _replay(children, router, path, "--rate", rate)
        got = _drain(q, total)
        assert c.popen.wait(20) == 0
    c.stop()
    sub.undeclare()
    summ = json.loads(c.lines[-1])
    assert summ["messages"] == total and len(got) == total
    by_key: dict[str, list] = {}
    for k, t, p, a in got:
        by_key.setdefault(k, []).append((t, p, a))
    assert {k: len(v) for k, v in by_key.items()} == {"replay/" + k: len(v) for k, v in rec.items()}
    for k, v in rec.items():
        assert [(p, a) for _, p, a in by_key["replay/" + k]] == [(p, a) for _, p, a in v]  # bit-exact, in order
    # Inter-message intervals, per key.
    ierr = []
    for k, v in rec.items():
        arr = [t for t, _, _ in by_key["replay/" + k]]
        ierr += [abs((b - a) - (tb - ta) / rate) / 1e6 for a, b, (ta, _, _), (tb, _, _) in
                 zip(arr, arr[1:], v, v[1:])]
    # Offsets of every arrival from the first message of all, against the recorded offsets.
    recorded = sorted((t, k, i) for k, v in rec.items() for i, (t, _, _) in enumerate(v))
    arrived = {("replay/" + k, i): by_key["replay/" + k][i][0] for k, v in rec.items() for i in range(len(v))}
    origin_log = recorded[0][0]
    origin_wall = arrived[("replay/" + recorded[0][1], recorded[0][2])]
    signed = [(arrived[("replay/" + k, i)] - origin_wall) - (t - origin_log) / rate for t, k, i in recorded]
    latency = statistics.median(signed)
    errs = sorted(abs(e - latency) / 1e6 for e in signed)
    ip95, op95 = sorted(ierr)[int(0.95 * len(ierr))], errs[int(0.95 * len(errs))]
    host_mean, host_p95 = HOPS * host.mean(), HOPS * host.quantile(0.95)
    figures = (f"timing error at rate {rate}: intervals median {statistics.median(ierr):.2f} ms, p95 {ip95:.2f} ms, "
               f"max {max(ierr):.2f} ms; offsets median {statistics.median(errs):.2f} ms, p95 {op95:.2f} ms; the host "
               f"added up to {host_mean:.2f} ms (mean) and {host_p95:.2f} ms (p95) over {len(host.late_ms)} wake-ups "
               f"x {HOPS} processes")
    print(figures)
    assert statistics.median(ierr) < 5.0 + host_mean and ip95 < 25.0 + host_p95, figures
    assert statistics.median(errs) < 5.0 + host_mean and op95 < 25.0 + host_p95, figures
    span_rec = (recorded[-1][0] - origin_log) / NS / rate
    span_wall = (max(arrived.values()) - origin_wall) / NS
    assert abs(span_wall - span_rec) < 0.1 + host_p95 / 1e3, (span_wall, span_rec, figures)


def _toyplant(children, router):
    c = children([sys.executable, str(PROCS / "toy_plant.py"), "-e", router.endpoint, "--log-level", "WARNING"])
    c.wait_for(r"^READY toyplant")
    return c


def test_record_commands_then_replay_them_standing_in_for_the_actuator(children, router, session, tmp_path):
    # 1. Record 40 commands (throttle 0.5) from a live publisher with the recorder.
    out = tmp_path / "cmds.mcap"
    rec = children([sys.executable, "-m", "nodes.recorder", "-e", router.endpoint, "-o", str(out), "control.cmd"])
    rec.wait_for(r"^READY recorder")
    pub = children([sys.executable, str(PROCS / "rec_pub.py"), "-e", router.endpoint, "--keys", "control.cmd",
                    "--count", "40", "--wait-match", "10"])
    pub.wait_for(r"^SENT", timeout=30)
    rec.wait_for(r"\| 40 msgs", timeout=10)
    rec.signal(signal.SIGINT)
    assert rec.popen.wait(20) == 0
    recorded = [m for m in iter_file(out) if m.channel.topic == K.key("control.cmd", VEH)]
    assert len(recorded) == 40
    rec_gen = decode(*recorded[0].sample()).gen

    plant = _toyplant(children, router)
    states, sq = _collect(session, K.key("whill.state", VEH))

    # 2. Under the replay prefix (the default) the live plant does not see them.
    live_cmds, cq = _collect(session, K.key("control.cmd", VEH))
    c = _replay(children, router, out, "--rate", "2", "--wait-match", "0")
    assert c.popen.wait(20) == 0
    c.stop()
    assert cq.empty()
    for _, _, p, a in _drain(sq, 1000, timeout=0.3):
        assert decode(p, a)["applied_source"] == "none"

    # 3. Standing in for the actuator's key, the plant applies them.
    c = _replay(children, router, out, "--stand-in", "control.cmd")
    applied = None
    t_end = time.monotonic() + 15
    while time.monotonic() < t_end:
        _, _, p, a = sq.get(timeout=5)
        m = decode(p, a)
        if m["applied_source"] == "cmd":
            applied = m
            break
    assert applied is not None, "the toy plant never applied a replayed command"
    assert applied["applied_throttle"] == 0.5
    assert c.popen.wait(20) == 0
    c.stop()
    cmds = _drain(cq, 40, timeout=5)
    assert len(cmds) == 40
    first = decode(cmds[0][2], cmds[0][3])
    assert first.gen != rec_gen  # a new generation: consumers see a new publisher
    assert abs(first.stamp_ns - time.time_ns()) < 30 * NS  # stamps shifted to now
    assert [decode(p, a).seq for _, _, p, a in cmds] == [decode(*m.sample()).seq for m in recorded]
    plant.stop()
    states.undeclare()
    live_cmds.undeclare()


def test_replay_reads_a_file_cut_short(children, router, session, tmp_path):
    path = tmp_path / "full.mcap"
    rec = write_log(path, duration_s=1.0, names={"gnss.fix": 10, "imu.raw": 100, "camera.rgbd": 10},
                    status_nodes=())
    total = sum(len(v) for v in rec.values())
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    sub, q = _collect(session, f"{REPLAY_PREFIX}/{VEH}/**")
    c = _replay(children, router, cut, "--rate", "0")
    assert c.popen.wait(20) == 0
    c.stop()
    summ = json.loads(c.lines[-1])
    assert summ["truncated_files"] == [str(cut)] and 0 < summ["messages"] < total
    assert len(_drain(q, summ["messages"], timeout=5)) == summ["messages"]
    sub.undeclare()


def test_replay_cli_errors(tmp_path, capsys):
    """Each refusal names the file and what is wrong with it (exit 2, nothing published)."""
    from nodes.replay import main

    def error(argv) -> str:
        assert main([*argv, "-e", "tcp/127.0.0.1:1"]) == 2
        return capsys.readouterr().err.strip()

    missing, empty, garbage, cut = (tmp_path / n for n in ("missing.mcap", "empty.mcap", "garbage.mcap", "cut.mcap"))
    empty.write_bytes(b"")
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    path = tmp_path / "x.mcap"
    write_log(path, duration_s=0.1, names={"gnss.fix": 10}, status_nodes=())
    cut.write_bytes(path.read_bytes()[:12])  # the magic bytes and a few more: no channel survived
    assert error([str(missing)]) == f"error: {missing}: no such file"
    assert error([str(empty)]) == f"error: {empty}: empty file (0 bytes)"
    assert error([str(garbage)]) == f"error: {garbage}: not an MCAP file (it does not start with the MCAP magic bytes)"
    assert error([str(cut)]).startswith(f"error: {cut}: not a readable MCAP recording (")
    assert error([str(path), "--keys", "camera.rgbd"]) == (
        f"error: nothing to play: --keys camera.rgbd matches none of the deepipc channels of {path}")
    assert "bogus" in error([str(path), "--keys", "bogus"])
    foreign = tmp_path / "foreign.mcap"
    w = McapWriter(foreign)
    w.add_message(w.add_channel("/tf", "json", w.add_schema("tf", "jsonschema", b"{}")), 1, 1, 0, b"{}")
    w.close()
    assert error([str(foreign)]) == (f"error: {foreign}: no deepipc-msgpack channel (this is not a deepipc "
                                     "recording; it has /tf (json))")
