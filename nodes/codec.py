"""Message codec: msgpack maps with a header, large arrays as raw bytes.

Wire layout (both halves are plain msgpack / raw bytes, so any language can read them):

* a message without arrays: payload = msgpack ``{"header": H, "valid": bool, "fields": {...}}``, no attachment;
* a message with arrays: payload = the arrays' raw C-order bytes, concatenated (each start aligned to 64 bytes);
  attachment = the same msgpack map plus ``"arrays": [[name, dtype, shape, offset], ...]``.

Packing a multi-megabyte array inside msgpack costs ~10x the raw path, hence the split.

``H`` is ``{"type": str, "ver": int, "seq": int, "stamp_ns": int, "source": str, "gen": int}``: message type and
version, a per-publisher sequence number, the capture time (wall-clock ns), the publishing process's source id
and its generation (changes whenever the process restarts, so consumers can reset what depends on it).

Decoding validates everything against the schema in ``nodes.messages``; a bad message raises ``MessageError``
whose text names what is wrong. Fields unknown to the schema are kept (fields are only ever added; a breaking
change bumps the version, and a version mismatch is rejected).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from nodes import messages as M

ALIGN = 64
HEADER_KEYS = ("type", "ver", "seq", "stamp_ns", "source", "gen")


class MessageError(ValueError):
    """A message that cannot be accepted; ``str(err)`` names the reason."""

    def __init__(self, reason: str, msg_type: str | None = None):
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


def _check_field(name: str, v: Any, f: M.Field) -> Any:
    if f.kind in ("float", "int"):
        return _check_number(name, v, f)
    if f.kind == "bool":
        if not isinstance(v, bool):
            raise MessageError(f"field {name!r}: expected true/false, got {type(v).__name__}")
        return v
    if f.kind == "str":
        if not isinstance(v, str):
            raise MessageError(f"field {name!r}: expected a string, got {type(v).__name__}")
        if f.choices is not None and v not in f.choices:
            raise MessageError(f"field {name!r}: {v!r} is not one of {', '.join(map(repr, f.choices))}")
        return v
    if f.kind == "vec":
        return _check_vec(name, v, f)
    if f.kind == "map":
        if not isinstance(v, dict):
            raise MessageError(f"field {name!r}: expected a map, got {type(v).__name__}")
        return v
    if f.kind == "list":
        if not isinstance(v, (list, tuple)):
            raise MessageError(f"field {name!r}: expected a list, got {type(v).__name__}")
        return list(v)
    raise AssertionError(f"schema kind {f.kind!r}")


def _check_array(name: str, a: np.ndarray, s: M.ArraySpec) -> None:
    if a.dtype != np.dtype(s.dtype):
        raise MessageError(f"array {name!r}: dtype {a.dtype}, expected {s.dtype}")
    if a.ndim != len(s.shape):
        raise MessageError(f"array {name!r}: {a.ndim} dimensions, expected {len(s.shape)} ({s.shape})")
    for i, (have, want) in enumerate(zip(a.shape, s.shape)):
        if isinstance(want, int) and have != want:
            raise MessageError(f"array {name!r}: dimension {i} is {have}, expected {want}")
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
           version: int | None = None, check: bool = True) -> tuple[bytes | bytearray, bytes | None]:
    """Returns (payload, attachment); the payload of a message with arrays is a bytearray (one copy of the
    arrays, which Zenoh's put accepts without another). Validates first (``check``) so that a bug shows at the publisher with a
    named reason instead of as a rejected message at every consumer."""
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
    table, offset = [], 0
    contiguous = {}
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        contiguous[name] = a
        table.append([name, a.dtype.str, list(a.shape), offset])
        offset += -(-a.nbytes // ALIGN) * ALIGN
    buf = bytearray(offset)
    for (name, _, _, off), a in zip(table, contiguous.values()):
        if a.nbytes:
            np.frombuffer(buf, dtype=np.uint8, count=a.nbytes, offset=off)[:] = a.reshape(-1).view(np.uint8)
    meta["arrays"] = table
    return buf, msgpack.packb(meta, use_bin_type=True)


def _unpack(b: bytes, where: str) -> Any:
    try:
        return msgpack.unpackb(b, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several types for truncated or garbage input
        raise MessageError(f"malformed msgpack in the {where}: {e}") from None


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
    for k in ("ver", "seq", "stamp_ns", "gen"):
        if isinstance(h[k], bool) or not isinstance(h[k], int) or h[k] < 0:
            raise MessageError(f"header.{k}: expected a non-negative integer, got {h[k]!r}")
    return h


def decode(payload: bytes | bytearray | memoryview, attachment: bytes | None = None, *,
           expect: tuple[str, int] | None = None) -> Message:
    """Decodes and validates one message; ``expect`` = (type, version) the key carries."""
    meta = _unpack(bytes(attachment) if attachment is not None else bytes(payload),
                   "attachment" if attachment is not None else "payload")
    h = _header(meta)
    if expect is not None and (h["type"], h["ver"]) != tuple(expect):
        raise MessageError(f"wrong type: the key carries {expect[0]} v{expect[1]}, "
                           f"this message is {h['type']} v{h['ver']}")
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
    arrays: dict[str, np.ndarray] = {}
    if attachment is not None:
        arrays = _arrays(meta.get("arrays"), payload, schema.type)
    elif "arrays" in meta:
        raise MessageError("array table present but no attachment", schema.type)
    fields = validate(schema, fields, arrays, valid)
    return Message(h["type"], h["ver"], h["seq"], h["stamp_ns"], h["source"], h["gen"], valid, fields, arrays)


def _arrays(table: Any, payload: bytes | bytearray | memoryview, msg_type: str) -> dict[str, np.ndarray]:
    if not isinstance(table, list):
        raise MessageError("array table missing from the attachment", msg_type)
    buf = memoryview(payload).cast("B") if not isinstance(payload, bytes) else payload
    out = {}
    for row in table:
        if not (isinstance(row, list) and len(row) == 4):
            raise MessageError(f"bad array table row {row!r}", msg_type)
        name, dtype, shape, offset = row
        try:
            dt = np.dtype(dtype)
            shape = tuple(int(d) for d in shape)
            if dt.hasobject or any(d < 0 for d in shape) or not isinstance(offset, int) or offset < 0:
                raise ValueError
        except (TypeError, ValueError):
            raise MessageError(f"array {name!r}: bad dtype/shape/offset {dtype!r} {shape!r} {offset!r}",
                               msg_type) from None
        count = int(np.prod(shape)) if shape else 1
        nbytes = count * dt.itemsize
        if offset + nbytes > len(buf):
            raise MessageError(f"array {name!r}: payload too short (needs {nbytes} bytes at offset {offset}, "
                               f"payload has {len(buf)})", msg_type)
        out[str(name)] = np.frombuffer(buf, dtype=dt, count=count, offset=offset).reshape(shape)
    return out
