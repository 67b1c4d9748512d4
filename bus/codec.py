"""Message codec: msgpack maps with a header, large arrays as raw bytes.

Wire layout (both halves are plain msgpack / raw bytes, so any language can read them):

* a message without arrays: payload = msgpack ``{"header": H, "valid": bool, "fields": {...}}``, no attachment;
* a message with arrays: payload = the arrays' raw C-order bytes, concatenated (each start aligned to 64 bytes);
  attachment = the same msgpack map plus ``"arrays": [[name, dtype, shape, offset], ...]``.

Packing a multi-megabyte array inside msgpack costs ~10x the raw path, hence the split.

``H`` is ``{"type": str, "ver": int, "seq": int, "stamp_ns": int, "source": str, "gen": int}``: message type and
version, a per-publisher sequence number, the capture time (wall-clock ns), the publishing process's source id
and its generation (changes whenever the process restarts, so consumers can reset what depends on it).

Decoding validates everything against the schema in ``bus.messages``; a bad message raises ``MessageError``
whose text names what is wrong, and nothing else: the bytes come from the network (see "decoding untrusted bytes"
below for what is checked before anything is allocated). An array's dtype on the wire is the schema's, exactly as
``numpy.dtype.str`` spells it little-endian (``"|u1"``, ``"<f4"``); its offset is a multiple of 64, its
dimensions within the schema's bounds, and arrays do not overlap. Fields unknown to the schema are kept (fields
are only ever added; a breaking change bumps the version, and a version mismatch is rejected).

Arrays are checked by their metadata (dtype, shape, bounds, byte length), which is what keeps a consumer safe;
their values are scanned only where a bound on them is part of the schema (``max_value``: class ids that index
tables). A decoded array is a read-only view of the payload, never a copy: a 6.5 MB frame costs no copy past the
one out of Zenoh, and no consumer can change what another sees (write into a copy: ``np.array(m["rgb"])``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from bus import keys as K
from bus import messages as M

ALIGN = M.ARRAY_ALIGN
HEADER_KEYS = ("type", "ver", "seq", "stamp_ns", "source", "gen")
INT64_MAX = 2**63 - 1  # header integers and int fields: consumers keep stamps, sequence numbers in int64


class MessageError(ValueError):
    """A message that cannot be accepted; ``str(err)`` names the reason."""

    def __init__(self, reason: str, msg_type: str | None = None):
        if len(reason) > 300:  # reasons quote untrusted bytes; they go to logs and heartbeats
            reason = reason[:297] + "..."
        super().__init__(f"{msg_type}: {reason}" if msg_type else reason)
        self.reason = reason
        self.msg_type = msg_type


@dataclass
class Message:
    type: str
    version: int
    seq: int
    stamp_ns: int
    source: str
    gen: int
    valid: bool
    fields: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Any:
        if name in self.fields:
            return self.fields[name]
        if name in self.arrays:
            return self.arrays[name]
        raise KeyError(f"{self.type} has no field or array {name!r}")

    def get(self, name: str, default: Any = None) -> Any:
        try:
            return self[name]
        except KeyError:
            return default

    @property
    def header(self) -> dict[str, Any]:
        return {"type": self.type, "ver": self.version, "seq": self.seq, "stamp_ns": self.stamp_ns,
                "source": self.source, "gen": self.gen}

    def summary(self) -> dict[str, Any]:
        """A JSON-friendly view: header, valid, fields, and arrays summarised (dtype, shape, min/max/mean)."""
        out: dict[str, Any] = {"header": self.header, "valid": self.valid, **self.fields}
        for name, a in self.arrays.items():
            out[name] = summarise_array(a)
        return out


def summarise_array(a: np.ndarray) -> dict[str, Any]:
    s: dict[str, Any] = {"dtype": str(a.dtype), "shape": list(a.shape)}
    if a.size:
        if np.issubdtype(a.dtype, np.floating):
            finite = np.isfinite(a)
            s["finite_fraction"] = round(float(finite.mean()), 4)
            if finite.any():
                v = a[finite]
                s.update(min=float(v.min()), max=float(v.max()), mean=round(float(v.mean()), 4))
        else:
            s.update(min=int(a.min()), max=int(a.max()), mean=round(float(a.mean()), 4))
    return s


# ---------------------------------------------------------------------------------------------------------------
# validation


def _check_number(name: str, v: Any, f: M.Field) -> float | int:
    if f.kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageError(f"field {name!r}: expected an integer, got {type(v).__name__}")
        if not -INT64_MAX - 1 <= v <= INT64_MAX:  # consumers keep stamps and counters in int64
            raise MessageError(f"field {name!r}: {v} does not fit in 64 bits")
    else:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MessageError(f"field {name!r}: expected a number, got {type(v).__name__}")
        v = float(v)
        if math.isnan(v):
            if not f.allow_nan:
                raise MessageError(f"field {name!r}: NaN not allowed")
            return v
        if math.isinf(v) and not f.allow_nan:
            raise MessageError(f"field {name!r}: infinity not allowed")
    if f.lo is not None and v < f.lo:
        raise MessageError(f"field {name!r}: {v} below the minimum {f.lo}")
    if f.hi is not None and v > f.hi:
        raise MessageError(f"field {name!r}: {v} above the maximum {f.hi}")
    return v


def _check_vec(name: str, v: Any, f: M.Field) -> list:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise MessageError(f"field {name!r}: expected numbers of shape {f.shape}") from None
    if a.dtype == object or (f.shape is not None and a.shape != tuple(f.shape)):
        raise MessageError(f"field {name!r}: expected shape {f.shape}, got {a.shape}")
    if not f.allow_nan and not np.isfinite(a).all():
        raise MessageError(f"field {name!r}: NaN or infinity not allowed")
    if f.lo is not None and (a < f.lo).any():
        raise MessageError(f"field {name!r}: value below the minimum {f.lo}")
    if f.hi is not None and (a > f.hi).any():
        raise MessageError(f"field {name!r}: value above the maximum {f.hi}")
    return a.tolist()


def _check_type(name: str, v: Any, types: type | tuple[type, ...], what: str) -> Any:
    if not isinstance(v, types):
        raise MessageError(f"field {name!r}: expected {what}, got {type(v).__name__}")
    return v


def _check_field(name: str, v: Any, f: M.Field) -> Any:
    if f.kind in ("float", "int"):
        return _check_number(name, v, f)
    if f.kind == "bool":
        return _check_type(name, v, bool, "true/false")
    if f.kind == "str":
        _check_type(name, v, str, "a string")
        if f.choices is not None and v not in f.choices:
            raise MessageError(f"field {name!r}: {v!r} is not one of {', '.join(map(repr, f.choices))}")
        return v
    if f.kind == "vec":
        return _check_vec(name, v, f)
    if f.kind == "map":
        return _check_type(name, v, dict, "a map")
    if f.kind == "list":
        return list(_check_type(name, v, (list, tuple), "a list"))
    raise AssertionError(f"schema kind {f.kind!r}")


def _check_array(name: str, a: np.ndarray, s: M.ArraySpec) -> None:
    if a.dtype != np.dtype(s.dtype):
        raise MessageError(f"array {name!r}: dtype {a.dtype}, expected {s.dtype}")
    if a.ndim != len(s.shape):
        raise MessageError(f"array {name!r}: {a.ndim} dimensions, expected {len(s.shape)} ({s.shape})")
    for i, (have, want, bound) in enumerate(zip(a.shape, s.shape, s.max_shape)):
        if isinstance(want, int) and have != want:
            raise MessageError(f"array {name!r}: dimension {i} is {have}, expected {want}")
        if not 1 <= have <= bound:
            raise MessageError(f"array {name!r}: dimension {i} ({want}) is {have}, outside [1, {bound}]")
    if s.max_value is not None and a.size and int(a.max()) > s.max_value:
        raise MessageError(f"array {name!r}: value {int(a.max())} above the maximum {s.max_value}")


def validate(schema: M.Schema, fields: dict[str, Any], arrays: dict[str, np.ndarray], valid: bool) -> dict:
    """Checks fields and arrays against the schema; returns the normalised fields (floats as float, vecs as
    lists). Unknown fields pass through untouched."""
    out = dict(fields)
    for name, f in schema.fields.items():
        if name not in fields or fields[name] is None:
            if f.required:
                raise MessageError(f"field {name!r} missing", schema.type)
            out.pop(name, None)
            continue
        try:
            out[name] = _check_field(name, fields[name], f)
        except MessageError as e:
            raise MessageError(e.reason, schema.type) from None
    for name, s in schema.arrays.items():
        if name not in arrays:
            if s.required:
                raise MessageError(f"array {name!r} missing", schema.type)
            continue
        try:
            _check_array(name, arrays[name], s)
        except MessageError as e:
            raise MessageError(e.reason, schema.type) from None
    extra = set(arrays) - set(schema.arrays)
    if extra:
        raise MessageError(f"unknown array(s) {', '.join(sorted(extra))}", schema.type)
    if schema.check is not None:
        problem = schema.check(out, arrays, valid)
        if problem:
            raise MessageError(problem, schema.type)
    return out


# ---------------------------------------------------------------------------------------------------------------
# encode / decode


def encode(msg_type: str, fields: dict[str, Any], arrays: dict[str, np.ndarray] | None = None, *,
           seq: int, stamp_ns: int, source: str, gen: int, valid: bool = True,
           version: int | None = None, check: bool = True) -> tuple[bytes, bytes | None]:
    """Returns (payload, attachment), both ``bytes``; the payload of a message with arrays is one copy of the
    arrays, joined (``bytes.join`` of views of them and their padding: no zero-filled buffer written over, which
    took half the time of a 6.5 MB frame's encode). Validates first (``check``) so that a bug shows at the
    publisher with a named reason instead of as a rejected message at every consumer."""
    schema = M.schema(msg_type, version)
    arrays = arrays or {}
    if check:
        fields = validate(schema, fields, arrays, bool(valid))
    meta: dict[str, Any] = {
        "header": {"type": schema.type, "ver": schema.version, "seq": int(seq), "stamp_ns": int(stamp_ns),
                   "source": str(source), "gen": int(gen)},
        "valid": bool(valid),
        "fields": fields,
    }
    if not arrays:
        return msgpack.packb(meta, use_bin_type=True), None
    table, parts, offset = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        table.append([name, a.dtype.str, list(a.shape), offset])
        parts.append(memoryview(a.reshape(-1).view(np.uint8)))
        pad = -a.nbytes % ALIGN
        if pad:
            parts.append(bytes(pad))
        offset += a.nbytes + pad
    meta["arrays"] = table
    return b"".join(parts), msgpack.packb(meta, use_bin_type=True)


# ---------------------------------------------------------------------------------------------------------------
# decoding untrusted bytes
#
# Everything below reads bytes from the bus, which anyone on the network can write (DESIGN.md, rule 9). Nothing
# here may raise anything but MessageError, and nothing is allocated or viewed from a number before that number
# has been checked with Python integers against the schema: sizes against the key's limits, dtypes against the
# schema's exact wire dtype, shapes against the schema's dimensions and bounds, offsets against the payload.

# Nesting of maps and lists inside "fields". The deepest in use is 3 (a heartbeat's inputs > name > status);
# msgpack's own limit (1024) is far above what a consumer's recursion (json.dumps, repr) should meet.
MAX_DEPTH = 8
# Strings in the header end up in logs and heartbeats.
MAX_HEADER_STR = 256
# Readable names of the wire dtype strings, for rejection reasons (an untrusted string is never given to np.dtype).
_DTYPE_NAMES = {np.dtype(t).newbyteorder("<").str: t for t in (
    "bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "float16", "float32",
    "float64")}


def _short(v: Any, n: int = 60) -> str:
    """``repr`` of an untrusted value, cut short: a forged message must not fill the log."""
    try:
        r = repr(v)
    except RecursionError:  # a list nested ~1000 deep, which msgpack allows
        return f"<{type(v).__name__} nested too deeply to show>"
    return r if len(r) <= n else r[: n - 3] + "..."


def _bytes_like(b: Any, where: str) -> bytes | bytearray | memoryview:
    if isinstance(b, (bytes, bytearray)):
        return b
    if isinstance(b, memoryview):
        if not b.c_contiguous:
            raise MessageError(f"the {where} is a non-contiguous buffer")
        return b if b.format == "B" and b.ndim == 1 else b.cast("B")
    raise MessageError(f"the {where} is {type(b).__name__}, not bytes")


def _unpack(b: bytes | bytearray | memoryview, where: str, limit: int) -> Any:
    if len(b) > limit:
        raise MessageError(f"the {where} has {len(b)} bytes, more than the key's limit of {limit}")
    try:
        # The lengths msgpack may allocate are bounded by the input anyway; ext types (timestamps, custom) are
        # never part of a message, so none is accepted.
        return msgpack.unpackb(b, raw=False, strict_map_key=True, max_str_len=limit, max_bin_len=limit,
                               max_array_len=limit, max_map_len=limit, max_ext_len=0)
    except msgpack.StackError:
        raise MessageError(f"malformed msgpack in the {where}: nested too deeply") from None
    except Exception as e:  # msgpack raises several types for truncated or garbage input
        raise MessageError(f"malformed msgpack in the {where}: {_short(str(e), 120)}") from None


def _check_fields_tree(fields: dict) -> None:
    """Walks the maps and lists inside ``fields`` once (no recursion): nesting depth and string map keys (msgpack
    also allows bytes keys, which JSON, and so every tool that prints a message, cannot take). Leaves need no
    check: msgpack yields only None, bool, int, float, str and bytes once ext types are refused. The rest of the
    msgpack part is read by name and checked where it is read."""
    stack = [(fields, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise MessageError(f"maps and lists in the fields nested deeper than {MAX_DEPTH}")
        if type(node) is dict:
            for k, v in node.items():
                if type(k) is not str:
                    raise MessageError(f"map key {_short(k)} in the fields is not a string")
                if type(v) is dict or type(v) is list:
                    stack.append((v, depth + 1))
        else:
            stack.extend((v, depth + 1) for v in node if type(v) is dict or type(v) is list)


def _header(meta: Any) -> dict[str, Any]:
    if not isinstance(meta, dict):
        raise MessageError(f"message is not a msgpack map (got {type(meta).__name__})")
    h = meta.get("header")
    if not isinstance(h, dict):
        raise MessageError("header missing")
    for k in HEADER_KEYS:
        if k not in h:
            raise MessageError(f"header.{k} missing")
    for k in ("type", "source"):
        if not isinstance(h[k], str):
            raise MessageError(f"header.{k}: expected a string")
        if len(h[k]) > MAX_HEADER_STR:
            raise MessageError(f"header.{k}: longer than {MAX_HEADER_STR} characters")
    for k in ("ver", "seq", "stamp_ns", "gen"):
        v = h[k]
        if type(v) is not int or not 0 <= v <= INT64_MAX:
            raise MessageError(f"header.{k}: expected an integer in [0, 2**63), got {_short(v)}")
    return h


def decode(payload: bytes | bytearray | memoryview, attachment: bytes | bytearray | memoryview | None = None, *,
           expect: tuple[str, int] | None = None, key: K.KeySpec | None = None) -> Message:
    """Decodes and validates one message from untrusted bytes. ``key``: the key-table entry it arrived on (its
    type, version and size limits); else ``expect`` = (type, version) and the limits of the largest key.

    Raises only ``MessageError``, whatever the bytes: a failure the checks did not foresee is still a named
    rejection, never a crash of the consumer."""
    try:
        return _decode(payload, attachment, expect, key)
    except MessageError:
        raise
    except Exception as e:  # a case the checks below missed (a bug): still only this message's rejection
        raise MessageError(f"undecodable message ({type(e).__name__}: {_short(str(e), 120)})") from None


def _decode(payload: Any, attachment: Any, expect: tuple[str, int] | None, key: K.KeySpec | None) -> Message:
    if key is not None:
        expect = (key.msg_type, key.version)
    max_meta = key.max_meta_bytes if key is not None else K.META_MAX_BYTES
    payload = _bytes_like(payload, "payload")
    if attachment is not None:
        attachment = _bytes_like(attachment, "attachment")
        meta = _unpack(attachment, "attachment", max_meta)
    else:
        meta = _unpack(payload, "payload", max_meta)
    h = _header(meta)
    if expect is not None and (h["type"], h["ver"]) != tuple(expect):
        raise MessageError(f"wrong type: the key carries {expect[0]} v{expect[1]}, "
                           f"this message is {h['type'][:60]} v{h['ver']}")
    try:
        schema = M.schema(h["type"], h["ver"])
    except KeyError as e:
        raise MessageError(str(e.args[0])) from None
    valid = meta.get("valid")
    if not isinstance(valid, bool):
        raise MessageError("'valid' missing or not true/false", schema.type)
    fields = meta.get("fields")
    if not isinstance(fields, dict):
        raise MessageError("'fields' missing or not a map", schema.type)
    try:
        _check_fields_tree(fields)
    except MessageError as e:
        raise MessageError(e.reason, schema.type) from None
    arrays: dict[str, np.ndarray] = {}
    if attachment is not None:
        limit = key.max_array_bytes if key is not None else M.max_array_bytes(schema)
        arrays = _arrays(meta.get("arrays"), payload, schema, limit)
    elif "arrays" in meta:
        raise MessageError("array table present but no attachment", schema.type)
    fields = validate(schema, fields, arrays, valid)
    return Message(h["type"], h["ver"], h["seq"], h["stamp_ns"], h["source"], h["gen"], valid, fields, arrays)


def _arrays(table: Any, payload: bytes | bytearray | memoryview, schema: M.Schema,
            limit: int) -> dict[str, np.ndarray]:
    """The arrays of the table, as read-only views of the payload, whatever buffer it is: no copy, and no
    consumer can change what another consumer of the same payload sees (in lockstep every subscriber of a key
    decodes the publisher's one bytearray). A consumer that writes into one gets numpy's ``ValueError:
    assignment destination is read-only``; one that needs to change an array copies it. Every row is checked,
    and the rows against each other, before the first view is made."""
    t = schema.type
    if not isinstance(table, list):
        raise MessageError("array table missing from the attachment", t)
    if len(payload) > limit:
        raise MessageError(f"payload of {len(payload)} bytes, more than the {limit} its arrays may take", t)
    if len(table) > len(schema.arrays):
        raise MessageError(f"array table has {len(table)} rows, the schema {len(schema.arrays)} arrays", t)
    n = len(payload)
    rows: dict[str, tuple[np.dtype, tuple[int, ...], int, int]] = {}
    for i, row in enumerate(table):
        if type(row) is not list or len(row) != 4:
            raise MessageError(f"array table row {i}: expected [name, dtype, shape, offset], got {_short(row)}", t)
        name, dtype, shape, offset = row
        if type(name) is not str:
            raise MessageError(f"array table row {i}: the name is not a string", t)
        spec = schema.arrays.get(name)
        if spec is None:
            raise MessageError(f"unknown array {_short(name)}", t)
        if name in rows:
            raise MessageError(f"array {name!r} listed twice", t)
        wire = spec.wire_dtype
        if dtype != wire.str:
            shown = _DTYPE_NAMES.get(dtype, _short(dtype)) if isinstance(dtype, str) else type(dtype).__name__
            raise MessageError(f"array {name!r}: dtype {shown}, expected {spec.dtype} ({wire.str!r})", t)
        if type(shape) is not list or len(shape) != len(spec.shape) or any(type(d) is not int for d in shape):
            raise MessageError(f"array {name!r}: shape {_short(shape)} is not {len(spec.shape)} integers "
                               f"{spec.shape}", t)
        for d, (have, want, bound) in enumerate(zip(shape, spec.shape, spec.max_shape)):
            if isinstance(want, int) and have != want:
                raise MessageError(f"array {name!r}: dimension {d} is {have}, expected {want}", t)
            if not 1 <= have <= bound:  # an empty image is no image: no consumer has to handle one
                raise MessageError(f"array {name!r}: dimension {d} ({want}) is {have}, outside [1, {bound}]", t)
        if type(offset) is not int or offset < 0 or offset % ALIGN:
            raise MessageError(f"array {name!r}: offset {_short(offset)} is not a non-negative multiple of {ALIGN}",
                               t)
        nbytes = math.prod(shape) * wire.itemsize  # Python ints: no wrap-around
        if offset + nbytes > n:
            raise MessageError(f"array {name!r}: payload too short (needs {nbytes} bytes at offset {offset}, "
                               f"payload has {n})", t)
        rows[name] = (wire, tuple(shape), offset, nbytes)
    spans = sorted((off, off + nb, name) for name, (_, _, off, nb) in rows.items())
    for (_, end, a), (start, _, b) in zip(spans, spans[1:]):
        if start < end:
            raise MessageError(f"arrays {a!r} and {b!r} overlap in the payload", t)
    buf = payload if isinstance(payload, bytes) else memoryview(payload).toreadonly()
    out = {}
    for name, (wire, shape, offset, nbytes) in rows.items():
        out[name] = np.frombuffer(buf, dtype=wire, count=nbytes // wire.itemsize, offset=offset).reshape(shape)
    return out
