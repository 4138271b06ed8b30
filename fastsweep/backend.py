"""Which implementation a registered op runs: the Triton kernel or the PyTorch reference.

``FASTSWEEP_BACKEND`` (read at every call, so tests can flip it):

* ``auto`` (default): CUDA tensors run Triton, CPU tensors the reference;
* ``triton``: Triton everywhere; on CPU tensors this needs ``TRITON_INTERPRET=1`` set before
  triton is imported (how the kernels are tested on machines without a GPU);
* ``reference``: the reference everywhere, CUDA included.

Float64 inputs always run the reference: the kernels accumulate in float32 by design.
"""

from __future__ import annotations

import os

import torch

_CHOICES = ("auto", "triton", "reference")


def backend() -> str:
    b = os.environ.get("FASTSWEEP_BACKEND", "auto").strip().lower() or "auto"
    if b not in _CHOICES:
        raise ValueError(f"FASTSWEEP_BACKEND: expected one of {_CHOICES}, got {b!r}")
    return b


def use_triton(t: torch.Tensor) -> bool:
    """True when an op on ``t`` should launch its Triton kernel."""
    if t.dtype == torch.float64:
        return False
    b = backend()
    if b == "auto":
        return t.device.type == "cuda"
    return b == "triton"
