"""Crafted messages: each a valid encoding of a key's message type with one thing forged, the way an attacker on
the bus would (the array table above all: the int64 product of a shape that wraps to 0, dtypes numpy cannot view,
offsets outside the payload). Shared by the codec's unit and fuzz tests and the live test, which sends each one to
every key a node consumes."""

from __future__ import annotations

from collections.abc import Callable

import msgpack

from bus import keys as K
from bus import messages as M
from bus.codec import encode

Case = tuple[bytes, bytes | None]


def valid(msg_type: str, version: int | None = None, seq: int = 0, source: str = "crafted") -> Case:
    fields, arrays = M.example(msg_type, version)
    payload, att = encode(msg_type, fields, arrays, seq=seq, stamp_ns=1, source=source, gen=1, version=version)
    return bytes(payload), att


def _meta(msg_type: str, version: int) -> tuple[bytes, dict]:
    """(payload, msgpack part) of a valid message of the type, always with an attachment (an empty table for a
    type without arrays), so the table can be forged whatever the type."""
    payload, att = valid(msg_type, version)
    meta = msgpack.unpackb(att if att is not None else payload)
    if att is None:
        payload, meta["arrays"] = b"", []
    return payload, meta


def _first_array(msg_type: str, version: int) -> tuple[str, M.ArraySpec | None]:
    arrays = M.schema(msg_type, version).arrays
    name = next(iter(arrays), "rgb")  # a type without arrays gets the camera's array name
    return name, arrays.get(name)


def _table(row_for: Callable[[str, str, list, int], list | object], *, payload_bytes: int | None = None):
    """A case whose table is the single row ``row_for(name, dtype, shape, offset)`` built from a plausible one.
    The payload: the valid message's and 256 bytes more, or ``payload_bytes`` zeros."""

    def make(msg_type: str, version: int) -> Case:
        payload, meta = _meta(msg_type, version)
        name, spec = _first_array(msg_type, version)
        dtype = spec.wire_dtype.str if spec is not None else "|u1"
        shape = [2 if isinstance(d, str) else d for d in (spec.shape if spec is not None else ("H", "W", 3))]
        meta["arrays"] = [row_for(name, dtype, shape, 0)]
        payload = bytes(payload_bytes) if payload_bytes is not None else payload + _slack(msg_type, version)
        return payload, msgpack.packb(meta, use_bin_type=True)

    return make


def _slack(msg_type: str, version: int) -> bytes:
    """Room for a forged array after a valid payload (none for a type without arrays: its payload limit is 0, and
    the table's own checks are what a case is after)."""
    return bytes(256) if M.schema(msg_type, version).arrays else b""


def _meta_case(change: Callable[[dict], None]):
    def make(msg_type: str, version: int) -> Case:
        payload, att = valid(msg_type, version)
        meta = msgpack.unpackb(att if att is not None else payload)
        change(meta)
        packed = msgpack.packb(meta, use_bin_type=True)
        return (payload, packed) if att is not None else (packed, None)

    return make


def _deep(meta: dict) -> None:
    node: dict = {}
    meta["fields"]["deep"] = node
    for _ in range(200):
        node["x"] = {}
        node = node["x"]


def _duplicate(msg_type: str, version: int) -> Case:
    payload, meta = _meta(msg_type, version)
    name, spec = _first_array(msg_type, version)
    dtype = spec.wire_dtype.str if spec is not None else "|u1"
    shape = [2 if isinstance(d, str) else d for d in (spec.shape if spec is not None else ("H", "W", 3))]
    meta["arrays"] = [[name, dtype, shape, 0], [name, dtype, shape, 64]]
    return payload + _slack(msg_type, version), msgpack.packb(meta, use_bin_type=True)


def _overlap(msg_type: str, version: int) -> Case:
    payload, meta = _meta(msg_type, version)
    arrays = M.schema(msg_type, version).arrays
    names = list(arrays) if len(arrays) >= 2 else ["rgb", "depth"]
    rows = []
    for n in names[:2]:
        spec = arrays.get(n)
        dtype = spec.wire_dtype.str if spec is not None else "|u1"
        rows.append([n, dtype, [2 if isinstance(d, str) else d for d in (spec.shape if spec else ("H", "W"))], 0])
    meta["arrays"] = rows
    return payload + _slack(msg_type, version), msgpack.packb(meta, use_bin_type=True)


def _oversized(msg_type: str, version: int) -> Case:
    payload, meta = _meta(msg_type, version)
    limit = max(M.max_array_bytes(M.schema(msg_type, version)), K.META_MAX_BYTES)
    return bytes(limit + 1), msgpack.packb(meta, use_bin_type=True)


# name -> builder(msg_type, version) -> (payload, attachment)
CASES: dict[str, Callable[[str, int], Case]] = {
    # the shapes whose int64 product wraps to 0 (the original crash: frombuffer of 0 bytes, reshape fails)
    "shape_wraps_to_zero": _table(lambda n, t, s, o: [n, t, [2**32, 2**32] + s[2:], o]),
    "shape_uint64_max": _table(lambda n, t, s, o: [n, t, [2**64 - 1] + s[1:], o]),
    "shape_negative": _table(lambda n, t, s, o: [n, t, [-1] + s[1:], o]),
    "shape_bool": _table(lambda n, t, s, o: [n, t, [True] * len(s), o]),
    "shape_float": _table(lambda n, t, s, o: [n, t, [2.0] + s[1:], o]),
    "shape_not_a_list": _table(lambda n, t, s, o: [n, t, "2x2", o]),
    "shape_wrong_rank": _table(lambda n, t, s, o: [n, t, s + [1, 1], o]),
    "shape_zero": _table(lambda n, t, s, o: [n, t, [0] * len(s), o]),
    "dtype_V0": _table(lambda n, t, s, o: [n, "V0", s, o]),
    "dtype_object": _table(lambda n, t, s, o: [n, "O", s, o]),
    "dtype_big_endian": _table(lambda n, t, s, o: [n, ">f4", s, o]),
    "dtype_subarray": _table(lambda n, t, s, o: [n, "(1000000000000,)u1", s, o]),
    "dtype_not_a_string": _table(lambda n, t, s, o: [n, 17, s, o]),
    "offset_negative": _table(lambda n, t, s, o: [n, t, s, -64]),
    "offset_float": _table(lambda n, t, s, o: [n, t, s, 0.5]),
    "offset_misaligned": _table(lambda n, t, s, o: [n, t, s, 3]),
    "offset_past_payload": _table(lambda n, t, s, o: [n, t, s, 2**62]),
    "array_past_payload": _table(lambda n, t, s, o: [n, t, s, 0], payload_bytes=3),
    "name_unicode": _table(lambda n, t, s, o: ["ｒｇｂ\u202e", t, s, o]),
    "name_not_a_string": _table(lambda n, t, s, o: [7, t, s, o]),
    "row_too_short": _table(lambda n, t, s, o: [n, t, s]),
    "row_not_a_list": _table(lambda n, t, s, o: {"name": n}),
    "table_not_a_list": _meta_case(lambda m: m.update(arrays={"rgb": 1})),
    "array_listed_twice": _duplicate,
    "arrays_overlap": _overlap,
    "payload_over_limit": _oversized,
    # the msgpack part
    "fields_nested_200_deep": _meta_case(_deep),
    "header_seq_beyond_int64": _meta_case(lambda m: m["header"].update(seq=2**64 - 1)),
    "header_stamp_negative": _meta_case(lambda m: m["header"].update(stamp_ns=-1)),
    "header_source_huge": _meta_case(lambda m: m["header"].update(source="x" * 10_000)),
    "fields_int_key": _meta_case(lambda m: m["fields"].update({5: 1})),
    "fields_ext_type": _meta_case(lambda m: m["fields"].update(t=msgpack.ExtType(5, b"abc"))),
    "fields_timestamp": _meta_case(lambda m: m["fields"].update(t=msgpack.Timestamp(1, 0))),
    "fields_not_a_map": _meta_case(lambda m: m.update(fields=[1, 2])),
}


def build(case: str, msg_type: str, version: int) -> Case:
    return CASES[case](msg_type, version)
