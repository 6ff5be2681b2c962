"""Datasets whose readings obey the rig's field model exactly (for the physics and bound tests).

The joint follows a smooth random path inside the default rig's limits; each reading is the
functional field model (:mod:`joint_calib.field`) of a chosen geometry plus white noise,
quantised to the rig's LSB, so the truth (geometry, noise, poses) is known exactly. Written through
:func:`joint_calib.calibrate.dataset.write_dataset` with the rig in ``meta/info.json``, so every
command reads it like an aligned session. End-to-end checks on real simulated logs use
``collect`` → ``align`` instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from joint_calib.calibrate.dataset import Dataset, write_dataset
from joint_calib.field import Geometry, field_mT
from joint_calib.rig import Rig, load_rig
from joint_calib.rotations import euler_to_matrix, euler_to_quat

RATE_HZ = 65.0


def smooth_path(n: int, box: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` angles wandering smoothly over the box ``(3, 2)`` (rad)."""
    t = np.arange(n) / RATE_HZ
    freq = rng.uniform(0.02, 0.2, (5, 3))
    phase = rng.uniform(0, 2 * np.pi, (5, 3))
    u = np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).mean(axis=1)
    u = np.tanh(2.5 * u)  # (-1, 1), spends time near the edges too
    return box[:, 0] + (box[:, 1] - box[:, 0]) * (u + 1) / 2


def perturbed(geom: Geometry, rng: np.random.Generator, scale: float = 1.0) -> Geometry:
    """A geometry off the nominal one by about ``scale`` × the fit's prior tolerances."""
    from joint_calib.train.physics import Layout

    layout = Layout(geom.magnet_count, geom.sensor_count)
    return layout.apply(geom, scale * rng.normal(size=layout.size))


def built_off_drawing(
    geom: Geometry,
    rng: np.random.Generator,
    *,
    shift_m: float = 3e-3,
    turn_deg: float = 5.0,
    offset_mT: float = 2.0,
    gain: float = 0.05,
    coupling: float = 0.01,
) -> Geometry:
    """A joint as built, not as drawn: each magnet moved by up to ``shift_m`` and turned by up to
    ``turn_deg`` (random directions), each sensor axis offset by up to ``offset_mT`` and its gain
    off by up to ``gain`` (relative), with a cross-axis coupling of up to ``coupling``."""
    from scipy.spatial.transform import Rotation

    from joint_calib.train.physics import coupling_matrix

    m, s = geom.magnet_count, geom.sensor_count

    def vectors(k: int, top: float) -> np.ndarray:
        v = rng.normal(size=(k, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0, top, (k, 1))

    turns = Rotation.from_rotvec(vectors(m, np.radians(turn_deg))).as_matrix()
    return geom.replace(
        magnet_position_m=geom.magnet_position_m + vectors(m, shift_m),
        magnet_rotation=geom.magnet_rotation @ turns,
        sensor_rotation=geom.sensor_rotation
        @ coupling_matrix(rng.uniform(-coupling, coupling, (s, 3))),
        sensor_gain=geom.sensor_gain * (1 + rng.uniform(-gain, gain, (s, 3))),
        sensor_offset_mT=geom.sensor_offset_mT + rng.uniform(-offset_mT, offset_mT, (s, 3)),
    )


def physics_frames(
    seconds: float,
    *,
    rig: Rig | None = None,
    geometry: Geometry | None = None,
    noise_mT: float = 0.1,
    seed: int = 0,
    split: tuple[float, float] = (0.7, 0.85),
) -> pd.DataFrame:
    """One episode: train, val, test blocks in time (guard rows between them)."""
    rig = rig or load_rig()
    geom = geometry or Geometry.from_rig(rig)
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    q = smooth_path(n, rig.limits.bounds(), rng)
    rot = euler_to_matrix(q, rig.joint.euler)
    lsb = rig.magnetic.lsb_mT
    field = field_mT(geom, rot) + noise_mT * rng.normal(size=(n, geom.sensor_count, 3))
    field = np.round(field / lsb) * lsb
    labels = np.empty(n, dtype=object)
    a, b = int(split[0] * n), int(split[1] * n)
    labels[:a], labels[a:b], labels[b:] = "train", "val", "test"
    g = int(0.3 * RATE_HZ)
    labels[a : a + g] = "guard"
    labels[b : b + g] = "guard"
    time_ns = 1_700_000_000_000_000_000 + (np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)
    cols: dict[str, np.ndarray] = {
        "episode_index": np.zeros(n, dtype=np.int32),
        "frame_index": np.arange(n),
        "time_ns": time_ns,
        "timestamp": (time_ns - time_ns[0]) / 1e9,
        "split": labels,
    }
    for k in range(geom.sensor_count):
        for i, ax in enumerate("xyz"):
            cols[f"mag_s{k}_{ax}"] = field[:, k, i].astype(np.float32)
        cols[f"mag_s{k}_ok"] = np.ones(n, dtype=bool)
    for i in range(3):
        cols[f"target_q{i}"] = q[:, i]
    for i in range(3):
        cols[f"q{i}"] = q[:, i]
    quat = euler_to_quat(q, rig.joint.euler)
    for i, c in enumerate("xyzw"):
        cols[f"quat_{c}"] = quat[:, i]
    cols["gt_valid"] = np.ones(n, dtype=bool)
    return pd.DataFrame(cols)


def make_physics_dataset(
    path: str | Path,
    seconds: float = 60.0,
    *,
    rig: Rig | None = None,
    with_rig: bool = True,
    **kwargs,
) -> Dataset:
    """``with_rig=False``: a dataset that says nothing of its rig (no layout, no step)."""
    rig = rig or load_rig()
    frames = physics_frames(seconds, rig=rig, **kwargs)
    info: dict = {
        "joint": {"name": rig.joint.name, "id": rig.joint.id, "euler": rig.joint.euler},
        "source": "tests.physics_data (the field model plus noise)",
    }
    if with_rig:
        info["rig"] = rig.to_dict()
    return write_dataset(path, frames, info)
