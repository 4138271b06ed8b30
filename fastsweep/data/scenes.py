"""The synthetic source: fresh scenes of the embedded generator (:mod:`fastsweep.synthetic`) as
batch dicts (:mod:`fastsweep.data`), one seed per scene, ray-cast on the training device, and the
seeds that keep training and validation scenes apart. Normals are the *analytic* surface normals
of the ray-cast hits (exact, no artefacts at depth edges), not the SPEC §3 normals-from-index
that datasets without normals need.
"""

from __future__ import annotations

import weakref
from typing import Sequence

import torch

from .. import synthetic
from ..cameras import Rig
from ..geometry import equirect_rays

__all__ = ["SyntheticScenes", "synthetic_batch", "VALIDATION_SEED_BASE", "validation_seeds", "training_seeds"]


class SyntheticScenes:
    """Fresh scenes of :mod:`fastsweep.synthetic` rendered into ``rig`` on ``device``.

    ``scenes(seeds)`` -> a batch dict (module docstring) with one scene per seed
    (``random_scene(seed)``): the same seed gives the same scene on every device and run. The
    camera and equirect rays are computed once here, so a step costs only the ray casts.

    Args:
        rig: the cameras (one image size for all).
        size: ``(H, W)`` of the ground truth (the network's output size).
        num_indices: D, for the inverse-depth index ``(D−1)·min_depth/depth``.
        min_depth: the sweep's minimum depth (default ``rig.min_depth``).
        batched: cast all scenes of a call together (:class:`synthetic.SceneBatch`); default:
            on CUDA devices.
    """

    def __init__(self, rig: Rig, size, num_indices: int, device=None, min_depth=None,
                 phi_max_deg: float = 45.0, batched: bool | None = None):
        self.rig, self.size, self.num_indices = rig, (int(size[0]), int(size[1])), int(num_indices)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        md = rig.min_depth if min_depth is None else min_depth
        if md is None:
            raise ValueError("min_depth: the rig has no min_depth (omnimvs_sweep_min_depth); pass one")
        self.min_depth = float(md)
        self.phi_max_deg = float(phi_max_deg)
        # one cast for all scenes of a batch (synthetic.SceneBatch): on a GPU a cast costs its
        # ~2000 kernel launches whatever the ray count; on the CPU the per-ray parameter gathers
        # cost more than they save
        self.batched = self.device.type == "cuda" if batched is None else bool(batched)
        valid, self._origins, self._dirs = synthetic.camera_rays(rig, device=self.device)
        self.valid_pixels = valid  # (K, h, w) True = inside the FoV
        H, W = self.size
        self._gt_rays = equirect_rays(H, W, self.phi_max_deg, dtype=torch.float64, device=self.device).reshape(-1, 3)

    def _assemble(self, rgb: torch.Tensor, t: torch.Tensor, n: torch.Tensor, S: int):
        """Casts of S scenes (camera rays, then GT rays, scene-major) -> the batch tensors."""
        K, h, w = self.valid_pixels.shape
        H, W = self.size
        images = torch.zeros(S, K * h * w, 3, dtype=torch.float32, device=self.device)
        images[:, self.valid_pixels.reshape(-1)] = rgb.to(torch.float32).reshape(S, -1, 3)
        images = images.reshape(S, K, h, w, 3).permute(0, 1, 4, 2, 3)
        rays = self._gt_rays.expand(S, -1, -1)
        t, n = t.reshape(S, H * W), n.reshape(S, H * W, 3)
        n = torch.where(((n * rays).sum(-1) > 0)[..., None], -n, n)  # face the rig centre
        index = (self.num_indices - 1) * self.min_depth / t
        return (images, index.reshape(S, H, W).float(), (t >= self.min_depth).reshape(S, H, W),
                n.reshape(S, H, W, 3).permute(0, 3, 1, 2).float())

    def render_scenes(self, scenes):
        """Scenes -> ``images (S, K, 3, h, w)``, ``gt_index (S, H, W)``, ``valid (S, H, W)``,
        ``gt_normals (S, 3, H, W)`` (what :func:`synthetic.render` / :func:`synthetic.ground_truth`
        give, to float rounding)."""
        S = len(scenes)
        if self.batched and S > 1:
            try:
                cam = synthetic.SceneBatch(scenes, device=self.device, dtype=self._dirs.dtype)
                gt = synthetic.SceneBatch(scenes, device=self.device, dtype=torch.float64)
            except ValueError:  # scenes of different layouts: one by one
                cam = gt = None
            if cam is not None:
                N, M = self._dirs.shape[0], self._gt_rays.shape[0]
                ids = torch.arange(S, device=self.device)
                rgb, _, _ = cam.cast(self._origins.repeat(S, 1), self._dirs.repeat(S, 1), ids.repeat_interleave(N))
                _, t, n = gt.cast(torch.zeros(S * M, 3, dtype=torch.float64, device=self.device),
                                  self._gt_rays.repeat(S, 1), ids.repeat_interleave(M))
                return self._assemble(rgb, t, n, S)
        parts = []
        for sc in scenes:
            rgb, _, _ = synthetic.cast(sc, self._origins, self._dirs)
            _, t, n = synthetic.cast(sc, torch.zeros_like(self._gt_rays), self._gt_rays)
            parts.append(self._assemble(rgb, t, n, 1))
        return tuple(torch.cat(x) for x in zip(*parts))

    def __call__(self, seeds: Sequence[int]) -> dict:
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seeds: expected at least one seed")
        images, index, valid, normals = self.render_scenes([synthetic.random_scene(s) for s in seeds])
        masks = (~self.valid_pixels)[None].expand(len(seeds), -1, -1, -1)
        return {"images": images.contiguous(), "masks": masks.contiguous(), "gt_index": index,
                "valid": valid, "gt_normals": normals, "names": [f"synthetic-{s}" for s in seeds]}


# Scene seeds: training scene n of a run with seed s is ``s·2^32 + n``; held-out scenes are
# ``2^62 + j`` whatever the run's seed, so every run (and ``eval --synthetic``) validates on the
# same scenes and no training run can draw one of them (s < 2^29, n < 2^32).
VALIDATION_SEED_BASE = 1 << 62


def validation_seeds(n: int, start: int = 0) -> list:
    """Seeds of the held-out synthetic scenes ``start .. start+n−1`` (disjoint from training)."""
    return [VALIDATION_SEED_BASE + start + j for j in range(int(n))]


def training_seeds(seed: int, step: int, rank: int = 0, world: int = 1, per_rank: int = 1,
                   pool: int | None = None) -> list:
    """Scene seeds of one rank's share of a training step.

    Global scene number ``n = (step·world + rank)·per_rank + i``, so a run over W ranks with
    ``per_rank = B/W`` sees the same scenes as one process with batch B, and a resumed run the
    same scenes as an uninterrupted one. ``pool``: cycle through that many scenes (``n mod
    pool``; ``pool=1`` repeats one scene, to overfit).
    """
    if not 0 <= int(seed) < (1 << 29):
        raise ValueError(f"seed: expected 0 <= seed < 2**29, got {seed}")
    first = (int(step) * int(world) + int(rank)) * int(per_rank)
    nums = [first + i for i in range(int(per_rank))]
    if pool is not None:
        nums = [n % int(pool) for n in nums]
    return [(int(seed) << 32) + n for n in nums]


_SCENES_CACHE: "weakref.WeakKeyDictionary[Rig, dict]" = weakref.WeakKeyDictionary()


def synthetic_batch(rig: Rig, seeds: Sequence[int], size, num_indices: int, device=None, min_depth=None,
                    phi_max_deg: float = 45.0, batched: bool | None = None) -> dict:
    """A batch of fresh synthetic scenes, one per seed, rendered on ``device`` (see
    :class:`SyntheticScenes`; the renderer of each rig/size/device is kept between calls)."""
    key = (tuple(int(x) for x in size), int(num_indices), str(torch.device(device) if device is not None else "cpu"),
           min_depth, float(phi_max_deg), batched)
    per_rig = _SCENES_CACHE.setdefault(rig, {})
    if key not in per_rig:
        per_rig[key] = SyntheticScenes(rig, size, num_indices, device=device, min_depth=min_depth,
                                       phi_max_deg=phi_max_deg, batched=batched)
    return per_rig[key](seeds)
