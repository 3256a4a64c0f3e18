"""A minimal client of the Foxglove WebSocket protocol (spec: foxglove/ws-protocol), as a
Foxglove app speaks it: it reads serverInfo and advertise, subscribes, and decodes the binary
messageData frames with the schemas the server advertised (protobuf descriptors, ros2msg text
through rosbags, JSON). Shared by tests/test_foxglove.py and the compose run
(tests/compose_run.py), which checks the compose ``foxglove`` service with it."""

from __future__ import annotations

import base64
import json
import math
import struct
import time
from collections.abc import Callable
from typing import Any

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # what current clients offer


def _no_constants(name: str) -> float:
    raise AssertionError(f"non-finite number {name} in a JSON message")


class FoxgloveClient:
    """A minimal client of the Foxglove WebSocket protocol (spec: foxglove/ws-protocol)."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self._connect = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10, max_size=64 << 20)
        self.ws: Any = None
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.server_info: dict | None = None
        self._sub_topic: dict[int, str] = {}
        self._decoders: dict[str, Callable[[bytes], Any]] = {}
        self.received: dict[str, list[Any]] = {}

    def __enter__(self) -> FoxgloveClient:
        self.ws = self._connect.__enter__()
        assert self.ws.subprotocol == "foxglove.sdk.v1"
        return self

    def __exit__(self, *exc: object) -> None:
        self._connect.__exit__(*exc)

    def _handle_text(self, text: str) -> None:
        msg = json.loads(text)
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    def pump(self, timeout_s: float = 0.2) -> None:
        """Read frames for up to ``timeout_s``; store decoded messageData per topic."""
        from websockets.exceptions import ConnectionClosed

        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            except ConnectionClosed as exc:
                raise AssertionError(f"the server closed the connection: {exc}") from None
            if isinstance(frame, str):
                self._handle_text(frame)
                continue
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            assert log_time > 0
            topic = self._sub_topic[sub_id]
            self.received.setdefault(topic, []).append(self._decoders[topic](frame[13:]))

    def wait_advertised(self, topics: list[str], timeout_s: float = 20.0) -> None:
        def have() -> bool:
            self.pump(0.1)
            return self.server_info is not None and all(t in self.channels for t in topics)

        _wait(have, timeout_s, f"serverInfo and the advertisement of {topics}")

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            ch = self.channels[topic]
            sub_id = len(self._sub_topic) + 1
            self._sub_topic[sub_id] = topic
            self._decoders[topic] = _decoder(ch)
            subs.append({"id": sub_id, "channelId": ch["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, topic: str) -> list[Any]:
        return self.received.get(topic, [])


def _decoder(ch: dict) -> Callable[[bytes], Any]:
    """Decode a channel's payloads with the schema the server advertised for it."""
    enc, schema_enc, name = ch["encoding"], ch["schemaEncoding"], ch["schemaName"]
    if enc == "json":
        assert schema_enc == "jsonschema"
        json.loads(ch["schema"])  # a JSON schema
        return lambda b: json.loads(b, parse_constant=_no_constants)
    if enc == "protobuf":
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        assert schema_enc == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        return cls.FromString
    if enc == "cdr":
        from rosbags.typesys import Stores, get_typestore
        from rosbags.typesys.msg import get_types_from_msg

        assert schema_enc == "ros2msg"
        # Register the advertised definition in a fresh store: decoding then depends on
        # what the server said, not on a definition this test already had.
        store = get_typestore(Stores.EMPTY)
        text = ch["schema"]
        parts = text.split("=" * 80 + "\n")
        types = get_types_from_msg(parts[0], name)
        for part in parts[1:]:
            head, _, body = part.partition("\n")
            assert head.startswith("MSG: ")
            dep = head.removeprefix("MSG: ").strip()
            pkg, _, msg = dep.partition("/")
            types.update(get_types_from_msg(body, f"{pkg}/msg/{msg}"))
        store.register(types)
        return lambda b: store.deserialize_cdr(b, name)
    raise AssertionError(f"unexpected encoding {enc}")


def yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def _wait(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
