"""Pure-PyTorch reference of the fused sweep + transfer convolution (issue 19, SPEC §4).

OmniMVS samples every camera's features at the output's full resolution ``(H, W)`` and reduces
each sphere with a learned 3×3 stride-2 "transfer" convolution. This is that, in two steps:

``T[b, k·C_out+o, i] = conv2d(S[b, k, :, i], weight, bias, stride=2, padding=1)[o]`` with
``S = sweep(features, grid)`` (:mod:`fastsweep.reference.sweep`) at full resolution, per camera k
and sphere i. Rows past the top and bottom read zero; columns wrap around the panorama's seam
when ``wrap_x`` (a circular pad of one column each side), and read zero otherwise (OmniMVS).
Output ``(B, K·C_out, D, ⌈H/2⌉, ⌈W/2⌉)``: point ``(y, x)`` is centred on full-resolution pixel
``(2y, 2x)``.

Precision: ``S`` is formed in the features' dtype, as ``fs.sweep`` returns it, and the weight and
bias are taken in the features' dtype, as ``conv2d`` (and autocast) would take them; products
are summed in float32 (float64 for float64 features). The explicit backward below is what the
registered op runs on the CPU; tests check it against autograd through :func:`sweep_conv_forward`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn

from fastsweep import checks
from fastsweep.reference.sweep import grid_from_packed, sweep_backward, sweep_forward, sweep_inputs


def output_size(H: int, W: int) -> tuple[int, int]:
    """``(⌈H/2⌉, ⌈W/2⌉)``: what a 3×3 stride-2 convolution padded by one gives."""
    return (H + 1) // 2, (W + 1) // 2


def _padded(x: torch.Tensor, wrap_x: bool):
    # (M, C, H, W) -> the convolution's input and its padding: one wrapped column each side, or
    # conv2d's own zero padding
    if wrap_x:
        return Fn.pad(x, (1, 1, 0, 0), mode="circular"), (1, 0)
    return x, (1, 1)


def _per_sphere(v: torch.Tensor, B: int, K: int, N: int) -> torch.Tensor:
    # (B, K·C, N, H, W) -> (B·K·N, C, H, W): one 2D image per camera and sphere
    C, H, W = v.shape[1] // K, v.shape[3], v.shape[4]
    return v.reshape(B, K, C, N, H, W).transpose(2, 3).reshape(B * K * N, C, H, W)


def _camera_major(t: torch.Tensor, B: int, K: int, N: int) -> torch.Tensor:
    # (B·K·N, C, H, W) -> (B, K·C, N, H, W)
    C, H, W = t.shape[1:]
    return t.reshape(B, K, N, C, H, W).transpose(2, 3).reshape(B, K * C, N, H, W)


def _in(t, features: torch.Tensor, acc: torch.dtype):
    # the weight / bias in the features' dtype (conv2d's cast), then the accumulation dtype
    return None if t is None else t.to(features.dtype).to(acc)


def sweep_conv_forward(features: torch.Tensor, grid: torch.Tensor, weight: torch.Tensor, bias=None,
                       wrap_x: bool = True, out_dtype=None) -> torch.Tensor:
    """features ``(B, K, C, h, w)``, grid ``(G, K, D, H, W, 2)`` (G ∈ {1, B}) of full-resolution
    feature-pixel coordinates, weight ``(C_out, C, 3, 3)``, bias ``(C_out,)`` or None
    -> ``(B, K·C_out, D, ⌈H/2⌉, ⌈W/2⌉)`` in ``out_dtype`` (default the features')."""
    B, K, C = features.shape[:3]
    N, H, W = grid.shape[2:5]
    Co = weight.shape[0]
    acc = checks.acc_dtype(features)
    H2, W2 = output_size(H, W)
    out_dtype = out_dtype or features.dtype
    if C * Co == 0 or B * K * N * H2 * W2 == 0:  # nothing to convolve: the bias alone (conv2d has no C = 0)
        b = _in(bias, features, acc)
        T = features.new_zeros((B, K, Co, N, H2, W2), dtype=acc)
        return (T if b is None else T + b[:, None, None, None]).reshape(B, K * Co, N, H2, W2).to(out_dtype)
    S = sweep_forward(features, grid)  # in the features' dtype, as fs.sweep returns it
    x, pad = _padded(_per_sphere(S, B, K, N).to(acc), wrap_x)
    T = Fn.conv2d(x, _in(weight, features, acc), _in(bias, features, acc), stride=2, padding=pad)
    return _camera_major(T, B, K, N).to(out_dtype)


def sweep_conv_backward(grad: torch.Tensor, features: torch.Tensor, grid: torch.Tensor, weight: torch.Tensor,
                        bias=None, wrap_x: bool = True):
    """Gradients of :func:`sweep_conv_forward` for the incoming ``grad (B, K·C_out, D, H2, W2)``:
    ``(dF (B, K, C, h, w) in the features' dtype, dW (C_out, C, 3, 3) in the weight's, dB (C_out,)
    in the bias's or None)``; the full-resolution volume is recomputed (transposed convolution
    to ``dS``, then the sweep's scatter)."""
    B, K, C, h, w = features.shape
    N, H, W = grid.shape[2:5]
    Co = weight.shape[0]
    acc = checks.acc_dtype(features)
    g = _per_sphere(grad, B, K, N).to(acc)
    dB = None if bias is None else g.sum((0, 2, 3)).to(bias.dtype)
    if C * Co == 0 or g.numel() == 0:
        return (torch.zeros_like(features), torch.zeros_like(weight), dB)
    x, pad = _padded(_per_sphere(sweep_forward(features, grid), B, K, N).to(acc), wrap_x)
    dW = torch.nn.grad.conv2d_weight(x, weight.shape, g, stride=2, padding=pad).to(weight.dtype)
    dx = torch.nn.grad.conv2d_input(x.shape, _in(weight, features, acc), g, stride=2, padding=pad)
    if wrap_x:  # the circular pad's columns fold back onto the columns they copied
        ds = dx[..., 1:W + 1].clone()
        ds[..., 0] += dx[..., W + 1]
        ds[..., W - 1] += dx[..., 0]
    else:
        ds = dx
    dF = sweep_backward(_camera_major(ds, B, K, N), grid, h, w, features.dtype)
    return dF, dW, dB


def sweep_conv(features, weight: torch.Tensor, bias=None, *, grid=None, rig=None, inverse_depths=None, size=None,
               stride: int = 1, phi_max_deg: float = 45.0, wrap_x: bool = True, out_dtype=None,
               feature_pixels: str = "centre") -> torch.Tensor:
    """Reference of :func:`fastsweep.sweep_conv` (same signature): differentiable through plain ops.

    Args:
        features: ``(B, K, C, h, w)`` or a list of K ``(B, C, h, w)``.
        weight, bias: ``(C_out, C, 3, 3)`` and ``(C_out,)`` or None, the transfer convolution.
        grid: ``(K, D, H, W, 2)`` or ``(B, K, D, H, W, 2)`` feature-pixel ``(u, v)`` at the full
            output resolution, NaN = invalid; or instead ``rig``, ``inverse_depths (D,)``,
            ``size=(H, W)`` (full resolution), ``stride``, ``phi_max_deg`` and ``feature_pixels``
            (``"centre"`` or ``"omnimvs"``, :mod:`fastsweep.geometry`).
        wrap_x: columns wrap around the seam (default); False pads them with zeros (OmniMVS).
        out_dtype: the output's dtype (default the features').

    Returns:
        ``(B, K·C_out, D, ⌈H/2⌉, ⌈W/2⌉)``, camera-major channels.
    """
    F, grid, out_dtype = sweep_inputs(features, grid, rig, inverse_depths, size, stride, phi_max_deg, out_dtype,
                                      feature_pixels)
    checks.sweep_conv_weight(weight, bias, F)
    return sweep_conv_forward(F, grid, weight, bias, bool(wrap_x), out_dtype)


def packed_grid(geom: tuple, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The ``(G, K, D, H, W, 2)`` grid of ``geom``: ``(grid,)`` in mode (a), the packed rig
    ``(cameras, inverse_depths, rays)`` in mode (b) (:func:`fastsweep.reference.sweep.grid_from_packed`,
    its coordinates in ``dtype``: float64 for float64 features)."""
    return geom[0] if len(geom) == 1 else grid_from_packed(*geom, dtype=dtype)[None]


__all__ = ["output_size", "sweep_conv_forward", "sweep_conv_backward", "sweep_conv", "packed_grid"]
