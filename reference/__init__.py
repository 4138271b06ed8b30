"""Pure-PyTorch references of the fused ops: the ground truth for the kernels.

Written for clarity in plain PyTorch, independent of the kernels' algorithms; they run on any
device and dtype (float64 included) and are differentiable through plain ops.
"""

from .confidence import softargmax_confidence, softargmax_confidence_backward
from .resample import resample, resample_backward, resample_forward
from .sweep import sweep, sweep_backward, sweep_forward
from .sweep_conv import sweep_conv, sweep_conv_backward, sweep_conv_forward

__all__ = [
    "sweep", "sweep_forward", "sweep_backward",
    "softargmax_confidence", "softargmax_confidence_backward",
    "resample", "resample_forward", "resample_backward",
    "sweep_conv", "sweep_conv_forward", "sweep_conv_backward",
]
