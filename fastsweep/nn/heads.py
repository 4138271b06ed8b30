"""``NormalHead``: surface normals from the swept feature volumes resampled at the predicted
index (the paper's Swept Feature Volume Resampling head)."""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fastsweep.geometry import equirect_rays

from .layers import WrapConv2d

__all__ = ["NormalHead", "ray_frames"]


def ray_frames(H: int, W: int, phi_max_deg: float = 45.0) -> Tensor:
    """Per-pixel orthonormal frames of the equirect grid: ``(3, 3, H, W)`` float32, ``frames[a]``
    the rig-frame axis a at every pixel: a = 0 horizontal (towards increasing x), a = 2 the
    outward ray, a = 1 = 2 × 0 (towards increasing y, i.e. down)."""
    ray = equirect_rays(H, W, phi_max_deg)  # (H, W, 3) float64, rig frame
    y_axis = torch.tensor([0.0, 1.0, 0.0], dtype=ray.dtype)
    east = torch.linalg.cross(y_axis.expand_as(ray), ray, dim=-1)  # horizontal, ⟂ ray; never zero (|lat| < 90°)
    east = east / torch.linalg.vector_norm(east, dim=-1, keepdim=True)
    # orient with the column direction (d ray / d lon points to increasing x)
    lon_step = torch.roll(ray, -1, dims=1) - ray
    east = torch.where(((east * lon_step).sum(-1, keepdim=True) < 0), -east, east)
    down = torch.linalg.cross(ray, east, dim=-1)
    return torch.stack([east, down, ray]).permute(0, 3, 1, 2).float().contiguous()


# On the CPU the head runs channels-last (see forward); False: as its input comes (NCHW).
HEAD_CHANNELS_LAST = True


class NormalHead(nn.Module):
    """A few 2D convolutions from the resampled features (and the index) to unit normals.

    Columns wrap around (circular padding along x, the panorama is 360°); rows are zero-padded.
    The head predicts each normal in its pixel's ray frame (horizontal, down, outward ray: a
    translation-equivariant network cannot know its longitude) and, with ``size``, turns it into
    the rig frame — the frame of :func:`fastsweep.synthetic.ground_truth` and
    :func:`fastsweep.normals_from_index`. The last bias starts at (0, 0, −1): normals facing the
    rig centre.

    Args:
        in_channels: channels of the resampled features (ΣC_i).
        hidden: channels of the hidden 3×3 convolutions (each followed by BatchNorm and ELU).
        num_indices: D; when given, ``index / (D − 1)`` is one more input channel.
        size: ``(H, W)`` of the output grid; rig-frame normals. None: ray-frame normals.
        phi_max_deg: half-height of the equirect grid (for the frames).

    ``forward(features, index=None)``: features ``(B, in_channels, H, W)`` any float dtype, index
    ``(B, H, W)`` (required when ``num_indices`` was given) -> ``(B, 3, H, W)`` float32 unit
    vectors (float64 for a float64 head).
    """

    def __init__(self, in_channels: int, hidden: Sequence[int] = (64, 32), num_indices: Optional[int] = None,
                 size: Optional[Sequence[int]] = None, phi_max_deg: float = 45.0):
        super().__init__()
        self.in_channels = int(in_channels)
        self.num_indices = None if num_indices is None else int(num_indices)
        c = self.in_channels + (self.num_indices is not None)
        layers = []
        for h in hidden:
            layers += [WrapConv2d(c, h, 3, padding=1, bias=False), nn.BatchNorm2d(h), nn.ELU(inplace=True)]
            c = h
        self.body = nn.Sequential(*layers)
        self.out = WrapConv2d(c, 3, 3, padding=1, bias=True)
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor([0.0, 0.0, -1.0]))
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.phi_max_deg = float(phi_max_deg)
        if self.size is not None:
            self.register_buffer("frames", ray_frames(*self.size, self.phi_max_deg), persistent=False)
        else:
            self.frames = None

    def forward(self, features: Tensor, index: Optional[Tensor] = None) -> Tensor:
        if features.ndim != 4 or features.shape[1] != self.in_channels:
            raise ValueError(f"features: expected shape (B, {self.in_channels}, H, W), got {tuple(features.shape)}")
        B, _, H, W = features.shape
        if self.size is not None and (H, W) != self.size:
            raise ValueError(f"features: expected spatial size {self.size} (the head's size), got {(H, W)}")
        x = features
        if self.num_indices is not None:
            if index is None or index.shape != (B, H, W):
                raise ValueError(f"index: expected shape {(B, H, W)}, got "
                                 f"{None if index is None else tuple(index.shape)}")
            x = torch.cat([x, (index / (self.num_indices - 1)).to(x.dtype)[:, None]], 1)
        if x.device.type == "cpu" and HEAD_CHANNELS_LAST:
            # oneDNN's 3x3 convolutions of these few channels run ~2x faster forward + backward in
            # channels-last on the CPU (the training step, issue 29); the padded copies keep it
            x = x.contiguous(memory_format=torch.channels_last)
        n = self.out(self.body(x))
        n = n.to(torch.promote_types(n.dtype, torch.float32))
        if self.frames is not None:
            # elementwise, not einsum: autocast would run einsum's bmm in half precision
            n = (n[:, :, None] * self.frames.to(n.dtype)).sum(1)
        return F.normalize(n, dim=1, eps=1e-12)

    def extra_repr(self) -> str:
        return f"in_channels={self.in_channels}, num_indices={self.num_indices}, size={self.size}"
