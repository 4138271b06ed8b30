"""The paper's measures (SPEC §3): index errors, AUC of a confidence map, OptAUC, γ.

Shapes: per-pixel maps ``(B, H, W)`` (any shape works where only elementwise ops are involved);
``valid`` bool of the same shape.
"""

from __future__ import annotations

import math

import torch

__all__ = ["percent_error", "index_errors", "auc", "opt_auc", "outlier_ratio", "combined_confidence",
           "normal_errors"]


def percent_error(index: torch.Tensor, gt_index: torch.Tensor, num_indices: int) -> torch.Tensor:
    """``ε = 100/D·|d̂ − d*|`` per pixel (same shape as the inputs)."""
    return 100.0 / num_indices * (index - gt_index).abs()


def _valid(valid, like: torch.Tensor) -> torch.Tensor:
    if valid is None:
        return torch.ones_like(like, dtype=torch.bool)
    if valid.shape != like.shape:
        raise ValueError(f"valid: expected shape {tuple(like.shape)}, got {tuple(valid.shape)}")
    return valid.to(torch.bool)


def index_errors(index, gt_index, valid, num_indices: int) -> dict:
    """The index errors of one map over its valid pixels (Table II; OmniMVS ``evalError``).

    Returns ``{"mae", "mse", "rms", "over1", "over3", "over5", "valid_pixels",
    "nonfinite_pixels"}``: the mean, mean square and root mean square of ε (in % of the index
    range), the share of pixels (in %) with ε > 1, 3, 5, and the pixel counts. A pixel counts
    where ``valid`` holds, the ground truth is finite and the prediction is finite: as OmniMVS
    drops NaN predictions from the valid pixels, non-finite ones (NaN, ±inf) are dropped here
    and counted in ``nonfinite_pixels`` (of the valid pixels with finite ground truth). With no
    pixel left every measure is NaN (never 0, which would read as perfect).
    """
    valid = _valid(valid, index) & torch.isfinite(gt_index)
    finite = torch.isfinite(index)
    counted = valid & finite
    e = percent_error(index.double(), gt_index.double(), num_indices)[counted]
    out = {"valid_pixels": int(e.numel()), "nonfinite_pixels": int((valid & ~finite).sum())}
    if e.numel() == 0:
        return {**{k: float("nan") for k in ("mae", "mse", "rms", "over1", "over3", "over5")}, **out}
    mse = float((e * e).mean())
    return {
        "mae": float(e.mean()),
        "mse": mse,
        "rms": math.sqrt(mse),
        "over1": float(100.0 * (e > 1).double().mean()),
        "over3": float(100.0 * (e > 3).double().mean()),
        "over5": float(100.0 * (e > 5).double().mean()),
        **out,
    }


def outlier_ratio(percent_error: torch.Tensor, valid=None, tau: float = 1.0) -> float:
    """Share (0..1) of valid pixels with ε > τ; pixels whose ε is not finite (a NaN or infinite
    prediction) are left out, not counted as inliers. NaN when no pixel is left."""
    valid = _valid(valid, percent_error) & torch.isfinite(percent_error)
    if not bool(valid.any()):
        return float("nan")
    return float((percent_error[valid] > tau).double().mean())


def auc(confidence: torch.Tensor, percent_error: torch.Tensor, valid=None, tau: float = 1.0) -> float:
    """Area under the outlier-share curve of a confidence map (paper Eq. auc), ``100·∫ dρ``.

    Pixels are ranked by decreasing confidence; for each fraction ρ the share of outliers
    (ε > τ) among the top ρ is taken, pixels of equal confidence entering together; the integral
    is the mean over ρ = 1/n, 2/n, …, 1. Lower is better; a perfect ranking reaches
    :func:`opt_auc` of the outlier ratio, a random one about 100·ε. NaN confidence ranks last.
    Pixels whose ε is not finite (a NaN or infinite prediction) are left out, as
    :func:`index_errors` leaves them out; NaN when no pixel is left.
    """
    valid = _valid(valid, confidence)
    if percent_error.shape != confidence.shape:
        raise ValueError(f"percent_error: expected shape {tuple(confidence.shape)}, got "
                         f"{tuple(percent_error.shape)}")
    valid = valid & torch.isfinite(percent_error)
    c = confidence[valid].double().flatten()
    c = torch.where(torch.isnan(c), torch.full_like(c, -math.inf), c)
    out = (percent_error[valid].flatten() > tau).double()
    n = c.numel()
    if n == 0:
        return float("nan")
    order = torch.argsort(c, descending=True, stable=True)
    c, out = c[order], out[order]
    cum = torch.cumsum(out, 0)
    last = torch.ones(n, dtype=torch.bool, device=c.device)
    last[:-1] = c[1:] != c[:-1]  # last member of each tie group
    ends = torch.nonzero(last).flatten()
    sizes = torch.diff(ends, prepend=torch.tensor([-1], device=c.device))
    share = cum[ends] / (ends + 1).double()
    return float(100.0 * (sizes.double() * share).sum() / n)


def opt_auc(outlier_ratio: float) -> float:
    """``OptAUC = 100·(ε + (1−ε)·ln(1−ε))``: the AUC of a perfect ranking (paper Eq. opt_auc)."""
    e = float(outlier_ratio)
    if not 0.0 <= e <= 1.0:
        raise ValueError(f"outlier_ratio: expected a share in [0, 1], got {e}")
    return 100.0 * (e + ((1 - e) * math.log(1 - e) if e < 1 else 0.0))


def combined_confidence(confidence, prob_at_index, alpha: float = 1.0, beta: float = 1e-6):
    """``γ_{α,β} = ĉ^α·p̂^β`` (paper: α = 1, β ∈ {1e−6, 1e−3}); same shape as the inputs."""
    return confidence.pow(alpha) * prob_at_index.pow(beta)


NORMAL_THRESHOLDS_DEG = (11.25, 22.5, 30.0)


def _median(x: torch.Tensor) -> torch.Tensor:
    """The median of a 1-D tensor, the mean of the two middle values for an even count
    (``torch.median`` returns the lower one)."""
    s = torch.sort(x).values
    k = s.numel()
    return s[k // 2] if k % 2 else 0.5 * (s[k // 2 - 1] + s[k // 2])


def normal_errors(normals: torch.Tensor, gt_normals: torch.Tensor, valid=None) -> dict:
    """Angle errors of normals ``(B, 3, H, W)`` against ground truth ``(B, 3, H, W)``, in degrees.

    The surface-normal literature's measures (the paper shows its normals only as pictures):
    ``{"mean", "median", "rmse"}`` of the per-pixel angle ``atan2(‖n̂ × n*‖, n̂·n*)`` and
    ``"under11.25"``, ``"under22.5"``, ``"under30"``: the share (in %) of pixels within that
    angle. Taken over the ``valid`` ``(B, H, W)`` pixels where both normals are finite;
    ``"coverage"`` is that share (in %) of the valid pixels with a finite ground truth — the
    plane fit leaves pixels undefined (NaN), and they are not counted as errors. Normals need not
    be unit length (the angle does not depend on it).
    """
    if normals.ndim != 4 or normals.shape[1] != 3:
        raise ValueError(f"normals: expected shape (B, 3, H, W), got {tuple(normals.shape)}")
    if gt_normals.shape != normals.shape:
        raise ValueError(f"gt_normals: expected shape {tuple(normals.shape)}, got {tuple(gt_normals.shape)}")
    n, g = normals.double(), gt_normals.double()
    valid = _valid(valid, n[:, 0]) & torch.isfinite(g).all(1)
    defined = valid & torch.isfinite(n).all(1)
    keys = ("mean", "median", "rmse") + tuple(f"under{t:g}" for t in NORMAL_THRESHOLDS_DEG)
    total = int(valid.sum())
    if int(defined.sum()) == 0:
        out = {k: float("nan") for k in keys}
        out["coverage"] = 0.0 if total else float("nan")
        return out
    cross = torch.linalg.cross(n, g, dim=1).norm(dim=1)
    ang = torch.rad2deg(torch.atan2(cross, (n * g).sum(1)))[defined]
    out = {
        "mean": float(ang.mean()),
        "median": float(_median(ang)),
        "rmse": float(torch.sqrt((ang * ang).mean())),
    }
    for t in NORMAL_THRESHOLDS_DEG:
        out[f"under{t:g}"] = float(100.0 * (ang < t).double().mean())
    out["coverage"] = 100.0 * ang.numel() / total
    return out
