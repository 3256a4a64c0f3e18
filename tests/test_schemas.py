"""The wire contract: every message round-trips, every class of bad payload gets its kind."""

from __future__ import annotations

import contextlib
import random
import time

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from mfrpinp.schemas import (
    MESSAGE_FOR_KEY,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    DecodeError,
    DecodeErrorKind,
    Estimate,
    FusedState,
    Health,
    Imu,
    Keys,
    Message,
    NamedArray,
    Odometry,
    Quantile,
    Weights,
    Wheels,
    decode,
    encode,
    message_type_for_suffix,
)

NAN, INF = float("nan"), float("inf")


def _cov(n: int) -> np.ndarray:
    a = np.arange(n * n, dtype=float).reshape(n, n) * 1e-3
    return a @ a.T + np.eye(n) * 0.01


def _weights() -> Weights:
    return Weights.from_arrays(
        7,
        "cfg-abc123",
        {
            "enc.w": np.arange(12, dtype=np.float32).reshape(3, 4) / 7,
            "enc.b": np.linspace(-1, 1, 5),
            "steps": np.array([1, 2, 3], dtype=np.int64),
            "scalar": np.array(2.5),
            "empty": np.zeros((0, 3), dtype=np.float32),
        },
        meta={"epoch": 3, "loss": 0.125, "note": "hi"},
        stamp_ns=5_000_000_000,
    )


SAMPLES: list[Message] = [
    Wheels(stamp_ns=20_000_000, seq=1, omega=(1.5, -2.25)),
    Imu(stamp_ns=1, seq=2, gyro=np.array([0.1, 0.2, 0.3]), accel=[0.0, 0.0, 9.81], mag=None),
    Imu(stamp_ns=1, seq=3, gyro=(0, 0, 1), accel=(0, 0, 9.81), mag=np.array([0.3, 0.0, -0.5])),
    Odometry(stamp_ns=100, seq=0, source="icp", pose=(1.0, 2.0, 0.5), pose_cov=_cov(3)),
    Odometry(
        stamp_ns=200,
        seq=4,
        source="vo",
        pose=np.array([1.0, 2.0, -3.1]),
        pose_cov=_cov(3),
        twist=(0.5, 0.01, 0.2),
        twist_cov=np.eye(3) * 0.02,
    ),
    FusedState(stamp_ns=3, seq=9, mean=np.arange(6.0), cov=_cov(6), source="ukf"),
    Estimate(
        stamp_ns=40,
        seq=5,
        target_stamp_ns=60,
        mean=np.arange(6.0) / 3,
        std_raw=np.full(6, 0.1),
        std=np.full(6, 0.1) * 1.7,
        q_hat=1.7,
        model_version=3,
        quantile_version=2,
        mode="learned",
        latency_us=812.5,
    ),
    Estimate(
        stamp_ns=0,
        seq=0,
        target_stamp_ns=20,
        mean=np.zeros(6),
        std_raw=np.ones(6),
        std=np.ones(6),
        q_hat=1.0,
        mode="physics",
    ),
    _weights(),
    Quantile(stamp_ns=1, seq=1, version=1, alpha=0.1, q_hat=1.3, n=0, mode="split"),
    Quantile(
        stamp_ns=2,
        seq=2,
        version=2,
        alpha=0.05,
        q_hat=2.1,
        n=500,
        coverage_joint=0.93,
        coverage_per_state=np.full(6, 0.95),
        mode="aci",
    ),
    Health(
        stamp_ns=10,
        seq=1,
        service="trainer",
        status="ok",
        uptime_s=12.5,
        counters={"rx:mfrpinp/sim0/sensors/imu": 10},
        gauges={"loss": 0.5},
        info={"device": "cpu"},
    ),
]


def _raw(t: str, d: dict, v: int = SCHEMA_VERSION) -> bytes:
    return msgpack.packb({"t": t, "v": v, "d": d}, use_bin_type=True)


def _fields(msg: Message) -> dict:
    return msg.model_dump(mode="python", exclude={"v"})


def _kind(data: bytes, expected: type[Message] | None = None, **kw) -> DecodeErrorKind:
    with pytest.raises(DecodeError) as info:
        decode(data, expected, **kw)
    assert isinstance(info.value, ValueError)
    return info.value.kind


WHEELS = _fields(SAMPLES[0])
FUSED = _fields(SAMPLES[5])
ODOM = _fields(SAMPLES[4])


# -- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: Message) -> None:
    data = encode(msg)
    back = decode(data, type(msg))
    assert back == msg
    assert type(back) is type(msg)
    assert decode(data) == msg  # any type
    assert decode(bytearray(data)) == msg
    assert decode(memoryview(data), Message) == msg


def test_every_type_has_a_sample_and_a_key() -> None:
    assert {type(m).__name__ for m in SAMPLES} == set(MESSAGE_TYPES)
    assert set(MESSAGE_FOR_KEY.values()) == set(MESSAGE_TYPES.values())


def test_envelope_layout() -> None:
    env = msgpack.unpackb(encode(SAMPLES[0]), raw=False)
    assert env == {
        "t": "Wheels",
        "v": SCHEMA_VERSION,
        # twist/twist_cov: a wheel odometry's own body twist (optional, None here).
        "d": {
            "stamp_ns": 20_000_000,
            "seq": 1,
            "omega": [1.5, -2.25],
            "twist": None,
            "twist_cov": None,
        },
    }


def test_numpy_inputs_become_plain_floats() -> None:
    imu = SAMPLES[1]
    assert isinstance(imu, Imu)
    assert imu.gyro == (0.1, 0.2, 0.3)
    assert all(type(x) is float for x in imu.gyro)
    fused = SAMPLES[5]
    assert isinstance(fused, FusedState)
    assert np.array_equal(np.array(fused.cov), _cov(6))
    with pytest.raises(ValidationError, match="bad_shape|shape"):
        Imu(stamp_ns=0, seq=0, gyro=np.zeros((3, 1)), accel=np.zeros(3))


def test_constructor_rejects_bad_values() -> None:
    with pytest.raises(ValidationError):
        Wheels(stamp_ns=0, seq=0, omega=(NAN, 0.0))
    with pytest.raises(ValidationError):
        Wheels(stamp_ns=-1, seq=0, omega=(0.0, 0.0))
    with pytest.raises(ValidationError):
        Wheels(v=99, stamp_ns=0, seq=0, omega=(0.0, 0.0))
    with pytest.raises(ValidationError):
        Wheels(stamp_ns=0, seq=0, omega=(0.0, 0.0), extra=1)
    with pytest.raises(ValidationError, match="not symmetric"):
        FusedState(stamp_ns=0, seq=0, mean=np.zeros(6), cov=np.triu(np.ones((6, 6))))
    with pytest.raises(ValidationError, match="negative"):
        FusedState(stamp_ns=0, seq=0, mean=np.zeros(6), cov=-np.eye(6))
    with pytest.raises(ValidationError, match="q_hat"):
        Estimate(
            **{**_fields(SAMPLES[6]), "std": np.full(6, 0.1)}  # not q_hat * std_raw
        )
    with pytest.raises(ValidationError):
        Odometry(**{**ODOM, "twist": None})  # twist_cov without twist
    with pytest.raises(ValidationError):
        Quantile(stamp_ns=0, seq=0, version=0, alpha=1.0, q_hat=1.0, n=0, mode="split")
    msg = SAMPLES[0]
    with pytest.raises(ValidationError):
        msg.seq = 5  # frozen


# -- malformed payloads ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\xc1",  # never-used msgpack byte
        b"\x00\xff\x17random\x99garbage",
        encode(SAMPLES[0])[:-3],  # truncated
        encode(SAMPLES[0]) + b"\x00",  # trailing bytes
        b"\xdd\xff\xff\xff\xff",  # array header claiming 4G items
        b"\xc6\xff\xff\xff\xff",  # bin header claiming 4 GB
        b"\x91" * 100_000 + b"\x00",  # nesting deeper than the unpacker allows
        msgpack.packb(msgpack.ExtType(5, b"xyz")),
        msgpack.packb({"t": "Wheels", "v": 1, "d": msgpack.ExtType(1, b"\0" * 4)}),
        b"\x81\xa1t\xa2\xff\xfe",  # invalid UTF-8 in a str
        b"\x81\x01\x02",  # int map key (strict_map_key)
    ],
)
def test_not_msgpack(data: bytes) -> None:
    assert _kind(data) == "not_msgpack"


@pytest.mark.parametrize(
    "data",
    [
        _raw("Wheels", {"stamp_ns": 1, "seq": 1}),  # missing omega
        _raw("Wheels", {**WHEELS, "foo": 1}),  # extra field
        _raw("Wheels", {**WHEELS, "omega": "fast"}),  # wrong type
        _raw("Wheels", {**WHEELS, "omega": [1.0, "x"]}),  # wrong element type
        _raw("Wheels", {**WHEELS, "stamp_ns": 1.5}),
        _raw("Wheels", {**WHEELS, "stamp_ns": "1"}),
        _raw("Wheels", {**WHEELS, "stamp_ns": -5}),
        _raw("Wheels", {**WHEELS, "stamp_ns": True}),
        _raw("Wheels", {**WHEELS, "v": 1}),  # version belongs in the envelope
        _raw("Wheels", {b"omega": [1.0, 2.0], "stamp_ns": 1, "seq": 1}),  # bytes key
        _raw("Odometry", {**ODOM, "source": "gps"}),
        _raw("Odometry", {**ODOM, "pose_cov": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}),  # asymmetric
        _raw("Health", {**_fields(SAMPLES[-1]), "counters": {"a": 1.5}}),
        _raw("Health", {**_fields(SAMPLES[-1]), "status": "fine"}),
        _raw("Quantile", {**_fields(SAMPLES[9]), "q_hat": 0.0}),
        msgpack.packb([1, 2, 3]),  # envelope not a map
        msgpack.packb({"t": "Wheels", "v": 1}),  # envelope without d
        msgpack.packb({"t": "Wheels", "v": 1, "d": WHEELS, "x": 0}),  # extra envelope key
        msgpack.packb({"t": "Wheels", "v": "1", "d": WHEELS}),
        msgpack.packb({"t": 3, "v": 1, "d": WHEELS}),
        msgpack.packb({"t": "Wheels", "v": 1, "d": [1, 2]}),
    ],
)
def test_bad_field(data: bytes) -> None:
    assert _kind(data) == "bad_field"


@pytest.mark.parametrize(
    "data",
    [
        _raw("Wheels", {**WHEELS, "omega": [1.0, 2.0, 3.0]}),
        _raw("Wheels", {**WHEELS, "omega": [1.0]}),
        _raw("FusedState", {**FUSED, "mean": [0.0] * 5}),  # 5-vector for a 6-state
        _raw("FusedState", {**FUSED, "cov": [[0.0] * 5] * 6}),  # non-square 6x5
        _raw("FusedState", {**FUSED, "cov": [[0.0] * 6] * 5}),  # non-square 5x6
        _raw("Odometry", {**ODOM, "twist_cov": [[1.0, 0.0], [0.0, 1.0]]}),
        _raw("Quantile", {**_fields(SAMPLES[10]), "coverage_per_state": [0.9] * 5}),
        _raw(
            "Weights",
            {
                **_fields(SAMPLES[8]),
                "arrays": {"a": {"dtype": "float32", "shape": [3], "data": b"\0" * 8}},
            },
        ),
    ],
)
def test_bad_shape(data: bytes) -> None:
    assert _kind(data) == "bad_shape"


def _nan_in_cov() -> dict:
    cov = [list(r) for r in FUSED["cov"]]
    cov[2][3] = NAN
    return {**FUSED, "cov": cov}


@pytest.mark.parametrize(
    "data",
    [
        _raw("Estimate", {**_fields(SAMPLES[6]), "q_hat": NAN}),  # scalar NaN
        _raw("Estimate", {**_fields(SAMPLES[6]), "latency_us": INF}),  # scalar Inf
        _raw("Wheels", {**WHEELS, "omega": [1.0, -INF]}),
        _raw("FusedState", _nan_in_cov()),  # NaN inside a matrix
        _raw("Odometry", {**ODOM, "twist_cov": [[INF, 0, 0], [0, 1, 0], [0, 0, 1]]}),
        _raw("Health", {**_fields(SAMPLES[-1]), "gauges": {"loss": NAN}}),
        _raw("Weights", {**_fields(SAMPLES[8]), "meta": {"loss": INF}}),
        _raw("FusedState", {**FUSED, "mean": [NAN] * 5}),  # non-finite wins over shape
    ],
)
def test_non_finite(data: bytes) -> None:
    assert _kind(data) == "non_finite"


def test_non_finite_inside_weights_array() -> None:
    w = _fields(SAMPLES[8])
    bad = np.array([1.0, NAN, 3.0], dtype=np.float32).tobytes()
    w["arrays"] = {"a": {"dtype": "float32", "shape": [3], "data": bad}}
    assert _kind(_raw("Weights", w)) == "non_finite"
    with pytest.raises(ValueError):
        Weights.from_arrays(1, "fp", {"a": np.array([INF])})


def test_unknown_version() -> None:
    assert _kind(_raw("Wheels", WHEELS, v=99)) == "unknown_version"
    assert _kind(_raw("Wheels", WHEELS, v=0)) == "unknown_version"
    assert _kind(_raw("Wheels", WHEELS, v=SCHEMA_VERSION + 1)) == "unknown_version"


def test_a_version_1_message_is_read_as_it_was() -> None:
    """Version 2 added optional fields only (a version-1 reader refuses them as unknown, hence
    the bump): a version-1 sender's messages, which lack them, still decode, to None there."""
    assert SCHEMA_VERSION == 2
    v1_wheels = {"stamp_ns": 5, "seq": 1, "omega": [1.0, 2.0]}
    w = decode(_raw("Wheels", v1_wheels, v=1), Wheels)
    assert w.v == 1 and w.twist is None and w.omega == (1.0, 2.0)
    v1_imu = {"stamp_ns": 5, "seq": 2, "gyro": [0, 0, 0.1], "accel": [0, 0, 9.8], "mag": None}
    assert decode(_raw("Imu", v1_imu, v=1)).yaw is None
    assert msgpack.unpackb(encode(w.model_copy(update={"v": SCHEMA_VERSION})))["v"] == 2


def test_oversize_is_checked_before_unpacking() -> None:
    data = encode(SAMPLES[0])
    assert decode(data, Wheels, max_bytes=len(data)) == SAMPLES[0]
    assert _kind(data, max_bytes=len(data) - 1) == "oversize"
    assert _kind(b"\xc1" * 1000, max_bytes=100) == "oversize"  # garbage, but too big first
    big = encode(SAMPLES[8])
    assert _kind(big, Weights, max_bytes=64) == "oversize"


def test_wrong_type() -> None:
    assert _kind(encode(SAMPLES[0]), Imu) == "wrong_type"
    assert _kind(encode(SAMPLES[5]), Estimate) == "wrong_type"
    assert _kind(_raw("Nope", WHEELS)) == "wrong_type"
    assert _kind(_raw("Message", WHEELS)) == "wrong_type"  # the base class is not on the wire


def test_error_is_informative() -> None:
    with pytest.raises(DecodeError) as info:
        decode(_raw("FusedState", {**FUSED, "mean": [0.0] * 5}), FusedState)
    err = info.value
    assert err.kind is DecodeErrorKind.BAD_SHAPE and err.type_name == "FusedState"
    assert "mean" in str(err) and "bad_shape" in str(err) and f"{err.kind}" == "bad_shape"


def test_programming_errors_are_type_errors() -> None:
    with pytest.raises(TypeError):
        encode({"t": "Wheels"})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode("not bytes")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(encode(SAMPLES[0]), dict)  # type: ignore[arg-type]


# -- weights ---------------------------------------------------------------------------------


def test_weights_arrays_round_trip() -> None:
    w = _weights()
    arrays = w.to_arrays()
    assert list(arrays) == sorted(arrays)
    assert arrays["enc.w"].dtype == np.float32 and arrays["enc.w"].shape == (3, 4)
    assert np.array_equal(arrays["enc.w"], np.arange(12, dtype=np.float32).reshape(3, 4) / 7)
    assert arrays["steps"].dtype == np.int64 and arrays["steps"].tolist() == [1, 2, 3]
    assert arrays["scalar"].shape == () and float(arrays["scalar"]) == 2.5
    assert arrays["empty"].shape == (0, 3)
    arrays["enc.b"][0] = 42.0  # writable copy, message untouched
    assert w.to_arrays()["enc.b"][0] == -1.0
    assert w.verify_hash() and len(w.sha256) == 64 and w.seq == w.version
    back = decode(encode(w), Weights)
    assert back.verify_hash()
    assert all(np.array_equal(back.to_arrays()[k], v) for k, v in w.to_arrays().items())


def test_weights_hash_is_content_only() -> None:
    a = {"x": np.ones(3), "y": np.zeros((2, 2), np.float32)}
    w1 = Weights.from_arrays(1, "fp", a)
    w2 = Weights.from_arrays(2, "other", dict(reversed(a.items())))  # order does not matter
    assert w1.sha256 == w2.sha256
    big_endian = Weights.from_arrays(1, "fp", {"x": np.ones(3, dtype=">f8"), "y": a["y"]})
    assert big_endian.sha256 == w1.sha256
    w3 = Weights.from_arrays(1, "fp", {"x": np.ones(3), "y": np.zeros((4,), np.float32)})
    assert w3.sha256 != w1.sha256  # same bytes, different shape


def test_tampered_weights_fail_the_hash() -> None:
    w = _weights()
    arr = w.arrays["enc.b"]
    tampered_data = bytearray(arr.data)
    tampered_data[3] ^= 0x01
    fields = _fields(w)
    fields["arrays"]["enc.b"] = {**fields["arrays"]["enc.b"], "data": bytes(tampered_data)}
    bad = Weights.model_validate({**fields})
    assert not bad.verify_hash()
    data = encode(bad)
    assert _kind(data, Weights) == "bad_hash"
    assert not decode(data, Weights, verify=False).verify_hash()


def test_weights_byte_length_mismatch() -> None:
    with pytest.raises(ValidationError, match="bytes"):
        NamedArray(dtype="float64", shape=(2, 2), data=b"\0" * 31)
    with pytest.raises(ValidationError):
        NamedArray(dtype="float16", shape=(1,), data=b"\0\0")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unsupported dtype"):
        Weights.from_arrays(1, "fp", {"x": np.ones(3, dtype=np.int32)})
    ok = NamedArray(dtype="int64", shape=[2], data=b"\0" * 16)
    forged = NamedArray.model_construct(dtype="int64", shape=(3,), data=ok.data)
    with pytest.raises(ValueError, match="bytes"):
        forged.to_numpy()


# -- keys ------------------------------------------------------------------------------------


def test_key_layout() -> None:
    k = Keys()
    assert (k.prefix, k.robot_id, k.base) == ("mfrpinp", "sim0", "mfrpinp/sim0")
    assert k.wheels == "mfrpinp/sim0/sensors/wheels"
    assert k.imu == "mfrpinp/sim0/sensors/imu"
    assert k.odom("icp") == "mfrpinp/sim0/sensors/odom/icp"
    assert k.odom("vo") == "mfrpinp/sim0/sensors/odom/vo"
    assert k.groundtruth == "mfrpinp/sim0/state/groundtruth"
    assert k.estimate == "mfrpinp/sim0/state/estimate"
    assert k.weights == "mfrpinp/sim0/model/weights"
    assert k.quantile == "mfrpinp/sim0/model/quantile"
    assert k.health("trainer") == "mfrpinp/sim0/health/trainer"
    assert k.health_all() == "mfrpinp/sim0/health/*"
    assert k.liveliness("inference") == "mfrpinp/sim0/alive/inference"
    assert k.liveliness_all() == "mfrpinp/sim0/alive/*"
    assert k.all() == "mfrpinp/sim0/**"
    assert Keys("lab/mfrpinp", "robot-2").imu == "lab/mfrpinp/robot-2/sensors/imu"


@pytest.mark.parametrize(
    "robot_id", ["*", "**", "a*", "$x", "r#1", "what?", "", "a/b", "a b", "@admin", "-x"]
)
def test_bad_robot_id(robot_id: str) -> None:
    with pytest.raises(ValueError):
        Keys("mfrpinp", robot_id)


@pytest.mark.parametrize("prefix", ["", "mfrpinp/", "/mfrpinp", "a//b", "mf*", "a/$b", "x?"])
def test_bad_prefix(prefix: str) -> None:
    with pytest.raises(ValueError):
        Keys(prefix, "sim0")


def test_bad_key_arguments() -> None:
    k = Keys()
    with pytest.raises(ValueError):
        k.odom("gps")
    with pytest.raises(ValueError):
        k.health("*")
    with pytest.raises(ValueError):
        k.liveliness("a/b")


def test_message_type_for_key() -> None:
    k = Keys()
    assert k.message_type(k.wheels) is Wheels
    assert k.message_type(k.imu) is Imu
    assert k.message_type(k.odom("icp")) is Odometry
    assert k.message_type(k.odom("vo")) is Odometry
    assert k.message_type(k.groundtruth) is FusedState
    assert k.message_type(k.estimate) is Estimate
    assert k.message_type(k.weights) is Weights
    assert k.message_type(k.quantile) is Quantile
    assert k.message_type(k.health("calibrator")) is Health
    assert k.message_type("mfrpinp/robot7/sensors/imu") is Imu  # any robot under the prefix
    assert k.split("mfrpinp/robot7/state/estimate") == ("robot7", "state/estimate")
    assert k.message_type(k.liveliness("trainer")) is None
    assert k.message_type("other/sim0/sensors/imu") is None
    assert k.message_type("mfrpinp/sim0/health/a/b") is None
    assert k.message_type("mfrpinp/sim0") is None
    assert message_type_for_suffix("health/x") is Health
    assert message_type_for_suffix("nope") is None


# -- fuzz ------------------------------------------------------------------------------------


def _random_obj(rng: random.Random, depth: int = 0) -> object:
    choice = rng.randrange(10 if depth < 4 else 6)
    if choice == 0:
        return rng.randint(-(2**63), 2**64 - 1)
    if choice == 1:
        return rng.choice([0.0, -1.5, 1e308, NAN, INF, -INF, rng.random()])
    if choice == 2:
        return rng.choice(["", "Wheels", "t", "v", "d", "omega", "x" * rng.randrange(50)])
    if choice == 3:
        return rng.randbytes(rng.randrange(40))
    if choice == 4:
        return rng.choice([None, True, False])
    if choice == 5:
        return rng.randrange(3)
    if choice in (6, 7):
        return [_random_obj(rng, depth + 1) for _ in range(rng.randrange(8))]
    keys = ["t", "v", "d", "stamp_ns", "seq", "omega", "gyro", "arrays", "mean", "cov"]
    return {
        rng.choice(keys + [str(rng.random())]): _random_obj(rng, depth + 1)
        for _ in range(rng.randrange(6))
    }


def _only_decode_errors(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        decode(data, max_bytes=1 << 16)


def test_fuzz_random_bytes() -> None:
    rng = random.Random(1234)
    for _ in range(2000):
        _only_decode_errors(rng.randbytes(rng.randrange(200)))


def test_fuzz_random_msgpack_objects() -> None:
    rng = random.Random(99)
    names = [*MESSAGE_TYPES, "Nope"]
    for i in range(2000):
        obj = _random_obj(rng)
        if i % 2:  # well-formed envelopes around random bodies reach the validators
            obj = {"t": rng.choice(names), "v": rng.choice([1, 1, 1, 2]), "d": obj}
        _only_decode_errors(msgpack.packb(obj, use_bin_type=True))


def test_fuzz_mutated_valid_messages() -> None:
    rng = random.Random(7)
    encoded = [encode(m) for m in SAMPLES]
    for _ in range(2000):
        data = bytearray(rng.choice(encoded))
        for _ in range(rng.randrange(1, 4)):
            op = rng.randrange(3)
            pos = rng.randrange(len(data))
            if op == 0:
                data[pos] = rng.randrange(256)
            elif op == 1:
                del data[pos:]
            else:
                data.insert(pos, rng.randrange(256))
            if not data:
                break
        _only_decode_errors(bytes(data))


def test_decode_cost_is_small() -> None:
    # not a benchmark: a guard against an accidentally quadratic or pickle-like path
    data = encode(SAMPLES[5])
    t0 = time.perf_counter()
    for _ in range(2000):
        decode(data, FusedState)
    assert (time.perf_counter() - t0) / 2000 < 1e-3
