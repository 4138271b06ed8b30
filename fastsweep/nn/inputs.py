"""The network's input: grey (or colour) images standardised per image over their valid pixels,
as OmniMVS's ``dataset.py`` prepares them (``utils/image.py`` ``rgb2gray`` / ``normalizeImage``).

:class:`~fastsweep.nn.OmniMVSNet` calls :func:`standardize_images` at the start of its forward,
so training, evaluation, ``predict`` and the demo all feed it raw ``[0, 1]`` images and get the
same preparation; nothing else in fastsweep standardises images.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from fastsweep import checks

__all__ = ["standardize_images"]

# a constant image (std 0) standardises to 0 instead of 0/0 = NaN
STD_FLOOR = 1e-6


def standardize_images(images: Tensor, masks: Optional[Tensor] = None, channels: int = 1) -> Tensor:
    """OmniMVS's input preparation.

    Args:
        images: ``(B, K, 1 or 3, h, w)`` float (any float dtype; ``[0, 1]`` or any other scale:
            the result does not depend on it).
        masks: None (every pixel valid), ``(K, h, w)`` or ``(B, K, h, w)`` bool, True = invalid
            (outside the field of view: OmniMVS's ``invalid_mask``).
        channels: 1 — grey: a colour image becomes the mean of its three channels (OmniMVS's
            ``rgb2gray(channel_wise_mean=True)``, without its rounding back to uint8); 3 — colour:
            a grey image is repeated into three channels (OmniMVS's ``use_rgb`` with a grey input).

    Returns:
        ``(B, K, channels, h, w)`` in float32 (float64 for float64 images): each image and channel
        minus its mean, divided by its standard deviation (population, ``np.nanstd``), both over
        its valid pixels; invalid pixels are 0. An image with no valid pixel is 0 everywhere; a
        constant one is 0 (the deviation is floored at 1e-6).
    """
    if channels not in (1, 3):
        raise ValueError(f"channels: expected 1 (grey) or 3 (colour), got {channels!r}")
    if not isinstance(images, Tensor) or not images.is_floating_point():
        got = images.dtype if isinstance(images, Tensor) else type(images).__name__
        raise TypeError(f"images: expected a float tensor of shape (B, K, 1 or 3, h, w), got {got}")
    if images.ndim != 5 or images.shape[2] not in (1, 3):
        raise ValueError(f"images: expected shape (B, K, 1 or 3, h, w), got {tuple(images.shape)}")
    x = images.to(torch.promote_types(images.dtype, torch.float32))
    if channels == 1 and x.shape[2] == 3:
        x = x.mean(2, keepdim=True)
    elif channels == 3 and x.shape[2] == 1:
        x = x.expand(-1, -1, 3, -1, -1)
    B, K, _, h, w = x.shape
    if masks is None:
        n = torch.full((), h * w, dtype=x.dtype, device=x.device)
        mean = x.mean((-2, -1), keepdim=True)
        dev = x - mean
    else:
        masks = checks.image_masks(masks, B, K, h, w, x.device)
        valid = (~masks)[:, :, None].to(x.dtype)  # (B or 1, K, 1, h, w)
        n = valid.sum((-2, -1), keepdim=True)
        mean = (x * valid).sum((-2, -1), keepdim=True) / n.clamp(min=1)
        dev = (x - mean) * valid
    std = (dev.square().sum((-2, -1), keepdim=True) / n.clamp(min=1)).sqrt()
    return dev / std.clamp(min=STD_FLOOR)
