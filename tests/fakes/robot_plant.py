"""The whole robot, faked at its lowest seams and driven by the simulator's physics.

:class:`RobotPlant` stands a :class:`joint_calib.collect.sim.SimWorld` (magpylib field, lagging
tendon joint, swaying torso, two mounted trackers) behind the three real interfaces a hardware rig
talks to: the rosbridge websocket (joint targets in, ``MagneticSensor`` messages out), the OpenVR
system object (tracker poses) and the I2C bus (emulated TLE493D register files). The code under test
is the unchanged hardware path — rig → factory → backends → recorder → log — and the truth (joint
angles, mounting rotations, clock offsets) is the world's.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from joint_calib.collect.backends.configs import check_rig
from joint_calib.collect.log_format import TargetBatch
from joint_calib.collect.sim import SimWorld
from joint_calib.rig import Rig, load_rig, rig_from_dict

from .emulated_tle493d import EmulatedI2CBus, EmulatedTLE493D, make_joint_bus
from .fake_openvr import FakeVRSystem, install, make_system, world_pose_fn
from .rosbridge_server import RosbridgeServer, joint_state_message, magnetic_message

BASE_SERIAL, MOVING_SERIAL = "LHR-1A2B3C4D", "LHR-5E6F7A8B"


def hardware_rig_dict(template: str | Path, server: RosbridgeServer) -> dict[str, Any]:
    """An example robot rig pointed at the fakes (tracker serials, rosbridge port)."""
    d = load_rig(template).to_dict()
    d["trackers"].update(base_serial=BASE_SERIAL, moving_serial=MOVING_SERIAL)
    for key in ("magnetic", "robot"):
        if key in d and d[key].get("rosbridge"):
            d[key]["rosbridge"].update(
                host=server.host, port=server.port, connect_timeout_s=3.0, reconnect_max_delay_s=0.5
            )
    return d


def write_rig(d: dict[str, Any], path: Path) -> Path:
    rig_from_dict(d)  # valid before anyone uses it
    path.write_text(tomli_w.dumps(d))
    return path


class RobotPlant:
    """A simulated robot behind honest fakes of rosbridge, OpenVR and the I2C bus."""

    def __init__(self, rig: Rig, server: RosbridgeServer, *, seed: int = 11):
        # The rig with its hardware tables' defaults filled in, and those tables' configs.
        rig, self.configs = check_rig(rig)
        # The hardware rig has no [sim] table: the plant borrows the default rig's physics.
        twin = rig.to_dict() | {"sim": load_rig().to_dict()["sim"]}
        self.rig = rig
        # Never wait for targets (a chip converts when asked): a late target acts on arrival.
        self.world = SimWorld(rig_from_dict(twin), seed, command_wait_s=0.0)
        self.world.sink_connected = True  # the joint moves only as commanded
        self.server = server
        self.commands = 0
        if self.target_topic is not None:
            server.on_publish(self.target_topic, self._on_target)
            # the robot's measured joint state, where a session starts from
            if (state := self.state_topic) is not None:
                server.latch(state, self.joint_state)
        self.vr: FakeVRSystem = make_system(
            BASE_SERIAL, MOVING_SERIAL, pose_fn=world_pose_fn(self.world)
        )
        self.bus: EmulatedI2CBus | None = None
        self.sensors: list[EmulatedTLE493D] = []
        self._field_cache: tuple[int, np.ndarray] | None = None
        self._lock = threading.Lock()
        self._publisher: threading.Thread | None = None
        self._stop = threading.Event()

    # -- the robot receives targets through rosbridge
    def _on_target(self, t_recv: int, msg: dict[str, Any]) -> None:
        q = np.asarray(msg["position"], float)[None]
        t = np.array([t_recv], np.int64)
        self.world.command(TargetBatch(t, t.copy(), q))
        self.commands += 1

    # -- the field at the sensors now (cached for a millisecond: four chips convert together)
    def field_at(self, t_ns: int) -> np.ndarray:
        with self._lock:
            if self._field_cache is not None and abs(self._field_cache[0] - t_ns) < 1_000_000:
                return self._field_cache[1]
            q = self.world.joint_angles(np.array([t_ns], np.int64))
            f = self.world.field_at_angles_mT(q)[0]
            self._field_cache = (t_ns, f)
            return f

    @property
    def target_topic(self) -> str | None:
        """Where the robot listens for joint targets (``[robot.rosbridge]``), if anywhere."""
        cfg = self.configs.tables.get("robot.rosbridge")
        return cfg.topic if cfg is not None else None

    @property
    def state_topic(self) -> str | None:
        """Where the robot publishes its measured joint state (``[robot.rosbridge]``)."""
        cfg = self.configs.tables.get("robot.rosbridge")
        return getattr(cfg, "state_topic", None)

    def joint_state(self) -> dict[str, Any]:
        """The joint's measured state now, as the robot publishes it."""
        t = time.time_ns()
        q = self.world.joint_angles(np.array([t], np.int64))[0]
        return joint_state_message(list(self.rig.robot.joint_names), q, t)

    @property
    def magnetic_topic(self) -> str | None:
        """Where the firmware publishes MagneticSensor messages (``[magnetic.rosbridge]``)."""
        cfg = self.configs.tables.get("magnetic.rosbridge")
        return cfg.topic if cfg is not None else None

    def i2c(self) -> EmulatedI2CBus:
        cfg = self.configs.tables.get("magnetic.i2c")
        assert cfg is not None
        self.bus, self.sensors = make_joint_bus(
            self.field_at,
            sensors=len(cfg.sensors),
            switch_address=cfg.switch_address,
            noise_lsb=0.8,
            seed=3,
        )
        return self.bus

    def install(self, monkeypatch: Any) -> None:
        """Point the backends' seams (OpenVR system object, smbus2 constructor) at this plant."""
        from joint_calib.collect.backends import tle493d

        install(monkeypatch, self.vr)
        if self.rig.magnetic.source == "tle493d-i2c":
            bus = self.configs.tables["magnetic.i2c"].bus
            monkeypatch.setattr(tle493d, "open_bus", self.i2c().opener(bus))

    # -- the robot's firmware publishing MagneticSensor (rosbridge magnetic source)
    def start_firmware(self, rate_hz: float = 100.0, clock_offset_ns: int = -25_000_000) -> None:
        cfg = self.configs.tables.get("magnetic.rosbridge")
        assert cfg is not None

        def run() -> None:
            self.server.wait_for_subscriber(cfg.topic, timeout=10)
            period = 1.0 / rate_hz
            next_t = time.monotonic()
            seq = 0
            rng = np.random.default_rng(7)
            lsb = self.rig.magnetic.lsb_mT
            while not self._stop.is_set():
                t = time.time_ns()
                # what the FPGA publishes: raw 12-bit counts (with ~1 LSB of noise) × 0.13 mT
                f = (
                    np.round(
                        self.field_at(t) / lsb
                        + rng.normal(0, 0.8, (len(self.rig.magnetic.sensor_ids), 3))
                    )
                    * lsb
                )
                self.server.publish(
                    cfg.topic,
                    magnetic_message(
                        self.rig.joint.id,
                        self.rig.magnetic.sensor_ids,
                        f,
                        t + clock_offset_ns,
                        seq=seq,
                    ),
                )
                seq += 1
                next_t += period
                self._stop.wait(max(0.0, next_t - time.monotonic()))

        self._publisher = threading.Thread(target=run, name="fake-firmware", daemon=True)
        self._publisher.start()

    def stop(self) -> None:
        self._stop.set()
        if self._publisher is not None:
            self._publisher.join(timeout=2)
