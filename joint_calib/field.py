"""The magnetic field of the joint's magnets at its Hall sensors (magpylib, SI units).

Shared by every stage that needs the physics: the simulator (``collect.sim``) and the estimators
that invert or bound it (``train``).

Geometry from the rig (``[[sim.magnets]]``, ``[[sim.sensors]]``): magnets sit in the ball frame,
sensors in the socket frame; both frames coincide at the joint's zero pose and share the ball
centre as origin. A joint orientation ``R(q)`` (rig Euler convention) turns the ball, so each
magnet's pose is rotated about the origin: position ``R·p``, orientation ``R·R_magnet``. The
field is returned in each sensor's own (right-handed) frame, in mT — what the robot's firmware
publishes after it has negated the TLE493D's z axis, so the simulator never negates anything.

One magpylib call evaluates a whole block of orientations: every magnet gets a path of ``N``
poses and the static sensors are broadcast along it.
"""

from __future__ import annotations

import magpylib as magpy
import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.rig import Rig
from joint_calib.rotations import euler_to_rotation


class MagnetField:
    """Noise-free field ``(N, S, 3)`` mT at the rig's sensors for joint orientations."""

    def __init__(self, rig: Rig):
        if rig.sim is None:
            raise ValueError("the rig has no [sim] table")
        self.euler = rig.joint.euler
        self._mag_pos = np.array([m.position_m for m in rig.sim.magnets], dtype=float)
        self._mag_rot = [
            Rotation.from_euler("xyz", m.orientation_deg, degrees=True) for m in rig.sim.magnets
        ]
        self._magnets = [
            magpy.magnet.Cuboid(polarization=m.polarization_T, dimension=m.dimension_m)
            for m in rig.sim.magnets
        ]
        self._sensors = [
            magpy.Sensor(
                position=s.position_m,
                orientation=Rotation.from_euler("xyz", s.orientation_deg, degrees=True),
            )
            for s in rig.sim.sensors
        ]
        self.sensor_count = len(self._sensors)

    def field_mT(self, q: np.ndarray) -> np.ndarray:
        """Field at the sensors for joint angles ``q`` ``(N, 3)`` rad → ``(N, S, 3)`` mT."""
        q = np.asarray(q, dtype=float).reshape(-1, 3)
        return self.field_rot_mT(euler_to_rotation(q, self.euler))

    def field_rot_mT(self, joint: Rotation) -> np.ndarray:
        """Field for joint rotations (a :class:`Rotation` of length ``N``) → ``(N, S, 3)`` mT."""
        n = len(joint) if not joint.single else 1
        if n == 0:
            return np.zeros((0, self.sensor_count, 3))
        if joint.single:
            joint = Rotation.concatenate([joint])
        for magnet, pos, rot in zip(self._magnets, self._mag_pos, self._mag_rot, strict=True):
            magnet.position = joint.apply(pos)
            magnet.orientation = joint * rot
        b = magpy.getB(self._magnets, self._sensors, sumup=True)
        # getB squeezes length-1 axes; restore (N, S, 3)
        return np.asarray(b, dtype=float).reshape(n, self.sensor_count, 3) * 1e3
