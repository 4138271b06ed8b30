"""What a run trains for and on: its rig, its network, the training batches (fresh synthetic
scenes or an OmniMVS-format dataset) and the held-out validation batches."""

from __future__ import annotations

import os
import sys

import numpy as np
import torch

from .. import data, synthetic
from ..cameras import Rig
from ..data import to_device
from .config import TrainConfig
from .distributed import Dist

__all__ = ["training_rig", "build_network", "SyntheticSource", "DatasetSource", "training_source",
           "validation_batches"]


def training_rig(cfg: TrainConfig) -> Rig:
    """The rig the run trains for: ``data``'s config, ``rig``, or the default rig, scaled."""
    if cfg.data is not None:
        if not os.path.isdir(cfg.data):
            raise FileNotFoundError(f"{os.path.abspath(cfg.data)}: dataset folder not found")
        config = os.path.join(cfg.data, "config.yaml")
        if not os.path.isfile(config):
            raise FileNotFoundError(f"{os.path.abspath(config)}: OmniMVS config not found "
                                    "(the dataset folder needs config.yaml)")
        return Rig.from_omnimvs_config(config)
    if cfg.rig is not None:
        if not os.path.isfile(cfg.rig):
            raise FileNotFoundError(f"{os.path.abspath(cfg.rig)}: rig config not found")
        return Rig.from_omnimvs_config(cfg.rig).scaled(cfg.image_scale)
    return synthetic.default_rig(cfg.image_scale, min_depth=1.0 if cfg.min_depth is None else cfg.min_depth)


def build_network(cfg: TrainConfig, rig: Rig):
    """The run's ``OmniMVSNet`` (the normal head iff the loss is ``conf+normal``)."""
    from ..nn import OmniMVSNet

    return OmniMVSNet(rig, base_channels=cfg.base_channels, num_indices=cfg.num_indices, size=cfg.size,
                      normals=cfg.loss == "conf+normal", ops=cfg.ops, min_depth=cfg.min_depth,
                      phi_max_deg=cfg.phi_max_deg, lambda_v=cfg.lambda_v, checkpoint=cfg.activation_checkpoint,
                      variant=cfg.variant, in_channels=cfg.in_channels, transfer=cfg.transfer)


class SyntheticSource:
    """Training batches of fresh synthetic scenes: ``batch(step, per_rank)`` renders this rank's
    share of the step's scenes (:func:`fastsweep.data.training_seeds`), or takes them from the
    scene pool (rendered once)."""

    def __init__(self, cfg: TrainConfig, rig: Rig, device, dist: Dist):
        self.cfg, self.dist = cfg, dist
        self.scenes = data.SyntheticScenes(rig, cfg.size, cfg.num_indices, device=device, min_depth=cfg.min_depth,
                                           phi_max_deg=cfg.phi_max_deg)
        self._cache = {}

    def batch(self, step: int, per_rank: int) -> dict:
        seeds = data.training_seeds(self.cfg.seed, step, self.dist.rank, self.dist.world, per_rank,
                                    pool=self.cfg.scene_pool)
        if self.cfg.scene_pool is None:
            return self.scenes(seeds)
        missing = [s for s in seeds if s not in self._cache]
        if missing:
            b = self.scenes(missing)
            for i, s in enumerate(missing):
                self._cache[s] = {k: v[i] for k, v in b.items()}
        parts = [self._cache[s] for s in seeds]
        out = {k: torch.stack([p[k] for p in parts]) for k in ("images", "masks", "gt_index", "valid", "gt_normals")}
        out["names"] = [p["names"] for p in parts]
        return out


class DatasetSource:
    """Training batches of an OmniMVS-format dataset's split, in a fresh permutation per epoch
    (seeded by the run's seed and the epoch: a resumed run draws the same frames)."""

    def __init__(self, cfg: TrainConfig, device, dist: Dist):
        self.cfg, self.dist, self.device = cfg, dist, device
        self.ds = data.OmniMVSDataset(cfg.data, size=cfg.size, num_indices=cfg.num_indices, split=cfg.split,
                                      min_depth=cfg.min_depth, require_gt=True, phi_max_deg=cfg.phi_max_deg)
        self._perms = {}

    def _item(self, position: int) -> int:
        n = len(self.ds)
        epoch, i = divmod(position, n)
        if epoch not in self._perms:
            self._perms = {epoch: np.random.default_rng([self.cfg.seed, epoch]).permutation(n)}
        return int(self._perms[epoch][i])

    def batch(self, step: int, per_rank: int) -> dict:
        first = (step * self.dist.world + self.dist.rank) * per_rank
        # training reads the fitted maps (gt_index, valid, gt_normals), not the file as read, whose
        # shape may differ between frames (collate would refuse to stack them)
        items = [self.ds[self._item(first + i)] for i in range(per_rank)]
        b = data.collate([{k: v for k, v in it.items() if k != "gt_inverse_depth"} for it in items])
        return to_device(b, self.device)


def training_source(cfg: TrainConfig, rig: Rig, device, dist: Dist):
    return DatasetSource(cfg, device, dist) if cfg.data is not None else SyntheticSource(cfg, rig, device, dist)


def validation_batches(cfg: TrainConfig, rig: Rig, device, batch_size: int):
    """``(batches, description)``: the dataset's test split, or held-out synthetic scenes (seeds
    no training step can draw, the same for every run)."""
    if cfg.val_scenes <= 0:
        return [], "none"
    if cfg.data is not None:
        try:
            ds = data.OmniMVSDataset(cfg.data, size=cfg.size, num_indices=cfg.num_indices, split="test",
                                     min_depth=cfg.min_depth, require_gt=True, phi_max_deg=cfg.phi_max_deg)
            idx = list(range(min(cfg.val_scenes, len(ds))))
            return [to_device(b, device) for b in ds.batches(batch_size, idx)], f"{cfg.data} test split"
        except FileNotFoundError as e:
            print(f"fastsweep train: no test split for validation ({e}); validating on synthetic scenes",
                  file=sys.stderr)
    scenes = data.SyntheticScenes(rig, cfg.size, cfg.num_indices, device=device, min_depth=cfg.min_depth,
                                  phi_max_deg=cfg.phi_max_deg)
    seeds = data.validation_seeds(cfg.val_scenes)
    return [scenes(seeds[s:s + batch_size]) for s in range(0, len(seeds), batch_size)], \
        f"{cfg.val_scenes} held-out synthetic scenes"
