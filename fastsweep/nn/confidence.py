"""``SoftArgmaxConfidence``: the module over :func:`fastsweep.softargmax_confidence`."""

from __future__ import annotations

from torch import Tensor, nn

from fastsweep import checks
from fastsweep.ops import softargmax_confidence
from fastsweep.types import SoftArgmaxOutput


class SoftArgmaxConfidence(nn.Module):
    """Soft-argmax, expectation, confidence, entropy and p̂ over the depth axis (SPEC §2.2).

    Args:
        lambda_v: confidence scale λ_v in ``ĉ = σ(λ_v·v̂)`` (paper: 0.5); finite (NaN or ±inf
            would make every confidence NaN or a step, so they are refused by name).

    ``forward(V)``: V ``(B, D, H, W)`` float16/bfloat16/float32 responses ->
    :class:`~fastsweep.types.SoftArgmaxOutput` of ``(B, H, W)`` float32 maps.
    """

    def __init__(self, lambda_v: float = 0.5):
        super().__init__()
        self.lambda_v = checks.finite_float("lambda_v", lambda_v, "a finite number (ĉ = σ(λ_v·v̂); the paper: 0.5)")

    def forward(self, V: Tensor) -> SoftArgmaxOutput:
        return softargmax_confidence(V, self.lambda_v)

    def extra_repr(self) -> str:
        return f"lambda_v={self.lambda_v}"
