"""Torch versions of the rotation maths in :mod:`joint_calib.rotations` (same conventions).

The 6D layout is the one documented there: the first two *columns* of ``R`` stacked,
``[R00, R10, R20, R01, R11, R21]``; :func:`sixd_to_matrix` is Zhou et al.'s Gram–Schmidt map
back to ``SO(3)`` and is differentiable, so networks predict 6D and are trained on the matrix.
"""

from __future__ import annotations

import torch


def sixd_to_matrix(six: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """6D ``(..., 6)`` → rotation matrices ``(..., 3, 3)`` (columns b1, b2, b3)."""
    a1, a2 = six[..., 0:3], six[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
    a2p = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = a2p / a2p.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_sixd(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` → 6D ``(..., 6)`` (first two columns, column-major)."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def chordal_loss(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Squared Frobenius distance ``‖R̂ − R‖²`` per element ``(...)``; equals ``4(1 − cos θ)``."""
    return ((pred - true) ** 2).sum(dim=(-2, -1))


def geodesic_angle(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Angle (rad) between rotation matrices ``(..., 3, 3)`` (for metrics, not for gradients)."""
    trace = (pred * true).sum(dim=(-2, -1))
    return torch.arccos(((trace - 1.0) / 2.0).clamp(-1.0, 1.0))
