"""Datasets of ``train`` / ``eval`` / ``predict``: batches are dicts.

A batch::

    {"images":     (B, K, 3, h, w) float32 in [0, 1] (0 outside each camera's FoV),
     "masks":      (B, K, h, w) bool, True = invalid (outside the FoV), or None,
     "gt_index":   (B, H, W) float32 fractional inverse-depth index (q_min = 0), or None,
     "valid":      (B, H, W) bool, pixels whose ground truth counts, or None,
     "gt_normals": (B, 3, H, W) float32 unit normals facing the rig centre (NaN where
                   undefined: mask the normal loss with ``valid & isfinite``), or None,
     "names":      list[str]}

Two sources, one module each:

* :mod:`fastsweep.data.scenes` — :func:`synthetic_batch` / :class:`SyntheticScenes`: fresh scenes
  of the embedded generator, and the training / held-out seeds;
* :mod:`fastsweep.data.omnimvs` — :class:`OmniMVSDataset`: OmniMVS-format folders as the public
  datasets ship them (images, ``config.yaml``, the official two-page GT TIFFs, split lists).
"""

from .omnimvs import OFFICIAL_SPLITS, OmniMVSDataset, collate, read_inverse_depth, to_device
from .scenes import VALIDATION_SEED_BASE, SyntheticScenes, synthetic_batch, training_seeds, validation_seeds

__all__ = ["SyntheticScenes", "synthetic_batch", "OmniMVSDataset", "collate", "read_inverse_depth", "to_device",
           "OFFICIAL_SPLITS", "VALIDATION_SEED_BASE", "validation_seeds", "training_seeds"]
