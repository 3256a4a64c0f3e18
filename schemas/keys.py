"""Zenoh key expressions of the system, all under ``<prefix>/<robot_id>/``.

============================  ==================  =====================================
key (after the robot base)    message             publisher
============================  ==================  =====================================
``sensors/wheels``            Wheels              sensors
``sensors/imu``               Imu                 sensors
``sensors/odom/<source>``     Odometry            sensors (source: icp, vo, wheel)
``state/groundtruth``         FusedState          groundtruth
``state/estimate``            Estimate            inference
``model/weights``             Weights             trainer (latest is queryable)
``model/quantile``            Quantile            calibrator (latest is queryable)
``health/<service>``          Health              every service
``alive/<service>``           (liveliness token)  every service
============================  ==================  =====================================

Chunks of the prefix, the robot id and service names must match ``[A-Za-z0-9_][A-Za-z0-9_.-]*``
(at most 64 characters): no wildcards (``*``, ``$``, ``#``, ``?``), no ``/`` inside a robot id
or service name, no empty chunks. The prefix may have several chunks (``lab/mfrpinp``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .fields import Message
from .messages import ODOM_SOURCES, Estimate, FusedState, Health, Imu, Odometry, Wheels
from .model_messages import Quantile, Weights

_CHUNK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}")

MESSAGE_FOR_KEY: dict[str, type[Message]] = {
    "sensors/wheels": Wheels,
    "sensors/imu": Imu,
    **{f"sensors/odom/{s}": Odometry for s in ODOM_SOURCES},
    "state/groundtruth": FusedState,
    "sim/truth": FusedState,
    "state/estimate": Estimate,
    "model/weights": Weights,
    "model/quantile": Quantile,
    "health/*": Health,
}
"""Key suffix (after ``<prefix>/<robot_id>/``) → message type; ``*`` stands for one chunk."""


def _check_chunk(what: str, chunk: str) -> str:
    if not isinstance(chunk, str) or _CHUNK.fullmatch(chunk) is None:
        raise ValueError(
            f"{what} {chunk!r} is not a valid key chunk ([A-Za-z0-9_][A-Za-z0-9_.-]*, "
            "at most 64 chars; no wildcards, '/', '@', spaces or empty chunks)"
        )
    return chunk


def message_type_for_suffix(suffix: str) -> type[Message] | None:
    """Message type of a key suffix such as ``"sensors/imu"`` or ``"health/trainer"``.

    None for suffixes that carry no schema message (e.g. ``alive/...``) or are unknown.
    """
    exact = MESSAGE_FOR_KEY.get(suffix)
    if exact is not None:
        return exact
    head, sep, last = suffix.rpartition("/")
    if sep and _CHUNK.fullmatch(last):
        return MESSAGE_FOR_KEY.get(f"{head}/*")
    return None


@dataclass(frozen=True, slots=True)
class Keys:
    """Key-expression builder for one robot: ``Keys("mfrpinp", "sim0").imu`` →
    ``"mfrpinp/sim0/sensors/imu"``. Raises :class:`ValueError` for an invalid prefix or id."""

    prefix: str = "mfrpinp"
    robot_id: str = "sim0"

    def __post_init__(self) -> None:
        if not isinstance(self.prefix, str):
            raise ValueError(f"prefix must be a str, got {type(self.prefix).__name__}")
        for chunk in self.prefix.split("/"):
            _check_chunk("prefix chunk", chunk)
        _check_chunk("robot_id", self.robot_id)

    @property
    def base(self) -> str:
        """``<prefix>/<robot_id>``."""
        return f"{self.prefix}/{self.robot_id}"

    def _key(self, suffix: str) -> str:
        return f"{self.prefix}/{self.robot_id}/{suffix}"

    @property
    def wheels(self) -> str:
        return self._key("sensors/wheels")

    @property
    def imu(self) -> str:
        return self._key("sensors/imu")

    def odom(self, source: str) -> str:
        """``sensors/odom/<source>``; source is one of ``icp``, ``vo``, ``wheel``."""
        if source not in ODOM_SOURCES:
            raise ValueError(f"odometry source {source!r} not in {ODOM_SOURCES}")
        return self._key(f"sensors/odom/{source}")

    @property
    def groundtruth(self) -> str:
        return self._key("state/groundtruth")

    @property
    def sim_truth(self) -> str:
        """The simulator's true state (source "sim-truth"): for dashboards and evaluation only;
        no estimator subscribes to it."""
        return self._key("sim/truth")

    @property
    def estimate(self) -> str:
        return self._key("state/estimate")

    @property
    def weights(self) -> str:
        return self._key("model/weights")

    @property
    def quantile(self) -> str:
        return self._key("model/quantile")

    def health(self, service: str) -> str:
        """``health/<service>``."""
        return self._key(f"health/{_check_chunk('service', service)}")

    def health_all(self) -> str:
        """Selector of every service's health: ``health/*``."""
        return self._key("health/*")

    def liveliness(self, service: str) -> str:
        """Liveliness token of a service: ``<prefix>/<robot_id>/alive/<service>``."""
        return self._key(f"alive/{_check_chunk('service', service)}")

    def liveliness_all(self) -> str:
        """Selector of every liveliness token of this robot: ``alive/*``."""
        return self._key("alive/*")

    def all(self) -> str:
        """Everything of this robot: ``<prefix>/<robot_id>/**``."""
        return self._key("**")

    def split(self, key: str) -> tuple[str, str] | None:
        """``(robot_id, suffix)`` of a concrete key under this prefix (any robot), else None."""
        head = f"{self.prefix}/"
        if not key.startswith(head):
            return None
        robot, sep, suffix = key[len(head) :].partition("/")
        if not sep or not suffix or _CHUNK.fullmatch(robot) is None:
            return None
        return robot, suffix

    def message_type(self, key: str) -> type[Message] | None:
        """Message type published on a concrete key (of any robot under this prefix), or None
        if the key carries no schema message (liveliness) or is not one of ours."""
        parts = self.split(key)
        return None if parts is None else message_type_for_suffix(parts[1])


__all__ = ["MESSAGE_FOR_KEY", "Keys", "message_type_for_suffix"]
