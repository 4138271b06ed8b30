"""``fastsweep.nn``: ``nn.Module`` holders over the public ops, and the paper's network.

Each op module is a thin holder (kornia's pattern): it keeps what it precomputes as buffers, so
it moves with ``.to()`` and saves in ``state_dict`` what must be saved, and calls the op.
:class:`OmniMVSNet` is the network the paper trains (SPEC §4), built on them;
:func:`standardize_images` is its input preparation (OmniMVS's), the one every command gets.
"""

from .confidence import SoftArgmaxConfidence
from .heads import NormalHead
from .inputs import standardize_images
from .layers import TransferConv
from .network import ARCH_VERSION, FeatureExtractor, Hourglass3d, OmniMVSNet, OmniMVSOutput
from .resample import SweptFeatureResampler
from .sweep import SphericalSweep

__all__ = ["SphericalSweep", "SoftArgmaxConfidence", "SweptFeatureResampler", "NormalHead", "OmniMVSNet",
           "OmniMVSOutput", "FeatureExtractor", "Hourglass3d", "TransferConv", "standardize_images", "ARCH_VERSION"]
