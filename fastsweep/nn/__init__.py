"""``fastsweep.nn``: ``nn.Module`` holders over the public ops, and the paper's network.

Each module is a thin holder (kornia's pattern): it keeps what it precomputes as buffers, so
it moves with ``.to()`` and saves in ``state_dict`` what must be saved, and calls the op.
"""

from .confidence import SoftArgmaxConfidence
from .resample import SweptFeatureResampler
from .sweep import SphericalSweep

__all__ = ["SphericalSweep", "SoftArgmaxConfidence", "SweptFeatureResampler"]
