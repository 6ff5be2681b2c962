"""Each joint's estimates as ROS messages, through the rosbridge publisher (or nowhere).

Per estimate, on the joint's topic (by model kind, the robot's by default):

* ``sensor_msgs/JointState``: ``name`` = the rig's ``robot.joint_names`` (the robot's
  ``<part>_axis0..2``), ``position`` = the angles in the rig's Euler convention, ``header.stamp``
  = the reading's sample time (the sensor clock, not the receive time). An invalid estimate has an
  empty ``position``: no value rather than an old one.
* ``diagnostic_msgs/DiagnosticArray`` on ``<topic>/status`` with the same stamp: level OK / WARN
  (some sensors flagged) / ERROR (every sensor flagged) / STALE (no readings), the model's
  uncertainty ``std_rad`` where it has one, the sensors used and the flagged ones.
"""

from __future__ import annotations

import math
from typing import Any

from .loop import LiveEstimate
from .plan import STATUS_SUFFIX

JOINT_STATE = "sensor_msgs/JointState"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/DiagnosticArray"


class EstimatePublisher:
    """The publisher of one joint: a callable the joint's loop hands every estimate to."""

    def __init__(
        self,
        publisher: Any,
        *,
        topic: str,
        joint: str,
        joint_id: int,
        names: list[str],
        sensor_ids: list[int],
        kind: str,
    ):
        self.publisher = publisher
        self.topic, self.status_topic = topic, topic + STATUS_SUFFIX
        self.joint, self.joint_id = joint, joint_id
        self.names = list(names)
        self.sensor_ids = list(sensor_ids)
        self.kind = kind

    def advertise(self, done: set[str]) -> None:
        """Advertise the two topics (once per process: several joints share a topic)."""
        for topic, kind in ((self.topic, JOINT_STATE), (self.status_topic, DIAGNOSTIC_ARRAY)):
            if topic not in done:
                self.publisher.advertise(topic, kind)
                done.add(topic)

    def __call__(self, est: LiveEstimate) -> None:
        """The JointState: the estimate itself (its latency is measured up to here)."""
        position = [float(v) for v in est.q] if est.valid and est.q is not None else None
        self.publisher.publish(
            self.topic, self.publisher.joint_state(est.sample_ns, est.seq, self.names, position)
        )

    def status(self, est: LiveEstimate) -> None:
        """The DiagnosticArray beside it (status, uncertainty, flagged sensors)."""
        flagged = [sid for sid, f in zip(self.sensor_ids, est.sensor_flags, strict=True) if f]
        values: dict[str, Any] = {
            "model": self.kind,
            "sensors_used": est.sensors_used,
            "flagged_sensors": ",".join(str(s) for s in flagged) or "none",
        }
        if math.isfinite(est.std_rad):
            values["std_rad"] = f"{est.std_rad:.6g}"
        message = est.status if est.valid else f"invalid: {est.reason}"
        self.publisher.publish(
            self.status_topic,
            self.publisher.diagnostic(
                est.sample_ns,
                est.seq,
                joint=self.joint,
                joint_id=self.joint_id,
                status=est.status,
                message=message,
                values=values,
            ),
        )
