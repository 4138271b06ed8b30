"""``fastsweep::resample``: swept feature volume resampling (SPEC §2.3) as one registered op with
its own backward.

CPU tensors run the reference, CUDA tensors the Triton kernels (``fastsweep.kernels.resample``),
unless ``FASTSWEEP_BACKEND`` says otherwise (``fastsweep.backend``); float64 always runs the
reference. Plain eager calls take a thin ``torch.autograd.Function`` over the same launchers
(host time, as for the confidence op); tracing and compiling see the registered op.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fastsweep import backend, checks
from fastsweep.ops.eager import plain_eager
from fastsweep.reference.resample import resample_backward as _ref_backward, resample_forward as _ref_forward

_DOUBLE_BACKWARD = ("fastsweep::resample: double backward (differentiating the gradient of resample) is not "
                    "supported")


def _use_triton(volumes, index) -> bool:
    return backend.use_triton(index) and backend.use_triton(volumes[0])


def _forward(volumes: list[Tensor], index: Tensor, reductions: list[int], wrap_x: bool) -> Tensor:
    if _use_triton(volumes, index):
        from fastsweep.kernels import resample as _k

        return _k.resample_forward(volumes, index, reductions, wrap_x)
    return _ref_forward(volumes, index, reductions, wrap_x)


def _backward(grad: Tensor, volumes: list[Tensor], index: Tensor, reductions: list[int], wrap_x: bool,
              volume_grads: list[bool], index_grad: bool):
    """-> ([gradient or None per volume], index gradient or None), each in its input's dtype and
    layout; the None ones are neither computed (Triton) nor returned."""
    if _use_triton(volumes, index):
        from fastsweep.kernels import resample as _k

        return _k.resample_backward(grad, volumes, index, reductions, wrap_x, volume_grads, index_grad)
    g_vols, g_index = _ref_backward(grad, volumes, index, reductions, wrap_x)
    # in the volumes' own layout, as the kernels and the fake kernel return them
    g_vols = [torch.empty_like(v).copy_(g) if need else None for v, g, need in zip(volumes, g_vols, volume_grads)]
    return g_vols, (g_index if index_grad else None)


@torch.library.custom_op("fastsweep::resample", mutates_args=(), device_types="cpu")
def _op(volumes: list[Tensor], index: Tensor, reductions: list[int], wrap_x: bool) -> Tensor:
    return _forward(list(volumes), index, list(reductions), wrap_x)


@_op.register_kernel("cuda")
def _op_cuda(volumes, index, reductions, wrap_x):
    return _forward(list(volumes), index, list(reductions), wrap_x)


@_op.register_fake
def _op_fake(volumes, index, reductions, wrap_x):
    B, H, W = index.shape
    return volumes[0].new_empty((B, sum(v.shape[1] for v in volumes), H, W))


@torch.library.custom_op("fastsweep::resample_backward", mutates_args=(), device_types="cpu")
def _bwd_op(grad: Tensor, volumes: list[Tensor], index: Tensor, reductions: list[int], wrap_x: bool,
            volume_grads: list[bool], index_grad: bool) -> list[Tensor]:
    """The gradients asked for, in order: those of the volumes with ``volume_grads[i]``, then the
    index's if ``index_grad``."""
    return _bwd_op_impl(grad, volumes, index, reductions, wrap_x, volume_grads, index_grad)


@_bwd_op.register_kernel("cuda")
def _bwd_op_cuda(grad, volumes, index, reductions, wrap_x, volume_grads, index_grad):
    return _bwd_op_impl(grad, volumes, index, reductions, wrap_x, volume_grads, index_grad)


def _bwd_op_impl(grad, volumes, index, reductions, wrap_x, volume_grads, index_grad):
    g_vols, g_index = _backward(grad, list(volumes), index, list(reductions), wrap_x, list(volume_grads),
                                index_grad)
    return [g for g in g_vols if g is not None] + ([g_index] if index_grad else [])


@_bwd_op.register_fake
def _bwd_op_fake(grad, volumes, index, reductions, wrap_x, volume_grads, index_grad):
    return ([torch.empty_like(v) for v, need in zip(volumes, volume_grads) if need]
            + ([index.new_empty(index.shape)] if index_grad else []))


def _refuse_double_backward(ctx, *grads):
    raise RuntimeError(_DOUBLE_BACKWARD)


_bwd_op.register_autograd(_refuse_double_backward, setup_context=lambda ctx, inputs, output: None)


def _setup_context(ctx, inputs, output):
    volumes, index, reductions, wrap_x = inputs
    # the volumes are read by the index gradient only; they are the caller's tensors, not copies
    ctx.save_for_backward(index, *volumes)
    ctx.reductions = list(reductions)
    ctx.wrap_x = wrap_x


def _unpack(grads, volume_grads, index_grad):
    it = iter(grads)
    g_vols = [next(it) if need else None for need in volume_grads]
    return g_vols, (next(it) if index_grad else None)


def _autograd_backward(ctx, grad):
    index, *volumes = ctx.saved_tensors
    volume_grads, index_grad = [bool(n) for n in ctx.needs_input_grad[0]], bool(ctx.needs_input_grad[1])
    if not (any(volume_grads) or index_grad):
        return [None] * len(volumes), None, None, None
    grads = _bwd_op(grad, volumes, index, ctx.reductions, ctx.wrap_x, volume_grads, index_grad)
    g_vols, g_index = _unpack(grads, volume_grads, index_grad)
    return g_vols, g_index, None, None


_op.register_autograd(_autograd_backward, setup_context=_setup_context)


class _Eager(torch.autograd.Function):
    """The registered op's forward and backward, reached without torch.library's Python dispatch
    (host time, as ``fastsweep.ops.confidence._Eager``). Same launchers, same saved tensors."""

    @staticmethod
    def forward(ctx, reductions, wrap_x, index, *volumes):
        _setup_context(ctx, (volumes, index, reductions, wrap_x), None)
        return _forward(list(volumes), index, list(reductions), wrap_x)

    @staticmethod
    def backward(ctx, grad):
        index, *volumes = ctx.saved_tensors
        index_grad, volume_grads = bool(ctx.needs_input_grad[2]), [bool(n) for n in ctx.needs_input_grad[3:]]
        if torch.is_grad_enabled():
            # create_graph=True: through the registered backward op, whose autograd formula
            # refuses a second derivative by name (never a silent zero)
            grads = _bwd_op(grad, volumes, index, ctx.reductions, ctx.wrap_x, volume_grads, index_grad)
            g_vols, g_index = _unpack(grads, volume_grads, index_grad)
        else:
            g_vols, g_index = _backward(grad, volumes, index, ctx.reductions, ctx.wrap_x, volume_grads, index_grad)
        return (None, None, g_index, *g_vols)


def resample(volumes, index: Tensor, wrap_x: bool = True, reductions=None) -> Tensor:
    """Resample 3D-encoder volumes at the predicted index (trilinear, index space), every level
    into one concatenated map: on CUDA up to eight levels in one launch of each kernel (the
    network's five encoder levels in one), more in launches of eight.

    Args:
        volumes: list of ``(B, C_i, D_i, H/r_i, W/r_i)`` tensors (one dtype: float32, float16 or
            bfloat16 run the Triton kernels on CUDA, float64 the reference; any strides,
            contiguous and channels-last-3d run without copies), or one tensor.
        index: ``(B, H, W)`` fractional inverse-depth index d̂ at full resolution (float).
        wrap_x: columns wrap around (360° panorama, the default); False clamps to the border.
        reductions: r_i per volume; inferred from the shapes (``H / H_i`` = ``W / W_i``, an
            integer) when omitted.

    Returns:
        ``(B, ΣC_i, H, W)`` contiguous, in the volumes' dtype:
        ``out[:, level i, y, x] = trilinear(F_i, d̂(y, x)/r_i, y/r_i, x/r_i)``, depth and rows
        clamped to the border (no gradient to d̂ where its depth is clamped). A NaN index gives
        NaN at that pixel. Differentiable in every volume and in the index; the volume gradients
        are bitwise reproducible, the index gradient too under
        ``torch.use_deterministic_algorithms(True)``.

    Example::

        >>> vols = [torch.randn(1, 32, 48, 80, 320, device="cuda"), torch.randn(1, 64, 24, 40, 160, device="cuda")]
        >>> index = torch.rand(1, 160, 640, device="cuda") * 95
        >>> fastsweep.resample(vols, index).shape
        torch.Size([1, 96, 160, 640])
    """
    volumes, index, rs = checks.resample_args(volumes, index, reductions)
    if plain_eager(index, volumes):
        return _Eager.apply(rs, bool(wrap_x), index, *volumes)
    return _op(volumes, index, rs, bool(wrap_x))
