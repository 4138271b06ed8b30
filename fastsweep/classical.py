"""The training-free plane sweep baseline: the demo's pipeline and what ``eval`` measures the
network against, built from the library's own ops.

1. features: each fisheye image's colour at stride s (a binomial blur, then every s-th pixel, so
   feature pixel j sits on image pixel s·j as SPEC §1 wants: the sweep's ``feature_pixels="centre"``),
   plus the camera's FoV mask;
2. :func:`fastsweep.sweep` onto D spheres around the rig centre;
3. a matching response from cross-camera agreement (:func:`matching_response`);
4. :func:`fastsweep.softargmax_confidence` -> inverse-depth index, confidence, entropy, p̂;
5. :func:`fastsweep.resample` of the camera-averaged colour volume at the predicted index: a
   depth-aware stitched panorama.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import torch
import torch.nn.functional as F

from .cameras import Rig
from .geometry import inverse_depths, sweep_grid
from .ops import resample, softargmax_confidence, sweep
from .types import Prediction

__all__ = ["features_at_stride", "matching_response", "classical_stride", "classical_sweep", "classical_predictor",
           "STEPS"]

# the names classical_sweep reports to its ``progress`` callback, in order
STEPS = ("features and sweep grid", "sweep", "matching response", "softargmax_confidence",
         "resample (stitched panorama)")


def features_at_stride(images: torch.Tensor, stride: int = 2) -> torch.Tensor:
    """Images ``(K, h, w, C)`` in [0, 1] -> features ``(K, C, ceil(h/s), ceil(w/s))`` float32.

    A separable binomial blur (a "same"-padded convolution), then every s-th pixel: feature
    pixel j is image pixel s·j.
    """
    x = images.permute(0, 3, 1, 2).float()
    if stride == 1:
        return x
    taps = {2: [1.0, 2.0, 1.0], 4: [1.0, 4.0, 6.0, 4.0, 1.0]}.get(stride)
    if taps is None:
        taps = [1.0] * (2 * (stride // 2) + 1)
    k = torch.tensor(taps, dtype=x.dtype, device=x.device)
    k = k / k.sum()
    C = x.shape[1]
    r = len(taps) // 2
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)
    return x[:, :, ::stride, ::stride]


def _box_filter(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k×k window of ``(B, D, H, W)``: columns wrap (360°), rows replicate."""
    if k <= 1:
        return x
    r = k // 2
    B, D, H, W = x.shape
    y = x.reshape(B * D, 1, H, W)
    y = F.pad(y, (r, r, 0, 0), mode="circular")
    y = F.pad(y, (0, 0, r, r), mode="replicate")
    return F.avg_pool2d(y, k, stride=1).reshape(B, D, H, W)


def matching_response(S: torch.Tensor, K: int, window: int = 3, sigma2: float = 3e-5, bias: float = 4.0,
                      view_penalty: float = 10.0):
    """Cross-camera agreement of a swept volume whose last channel per camera is its FoV mask.

    ``V = b − var/σ² − κ·(n_max − n)``: the variance over the n cameras that see a sample
    (window-averaged, columns wrapping), minus a penalty for each camera fewer than the most
    that see any hypothesis of that pixel — near spheres are seen by fewer cameras, and two
    cameras agree by chance far more often than three. Samples seen by fewer than two cameras
    get the lowest response of their pixel's range.

    Args:
        S: ``(B, K·(C+1), D, H, W)`` swept features, camera-major, mask last per camera.

    Returns:
        ``V (B, D, H, W)`` responses, ``mean (B, C, D, H, W)`` camera-averaged features,
        ``seen (B, D, H, W)`` number of cameras seeing each sample (all float32).
    """
    B, KC1, D, H, W = S.shape
    S = S.reshape(B, K, KC1 // K, D, H, W).float()
    feats, w = S[:, :, :-1], (S[:, :, -1:] > 0.999).float()
    seen = w.sum(1)[:, 0]
    mean = (feats * w).sum(1) / seen.clamp_min(1)[:, None]
    var = (((feats - mean[:, None]) ** 2) * w).sum(1).mean(1) / seen.clamp_min(1)
    var = _box_filter(var, window)
    n = _box_filter(seen, window)
    V = bias - var / sigma2 - view_penalty * (n.amax(1, keepdim=True) - n)
    V = torch.where(seen >= 2, V, V.amin(1, keepdim=True))
    return V, mean, seen


def classical_stride(image_height: int) -> int:
    """The feature stride the classical sweep uses on images of this height: a power of two
    that brings the features to about 192 rows (the embedded scene's 384-row images at stride 2;
    the real captures' 768 rows at stride 4)."""
    return 1 << max(0, int(round(math.log2(max(image_height / 192, 1)))))


def classical_sweep(rig: Rig, images: torch.Tensor, masks: torch.Tensor, H: int, W: int, D: int, *,
                    stride: Optional[int] = None, device="cpu", min_depth: Optional[float] = None,
                    phi_max_deg: float = 45.0, progress: Optional[Callable[[str], None]] = None) -> dict:
    """The classical plane sweep on one frame.

    Args:
        images: ``(K, h, w, 3)`` float in [0, 1]; masks: ``(K, h, w)`` bool, True = inside the FoV.
        H, W, D: output panorama size and number of hypotheses.
        stride: feature stride (default :func:`classical_stride` of the image height).
        min_depth: default ``rig.min_depth``.
        progress: called with each of :data:`STEPS` as it finishes.

    Returns:
        ``{"out": SoftArgmaxOutput of (1, H, W) maps, "panorama": (3, H, W) float32 in [0, 1],
        "V": (1, D, H, W) responses, "seen": (1, D, H, W) cameras per sample, "stride": int}``.
    """
    step = progress or (lambda what: None)
    s = classical_stride(images.shape[1]) if stride is None else int(stride)
    feats = features_at_stride(torch.cat([images, masks[..., None].to(images.dtype)], -1), s)
    feats = feats.to(device)[None]  # (1, K, C+1, h, w)
    md = rig.min_depth if min_depth is None else min_depth
    if md is None:
        raise ValueError("min_depth: the rig has none (omnimvs_sweep_min_depth); pass one")
    q = inverse_depths(D, md)
    # its features are every s-th pixel of the blurred image, feature pixel j on image pixel s·j:
    # SPEC §1's pixel centres (OmniMVS's normalisation, for networks trained with it, would put
    # these samples up to half a feature pixel off)
    grid = sweep_grid(rig, q, H, W, stride=s, phi_max_deg=phi_max_deg, device=device, feature_pixels="centre")
    step(STEPS[0])
    S = sweep(feats, grid)
    step(STEPS[1])
    V, mean, seen = matching_response(S, len(rig))
    step(STEPS[2])
    out = softargmax_confidence(V, lambda_v=0.5)
    step(STEPS[3])
    pano = resample([mean], out.index, wrap_x=True)
    step(STEPS[4])
    return {"out": out, "panorama": pano[0], "V": V, "seen": seen, "stride": s}


def classical_predictor(rig: Rig, size, num_indices: int, min_depth: Optional[float] = None,
                        phi_max_deg: float = 45.0, stride: Optional[int] = None,
                        device=None) -> Callable[[dict], Prediction]:
    """``batch -> Prediction`` of :func:`classical_sweep`, one frame at a time (a batch dict of
    :mod:`fastsweep.data`: ``images (B, K, 3, h, w)``, ``masks (B, K, h, w)`` True = invalid or
    None). ``stride`` defaults to :func:`classical_stride` of the image height; ``device`` to the
    batch's."""
    H, W = int(size[0]), int(size[1])
    md = rig.min_depth if min_depth is None else min_depth

    @torch.no_grad()
    def predict(batch: dict) -> Prediction:
        images = batch["images"]
        dev = torch.device(device) if device is not None else images.device
        B = images.shape[0]
        masks = batch.get("masks")
        if masks is None:
            masks = ~rig.valid_masks(device=images.device)[None].expand(B, -1, -1, -1)
        outs = []
        for b in range(B):
            res = classical_sweep(rig, images[b].permute(0, 2, 3, 1).to(dev), ~masks[b].to(dev), H, W, num_indices,
                                  stride=stride, device=dev, min_depth=md, phi_max_deg=phi_max_deg)
            outs.append(res["out"])
        cat = lambda name: torch.cat([getattr(o, name) for o in outs]).float()  # noqa: E731
        return Prediction(cat("index"), cat("confidence"), cat("entropy"), cat("prob_at_index"), None)

    return predict
