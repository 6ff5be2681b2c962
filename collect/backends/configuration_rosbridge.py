"""``[magnetic.rosbridge]`` and ``[robot.rosbridge]``: the configs of the rosbridge backends
(:mod:`.rosbridge`), a websocket to the robot's ``rosbridge_server`` (ROS 1 or ROS 2)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from joint_calib.rig import Limits, Rig

from .configs import BackendConfig, guard_max_speed, rig_field

Seconds = Annotated[float, Field(gt=0, le=600)]

RAMP_SHARE = 0.8
"""A ramp's speed as a share of the sink's speed bound."""


class RosbridgeConfig(BackendConfig):
    """Where the rosbridge websocket server runs."""

    host: str = Field("localhost", min_length=1, description="the robot's rosbridge host")
    port: int = Field(9090, ge=1, le=65535, description="its websocket port")
    ros_version: Literal[1, 2] = Field(
        1, description="stamp layout of published messages: 1 = secs/nsecs, 2 = sec/nanosec"
    )
    connect_timeout_s: Seconds = Field(5.0, description="give up at start after this long (exit 2)")
    reconnect_max_delay_s: Seconds = Field(
        5.0, description="cap of the reconnect back-off after a connection loss"
    )
    max_round_trip_s: float = Field(
        0.1,
        gt=0,
        le=10,
        description="while a websocket ping waits longer than this for its pong, nothing is "
        "sent (targets, estimates): dropped and logged, never queued for a burst",
    )

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"


class MagneticRosbridgeConfig(RosbridgeConfig):
    """``[magnetic.rosbridge]``: the robot's FPGA publishes the readings as ROS messages."""

    kind = "magnetic"
    name = "rosbridge"
    device = ".rosbridge:RosbridgeMagneticSource"
    table = "rosbridge"
    table_keys = "host, port, topic"
    summary = (
        "the robot's MagneticSensor messages through a rosbridge websocket (host, port, topic)"
    )

    # from [magnetic] and [joint]
    sensor_ids: tuple[int, ...] = rig_field(lambda rig: tuple(rig.magnetic.sensor_ids))
    rate_hz: float = rig_field(lambda rig: rig.magnetic.rate_hz)
    lsb_mT: float = rig_field(lambda rig: rig.magnetic.lsb_mT)
    range_mT: float = rig_field(lambda rig: rig.magnetic.range_mT)
    rig_joint_id: int = rig_field(lambda rig: rig.joint.id)

    # [magnetic.rosbridge]
    topic: str = Field("/roboy/middleware/MagneticSensor", min_length=1, description="ROS topic")
    message_type: str = Field(
        "roboy_middleware_msgs/MagneticSensor", min_length=1, description="its message type"
    )
    joint_id: int | None = Field(
        None, ge=0, le=255, description="keep messages with this id; default: joint.id"
    )
    tracking_loss_topic: str | None = Field(
        None, min_length=1, description="optional std_msgs/Bool topic, true while a tracker is lost"
    )
    tracking_loss_type: str = Field("std_msgs/Bool", min_length=1, description="its message type")

    @property
    def keep_id(self) -> int:
        """The joint id of the messages this source keeps."""
        return self.joint_id if self.joint_id is not None else self.rig_joint_id

    @model_validator(mode="after")
    def _uint8_ids(self) -> MagneticRosbridgeConfig:
        # MagneticSensor carries uint8 id and uint8[] sensor_id (roboy_middleware_msgs)
        if max(self.sensor_ids) > 255:
            raise ValueError(
                f"magnetic.sensor_ids: {max(self.sensor_ids)} does not fit the MagneticSensor "
                "message's uint8 sensor_id; expected ids 0..255 with magnetic.source = "
                '"rosbridge"'
            )
        if self.keep_id > 255:
            raise ValueError(
                f"joint.id {self.keep_id} does not fit the MagneticSensor message's uint8 id; "
                "set magnetic.rosbridge.joint_id (0..255)"
            )
        return self


def _joint_names(rig: Rig) -> tuple[str, str, str]:
    first, second, third = rig.robot.joint_names  # the rig holds exactly three
    return (first, second, third)


class RobotRosbridgeConfig(RosbridgeConfig):
    """``[robot.rosbridge]``: joint targets go out as ``sensor_msgs/JointState``, through the
    sink's :class:`~.safety.TargetGuard` (limits and speed bound from the rest of the rig)."""

    kind = "robot"
    name = "rosbridge"
    device = ".rosbridge:RosbridgeRobotSink"
    table = "rosbridge"
    table_keys = "host, port, topic"
    summary = "joint targets out as sensor_msgs/JointState through rosbridge (host, port, topic)"

    # from [robot], [limits] and [trajectory]
    joint_names: tuple[str, str, str] = rig_field(_joint_names)
    limits: Limits = rig_field(lambda rig: rig.limits)
    max_speed: float = rig_field(guard_max_speed)
    target_rate_hz: float = rig_field(lambda rig: rig.trajectory.target_rate_hz)

    # [robot.rosbridge]
    topic: str = Field("/roboy/middleware/JointTarget", min_length=1, description="ROS topic")
    message_type: str = Field(
        "sensor_msgs/JointState", min_length=1, description="its message type"
    )
    state_topic: str | None = Field(
        "/roboy/pinky/control/cardsflow_joint_states",
        min_length=1,
        description="the robot's measured sensor_msgs/JointState: a session starts from it",
    )
    start_speed: float | None = Field(
        None,
        gt=0,
        description="without a joint state: start at the first target and ramp from it at "
        "this speed (rad/s); unset: refuse to move without the robot's joint state",
    )

    @property
    def ramp_speed(self) -> float:
        """How fast the sink ramps onto the trajectory (at a session's start, after a stall):
        :data:`RAMP_SHARE` of the speed bound, so that delivery jitter (targets bunched on the
        way) does not carry a ramp, which runs at its speed all along, over the bound."""
        return RAMP_SHARE * self.max_speed
