"""``SphericalSweep``: the module over :func:`fastsweep.sweep`."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fastsweep.cameras import Rig
from fastsweep.geometry import sweep_grid
from fastsweep.ops import sweep


class SphericalSweep(nn.Module):
    """Sweep K fisheye feature maps onto spheres around the rig centre (SPEC §2.1).

    Args:
        rig: the K cameras (:class:`fastsweep.Rig`).
        inverse_depths: ``(N,)`` sphere inverse depths (1/m).
        size: ``(H, W)`` of the equirect output.
        stride: total stride s of the feature maps (image pixel u is feature pixel u/s).
        phi_max_deg: half-height of the equirect grid.

    ``forward(features)``: ``(B, K, C, h, w)`` (or a list of K ``(B, C, h, w)``) ->
    ``(B, K·C, N, H, W)`` in the features' dtype.

    Buffers: ``inverse_depths`` (saved in ``state_dict``) and the sampling grid
    ``(K, N, H, W, 2)`` float32 (not saved: it is recomputed from the rig).
    """

    def __init__(self, rig: Rig, inverse_depths, size, stride: int = 1, phi_max_deg: float = 45.0):
        super().__init__()
        self.rig = rig
        self.size = (int(size[0]), int(size[1]))
        self.stride = int(stride)
        self.phi_max_deg = float(phi_max_deg)
        q = torch.as_tensor(inverse_depths, dtype=torch.float64)
        self.register_buffer("inverse_depths", q.float())
        grid = sweep_grid(rig, q, *self.size, stride=self.stride, phi_max_deg=self.phi_max_deg)
        self.register_buffer("grid", grid, persistent=False)

    def forward(self, features) -> Tensor:
        return sweep(features, self.grid)

    def extra_repr(self) -> str:
        return (f"cameras={len(self.rig)}, num_spheres={self.inverse_depths.numel()}, size={self.size}, "
                f"stride={self.stride}")
