"""``OmniMVSNet``: the network the paper trains (SPEC §4), OmniMVS's layout on the three fastsweep ops.

::

    images (B, K, 1 or 3, h, w)
      -> standardize_images: grey, per image over its valid pixels      (B·K, 1, h, w)
      -> FeatureExtractor, shared over cameras: 5×5/2, 8 residual blocks (B·K, C, h/2, w/2)   stride 2
      -> SphericalSweep (fs.sweep) at the output's full size, D/2 spheres (B, K·C, D/2, H, W)    camera-major
      -> TransferConv: 3×3 stride 2, per camera and sphere               (B, K·C, D/2, H/2, W/2)
      -> Hourglass3d: fusion, five encoder levels, four up-steps        levels 2C/2, 4C/4, 4C/8, 4C/16, 8C/32
                                                                         responses V (B, D, H, W)
      -> SoftArgmaxConfidence (fs.softargmax_confidence)                index, expectation, confidence, ...
      -> [normals] SweptFeatureResampler (fs.resample) of the five levels at the index, one launch
         (B, 22C, H, W) -> NormalHead                                    normals (B, 3, H, W)

``/r`` is the reduction against the output ``(D, H, W)``. The spheres of the sweep are every other
of the D output hypotheses (``q[::2]``), so half-resolution index i sits on output index 2i, as
columns and voxels do at every level (SPEC §1, "feature maps at stride s"). ``transfer=False``
sweeps straight at ``(H/2, W/2)`` instead of the full-resolution sweep + transfer convolution, on
the output's pixels ``(2y, 2x)`` (where the transfer convolution centres its outputs).

Two variants: ``"paper"`` (the default): the 3D blocks are separable (3×3×1 then 1×1×17 along the
hypotheses, BatchNorm and ELU after each), columns wrap around the seam; ``"omnimvs"``: OmniMVS
itself (hyu-cvlab/omnimvs-pytorch ``module/network.py``): 3×3×3 convolutions with bias, ReLU,
zero padding — parameter for parameter, so its released weights load through
:func:`fastsweep.models.convert_omnimvs` — and, by default, OmniMVS's sampling convention
(``feature_pixels="omnimvs"``), its per-camera 2D BatchNorm in training and its 8-bit grey
conversion, so that those weights run as they were trained (the paper's variant keeps SPEC §1's
pixel centres, pooled BatchNorm and the float grey). docs/network.md has the layer table, what
agrees with OmniMVS and how it was checked, and what still differs.
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple, Optional

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as _checkpoint

from fastsweep import backend, checks
from fastsweep.ops.sweep_conv import sweep_conv_packed
from fastsweep.reference import resample as _ref_resample
from fastsweep.reference import softargmax_confidence as _ref_softargmax
from fastsweep.reference import sweep as _ref_sweep
from fastsweep.cameras import Rig
from fastsweep.geometry import inverse_depths

from .bags import bag_sweep
from .confidence import SoftArgmaxConfidence
from .heads import NormalHead
from .inputs import check_grey, standardize_images
from .layers import (Conv3dBlock, ConvTranspose3dBlock, ResBlock2d, SepConv3d, SepConvTranspose3d,
                     TransferConv)
from .resample import SweptFeatureResampler
from .sweep import SphericalSweep

__all__ = ["OmniMVSNet", "OmniMVSOutput", "FeatureExtractor", "Hourglass3d", "ARCH_VERSION", "VARIANTS",
           "REDUCTIONS"]

# The network's layout, saved in net.config["arch"]: 1 = the three-level hourglass with the
# half-resolution sweep (fastsweep <= 0.1.0), 2 = OmniMVS's layout (issue 18). A checkpoint of
# another layout cannot load into this one (fastsweep.checkpoint refuses it by name).
ARCH_VERSION = 2
# On the CPU, ops="fused" sweeps for the transfer convolution with the grid's taps kept as bags
# (fastsweep.nn.bags: 4-6x faster forward + backward than the reference sweep and padded copy it
# replaces); False: the reference sweep, then TransferConv (the tests run both).
CPU_BAGS = True
VARIANTS = ("paper", "omnimvs")
_OPS = ("fused", "reference")
# the encoder levels' reductions against the output (D, H, W), and their channels in units of C
REDUCTIONS = (2, 4, 8, 16, 32)
_LEVEL_CHANNELS = (2, 4, 4, 4, 8)
_DILATIONS = (1, 1, 1, 1, 1, 2, 3, 4)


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
    """OmniMVS's 2D feature network, shared by every camera: a 5×5 stride-2 convolution
    (BatchNorm, ReLU), 8 residual blocks of two 3×3 convolutions (dilations 1, 1, 1, 1, 1, 2, 3,
    4: the receptive field grows without more down-sampling), a last 3×3 convolution without
    normalisation or activation. Every convolution has a bias, as OmniMVS's.

    ``forward(x)``: ``(N, in_channels, h, w)`` -> ``(N, C, ceil(h/2), ceil(w/2))``; feature pixel
    j is centred on image pixel 2j.
    """

    def __init__(self, channels: int, in_channels: int = 1, dilations=_DILATIONS):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, channels, 5, stride=2, padding=2, bias=True),
                                  nn.BatchNorm2d(channels), nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(*[ResBlock2d(channels, d) for d in dilations])
        self.out = nn.Conv2d(channels, channels, 3, padding=1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        if x.device.type != "cpu":
            return self.out(self.blocks(self.stem(x)))
        # oneDNN runs these convolutions of few channels about 4x faster forward and backward in
        # channels-last (C = 4: 10 ms instead of 49 ms per 3x3 convolution at batch 16, issue 29);
        # BatchNorm and ReLU keep the layout, so only the stem's output and the end change it. (A
        # grey input has one channel: its channels-last strides are its NCHW ones, and the stem's
        # output would come back NCHW, so the layout is set after the stem.)
        y = self.stem(x).contiguous(memory_format=torch.channels_last)
        return self.out(self.blocks(y)).contiguous()


class EncoderStage(nn.Module):
    """One level of the 3D encoder: ``main`` (a stride-2 block, or the first 2C block of level 1)
    carries the path on; ``skip`` (two blocks off it) is the level's output: the decoder's skip
    and what the normal head resamples."""

    def __init__(self, block, in_channels: int, out_channels: int, stride: int):
        super().__init__()
        self.main = block(in_channels, out_channels, stride)
        self.skip = nn.ModuleList([block(out_channels, out_channels, 1), block(out_channels, out_channels, 1)])


class Hourglass3d(nn.Module):
    """The 3D encoder–decoder (OmniMVS's ``CostCompute``): swept volume -> matching responses and
    the five encoder levels.

    Encoder, reductions against the output: ``fusion`` ``K·C -> 2C``; stage 1 (/2): a 2C block,
    the level ``2C``; stages 2–5: a stride-2 block to ``4C`` (/4), ``4C`` (/8), ``4C`` (/16),
    ``8C`` (/32), each level two blocks off the main path (:class:`EncoderStage`).
    Decoder: ``ups`` transposed ``8C -> 4C`` (+ level 4), ``4C -> 4C`` (+ level 3), ``4C -> 4C``
    (+ level 2), ``4C -> 2C`` (+ level 1), each skip added after BatchNorm, before the
    activation; ``out``: transposed ``2C -> 1`` (no BatchNorm, no activation) to ``(D, H, W)``.

    Args:
        in_channels: K·C of the swept volume.
        channels: C.
        variant: ``"paper"`` (:class:`~fastsweep.nn.layers.SepConv3d` /
            :class:`~fastsweep.nn.layers.SepConvTranspose3d`: separable 3×3×1 + 1×1×17, ELU) or
            ``"omnimvs"`` (:class:`~fastsweep.nn.layers.Conv3dBlock` /
            :class:`~fastsweep.nn.layers.ConvTranspose3dBlock`: 3×3×3 with bias, ReLU).
        checkpoint: run each block under ``torch.utils.checkpoint`` while gradients are on (the
            block's inner tensors are recomputed in the backward instead of kept; note BatchNorm
            then updates its running statistics in the recomputation too).
        wrap_x: columns wrap around (360° panorama); False zero-pads them (OmniMVS).

    ``forward(S)``: ``(B, K·C, D/2, H/2, W/2)`` -> ``(V (B, D, H, W), [level 1, ..., level 5])``,
    level i ``(B, c_i·C, D/r_i, H/r_i, W/r_i)`` with ``c = (2, 4, 4, 4, 8)``, ``r = (2, 4, 8, 16,
    32)``; D, H and W multiples of 32.
    """

    def __init__(self, in_channels: int, channels: int, checkpoint: bool = False, wrap_x: bool = True,
                 variant: str = "paper"):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        self.checkpoint = bool(checkpoint)
        self.variant = variant
        if variant == "paper":
            def block(i, o, s):
                return SepConv3d(i, o, stride=s, wrap_x=wrap_x)

            def up(i, o, last=False):
                return SepConvTranspose3d(i, o, wrap_x=wrap_x, norm_act=not last)
        else:
            def block(i, o, s):
                return Conv3dBlock(i, o, stride=s, wrap_x=wrap_x)

            def up(i, o, last=False):
                return ConvTranspose3dBlock(i, o, wrap_x=wrap_x, norm_act=not last)
        c = [k * channels for k in _LEVEL_CHANNELS]  # 2C, 4C, 4C, 4C, 8C
        self.fusion = block(in_channels, c[0], 1)
        self.stages = nn.ModuleList([EncoderStage(block, c[0], c[0], 1)] +
                                    [EncoderStage(block, c[i - 1], c[i], 2) for i in range(1, 5)])
        self.ups = nn.ModuleList([up(c[4], c[3]), up(c[3], c[2]), up(c[2], c[1]), up(c[1], c[0])])
        self.out = up(c[0], 1, last=True)

    def _run(self, block: nn.Module, x: Tensor, residual: Optional[Tensor] = None) -> Tensor:
        if self.checkpoint and torch.is_grad_enabled():
            # no random ops in the blocks: skipping the RNG state save keeps CUDA-graph capture legal
            return _checkpoint(block, x, residual, use_reentrant=False, preserve_rng_state=False)
        return block(x, residual)

    def forward(self, S: Tensor):
        x = self._run(self.fusion, S)
        levels = []
        for stage in self.stages:
            x = self._run(stage.main, x)
            skip = x
            for blk in stage.skip:
                skip = self._run(blk, skip)
            levels.append(skip)
        u = levels[-1]
        for up, skip in zip(self.ups, reversed(levels[:-1])):
            u = self._run(up, u, skip)
        V = self._run(self.out, u).squeeze(1)
        return V, levels


def _scope(name: str):
    # names the op's share in a profile of eager steps (bench/bench_network.py); nothing to trace
    return contextlib.nullcontext() if torch.compiler.is_compiling() else torch.profiler.record_function(name)


class OmniMVSNet(nn.Module):
    """The paper's network (SPEC §4): OmniMVS (Won et al., TPAMI 2020) with ELU and separable 3D
    convolutions in the hourglass, the expectation-based confidence and, optionally, the
    swept-feature-resampling normal head on all five encoder levels.

    Args:
        rig: the K cameras (:class:`fastsweep.Rig`), one image size.
        base_channels: C (the paper: 16, 8, 4; OmniMVS's default: 32).
        num_indices: D, output inverse-depth hypotheses (the paper: 96); a multiple of 32.
        size: ``(H, W)`` of the equirect output (the paper: ``(160, 640)``, 640×160); multiples of 32.
        normals: build the normal head (resampling + :class:`NormalHead`). None: True for the
            paper's variant, False for ``"omnimvs"`` (OmniMVS has no normal head).
        ops: ``"fused"`` — the public ops (``fs.sweep``, ``fs.softargmax_confidence``,
            ``fs.resample``: Triton on CUDA); ``"reference"`` — the same weights through
            ``fastsweep.reference`` (pure PyTorch, plain autograd).
        min_depth: the nearest sphere in metres; None takes ``rig.min_depth``. The hypotheses
            are ``fs.inverse_depths(num_indices, min_depth)`` (index 0 = infinity).
        phi_max_deg: half-height of the equirect output.
        lambda_v: λ_v of ĉ = σ(λ_v·v̂) (the paper: 0.5).
        checkpoint: ``torch.utils.checkpoint`` on the 3D hourglass's blocks (memory for time).
        variant: ``"paper"`` (separable 3×3×1 + 1×1×17 3D convolutions, ELU) or ``"omnimvs"``
            (OmniMVS itself: 3×3×3 convolutions, ReLU, parameter for parameter).
        in_channels: 1 — grey input (OmniMVS's default; colour images are averaged to grey) —
            or 3 (colour).
        transfer: True — OmniMVS's sweep at the output's full size ``(H, W)`` on D/2 spheres,
            then the learned 3×3 stride-2 transfer convolution (:class:`TransferConv`); False —
            the sweep straight at ``(H/2, W/2)``, on the output's pixels ``(2y, 2x)`` (4× fewer
            samples, no full-resolution volume, no transfer weights; a deviation from the paper).
        wrap_x: columns wrap around the panorama's seam in every convolution over the equirect
            grid (transfer, 3D blocks). None: True for the paper's variant, False for
            ``"omnimvs"`` (OmniMVS zero-pads). The normal head and the resampling always wrap.
        feature_pixels: where the sweep samples the stride-2 features (:mod:`fastsweep.geometry`):
            ``"centre"`` — image pixel u is feature pixel u/2 (SPEC §1); ``"omnimvs"`` —
            OmniMVS's ``u·(w_f − 1)/(w − 1)`` (its grid normalised by the full image, read with
            ``align_corners=True`` on the half-resolution map). None: ``"omnimvs"`` for
            ``variant="omnimvs"`` (its released weights were trained so), ``"centre"`` for the
            paper's network (SPEC §1).
        per_camera_bn: in training mode run the 2D feature network once per camera, as OmniMVS
            does, so each BatchNorm2d normalises with one camera's batch statistics and updates
            its running statistics once per camera (K times per forward, in camera order);
            False pools the B·K images (one update). Eval mode is the same either way. None:
            True for ``"omnimvs"``, False for the paper's network (an option there: it costs the
            K smaller convolutions' overhead, docs/network.md).
        grey: how ``in_channels=1`` makes colour images grey (:func:`~fastsweep.nn.inputs.grey_of`):
            ``"omnimvs"`` — OmniMVS's ``rgb2gray``, the channel mean truncated to 8 bits;
            ``"mean"`` — the float mean. None: ``"omnimvs"`` for ``variant="omnimvs"``,
            ``"mean"`` for the paper's network.
        arch: the layout version (:data:`ARCH_VERSION`); another value is refused.

    ``forward(images, masks=None, normals=None)``:

    * images ``(B, K, 1 or 3, h, w)`` float, the rig's image size: standardised inside
      (:func:`~fastsweep.nn.standardize_images`: grey or colour as ``in_channels`` says, each
      image by its mean and deviation over its valid pixels, invalid pixels 0);
    * masks ``None``, ``(K, h, w)`` or ``(B, K, h, w)`` bool, True = invalid pixel (OmniMVS
      invalid masks, outside the field of view); None: every pixel counts;
    * normals: None runs the head iff it was built and the network is training; True / False
      force it (True needs ``normals=True`` at construction).

    Returns :class:`OmniMVSOutput`.

    ``net.config`` holds the keyword arguments, so ``OmniMVSNet(rig, **net.config)`` rebuilds it.
    """

    def __init__(self, rig: Rig, base_channels: int = 16, num_indices: int = 96, size=(160, 640),
                 normals: Optional[bool] = None, ops: str = "fused", min_depth: Optional[float] = None,
                 phi_max_deg: float = 45.0, lambda_v: float = 0.5, checkpoint: bool = False,
                 variant: str = "paper", in_channels: int = 1, transfer: bool = True,
                 wrap_x: Optional[bool] = None, arch: int = ARCH_VERSION, feature_pixels: Optional[str] = None,
                 per_camera_bn: Optional[bool] = None, grey: Optional[str] = None):
        super().__init__()
        if arch != ARCH_VERSION:
            raise ValueError(f"arch: this fastsweep builds network layout {ARCH_VERSION} (OmniMVS's), got {arch!r} "
                             "(a configuration of another version; retrain, or use the fastsweep that wrote it)")
        if not isinstance(rig, Rig):
            raise TypeError(f"rig: expected a fastsweep.Rig, got {type(rig).__name__}")
        sizes = {tuple(int(s) for s in cam.image_size) for cam in rig.cameras}
        if len(sizes) != 1:
            raise ValueError(f"rig: expected one image size for all cameras, got {sorted(sizes)}")
        if ops not in _OPS:
            raise ValueError(f"ops: expected one of {_OPS}, got {ops!r}")
        if variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        if in_channels not in (1, 3):
            raise ValueError(f"in_channels: expected 1 (grey) or 3 (colour), got {in_channels!r}")
        # whole numbers or a refusal naming the argument: int() would truncate 32.5 to 32
        try:
            if not isinstance(size, (tuple, list, torch.Size)) or len(size) != 2:
                raise ValueError
            H, W = (checks.integer("size", v) for v in size)
        except ValueError:
            raise ValueError(f"size: expected (H, W), two integers (multiples of 32), got {size!r}") from None
        D = checks.integer("num_indices", num_indices, "a positive multiple of 32")
        C = checks.integer("base_channels", base_channels, "a positive integer")
        lambda_v = checks.finite_float("lambda_v", lambda_v, "a finite number (ĉ = σ(λ_v·v̂); the paper: 0.5)")
        if D < 32 or D % 32:
            raise ValueError(f"num_indices: expected a positive multiple of 32 (D/2 spheres, halved four more "
                             f"times by the hourglass), got {num_indices}")
        if H < 32 or W < 32 or H % 32 or W % 32:
            raise ValueError(f"size: expected a width and height that are multiples of 32 (the hourglass's deepest "
                             f"level is at 1/32), got {W}x{H} (W x H, as --size takes it; size=(H, W) = {(H, W)})")
        if C < 1:
            raise ValueError(f"base_channels: expected a positive integer, got {base_channels}")
        if min_depth is None:
            min_depth = rig.min_depth
        if min_depth is None:
            raise ValueError("min_depth: the rig has no min_depth; pass min_depth= (metres)")
        # the omnimvs variant is OmniMVS itself by default, the paper's network keeps SPEC's choices
        omnimvs = variant == "omnimvs"
        if normals is None:
            normals = not omnimvs
        if wrap_x is None:
            wrap_x = not omnimvs
        feature_pixels = checks.feature_pixels(("omnimvs" if omnimvs else "centre") if feature_pixels is None
                                               else feature_pixels)
        if per_camera_bn is None:
            per_camera_bn = omnimvs
        if not isinstance(per_camera_bn, bool):
            raise ValueError(f"per_camera_bn: expected True, False or None (the variant's default), got {per_camera_bn!r}")
        grey = check_grey(("omnimvs" if omnimvs else "mean") if grey is None else grey)
        self.rig = rig
        self.image_size = sizes.pop()
        self.num_cameras = len(rig)
        self.base_channels, self.num_indices, self.size = C, D, (H, W)
        self.normals = bool(normals)
        self.ops = ops
        self.min_depth = float(min_depth)
        self.phi_max_deg = float(phi_max_deg)
        self.lambda_v = float(lambda_v)
        self.variant, self.in_channels = variant, int(in_channels)
        self.wrap_x = bool(wrap_x)
        self.feature_pixels, self.per_camera_bn, self.grey = feature_pixels, per_camera_bn, grey
        self.config = {"arch": ARCH_VERSION, "variant": variant, "base_channels": C, "num_indices": D,
                       "size": [H, W], "in_channels": self.in_channels, "transfer": bool(transfer),
                       "wrap_x": self.wrap_x, "normals": self.normals, "ops": ops, "min_depth": self.min_depth,
                       "phi_max_deg": self.phi_max_deg, "lambda_v": self.lambda_v, "checkpoint": bool(checkpoint),
                       "feature_pixels": feature_pixels, "per_camera_bn": per_camera_bn, "grey": grey}

        q = inverse_depths(D, self.min_depth)  # float64
        self.features = FeatureExtractor(C, self.in_channels)
        # without the transfer convolution the sweep samples the output's pixels (2y, 2x) directly:
        # where the stride-2 convolution centres its outputs, and what the hourglass, the head
        # and the resampling take half-resolution pixel (y, x) to be
        self.sweep = SphericalSweep(rig, q[::2], (H, W), stride=2, phi_max_deg=self.phi_max_deg,
                                    output_stride=1 if transfer else 2, feature_pixels=feature_pixels)
        self.transfer = TransferConv(C, wrap_x=self.wrap_x) if transfer else None
        self.hourglass = Hourglass3d(self.num_cameras * C, C, checkpoint=checkpoint, wrap_x=self.wrap_x,
                                     variant=variant)
        self.softargmax = SoftArgmaxConfidence(self.lambda_v)
        if self.normals:
            self.resampler = SweptFeatureResampler(wrap_x=True, reductions=REDUCTIONS)
            self.normal_head = NormalHead(sum(_LEVEL_CHANNELS) * C, hidden=(4 * C, 2 * C), num_indices=D,
                                          size=(H, W), phi_max_deg=self.phi_max_deg)
        else:
            self.resampler = None
            self.normal_head = None

    # ---- forward --------------------------------------------------------------------------
    def _check_inputs(self, images: Tensor, masks: Optional[Tensor]):
        K, (h, w) = self.num_cameras, self.image_size
        if not isinstance(images, Tensor) or not images.is_floating_point():
            raise TypeError(f"images: expected a float tensor of shape (B, {K}, 1 or 3, {h}, {w}), got "
                            f"{type(images).__name__ if not isinstance(images, Tensor) else images.dtype}")
        if images.ndim != 5 or images.shape[1] != K or images.shape[2] not in (1, 3) or tuple(images.shape[3:]) != (h, w):
            raise ValueError(f"images: expected shape (B, {K}, 1 or 3, {h}, {w}) (K cameras of the rig's image "
                             f"size, grey or colour), got {tuple(images.shape)}")
        B = images.shape[0]
        if masks is None:
            return B, None
        masks = checks.image_masks(masks, B, K, h, w, images.device)
        return B, masks

    def _want_normals(self, normals: Optional[bool]) -> bool:
        if normals is None:
            return self.normals and self.training
        if normals and not self.normals:
            raise ValueError("normals: True needs a network built with normals=True (it has no normal head)")
        return bool(normals)

    def _cpu_bags(self, features: Tensor):
        # the CPU sweep + transfer convolution as bags (fastsweep.nn.bags): ops="fused", a float32
        # or float64 volume, outside torch.compile (which traces the registered ops); anything
        # else, a list of maps or the wrong camera count too, takes the reference path, which
        # checks the features and names what is wrong
        if not (CPU_BAGS and self.transfer is not None and self.ops == "fused" and isinstance(features, Tensor)
                and features.ndim == 5 and features.shape[1] == self.num_cameras and features.device.type == "cpu"
                and features.dtype in (torch.float32, torch.float64) and self.sweep.out_dtype in (None, features.dtype)
                and features.shape[0] > 0 and not torch.compiler.is_compiling() and not backend.use_triton(features)):
            return None
        h, w = features.shape[-2:]
        return self.sweep.bags(h, w, 1 if self.transfer.wrap_x else 0, features.dtype)

    def transfer_sweep(self, features: Tensor) -> Tensor:
        """The swept volume the hourglass reads: features ``(B, K, C, h/2, w/2)`` ->
        ``(B, K·C, D/2, H/2, W/2)``.

        ``transfer=True``: the sweep at ``(H, W)`` then :class:`TransferConv`. With ``ops="fused"``
        and the Triton kernels (CUDA, or ``FASTSWEEP_BACKEND=triton``) the two are one op,
        :func:`fastsweep.sweep_conv` on the packed rig: the full-resolution volume is never written
        or kept for the backward. On the CPU (float32 / float64) the grid's taps, kept as bags,
        sweep straight into the layout the transfer convolution reads, with its wrapped columns
        (:mod:`fastsweep.nn.bags`, ``TransferConv(x, batch=B)``): the same sums as the
        reference's two steps, which ``ops="reference"`` runs.
        ``transfer=False``: the sweep straight at ``(H/2, W/2)``, on the output's pixels ``(2y, 2x)``.
        """
        fused_op = (self.transfer is not None and self.ops == "fused"
                    and (backend.use_triton(features) or torch.compiler.is_compiling()))
        if fused_op:
            with _scope("fastsweep.sweep_conv"):
                sw = self.sweep
                return sweep_conv_packed(features, self.transfer.weight, self.transfer.bias, sw.cameras,
                                         sw.inverse_depths, sw.rays, wrap_x=self.transfer.wrap_x)
        bags = self._cpu_bags(features)
        if bags is not None:
            with _scope("fastsweep.sweep"):
                x = bag_sweep(features, bags)
            with _scope("fastsweep.transfer_conv"):
                return self.transfer(x, batch=features.shape[0])
        with _scope("fastsweep.sweep"):
            if self.ops == "fused":
                S = self.sweep(features)
            else:
                S = _ref_sweep(features, self.sweep.grid(checks.acc_dtype(features)))
        if self.transfer is None:
            return S
        with _scope("fastsweep.transfer_conv"):
            return self.transfer(S)

    def forward(self, images: Tensor, masks: Optional[Tensor] = None, normals: Optional[bool] = None) -> OmniMVSOutput:
        B, masks = self._check_inputs(images, masks)
        want_normals = self._want_normals(normals)
        K, (h, w), C = self.num_cameras, self.image_size, self.base_channels
        x = standardize_images(images, masks, self.in_channels, self.grey).to(self.features.out.weight.dtype)
        if self.per_camera_bn and self.training:
            # OmniMVS's forward: the 2D network once per camera, so each BatchNorm2d sees one
            # camera's batch statistics and updates its running statistics once per camera
            f = torch.stack([self.features(x[:, k]) for k in range(K)], 1)
        else:
            f = self.features(x.reshape(B * K, self.in_channels, h, w))
            f = f.reshape(B, K, C, *f.shape[-2:])
        S = self.transfer_sweep(f)
        V, levels = self.hourglass(S)
        with _scope("fastsweep.softargmax_confidence"):
            sc = self.softargmax(V) if self.ops == "fused" else _ref_softargmax(V, self.lambda_v)

        n = None
        if want_normals:
            with _scope("fastsweep.resample"):
                if self.ops == "fused":
                    R = self.resampler(levels, sc.index)
                else:
                    R = _ref_resample(levels, sc.index, wrap_x=True, reductions=list(REDUCTIONS))
            n = self.normal_head(R, sc.index)
        return OmniMVSOutput(sc.index, sc.expectation, sc.confidence, sc.entropy, sc.prob_at_index, n)

    def extra_repr(self) -> str:
        return (f"variant={self.variant!r}, cameras={self.num_cameras}, image_size={self.image_size}, "
                f"base_channels={self.base_channels}, num_indices={self.num_indices}, size={self.size}, "
                f"in_channels={self.in_channels}, transfer={self.transfer is not None}, wrap_x={self.wrap_x}, "
                f"normals={self.normals}, ops={self.ops!r}, feature_pixels={self.feature_pixels!r}, "
                f"per_camera_bn={self.per_camera_bn}, grey={self.grey!r}")
