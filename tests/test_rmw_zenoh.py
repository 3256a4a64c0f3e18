"""rmw_zenoh keys, type hashes, liveliness tokens and the attachment vs the design document.

The fixture tests/fixtures/rmw_zenoh_design.json holds the examples of rmw_zenoh's
docs/design.md verbatim, and an attachment laid out byte by byte from its description;
tests/fixtures/rmw_zenoh_distros.json one case per ``ros.distro`` laid out from rmw_zenoh_cpp's
released sources (the release tags and commits it names), in both attachment layouts.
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
CASE = DX["case"]
NO_FIXTURE = ("lyrical",)
"""ros.distro values without a case of their own in the fixture: Lyrical is only noted there
(rmw_zenoh_cpp 0.10.3-0.10.5, Rolling 0.10.x's layout), and is written as Rolling."""
FIXTURE_DISTROS = [d for d in rz.DISTROS if d not in NO_FIXTURE]
LAYOUTS = [(d, k) for d in FIXTURE_DISTROS for k in sorted(DX["distros"][d]["attachments"])]


def test_every_distro_has_a_fixture_from_named_upstream_releases():
    """Each ros.distro's fixture names the rmw_zenoh releases (tag and commit) it was laid out
    from, and the attachment layout each release writes (Lyrical: only noted, see
    NO_FIXTURE)."""
    assert sorted(DX["distros"]) == sorted(FIXTURE_DISTROS)
    assert "lyrical 0.10.3-0.10.5 (same layout as rolling 0.10.x)" in DX["not_available"]
    for d, fx in DX["distros"].items():
        assert fx["checked"], d
        for rel in fx["checked"]:
            assert rel["tag"].startswith(f"release/{d}/rmw_zenoh_cpp/{rel['version']}-")
            assert len(rel["commit"]) == 40 and rel["attachment"] in fx["attachments"]
            assert rel["version"] in fx["attachments"][rel["attachment"]]["versions"]


@pytest.mark.parametrize("distro", FIXTURE_DISTROS)
def test_keys_tokens_and_gid_match_each_distros_upstream_layout(distro):
    fx = DX["distros"][distro]
    c = CASE
    hash_ = rz.type_hash(c["ros_type"], distro)
    assert hash_ == fx["type_hash"]
    assert rz.dds_type_name(c["ros_type"]) == c["dds_type"]
    assert rz.topic_key(c["domain_id"], c["topic"], c["ros_type"], hash_) == fx["topic_key"]
    ns = rz.normalize_namespace(c["namespace"].lstrip("/"))  # relative in the config
    node = rz.node_token(c["domain_id"], c["zid"], c["node_id"], c["node_name"], ns)
    assert node == fx["node_token"]
    pub = rz.entity_token(
        "MP",
        c["domain_id"],
        c["zid"],
        c["node_id"],
        c["publisher_id"],
        c["node_name"],
        "chatter",  # relative: joins the node's namespace, as rcl expands it
        c["ros_type"],
        namespace=ns,
        qos=rz.qos_keyexpr(c["qos"]["depth"]),
        hash_=hash_,
    )
    assert rz.qos_keyexpr(c["qos"]["depth"]) == c["qos_keyexpr"]
    assert pub == fx["publisher_token"]
    assert rz.make_gid(pub).hex() == fx["gid_hex"]


@pytest.mark.parametrize(("distro", "layout"), LAYOUTS, ids=lambda v: str(v))
def test_attachments_of_each_distros_releases_are_read_and_written(distro, layout):
    fx = DX["distros"][distro]
    a = fx["attachments"][layout]
    raw = bytes.fromhex(a["hex"])
    assert len(raw) == a["size"] == {"compact": 33, "legacy": 77}[layout]
    att = rz.Attachment.decode(raw)
    assert att == rz.Attachment(
        CASE["sequence_number"], CASE["source_timestamp_ns"], bytes.fromhex(fx["gid_hex"])
    )
    assert (att.encode() if layout == "compact" else att.encode_legacy()) == raw


@pytest.mark.parametrize("layout", ["compact", "legacy"])
def test_attachment_layouts_are_zenohs_own_serializer(layout):
    """Both layouts are what zenoh's ext serializer (eclipse-zenoh, the library rmw_zenoh's
    zenoh::ext::Serializer wraps) makes of the fields rmw_zenoh serialises, in that order."""
    import zenoh
    from zenoh.ext import Int64, UInt8, z_deserialize, z_serialize

    att = rz.Attachment(7, 1700000000123456789, bytes(range(16)))
    seq, stamp = Int64(att.sequence_number), Int64(att.source_timestamp_ns)
    gid = [UInt8(b) for b in att.gid]  # std::array<uint8_t, 16>: a length-prefixed sequence
    if layout == "compact":
        fields, ours = (seq, stamp, gid), att.encode()
    else:
        fields = ("sequence_number", seq, "source_timestamp", stamp, "source_gid", gid)
        ours = att.encode_legacy()
    theirs = z_serialize(fields).to_bytes()
    assert ours == theirs
    assert rz.Attachment.decode(theirs) == att
    if layout == "compact":
        back = z_deserialize(tuple[Int64, Int64, list[UInt8]], zenoh.ZBytes(ours))
        assert (back[0], back[1], bytes(back[2])) == (7, 1700000000123456789, att.gid)
    else:
        back = z_deserialize(tuple[str, Int64, str, Int64, str, list[UInt8]], zenoh.ZBytes(ours))
        assert back[0::2] == ("sequence_number", "source_timestamp", "source_gid")


def test_humble_type_hash_and_unknown_distros():
    assert rz.type_hash("nav_msgs/msg/Odometry", "humble") == rz.HUMBLE_TYPE_HASH
    odom = "nav_msgs/msg/Odometry"
    assert rz.type_hash(odom, "kilted") == rz.type_hash(odom, "rolling") == FX["type_hashes"][odom]
    with pytest.raises(ValueError, match="distro"):
        rz.type_hash(odom, "iron")


def test_malformed_legacy_attachments_are_refused():
    raw = bytes.fromhex(DX["distros"]["jazzy"]["attachments"]["legacy"]["hex"])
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


def test_lyrical_is_accepted_and_hashed_as_rolling():
    """``ros.distro=lyrical`` (rmw_zenoh_cpp 0.10.x): accepted, with Rolling's RIHS01 hashes in
    keys and tokens (the fixture has no Lyrical case of its own to compare with)."""
    from mfrpinp.config import load_config

    assert load_config(env={}, overrides=["ros.distro=lyrical"]).ros.distro == "lyrical"
    odom = "nav_msgs/msg/Odometry"
    assert rz.type_hash(odom, "lyrical") == rz.type_hash(odom, "rolling") != rz.HUMBLE_TYPE_HASH


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_the_bridge_announces_and_publishes_in_the_configured_distros_format(distro):
    """ros.distro and a relative ros.namespace through the real bridge, on one isolated Zenoh
    session: the key it publishes on, the liveliness tokens it declares and the GID in every
    attachment are the fixture's (the session's own Zenoh id in place of the fixture's)."""
    import threading

    import xxhash
    import zenoh

    from conftest import wait_for
    from mfrpinp.bus.counters import Counters
    from mfrpinp.config import load_config

    cfg = load_config(
        env={},
        overrides=[
            "ros.enabled=true",
            f"ros.distro={distro}",
            "ros.namespace=robot1",
            f"ros.node_name={CASE['node_name']}",
            f"ros.depth={CASE['qos']['depth']}",
        ],
    )
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    fx = DX["distros"][distro]
    from mfrpinp.ros.bridge import RosBridge

    with zenoh.open(conf) as session:
        bridge = RosBridge(session, cfg.ros, Counters())
        zid = bridge.session_id
        got: list[zenoh.Sample] = []
        lock = threading.Lock()

        def on_sample(s: zenoh.Sample) -> None:
            with lock:
                got.append(s)

        sub = session.declare_subscriber(fx["topic_key"], on_sample)
        try:
            pub = bridge.publisher("chatter", CASE["ros_type"])
            assert pub.key == fx["topic_key"]
            tokens = {
                str(r.ok.key_expr)
                for r in session.liveliness().get("@ros2_lv/**", timeout=2.0)
                if r.ok is not None
            }
            want = {fx["node_token"].replace(CASE["zid"], zid)}
            want.add(fx["publisher_token"].replace(CASE["zid"], zid))
            assert tokens == want
            pub.put(b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00\x00")  # std_msgs/String "hi"
            wait_for(lambda: len(got) >= 1, 5.0, "the bridge's sample")
            with lock:
                raw = got[0].attachment.to_bytes()
            att = rz.Attachment.decode(raw)
            assert len(raw) == 33 and att.sequence_number == 1  # rmw_zenoh's first is 1
            h = xxhash.xxh3_128(fx["publisher_token"].replace(CASE["zid"], zid).encode())
            v = h.intdigest()
            assert att.gid == (v & (2**64 - 1)).to_bytes(8, "little") + (v >> 64).to_bytes(
                8, "little"
            )
        finally:
            sub.undeclare()
            bridge.close()
