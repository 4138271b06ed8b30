"""The fused ops, each one registered ``torch.library`` op with its own backward.

Layers, as in Liger-Kernel: private ``@triton.jit`` kernels and their launchers in
``fastsweep.kernels``; the registered op (CPU kernel = the reference, CUDA kernel = Triton, a
fake kernel for ``torch.compile``, ``register_autograd`` whose backward is itself a registered
op); the public function that validates its arguments.
"""

from .confidence import softargmax_confidence
from .resample import resample
from .sweep import sweep
from .sweep_conv import sweep_conv

__all__ = ["sweep", "softargmax_confidence", "resample", "sweep_conv"]
