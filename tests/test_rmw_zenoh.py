"""rmw_zenoh keys, type hashes, liveliness tokens and the attachment vs the design document.

The fixture (tests/fixtures/rmw_zenoh_design.json) holds the examples of rmw_zenoh's
docs/design.md verbatim, and an attachment laid out byte by byte from its description.
"""

from __future__ import annotations

import json

import pytest

from conftest import FIXTURES
from mfrpinp.ros import rmw_zenoh as rz

FX = json.loads((FIXTURES / "rmw_zenoh_design.json").read_text())


@pytest.mark.parametrize("case", FX["topic_keys"], ids=lambda c: c["key"].split("/")[1])
def test_topic_keys_match_the_design_doc(case):
    key = rz.topic_key(case["domain_id"], case["topic"], case["ros_type"], case.get("hash"))
    assert key == case["key"]


@pytest.mark.parametrize("ros_type", sorted(FX["type_hashes"]))
def test_rihs01_hashes_match_published_ones(ros_type):
    assert rz.type_hash(ros_type) == FX["type_hashes"][ros_type]


def test_our_topics_keys():
    key = rz.topic_key(3, "/mfrpinp/odom", "nav_msgs/msg/Odometry")
    odom_hash = FX["type_hashes"]["nav_msgs/msg/Odometry"]
    assert key == f"3/mfrpinp/odom/nav_msgs::msg::dds_::Odometry_/{odom_hash}"
    assert rz.dds_type_name("sensor_msgs/msg/Imu") == "sensor_msgs::msg::dds_::Imu_"
    assert rz.normalize_topic("imu/data", "/robot1") == "/robot1/imu/data"
    assert rz.normalize_topic("/imu/data", "/robot1") == "/imu/data"  # absolute stays
    assert rz.ros2dds_key("/robot1/imu/data") == "robot1/imu/data"
    for bad in ("", "/", "a//b", "a/", "1abc", "a b", "a/*", "**"):
        with pytest.raises(ValueError):
            rz.normalize_topic(bad)
    with pytest.raises(ValueError):
        rz.topic_key(233, "/x", "std_msgs/msg/String")
    with pytest.raises(ValueError):
        rz.dds_type_name("String")


@pytest.mark.parametrize("case", FX["liveliness"], ids=lambda c: c["kind"])
def test_liveliness_tokens_match_the_design_doc(case):
    if case["kind"] == "NN":
        key = rz.node_token(
            case["domain_id"], case["session_id"], case["node_id"], case["node_name"]
        )
    else:
        key = rz.entity_token(
            case["kind"],
            case["domain_id"],
            case["session_id"],
            case["node_id"],
            case["entity_id"],
            case["node_name"],
            case["topic"],
            case["ros_type"],
            qos=rz.qos_keyexpr(case["depth"]),
        )
    assert key == case["key"]


def test_namespaced_entity_token_mangles_every_slash():
    key = rz.entity_token(
        "MP", 0, "ab", 0, 1, "mfrpinp", "odom", "nav_msgs/msg/Odometry", namespace="/robot1"
    )
    parts = key.split("/")
    assert parts[:9] == ["@ros2_lv", "0", "ab", "0", "1", "MP", "%", "%robot1", "mfrpinp"]
    assert parts[9] == "%robot1%odom" and parts[10] == "nav_msgs::msg::dds_::Odometry_"
    assert rz.qos_keyexpr(5, reliable=False, transient_local=True) == "2:1:,5:,:,:,,"


def test_attachment_layout_is_the_documented_33_bytes():
    a = FX["attachment"]
    att = rz.Attachment(a["sequence_number"], a["source_timestamp_ns"], bytes.fromhex(a["gid_hex"]))
    raw = att.encode()
    assert len(raw) == rz.ATTACHMENT_SIZE == 33
    assert raw.hex() == a["hex"]
    assert rz.Attachment.decode(bytes.fromhex(a["hex"])) == att
    # Negative values are int64 two's complement, as in rmw_zenoh.
    neg = rz.Attachment(-1, -2, bytes(16)).encode()
    assert neg[:8] == b"\xff" * 8 and neg[8:16] == b"\xfe" + b"\xff" * 7
    for bad in (raw[:-1], raw + b"\0", b""):
        with pytest.raises(rz.AttachmentError):
            rz.Attachment.decode(bad)
    with pytest.raises(rz.AttachmentError, match="length byte"):
        rz.Attachment.decode(raw[:16] + b"\x0f" + raw[17:])
    with pytest.raises(ValueError):
        rz.Attachment(0, 0, b"short").encode()
    tok = "@ros2_lv/0/aa/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_/h/::,10:,:,:,,"
    gid = rz.make_gid(tok)
    assert len(gid) == 16 and gid != rz.make_gid(tok.replace("/0/1/", "/0/2/"))


DX = json.loads((FIXTURES / "rmw_zenoh_distros.json").read_text())


def test_humble_keys_and_tokens_carry_type_hash_not_supported():
    h = DX["humble"]
    hash_ = rz.type_hash(h["ros_type"], "humble")
    assert hash_ == rz.HUMBLE_TYPE_HASH == "TypeHashNotSupported"
    assert rz.topic_key(h["domain_id"], h["topic"], h["ros_type"], hash_) == h["key"]
    tok = rz.entity_token("MP", 0, "ab", 0, 1, "n", "/chatter", h["ros_type"], hash_=hash_)
    assert tok.split("/")[11] == "TypeHashNotSupported"
    # Jazzy and later: the RIHS01 hash; an unknown distro is refused.
    odom = "nav_msgs/msg/Odometry"
    assert rz.type_hash(odom, "kilted") == FX["type_hashes"][odom]
    with pytest.raises(ValueError, match="distro"):
        rz.type_hash("nav_msgs/msg/Odometry", "iron")


def test_legacy_77_byte_attachment_is_accepted():
    a = DX["legacy_attachment"]
    raw = bytes.fromhex(a["hex"])
    att = rz.Attachment.decode(raw)
    assert len(raw) == rz.LEGACY_ATTACHMENT_SIZE == 77
    assert (att.sequence_number, att.source_timestamp_ns, att.gid.hex()) == (
        a["sequence_number"],
        a["source_timestamp_ns"],
        a["gid_hex"],
    )
    assert att.encode_legacy() == raw and len(att.encode()) == 33
    bad_key = raw.replace(b"source_gid", b"source_gix")
    for bad in (bad_key, raw[:1] + b"X" + raw[2:], raw[:-17] + b"\x0f" + raw[-16:]):
        with pytest.raises(rz.AttachmentError):
            rz.Attachment.decode(bad)


def test_gid_is_xxh3_128_of_the_token_low_then_high():
    x = DX["xxh3_128"]
    assert rz.make_gid(x["input"]).hex() == x["gid_hex"]
    h = bytes.fromhex(x["hash_hex"])
    assert rz.make_gid(x["input"]) == h[8:][::-1] + h[:8][::-1]  # low64 LE, high64 LE


def test_namespace_is_made_absolute_or_refused():
    from mfrpinp.config import ConfigError, load_config

    cfg = load_config(env={}, overrides=["ros.namespace=robot1"])
    assert cfg.ros.namespace == "/robot1"
    tok = rz.node_token(0, "ab", 0, "mfrpinp", cfg.ros.namespace)
    assert tok.endswith("/NN/%/%robot1/mfrpinp")  # what rcl announces for /robot1
    assert load_config(env={}, overrides=["ros.namespace=/"]).ros.namespace == ""
    for bad in ("1robot", "a//b", "a/"):
        with pytest.raises(ConfigError, match="namespace"):
            load_config(env={}, overrides=[f"ros.namespace={bad}"])
    assert rz.normalize_namespace("a/b") == "/a/b" and rz.normalize_namespace("/") == ""
    with pytest.raises(ValueError):
        rz.normalize_namespace("a b")
    with pytest.raises(ConfigError, match="distro"):
        load_config(env={}, overrides=["ros.distro=iron"])
