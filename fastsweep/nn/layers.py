"""Building blocks of :class:`~fastsweep.nn.OmniMVSNet`: convolutions whose columns wrap around
(the equirect panorama is 360°), the transfer convolution, the 3D blocks of both variants (the
paper's separable ELU blocks, OmniMVS's 3×3×3 ReLU blocks), the 2D residual block.

Wrap-around along x without a padded copy: the convolution runs with zero padding along x (the
native cuDNN path), then the few border columns whose taps cross the seam are recomputed from a
narrow slab of wrapped columns and written over the zero-padded ones. ``F.pad(mode="circular")``
would give the same numbers but copy every volume once more and keep that copy alive for the
backward (~0.6 GB per 3D convolution at the paper's sizes, batch 4, float32); here the price is
one transient copy of the output's gradient in the backward (autograd's ``CopySlices``). That is
the CUDA path. On the CPU, where the slabs' slices cost more time than the copy costs memory, the
padded copy is taken (``CPU_PADDED_COPY``; the tests run both).

On the CPU the paper's blocks also keep their volumes D-major (``CPU_D_MAJOR``, :func:`_d_major`):
a block's output is a ``(B, C, D, H, W)`` tensor whose memory is ``(B, D, C, H, W)``, which the
next block reads as a batch of 2D maps without a copy. Anything else reads it as any other
strided tensor (``.contiguous()`` gives NCDHW).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["WrapConv2d", "WrapConv3d", "WrapConvTranspose3d", "TransferConv", "DepthConv3d", "DepthConvTranspose3d",
           "SepConv3d", "SepConvTranspose3d", "Conv3dBlock", "ConvTranspose3dBlock", "ResBlock2d"]


# On the CPU the wrap-around convolutions take the padded copy (see _wrap_conv); the tests switch
# this off to run the seam-slab path, which is the CUDA path, on the CPU too.
CPU_PADDED_COPY = True
# On the CPU the paper's blocks keep their volumes D-major (see _d_major); False: NCDHW convolutions.
CPU_D_MAJOR = True
# The layout of the folded (1, 3, 3) convolutions' padded copy on the CPU (see WrapConv3d); None: x's.
CPU_FOLD_LAYOUT = torch.channels_last


def _fix_conv_edges(out: Tensor, x: Tensor, conv, kw: int, s: int, p: int) -> Tensor:
    """Overwrite, in ``out`` (the convolution of ``x`` zero-padded by p along x), the columns whose
    window crosses the seam with the circular result; ``conv(slab)`` is the same convolution
    without padding along x, kernel width kw, stride s."""
    W, Wo = x.shape[-1], out.shape[-1]
    # Each slab yields one column more than it must: CPU bfloat16 convolutions with stride 2 and
    # an output of width 1 return wrong numbers (torch 2.13, measured), width 2 is right.
    nl = -(-p // s)  # left columns j < p/s read x[-1], x[-2], ...
    if nl:
        slab = torch.cat([x[..., W - p:], x[..., :s * nl - p + kw]], -1)
        out[..., :nl] = conv(slab)[..., :nl]
    jr = -(-(W + p - kw + 1) // s)  # first right column whose window passes x[W-1]
    if jr < Wo:
        slab = torch.cat([x[..., s * (jr - 1) - p:], x[..., :s * (Wo - 1) - p + kw - W]], -1)
        out[..., jr:] = conv(slab)[..., 1:]
    return out


class _CircularPadX(torch.autograd.Function):
    """``x (..., W)`` -> ``(..., W + 2p)``, p wrapped columns on each side (p <= W). Autograd of
    ``torch.cat`` of slices gives x's gradient as three full-size tensors summed (a zero-filled one
    per slice); here it is one copy of the middle plus the p wrapped columns added in place: half
    the time forward and backward at the CPU step's full-resolution sweep (16 x 4 x 16 x 64 x 256).
    ``memory_format``: the padded copy's layout (x's gradient comes back contiguous).
    The backward is plain differentiable ops, so double backward works."""

    @staticmethod
    def forward(ctx, x: Tensor, p: int, memory_format=None) -> Tensor:
        ctx.p, ctx.layout = p, memory_format
        W = x.shape[-1]
        if memory_format is None:
            return torch.cat([x[..., W - p:], x, x[..., :p]], -1)
        # the padded copy written straight in the convolution's layout: one copy, not a layout
        # copy and then a padded one (the transfer convolution on the CPU)
        out = torch.empty((*x.shape[:-1], W + 2 * p), dtype=x.dtype, device=x.device, memory_format=memory_format)
        out[..., p:W + p].copy_(x)
        out[..., :p].copy_(x[..., W - p:])
        out[..., W + p:].copy_(x[..., :p])
        return out

    @staticmethod
    def backward(ctx, g: Tensor):
        p = ctx.p
        # x's gradient in x's usual layout (contiguous) when the padded copy had another one
        gx = g[..., p:-p].contiguous() if ctx.layout is not None else g[..., p:-p].clone()
        gx[..., :p] += g[..., -p:]
        gx[..., -p:] += g[..., :p]
        return gx, None, None


def _wrap_conv(x: Tensor, padded, unpadded_x, kw: int, s: int, p: int, memory_format=None) -> Tensor:
    """A convolution of ``x`` whose last axis wraps around: ``padded(t)`` is it with zero padding p
    along x, ``unpadded_x(t)`` without padding along x (kernel width kw, stride s).
    ``memory_format``: the CPU padded copy's layout (default x's)."""
    if p == 0:
        return padded(x)
    W = x.shape[-1]
    if CPU_PADDED_COPY and x.device.type == "cpu" and W >= p:
        # On the CPU the padded copy is the cheaper one: each slab's slices of x cost a zero-filled
        # gradient of x's full size in the backward (SliceBackward), and the stride-1 (1, 3, 3)
        # convolutions of the CPU training step ran 2x faster forward and backward this way (issue 29)
        return unpadded_x(_CircularPadX.apply(x, p, memory_format))
    if W < 2 * kw + 2 * s:
        # too narrow for the edge slabs to stay apart: the padded copy is cheap at this size
        return unpadded_x(x.index_select(-1, torch.arange(-p, W + p, device=x.device) % W))
    return _fix_conv_edges(padded(x), x, unpadded_x, kw, s, p)


class _WrapConv:
    """Convolution with circular padding along x (the last axis), zero padding elsewhere; mixed
    into ``nn.Conv2d`` / ``nn.Conv3d`` (``_functional`` is their ``F.conv2d`` / ``F.conv3d``)."""

    _functional = None

    def __init__(self, *args, wrap_x: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.wrap_x = bool(wrap_x)
        if not self.wrap_x:
            return
        if isinstance(self.padding, str) or self.padding_mode != "zeros":
            raise ValueError(f"{type(self).__name__}: wrap_x needs numeric padding with padding_mode='zeros', got "
                             f"padding={self.padding!r}, padding_mode={self.padding_mode!r}")
        kw, p = self.kernel_size[-1], self.padding[-1]
        if self.dilation[-1] != 1 or self.groups != 1 or p > kw - 1:
            raise ValueError(f"{type(self).__name__}: wrap_x needs dilation 1, groups 1 and padding < kernel "
                             f"along x, got kernel {self.kernel_size}, padding {self.padding}, "
                             f"dilation {self.dilation}, groups {self.groups}")

    def _unpadded_x(self, t: Tensor) -> Tensor:
        pad = tuple(self.padding[:-1]) + (0,)
        return type(self)._functional(t, self.weight, self.bias, self.stride, pad, self.dilation, self.groups)

    def forward(self, x: Tensor) -> Tensor:
        if not self.wrap_x:
            return self._conv_forward(x, self.weight, self.bias)
        return _wrap_conv(x, lambda t: self._conv_forward(t, self.weight, self.bias), self._unpadded_x,
                          self.kernel_size[-1], self.stride[-1], self.padding[-1])


class WrapConv2d(_WrapConv, nn.Conv2d):
    """``nn.Conv2d`` whose columns wrap around (``wrap_x=True``); rows keep zero padding.

    ``forward(x)``: ``(B, C_in, H, W)`` -> ``(B, C_out, H', W')``, as ``nn.Conv2d`` would give on
    the circularly padded input.
    """

    _functional = staticmethod(F.conv2d)


def _folds(x: Tensor, weight: Tensor, padding) -> bool:
    # a (1, kh, kw) kernel on a volume of depth 1 (the D-major blocks fold D into the batch) is a
    # 2D convolution; on the CPU oneDNN runs it as one (issue 29)
    return (x.device.type == "cpu" and x.ndim == 5 and x.shape[2] == 1 and weight.shape[2] == 1
            and not isinstance(padding, str) and padding[0] == 0)


class WrapConv3d(_WrapConv, nn.Conv3d):
    """``nn.Conv3d`` whose x axis (the last one) wraps around; D and H keep zero padding.

    ``forward(x)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, D', H', W')``.
    """

    _functional = staticmethod(F.conv3d)

    def forward(self, x: Tensor) -> Tensor:
        if self.padding_mode != "zeros" or not _folds(x, self.weight, self.padding):
            return super().forward(x)
        # as a 2D convolution of x (B·D, C, H, W), the seam columns fixed before the view is made
        w, s, p, d = self.weight[:, :, 0], self.stride[1:], self.padding[1:], self.dilation[1:]

        def padded(u):
            return F.conv2d(u, w, self.bias, s, p, d, self.groups)

        if not self.wrap_x:
            return padded(x.squeeze(2)).unsqueeze(2)
        out = _wrap_conv(x.squeeze(2), padded, lambda u: F.conv2d(u, w, self.bias, s, (p[0], 0), d, self.groups),
                         self.kernel_size[-1], s[-1], p[-1], CPU_FOLD_LAYOUT)
        return out.contiguous().unsqueeze(2)


class WrapConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` doubling x (kernel 3, stride 2, padding 1, output padding 1 along x)
    whose x axis wraps around: input column i lands on output column 2i, and the last output
    column takes its right neighbour from column 0.

    ``forward(x)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, D', H', 2W)``.
    """

    def __init__(self, *args, wrap_x: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.wrap_x = bool(wrap_x)
        along_x = (self.kernel_size[-1], self.stride[-1], self.padding[-1], self.output_padding[-1])
        if self.wrap_x and (along_x != (3, 2, 1, 1) or self.dilation[-1] != 1 or self.groups != 1):
            raise ValueError("WrapConvTranspose3d: wrap_x supports kernel 3, stride 2, padding 1, output_padding 1 "
                             f"along x (dilation 1, groups 1), got (kernel, stride, padding, output_padding) = {along_x}")

    def forward(self, x: Tensor) -> Tensor:
        if _folds(x, self.weight, self.padding) and self.output_padding[0] == 0:
            # as a 2D transposed convolution, its last column fixed before the view is made
            return self._run(x.squeeze(2), F.conv_transpose2d, self.weight[:, :, 0], self.stride[1:],
                             self.padding[1:], self.output_padding[1:], self.dilation[1:]).unsqueeze(2)
        return self._run(x, F.conv_transpose3d, self.weight, self.stride, self.padding, self.output_padding,
                         self.dilation)

    def _run(self, x, fn, weight, stride, padding, output_padding, dilation):
        out = fn(x, weight, self.bias, stride, padding, output_padding, self.groups, dilation)
        if self.wrap_x:
            # the only output column that lost a tap to the zero padding is the last one (2W − 1):
            # it gets x[W−1]·w[2] + x[0]·w[0]; a width-2 slab [x[W−1], x[0]] produces it at column 2
            slab = torch.cat([x[..., -1:], x[..., :1]], -1)
            edge = fn(slab, weight, self.bias, stride, tuple(padding[:-1]) + (0,), tuple(output_padding[:-1]) + (0,),
                      self.groups, dilation)
            out[..., -1:] = edge[..., 2:3]
        return out


class TransferConv(nn.Module):
    """OmniMVS's transfer convolution: a learned 3×3 stride-2 convolution C -> C (with bias, no
    normalisation or activation), shared by the cameras and applied to every sphere of the
    full-resolution sweep on its own: ``(D/2, H, W)`` -> ``(D/2, H/2, W/2)`` per camera.

    ``weight (C, C, 3, 3)`` and ``bias (C,)`` have the shapes of OmniMVS's
    ``spherical_sweep.transfer_conv.conv`` (an ``nn.Conv2d``); they run as a (1, 3, 3) 3D
    convolution over the camera-major volume viewed as ``(B·K, C, N, H, W)`` (no copy), so output
    pixel j is centred on sweep pixel 2j (SPEC §1). Columns wrap around with ``wrap_x`` (on CUDA the
    zero-padded convolution with its seam columns recomputed, no padded copy of the volume; on the
    CPU the padded copy, which is faster there).

    The sweep and this convolution are two steps today; :meth:`fastsweep.nn.OmniMVSNet.transfer_sweep`
    is the one place a fused ``fs.sweep_conv(features, weight, bias, ...)`` replaces them.

    ``forward(S)``: ``(B, K·C, N, H, W)`` (any float dtype, camera-major channels) ->
    ``(B, K·C, N, ceil(H/2), ceil(W/2))``. ``forward(x, batch=B)``: the same output from the
    volume as :func:`fastsweep.nn.bags.bag_sweep` lays it out, ``(K, B·C, N, H, W + 2p)`` in
    ``channels_last_3d`` with its p wrapped columns each side (p = 1 with ``wrap_x``, else 0).
    """

    def __init__(self, channels: int, wrap_x: bool = True):
        super().__init__()
        self.channels = int(channels)
        self.wrap_x = bool(wrap_x)
        proto = nn.Conv2d(self.channels, self.channels, 3, stride=2, padding=1, bias=True)  # PyTorch's init
        self.weight = nn.Parameter(proto.weight.detach().clone())
        self.bias = nn.Parameter(proto.bias.detach().clone())

    def forward(self, S: Tensor, batch: Optional[int] = None) -> Tensor:
        if batch is not None:
            return self._forward_grouped(S, batch)
        C = self.channels
        if S.ndim != 5 or S.shape[1] % C:
            raise ValueError(f"S: expected a swept volume (B, K·{C}, N, H, W), got {tuple(S.shape)}")
        B, KC, N, H, W = S.shape
        x = S.reshape(B * (KC // C), C, N, H, W)
        w = self.weight[:, :, None]

        def padded(t):
            return F.conv3d(t, w, self.bias, (1, 2, 2), (0, 1, 1))

        def unpadded_x(t):
            return F.conv3d(t, w, self.bias, (1, 2, 2), (0, 1, 0))

        cpu = x.device.type == "cpu"
        if cpu and self.wrap_x and CPU_PADDED_COPY and W >= 1:
            # oneDNN's (1, 3, 3) convolution of few channels runs 4x faster forward and backward
            # in channels-last-3d (C = 4, batch 4; issue 29): the wrapped copy is written in that
            # layout directly (one copy of the volume each way). CUDA: cuDNN on the volume as is.
            out = unpadded_x(_CircularPadX.apply(x, 1, torch.channels_last_3d))
        else:
            if cpu:
                x = x.contiguous(memory_format=torch.channels_last_3d)
            out = _wrap_conv(x, padded, unpadded_x, 3, 2, 1) if self.wrap_x else padded(x)
        if cpu:
            out = out.contiguous()
        return out.reshape(B, KC, *out.shape[2:])

    def _forward_grouped(self, x: Tensor, batch: int) -> Tensor:
        # forward(x, batch=B), the CPU step's form (fastsweep.nn.bags.bag_sweep): x (K, B·C, N, H,
        # W + 2p) in channels_last_3d, batch element b in channels b·C .., with p = 1 wrapped
        # columns each side (wrap_x) or p = 0. One convolution of B groups (the same weight in
        # each) reads the bags' rows as they are, and its input gradient comes back in that layout.
        B, C = int(batch), self.channels
        w = self.weight[:, :, None].repeat(B, 1, 1, 1, 1)
        out = F.conv3d(x, w, self.bias.repeat(B), (1, 2, 2), (0, 1, 0 if self.wrap_x else 1), groups=B)
        K, _, N, H2, W2 = out.shape
        return out.reshape(K, B, C, N, H2, W2).transpose(0, 1).reshape(B, K * C, N, H2, W2)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, wrap_x={self.wrap_x}"


def _depth_matrix(w: Tensor, d_in: int, stride: int, padding: int, transposed: bool, output_padding: int = 0,
                  d_major: bool = False):
    """The band matrix of a convolution along D with a (k, 1, 1) kernel: ``(C_out·D_out, C_in·D_in)``
    (``d_major``: ``(D_out·C_out, D_in·C_in)``, rows and columns ordered depth first).

    ``w``: the kernel, ``(C_out, C_in, k, 1, 1)`` (``(C_in, C_out, k, 1, 1)`` when ``transposed``).
    Entry ``(o·D_out + j, i·D_in + d)`` is the tap joining input row d to output row j: index
    ``d − s·j + p`` of the kernel (``j − s·d + p`` for the transposed convolution), zero outside.
    """
    k = w.shape[2]
    if transposed:
        d_out = (d_in - 1) * stride - 2 * padding + k + output_padding
    else:
        d_out = (d_in + 2 * padding - k) // stride + 1
    j = torch.arange(d_out, device=w.device)[:, None]
    d = torch.arange(d_in, device=w.device)[None]
    tap = j - stride * d + padding if transposed else d - stride * j + padding
    # the taps placed by a one-hot product, not by indexing w with tap: the backward of that
    # indexing (index_put_ with accumulation) adds with atomics on several CPU threads, in an order
    # that changes from run to run (the same inputs gave another depth-kernel gradient in five of
    # six calls at two threads); the product's backward is a plain sum over (D_out, D_in)
    onehot = (tap[None] == torch.arange(k, device=w.device)[:, None, None]).to(w.dtype)  # (k, D_out, D_in)
    band = (w[:, :, :, 0, 0, None, None] * onehot).sum(2)  # (·, ·, D_out, D_in)
    band = band.transpose(0, 1) if transposed else band  # (C_out, C_in, D_out, D_in)
    band = band.permute(2, 0, 3, 1) if d_major else band.permute(0, 2, 1, 3)
    return band.reshape(band.shape[0] * band.shape[1], band.shape[2] * band.shape[3]), d_out


def _depth_band(x: Tensor, w: Tensor, bias: Optional[Tensor], stride: int, padding: int, transposed: bool,
                output_padding: int = 0) -> Tensor:
    """The (k, 1, 1) convolution of ``x (B, C_in, D, H, W)`` as one matrix product over the
    flattened volume (a view, no copy) in x's own layout: ``(C_in·D, H·W)`` for NCDHW, ``(D·C_in,
    H·W)`` for a D-major volume (:func:`_d_major`), whose result is D-major too. The same sum as
    the convolution; ``(B, C_out, D', H, W)``."""
    d_major = not x.is_contiguous() and x.transpose(1, 2).is_contiguous()
    t = x.transpose(1, 2) if d_major else x.contiguous()
    B, H, W = x.shape[0], x.shape[3], x.shape[4]
    band, d_out = _depth_matrix(w.to(x.dtype), x.shape[2], stride, padding, transposed, output_padding, d_major)
    # bmm of the expanded band: torch.matmul of a matrix and a batch copies the batch transposed
    # ((B, H·W, C·D), forward and backward) to fold it into one product; 1.4-3x slower (issue 29)
    out = torch.bmm(band.expand(B, *band.shape), t.reshape(B, -1, H * W))
    out = out.reshape(B, d_out, -1, H, W).transpose(1, 2) if d_major else out.reshape(B, -1, d_out, H, W)
    return out if bias is None else out + bias.to(out.dtype).view(1, -1, 1, 1, 1)


def _d_major(x: Tensor) -> Tensor:
    """A volume ``(B, C, D, H, W)`` -> its D-major memory ``(B, D, C, H, W)``, contiguous (a view
    when ``x`` is already D-major). In that layout a (1, 3, 3) convolution is a 2D convolution
    over ``(B·D, C, H, W)``, BatchNorm a BatchNorm over ``(B·D, C, 1, H, W)`` (the same statistics)
    and a (k, 1, 1) one a matrix product: no layout copies between the paper's blocks."""
    return x.transpose(1, 2).contiguous()


def _use_d_major(x: Tensor) -> bool:
    # On the CPU oneDNN runs the (1, 3, 3) convolutions 2-2.5x faster forward and backward as 2D
    # convolutions over the D-major volume than as 3D ones (the CPU training step, issue 29).
    # CUDA keeps NCDHW and cuDNN. Under torch.compile too: AOT autograd traces the reshapes around
    # the layout changes as views, and their backward then fails on the transposed gradients.
    return CPU_D_MAJOR and x.device.type == "cpu" and x.ndim == 5 and not torch.compiler.is_compiling()


def _depth_on_cpu(x: Tensor) -> bool:
    # On the CPU PyTorch runs these long-kernel convolutions on its slow reference path when the
    # kernel spans the input (D <= 17: every level of the small networks): the band matrix product
    # was 8-10x faster at stride 1 forward and backward, and the transposed convolutions' backward
    # 1.2-6x (bench/bench_train_cpu.py, RESULTS.md). cuDNN is fast: CUDA keeps the convolution.
    return x.device.type == "cpu"


class DepthConv3d(nn.Conv3d):
    """``nn.Conv3d`` with a (k, 1, 1) kernel along D (the paper's 1×1×17), computed on the CPU as
    one band-matrix product (:func:`_depth_band`; the same sum), elsewhere by the convolution.

    ``forward(x)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, D', H, W)``, as ``nn.Conv3d``.
    """

    def forward(self, x: Tensor) -> Tensor:
        if not _depth_on_cpu(x) or x.ndim != 5:
            return super().forward(x)
        return _depth_band(x, self.weight, self.bias, self.stride[0], self.padding[0], False)


class DepthConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` with a (k, 1, 1) kernel along D, computed on the CPU as one
    band-matrix product (the same sum), elsewhere by the transposed convolution.

    ``forward(x)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, D', H, W)``, as ``nn.ConvTranspose3d``.
    """

    def forward(self, x: Tensor, output_size=None) -> Tensor:
        if not _depth_on_cpu(x) or x.ndim != 5 or output_size is not None:
            return super().forward(x, output_size)
        return _depth_band(x, self.weight, self.bias, self.stride[0], self.padding[0], True, self.output_padding[0])


class SepConv3d(nn.Module):
    """The paper's 3D block: a 3D convolution separated, as FoundationStereo's axial-planar
    convolution, into a 3×3×1 kernel over (H, W) and a 1×1×17 kernel along the hypotheses D, each
    followed by BatchNorm and ELU (the skip, if any, added after the second BatchNorm, before its
    ELU). The 17 taps run along D, the sweep's inverse-depth axis: matching evidence for one
    pixel lies along its hypotheses, so the long kernel aggregates it where it lives, and the
    spatial context comes from the 3×3 kernel and the hourglass's down-sampling.

    Args:
        in_channels, out_channels: channel counts (the intermediate has ``out_channels``).
        stride: 1, or 2 to halve D, H and W (output ``ceil(n/2)``; output j sits on input 2j).
        depth_kernel: taps along D (17).
        wrap_x: columns wrap around (360° panorama).

    ``forward(x, residual=None)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, D/s, H/s, W/s)``.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, depth_kernel: int = 17,
                 wrap_x: bool = True):
        super().__init__()
        self.spatial = WrapConv3d(in_channels, out_channels, (1, 3, 3), stride=(1, stride, stride),
                                  padding=(0, 1, 1), bias=False, wrap_x=wrap_x)
        self.bn1 = nn.BatchNorm3d(out_channels)
        self.depth = DepthConv3d(out_channels, out_channels, (depth_kernel, 1, 1), stride=(stride, 1, 1),
                                 padding=(depth_kernel // 2, 0, 0), bias=False)
        self.bn2 = nn.BatchNorm3d(out_channels)

    def forward(self, x: Tensor, residual: Optional[Tensor] = None) -> Tensor:
        if _use_d_major(x):
            return _d_major_block(self, x, residual)
        # in-place ELU: its backward needs only its output, so BN's output is not kept twice
        x = F.elu(self.bn1(self.spatial(x)), inplace=True)
        return _bn_skip_act(self.bn2(self.depth(x)), residual, F.elu)


class SepConvTranspose3d(nn.Module):
    """The paper's decoder up-sampling: transposed 3×3×1 (H, W doubled) and 1×1×17 (D doubled)
    kernels, each followed by BatchNorm and ELU (the skip added after the second BatchNorm, before
    its ELU). Input voxel (d, y, x) lands on output (2d, 2y, 2x).

    ``norm_act=False`` makes it the network's last layer: the two kernels compose linearly (a
    separable 3D kernel), the second with a bias, no BatchNorm, no activation.

    ``forward(x, residual=None)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, 2D, 2H, 2W)``.
    """

    def __init__(self, in_channels: int, out_channels: int, depth_kernel: int = 17, wrap_x: bool = True,
                 norm_act: bool = True):
        super().__init__()
        self.norm_act = bool(norm_act)
        self.spatial = WrapConvTranspose3d(in_channels, out_channels, (1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1),
                                           output_padding=(0, 1, 1), bias=False, wrap_x=wrap_x)
        self.bn1 = nn.BatchNorm3d(out_channels) if self.norm_act else None
        self.depth = DepthConvTranspose3d(out_channels, out_channels, (depth_kernel, 1, 1), stride=(2, 1, 1),
                                          padding=(depth_kernel // 2, 0, 0), output_padding=(1, 0, 0),
                                          bias=not self.norm_act)
        self.bn2 = nn.BatchNorm3d(out_channels) if self.norm_act else None

    def forward(self, x: Tensor, residual: Optional[Tensor] = None) -> Tensor:
        if _use_d_major(x):
            return _d_major_block(self, x, residual)
        if not self.norm_act:
            return self.depth(self.spatial(x))
        x = F.elu(self.bn1(self.spatial(x)), inplace=True)
        return _bn_skip_act(self.bn2(self.depth(x)), residual, F.elu)


def _d_major_block(m, x: Tensor, residual: Optional[Tensor]) -> Tensor:
    """:class:`SepConv3d` / :class:`SepConvTranspose3d` ``m`` on a D-major volume (:func:`_d_major`):
    the same modules and sums as its forward; the result is the D-major memory under the logical
    ``(B, C_out, D', H', W')`` shape, so the next block reads it without a copy."""
    B, C, D, H, W = x.shape
    t = m.spatial(_d_major(x).reshape(B * D, C, 1, H, W))  # D folded into the batch: a 2D convolution
    if m.bn1 is not None:
        t = F.elu(m.bn1(t), inplace=True)  # BatchNorm over (B·D, C, 1, H, W): the same statistics
    _, Co, _, Ho, Wo = t.shape
    t = m.depth(t.reshape(B, D, Co, Ho, Wo).transpose(1, 2))  # D-major in, D-major out
    if m.bn2 is None:
        return t
    Do = t.shape[2]
    flat = t.transpose(1, 2).reshape(B * Do, Co, 1, Ho, Wo)  # a view: t is D-major
    skip = None if residual is None else _d_major(residual).reshape(B * Do, Co, 1, Ho, Wo)
    return _bn_skip_act(m.bn2(flat), skip, F.elu).reshape(B, Do, Co, Ho, Wo).transpose(1, 2)


class Conv3dBlock(nn.Module):
    """OmniMVS's 3D block (``module/basic.py`` ``Conv3D``): a 3×3×3 convolution with bias,
    BatchNorm, the skip (if any), ReLU. Zero padding, or columns wrapping with ``wrap_x``.

    ``forward(x, residual=None)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, D/s, H/s, W/s)``.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, wrap_x: bool = False):
        super().__init__()
        self.conv = WrapConv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=True, wrap_x=wrap_x)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: Tensor, residual: Optional[Tensor] = None) -> Tensor:
        return _bn_skip_act(self.bn(self.conv(x)), residual, F.relu)


class ConvTranspose3dBlock(nn.Module):
    """OmniMVS's up-sampling block (``DeConv3D``): a 3×3×3 transposed convolution with bias
    (stride 2, padding 1, output padding 1: voxel (d, y, x) lands on (2d, 2y, 2x)), BatchNorm,
    the skip, ReLU; ``norm_act=False`` (the last layer): the convolution alone.

    ``forward(x, residual=None)``: ``(B, C_in, D, H, W)`` -> ``(B, C_out, 2D, 2H, 2W)``.
    """

    def __init__(self, in_channels: int, out_channels: int, wrap_x: bool = False, norm_act: bool = True):
        super().__init__()
        self.norm_act = bool(norm_act)
        self.conv = WrapConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1,
                                        bias=True, wrap_x=wrap_x)
        self.bn = nn.BatchNorm3d(out_channels) if self.norm_act else None

    def forward(self, x: Tensor, residual: Optional[Tensor] = None) -> Tensor:
        if not self.norm_act:
            return self.conv(x)
        return _bn_skip_act(self.bn(self.conv(x)), residual, F.relu)


def _bn_skip_act(y: Tensor, residual: Optional[Tensor], act) -> Tensor:
    # the skip after BatchNorm, before the activation (OmniMVS's order); out of place, so the
    # sum takes the promoted dtype under autocast (BatchNorm may answer in float32)
    if residual is not None:
        y = y + residual
    return act(y, inplace=True)


class ResBlock2d(nn.Module):
    """OmniMVS's 2D residual block: two 3×3 convolutions with bias (dilated by ``dilation``),
    each followed by BatchNorm; ReLU after the first, the identity skip added after the second
    BatchNorm, then ReLU.

    ``forward(x)``: ``(N, C, h, w)`` -> ``(N, C, h, w)``.
    """

    def __init__(self, channels: int, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation, bias=True)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation, bias=True)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        return F.relu(self.bn2(self.conv2(y)) + x, inplace=True)
