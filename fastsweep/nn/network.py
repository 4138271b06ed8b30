"""``OmniMVSNet``: the network the paper trains (SPEC §4), built on the three fastsweep ops.

::

    images (B, K, 3, h, w)
      -> FeatureExtractor, shared over cameras          (B·K, C, h/2, w/2)        stride 2
      -> SphericalSweep (fs.sweep), N/2 spheres          (B, K·C, D/2, H/2, W/2)   camera-major
      -> Hourglass3d: separable 3D convs, ELU            levels (2C, r=2) (4C, r=4) (8C, r=8)
         + transposed convs back up                      responses V (B, D, H, W)
      -> SoftArgmaxConfidence (fs.softargmax_confidence) index, expectation, confidence, ...
      -> [normals] SweptFeatureResampler (fs.resample) of the three encoder levels at the
         index (B, 14C, H, W) -> NormalHead              normals (B, 3, H, W)

``r`` is the reduction against the output ``(D, H, W)``. The spheres of the sweep are every
other of the D output hypotheses (``q[::2]``), so half-resolution index i sits on output index
2i, as columns and voxels do at every level (SPEC §1, "feature maps at stride s").
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple, Optional

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as _checkpoint

from fastsweep.reference import resample as _ref_resample
from fastsweep.reference import softargmax_confidence as _ref_softargmax
from fastsweep.reference import sweep as _ref_sweep
from fastsweep.cameras import Rig
from fastsweep.geometry import inverse_depths, sweep_grid

from .confidence import SoftArgmaxConfidence
from .heads import NormalHead
from .layers import ResBlock2d, SepConv3d, SepConvTranspose3d, WrapConvTranspose3d
from .resample import SweptFeatureResampler
from .sweep import SphericalSweep

__all__ = ["OmniMVSNet", "OmniMVSOutput", "FeatureExtractor", "Hourglass3d"]

_OPS = ("fused", "reference")
_REDUCTIONS = (2, 4, 8)


class OmniMVSOutput(NamedTuple):
    """What :class:`OmniMVSNet` returns.

    ``index`` d̂ in ``[0, D − 1]``, ``expectation`` v̂, ``confidence`` ĉ = σ(λ_v·v̂), ``entropy``
    ĥ, ``prob_at_index`` p̂: ``(B, H, W)`` float32 (float64 for a float64 network);
    ``normals``: ``(B, 3, H, W)`` unit vectors in the rig frame, facing the rig centre, or None
    when the normal head did not run.
    """

    index: Tensor
    expectation: Tensor
    confidence: Tensor
    entropy: Tensor
    prob_at_index: Tensor
    normals: Optional[Tensor]


class FeatureExtractor(nn.Module):
    """The 2D residual feature extractor, shared by every camera: a 5×5 stride-2 convolution,
    residual blocks (dilations 1, 1, 1, 2, 3, 4: the receptive field grows without more
    down-sampling), a final 3×3 convolution without normalisation or activation.

    ``forward(x)``: ``(N, 3, h, w)`` -> ``(N, C, ceil(h/2), ceil(w/2))``; feature pixel j is
    centred on image pixel 2j.
    """

    def __init__(self, channels: int, in_channels: int = 3, dilations=(1, 1, 1, 2, 3, 4)):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, channels, 5, stride=2, padding=2, bias=False),
                                  nn.BatchNorm2d(channels), nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(*[ResBlock2d(channels, d) for d in dilations])
        self.out = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.blocks(self.stem(x)))


class Hourglass3d(nn.Module):
    """The 3D encoder–decoder: swept volume -> matching responses and the encoder levels.

    Encoder (every block a :class:`~fastsweep.nn.layers.SepConv3d`: 3×3×1 then 1×1×17 kernels,
    BatchNorm, ELU), reductions against the output:
    ``r=2``: ``K·C -> 2C``, ``2C -> 2C`` (level 1); ``r=4``: stride 2 ``2C -> 4C``, ``4C -> 4C``
    (level 2); ``r=8``: stride 2 ``4C -> 8C``, ``8C -> 8C`` (level 3).
    Decoder: :class:`~fastsweep.nn.layers.SepConvTranspose3d` ``8C -> 4C`` + level 2,
    ``4C -> 2C`` + level 1, then a 3×3×3 transposed convolution ``2C -> 1`` to ``(D, H, W)``.

    Args:
        in_channels: K·C of the swept volume.
        channels: C.
        checkpoint: run each block under ``torch.utils.checkpoint`` while gradients are on (the
            block's inner tensors are recomputed in the backward instead of kept; note BatchNorm
            then updates its running statistics in the recomputation too).

    ``forward(S)``: ``(B, K·C, D/2, H/2, W/2)`` -> ``(V (B, D, H, W), [level1, level2, level3])``,
    levels ``(B, 2C, D/2, H/2, W/2)``, ``(B, 4C, D/4, H/4, W/4)``, ``(B, 8C, D/8, H/8, W/8)``.
    """

    def __init__(self, in_channels: int, channels: int, checkpoint: bool = False, wrap_x: bool = True):
        super().__init__()
        c1, c2, c3 = 2 * channels, 4 * channels, 8 * channels
        self.checkpoint = bool(checkpoint)
        self.stem = SepConv3d(in_channels, c1, wrap_x=wrap_x)
        self.enc1 = SepConv3d(c1, c1, wrap_x=wrap_x)
        self.down2 = SepConv3d(c1, c2, stride=2, wrap_x=wrap_x)
        self.enc2 = SepConv3d(c2, c2, wrap_x=wrap_x)
        self.down3 = SepConv3d(c2, c3, stride=2, wrap_x=wrap_x)
        self.enc3 = SepConv3d(c3, c3, wrap_x=wrap_x)
        self.up2 = SepConvTranspose3d(c3, c2, wrap_x=wrap_x)
        self.up1 = SepConvTranspose3d(c2, c1, wrap_x=wrap_x)
        self.out = WrapConvTranspose3d(c1, 1, 3, stride=2, padding=1, output_padding=1, bias=True, wrap_x=wrap_x)

    def _run(self, block: nn.Module, x: Tensor) -> Tensor:
        if self.checkpoint and torch.is_grad_enabled():
            # no random ops in the blocks: skipping the RNG state save keeps CUDA-graph capture legal
            return _checkpoint(block, x, use_reentrant=False, preserve_rng_state=False)
        return block(x)

    def forward(self, S: Tensor):
        f1 = self._run(self.enc1, self._run(self.stem, S))
        f2 = self._run(self.enc2, self._run(self.down2, f1))
        f3 = self._run(self.enc3, self._run(self.down3, f2))
        u2 = self._run(self.up2, f3) + f2
        u1 = self._run(self.up1, u2) + f1
        V = self._run(self.out, u1).squeeze(1)
        return V, [f1, f2, f3]


def _scope(name: str):
    # names the op's share in a profile of eager steps (bench/bench_network.py); nothing to trace
    return contextlib.nullcontext() if torch.compiler.is_compiling() else torch.profiler.record_function(name)


class OmniMVSNet(nn.Module):
    """The paper's network (SPEC §4): OmniMVS with ELU, separable 3D convolutions, the
    expectation-based confidence and, optionally, the swept-feature-resampling normal head.

    Args:
        rig: the K cameras (:class:`fastsweep.Rig`), one image size.
        base_channels: C (the paper: 16, 8, 4).
        num_indices: D, output inverse-depth hypotheses (the paper: 96); a multiple of 8.
        size: ``(H, W)`` of the equirect output (the paper: 160×640); multiples of 8.
        normals: build the normal head (resampling + :class:`NormalHead`).
        ops: ``"fused"`` — the public ops (``fs.sweep``, ``fs.softargmax_confidence``,
            ``fs.resample``: Triton on CUDA); ``"reference"`` — the same weights through
            ``fastsweep.reference`` (pure PyTorch, plain autograd).
        min_depth: the nearest sphere in metres; None takes ``rig.min_depth``. The hypotheses
            are ``fs.inverse_depths(num_indices, min_depth)`` (index 0 = infinity).
        phi_max_deg: half-height of the equirect output.
        lambda_v: λ_v of ĉ = σ(λ_v·v̂) (the paper: 0.5).
        checkpoint: ``torch.utils.checkpoint`` on the 3D hourglass's blocks (memory for time).

    ``forward(images, masks=None, normals=None)``:

    * images ``(B, K, 3, h, w)`` float in [0, 1], the rig's image size (normalised inside);
    * masks ``None``, ``(K, h, w)`` or ``(B, K, h, w)`` bool, True = invalid pixel (OmniMVS
      invalid masks): images and features are zeroed there;
    * normals: None runs the head iff it was built and the network is training; True / False
      force it (True needs ``normals=True`` at construction).

    Returns :class:`OmniMVSOutput`.

    ``net.config`` holds the keyword arguments, so ``OmniMVSNet(rig, **net.config)`` rebuilds it.
    """

    def __init__(self, rig: Rig, base_channels: int = 16, num_indices: int = 96, size=(160, 640),
                 normals: bool = True, ops: str = "fused", min_depth: Optional[float] = None,
                 phi_max_deg: float = 45.0, lambda_v: float = 0.5, checkpoint: bool = False):
        super().__init__()
        if not isinstance(rig, Rig):
            raise TypeError(f"rig: expected a fastsweep.Rig, got {type(rig).__name__}")
        sizes = {tuple(int(s) for s in cam.image_size) for cam in rig.cameras}
        if len(sizes) != 1:
            raise ValueError(f"rig: expected one image size for all cameras, got {sorted(sizes)}")
        if ops not in _OPS:
            raise ValueError(f"ops: expected one of {_OPS}, got {ops!r}")
        H, W = int(size[0]), int(size[1])
        D, C = int(num_indices), int(base_channels)
        if D < 8 or D % 8:
            raise ValueError(f"num_indices: expected a positive multiple of 8 (the hourglass halves D three "
                             f"times), got {num_indices}")
        if H < 8 or W < 8 or H % 8 or W % 8:
            raise ValueError(f"size: expected (H, W) multiples of 8 (the hourglass halves them three times), "
                             f"got {tuple(size)}")
        if C < 1:
            raise ValueError(f"base_channels: expected a positive integer, got {base_channels}")
        if min_depth is None:
            min_depth = rig.min_depth
        if min_depth is None:
            raise ValueError("min_depth: the rig has no min_depth; pass min_depth= (metres)")
        self.rig = rig
        self.image_size = sizes.pop()
        self.num_cameras = len(rig)
        self.base_channels, self.num_indices, self.size = C, D, (H, W)
        self.normals = bool(normals)
        self.ops = ops
        self.min_depth = float(min_depth)
        self.phi_max_deg = float(phi_max_deg)
        self.lambda_v = float(lambda_v)
        self.config = {"base_channels": C, "num_indices": D, "size": [H, W], "normals": self.normals, "ops": ops,
                       "min_depth": self.min_depth, "phi_max_deg": self.phi_max_deg, "lambda_v": self.lambda_v,
                       "checkpoint": bool(checkpoint)}

        q = inverse_depths(D, self.min_depth)  # float64
        sweep_q = q[::2]
        half = (H // 2, W // 2)
        self.features = FeatureExtractor(C)
        self.sweep = SphericalSweep(rig, sweep_q, half, stride=2, phi_max_deg=self.phi_max_deg)
        self.hourglass = Hourglass3d(self.num_cameras * C, C, checkpoint=checkpoint)
        self.softargmax = SoftArgmaxConfidence(self.lambda_v)
        if self.normals:
            self.resampler = SweptFeatureResampler(wrap_x=True, reductions=_REDUCTIONS)
            self.normal_head = NormalHead((2 + 4 + 8) * C, hidden=(4 * C, 2 * C), num_indices=D, size=(H, W),
                                          phi_max_deg=self.phi_max_deg)
        else:
            self.resampler = None
            self.normal_head = None
        if ops == "reference":
            # the reference sweep needs the sampling grid itself; the fused op may not keep one
            self.register_buffer("reference_grid", sweep_grid(rig, sweep_q, *half, stride=2,
                                                              phi_max_deg=self.phi_max_deg), persistent=False)
        else:
            self.reference_grid = None

    # ---- forward --------------------------------------------------------------------------
    def _check_inputs(self, images: Tensor, masks: Optional[Tensor]):
        K, (h, w) = self.num_cameras, self.image_size
        if not isinstance(images, Tensor) or not images.is_floating_point():
            raise TypeError(f"images: expected a float tensor of shape (B, {K}, 3, {h}, {w}), got "
                            f"{type(images).__name__ if not isinstance(images, Tensor) else images.dtype}")
        if images.ndim != 5 or tuple(images.shape[1:]) != (K, 3, h, w):
            raise ValueError(f"images: expected shape (B, {K}, 3, {h}, {w}) (K cameras of the rig's image size), "
                             f"got {tuple(images.shape)}")
        B = images.shape[0]
        if masks is None:
            return B, None
        if not isinstance(masks, Tensor) or masks.dtype != torch.bool:
            raise TypeError(f"masks: expected a bool tensor of shape ({K}, {h}, {w}) or ({B}, {K}, {h}, {w}) "
                            f"(True = invalid), got {masks.dtype if isinstance(masks, Tensor) else type(masks).__name__}")
        if masks.ndim == 3:
            masks = masks[None]
        if masks.ndim != 4 or tuple(masks.shape[1:]) != (K, h, w) or masks.shape[0] not in (1, B):
            raise ValueError(f"masks: expected shape ({K}, {h}, {w}) or ({B}, {K}, {h}, {w}), got {tuple(masks.shape)}")
        if masks.device != images.device:
            raise ValueError(f"masks: expected device {images.device} like images, got {masks.device}")
        return B, masks.expand(B, K, h, w)

    def _want_normals(self, normals: Optional[bool]) -> bool:
        if normals is None:
            return self.normals and self.training
        if normals and not self.normals:
            raise ValueError("normals: True needs a network built with normals=True (it has no normal head)")
        return bool(normals)

    def forward(self, images: Tensor, masks: Optional[Tensor] = None, normals: Optional[bool] = None) -> OmniMVSOutput:
        B, masks = self._check_inputs(images, masks)
        want_normals = self._want_normals(normals)
        K, (h, w), C = self.num_cameras, self.image_size, self.base_channels
        x = (images.reshape(B * K, 3, h, w).to(self.features.out.weight.dtype) - 0.5) / 0.25
        if masks is not None:
            x = x.masked_fill(masks.reshape(B * K, 1, h, w), 0.0)
        f = self.features(x)
        if masks is not None:
            f = f.masked_fill(masks.reshape(B * K, 1, h, w)[..., ::2, ::2], 0.0)
        f = f.reshape(B, K, C, *f.shape[-2:])

        with _scope("fastsweep.sweep"):
            S = self.sweep(f) if self.ops == "fused" else _ref_sweep(f, self.reference_grid)
        V, levels = self.hourglass(S)
        with _scope("fastsweep.softargmax_confidence"):
            sc = self.softargmax(V) if self.ops == "fused" else _ref_softargmax(V, self.lambda_v)

        n = None
        if want_normals:
            with _scope("fastsweep.resample"):
                if self.ops == "fused":
                    R = self.resampler(levels, sc.index)
                else:
                    R = _ref_resample(levels, sc.index, wrap_x=True, reductions=list(_REDUCTIONS))
            n = self.normal_head(R, sc.index)
        return OmniMVSOutput(sc.index, sc.expectation, sc.confidence, sc.entropy, sc.prob_at_index, n)

    def extra_repr(self) -> str:
        return (f"cameras={self.num_cameras}, image_size={self.image_size}, base_channels={self.base_channels}, "
                f"num_indices={self.num_indices}, size={self.size}, normals={self.normals}, ops={self.ops!r}")
