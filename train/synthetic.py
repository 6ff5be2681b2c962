"""A small synthetic dataset (no physics) for the estimators' tests and examples.

The joint follows a smooth random trajectory inside a box; each "sensor" reads a smooth, injective,
nonlinear function of the rotation matrix plus white noise. It is written through
:func:`joint_calib.calibrate.dataset.write_dataset`, so it is a real dataset in the contract format;
use the simulator (``collect`` → ``align``) for anything that claims physical realism.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from joint_calib.calibrate.dataset import (
    Dataset,
    DatasetArrays,
    frames_from_arrays,
    write_dataset,
)
from joint_calib.rotations import euler_to_matrix, euler_to_quat

RATE_HZ = 65.0
LIMITS = np.array([[-1.0, 0.5], [-1.2, -0.1], [-1.5, 0.0]])  # rad, inside the paper's range


def smooth_trajectory(n: int, rng: np.random.Generator, rate_hz: float = RATE_HZ) -> np.ndarray:
    """``(n, 3)`` angles: a sum of slow random sinusoids squashed into :data:`LIMITS`."""
    t = np.arange(n) / rate_hz
    freqs = rng.uniform(0.03, 0.35, size=(6, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(6, 3))
    amps = rng.uniform(0.3, 1.0, size=(6, 3))
    u = np.einsum(
        "kj,tkj->tj", amps, np.sin(2 * np.pi * freqs[None] * t[:, None, None] + phases[None])
    )
    u = np.tanh(u / amps.sum(axis=0) * 2.0)  # in (-1, 1)
    lo, hi = LIMITS[:, 0], LIMITS[:, 1]
    return lo + (hi - lo) * (u + 1) / 2


def sensor_map(sensor_count: int, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """The fixed random "physics": weights turning vec(R) into each sensor's 3 axes."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(sensor_count, 3, 9)) * 8.0, rng.normal(size=(sensor_count, 3)) * 5.0


def field_from_rotation(rot: np.ndarray, sensor_count: int) -> np.ndarray:
    """``(N, 3, 3)`` → ``(N, S, 3)`` mT, smooth and nonlinear (tanh of a linear map)."""
    w, b = sensor_map(sensor_count)
    lin = np.einsum("skj,nj->nsk", w, rot.reshape(len(rot), 9)) + b
    return 20.0 * np.tanh(lin / 20.0)


def synthetic_frames(
    seconds: float = 60.0,
    *,
    episodes: int = 2,
    sensor_count: int = 4,
    seed: int = 0,
    noise_mT: float = 0.05,
    invalid_fraction: float = 0.05,
    euler: str = "xyz",
) -> pd.DataFrame:
    """Rows in the dataset contract: per episode 70 % train, 15 % val, 15 % test, guard gaps."""
    rng = np.random.default_rng(seed)
    parts = []
    n_ep = int(seconds * RATE_HZ / episodes)
    t0 = 1_700_000_000_000_000_000
    for e in range(episodes):
        q = smooth_trajectory(n_ep, rng)
        rot = euler_to_matrix(q, euler)
        field = field_from_rotation(rot, sensor_count) + rng.normal(
            scale=noise_mT, size=(n_ep, sensor_count, 3)
        )
        # The commanded target leads the joint by ~0.1 s (what the DVBF's control input sees).
        lead = int(0.1 * RATE_HZ)
        target = np.concatenate([q[lead:], np.repeat(q[-1:], lead, axis=0)])
        split = np.empty(n_ep, dtype=object)
        a, b = int(0.70 * n_ep), int(0.85 * n_ep)
        g = int(0.5 * RATE_HZ)
        split[:a], split[a:b], split[b:] = "train", "val", "test"
        split[a : a + g] = "guard"
        split[b : b + g] = "guard"
        valid = np.ones(n_ep, dtype=bool)
        # a few stretches of lost tracking (gt invalid); their q/quat hold a wrong pose on purpose
        n_bad = int(invalid_fraction * n_ep / 20)
        for s in rng.integers(0, n_ep - 20, size=n_bad):
            valid[s : s + 20] = False
        if invalid_fraction > 0:  # and at least one stretch inside every split
            for mid in ((a // 2), (a + b) // 2 + g, (b + n_ep) // 2 + g // 2):
                valid[mid : mid + 20] = False
        q_out = q.copy()
        q_out[~valid] = rng.uniform(-2, 2, size=(int((~valid).sum()), 3))
        frame = np.arange(n_ep)
        parts.append(
            DatasetArrays(
                episode=np.full(n_ep, e, dtype=np.int32),
                frame=frame,
                time_ns=t0 + e * 10**12 + (frame * 1e9 / RATE_HZ).astype(np.int64),
                split=split,
                field_mT=field.astype(np.float32),
                ok=np.ones((n_ep, sensor_count), dtype=bool),
                target=target,
                q=q_out,
                quat=euler_to_quat(q_out, euler),
                gt_valid=valid,
            )
        )
    return pd.concat([frames_from_arrays(p) for p in parts], ignore_index=True)


def make_synthetic_dataset(path: str | Path, seconds: float = 60.0, **kwargs: Any) -> Dataset:
    """Write :func:`synthetic_frames` as a dataset directory and return it loaded."""
    frames = synthetic_frames(seconds, **kwargs)
    info = {
        "joint": {"name": "synthetic", "id": 0, "euler": kwargs.get("euler", "xyz")},
        "source": "joint_calib.train.synthetic (no physics)",
    }
    return write_dataset(path, frames, info)
