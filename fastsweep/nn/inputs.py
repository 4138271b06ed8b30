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

__all__ = ["standardize_images", "grey_of", "check_grey", "GREY"]

# a constant image (std 0) standardises to 0 instead of 0/0 = NaN
STD_FLOOR = 1e-6
GREY = ("mean", "omnimvs")
# 8-bit values stored as floats (n/255 in float32) land within ~2e-5 of their integers at the
# 255 scale; a channel mean of integers is an integer or a third off one: truncating 255·mean
# plus this margin gives the integer OmniMVS's uint8 truncation gives
_UINT8_MARGIN = 1e-3


def check_grey(grey) -> str:
    """``grey`` of :func:`standardize_images`: ``"mean"`` or ``"omnimvs"``, else refused by name."""
    if not isinstance(grey, str) or grey not in GREY:
        raise ValueError(f"grey: expected 'mean' (the channel mean) or 'omnimvs' (OmniMVS's rgb2gray, the mean "
                         f"truncated to 8 bits), got {grey!r}")
    return grey


def grey_of(images: Tensor, grey: str = "mean") -> Tensor:
    """``(..., 3, h, w)`` colour -> ``(..., 1, h, w)`` grey, in the images' dtype.

    ``"mean"``: the mean of the three channels. ``"omnimvs"``: OmniMVS's ``rgb2gray``
    (``utils/image.py``: the channel mean of its uint8 image in float64, cast back to uint8, so
    truncated): ``⌊255·mean⌋/255`` for images in ``[0, 1]`` (8-bit values / 255, as fastsweep's
    readers give them), 8-bit inputs exactly as OmniMVS truncates them.
    """
    check_grey(grey)
    m = images.mean(-3, keepdim=True)
    if grey == "omnimvs":
        m = torch.floor(m * 255 + _UINT8_MARGIN).clamp(0, 255) / 255
    return m


def standardize_images(images: Tensor, masks: Optional[Tensor] = None, channels: int = 1,
                       grey: str = "mean") -> Tensor:
    """OmniMVS's input preparation.

    Args:
        images: ``(B, K, 1 or 3, h, w)`` float (any float dtype; ``[0, 1]`` or, with
            ``grey="mean"``, any other scale: the result does not depend on it).
        masks: None (every pixel valid), ``(K, h, w)`` or ``(B, K, h, w)`` bool, True = invalid
            (outside the field of view: OmniMVS's ``invalid_mask``).
        channels: 1 — grey: a colour image becomes grey (:func:`grey_of`); 3 — colour: a grey
            image is repeated into three channels (OmniMVS's ``use_rgb`` with a grey input).
        grey: how colour becomes grey (``channels=1``): ``"mean"`` — the mean of the float
            channels; ``"omnimvs"`` — OmniMVS's ``rgb2gray``, that mean truncated to 8 bits
            (images in ``[0, 1]``). A grey input is taken as it is either way.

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
    check_grey(grey)
    x = images.to(torch.promote_types(images.dtype, torch.float32))
    if channels == 1 and x.shape[2] == 3:
        x = grey_of(x, grey)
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
