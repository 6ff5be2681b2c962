"""How much of the joint's limits each split covers, and whether val/test extrapolate from train.

A model is only as good as the poses it was trained on. For each split: the fraction of the
limits' volume (uniform in the joint angles, inside the rig's limits) within
:data:`COVERAGE_DEG` of one of the split's ground-truth poses; for val and test, the share of
their poses farther than :data:`EXTRAPOLATION_DEG` from every train pose, where a model must
extrapolate. A share above :data:`EXTRAPOLATION_WARN_PERCENT` is named in a warning, not hidden
in a mean error.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

COVERAGE_DEG = 5.0
EXTRAPOLATION_DEG = 10.0
"""Twice the coverage radius: nearer than this to a train pose is interpolation."""
EXTRAPOLATION_WARN_PERCENT = 10.0
LIMIT_SAMPLES = 20_000
MAX_POSES = 50_000
"""Poses per split used for the nearest-neighbour search (evenly thinned beyond)."""


def _tree(quat: np.ndarray) -> cKDTree:
    """A KD-tree over unit quaternions and their negatives (q and -q are one rotation)."""
    from scipy.spatial import cKDTree

    return cKDTree(np.concatenate([quat, -quat]))


def _chord(deg: float) -> float:
    """Euclidean distance of unit quaternions ``deg`` apart: ``2 sin(θ / 4)``."""
    return float(2 * np.sin(np.radians(deg) / 4))


def _thin(x: np.ndarray, n: int) -> np.ndarray:
    return x if len(x) <= n else x[np.linspace(0, len(x) - 1, n).astype(int)]


def limit_samples(limits: Any, euler: str, n: int = LIMIT_SAMPLES, seed: int = 0) -> np.ndarray:
    """``(M, 4)`` orientations drawn uniformly in joint angles inside the limits (deterministic)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    box = limits.bounds()
    q = rng.uniform(box[:, 0], box[:, 1], (4 * n, 3))
    q = q[limits.contains(q)][:n]
    return Rotation.from_euler(euler, q).as_quat()


def split_coverage(
    ds: Any,
    *,
    within_deg: float = COVERAGE_DEG,
    beyond_deg: float = EXTRAPOLATION_DEG,
    limits: bool = True,
) -> dict[str, Any]:
    """Per split, the covered fraction of the limits (within ``within_deg`` of a pose); per
    evaluation split, the share of poses beyond ``beyond_deg`` of every train pose; warnings.
    Needs the dataset's rig (its limits). ``limits=False``: only the train-distance shares and
    the warnings (all ``align`` prints; the limits' samples and each split's own tree are most
    of the cost on a short log), the rig still required."""
    rows = ds.arrays()
    good = rows.gt_valid & np.isfinite(rows.quat).all(axis=1)
    rig_limits = ds.rig.limits  # no rig: no coverage (raises), with or without the samples
    samples = limit_samples(rig_limits, ds.euler) if limits else None
    chord = _chord(within_deg)
    out: dict[str, Any] = {
        "within_deg": within_deg,
        "beyond_deg": beyond_deg,
        "splits": {},
        "warnings": [],
    }
    kinds = set(ds.info.split.per_log) if ds.info.split is not None else set()
    train_tree = None
    for name in ("train", "val", "test"):
        poses = _thin(rows.quat[good & (rows.split == name)], MAX_POSES)
        if len(poses) == 0:
            continue
        entry: dict[str, Any] = {"poses": int(np.count_nonzero(good & (rows.split == name)))}
        tree = _tree(poses) if samples is not None or name == "train" else None
        if samples is not None and tree is not None:
            d, _ = tree.query(samples, distance_upper_bound=chord)
            entry["limits_covered_percent"] = round(100 * float(np.mean(np.isfinite(d))), 2)
        if name == "train":
            train_tree = tree
        elif train_tree is not None:
            d, _ = train_tree.query(poses, distance_upper_bound=_chord(beyond_deg))
            far = 100 * float(np.mean(~np.isfinite(d)))
            entry["beyond_train_percent"] = round(far, 2)
            if far > EXTRAPOLATION_WARN_PERCENT:
                hint = " or use --split interleaved" if kinds & {"contiguous", "by-log"} else ""
                out["warnings"].append(
                    f"{ds.path}: {far:.1f} % of the {name} poses lie more than {beyond_deg:g}° "
                    f"from every train pose: {name} figures include extrapolation there (record "
                    f"more of the workspace{hint})"
                )
        out["splits"][name] = entry
    return out
