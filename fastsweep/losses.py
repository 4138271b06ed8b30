"""The paper's training losses (SPEC §3). Every per-pixel term is averaged over ``valid``.

Shapes: ``index``, ``confidence``, ``entropy``, ``gt_index``: ``(B, H, W)`` float;
``valid``: ``(B, H, W)`` bool; normals ``(B, 3, H, W)``. Invalid pixels may hold NaN ground
truth: they are excluded from the value and from the gradient.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .geometry import normals_from_index_plane_fit

__all__ = ["smooth_l1", "confidence_loss", "entropy_loss", "normal_loss", "normal_angle",
           "plane_fit_normal_loss"]


def _masked_mean(term: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    if valid.shape != term.shape:
        raise ValueError(f"valid: expected shape {tuple(term.shape)} like the per-pixel terms, got "
                         f"{tuple(valid.shape)}")
    valid = valid.to(torch.bool)
    term = torch.where(valid, term, torch.zeros_like(term))
    return term.sum() / valid.sum().clamp_min(1)


def smooth_l1(index: torch.Tensor, gt_index: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-pixel smooth L1 (β = 1) between d̂ and d*; ground truth of invalid pixels ignored."""
    gt = torch.where(valid.to(torch.bool), gt_index.to(index.dtype), index.detach())
    return F.smooth_l1_loss(index, gt, reduction="none", beta=1.0)


def confidence_loss(index, confidence, gt_index, valid, lambda_c: float = 1.0) -> torch.Tensor:
    """``L_conf = (1 + λ_c ĉ)·smoothL1(d̂, d*) − λ_c log ĉ`` (paper Eq. loss_conf), a scalar."""
    l1 = smooth_l1(index, gt_index, valid)
    tiny = torch.finfo(confidence.dtype).tiny
    term = (1 + lambda_c * confidence) * l1 - lambda_c * torch.log(confidence.clamp_min(tiny))
    return _masked_mean(term, valid)


def entropy_loss(index, entropy, gt_index, valid, lambda_h: float = 1.0, k: float = 10) -> torch.Tensor:
    """OmniMVS ``L_ent = smoothL1(d̂, d*) + λ_h·max(ĥ − log k, 0)``, a scalar."""
    term = smooth_l1(index, gt_index, valid) + lambda_h * torch.relu(entropy - math.log(k))
    return _masked_mean(term, valid)


def normal_angle(normals: torch.Tensor, gt_normals: torch.Tensor) -> torch.Tensor:
    """Per-pixel angle ``atan2(‖n̂ × n*‖, n̂·n*)`` in radians: ``(B, 3, H, W)`` -> ``(B, H, W)``."""
    if normals.ndim != 4 or normals.shape[1] != 3:
        raise ValueError(f"normals: expected shape (B, 3, H, W), got {tuple(normals.shape)}")
    if gt_normals.shape != normals.shape:
        raise ValueError(f"gt_normals: expected shape {tuple(normals.shape)}, got {tuple(gt_normals.shape)}")
    cross = torch.linalg.cross(normals, gt_normals, dim=1)
    # a tiny floor keeps the norm's gradient finite where the normals are parallel
    sin = torch.sqrt((cross * cross).sum(1) + torch.finfo(normals.dtype).tiny)
    return torch.atan2(sin, (normals * gt_normals).sum(1))


def normal_loss(normals, gt_normals, valid) -> torch.Tensor:
    """``L_normal``: the mean angle between predicted and ground-truth normals, a scalar."""
    gt = torch.where(valid.to(torch.bool)[:, None], gt_normals.to(normals.dtype), normals.detach())
    return _masked_mean(normal_angle(normals, gt), valid)


def plane_fit_normal_loss(index, gt_normals, valid, num_indices: int, min_depth: float,
                          max_depth: float = float("inf"), phi_max_deg: float = 45.0,
                          window: int = 11) -> torch.Tensor:
    """``L_normal`` of the paper's baseline normals: the mean angle (radians) between the 11×11
    plane-fit normals of the index map (:func:`fastsweep.geometry.normals_from_index_plane_fit`)
    and ``gt_normals (B, 3, H, W)``, over the ``valid (B, H, W)`` pixels where the fit is
    defined; a scalar, differentiable in ``index (B, H, W)`` (a geometric regulariser for a
    network without a normal head)."""
    n = normals_from_index_plane_fit(index, num_indices, min_depth, max_depth, phi_max_deg, window)
    defined = valid.to(torch.bool) & torch.isfinite(n).all(1) & torch.isfinite(gt_normals).all(1)
    # the undefined pixels hold NaN: swap in a constant, so that no NaN reaches a gradient
    filler = torch.tensor([0.0, 0.0, 1.0], dtype=n.dtype, device=n.device)[None, :, None, None]
    n = torch.where(defined[:, None], n, filler)
    gt = torch.where(defined[:, None], gt_normals.to(n.dtype), filler)
    return normal_loss(n, gt, defined)
