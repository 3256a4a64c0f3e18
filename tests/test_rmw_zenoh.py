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
    gid = rz.make_gid("aa", 1)
    assert len(gid) == 16 and gid == rz.make_gid("aa", 1) != rz.make_gid("aa", 2)
