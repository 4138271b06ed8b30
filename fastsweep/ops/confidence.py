"""``fastsweep::softargmax_confidence``: SPEC §2.2 as one registered op with its own backward.

Double backward (``create_graph=True``: gradient penalties, meta-gradients) is supported on both
paths, the registered op and the thin eager one: under create_graph the backward is autograd
through the pure-PyTorch reference, recomputed from V, so the gradient it returns is itself
differentiable (the kernels' backward is a closed formula with no derivative of its own). An
ordinary backward, compiled ones included (AOTAutograd traces without create_graph), runs the
backward op.

The op returns seven maps: the six public outputs and ``logsumexp_lo``, the rounding error of
``logsumexp`` (internal, for the backward; the public function drops it). The backward is saved
V, d̂, ĥ, ĉ, ℓ and ℓ_lo (per-pixel maps only, SPEC §2.2) and forms ``log P_k = (V_k − ℓ) − ℓ_lo``
and ``V_k − v̂ = log P_k + ĥ``: shift-invariant, where the rounded ℓ and v̂ alone carried ulp(c)
for logits with a common offset c.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from fastsweep import backend, checks
from fastsweep.ops.eager import plain_eager
from fastsweep.reference import confidence as _ref
from fastsweep.types import SoftArgmaxOutput


def _forward(V: Tensor, lambda_v: float):
    if backend.use_triton(V):
        from fastsweep.kernels import confidence as _k

        return _k.softargmax_confidence_forward(V, lambda_v)
    return tuple(t.detach() for t in _ref.softargmax_confidence_forward(V, lambda_v))


def _backward(*args):
    if backend.use_triton(args[0]):
        from fastsweep.kernels import confidence as _k

        return _k.softargmax_confidence_backward(*args)
    return _ref.softargmax_confidence_backward(*args)


@torch.library.custom_op("fastsweep::softargmax_confidence", mutates_args=(), device_types="cpu")
def _op(V: Tensor, lambda_v: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    return _forward(V, lambda_v)


@_op.register_kernel("cuda")
def _op_cuda(V: Tensor, lambda_v: float):
    return _forward(V, lambda_v)


@_op.register_fake
def _op_fake(V: Tensor, lambda_v: float):
    B, _, H, W = V.shape
    return tuple(V.new_empty((B, H, W), dtype=checks.acc_dtype(V)) for _ in range(7))


@torch.library.custom_op("fastsweep::softargmax_confidence_backward", mutates_args=(), device_types="cpu")
def _bwd_op(V: Tensor, index: Tensor, entropy: Tensor, confidence: Tensor, logsumexp: Tensor, logsumexp_lo: Tensor,
            g_index: Optional[Tensor], g_expectation: Optional[Tensor], g_confidence: Optional[Tensor],
            g_entropy: Optional[Tensor], lambda_v: float) -> Tensor:
    return _backward(V, index, entropy, confidence, logsumexp, logsumexp_lo, g_index, g_expectation, g_confidence,
                     g_entropy, lambda_v)


@_bwd_op.register_kernel("cuda")
def _bwd_op_cuda(V, index, entropy, confidence, logsumexp, logsumexp_lo, g_index, g_expectation, g_confidence,
                 g_entropy, lambda_v):
    return _backward(V, index, entropy, confidence, logsumexp, logsumexp_lo, g_index, g_expectation, g_confidence,
                     g_entropy, lambda_v)


@_bwd_op.register_fake
def _bwd_op_fake(V, index, entropy, confidence, logsumexp, logsumexp_lo, g_index, g_expectation, g_confidence,
                 g_entropy, lambda_v):
    return torch.empty_like(V)


def _setup_context(ctx, inputs, output):
    V, lambda_v = inputs
    index, _, confidence, entropy, prob, lse, lse_lo = output
    ctx.save_for_backward(V, index, entropy, confidence, lse, lse_lo)
    ctx.lambda_v = lambda_v
    ctx.mark_non_differentiable(prob, lse, lse_lo)
    # unused outputs arrive as None (handled below) instead of freshly zero-filled maps
    ctx.set_materialize_grads(False)


def _differentiable_backward(V: Tensor, grads, lambda_v: float) -> Tensor:
    """dV as a function of V and the incoming gradients, differentiable again: autograd through
    the pure-PyTorch reference, recomputed from V. Taken under ``create_graph=True`` only (grad
    penalties, double backward): the kernels' backward is a formula with nothing to differentiate."""
    with torch.enable_grad():
        out = _ref.softargmax_confidence(V, lambda_v)
        used = [(o, g) for o, g in zip(out[:4], grads) if g is not None]
        (dV,) = torch.autograd.grad([o for o, _ in used], V, [g for _, g in used], create_graph=True)
    return dV


def _backward_from_ctx(ctx, grads, backward):
    g_index, g_expectation, g_confidence, g_entropy = grads[:4]
    if g_index is None and g_expectation is None and g_confidence is None and g_entropy is None:
        return None, None
    V, index, entropy, confidence, lse, lse_lo = ctx.saved_tensors
    if torch.is_grad_enabled():
        # create_graph=True: the caller will differentiate dV (w.r.t. V or the gradients), which
        # the kernels' backward cannot give; the reference's autograd can, correctly
        return _differentiable_backward(V, grads[:4], ctx.lambda_v), None
    # the backward folds g_c into g_v (the confidence enters only through v̂, SPEC §2.2) and
    # skips the gradients that are None, in one launch
    dV = backward(V, index, entropy, confidence, lse, lse_lo, g_index, g_expectation, g_confidence, g_entropy,
                  ctx.lambda_v)
    return dV, None


def _autograd_backward(ctx, *grads):
    return _backward_from_ctx(ctx, grads, _bwd_op)


_op.register_autograd(_autograd_backward, setup_context=_setup_context)


class _Eager(torch.autograd.Function):
    """The registered op's forward and backward, reached without torch.library's Python dispatch.

    Same kernels, same saved tensors, same backward as ``fastsweep::softargmax_confidence``; it
    exists for host time alone: on the H100 machine custom_op's wrappers cost ~0.3 ms of host
    time per forward+backward (0.71 against 0.41 ms at batch 1, bench/RESULTS.md run 6), far more
    than the 0.05 ms of GPU work. Only plain eager calls take it (:func:`plain_eager`).
    """

    @staticmethod
    def forward(ctx, V, lambda_v):
        out = _forward(V, lambda_v)
        _setup_context(ctx, (V, lambda_v), out)
        return out

    @staticmethod
    def backward(ctx, *grads):
        # no once_differentiable: it silently dropped the gradient of a gradient penalty; under
        # create_graph=True _backward_from_ctx takes the differentiable path, as the op does
        return _backward_from_ctx(ctx, grads, _backward)


def softargmax_confidence(V: Tensor, lambda_v: float = 0.5) -> SoftArgmaxOutput:
    """Soft-argmax, expectation, confidence, entropy and p̂ over the depth axis, fused.

    Args:
        V: ``(B, D, H, W)`` matching responses (larger = better match), float32/float16/bfloat16
            (float64 runs the reference), any strides. ``−inf`` masks a hypothesis.
        lambda_v: confidence scale λ_v in ``ĉ = σ(λ_v·v̂)`` (paper: 0.5).

    Returns:
        :class:`~fastsweep.types.SoftArgmaxOutput` ``(index, expectation, confidence, entropy,
        prob_at_index, logsumexp)``, each ``(B, H, W)`` float32. Gradients flow to V from index,
        expectation, confidence and entropy, to any order (see the module docstring). A pixel
        whose every hypothesis is ``−inf`` gives NaN (ℓ = −inf) and NaN dV; a pixel with a
        ``+inf`` or NaN response (a float16 overflow) gives NaN in all six outputs and in dV;
        finite logits of any size (±3e38 included) give finite results.

    Example::

        >>> V = torch.randn(2, 96, 160, 640, device="cuda")
        >>> out = fastsweep.softargmax_confidence(V)
        >>> out.index.shape
        torch.Size([2, 160, 640])
    """
    V = checks.confidence_args(V)
    if plain_eager(V):
        return SoftArgmaxOutput(*_Eager.apply(V, float(lambda_v))[:6])
    return SoftArgmaxOutput(*_op(V, float(lambda_v))[:6])
