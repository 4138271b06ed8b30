"""Pure-PyTorch reference of soft-argmax / expectation / confidence / entropy (SPEC §2.2).

With ``ℓ = logsumexp_d V_d`` and ``P_d = exp(V_d − ℓ)``: ``d̂ = Σ d·P_d``, ``v̂ = Σ V_d·P_d``,
``ĉ = σ(λ_v·v̂)``, ``ĥ = ℓ − v̂``, ``p̂`` = P at d̂ (linear between ⌊d̂⌋ and ⌈d̂⌉).

Everything is computed from ``Z = V − m`` with the pixel's maximum ``m``: ``s = Σ e^Z``,
``P = e^Z / s``, ``ℓ = m + log s``, ``v̂ = m + Σ Z·P``, ``ĥ = log s − Σ Z·P``. So a common offset
of the logits changes nothing but ``v̂`` and ``ℓ`` (which carry it), and the entropy never
subtracts two numbers of the logits' size.

Conventions (README, *Conventions*):

* ``V_d = −inf`` is a masked hypothesis: ``P_d = 0`` and it adds nothing (the limit of ``V·P``,
  not the ``−inf·0 = NaN`` of the literal product). A pixel whose every hypothesis is ``−inf``
  has no distribution: every output is NaN except ``ℓ = −inf``.
* A pixel with a ``+inf`` or NaN response (a float16 overflow, say) has no finite distribution:
  all six outputs are NaN (like ``torch.softmax``, whose output is NaN there), and so is its dV.
* Finite logits of any size, ``±3e38`` in one pixel included, give finite outputs.
"""

from __future__ import annotations

import torch

from fastsweep import checks
from fastsweep.types import SoftArgmaxOutput


def _shifted(X: torch.Tensor):
    """The pixel's maximum m ``(B, 1, H, W)`` (detached: a shift the outputs do not depend on),
    whether it is finite, ``Z = V − m``, ``E = e^Z`` and ``s = Σ E`` ``(B, 1, H, W)``."""
    m = X.amax(1, keepdim=True).detach()
    finite = torch.isfinite(m)  # −inf: all masked; +inf or NaN: no finite distribution
    Z = X - torch.where(finite, m, torch.zeros_like(m))
    E = torch.exp(Z)
    return m, finite, Z, E, E.sum(1, keepdim=True)


def probabilities(V: torch.Tensor) -> torch.Tensor:
    """``P_d = exp(V_d − ℓ)`` ``(B, D, H, W)`` (float32, float64 for float64 V), computed as
    ``e^{V−m}/Σ e^{V−m}``; NaN over a pixel without a finite distribution."""
    X = checks.confidence_args(V).to(checks.acc_dtype(V))
    _, finite, _, E, s = _shifted(X)
    return torch.where(finite, E / s, torch.full_like(E, float("nan")))


def prob_at(P: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """P ``(B, D, H, W)`` at the fractional index ``(B, H, W)``, linear between neighbours."""
    D = P.shape[1]
    d = torch.nan_to_num(index.detach(), nan=0.0).clamp(0, D - 1)
    i0 = torch.floor(d).long()
    i1 = (i0 + 1).clamp(max=D - 1)
    t = d - i0.to(d.dtype)
    p0 = P.gather(1, i0[:, None]).squeeze(1)
    p1 = P.gather(1, i1[:, None]).squeeze(1)
    p = (1 - t) * p0 + t * p1
    return torch.where(torch.isnan(index), index, p)


def two_sum_low(a: torch.Tensor, b: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """The rounding error of ``hi = a + b`` (Knuth's two-sum, exact in any binary float dtype):
    ``hi + lo`` equals ``a + b`` exactly. 0 where ``hi`` is not finite."""
    b_virtual = hi - a
    lo = (a - (hi - b_virtual)) + (b - b_virtual)
    return torch.where(torch.isfinite(hi), lo, torch.zeros_like(lo))


def softargmax_confidence_forward(V: torch.Tensor, lambda_v: float = 0.5):
    """The op's forward on the reference path: the six outputs of :func:`softargmax_confidence`
    and ``logsumexp_lo`` ``(B, H, W)``, the rounding error of ``logsumexp = m + log s`` (so that
    ``logsumexp + logsumexp_lo`` is ``m + log s`` exactly, to twice the dtype's precision).

    The backward needs ``V_k − ℓ`` and ``V_k − v̂`` to the precision of ``V_k − m``: the rounded
    ℓ and v̂ carry an error of ulp(|V|), which a common offset of 1e4 made 770 times the float32
    autograd's. From ``ℓ + ℓ_lo`` and the entropy (``v̂ = ℓ − ĥ``) the backward forms
    ``log P_k = (V_k − ℓ) − ℓ_lo`` and ``V_k − v̂ = log P_k + ĥ``, neither carrying the offset.
    Returns 7 tensors, float32 (float64 for float64 V), differentiable like the six outputs.
    """
    out, lse_lo = _outputs(V, lambda_v)
    return (*out, lse_lo)


def softargmax_confidence(V: torch.Tensor, lambda_v: float = 0.5) -> SoftArgmaxOutput:
    """Reference of :func:`fastsweep.softargmax_confidence`.

    Args:
        V: ``(B, D, H, W)`` matching responses (larger = better match), any float dtype.
        lambda_v: the confidence scale λ_v (paper: 0.5).

    Returns:
        :class:`~fastsweep.types.SoftArgmaxOutput` of ``(B, H, W)`` tensors, float32 (float64 for
        float64 V). Differentiable in V through plain ops, to any order (``prob_at_index`` and
        ``logsumexp`` are detached measures).
    """
    return _outputs(V, lambda_v)[0]


def _outputs(V: torch.Tensor, lambda_v: float):
    V = checks.confidence_args(V)
    X = V.to(checks.acc_dtype(V))
    D = X.shape[1]
    m, finite, Z, E, s = _shifted(X)
    P = E / s
    # e^Z = 0 (masked, or underflowed far below the maximum) adds exactly nothing: Z·P would be
    # −inf·0 = NaN for a masked hypothesis, or for −3e38 beside 3e38 (Z = −inf in float32)
    ZP = torch.where(E > 0, Z, torch.zeros_like(Z)) * P
    zrel = ZP.sum(1)
    log_s = torch.log(s[:, 0])
    m = m[:, 0]
    finite = finite[:, 0]
    nan = torch.full_like(log_s, float("nan"))
    lse = torch.where(finite, m + log_s, torch.where(m == float("-inf"), m, nan))
    lse_lo = two_sum_low(m, log_s.detach(), lse.detach())
    d = torch.arange(D, dtype=X.dtype, device=X.device).view(1, D, 1, 1)
    index = torch.where(finite, (d * P).sum(1), nan)
    expectation = torch.where(finite, m + zrel, nan)
    confidence = torch.sigmoid(lambda_v * expectation)
    entropy = torch.where(finite, log_s - zrel, nan)
    prob = prob_at(P.detach(), index.detach())
    return SoftArgmaxOutput(index, expectation, confidence, entropy, prob, lse.detach()), lse_lo


def softargmax_confidence_backward(V: torch.Tensor, index: torch.Tensor, entropy: torch.Tensor,
                                   confidence: torch.Tensor, logsumexp: torch.Tensor, logsumexp_lo: torch.Tensor,
                                   g_index, g_expectation, g_confidence, g_entropy, lambda_v: float) -> torch.Tensor:
    """SPEC §2.2 backward: ``∂L/∂V_k = P_k·[g_d(k − d̂) + g_v(1 + V_k − v̂) − g_h(V_k − v̂)]``
    with the confidence's share folded in, ``g_v += λ_v·ĉ(1−ĉ)·g_c``.

    Shift-invariant: ``log P_k = (V_k − ℓ) − ℓ_lo`` from the saved ℓ and its rounding error ℓ_lo
    (:func:`softargmax_confidence_forward`), ``V_k − v̂ = log P_k + ĥ`` from the saved entropy, so
    a common offset c of the logits costs nothing beyond the rounding of ``V_k − ℓ`` itself (the
    saved v̂ and ℓ alone are off by ulp(c): at c = 1e4 that was 770 times the float32 autograd's
    error). A pixel whose ℓ is −inf (all masked) or NaN gets NaN.

    V ``(B, D, H, W)``; saved d̂, ĥ, ĉ, ℓ, ℓ_lo and the incoming gradients ``(B, H, W)`` (a
    gradient may be None: that output took no part in the loss). Returns dV ``(B, D, H, W)`` in
    V's dtype.
    """
    X = V.to(checks.acc_dtype(V))
    D = X.shape[1]
    zero = torch.zeros_like(index, dtype=X.dtype)

    def dense(g):
        return zero if g is None else g.to(X.dtype)

    c = confidence.to(X.dtype)
    gd = dense(g_index)[:, None]
    gv = (dense(g_expectation) + lambda_v * c * (1 - c) * dense(g_confidence))[:, None]
    gh = dense(g_entropy)[:, None]
    log_p = (X - logsumexp[:, None].to(X.dtype)) - logsumexp_lo[:, None].to(X.dtype)
    P = torch.exp(log_p)
    k = torch.arange(D, dtype=X.dtype, device=X.device).view(1, D, 1, 1)
    # masked hypotheses: log P = −inf, and V_k − v̂ with it; P = 0 makes their dV 0 below
    dev = torch.where(P > 0, log_p, torch.zeros_like(log_p)) + entropy[:, None].to(X.dtype)
    dV = P * (gd * (k - index[:, None]) + gv * (1 + dev) - gh * dev)
    # masked hypotheses (P = 0) get exactly zero, not 0·inf
    dV = torch.where(P == 0, torch.zeros_like(dV), dV)
    return dV.to(V.dtype)
