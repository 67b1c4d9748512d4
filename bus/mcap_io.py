"""MCAP reading and writing shared by the recorder, replay, the Foxglove export and process replay.

File layout (MCAP, https://mcap.dev/spec), written by ``McapWriter``:

* Header, then per channel a Schema and a Channel record *outside* chunks (so a reader can list the channels of a
  file that was cut short without decompressing anything);
* the messages in zstd-compressed Chunks, each followed by its MessageIndex records; a chunk is closed when it
  holds ``chunk_bytes`` or spans ``chunk_seconds`` of log time, and is written to the OS at once, so a recorder
  killed with ``-9`` leaves a file readable up to its last complete chunk (``iter_file`` reads such a file);
* Metadata records, DataEnd, and the summary section (schemas, channels, Statistics, ChunkIndex, MetadataIndex,
  SummaryOffset records) with the Footer, written by ``close()``.

Message framing of the ``deepipc-msgpack`` encoding (one Zenoh sample = one MCAP message, bit-exact):

    u32 little-endian attachment length A (0xFFFFFFFF: the sample had no attachment)
    A bytes  the Zenoh attachment (msgpack header/fields/array table of ``bus.codec``)
    rest     the Zenoh payload (msgpack message, or the raw array bytes when there is an attachment)

log_time = receive time (wall-clock ns, made monotonic within a recording), publish_time = the header's capture
stamp ``stamp_ns``, sequence = the header's ``seq`` (mod 2^32).

The schema of a ``deepipc-msgpack`` channel (encoding ``deepipc-schema-json``) is JSON: the message type and
version with its field and array lists from ``bus.messages`` (``schema_json``).
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterable, Iterator

import msgpack

from units import NS

MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "deepipc-msgpack"
SCHEMA_ENCODING = "deepipc-schema-json"
FRAMING = "u32le attachment length (0xFFFFFFFF = none) | attachment | payload"
NO_ATTACHMENT = 0xFFFFFFFF
STATS_TOPIC = "deepipc/recorder/stats"  # JSON counters once a second (survives a kill -9 up to the last chunk)

# MCAP opcodes
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0D, 0x0E, 0x0F

_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_U32 = struct.Struct("<I")


# -- framing -------------------------------------------------------------------------------------------------------
def frame(payload: bytes | bytearray | memoryview, attachment: bytes | None) -> list:
    """The parts of one framed message (written back to back, without joining them first)."""
    if attachment is None:
        return [_U32.pack(NO_ATTACHMENT), payload]
    return [_U32.pack(len(attachment)), attachment, payload]


def unframe(data: bytes | memoryview) -> tuple[bytes, bytes | None]:
    """(payload, attachment) of a framed message."""
    if len(data) < 4:
        raise ValueError(f"framed message too short ({len(data)} bytes)")
    (n,) = _U32.unpack_from(data, 0)
    if n == NO_ATTACHMENT:
        return bytes(data[4:]), None
    if 4 + n > len(data):
        raise ValueError(f"framed message: attachment of {n} bytes does not fit in {len(data)}")
    return bytes(data[4 + n:]), bytes(data[4:4 + n])


def peek_header(payload: bytes | bytearray | memoryview, attachment: bytes | None) -> dict | None:
    """The ``bus.codec`` header of a message (type, ver, seq, stamp_ns, source, gen) without validating the
    rest, or None when the bytes are not a deepipc message."""
    try:
        meta = msgpack.unpackb(attachment if attachment is not None else payload, raw=False)
        h = meta.get("header") if isinstance(meta, dict) else None
        return h if isinstance(h, dict) else None
    except Exception:
        return None


def schema_json(msg_type: str, version: int | None = None) -> bytes:
    """The schema record data of a deepipc message type: its fields and arrays from ``bus.messages``."""
    from bus import messages as M

    s = M.schema(msg_type, version)
    fields = {}
    for name, f in s.fields.items():
        d: dict[str, Any] = {"kind": f.kind, "required": f.required}
        for attr in ("lo", "hi", "shape", "choices"):
            v = getattr(f, attr)
            if v is not None:
                d[attr] = list(v) if isinstance(v, tuple) else v
        if f.allow_nan:
            d["allow_nan"] = True
        if f.doc:
            d["doc"] = f.doc
        fields[name] = d
    arrays = {name: {"dtype": a.dtype, "shape": list(a.shape), "required": a.required,
                     **({"max_value": a.max_value} if a.max_value is not None else {}),
                     **({"doc": a.doc} if a.doc else {})} for name, a in s.arrays.items()}
    return json.dumps({"type": s.type, "version": s.version, "doc": s.doc, "fields": fields, "arrays": arrays,
                       "header": ["type", "ver", "seq", "stamp_ns", "source", "gen"],
                       "codec": "bus.codec: msgpack {header, valid, fields[, arrays]}; arrays as raw C-order "
                                "bytes in the payload, their table in the attachment",
                       "framing": FRAMING}, sort_keys=True).encode()


def schema_name(msg_type: str, version: int) -> str:
    return f"deepipc.{msg_type}.v{version}"


# -- writer --------------------------------------------------------------------------------------------------------
def _str(s: str) -> bytes:
    b = s.encode()
    return _U32.pack(len(b)) + b


def _map_ss(d: dict[str, str]) -> bytes:
    body = b"".join(_str(str(k)) + _str(str(v)) for k, v in sorted(d.items()))
    return _U32.pack(len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _compressor(compression: str, level: int):
    if compression == "zstd":
        import zstandard

        c = zstandard.ZstdCompressor(level=level)
        return c.compress
    if compression == "lz4":
        import lz4.frame

        return lambda b: lz4.frame.compress(bytes(b), compression_level=max(0, level))
    if compression in ("", "none"):
        return None
    raise ValueError(f"unknown compression {compression!r} (zstd, lz4, none)")


@dataclass
class _Channel:
    id: int
    topic: str
    encoding: str
    schema_id: int
    metadata: dict[str, str]


class McapWriter:
    """A chunked MCAP writer tuned for recording: compression level of choice, each chunk written to the OS as soon
    as it is closed (``fsync`` optionally), chunks closed by size or by log-time span."""

    def __init__(self, path: str | Path, *, compression: str = "zstd", level: int = 1,
                 chunk_bytes: int = 4 * 1024 * 1024, chunk_seconds: float = 1.0, fsync: bool = False,
                 profile: str = "", library: str = "deepipc"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO = open(self.path, "wb")
        self._compress = _compressor(compression, level)
        self.compression = compression if self._compress else ""
        self.chunk_bytes = int(chunk_bytes)
        self.chunk_ns = int(chunk_seconds * NS) if chunk_seconds else 0
        self.fsync = fsync
        self._pos = 0
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[int, _Channel] = {}
        self._chunk = bytearray()
        self._chunk_start = self._chunk_end = 0
        self._chunk_msgs = 0
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self.message_count = 0
        self.chunk_count = 0
        self.channel_counts: dict[int, int] = {}
        self.start_time = 0
        self.end_time = 0
        self.closed = False
        self._write(MAGIC)
        self._write(_record(OP_HEADER, _str(profile) + _str(library)))
        self._f.flush()

    # -- low level
    def _write(self, b: bytes | bytearray | memoryview) -> None:
        self._f.write(b)
        self._pos += len(b)

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far plus the open chunk (uncompressed)."""
        return self._pos + len(self._chunk)

    # -- records
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        k = (name, encoding, data)
        if k in self._schema_ids:
            return self._schema_ids[k]
        sid = len(self._schemas) + 1
        self._schemas[sid] = k
        self._schema_ids[k] = sid
        self._write(self._schema_record(sid))
        return sid

    def _schema_record(self, sid: int) -> bytes:
        name, enc, data = self._schemas[sid]
        return _record(OP_SCHEMA, struct.pack("<H", sid) + _str(name) + _str(enc) + _U32.pack(len(data)) + data)

    def add_channel(self, topic: str, message_encoding: str, schema_id: int = 0,
                    metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        self._channels[cid] = _Channel(cid, topic, message_encoding, schema_id, dict(metadata or {}))
        self.channel_counts[cid] = 0
        self._write(self._channel_record(cid))
        return cid

    def _channel_record(self, cid: int) -> bytes:
        c = self._channels[cid]
        return _record(OP_CHANNEL, struct.pack("<HH", c.id, c.schema_id) + _str(c.topic) + _str(c.encoding)
                       + _map_ss(c.metadata))

    def add_message(self, channel_id: int, log_time: int, publish_time: int, sequence: int,
                    parts: bytes | bytearray | memoryview | Iterable) -> None:
        """Appends one message to the open chunk; ``parts`` is the data or a list of buffers written back to back."""
        if isinstance(parts, (bytes, bytearray, memoryview)):
            parts = (parts,)
        else:
            parts = tuple(parts)
        n = sum(len(p) for p in parts)
        if self._chunk_msgs == 0:
            self._chunk_start = self._chunk_end = log_time
        offset = len(self._chunk)
        self._chunk += _MSG_HEAD.pack(OP_MESSAGE, 22 + n, channel_id, sequence & 0xFFFFFFFF, log_time, publish_time)
        for p in parts:
            self._chunk += p
        self._chunk_msgs += 1
        self._chunk_start = min(self._chunk_start, log_time)
        self._chunk_end = max(self._chunk_end, log_time)
        self._index.setdefault(channel_id, []).append((log_time, offset))
        if self.message_count == 0:
            self.start_time = self.end_time = log_time
        self.start_time = min(self.start_time, log_time)
        self.end_time = max(self.end_time, log_time)
        self.message_count += 1
        self.channel_counts[channel_id] = self.channel_counts.get(channel_id, 0) + 1
        if len(self._chunk) >= self.chunk_bytes or \
                (self.chunk_ns and self._chunk_end - self._chunk_start >= self.chunk_ns):
            self.flush_chunk()

    def chunk_age_ns(self, now_log_ns: int) -> int:
        return now_log_ns - self._chunk_start if self._chunk_msgs else 0

    def flush_chunk(self) -> None:
        """Closes the open chunk (if it holds messages), writes it and its message indexes, hands it to the OS."""
        if self._chunk_msgs == 0:
            return
        raw = self._chunk
        crc = zlib.crc32(raw)
        data = self._compress(raw) if self._compress else raw
        body_head = struct.pack("<QQQI", self._chunk_start, self._chunk_end, len(raw), crc) + _str(self.compression)
        chunk_start = self._pos
        self._write(struct.pack("<BQ", OP_CHUNK, len(body_head) + 8 + len(data)) + body_head
                    + struct.pack("<Q", len(data)))
        self._write(data)
        chunk_len = self._pos - chunk_start
        idx_start = self._pos
        offsets = {}
        for cid, recs in sorted(self._index.items()):
            offsets[cid] = self._pos
            body = b"".join(struct.pack("<QQ", t, o) for t, o in recs)
            self._write(_record(OP_MESSAGE_INDEX, struct.pack("<H", cid) + _U32.pack(len(body)) + body))
        idx_len = self._pos - idx_start
        offs = b"".join(struct.pack("<HQ", c, o) for c, o in offsets.items())
        self._chunk_indexes.append(_record(OP_CHUNK_INDEX, struct.pack("<QQQQ", self._chunk_start, self._chunk_end,
                                                                       chunk_start, chunk_len)
                                           + _U32.pack(len(offs)) + offs + struct.pack("<Q", idx_len)
                                           + _str(self.compression) + struct.pack("<QQ", len(data), len(raw))))
        self.chunk_count += 1
        self._chunk = bytearray()
        self._chunk_msgs = 0
        self._index = {}
        self._f.flush()
        if self.fsync:
            import os

            os.fsync(self._f.fileno())

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A Metadata record; values that are not strings are stored as JSON."""
        self.flush_chunk()
        d = {k: v if isinstance(v, str) else json.dumps(v, default=str) for k, v in data.items()}
        start = self._pos
        self._write(_record(OP_METADATA, _str(name) + _map_ss(d)))
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, struct.pack("<QQ", start, self._pos - start)
                                              + _str(name)))
        self._f.flush()

    def close(self) -> None:
        """Writes the last chunk, the summary section and the footer."""
        if self.closed:
            return
        self.flush_chunk()
        self._write(_record(OP_DATA_END, _U32.pack(0)))
        summary_start = self._pos
        groups: list[tuple[int, bytes]] = [
            (OP_SCHEMA, b"".join(self._schema_record(s) for s in self._schemas)),
            (OP_CHANNEL, b"".join(self._channel_record(c) for c in self._channels)),
            (OP_STATISTICS, self._statistics()),
            (OP_CHUNK_INDEX, b"".join(self._chunk_indexes)),
            (OP_METADATA_INDEX, b"".join(self._metadata_indexes)),
        ]
        summary = bytearray()
        offsets = []
        for op, data in groups:
            if data:
                offsets.append(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, summary_start + len(summary),
                                                                      len(data))))
                summary += data
        summary_offset_start = summary_start + len(summary)
        for o in offsets:
            summary += o
        footer_head = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(summary)
        self._write(footer_head + _U32.pack(crc))
        self._write(MAGIC)
        self._f.flush()
        if self.fsync:
            import os

            os.fsync(self._f.fileno())
        self._f.close()
        self.closed = True

    def _statistics(self) -> bytes:
        counts = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(self.channel_counts.items()))
        return _record(OP_STATISTICS, struct.pack("<QHIIII", self.message_count, len(self._schemas),
                                                  len(self._channels), 0, len(self._metadata_indexes),
                                                  self.chunk_count)
                       + struct.pack("<QQ", self.start_time, self.end_time) + _U32.pack(len(counts)) + counts)


# -- the recording layer: channels per Zenoh key, deepipc framing ---------------------------------------------------
def channel_metadata(key: str, spec=None, *, vehicle: str | None = None, prefix: str | None = None) -> dict[str, str]:
    md = {"key": key, "framing": FRAMING}
    if spec is not None:
        md.update(name=spec.name, msg_type=spec.msg_type, version=str(spec.version), rate_hz=f"{spec.rate_hz:g}",
                  qos=json.dumps(vars(spec.qos), sort_keys=True), sim_only=str(spec.sim_only).lower())
    if vehicle:
        md["vehicle"] = vehicle
    if prefix:
        md["prefix"] = prefix
    return md


def match_key(key: str, prefixes: Iterable[str] = ()):
    """(spec, prefix, vehicle) of the key-table entry a full key belongs to, under the live prefix or any of
    ``prefixes``; (None, None, None) when the key is not in the table."""
    from bus import keys as K

    for p in (K.PREFIX, "replay/" + K.PREFIX, *prefixes):
        s = K.match(key, "*", p)
        if s is not None:
            rest = key[len(p) + 1:]
            return s, p, rest.split("/", 1)[0]
    return None, None, None


class RecordingWriter:
    """Writes Zenoh samples as ``deepipc-msgpack`` channels, one per key, creating schemas and channels on first use
    (from the key table, or from the first message's header for a key the table does not list)."""

    def __init__(self, writer: McapWriter):
        self.w = writer
        self.channels: dict[str, int] = {}
        self._stats_channel: int | None = None

    def channel(self, key: str, first: tuple[bytes, bytes | None] | None = None) -> int:
        cid = self.channels.get(key)
        if cid is not None:
            return cid
        spec, prefix, vehicle = match_key(key)
        msg_type = version = None
        if spec is not None:
            msg_type, version = spec.msg_type, spec.version
        elif first is not None:
            h = peek_header(*first)
            if h is not None:
                msg_type, version = h.get("type"), h.get("ver")
        sid = 0
        md = channel_metadata(key, spec, vehicle=vehicle, prefix=prefix)
        if msg_type is not None:
            try:
                data = schema_json(msg_type, version)
                sid = self.w.add_schema(schema_name(msg_type, int(version)), SCHEMA_ENCODING, data)
                md.setdefault("msg_type", msg_type)
                md.setdefault("version", str(version))
            except (KeyError, TypeError, ValueError):
                pass
        cid = self.w.add_channel(key, MESSAGE_ENCODING, sid, md)
        self.channels[key] = cid
        return cid

    def write(self, key: str, payload, attachment: bytes | None, log_time: int,
              header: dict | None = None) -> None:
        cid = self.channel(key, (payload, attachment))
        h = header if header is not None else peek_header(payload, attachment)
        stamp = h.get("stamp_ns") if h else None
        seq = h.get("seq") if h else None
        self.w.add_message(cid, log_time, stamp if isinstance(stamp, int) and stamp >= 0 else log_time,
                           seq if isinstance(seq, int) and seq >= 0 else 0, frame(payload, attachment))

    def write_stats(self, log_time: int, stats: dict) -> None:
        if self._stats_channel is None:
            sid = self.w.add_schema("deepipc.RecorderStats", "jsonschema", json.dumps(
                {"type": "object", "title": "deepipc.RecorderStats",
                 "properties": {"messages": {"type": "integer"}, "drops": {"type": "integer"},
                                "seq_gaps": {"type": "integer"}, "bytes": {"type": "integer"},
                                "queue_bytes": {"type": "integer"}, "keys": {"type": "object"}}}).encode())
            self._stats_channel = self.w.add_channel(STATS_TOPIC, "json", sid, {"what": "recorder counters"})
        self.w.add_message(self._stats_channel, log_time, log_time, 0, json.dumps(stats).encode())


# -- reading -------------------------------------------------------------------------------------------------------
@dataclass
class Channel:
    id: int
    topic: str
    message_encoding: str
    schema_id: int
    metadata: dict[str, str]
    schema_name: str = ""
    schema_encoding: str = ""
    schema_data: bytes = b""


@dataclass
class Record:
    channel: Channel
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

    def sample(self) -> tuple[bytes, bytes | None]:
        """(payload, attachment) of a ``deepipc-msgpack`` message."""
        return unframe(self.data)


@dataclass
class ReadResult:
    """What ``iter_file`` found besides the messages (filled as it goes)."""

    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    truncated: bool = False
    reason: str = ""
    complete: bool = False  # the footer was reached
    messages: int = 0
    chunks_skipped: int = 0


def _stream(path: str | Path, res: "ReadResult", validate_crcs: bool = True) -> Iterator[Any]:
    """The top-level records of a file (chunks unopened), read without seeking: at a record that cannot be read (a
    file cut short, a corrupt byte) it stops and ``res`` says so, with the reason."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        it = StreamReader(f, emit_chunks=True, validate_crcs=validate_crcs).records
        while True:
            try:
                r = next(it)
            except StopIteration:
                return
            except (McapError, struct.error, ValueError, EOFError, OSError) as e:
                res.truncated = True
                res.reason = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                return
            yield r


def _open_chunk(chunk, res: "ReadResult", validate_crcs: bool = True) -> list | None:
    """The records inside a chunk, or None (with ``res`` saying why) for a corrupt one: the reading stops there as
    for a truncated file."""
    from mcap.stream_reader import breakup_chunk

    try:
        return breakup_chunk(chunk, validate_crc=validate_crcs)
    except Exception as e:  # the library raises several kinds on a corrupt chunk
        res.truncated = True
        res.reason = f"bad chunk: {type(e).__name__}: {e}"
        return None


def _channel(rec, schemas: dict[int, Any]) -> "Channel":
    """A channel record with its schema (empty when the file names none)."""
    s = schemas.get(rec.schema_id)
    return Channel(rec.id, rec.topic, rec.message_encoding, rec.schema_id, dict(rec.metadata),
                   s.name if s else "", s.encoding if s else "", s.data if s else b"")


def iter_file(path: str | Path, result: ReadResult | None = None, *, start_ns: int | None = None,
              topics: set[str] | None = None, validate_crcs: bool = True) -> Iterator[Record]:
    """Messages of an MCAP file in file order (= log-time order for files written by the recorder), read with the
    ``mcap`` library's non-seeking ``StreamReader``: a file cut short (a killed recorder, a full disk) is read up to
    its last complete record and ``result.truncated`` says so, with the reason. Chunks ending before ``start_ns``
    are skipped without decompressing them."""
    from mcap.exceptions import McapError
    from mcap.records import Channel as RChannel, Chunk, Footer, Message, Metadata, Schema

    res = result if result is not None else ReadResult()
    schemas: dict[int, Any] = {}

    def on_record(r):
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, RChannel):
            res.channels[r.id] = _channel(r, schemas)
        elif isinstance(r, Message):
            ch = res.channels.get(r.channel_id)
            if ch is None:
                raise McapError(f"message on unknown channel {r.channel_id}")
            if start_ns is not None and r.log_time < start_ns:
                return None
            if topics is not None and ch.topic not in topics:
                return None
            res.messages += 1
            return Record(ch, r.log_time, r.publish_time, r.sequence, r.data)
        elif isinstance(r, Metadata):
            res.metadata.append((r.name, dict(r.metadata)))
        elif isinstance(r, Footer):
            res.complete = True
        return None

    for r in _stream(path, res, validate_crcs):
        if isinstance(r, Chunk):
            if start_ns is not None and r.message_end_time < start_ns:
                res.chunks_skipped += 1
                continue
            inner = _open_chunk(r, res, validate_crcs)
            if inner is None:
                break
            for ir in inner:
                out = on_record(ir)
                if out is not None:
                    yield out
        else:
            out = on_record(r)
            if out is not None:
                yield out
        if res.complete:
            break


def list_channels(path: str | Path) -> tuple[dict[int, Channel], ReadResult]:
    """Channels and metadata of a file, scanned without decompressing our chunks (the recorder writes schemas and
    channels outside chunks; a file from another writer, e.g. the ``mcap`` library, has them inside chunks, which
    are then opened)."""
    from mcap.records import Channel as RChannel, Chunk, Metadata, Schema

    fast = _from_summary(path)
    if fast is not None:
        return fast.channels, fast
    inside_chunks = not _header_library(path).startswith("deepipc")
    res = ReadResult()
    schemas: dict[int, Any] = {}
    for r in _stream(path, res, validate_crcs=False):  # only names are read here: the messages' reader checks
        recs = [r]
        if isinstance(r, Chunk):
            recs = _open_chunk(r, res, validate_crcs=False) if inside_chunks else []
            if recs is None:
                break
        for x in recs:
            if isinstance(x, Schema):
                schemas[x.id] = x
            elif isinstance(x, RChannel) and x.id not in res.channels:
                res.channels[x.id] = _channel(x, schemas)
            elif isinstance(x, Metadata):
                res.metadata.append((x.name, dict(x.metadata)))
    return res.channels, res


def _from_summary(path: str | Path) -> ReadResult | None:
    """Channels and metadata from the summary section of a complete file, else None."""
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            f.seek(0, 2)
            if f.tell() < 64:
                return None
            f.seek(-8, 2)
            if f.read(8) != MAGIC:
                return None
            f.seek(0)
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                return None
            res = ReadResult(complete=True)
            for cid, c in summary.channels.items():
                s = summary.schemas.get(c.schema_id)
                res.channels[cid] = Channel(cid, c.topic, c.message_encoding, c.schema_id, dict(c.metadata),
                                            s.name if s else "", s.encoding if s else "", s.data if s else b"")
            res.metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
            return res
    except Exception:
        return None


def _header_library(path: str | Path) -> str:
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
        if not head.startswith(MAGIC) or head[8] != OP_HEADER:
            return ""
        off = 8 + 9
        (n,) = _U32.unpack_from(head, off)
        off += 4 + n
        (m,) = _U32.unpack_from(head, off)
        return head[off + 4:off + 4 + m].decode(errors="replace")
    except (OSError, struct.error, IndexError):
        return ""


def metadata_dict(records: list[tuple[str, dict[str, str]]], name: str) -> dict[str, Any] | None:
    """The last metadata record called ``name``, its JSON values decoded."""
    found = None
    for n, d in records:
        if n == name:
            found = d
    if found is None:
        return None
    out = {}
    for k, v in found.items():
        try:
            out[k] = json.loads(v)
        except (ValueError, TypeError):
            out[k] = v
    return out
