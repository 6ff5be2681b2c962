"""The joint's geometry as Rerun draws it: the ball with its magnets, the socket with its sensors.

Everything here is static (logged once): the ball's orientation over time is a separate
``Transform3D`` column on the ball's entity, so the sphere and the magnet boxes below it turn with
it. Lengths are metres in the joint's base (socket) frame, the frame the rig file uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from joint_calib.rig import Rig, load_rig

BALL_RADIUS_M = 0.020
"""The ball is ~40 mm across (the paper's "three magnet" layout); the rig file has no radius."""

FIELD_ARROW_M_PER_MT = 0.0006
"""Length of a field arrow per mT: 35 mT (the strongest field at a sensor) draws about 2 cm."""

MAGNET_COLORS = [(220, 60, 60), (60, 170, 80), (70, 110, 230), (230, 170, 40), (170, 80, 200)]
SENSOR_COLOR = (250, 200, 40)
BALL_COLOR = (180, 180, 190, 70)


@dataclass(frozen=True)
class JointGeometry:
    """Magnets in the ball frame and sensors in the socket frame, from a rig's ``[sim]`` tables."""

    magnet_centers_m: np.ndarray  # (M, 3)
    magnet_half_sizes_m: np.ndarray  # (M, 3)
    magnet_quats: np.ndarray  # (M, 4) x, y, z, w
    sensor_positions_m: np.ndarray  # (S, 3)
    sensor_quats: np.ndarray  # (S, 4) sensor frame → socket frame
    ball_radius_m: float
    source: str  # where the geometry came from, for the session document

    @property
    def sensor_count(self) -> int:
        return len(self.sensor_positions_m)


def geometry_from_rig(rig: Rig | None, *, source: str) -> JointGeometry:
    """The geometry of ``rig``; a rig without ``[sim]`` (a real joint) borrows the default rig's.

    Real rigs describe where their data comes from, not where the magnets sit; the default rig's
    layout is the design the real joint was built to, which is what a reviewer wants to see.
    """
    if rig is None or rig.sim is None:
        rig, source = (
            load_rig(None),
            f"{source}; magnets and sensors drawn from the default rig (the "
            "rig has no [sim] geometry)",
        )
    sim = rig.sim
    assert sim is not None  # the default rig always has one
    mags, sens = sim.magnets, sim.sensors
    return JointGeometry(
        magnet_centers_m=np.array([m.position_m for m in mags], dtype=float),
        magnet_half_sizes_m=0.5 * np.array([m.dimension_m for m in mags], dtype=float),
        magnet_quats=Rotation.from_euler(
            "xyz", [m.orientation_deg for m in mags], degrees=True
        ).as_quat(),
        sensor_positions_m=np.array([s.position_m for s in sens], dtype=float),
        sensor_quats=Rotation.from_euler(
            "xyz", [s.orientation_deg for s in sens], degrees=True
        ).as_quat(),
        ball_radius_m=BALL_RADIUS_M,
        source=source,
    )


def field_in_socket_frame(geometry: JointGeometry, field_mT: np.ndarray) -> np.ndarray:
    """Rotate ``(N, S, 3)`` readings from each sensor's own frame into the socket frame."""
    n, s, _ = field_mT.shape
    s = min(s, geometry.sensor_count)
    rots = Rotation.from_quat(geometry.sensor_quats[:s]).as_matrix()  # (S, 3, 3)
    return np.einsum("sij,nsj->nsi", rots, field_mT[:, :s, :].astype(np.float64))


def log_socket(
    rec: rr.RecordingStream, geometry: JointGeometry, entity: str = "/joint/socket"
) -> None:
    """The socket: sensors as labelled points on their ring, plus the ring itself."""
    pos = geometry.sensor_positions_m
    rec.log(
        f"{entity}/sensors",
        rr.Points3D(
            pos,
            radii=0.0015,
            colors=SENSOR_COLOR,
            labels=[f"s{k}" for k in range(len(pos))],
            show_labels=True,
        ),
        static=True,
    )
    ring_r = (
        float(np.median(np.linalg.norm(pos[:, :2], axis=1))) if len(pos) else geometry.ball_radius_m
    )
    a = np.linspace(0, 2 * np.pi, 97)
    z = float(np.mean(pos[:, 2])) if len(pos) else 0.0
    ring = np.stack([ring_r * np.cos(a), ring_r * np.sin(a), np.full_like(a, z)], axis=1)
    rec.log(
        f"{entity}/ring", rr.LineStrips3D([ring], colors=(120, 120, 130), radii=0.0003), static=True
    )


def log_ball(
    rec: rr.RecordingStream,
    geometry: JointGeometry,
    entity: str,
    *,
    label: str,
    wireframe: bool = False,
    color: tuple[int, ...] = BALL_COLOR,
) -> None:
    """A ball (sphere + magnet boxes + axes) under ``entity``; its orientation
    is logged separately."""
    fill = rr.components.FillMode.MajorWireframe if wireframe else rr.components.FillMode.Solid
    rec.log(
        f"{entity}/sphere",
        rr.Ellipsoids3D(
            radii=[geometry.ball_radius_m],
            colors=[color],
            fill_mode=fill,
            labels=[label],
            show_labels=True,
            line_radii=0.0002,
        ),
        static=True,
    )
    m = len(geometry.magnet_centers_m)
    colors = (
        [color[:3]] * m if wireframe else [MAGNET_COLORS[i % len(MAGNET_COLORS)] for i in range(m)]
    )
    rec.log(
        f"{entity}/magnets",
        rr.Boxes3D(
            centers=geometry.magnet_centers_m,
            half_sizes=geometry.magnet_half_sizes_m,
            quaternions=[rr.Quaternion(xyzw=q) for q in geometry.magnet_quats],
            colors=colors,
            fill_mode=rr.components.FillMode.MajorWireframe
            if wireframe
            else rr.components.FillMode.Solid,
            labels=[f"magnet {i}" for i in range(m)] if not wireframe else None,
        ),
        static=True,
    )
    rec.log(entity, rr.TransformAxes3D(geometry.ball_radius_m * 1.4), static=True)
