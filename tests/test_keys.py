"""The key table is the single source of keys: consistent with the schemas, unique, parseable."""

import pytest

from conftest import REPO
from bus import keys as K
from bus import messages as M


def test_every_key_names_a_known_schema_and_sane_budget():
    for s in K.TABLE:
        M.schema(s.msg_type, s.version)  # raises if unknown
        if s.rate_hz > 0:
            assert s.stale_s is not None and s.stale_s >= 1.0 / s.rate_hz, s.name
        assert s.qos.congestion in ("block", "drop") and s.qos.priority


def test_keys_are_scoped_and_matched():
    k = K.key("camera.rgbd", "whill7")
    assert k == "ipc/v1/whill7/sensor/camera/rgbd"
    assert K.match(k, "whill7").name == "camera.rgbd"
    assert K.match(k, "*").name == "camera.rgbd"
    assert K.match(k, "other") is None
    st = K.key("node.status", "whill7", node="camera")
    assert K.match(st, "whill7").name == "node.status"
    assert K.resolve("node.status", "v") == "ipc/v1/v/node/*/status"
    assert K.resolve("ipc/v1/**") == "ipc/v1/**"


def test_bad_segments_are_refused():
    with pytest.raises(ValueError, match="vehicle"):
        K.key("gnss.fix", "a/b")
    with pytest.raises(KeyError, match="needs node"):
        K.key("node.status", "v")
    with pytest.raises(KeyError, match="unknown key"):
        K.spec("nope")


def test_liveliness_round_trip():
    k = K.liveliness_key("imu", 1234, "w1")
    assert K.parse_liveliness(k) == ("w1", "imu", 1234)
    assert K.parse_liveliness("ipc/v1/w1/sensor/gnss/fix") is None


def test_replay_prefix_never_matches_live_keys():
    k = K.key("gnss.fix", "w1", prefix="replay/" + K.PREFIX)
    assert K.match(k, "w1") is None


def test_markdown_lists_every_key():
    md = K.markdown()
    for s in K.TABLE:
        assert f"`{s.suffix}`" in md


def test_the_readme_holds_the_key_table_as_deepipc_keys_prints_it():
    """README.md's table is ``deepipc keys``'s output pasted: a key added, changed or removed shows here first."""
    readme = (REPO / "README.md").read_text()
    missing = [ln for ln in K.markdown().splitlines() if ln not in readme.splitlines()]
    assert not missing, "README.md's key table differs from `deepipc keys`; paste its output. Lines not there:\n" \
        + "\n".join(missing)
    assert K.markdown() in readme, "README.md's key table has the rows of `deepipc keys` but not in its order"
