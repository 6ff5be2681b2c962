"""Torch versions of the rotation maths in :mod:`joint_calib.rotations` (same conventions).

The 6D layout is the one documented there: the first two *columns* of ``R`` stacked,
``[R00, R10, R20, R01, R11, R21]``; :func:`sixd_to_matrix` is Zhou et al.'s Gram–Schmidt map
back to ``SO(3)`` and is differentiable, so networks predict 6D and are trained on the matrix.
"""

from __future__ import annotations

import torch

from joint_calib.rotations import SIXD_EPS


def sixd_to_matrix(six: torch.Tensor, eps: float = SIXD_EPS) -> torch.Tensor:
    """6D ``(..., 6)`` → rotation matrices ``(..., 3, 3)`` (columns b1, b2, b3).

    The same total map as :func:`joint_calib.rotations.sixd_to_matrix` (each column scaled by its
    largest entry; the x axis where the first column has no direction; the axis least aligned with
    b1 where the second has none or is parallel), in operations that ONNX exports.
    """
    a1, a2 = _scaled(six[..., 0:3]), _scaled(six[..., 3:6])
    n1 = a1.norm(dim=-1, keepdim=True)
    good1 = n1 > eps
    ex = torch.zeros_like(a1) + torch.tensor([1.0, 0.0, 0.0], dtype=a1.dtype, device=a1.device)
    b1 = torch.where(good1, a1 / torch.where(good1, n1, torch.ones_like(n1)), ex)
    a2p = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    axis = torch.nn.functional.one_hot(b1.abs().argmin(dim=-1), 3).to(b1.dtype)
    axis_p = axis - (b1 * axis).sum(dim=-1, keepdim=True) * b1
    axis_p = axis_p / axis_p.norm(dim=-1, keepdim=True)
    n2 = a2p.norm(dim=-1, keepdim=True)
    good2 = n2 > eps
    b2 = torch.where(good2, a2p / torch.where(good2, n2, torch.ones_like(n2)), axis_p)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def _scaled(v: torch.Tensor) -> torch.Tensor:
    bad = (torch.isnan(v) | torch.isinf(v)).any(dim=-1, keepdim=True)  # (isfinite: no ONNX op)
    v = torch.where(bad, torch.zeros_like(v), v)
    m = v.abs().amax(dim=-1, keepdim=True)
    return v / torch.where(m > 0, m, torch.ones_like(m))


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
