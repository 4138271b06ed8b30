"""``fastsweep::sweep_conv`` and ``fastsweep::sweep_conv_rig``: the full-resolution spherical sweep
fused with OmniMVS's 3×3 stride-2 transfer convolution (issue 19), as registered ops with their
own backward ops (CPU kernel = the reference, CUDA kernel = Triton).

As for :mod:`fastsweep.ops.sweep`, ``sweep_conv`` takes a grid ``(G, K, D, H, W, 2)`` of
full-resolution feature pixels and ``sweep_conv_rig`` the packed rig, the inverse depths and the
full-resolution rays. The feature gradient is deterministic under
``torch.use_deterministic_algorithms(True)`` (the sweep's inverse-map gather), the weight and bias
gradients always (per-program partial sums, one reduction). Double backward is refused by name.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from fastsweep import backend, checks
from fastsweep.ops.eager import plain_eager
from fastsweep.ops.sweep import rig_tensors
from fastsweep.reference.sweep_conv import output_size, packed_grid
from fastsweep.reference.sweep_conv import sweep_conv_backward as _ref_backward
from fastsweep.reference.sweep_conv import sweep_conv_forward as _ref_forward

_DOUBLE_BACKWARD = ("fastsweep::sweep_conv: double backward (differentiating the gradient of sweep_conv) is not "
                    "supported")


# ---- implementations: the backend switch -------------------------------------------------------
# geom is (grid,) in mode (a), (cameras, inverse_depths, rays) in mode (b).


def _kernels():
    from fastsweep.kernels import sweep_conv as _k

    return _k


def _forward(features: Tensor, geom: tuple, weight: Tensor, bias: Optional[Tensor], wrap_x: bool,
             out_dtype: torch.dtype) -> Tensor:
    if backend.use_triton(features):
        k = _kernels()
        if len(geom) == 1:
            return k.sweep_conv_forward(features, *geom, weight, bias, wrap_x, out_dtype)
        return k.sweep_conv_rig_forward(features, *geom, weight, bias, wrap_x, out_dtype)
    return _ref_forward(features, packed_grid(geom, checks.acc_dtype(features)), weight, bias, wrap_x, out_dtype)


def _backward(grad: Tensor, features: Tensor, geom: tuple, weight: Tensor, bias: Optional[Tensor], wrap_x: bool,
              needs: list[bool]) -> list[Tensor]:
    """The gradients asked for, in order: features' (their dtype and layout), weight's, bias's."""
    if backend.use_triton(features):
        k = _kernels()
        fn = k.sweep_conv_backward if len(geom) == 1 else k.sweep_conv_rig_backward
        grads = fn(grad, features, *geom, weight, bias, wrap_x, needs)
    else:
        dF, dW, dB = _ref_backward(grad, features, packed_grid(geom, checks.acc_dtype(features)), weight, bias,
                                   wrap_x)
        grads = (torch.empty_like(features).copy_(dF), dW, dB)  # in the features' layout, as the kernels
    return [g for g, need in zip(grads, needs) if need and g is not None]


def _forward_fake(features, N, H, W, weight, out_dtype):
    B, K = features.shape[:2]
    H2, W2 = output_size(H, W)
    return features.new_empty((B, K * weight.shape[0], N, H2, W2), dtype=out_dtype)


def _backward_fake(features, weight, bias, needs):
    grads = (torch.empty_like(features), torch.empty_like(weight), None if bias is None else torch.empty_like(bias))
    return [g for g, need in zip(grads, needs) if need and g is not None]


# ---- mode (a): fastsweep::sweep_conv -----------------------------------------------------------


@torch.library.custom_op("fastsweep::sweep_conv", mutates_args=(), device_types="cpu")
def _op(features: Tensor, grid: Tensor, weight: Tensor, bias: Optional[Tensor], wrap_x: bool,
        out_dtype: torch.dtype) -> Tensor:
    return _forward(features, (grid,), weight, bias, wrap_x, out_dtype)


@_op.register_kernel("cuda")
def _op_cuda(features, grid, weight, bias, wrap_x, out_dtype):
    return _forward(features, (grid,), weight, bias, wrap_x, out_dtype)


@_op.register_fake
def _op_fake(features, grid, weight, bias, wrap_x, out_dtype):
    return _forward_fake(features, *grid.shape[2:5], weight, out_dtype)


@torch.library.custom_op("fastsweep::sweep_conv_backward", mutates_args=(), device_types="cpu")
def _bwd_op(grad: Tensor, features: Tensor, grid: Tensor, weight: Tensor, bias: Optional[Tensor], wrap_x: bool,
            needs: list[bool]) -> list[Tensor]:
    """The gradients asked for by ``needs`` (features, weight, bias), in that order."""
    return _backward(grad, features, (grid,), weight, bias, wrap_x, list(needs))


@_bwd_op.register_kernel("cuda")
def _bwd_op_cuda(grad, features, grid, weight, bias, wrap_x, needs):
    return _backward(grad, features, (grid,), weight, bias, wrap_x, list(needs))


@_bwd_op.register_fake
def _bwd_op_fake(grad, features, grid, weight, bias, wrap_x, needs):
    return _backward_fake(features, weight, bias, needs)


# ---- mode (b): fastsweep::sweep_conv_rig -------------------------------------------------------


@torch.library.custom_op("fastsweep::sweep_conv_rig", mutates_args=(), device_types="cpu")
def _rig_op(features: Tensor, cameras: Tensor, inverse_depths: Tensor, rays: Tensor, weight: Tensor,
            bias: Optional[Tensor], wrap_x: bool, out_dtype: torch.dtype) -> Tensor:
    return _forward(features, (cameras, inverse_depths, rays), weight, bias, wrap_x, out_dtype)


@_rig_op.register_kernel("cuda")
def _rig_op_cuda(features, cameras, inverse_depths, rays, weight, bias, wrap_x, out_dtype):
    return _forward(features, (cameras, inverse_depths, rays), weight, bias, wrap_x, out_dtype)


@_rig_op.register_fake
def _rig_op_fake(features, cameras, inverse_depths, rays, weight, bias, wrap_x, out_dtype):
    return _forward_fake(features, inverse_depths.shape[0], rays.shape[0], rays.shape[1], weight, out_dtype)


@torch.library.custom_op("fastsweep::sweep_conv_rig_backward", mutates_args=(), device_types="cpu")
def _rig_bwd_op(grad: Tensor, features: Tensor, cameras: Tensor, inverse_depths: Tensor, rays: Tensor,
                weight: Tensor, bias: Optional[Tensor], wrap_x: bool, needs: list[bool]) -> list[Tensor]:
    return _backward(grad, features, (cameras, inverse_depths, rays), weight, bias, wrap_x, list(needs))


@_rig_bwd_op.register_kernel("cuda")
def _rig_bwd_op_cuda(grad, features, cameras, inverse_depths, rays, weight, bias, wrap_x, needs):
    return _backward(grad, features, (cameras, inverse_depths, rays), weight, bias, wrap_x, list(needs))


@_rig_bwd_op.register_fake
def _rig_bwd_op_fake(grad, features, cameras, inverse_depths, rays, weight, bias, wrap_x, needs):
    return _backward_fake(features, weight, bias, needs)


# ---- autograd ----------------------------------------------------------------------------------

_BACKWARD_OPS = {1: lambda g, F, geom, *rest: _bwd_op(g, F, *geom, *rest),
                 3: lambda g, F, geom, *rest: _rig_bwd_op(g, F, *geom, *rest)}


def _refuse_double_backward(ctx, *grads):
    raise RuntimeError(_DOUBLE_BACKWARD)


for _b in (_bwd_op, _rig_bwd_op):
    _b.register_autograd(_refuse_double_backward, setup_context=lambda ctx, inputs, output: None)


def _save(ctx, features, geom, weight, bias, wrap_x):
    # the caller's tensors (features and geometry at their own sizes): nothing full-resolution
    ctx.save_for_backward(features, weight, bias, *geom)
    ctx.wrap_x = wrap_x


def _grads(ctx, grad, needs, via_op: bool):
    """(dF, dW, dB) with None where not needed."""
    features, weight, bias, *geom = ctx.saved_tensors
    needs = [bool(needs[0]), bool(needs[1]), bool(needs[2]) and bias is not None]
    if not any(needs):
        return None, None, None
    if via_op:
        grads = _BACKWARD_OPS[len(geom)](grad, features, tuple(geom), weight, bias, ctx.wrap_x, needs)
    else:
        grads = _backward(grad, features, tuple(geom), weight, bias, ctx.wrap_x, needs)
    it = iter(grads)
    return tuple(next(it) if need else None for need in needs)


def _setup_grid(ctx, inputs, output):
    features, grid, weight, bias, wrap_x, _ = inputs
    _save(ctx, features, (grid,), weight, bias, wrap_x)


def _setup_rig(ctx, inputs, output):
    features, cameras, q, rays, weight, bias, wrap_x, _ = inputs
    _save(ctx, features, (cameras, q, rays), weight, bias, wrap_x)


def _autograd_grid(ctx, grad):
    dF, dW, dB = _grads(ctx, grad, (ctx.needs_input_grad[0], ctx.needs_input_grad[2], ctx.needs_input_grad[3]), True)
    return dF, None, dW, dB, None, None


def _autograd_rig(ctx, grad):
    dF, dW, dB = _grads(ctx, grad, (ctx.needs_input_grad[0], ctx.needs_input_grad[4], ctx.needs_input_grad[5]), True)
    return dF, None, None, None, dW, dB, None, None


_op.register_autograd(_autograd_grid, setup_context=_setup_grid)
_rig_op.register_autograd(_autograd_rig, setup_context=_setup_rig)


class _Eager(torch.autograd.Function):
    """The registered ops' forward and backward without torch.library's Python dispatch (host
    time, as :class:`fastsweep.ops.sweep._Eager`); same launchers, same saved tensors."""

    @staticmethod
    def forward(ctx, wrap_x, out_dtype, features, weight, bias, *geom):
        _save(ctx, features, geom, weight, bias, wrap_x)
        return _forward(features, geom, weight, bias, wrap_x, out_dtype)

    @staticmethod
    def backward(ctx, grad):
        # create_graph=True goes through the registered backward op, which refuses by name
        dF, dW, dB = _grads(ctx, grad, ctx.needs_input_grad[2:5], torch.is_grad_enabled())
        return (None, None, dF, dW, dB) + (None,) * (len(ctx.saved_tensors) - 3)


def _plain(features, weight, bias, *geom) -> bool:
    # a network's weight and bias are nn.Parameters: a Tensor subclass that dispatches as a plain
    # tensor, so it may take the thin eager path too
    params = [t for t in (weight, bias) if t is not None]
    return all(type(t) in (torch.Tensor, torch.nn.Parameter) for t in params) and plain_eager(features, *geom)


# ---- public functions --------------------------------------------------------------------------


def sweep_conv_packed(features, weight: Tensor, bias: Optional[Tensor], cameras: Tensor, inverse_depths: Tensor,
                      rays: Tensor, wrap_x: bool = True, out_dtype=None) -> Tensor:
    """Mode (b) from the packed tensors (:func:`fastsweep.ops.sweep.rig_tensors` at the full output
    resolution; what a module keeps as buffers). Same result as :func:`sweep_conv`."""
    F = checks.sweep_cameras(checks.sweep_features(features))
    out_dtype = checks.sweep_out_dtype(out_dtype, F)
    checks.sweep_packed_args(cameras, inverse_depths, rays, F.shape[1], F.device)
    checks.sweep_conv_weight(weight, bias, F)
    if _plain(F, weight, bias, cameras, inverse_depths, rays):
        return _Eager.apply(bool(wrap_x), out_dtype, F, weight, bias, cameras, inverse_depths, rays)
    return _rig_op(F, cameras, inverse_depths, rays, weight, bias, bool(wrap_x), out_dtype)


def sweep_conv(features, weight: Tensor, bias: Optional[Tensor] = None, *, grid: Optional[Tensor] = None, rig=None,
               inverse_depths=None, size=None, stride: int = 1, phi_max_deg: float = 45.0, wrap_x: bool = True,
               out_dtype: Optional[torch.dtype] = None, feature_pixels: str = "centre") -> Tensor:
    """The full-resolution sweep and OmniMVS's 3×3 stride-2 transfer convolution, fused: no
    full-resolution volume is written, read or kept for the backward.

    Equal to ``conv2d(fs.sweep(features, grid), weight, bias, stride=2, padding=1)`` applied per
    camera and sphere, with the columns wrapping around the panorama when ``wrap_x``.

    Args:
        features: ``(B, K, C, h, w)`` or a list of K ``(B, C, h, w)``; float32/float16/bfloat16 on
            CUDA (float64 runs the reference), any strides (contiguous and channels-last are fast).
        weight: ``(C_out, C, 3, 3)``, the transfer convolution (shared by cameras and spheres).
        bias: ``(C_out,)`` or None (OmniMVS's transfer convolution has one).
        grid: mode (a): ``(K, D, H, W, 2)`` or ``(B, K, D, H, W, 2)`` feature-pixel ``(u, v)`` at the
            full output resolution ``(H, W)`` (:func:`fastsweep.sweep_grid`), NaN = invalid.
        rig, inverse_depths, size, stride, phi_max_deg: mode (b), instead of ``grid``: the rig,
            ``(D,)`` inverse depths, ``size=(H, W)`` the *full* resolution and the features' stride;
            projected inside the kernel on CUDA.
        feature_pixels: mode (b): ``"centre"`` (SPEC §1) or ``"omnimvs"`` (OmniMVS's normalisation,
            for networks trained with it; :mod:`fastsweep.geometry`), as in :func:`fastsweep.sweep`.
        wrap_x: columns wrap around the seam (the default, as :func:`fastsweep.resample`); False
            reads zero past the first and last column (OmniMVS). Rows past the top and bottom
            read zero either way.
        out_dtype: the output's dtype (default the features'); accumulation is float32.

    Returns:
        ``T (B, K·C_out, D, ⌈H/2⌉, ⌈W/2⌉)`` in ``out_dtype``, camera-major channels; point
        ``(y, x)`` is centred on full-resolution pixel ``(2y, 2x)``. The samples are taken in the
        features' dtype and the weight and bias in it too (as ``conv2d`` and autocast take them).
        Differentiable in the features, the weight and the bias (in their dtypes; the features'
        gradient in their layout); deterministic under ``torch.use_deterministic_algorithms(True)``.

    Example::

        >>> q = fs.inverse_depths(96, rig.min_depth)[::2]             # D/2 = 48 spheres
        >>> conv = torch.nn.Conv2d(16, 16, 3, stride=2, padding=1).cuda()
        >>> T = fs.sweep_conv(features, conv.weight, conv.bias, rig=rig, inverse_depths=q,
        ...                   size=(160, 640), stride=2)               # features (1, 4, 16, 384, 400)
        >>> T.shape
        torch.Size([1, 64, 48, 80, 320])
    """
    F = checks.sweep_cameras(checks.sweep_features(features))
    out_dtype = checks.sweep_out_dtype(out_dtype, F)
    checks.grid_feature_pixels(grid, feature_pixels)
    if grid is None:
        rig, q, size, stride, phi = checks.sweep_rig_args(F, rig, inverse_depths, size, stride, phi_max_deg)
        return sweep_conv_packed(F, weight, bias, *rig_tensors(rig, q, size, stride, phi, F.device, feature_pixels),
                                 wrap_x, out_dtype)
    if rig is not None:
        raise ValueError("grid: pass either a grid or rig=, inverse_depths=, size= (not both)")
    F, grid = checks.sweep_args(F, grid)
    checks.sweep_conv_weight(weight, bias, F)
    if _plain(F, weight, bias, grid):
        return _Eager.apply(bool(wrap_x), out_dtype, F, weight, bias, grid)
    return _op(F, grid, weight, bias, bool(wrap_x), out_dtype)
