"""How the system talks: Zenoh bus, security (keys), ROS 2 bridge and IMU mount, Foxglove view."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from mfrpinp.config.base import _Section


class ZenohConfig(_Section):
    """How a service joins the bus. Default: everyone meets at Zenoh's standard port."""

    mode: Literal["peer", "client", "router"] = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    max_payload_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    # Security for the split robot/workstation deployment (docs/deployment.md). Files are read
    # when the session opens, not here: a config may name paths that exist only in a container.
    tls_root_ca: str | None = Field(
        None, description="CA certificate (PEM) that must sign every TLS peer's certificate"
    )
    tls_cert: str | None = Field(
        None,
        description="this node's certificate (PEM); with tls_key: mutual TLS, its CN is "
        "the identity the peer's access control sees",
    )
    tls_key: str | None = Field(None, description="private key (PEM) of tls_cert")
    tls_verify_name: bool = Field(
        True, description="check the listener's certificate names the host it was dialled at"
    )
    user: str | None = Field(
        None, pattern=r"^[A-Za-z0-9_\-]{1,64}$", description="usrpwd user name (an identity)"
    )
    password_file: str | None = Field(None, description="file holding the user's password")
    users_file: str | None = Field(
        None, description="routers: 'user:password' lines of the users allowed to connect"
    )
    access_control_file: str | None = Field(
        None, description="routers: JSON5 file with Zenoh's access_control object"
    )
    lease_ms: int = Field(
        10_000, ge=500, le=600_000, description="link lease: a silent link is closed after it"
    )
    reconnect_max_ms: int = Field(
        4_000, ge=100, le=600_000, description="longest wait between two reconnection attempts"
    )
    close_timeout_s: float = Field(
        3.0,
        gt=0.0,
        le=60.0,
        description="longest wait for the session to close when a service stops; past it the "
        "service logs its threads' stacks and exits without it (a close that hung kept a "
        "container past its 10 s grace period once, which the engine then SIGKILLed)",
    )
    drop_wait_ms: float = Field(
        20.0,
        ge=0.0,
        le=1000.0,
        description="how long a message that may be dropped (the sensors and estimates QoS) "
        "waits for room in a full link queue before it is dropped. Zenoh's 1 ms default lost "
        "4-6 % of the estimates on the router's link to a host-side subscriber in the compose "
        "test (2 cores, six containers: the link's writer was not scheduled within 1 ms); one "
        "50 Hz period is the age at which an estimate is stale anyway",
    )

    @model_validator(mode="after")
    def _endpoints_make_sense(self) -> ZenohConfig:
        for ep in (*self.connect, *self.listen):
            proto, _, rest = ep.partition("/")
            if not rest or proto not in {"tcp", "udp", "tls", "quic", "unixsock-stream", "ws"}:
                raise ValueError(
                    f"endpoint {ep!r} is not of the form proto/address (tcp/host:port)"
                )
            if proto in {"tls", "quic"} and self.tls_root_ca is None:
                raise ValueError(f"endpoint {ep!r} needs zenoh.tls_root_ca (the CA certificate)")
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one connect endpoint")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("zenoh.tls_cert and zenoh.tls_key go together")
        if (self.user is None) != (self.password_file is None):
            raise ValueError("zenoh.user and zenoh.password_file go together")
        return self


class SecurityConfig(_Section):
    """Signed model messages (docs/deployment.md, "Threat model").

    The trainer signs every Weights and the calibrator every Quantile with ``signing_key``
    (Ed25519, PEM, mode 0600; ``mfrpinp keys`` makes a pair); inference accepts only what one
    of ``trusted_keys`` (public keys, PEM; several for a key rotation) signed. Files are read
    when a service starts, not here (a config may name paths that exist only in a container).
    ``require_signatures``: refuse unsigned model messages (inference) and refuse to start
    without a signing key (trainer, calibrator); off only for a bus you fully trust.
    """

    require_signatures: bool = True
    signing_key: str | None = Field(
        None, min_length=1, description="private key (PEM) the trainer/calibrator sign with"
    )
    trusted_keys: tuple[Annotated[str, Field(min_length=1)], ...] = Field(
        (), description="public keys (PEM) whose signatures inference accepts"
    )

    @model_validator(mode="after")
    def _no_duplicate_keys(self) -> SecurityConfig:
        if len(set(self.trusted_keys)) != len(self.trusted_keys):
            raise ValueError("security.trusted_keys lists a file twice")
        return self


_ROS_NAME = r"^(/?[A-Za-z_][A-Za-z0-9_]*)(/[A-Za-z_][A-Za-z0-9_]*)*$"
"""A ROS 2 topic or namespace name: ``/``-separated tokens of ``[A-Za-z0-9_]`` not starting
with a digit, an optional leading ``/``, no empty token and no trailing ``/``."""

RosTopic = Annotated[str, Field(pattern=_ROS_NAME, max_length=255)]


class RosTopics(_Section):
    """ROS 2 topic names (absolute, or relative to ``ros.namespace``); ``""`` disables one.

    ``wheels`` (required) is a ``nav_msgs/Odometry`` (wheel odometry: ω_L, ω_R are recovered
    from its body twist with the robot's r_w and L; the twist and its covariance are kept, see
    ``groundtruth.wheel_odometry``) or a ``sensor_msgs/JointState`` (wheel joint velocities
    [rad/s]), see ``ros.wheels_type``. ``imu`` (``sensor_msgs/Imu``), ``icp`` and ``vo``
    (``nav_msgs/Odometry`` poses of the LiDAR ICP and visual odometry) may be absent.
    ``tf_static`` (``tf2_msgs/TFMessage``) gives the IMU's mounting when a bag has it
    (``ros.imu_mount``). ``estimate`` is where the inference service publishes its estimate as
    ``nav_msgs/Odometry``. ``groundtruth`` is where ``record --ros2`` writes the ground-truth
    UKF's fused states (``state/groundtruth``) as ``nav_msgs/Odometry``, with their covariance;
    the live bridge does not publish it, and no bag is read from it (``--source`` replays the
    sensors and the groundtruth service fuses them again), so its ``bag_topics`` entry is unused.
    ``sim_truth``: the same for the simulator's true state (``sim/truth``, simulated runs
    only; its covariance is zero, the truth is exact), so ROS tools can compare against it.
    """

    imu: RosTopic | Literal[""] = "/imu/data"
    wheels: RosTopic | Literal[""] = "/wheel/odom"
    icp: RosTopic | Literal[""] = "/lidar/odom"
    vo: RosTopic | Literal[""] = "/vo/odom"
    tf_static: RosTopic | Literal[""] = "/tf_static"
    estimate: RosTopic | Literal[""] = "/mfrpinp/odom"
    groundtruth: RosTopic | Literal[""] = "/mfrpinp/groundtruth"
    sim_truth: RosTopic | Literal[""] = "/mfrpinp/sim/truth"


class ImuMountConfig(_Section):
    """Where the IMU sits on the robot (:mod:`mfrpinp.core.imu_mount`), robot_localization-style.

    The filters and the model want a level IMU at ``base_link``'s origin. ``rotation_rpy`` (roll,
    pitch, yaw [rad], fixed axes, as ``static_transform_publisher``) and ``lever_arm_m`` (the
    IMU's origin in ``base_link`` [m]) are the transform ``base_link <- imu``; with ``from_tf``
    a bag's ``/tf_static`` chain from ``ros.child_frame_id`` to the Imu messages' ``frame_id``
    is used instead when it has one. ``remove_gravity`` removes gravity's tilt components with
    the IMU's own orientation (when it publishes one). ``orientation_yaw`` passes that
    orientation on as a heading measurement (fused when ``ukf.sensors.imu.fuse`` has yaw).
    """

    rotation_rpy: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="base_link <- imu rotation: roll, pitch, yaw [rad]"
    )
    lever_arm_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="the IMU's origin in base_link [m]"
    )
    from_tf: bool = Field(True, description="use a bag's /tf_static mounting when it has one")
    remove_gravity: bool = Field(False, description="remove gravity using the IMU orientation")
    gravity_m_s2: float = Field(9.80665, gt=0, le=20)
    orientation_yaw: bool = Field(True, description="pass the IMU's orientation on as yaw")
    alpha_window_s: float = Field(
        0.05, gt=0, le=1, description="angular acceleration (lever arm) differenced over >= this"
    )

    @field_validator("rotation_rpy", "lever_arm_m")
    @classmethod
    def _finite3(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v


class RosConfig(_Section):
    """The optional ROS 2 side (:mod:`mfrpinp.ros`): the bridge and rosbag2 replay.

    ``enabled`` turns the live bridge on in the sensors (ROS in, with ``--source ros``) and
    inference (estimate out) services; off by default, and nothing ROS is imported while it is.
    ``bridge_mode``: ``rmw_zenoh`` speaks rmw_zenoh's wire format (keys
    ``<domain>/<topic>/<type>/<RIHS01 hash>``, the 33-byte attachment, ``@ros2_lv`` liveliness
    tokens so ``ros2 topic list`` sees us); ``ros2dds`` uses zenoh-bridge-ros2dds's plain keys
    (``<topic>`` without the leading ``/``; the bridge does the discovery). ``bag_topics``:
    topics read from rosbag2 files (their own section, with the same defaults as ``topics``).
    """

    enabled: bool = False
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID")
    bridge_mode: Literal["rmw_zenoh", "ros2dds"] = "rmw_zenoh"
    distro: Literal["humble", "jazzy", "kilted", "lyrical", "rolling"] = Field(
        "jazzy",
        description="ROS 2 distribution of the rmw_zenoh peers: humble writes the literal "
        "TypeHashNotSupported where the others write RIHS01 type hashes (keys and tokens); "
        "lyrical (rmw_zenoh 0.10.x) has rolling's layout",
    )
    namespace: RosTopic | Literal[""] = Field(
        "", description="ROS namespace, e.g. /robot1 (robot1 is taken as /robot1, / as none)"
    )
    node_name: str = Field("mfrpinp", pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
    topics: RosTopics = RosTopics()
    bag_topics: RosTopics = RosTopics()
    imu_mount: ImuMountConfig = ImuMountConfig()
    wheels_type: Literal["odometry", "joint_state"] = "odometry"
    left_joints: tuple[str, ...] = Field(
        ("left_wheel_joint",), min_length=1, description="JointState names averaged into ω_L"
    )
    right_joints: tuple[str, ...] = Field(
        ("right_wheel_joint",), min_length=1, description="JointState names averaged into ω_R"
    )
    frame_id: str = Field("odom", min_length=1, max_length=128, description="estimate frame")
    child_frame_id: str = Field("base_link", min_length=1, max_length=128)
    depth: int = Field(10, ge=1, le=10000, description="QoS history depth advertised")
    max_payload_bytes: int = Field(
        1024 * 1024, ge=1024, description="larger CDR payloads are refused before decoding"
    )
    unknown_variance: float = Field(
        1e6,
        gt=0,
        description="variance written for the states we do not estimate (z, roll,"
        " pitch and their rates) in nav_msgs/Odometry covariances",
    )

    @field_validator("namespace", mode="before")
    @classmethod
    def _absolute_namespace(cls, v: Any) -> Any:
        # rcl always holds an absolute namespace; a relative one in a token would be one that
        # no ROS node ever announces. (The name's syntax is checked after this.)
        if not isinstance(v, str) or v in ("", "/"):
            return "" if v == "/" else v
        return v if v.startswith("/") else "/" + v

    @model_validator(mode="after")
    def _wheels(self) -> RosConfig:
        for name, topics in (("topics", self.topics), ("bag_topics", self.bag_topics)):
            if not topics.wheels:
                raise ValueError(f"ros.{name}: the wheels topic is required")
        return self

    def topics_for_bags(self) -> RosTopics:
        """The topics read from rosbag2 files."""
        return self.bag_topics


class FoxgloveConfig(_Section):
    """The live view (``mfrpinp foxglove``, ``up --foxglove``): the robot's keys over the
    Foxglove WebSocket protocol. Frames are ``ros.frame_id`` / ``ros.child_frame_id``.

    ``url``: where the server listens, ``ws://HOST:PORT`` (loopback by default: anyone who
    reaches it sees every estimate; compose binds 0.0.0.0 inside the container and publishes
    the port on the host's loopback). ``scene_hz``: rate of the scene (trajectories, ellipse)
    and of the counters [Hz]. ``trajectory_points``: points kept per trajectory (oldest
    dropped); a point is kept only once the robot moved ``trajectory_step_m`` from the last
    one [m], so a parked robot does not push its history out. ``ellipse_points``: vertices of
    the position ellipse.
    """

    url: str = Field(
        "ws://127.0.0.1:8765",
        pattern=r"^ws://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):[0-9]{1,5}$",
        description="ws://HOST:PORT the Foxglove server listens on",
    )
    scene_hz: float = Field(5.0, gt=0, le=60, description="scene and counters rate [Hz]")
    trajectory_points: int = Field(2000, ge=2, le=200_000, description="points per trajectory")
    trajectory_step_m: float = Field(
        0.05, ge=0, le=10, description="keep a trajectory point once moved this far [m]"
    )
    ellipse_points: int = Field(64, ge=8, le=1024, description="vertices of the ellipse")

    @model_validator(mode="after")
    def _port_in_range(self) -> FoxgloveConfig:
        self.host_port()
        return self

    def host_port(self) -> tuple[str, int]:
        """``ws://127.0.0.1:8765`` -> ``("127.0.0.1", 8765)``; refuses port 0 and > 65535."""
        host, _, port = self.url.removeprefix("ws://").rpartition(":")
        if not 0 < int(port) < 65536:
            raise ValueError(f"foxglove.url {self.url!r}: port must be 1..65535")
        return host.strip("[]"), int(port)
