"""Running a trained network on frames: what ``predict``, ``eval`` and ``demo --model`` share.

Weights come from :func:`read_weights` / :func:`load_network`, the one loader of ``train --init``,
``eval`` and ``predict``: a fastsweep checkpoint, a shipped model's name, or OmniMVS's released
weights, recognised and converted on load.

A checkpoint is bound to a capture's own rig (:func:`bind_network`): the sweep is rebuilt for the
capture's cameras, its images are resized to the checkpoint rig's image height
(:func:`capture_scale`, :func:`resize_frame`) and the hypotheses follow the capture's
``omnimvs_sweep_min_depth``. :func:`network_predictor` is the ``batch -> Prediction`` that the
evaluation loop (:func:`fastsweep.evaluate.evaluate`) takes; :func:`predict_frame` runs one frame
and adds plane-fit normals for a network without a head; :func:`stitch_panorama` colours the
panorama from the cameras at the predicted depth.
"""

from __future__ import annotations

import os
from typing import Callable, Optional

import torch
import torch.nn.functional as F

from .cameras import Rig
from .checkpoint import FORMAT, as_checkpoint, load_learnt, model_from_checkpoint, read_torch_file, unwrap
from .geometry import equirect_rays, index_to_inverse_depth, normals_from_index_plane_fit
from .ops import sweep
from .types import Prediction

__all__ = ["AMP_CHOICES", "OMNIMVS_DEFAULTS", "autocast", "read_weights", "load_network", "bind_network", "capture_scale", "resize_frame", "network_predictor",
           "predict_frame", "stitch_panorama"]

AMP_CHOICES = ("none", "bf16", "fp16")

# What OmniMVS's own test script builds its network with (run_test_omnimvs.py, dataset.py), which
# its weights do not record: D, the output size, the latitude span; the rig is fastsweep's default
# rig (the OmniMVS synthetic rig's geometry) at this image scale: 800x768 (W x H), the size of OmniMVS's
# datasets' images, so those run at their own size as OmniMVS runs them
OMNIMVS_DEFAULTS = {"num_indices": 192, "size": (160, 640), "phi_max_deg": 45.0, "image_scale": 1.0}


def autocast(device: torch.device, amp: str):
    """``torch.autocast`` for ``amp`` in :data:`AMP_CHOICES` (``"none"``: disabled)."""
    if amp not in AMP_CHOICES:
        raise ValueError(f"amp: expected one of {AMP_CHOICES}, got {amp!r}")
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(torch.device(device).type, dtype=dtype, enabled=amp != "none")


def read_weights(spec) -> dict:
    """The checkpoint dict (:mod:`fastsweep.checkpoint`'s layout, tensors on the CPU) of ``spec``:

    * a fastsweep checkpoint (``checkpoint.pt`` or ``model.pt`` of ``fastsweep train``);
    * the name of a shipped model (:mod:`fastsweep.models`, its weights sha256-checked);
    * OmniMVS's released weights (hyu-cvlab/omnimvs-pytorch: ``omnimvs_plus_ft.pt``, a
      ``.pt`` / ``.pth`` state dict with the official names, ``module.``-prefixed or in
      run_test_omnimvs.py's ``{"CH", "net_state_dict"}``), converted by
      :func:`fastsweep.models.convert_omnimvs` into the ``variant="omnimvs"`` network: C and the
      input channels from the weights, D, size and latitudes from :data:`OMNIMVS_DEFAULTS`, the
      default rig; ``step`` None.

    ``ckpt["weights"]`` says what was read: ``{"path", "kind"}``, kind ``"fastsweep checkpoint"``,
    ``"shipped model"`` or ``"OmniMVS snapshot"``. A file that is none of them is refused in one
    line naming it.
    """
    from .models import is_omnimvs_state, resolve_checkpoint

    path = resolve_checkpoint(spec)
    obj = read_torch_file(path)
    if is_omnimvs_state(obj):
        ckpt, kind = _omnimvs_checkpoint(obj, path), "OmniMVS snapshot"
    else:
        ckpt = as_checkpoint(obj, path)
        kind = "fastsweep checkpoint" if os.path.isfile(os.fspath(spec)) else "shipped model"
    ckpt["weights"] = {"path": os.path.abspath(path), "kind": kind}
    return ckpt


def _omnimvs_checkpoint(obj: dict, path: str) -> dict:
    from . import __version__
    from .models import convert_omnimvs, omnimvs_config
    from .nn import OmniMVSNet
    from .synthetic import default_rig

    try:
        state, config = convert_omnimvs(obj), omnimvs_config(obj)
    except ValueError as e:
        raise ValueError(f"{path}: OmniMVS's weights, but {e}") from None
    rig = default_rig(OMNIMVS_DEFAULTS["image_scale"])
    cameras = int(state["hourglass.fusion.conv.weight"].shape[1]) // config["base_channels"]
    if cameras != len(rig):
        raise ValueError(f"{path}: OmniMVS's weights for {cameras} cameras; OmniMVS's rig (fastsweep's default "
                         f"rig) has {len(rig)}")
    net = OmniMVSNet(rig, **config, num_indices=OMNIMVS_DEFAULTS["num_indices"], size=OMNIMVS_DEFAULTS["size"],
                     phi_max_deg=OMNIMVS_DEFAULTS["phi_max_deg"], normals=False)
    load_learnt(net, state, path)
    return {"format": FORMAT, "model": dict(net.config), "rig": rig.to_dict(),
            "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()}, "optimizer": None,
            "step": None, "extra": {}, "versions": {"fastsweep": str(__version__)}}


def load_network(spec, map_location="cpu", ops: Optional[str] = None):
    """``(net, ckpt)``: the ``OmniMVSNet`` of any weights :func:`read_weights` reads, in eval
    mode on ``map_location`` (a device); ``ops`` overrides the saved op choice."""
    ckpt = read_weights(spec)
    return model_from_checkpoint(ckpt, map_location, ops, ckpt["weights"]["path"]), ckpt


def bind_network(net, rig: Rig, min_depth: Optional[float] = None):
    """``net`` (an ``OmniMVSNet``) rebuilt for ``rig`` (and ``min_depth``), same weights.

    What is learnt — the parameters and BatchNorm's running statistics — is copied; what is
    derived from the rig and the hypotheses (the sweep's grid and inverse depths, the head's
    ray frames) is computed afresh for the new cameras. Returns ``net`` itself when nothing
    changes. The result is in ``net``'s mode and on its device. A rig with another number of
    cameras than the network was built for is refused (the 3D encoder's first convolution is
    sized by it).
    """
    from .nn import OmniMVSNet

    net = unwrap(net)
    md = net.min_depth if min_depth is None else float(min_depth)
    if rig is net.rig and md == net.min_depth:
        return net
    if len(rig) != len(net.rig):
        raise ValueError(f"rig: the network was trained for {len(net.rig)} cameras, the capture has {len(rig)}")
    device = next(net.parameters()).device
    fresh = OmniMVSNet(rig, **{**net.config, "min_depth": md})
    load_learnt(fresh, net.state_dict(), "net")
    return fresh.to(device).train(net.training)


def capture_scale(model_rig: Rig, capture_rig: Rig) -> float:
    """The factor that brings the capture's images to the model rig's image height (the
    network learnt its features at that pixel density; the default rig's lenses and the real
    samples' have about the same pixels per radian per image height)."""
    return float(model_rig.cameras[0].image_size[0]) / float(capture_rig.cameras[0].image_size[0])


def resize_frame(sample: dict, rig: Rig, scale: float) -> dict:
    """A dataset sample (``images (K, 3, h, w)``, ``masks (K, h, w)`` True = invalid) resized by
    ``scale`` to ``rig = capture_rig.scaled(scale)``'s image size.

    Antialiased bilinear with the pixel-centre mapping of :meth:`fastsweep.Rig.scaled` (output
    pixel j samples input ``(j + 0.5)/scale − 0.5``, whatever the rounding of the size; a last row
    or column that rounding adds is left black and invalid). A pixel is invalid where any of the
    full-size pixels under it was, or outside the scaled camera's FoV. Other entries pass through;
    ``scale == 1`` returns the sample as it is.
    """
    h, w = (int(v) for v in rig.cameras[0].image_size)
    images, masks = sample["images"], sample["masks"]
    if float(scale) == 1.0 and tuple(images.shape[-2:]) == (h, w):
        return sample

    def resize(x, fill: float):
        y = F.interpolate(x, scale_factor=float(scale), mode="bilinear", antialias=True, align_corners=False,
                          recompute_scale_factor=False)
        if y.shape[-2] > h or y.shape[-1] > w or y.shape[-2] < h - 1 or y.shape[-1] < w - 1:
            raise ValueError(f"scale: images of {tuple(x.shape[-2:])} scaled by {scale} give "
                             f"{tuple(y.shape[-2:])}, not the rig's {(h, w)}")
        return F.pad(y, (0, w - y.shape[-1], 0, h - y.shape[-2]), value=fill)

    out = dict(sample)
    imgs = resize(images.float(), 0.0)
    inv = ~rig.valid_masks(device=images.device)
    full = masks.float() if masks is not None else torch.zeros(images.shape[0], *images.shape[-2:],
                                                                device=images.device)
    inv = inv | (resize(full[:, None], 1.0)[:, 0] > 1e-3)
    out["images"] = imgs.clamp(0, 1).masked_fill(inv[:, None], 0.0)
    out["masks"] = inv
    return out


def network_predictor(net, normals: Optional[bool] = None, amp: str = "none") -> Callable[[dict], Prediction]:
    """``batch -> Prediction`` of an ``OmniMVSNet`` (or its DDP / compiled wrapper), run without
    gradients on the network's device in the network's current mode (the evaluation loops put
    it in eval mode). ``normals``: None runs the head when the network has one."""
    model = unwrap(net)
    want = bool(getattr(model, "normals", False)) if normals is None else bool(normals)
    device = next(model.parameters()).device

    @torch.no_grad()
    def predict(batch: dict) -> Prediction:
        images = batch["images"].to(device)
        masks = batch.get("masks")
        with autocast(device, amp):
            out = model(images, None if masks is None else masks.to(device), normals=want)
        return Prediction(out.index.float(), out.confidence.float(), out.entropy.float(),
                          out.prob_at_index.float(), None if out.normals is None else out.normals.float())

    return predict


@torch.no_grad()
def predict_frame(net, images: torch.Tensor, masks: Optional[torch.Tensor], amp: str = "none") -> dict:
    """Run the network on one frame: ``images (K, 3, h, w)`` in [0, 1], ``masks (K, h, w)`` True
    = invalid (or None).

    Returns ``(H, W)`` float32 maps ``index``, ``inverse_depth`` (1/m), ``confidence``,
    ``entropy``, ``prob_at_index``; ``normals (3, H, W)`` and ``normals_source`` (``"head"`` or
    ``"plane_fit"``: the 11×11 plane fit of the index map, for a network without a head).
    """
    device = next(net.parameters()).device
    pred = network_predictor(net, amp=amp)({"images": images[None].to(device),
                                            "masks": None if masks is None else masks[None].to(device)})
    index = pred.index[0]
    if pred.normals is not None:
        normals, source = pred.normals[0], "head"
    else:
        normals = normals_from_index_plane_fit(index[None], net.num_indices, net.min_depth,
                                               phi_max_deg=net.phi_max_deg)[0].float()
        source = "plane_fit"
    q = index_to_inverse_depth(index, net.num_indices, net.min_depth).clamp_min(0)
    return {"index": index, "inverse_depth": q.float(), "confidence": pred.confidence[0],
            "entropy": pred.entropy[0], "prob_at_index": pred.prob_at_index[0], "normals": normals,
            "normals_source": source}


def stitch_panorama(rig: Rig, images: torch.Tensor, masks: torch.Tensor, index: torch.Tensor, num_indices: int,
                    min_depth: Optional[float] = None, phi_max_deg: float = 45.0) -> torch.Tensor:
    """Colour of every output pixel at its predicted depth: ``(3, H, W)`` float32 in [0, 1].

    The point at each pixel's inverse depth (``index (H, W)``; index 0 = the sphere at infinity:
    the direction alone) is projected into every camera with :func:`fastsweep.sweep` on a
    one-sphere grid ``(K, 1, H, W, 2)``, and the colours of the cameras that see it are averaged
    (no occlusion test: a camera whose view of the point is blocked still votes). ``images (K,
    h, w, 3)`` in [0, 1], ``masks (K, h, w)`` bool, True = inside the FoV.
    """
    H, W = index.shape
    device = index.device
    q = index_to_inverse_depth(index.detach().double(), num_indices,
                               rig.min_depth if min_depth is None else min_depth).clamp_min(0)
    rays = equirect_rays(H, W, phi_max_deg, device=device)
    grid = []
    for k, cam in enumerate(rig.cameras):
        R, t = rig.rotations[k].to(device), rig.translations[k].to(device)
        grid.append(cam.project((rays - q[..., None] * t) @ R))  # R_kᵀ(r − q·t_k) ∝ R_kᵀ(r/q − t_k)
    grid = torch.stack(grid)[:, None].float()  # (K, 1, H, W, 2)
    feats = torch.cat([images, masks[..., None].to(images.dtype)], -1).permute(0, 3, 1, 2)[None].float()
    S = sweep(feats.to(device), grid).reshape(len(rig), 4, H, W)
    w = (S[:, 3:] > 0.999).float()
    return ((S[:, :3] * w).sum(0) / w.sum(0).clamp_min(1)).clamp(0, 1)
