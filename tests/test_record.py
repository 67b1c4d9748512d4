"""The recorder: live runs read back with the ``mcap`` library (channels, counts, times, metadata), sequence gaps,
rotation, a kill -9 that leaves a readable file, the bounded queue, and the MCAP layout itself."""

from __future__ import annotations

import json
import signal
import struct
import sys
import time

import pytest

from conftest import PROCS
from bus import keys as K
from bus.codec import decode, encode
from bus.mcap_io import (MESSAGE_ENCODING, SCHEMA_ENCODING, STATS_TOPIC, McapWriter, ReadResult, RecordingWriter,
                           frame, iter_file, metadata_dict, unframe)
from bus import messages as M
from bus.messages import example
from nodes.recorder import KeyStats, Recorder, SeqTracker, resolve_keys

VEH = K.DEFAULT_VEHICLE
SMALL = "36x64"  # camera frames in tests: big enough to have arrays, small enough to be fast


def _recorder(children, router, out, *extra, env=None):
    c = children([sys.executable, "-m", "nodes.recorder", "-e", router.endpoint, "-o", str(out), "--json", *extra],
                 env=env)
    c.wait_for(r"^READY recorder")
    return c


def _publisher(children, router, *extra):
    p = children([sys.executable, str(PROCS / "rec_pub.py"), "-e", router.endpoint, "--size", SMALL,
                  "--wait-match", "10", *extra])
    p.wait_for(r"^READY recpub")
    return p


def _sent(p) -> dict:
    return json.loads(p.wait_for(r"^SENT (.*)", timeout=60).group(1))


def _stop(rec, sig=signal.SIGINT) -> dict:
    rec.signal(sig)
    assert rec.popen.wait(30) == 0, "\n".join(rec.lines[-20:])
    rec.stop()
    return json.loads(rec.lines[-1])


def _read(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        msgs = list(r.iter_messages(log_time_order=False))
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return summary, msgs, meta


def test_record_a_live_run_and_read_it_back(children, router, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "processes.json").write_text(json.dumps([{"name": "camera", "command": ["x"]}]))
    cfg = tmp_path / "conf.toml"
    cfg.write_text("speed = 1\n")
    out = tmp_path / "rec.mcap"
    rec = _recorder(children, router, out, "--route", "r1", "--condition", "evening", "--meta", "operator=ci",
                    "--config-file", str(cfg), env={"DEEPIPC_RUN_DIR": str(run_dir)})
    names = "camera.rgbd,gnss.fix,imu.raw,control.cmd,node.status,sim.labels"
    pub = _publisher(children, router, "--keys", names, "--count", "20", "--rate-scale", "5", "--skip", "imu.raw:7",
                     "--skip", "imu.raw:8", "--new-gen-at", "gnss.fix:10")
    sent = _sent(pub)
    total = sum(sent.values())
    rec.wait_for(rf"\| {total} msgs", timeout=20)  # the live line: everything arrived
    rep = _stop(rec)
    assert rep["messages"] == total and rep["drops"] == 0
    imu = K.key("imu.raw", VEH)
    assert rep["keys"][imu]["seq_gaps"] == 2  # seq 7 and 8 were never sent
    assert rep["keys"][K.key("gnss.fix", VEH)]["seq_gaps"] == 0  # a new generation is not a gap
    assert rep["keys"][K.key("gnss.fix", VEH)]["generations"] == 2
    assert rep["seq_gaps"] == 2

    summary, msgs, meta = _read(out)
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(sent) <= set(topics) and set(topics) - set(sent) == {STATS_TOPIC}
    for key, n in sent.items():
        ch = topics[key]
        assert ch.message_encoding == MESSAGE_ENCODING
        sch = summary.schemas[ch.schema_id]
        spec = K.match(key)
        assert sch.name == f"deepipc.{spec.msg_type}.v{spec.version}" and sch.encoding == SCHEMA_ENCODING
        doc = json.loads(sch.data)
        ms = M.schema(spec.msg_type, spec.version)
        assert (doc["type"], doc["version"]) == (ms.type, ms.version)
        assert set(doc["fields"]) == set(ms.fields) and set(doc["arrays"]) == set(ms.arrays)
        assert ch.metadata["name"] == spec.name and ch.metadata["key"] == key
        assert summary.statistics.channel_message_counts[ch.id] == n
    assert summary.statistics.message_count == len(msgs)
    by_channel = {}
    last_log = 0
    for _, ch, m in msgs:
        assert m.log_time >= last_log  # log time = receive time, monotonic in the file
        last_log = m.log_time
        if ch.topic == STATS_TOPIC:
            continue
        payload, att = unframe(m.data)
        d = decode(payload, att)  # bit-exact samples: they decode and validate
        assert m.publish_time == d.stamp_ns  # publish time = capture stamp
        assert m.sequence == d.seq
        assert 0 <= m.log_time - d.stamp_ns < 5e9  # received after it was captured, soon
        by_channel.setdefault(ch.topic, []).append(d)
    assert {k: len(v) for k, v in by_channel.items()} == sent
    assert by_channel[K.key("camera.rgbd", VEH)][0].arrays["rgb"].shape == (36, 64, 3)
    run = metadata_dict(list(meta.items()), "deepipc.run")
    assert run["route"] == "r1" and run["condition"] == "evening" and run["operator"] == "ci"
    assert run["processes"] == [{"name": "camera", "command": ["x"]}]
    assert run["configs"] == {str(cfg): "speed = 1\n"}
    assert run["git_commit"] and run["project_version"] and run["vehicle"] == VEH
    assert sorted(run["keys"]) == sorted(resolve_keys(None, VEH, K.PREFIX))
    final = metadata_dict(list(meta.items()), "deepipc.summary")
    assert final["final"] is True and final["messages"] == total and final["drops"] == 0 and final["seq_gaps"] == 2
    assert final["keys"][imu]["seq_gaps"] == 2
    stats = [json.loads(m.data) for _, ch, m in msgs if ch.topic == STATS_TOPIC]
    assert stats and all({"messages", "drops", "seq_gaps"} <= set(s) for s in stats)


def test_recorder_killed_with_sigkill_leaves_a_readable_file(children, router, tmp_path):
    out = tmp_path / "killed.mcap"
    rec = _recorder(children, router, out, "--chunk-seconds", "0.2", "camera.rgbd", "imu.raw", "whill.state")
    _publisher(children, router, "--keys", "camera.rgbd,imu.raw,whill.state", "--duration", "30")
    # Wait until a good number of messages went through (the live line), then kill it mid-run.
    rec.wait_for(r"\| ([3-9]\d\d|\d{4,}) msgs", timeout=30)
    rec.signal(signal.SIGKILL)
    rec.popen.wait(10)
    import zstandard
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    with open(out, "rb") as f:  # no footer, no summary: the seeking reader has nothing to go by
        with pytest.raises(McapError):
            make_reader(f).get_summary()
    # The mcap library's non-seeking reader reads every complete chunk, then meets the cut (where the cut falls
    # decides what it raises: end of file, a short record, a short chunk).
    n = 0
    with open(out, "rb") as f:
        with pytest.raises((McapError, struct.error, zstandard.ZstdError)):
            for r in StreamReader(f, validate_crcs=True).records:
                n += type(r).__name__ == "Message"
    res = ReadResult()
    got = list(iter_file(out, res))
    assert res.truncated and not res.complete
    samples = [m for m in got if m.channel.topic != STATS_TOPIC]
    assert len(got) == n and len(samples) >= 100
    for m in samples:
        decode(*m.sample())
    assert {m.channel.topic for m in samples} == {K.key(k, VEH) for k in ("camera.rgbd", "imu.raw", "whill.state")}
    assert any(m.channel.topic == STATS_TOPIC for m in got)  # the live counters survive too


def test_rotation_by_size_and_by_duration(children, router, tmp_path):
    out = tmp_path / "split.mcap"
    rec = _recorder(children, router, out, "--split-size", "0.05", "camera.rgbd", "gnss.fix")
    pub = _publisher(children, router, "--keys", "camera.rgbd,gnss.fix", "--count", "40")
    sent = _sent(pub)
    rec.wait_for(rf"\| {sum(sent.values())} msgs", timeout=20)
    rep = _stop(rec, signal.SIGTERM)
    files = sorted(tmp_path.glob("split_*.mcap"))
    assert len(files) >= 3 and [str(f) for f in files] == rep["files"]
    counts: dict[str, int] = {}
    for i, f in enumerate(files):
        summary, msgs, meta = _read(f)  # every part is a complete MCAP file with its own summary
        assert metadata_dict(list(meta.items()), "deepipc.run")["file_index"] == i
        assert metadata_dict(list(meta.items()), "deepipc.summary")["final"] is (i == len(files) - 1)
        for _, ch, m in msgs:
            if ch.topic != STATS_TOPIC:
                counts[ch.topic] = counts.get(ch.topic, 0) + 1
    assert counts == sent

    out2 = tmp_path / "dur.mcap"
    # The publisher first: it starts sending as soon as the recorder subscribes.
    children([sys.executable, str(PROCS / "rec_pub.py"), "-e", router.endpoint, "--keys", "gnss.fix",
              "--duration", "30", "--wait-match", "30"])
    rec = _recorder(children, router, out2, "--split-duration", "0.5", "gnss.fix", "--duration", "2.2")
    assert rec.popen.wait(20) == 0
    rec.stop()
    parts = sorted(tmp_path.glob("dur_*.mcap"))
    assert len(parts) >= 3
    for f in parts:
        _read(f)


def test_duration_stops_by_itself_with_a_summary_and_is_a_live_node(children, router, session, tmp_path):
    from nodes.inspect import live_nodes

    out = tmp_path / "d.mcap"
    rec = _recorder(children, router, out, "--duration", "2.0", "whill.state")
    assert "recorder" in [n for _, n, _ in live_nodes(session, VEH, K.PREFIX)]
    assert rec.popen.wait(15) == 0
    rec.stop()
    rep = json.loads(rec.lines[-1])
    assert rep["stopped_by"] == "duration" and rep["messages"] == 0
    assert any(line.startswith("total") for line in rec.lines)
    _read(out)


# -- no bus --------------------------------------------------------------------------------------------------------
def test_seq_tracker_counts_gaps_per_generation():
    t, st = SeqTracker(), KeyStats()
    for seq in (0, 1, 2, 5, 6):  # 3 and 4 missing
        t.observe("k", "a", 1, seq, st)
    for seq in (0, 1, 2):  # a restart: a new generation starts again at 0
        t.observe("k", "a", 2, seq, st)
    t.observe("k", "a", 2, 2, st)  # a duplicate
    t.observe("k", "b", 7, 100, st)  # a second publisher on the key, joined late
    t.observe("k", "b", 7, 101, st)
    assert (st.seq_gaps, st.seq_reordered, st.generations) == (2, 1, 3)


def _cmd(seq, t=1):
    return encode("DriveCommand", example("DriveCommand")[0], seq=seq, stamp_ns=t, source="s", gen=1)


def test_a_full_queue_drops_and_counts_and_never_blocks(tmp_path):
    rec = Recorder(tmp_path / "q.mcap", queue_msgs=5, metadata={"project_version": "t"})
    key = K.key("control.cmd", VEH)
    # The writer is not started: the queue fills; offers beyond the bound return at once, counted as drops.
    t0 = time.perf_counter()
    ok = [rec.offer(key, *_cmd(i)) for i in range(20)]
    assert time.perf_counter() - t0 < 0.5
    assert ok == [True] * 5 + [False] * 15
    rec.start()
    rec.stop("test")
    s = rec.summary()
    assert s["messages"] == 5 and s["drops"] == 15 and s["keys"][key]["drops"] == 15
    assert s["seq_gaps"] == 0  # drops by the recorder itself are not sequence gaps of the publisher
    _, msgs, meta = _read(tmp_path / "q.mcap")
    assert metadata_dict(list(meta.items()), "deepipc.summary")["drops"] == 15


def test_queue_bound_in_bytes(tmp_path):
    f, a = example("RGBD", height=100, width=100)
    payload, att = encode("RGBD", f, a, seq=0, stamp_ns=1, source="s", gen=1)
    rec = Recorder(tmp_path / "b.mcap", queue_bytes=3 * len(payload))
    key = K.key("camera.rgbd", VEH)
    assert [rec.offer(key, bytes(payload), att) for _ in range(4)] == [True, True, False, False]


def test_framing_round_trip_keeps_samples_bit_exact():
    for payload, att in ((b"abc", None), (b"", b""), (b"\x00" * 100, b"meta")):
        data = b"".join(bytes(p) for p in frame(payload, att))
        assert unframe(data) == (payload, att)
    with pytest.raises(ValueError):
        unframe(b"\x10\x00\x00\x00ab")


def test_writer_output_is_valid_mcap_with_consistent_indexes(tmp_path):
    """Message indexes and chunk indexes point where they should (what the indexed readers of Foxglove and the
    mcap CLI rely on); statistics and metadata indexes read back."""
    import zstandard
    from mcap.records import Chunk, ChunkIndex, MessageIndex
    from mcap.stream_reader import StreamReader

    path = tmp_path / "w.mcap"
    w = McapWriter(path, chunk_bytes=3000, level=3)
    rw = RecordingWriter(w)
    for i in range(200):
        rw.write(K.key("control.cmd", VEH), *_cmd(i, 1000 + i), log_time=10_000 + i)
        if i % 10 == 0:
            f, a = example("SegLabels", height=20, width=30)
            rw.write(K.key("sim.labels", VEH), *encode("SegLabels", f, a, seq=i, stamp_ns=5, source="c", gen=3),
                     log_time=10_000 + i)
    w.add_metadata("m", {"x": 1})
    w.close()
    data = path.read_bytes()
    last = None
    checked = 0
    with open(path, "rb") as fh:
        recs = list(StreamReader(fh, emit_chunks=True, validate_crcs=True).records)
    for r in recs:
        if isinstance(r, Chunk):
            last = zstandard.decompress(r.data, r.uncompressed_size)
        elif isinstance(r, MessageIndex):
            for t, off in r.records:
                op, _, ch, _, lt, _ = struct.unpack_from("<BQHIQQ", last, off)
                assert (op, ch, lt) == (5, r.channel_id, t)
                checked += 1
        elif isinstance(r, ChunkIndex):
            assert data[r.chunk_start_offset] == 0x06
            assert all(data[o] == 0x07 for o in r.message_index_offsets.values())
    assert checked == 220
    summary, msgs, meta = _read(path)
    assert summary.statistics.message_count == 220 and summary.statistics.chunk_count > 5
    assert meta == {"m": {"x": "1"}}
    assert [m.log_time for _, _, m in msgs] == sorted(m.log_time for _, _, m in msgs)


def test_default_keys_are_the_recorded_keys_of_the_table():
    keys = resolve_keys(None, "v1", K.PREFIX)
    assert f"ipc/v1/v1/node/*/status" in keys and "ipc/v1/v1/sensor/camera/rgbd" in keys
    assert len(keys) == len(K.recorded())
    assert len(resolve_keys(None, "v1", K.PREFIX, include_sim=False)) == len(K.recorded(False))
    # An expression that includes others replaces them (no sample recorded twice).
    assert resolve_keys(["camera.rgbd", "ipc/v1/v1/**", "gnss.fix"], "v1", K.PREFIX) == ["ipc/v1/v1/**"]


def test_keys_outside_the_table_are_recorded_with_what_their_header_says(tmp_path):
    from nodes.replay import plan_routes
    from bus.mcap_io import list_channels

    path = tmp_path / "u.mcap"
    w = McapWriter(path)
    rw = RecordingWriter(w)
    rw.write("lab/extra/cmd", *_cmd(0), log_time=1)  # a deepipc message on a key the table does not list
    rw.write("lab/raw", b"not msgpack at all", None, log_time=2)  # foreign bytes: kept, schemaless
    w.close()
    summary, msgs, _ = _read(path)
    ch = {c.topic: c for c in summary.channels.values()}
    assert summary.schemas[ch["lab/extra/cmd"].schema_id].name == "deepipc.DriveCommand.v1"
    assert ch["lab/raw"].schema_id == 0 and ch["lab/raw"].message_encoding == MESSAGE_ENCODING
    assert unframe(msgs[1][2].data) == (b"not msgpack at all", None) and msgs[1][2].publish_time == 2
    routes = {r.topic: r.out_key for r in plan_routes(list_channels(path)[0]).values()}
    assert routes == {"lab/extra/cmd": "replay/ipc/v1/lab/extra/cmd", "lab/raw": "replay/ipc/v1/lab/raw"}
