"""The codec against forged bytes: every crafted array-table case on every key, and a property-based fuzz over the
array table, the fields and the bytes of every message type. Decoding may only ever raise MessageError, and what
it accepts is something the encoder would send.

The default run fuzzes a few hundred cases per decoder; the slow run (``deploy/test.sh tests/test_codec_fuzz.py -m
slow -s``) 10,000 per decoder and prints the cases and rejections of each."""

from __future__ import annotations

from collections import Counter

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import crafted
from bus import keys as K
from bus import messages as M
from bus.codec import HEADER_KEYS, MessageError, decode, encode

TYPES = sorted({(s.type, s.version) for s in M.SCHEMAS})
KEY_OF = {(s.msg_type, s.version): s for s in reversed(K.TABLE)}  # a key of each type, where one carries it
ARRAY_NAMES = sorted({n for s in M.SCHEMAS for n in s.arrays})
STATS: dict[str, Counter] = {}


@pytest.mark.parametrize("case", sorted(crafted.CASES))
def test_every_crafted_case_is_a_named_rejection_on_every_key(case):
    for spec in K.TABLE:
        payload, att = crafted.build(case, spec.msg_type, spec.version)
        for kw in ({"key": spec}, {"expect": (spec.msg_type, spec.version)}, {}):
            with pytest.raises(MessageError) as e:
                decode(payload, att, **kw)
            assert e.value.reason and len(str(e.value)) <= 400, (case, spec.name)


def test_the_wrapped_shape_and_v0_dtype_are_named():
    payload, att = crafted.build("shape_wraps_to_zero", "RGBD", 1)
    with pytest.raises(MessageError, match=r"array 'rgb': dimension 0 \(H\) is 4294967296, outside \[1, 1242\]"):
        decode(payload, att, key=K.spec("camera.rgbd"))
    payload, att = crafted.build("dtype_V0", "LocalRoute", 1)
    with pytest.raises(MessageError, match="array table has 1 rows, the schema 0 arrays"):
        decode(payload, att, key=K.spec("route.local"))
    payload, att = crafted.build("dtype_V0", "RGBD", 1)
    with pytest.raises(MessageError, match=r"array 'rgb': dtype 'V0', expected uint8"):
        decode(payload, att, key=K.spec("camera.rgbd"))


def test_payload_as_bytearray_or_memoryview():
    payload, att = crafted.valid("RGBD")
    for p in (payload, bytearray(payload), memoryview(payload), memoryview(bytearray(payload))):
        m = decode(p, att, key=K.spec("camera.rgbd"))
        assert m["rgb"].shape == (4, 6, 3) and m["depth"].dtype == np.dtype("<f4")
    # Every buffer gives read-only views, no copies: in lockstep all subscribers decode the publisher's one
    # bytearray, and a write by one would change what the others see.
    for p in (payload, bytearray(payload), memoryview(bytearray(payload))):
        m = decode(p, att, key=K.spec("camera.rgbd"))
        for a in m.arrays.values():
            assert not a.flags.writeable
            assert np.shares_memory(a, np.frombuffer(p, dtype=np.uint8))
        with pytest.raises(ValueError, match="read-only"):
            m["depth"][0, 0] = 1.0
    strided = memoryview(bytearray(payload) * 2)[::2]
    with pytest.raises(MessageError, match="non-contiguous"):
        decode(strided, att)
    with pytest.raises(MessageError, match="is str, not bytes"):
        decode("not bytes", att)


def test_size_limits_come_from_the_key_table():
    rgbd = K.spec("camera.rgbd")
    assert rgbd.max_array_bytes == M.max_array_bytes(M.schema("RGBD"))
    # a ZED 2K frame (the largest camera mode) fits; an HD720 one is 6.45 MB of it
    assert rgbd.max_array_bytes >= 2208 * 1242 * (3 + 4) > 1280 * 720 * 7
    assert K.spec("control.cmd").max_array_bytes == 0
    big = bytes(K.META_MAX_BYTES + 1)
    with pytest.raises(MessageError, match="more than the key's limit of 65536"):
        decode(big, key=K.spec("control.cmd"))
    payload, att = crafted.valid("RGBD")
    narrow = K.KeySpec("x", "x", "RGBD", 1, 10.0, 1.0, False, max_meta_bytes=len(att) - 1)
    with pytest.raises(MessageError, match="the attachment has"):
        decode(payload, att, key=narrow)


def test_accepted_arrays_keep_to_the_schema_bounds_when_encoding():
    f, _ = M.example("SegLabels")
    with pytest.raises(MessageError, match=r"dimension 1 \(W\) is 2209, outside \[1, 2208\]"):
        encode("SegLabels", f, {"labels": np.zeros((2, 2209), np.uint8)}, seq=0, stamp_ns=0, source="x", gen=0)
    with pytest.raises(MessageError, match="does not fit in 64 bits"):
        encode("DriveCommand", dict(M.example("DriveCommand")[0], plan_seq=2**63), seq=0, stamp_ns=0, source="x",
               gen=0)


# -- the fuzz ------------------------------------------------------------------------------------------------------
# Each case is one draw of a strategy built per message type (few, flat strategies: the fuzz runs 10,000 cases per
# decoder on a shared machine). Depth and size bombs are crafted cases above; the fuzz is after the combinations.
INTS = st.integers(-2**63, 2**64 - 1)  # what msgpack can carry
SCALARS = st.one_of(st.none(), st.booleans(), INTS, st.floats(), st.text(max_size=8), st.binary(max_size=8))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=3),
                   st.dictionaries(st.one_of(st.text(max_size=4), st.integers(0, 3)), SCALARS, max_size=3),
                   st.lists(st.lists(SCALARS, max_size=2), max_size=2))
DIMS = st.one_of(st.integers(-2, 9), st.booleans(), st.floats(), st.none(), st.text(max_size=2),
                 st.sampled_from([0, 3, 720, 1242, 1243, 2208, 2209, 2**31, 2**32, 2**63 - 1, 2**64 - 1]))
DTYPES = st.one_of(st.sampled_from(["|u1", "<f4", ">f4", "=f4", "<u1", "uint8", "float32", "V0", "O", "V8", "|b1",
                                    "<f8", "<U2", "S3", "(2,)u1", "u1,u1", "<M8[ns]", "(1000000000000,)u1"]),
                   st.text(max_size=5), INTS, st.none())
OFFSETS = st.one_of(st.integers(-128, 640), st.sampled_from([0, 64, 128, 2**62, 2**64 - 1, -2**63]), st.floats(),
                    st.none(), st.text(max_size=2))
NAMES = st.one_of(st.sampled_from(ARRAY_NAMES), st.text(max_size=5), INTS)
ROWS = st.one_of(st.tuples(NAMES, DTYPES, st.one_of(st.lists(DIMS, max_size=4), DIMS), OFFSETS).map(list),
                 st.lists(SCALARS, max_size=5), SCALARS)
TABLES = st.one_of(st.lists(ROWS, max_size=3), VALUES)
PAYLOADS = st.one_of(st.none(), st.binary(max_size=640), st.integers(0, 4096))  # None: the valid payload
WRAPS = st.sampled_from([bytes, bytearray, memoryview])


def _edits(schema: M.Schema):
    """Changes to the msgpack part: (where, name, value)."""
    return st.lists(st.tuples(
        st.sampled_from(["fields", "fields", "header", "top", "drop"]),
        st.one_of(st.sampled_from(sorted(schema.fields) + [*HEADER_KEYS, "valid", "arrays"]), st.text(max_size=6)),
        VALUES), min_size=1, max_size=3)


FLIPS = st.lists(st.tuples(st.sampled_from(["set", "cut", "add"]), st.floats(0, 1), st.binary(min_size=1, max_size=9)),
                 min_size=1, max_size=4)


def _apply_edits(meta: dict, edits) -> dict:
    for where, name, value in edits:
        if where in ("fields", "drop") and not isinstance(meta.get("fields"), dict) or \
                where == "header" and not isinstance(meta.get("header"), dict):
            where = "top"  # an earlier change replaced the map
        if where == "fields":
            meta["fields"][name] = value
        elif where == "header":
            meta["header"][name] = value
        elif where == "top":
            meta[name] = value
        else:
            meta["fields"].pop(name, None)
    return meta


def _flip(b: bytes, flips) -> bytes:
    b = bytearray(b)
    for op, where, blob in flips:
        i = int(where * max(0, len(b) - 1))
        if op == "set" and b:
            b[i] = blob[0]
        elif op == "cut":
            del b[i:]
        else:
            b[i:i] = blob
    return bytes(b)


def _cases(msg_type: str, version: int):
    """A strategy of forged (payload, attachment) of one message type."""
    schema = M.schema(msg_type, version)
    payload, att = crafted.valid(msg_type, version)
    packed = att if att is not None else payload
    raw = payload if att is not None else b""

    def meta():
        return msgpack.unpackb(packed)

    def table(t, p, edits=()):
        m = _apply_edits(meta(), edits)
        m["arrays"] = t
        body = raw if p is None else (bytes(p) if isinstance(p, int) else p)
        return body, msgpack.packb(m, use_bin_type=True)

    def fields(edits):
        m = msgpack.packb(_apply_edits(meta(), edits), use_bin_type=True)
        return (payload, m) if att is not None else (m, None)

    def flipped(which, flips):
        if att is not None and which:
            return payload, _flip(att, flips)
        return _flip(payload, flips), att

    return st.one_of(
        st.builds(table, TABLES, PAYLOADS),
        st.builds(table, TABLES, PAYLOADS, _edits(schema)),
        st.builds(fields, _edits(schema)),
        st.builds(flipped, st.booleans(), FLIPS))


def _check_accepted(m, msg_type: str, version: int) -> None:
    schema = M.schema(msg_type, version)
    for name, a in m.arrays.items():
        spec = schema.arrays[name]
        assert a.dtype == spec.wire_dtype and a.ndim == len(spec.shape)
        assert all(1 <= d <= b for d, b in zip(a.shape, spec.max_shape))
    # what the decoder accepts, the encoder would have sent
    encode(m.type, m.fields, m.arrays, seq=m.seq, stamp_ns=m.stamp_ns, source=m.source, gen=m.gen, valid=m.valid,
           version=m.version)


def _fuzz(msg_type: str, version: int, n: int) -> None:
    key = KEY_OF.get((msg_type, version))
    kw = {"key": key} if key is not None else {"expect": (msg_type, version)}
    stats = STATS.setdefault(f"{msg_type} v{version}", Counter())

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
    @given(_cases(msg_type, version), WRAPS)
    def run(case, wrap):
        payload, att = case
        stats["cases"] += 1
        for i, how in enumerate((kw, {})):  # as a node decodes (the key's type and limits), and as a tool does
            try:
                m = decode(wrap(payload), att, **how)
            except MessageError as e:
                assert e.reason
                stats["rejected"] += i == 0
            else:
                _check_accepted(m, msg_type, version)

    run()
    print(f"\ncodec fuzz {msg_type} v{version}: {stats['cases']} cases, {stats['rejected']} rejected", flush=True)


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    if STATS:
        print("\ncodec fuzz: decoder, cases, rejected")
        for name, c in sorted(STATS.items()):
            print(f"  {name:18s} {c['cases']:7d} {c['rejected']:7d}")


@pytest.mark.parametrize("msg_type, version", TYPES, ids=[f"{t}v{v}" for t, v in TYPES])
def test_fuzz_decoder(msg_type, version):
    _fuzz(msg_type, version, 200)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("msg_type, version", TYPES, ids=[f"{t}v{v}" for t, v in TYPES])
def test_fuzz_decoder_10k(msg_type, version):
    _fuzz(msg_type, version, 10_000)
