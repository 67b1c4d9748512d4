"""Codec: round trip of every message type, and rejection of malformed input with a named reason."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bus import messages as M
from bus.codec import MessageError, decode, encode

ALL_TYPES = [s.type for s in M.SCHEMAS]


def _enc(t, fields=None, arrays=None, **kw):
    f, a = M.example(t)
    if fields is not None:
        f = fields
    if arrays is not None:
        a = arrays
    return encode(t, f, a, seq=kw.pop("seq", 7), stamp_ns=kw.pop("stamp_ns", 123), source="unit", gen=42, **kw)


@pytest.mark.parametrize("t", ALL_TYPES)
def test_round_trip_every_type(t):
    fields, arrays = M.example(t)
    payload, att = encode(t, fields, arrays, seq=5, stamp_ns=10**18, source="src", gen=99, valid=False)
    m = decode(payload, att, expect=(t, M.schema(t).version))
    assert (m.type, m.seq, m.stamp_ns, m.source, m.gen, m.valid) == (t, 5, 10**18, "src", 99, False)
    for k, v in fields.items():
        assert m.fields[k] == (pytest.approx(v) if isinstance(v, float) else v)
    assert set(m.arrays) == set(arrays)
    for k, a in arrays.items():
        np.testing.assert_array_equal(m.arrays[k], a)
        assert m.arrays[k].dtype == a.dtype


def test_rgbd_frame_round_trip_is_exact_and_arrays_ride_outside_msgpack():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    depth = rng.random((720, 1280), dtype=np.float32) * 40
    depth[0, :3] = [np.nan, np.inf, -np.inf]  # the ZED invalid codes travel unchanged
    f, _ = M.example("RGBD")
    f.update(width=1280, height=720)
    payload, att = encode("RGBD", f, {"rgb": rgb, "depth": depth}, seq=0, stamp_ns=1, source="cam", gen=1)
    assert len(att) < 1024  # metadata only
    assert len(payload) >= rgb.nbytes + depth.nbytes
    m = decode(payload, att, expect=("RGBD", 1))
    np.testing.assert_array_equal(m["rgb"], rgb)
    np.testing.assert_array_equal(m["depth"], depth)


def test_arrays_are_joined_into_bytes_at_aligned_offsets_with_zero_padding():
    f, a = M.example("RGBD")  # rgb 4 x 6 x 3 = 72 bytes, padded to 128; depth 96 bytes, padded to 128
    payload, att = encode("RGBD", f, a | {"rgb": np.full((4, 6, 3), 7, np.uint8)}, seq=0, stamp_ns=1, source="c",
                          gen=1)
    assert type(payload) is bytes and len(payload) == 256
    table = msgpack.unpackb(att)["arrays"]
    assert [(r[0], r[3]) for r in table] == [("rgb", 0), ("depth", 128)]
    assert payload[:72] == bytes([7]) * 72 and payload[72:128] == bytes(56) and payload[224:] == bytes(32)


def _reason(payload, att=None, expect=None):
    with pytest.raises(MessageError) as e:
        decode(payload, att, expect=expect)
    return e.value.reason


def test_truncated_msgpack():
    payload, _ = _enc("DriveCommand")
    assert "malformed msgpack" in _reason(payload[: len(payload) // 2])


def test_garbage_and_non_map():
    assert "malformed msgpack" in _reason(b"\xc1\xc1\xc1")
    assert "not a msgpack map" in _reason(msgpack.packb([1, 2, 3]))
    assert "header missing" in _reason(msgpack.packb({"fields": {}}))


def test_wrong_type_and_wrong_version():
    payload, _ = _enc("GnssFix")
    assert "wrong type" in _reason(payload, expect=("DriveCommand", 1))
    meta = msgpack.unpackb(_enc("DriveCommand")[0])
    meta["header"]["ver"] = 9
    assert "wrong type" in _reason(msgpack.packb(meta), expect=("DriveCommand", 1))
    assert "unsupported version 9 of DriveCommand" in _reason(msgpack.packb(meta))  # even without expect


def test_missing_field_and_missing_header_entry():
    f, _ = M.example("DriveCommand")
    del f["throttle"]
    with pytest.raises(MessageError, match="field 'throttle' missing"):
        encode("DriveCommand", f, seq=0, stamp_ns=0, source="x", gen=0)
    # The same message built by a foreign publisher that skips validation is caught by the consumer.
    payload, _ = encode("DriveCommand", f, seq=0, stamp_ns=0, source="x", gen=0, check=False)
    assert "field 'throttle' missing" in _reason(payload)
    meta = msgpack.unpackb(_enc("DriveCommand")[0])
    del meta["header"]["seq"]
    assert "header.seq missing" in _reason(msgpack.packb(meta))


def test_nan_where_forbidden_and_allowed():
    f, _ = M.example("DriveCommand")
    f["steering"] = math.nan
    payload, _ = encode("DriveCommand", f, seq=0, stamp_ns=0, source="x", gen=0, check=False)
    assert "NaN not allowed" in _reason(payload)
    g, _ = M.example("GnssFix")
    g.update(lat_deg=math.nan, lon_deg=math.nan, fix_quality=0, rtk="none")
    m = decode(encode("GnssFix", g, seq=0, stamp_ns=0, source="x", gen=0, valid=False)[0])
    assert math.isnan(m["lat_deg"]) and not m.valid
    # ...but a fix that says it is valid must have a position
    payload, _ = encode("GnssFix", g, seq=0, stamp_ns=0, source="x", gen=0, valid=True, check=False)
    assert "needs finite lat_deg" in _reason(payload)


def test_out_of_range_and_bad_choice():
    f, _ = M.example("DriveCommand")
    f["throttle"] = 1.5
    assert "above the maximum" in _reason(encode("DriveCommand", f, seq=0, stamp_ns=0, source="x", gen=0,
                                                 check=False)[0])
    w, _ = M.example("WhillState")
    w["applied_source"] = "joystick?"
    assert "is not one of" in _reason(encode("WhillState", w, seq=0, stamp_ns=0, source="x", gen=0, check=False)[0])


def test_wrong_array_size_shape_and_dtype():
    f, a = M.example("RGBD", height=4, width=6)
    payload, att = encode("RGBD", f, a, seq=0, stamp_ns=0, source="x", gen=0)
    assert "payload too short" in _reason(bytes(payload)[:-64], att)
    bad = dict(a, depth=np.zeros((4, 5), np.float32))
    assert "does not match height x width" in _reason(*encode("RGBD", f, bad, seq=0, stamp_ns=0, source="x", gen=0,
                                                              check=False))
    bad = dict(a, rgb=np.zeros((4, 6, 3), np.float32))
    assert "dtype float32, expected uint8" in _reason(*encode("RGBD", f, bad, seq=0, stamp_ns=0, source="x", gen=0,
                                                              check=False))
    lab = {"labels": np.full((4, 6), 25, np.uint8)}
    assert "above the maximum 19" in _reason(*encode("SegLabels", {"camera_seq": 0}, lab, seq=0, stamp_ns=0,
                                                     source="x", gen=0, check=False))
    assert "unknown array 'x'" in _reason(*encode("SegLabels", {"camera_seq": 0}, {"x": np.zeros(2, np.uint8)},
                                                  seq=0, stamp_ns=0, source="x", gen=0, check=False))
    meta = msgpack.unpackb(encode("SegLabels", {"camera_seq": 0}, lab, seq=0, stamp_ns=0, source="x", gen=0,
                                  check=False)[1])
    meta["arrays"] = []
    assert "array 'labels' missing" in _reason(b"", msgpack.packb(meta))


def test_attachment_without_array_table_and_table_without_attachment():
    f, a = M.example("SegLabels")
    payload, att = encode("SegLabels", f, a, seq=0, stamp_ns=0, source="x", gen=0)
    meta = msgpack.unpackb(att)
    assert "array table present but no attachment" in _reason(att)
    del meta["arrays"]
    assert "array table missing" in _reason(payload, msgpack.packb(meta))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.one_of(st.none(), st.binary(max_size=300)))
def test_fuzz_random_bytes_only_ever_raise_message_error(payload, att):
    try:
        decode(payload, att)
    except MessageError as e:
        assert e.reason


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(ALL_TYPES), st.data())
def test_fuzz_mutated_valid_messages_only_ever_raise_message_error(t, data):
    payload, att = _enc(t)
    target = bytearray(att if att is not None else payload)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(target) - 1))
        target[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        target = target[: data.draw(st.integers(0, len(target)))]
    try:
        if att is not None:
            decode(payload, bytes(target))
        else:
            decode(bytes(target))
    except MessageError as e:
        assert e.reason


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["steering", "throttle", "plan_seq", "extra"]),
                       st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                                 st.text(max_size=3), st.lists(st.integers(-2**63, 2**63 - 1), max_size=2))))
def test_fuzz_field_values_are_validated_never_crash(fields):
    payload, _ = encode("DriveCommand", fields, seq=0, stamp_ns=0, source="x", gen=0, check=False)
    try:
        m = decode(payload, expect=("DriveCommand", 1))
    except MessageError:
        return
    assert -1 <= m["steering"] <= 1 and 0 <= m["throttle"] <= 1 and m["plan_seq"] >= -1
