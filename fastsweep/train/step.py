"""One training step: the paper's loss of a batch (DDP-weighted) and the optimiser step."""

from __future__ import annotations

from typing import Optional

import torch

from .. import losses
from ..data import to_device
from ..inference import autocast
from .config import TrainConfig
from .distributed import Dist

__all__ = ["compute_loss", "train_step", "to_device"]


def compute_loss(out, batch: dict, cfg: TrainConfig, dist: Optional[Dist] = None):
    """The configured loss of one step: ``(loss, parts)``.

    ``loss`` is scaled so that averaging the ranks' gradients (DDP) gives the gradient of the
    mean over the valid pixels of the *combined* batch (each rank's mean is weighted by its
    share of the global valid-pixel count). ``parts``: the global means, detached tensors.
    """
    dist = dist or Dist()
    valid = batch["valid"]
    index, gt = out.index.float(), batch["gt_index"]

    def share(mask):
        n_local = mask.sum().to(torch.float64)
        n_global = dist.all_sum(n_local)
        return (n_local * dist.world / n_global.clamp_min(1)).to(torch.float32)

    if cfg.loss == "ent":
        main = losses.entropy_loss(index, out.entropy.float(), gt, valid, lambda_h=cfg.lambda_h, k=cfg.entropy_k)
    else:
        main = losses.confidence_loss(index, out.confidence.float(), gt, valid, lambda_c=cfg.lambda_c)
    w = share(valid)
    loss = main * w
    parts = {cfg.loss.split("+")[0]: main.detach() * w}
    if cfg.loss == "conf+normal":
        if out.normals is None:
            raise ValueError("loss: 'conf+normal' needs a network with the normal head (normals=True)")
        nvalid = valid & torch.isfinite(batch["gt_normals"]).all(1)
        ln = losses.normal_loss(out.normals.float(), batch["gt_normals"], nvalid)
        wn = share(nvalid)
        loss = loss + cfg.lambda_n * ln * wn
        parts["normal"] = ln.detach() * wn
    parts = {k: dist.all_sum(v) / dist.world for k, v in parts.items()}
    parts["loss"] = sum(parts[k] * (cfg.lambda_n if k == "normal" else 1.0) for k in list(parts))
    return loss, parts


def train_step(net, optimizer, batch: dict, cfg: TrainConfig, dist: Optional[Dist] = None) -> dict:
    """One optimiser step on ``batch`` (this rank's share): returns the loss parts (tensors)."""
    device = batch["images"].device
    optimizer.zero_grad(set_to_none=True)
    with autocast(device, cfg.amp):
        out = net(batch["images"], batch["masks"], normals=cfg.loss == "conf+normal")
    loss, parts = compute_loss(out, batch, cfg, dist)
    loss.backward()
    optimizer.step()
    return parts
