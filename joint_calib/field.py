"""The magnetic field of the joint's magnets at its Hall sensors (magpylib, SI units).

Shared by every stage that needs the physics: the simulator (``collect.sim``) and the estimators
that invert or bound it (``train``).

Geometry from the rig (``[[sim.magnets]]``, ``[[sim.sensors]]``): magnets sit in the ball frame,
sensors in the socket frame; both frames coincide at the joint's zero pose and share the ball
centre as origin. A joint orientation ``R(q)`` (rig Euler convention) turns the ball, so each
magnet's pose is rotated about the origin: position ``R·p``, orientation ``R·R_magnet``. The
field is returned in each sensor's own (right-handed) frame, in mT — what the robot's firmware
publishes after it has negated the TLE493D's z axis, so the simulator never negates anything.

One call of magpylib's functional cuboid field evaluates a whole block of orientations: a row
per magnet, orientation and sensor. It computes what ``magpylib.getB`` computes for the magnet
objects on a path of ``N`` poses and the static sensors, operation for operation (the same
quaternions, the same kernel, each magnet's field turned into each sensor's frame and then summed
in magnet order), so the result is the same to the last bit, without the object interface's
per-call checks and tiling, which cost more than the field itself at a block of 65 orientations.
"""

from __future__ import annotations

import numpy as np
from magpylib.func import cuboid_field
from scipy.spatial.transform import Rotation

from joint_calib.rig import Rig
from joint_calib.rotations import compose_quat, euler_to_rotation


class MagnetField:
    """Noise-free field ``(N, S, 3)`` mT at the rig's sensors for joint orientations."""

    def __init__(self, rig: Rig):
        if rig.sim is None:
            raise ValueError("the rig has no [sim] table")
        self.euler = rig.joint.euler
        magnets, sensors = rig.sim.magnets, rig.sim.sensors
        self._mag_pos = np.array([m.position_m for m in magnets], dtype=float)
        self._mag_quat = np.array(
            [Rotation.from_euler("xyz", m.orientation_deg, degrees=True).as_quat() for m in magnets]
        )
        self._dimension = np.array([m.dimension_m for m in magnets], dtype=float)
        self._polarization = np.array([m.polarization_T for m in magnets], dtype=float)
        # as magpylib places a sensor: its position added to a zero pixel offset
        self._sensor_pos = np.zeros(3) + np.array([s.position_m for s in sensors], dtype=float)
        # the field is turned into a sensor's frame by the inverse of its orientation as magpylib
        # stores it (from_quat of the given rotation's quaternion); an unrotated one is left be
        self._sensor_inv: list[Rotation | None] = []
        for sensor in sensors:
            stored = Rotation.from_quat(
                Rotation.from_euler("xyz", sensor.orientation_deg, degrees=True).as_quat()
            )
            unrotated = bool(np.all(stored.as_quat() == np.array([0, 0, 0, 1.0])))
            self._sensor_inv.append(None if unrotated else stored.inv())
        self.magnet_count = len(magnets)
        self.sensor_count = len(sensors)

    def field_mT(self, q: np.ndarray) -> np.ndarray:
        """Field at the sensors for joint angles ``q`` ``(N, 3)`` rad → ``(N, S, 3)`` mT."""
        q = np.asarray(q, dtype=float).reshape(-1, 3)
        return self.field_rot_mT(euler_to_rotation(q, self.euler))

    def field_rot_mT(self, joint: Rotation) -> np.ndarray:
        """Field for joint rotations (a :class:`Rotation` of length ``N``) → ``(N, S, 3)`` mT."""
        if joint.single:
            joint = Rotation.concatenate([joint])
        n, m, s = len(joint), self.magnet_count, self.sensor_count
        if n == 0:
            return np.zeros((0, s, 3))
        # each magnet turned about the ball centre: position R·p, orientation R·R_magnet
        position = np.stack([joint.apply(p) for p in self._mag_pos])
        quat = compose_quat(joint.as_quat()[None], self._mag_quat[:, None])  # (M, N, 4)
        # rows: magnet, orientation, sensor (magpylib's order; each row is computed alone). The
        # orientations go in as magpylib's setter stores them: from_quat of the composed quaternion.
        b = cuboid_field(
            "B",
            observers=np.tile(self._sensor_pos, (m * n, 1)),
            dimensions=np.repeat(self._dimension, n * s, axis=0),
            polarizations=np.repeat(self._polarization, n * s, axis=0),
            positions=np.repeat(position.reshape(-1, 3), s, axis=0),
            orientations=Rotation.from_quat(np.repeat(quat.reshape(-1, 4), s, axis=0)),
            squeeze=False,
        ).reshape(m, n, s, 3)
        for j, inv in enumerate(self._sensor_inv):  # into each sensor's frame, magnet by magnet
            if inv is not None:
                b[:, :, j] = inv.apply(b[:, :, j].reshape(-1, 3)).reshape(m, n, 3)
        total = b[0].copy()
        for k in range(1, m):  # summed in magnet order, as numpy's sum over the first axis does
            total += b[k]
        return total * 1e3
