"""The accumulation-dtype rule, at the bottom of the library: it imports nothing of fastsweep's,
so the camera models and the argument checks (which know the camera models) can both use it."""

from __future__ import annotations

import torch

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def acc_dtype(t: torch.Tensor) -> torch.dtype:
    """The dtype computations on ``t`` run in: float64 for float64, else float32."""
    return torch.float64 if t.dtype == torch.float64 else torch.float32
