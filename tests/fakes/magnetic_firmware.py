"""The robot's firmware for a live session: every joint's MagneticSensor messages on one topic.

Roboy's FPGA publishes the readings of every body part on one
``roboy_middleware_msgs/MagneticSensor`` topic, told apart by ``id``. :class:`FakeMagneticFirmware`
does the same through :class:`~tests.fakes.rosbridge_server.RosbridgeServer`, at a fixed rate per
joint, with fields
from the simulator (so a trained model sees what it was trained on) and the sensor clock as the
header stamp. Tests cut one joint's messages (:meth:`cut`) or make every sensor of a joint read the
TLE493D's error value (:meth:`flag_all`) for a while, and see what was sent (:attr:`sent`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from .rosbridge_server import RosbridgeServer, magnetic_message

TOPIC = "/roboy/middleware/MagneticSensor"
ERROR_VALUE_MT = -266.24  # TLE493D-W2B6: the -2048 LSB error reading at 0.13 mT/LSB, every axis


@dataclass
class FakeJoint:
    joint_id: int
    sensor_ids: list[int]
    field_mT: np.ndarray  # (N, S, 3), played in a loop


class FakeMagneticFirmware:
    def __init__(
        self,
        server: RosbridgeServer,
        joints: list[FakeJoint],
        *,
        rate_hz: float = 65.0,
        topic: str = TOPIC,
        clock_offset_ns: int = 37_000_000,
        ros_version: int = 1,
    ):
        self.server, self.joints, self.topic = server, joints, topic
        self.period_ns = int(round(1e9 / rate_hz))
        self.clock_offset_ns = clock_offset_ns
        self.ros_version = ros_version
        self.sent: list[tuple[int, int, int]] = []  # (joint id, stamp ns, send time ns)
        self._cut_until: dict[int, int] = {}
        self._flag_until: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.late = 0  # periods the sender thread itself was late for (a busy machine)

    def start(self) -> FakeMagneticFirmware:
        self._thread = threading.Thread(target=self._run, name="fake-firmware", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> FakeMagneticFirmware:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def cut(self, joint_id: int, seconds: float) -> None:
        """Send nothing for ``joint_id`` for ``seconds`` (a joint whose board went quiet)."""
        self._cut_until[joint_id] = time.time_ns() + int(seconds * 1e9)

    def flag_all(self, joint_id: int, seconds: float) -> None:
        """Every sensor of ``joint_id`` reads the error value for ``seconds``."""
        self._flag_until[joint_id] = time.time_ns() + int(seconds * 1e9)

    def _run(self) -> None:
        t0 = time.time_ns()
        k = 0
        while not self._stop.is_set():
            due = t0 + k * self.period_ns
            now = time.time_ns()
            if due > now:
                time.sleep((due - now) / 1e9)
            elif now - due > self.period_ns:
                self.late += 1
            # every joint's reading of this period, then sent together (one frame each)
            batch = []
            for j in self.joints:
                now = time.time_ns()
                if now < self._cut_until.get(j.joint_id, 0):
                    continue
                field = j.field_mT[k % len(j.field_mT)]
                if now < self._flag_until.get(j.joint_id, 0):
                    field = np.full_like(field, ERROR_VALUE_MT)
                stamp = now + self.clock_offset_ns  # the sensor clock runs ahead of the host's
                msg = magnetic_message(
                    j.joint_id,
                    j.sensor_ids,
                    field,
                    stamp,
                    ros_version=self.ros_version,
                    seq=k,
                )
                batch.append((j.joint_id, stamp, msg))
            if batch:
                sent_at = self.server.publish_many(self.topic, [m for _, _, m in batch])
                for (joint_id, stamp, _), t in zip(batch, sent_at, strict=True):
                    self.sent.append((joint_id, stamp, t))
            k += 1
