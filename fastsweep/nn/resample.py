"""``SweptFeatureResampler``: the module over :func:`fastsweep.resample`."""

from __future__ import annotations

from typing import Optional, Sequence

from torch import Tensor, nn

from fastsweep.ops import resample


class SweptFeatureResampler(nn.Module):
    """Trilinear resampling of the 3D encoder's volumes at the predicted index (SPEC §2.3).

    Args:
        wrap_x: columns wrap around (360° panorama, default); False clamps them.
        reductions: r_i per volume; inferred from the shapes when None.

    ``forward(volumes, index)``: volumes ``[(B, C_i, D/r_i, H/r_i, W/r_i)]`` (one dtype),
    index ``(B, H, W)`` float -> ``(B, ΣC_i, H, W)`` in the volumes' dtype.
    """

    def __init__(self, wrap_x: bool = True, reductions: Optional[Sequence[int]] = None):
        super().__init__()
        self.wrap_x = bool(wrap_x)
        self.reductions = None if reductions is None else [int(r) for r in reductions]

    def forward(self, volumes, index: Tensor) -> Tensor:
        return resample(volumes, index, wrap_x=self.wrap_x, reductions=self.reductions)

    def extra_repr(self) -> str:
        return f"wrap_x={self.wrap_x}, reductions={self.reductions}"
