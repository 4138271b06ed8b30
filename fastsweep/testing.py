"""Helpers to check a kernel against its reference (used by the tests and the GPU check).

The tolerance rule (flash-attention's, DEVELOPERS.md), applied element by element: a kernel's
error against the float64 reference is at most about twice the error the reference itself makes
in the same dtype *at that element* (or at that pixel, see ``dims``), plus a few float32 units
relative to the element's own scale. A bound taken over the whole tensor lets one extreme pixel
(logits at 1e4, say) excuse any error at every ordinary pixel; this one does not.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

__all__ = ["max_err", "tolerance_check", "tolerance_report", "REL_FLOOR", "confidence_cases", "confidence_check",
           "masked_prefixes",
           "confidence_forward_reports", "confidence_dV_scale"]

# 32 float32 units of the element's scale: a float32 kernel's chunked online sums differ from the
# reference's reduction order by up to 13 units (measured under the interpreter, whose tl.sum adds
# the 128 rows of a BLOCK_D = 128 chunk one after another: d̂ at D = 272, logits at 1e8), while a
# 1e-4 relative error at one pixel exceeds the floor 26-fold (tests/test_testing.py).
REL_FLOOR = 32 * 2.0 ** -23


def _abs_err(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # equal values (±inf == ±inf included) are no error; inf where one is infinite and the other not
    return torch.where(a == b, torch.zeros_like(a), (a - b).abs())


def max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max |a − b| where b is not NaN (inf == inf counts as no error); inf if the NaN patterns differ."""
    a, b = a.detach().double(), b.detach().double()
    if not torch.equal(torch.isnan(a), torch.isnan(b)):
        return math.inf
    m = ~torch.isnan(b)
    if not m.any():
        return 0.0
    return float(_abs_err(a[m], b[m]).max())


def _reduce(t: torch.Tensor, dims: Optional[Sequence[int]]) -> torch.Tensor:
    if not dims or t.ndim == 0:
        return t
    return t.amax(dim=tuple(dims), keepdim=True).expand_as(t)


def tolerance_report(out, ref_same_dtype, ref64, *, dims: Optional[Sequence[int]] = None,
                     rel_floor: float = REL_FLOOR, floor: float = 1.0, scale=None) -> dict:
    """The numbers behind :func:`tolerance_check`, without raising.

    Returns ``{"ok", "nan_ok", "max_err", "worst_ratio", "worst_index", "worst_err", "worst_bound",
    "worst_ref_err"}``: ``worst_ratio`` is the largest ``err / bound`` (ok means <= 1).
    """
    a = out.detach().double()
    r = ref_same_dtype.detach().double().to(a.device)
    r64 = ref64.detach().double().to(a.device)
    if a.shape != r64.shape or r.shape != r64.shape:
        raise ValueError(f"shapes differ: out {tuple(a.shape)}, ref_same_dtype {tuple(r.shape)}, "
                         f"ref64 {tuple(r64.shape)}")
    nan64 = torch.isnan(r64)
    rep = {"nan_ok": torch.equal(torch.isnan(a), nan64), "nan_out": int(torch.isnan(a).sum()),
           "nan_ref": int(nan64.sum())}
    err = torch.where(nan64, torch.zeros_like(a), _abs_err(a, r64))
    err = torch.where(torch.isnan(err), torch.full_like(err, math.inf), err)  # NaN out where ref64 is not
    # the same-dtype reference's own error; where it is not finite (NaN, overflow) it excuses nothing
    e_ref = torch.where(nan64, torch.zeros_like(r), _abs_err(r, r64))
    e_ref = torch.where(torch.isfinite(e_ref), e_ref, torch.zeros_like(e_ref))
    mag = torch.where(torch.isfinite(r64), r64.abs(), torch.zeros_like(r64))
    if scale is None:
        scale = mag
    else:
        scale = scale.detach().double().to(a.device).expand_as(a)
        scale = torch.where(torch.isfinite(scale), scale, torch.zeros_like(scale))
    scale = _reduce(scale, dims).clamp(min=floor)
    bound = 2 * _reduce(e_ref, dims) + torch.finfo(out.dtype).eps * mag + rel_floor * scale
    ratio = err / bound
    rep["max_err"] = float(err.max()) if err.numel() else 0.0
    if ratio.numel():
        worst = int(torch.argmax(ratio))
        idx = tuple(int(i) for i in torch.unravel_index(torch.tensor(worst), ratio.shape))
        rep.update(worst_ratio=float(ratio.flatten()[worst]), worst_index=idx,
                   worst_err=float(err.flatten()[worst]), worst_bound=float(bound.flatten()[worst]),
                   worst_ref_err=float(e_ref.flatten()[worst]), worst_value=float(r64.flatten()[worst]),
                   worst_out=float(a.flatten()[worst]))
    else:
        rep["worst_ratio"] = 0.0
    rep["ok"] = rep["nan_ok"] and rep["worst_ratio"] <= 1.0
    return rep


def tolerance_check(name, out, ref_same_dtype, ref64, rel_floor: float = REL_FLOOR, *,
                    dims: Optional[Sequence[int]] = None, floor: float = 1.0, scale=None) -> float:
    """Assert the kernel's output is as close to the float64 reference as the rule allows.

    Element by element, with ``e_ref = |ref_same_dtype − ref64|`` and ``s = max(|ref64|, floor)``::

        |out − ref64| <= 2·e_ref + eps(out.dtype)·|ref64| + rel_floor·s

    twice the same-dtype reference's own error at that element, plus one unit in the last place
    of the output's dtype (float16/bfloat16 dV: two roundings of one float32 value may land on
    neighbouring values), plus ``rel_floor`` (32 float32 units) of the element's own scale.

    ``dims`` makes the rule per pixel instead: ``e_ref`` and ``s`` are the largest over those
    dimensions (e.g. ``dims=(1,)`` for dV ``(B, D, H, W)``: a pixel's D gradients share its
    reference error and scale, so a tiny ``P_k`` far from the peak is judged at the pixel's scale).
    ``floor`` is the smallest scale (1: these ops' outputs are O(1) quantities; pass 0 for a
    purely relative rule). ``scale`` (a tensor broadcastable to ``out``) replaces ``|ref64|`` as
    the element's scale where the output is made from larger magnitudes than its own, e.g. a
    gradient from saved float32 maps whose own rounding moves it (:func:`confidence_dV_scale`).

    NaN must appear exactly where ``ref64`` has NaN; ±inf equal to ``ref64`` is no error, ±inf
    elsewhere fails. Where the same-dtype reference is itself NaN or infinitely off, it excuses
    nothing. Returns the largest error.
    """
    rep = tolerance_report(out, ref_same_dtype, ref64, dims=dims, rel_floor=rel_floor, floor=floor, scale=scale)
    if not rep["nan_ok"]:
        raise AssertionError(f"{name}: NaN pattern differs from the reference "
                             f"({rep['nan_out']} vs {rep['nan_ref']} NaN)")
    if not rep["ok"]:
        raise AssertionError(f"{name}: error {rep['worst_err']:.3e} > bound {rep['worst_bound']:.3e} at "
                             f"{rep['worst_index']} (out {rep['worst_out']:.8g}, float64 reference "
                             f"{rep['worst_value']:.8g}, same-dtype reference's error {rep['worst_ref_err']:.3e})")
    return rep["max_err"]


# ---- softargmax_confidence: adversarial inputs and the kernel-vs-reference check ---------------
# Shared by tests/test_confidence.py (interpreter, small tiles forced) and bench/bench_confidence.py
# (the GPU check, every candidate tile forced), so that both run the same cases.

CONFIDENCE_NAMES = ("index", "expectation", "confidence", "entropy", "prob_at_index", "logsumexp")


def masked_prefixes(D: int, blocks: Sequence[int]) -> list[int]:
    """Masked-prefix lengths on both sides of every chunk boundary of every ``BLOCK_D``, plus
    1 and D − 1 (all but the last hypothesis masked)."""
    lengths = {1, D - 1}
    for bd in blocks:
        for edge in range(bd, D, bd):
            lengths.update((edge - 1, edge, edge + 1))
    return sorted(n for n in lengths if 0 < n < D)


def confidence_cases(D: int, blocks: Sequence[int], dtype=torch.float32, device="cpu", seed: int = 0) -> dict:
    """Adversarial responses, one ``(1, D, 1, n)`` volume per situation (a pixel per variant):

    * ``masked_prefix``: the first n hypotheses −inf, the rest below −104 (where e^V underflows
      against a shift of 0), n from :func:`masked_prefixes`;
    * ``extreme_jumps``: the maximum jumping between chunks from −big to +big and back, ±big
      alternating, one +big spike last (big = 0.9 × the dtype's largest finite value);
    * ``nonfinite``: a +inf response first / in the middle / last, +inf beside −inf, a NaN
      response, an all-masked pixel (outputs NaN, ℓ = −inf, by convention);
    * ``large``: ordinary logits plus offsets up to 1e8 (6e4 in float16), and one logit far
      above the rest.
    """
    g = torch.Generator().manual_seed(seed)
    big = 0.9 * torch.finfo(dtype).max
    inf = math.inf

    def randn(n):
        return torch.randn(D, n, generator=g, dtype=torch.float64)

    cases = {}
    pre = masked_prefixes(D, blocks)
    V = randn(len(pre)) - 120
    for j, n in enumerate(pre):
        V[:n, j] = -inf
    cases["masked_prefix"] = V
    cols = []
    half = D // 2
    for bd in sorted(set(blocks)):
        edge = min(bd, D - 1)
        c = randn(1)[:, 0]
        c[:edge], c[edge:] = -big, big  # the jump at a chunk boundary
        cols.append(c)
    c = randn(1)[:, 0]
    c[:half], c[half:] = big, -big
    cols.append(c)
    cols.append(torch.tensor([big if d % 2 else -big for d in range(D)], dtype=torch.float64))
    c = randn(1)[:, 0]
    c[-1] = big
    cols.append(c)
    c = randn(1)[:, 0]
    c[: D - 1] = -big
    cols.append(c)
    cases["extreme_jumps"] = torch.stack(cols, 1)
    V = randn(6)
    V[0, 0] = inf
    V[half, 1] = inf
    V[-1, 2] = inf
    V[0, 3], V[-1, 3] = -inf, inf
    V[half, 4] = math.nan
    V[:, 5] = -inf
    cases["nonfinite"] = V
    top = 6e4 if dtype == torch.float16 else 1e8
    offsets = [o for o in (0.0, 100.0, 1e4, 1e6, 1e8) if o < top] + [top]
    V = randn(len(offsets) + 1) * 3
    for j, o in enumerate(offsets):
        V[:, j] += o
    V[min(3, D - 1), -1] = min(1e4, top)  # one logit far above the rest (P ≈ 1 there)
    cases["large"] = V
    return {k: v.T.reshape(1, v.shape[1], D).permute(0, 2, 1)[:, :, None, :].to(dtype).to(device).contiguous()
            for k, v in cases.items()}


def confidence_forward_reports(out, V: torch.Tensor, lambda_v: float = 0.5) -> dict:
    """``{output name: tolerance_report}`` of the six forward outputs ``out`` (kernel's, or the
    public op's) against the float32 and float64 references of V.

    ``prob_at_index`` is judged as P at the output's own d̂: p̂ moves with d̂ at the slope
    ``P_⌈d̂⌉ − P_⌊d̂⌋`` (up to 1), which would charge d̂'s rounding, judged already, to p̂ as
    well (2.5 ulp of d̂ = 17.9 is 3.6e-6 of p̂ = 0.69, five times the reference's own error).
    """
    from fastsweep import reference
    from fastsweep.reference.confidence import prob_at

    ref = reference.softargmax_confidence(V, lambda_v)
    ref64 = reference.softargmax_confidence(V.double(), lambda_v)
    reps = {n: tolerance_report(a, r, r64) for n, a, r, r64 in zip(CONFIDENCE_NAMES, out, ref, ref64)}
    idx = out[0].detach()
    # P from torch.softmax, a peer of the reference's own
    reps["prob_at_index"] = tolerance_report(out[4], prob_at(torch.softmax(V.float(), 1), idx),
                                             prob_at(torch.softmax(V.double(), 1), idx.double()))
    return reps


def confidence_check(V: torch.Tensor, lambda_v: float = 0.5, seed: int = 0) -> dict:
    """The Triton kernels against the float32 and float64 references on one V ``(B, D, H, W)``:
    ``{output name: tolerance_report}`` for the six outputs and ``dV``.

    The backward is judged given one set of saved maps (the float64 reference's, rounded to
    float32) for all three, so that only its own arithmetic counts: with each forward's own ℓ, a
    1-ulp difference of ℓ at |V| = 1e4 is already a 1e-3 relative difference of every P_k.
    Run it under ``Tuned.forcing`` to check one tile.
    """
    from fastsweep import reference
    from fastsweep.kernels import confidence as K

    B, D, H, W = V.shape
    out = K.softargmax_confidence_forward(V, lambda_v)
    reps = confidence_forward_reports(out, V, lambda_v)
    ref64 = reference.softargmax_confidence(V.double(), lambda_v)
    gen = torch.Generator().manual_seed(seed)
    gs = [torch.randn(B, H, W, generator=gen).to(V.device) for _ in range(4)]
    saved = [t.float() for t in (ref64.index, ref64.expectation, ref64.confidence, ref64.logsumexp)]
    dV = K.softargmax_confidence_backward(V, *saved, *gs, lambda_v)
    d32 = reference.softargmax_confidence_backward(V, *saved, *gs, lambda_v)
    d64 = reference.softargmax_confidence_backward(V.double(), *[t.double() for t in saved],
                                                   *[g.double() for g in gs], lambda_v)
    reps["dV"] = tolerance_report(dV, d32, d64, dims=(1,))
    return reps


def confidence_dV_scale(V, out64, grads, lambda_v: float = 0.5) -> torch.Tensor:
    """The magnitudes dV ``(B, D, H, W)`` is made from, for judging a backward that runs on its
    own forward's float32 maps: one unit of rounding in the saved d̂, v̂, ĉ or ℓ moves
    ``dV_k = P_k·[g_d(k − d̂) + g_v + (g_v − g_h)(V_k − v̂)]`` by

        P_k·|g_d|·max(d̂, 1) + P_k·|g_v − g_h|·max(|v̂|, 1) + |dV_k|·max(|ℓ|, 1) + P_k·|∂g_v/∂ĉ|·|1 + V_k − v̂|

    units of float32. Use as ``tolerance_check(..., dims=(1,), scale=...)``. ``out64``: the
    float64 reference's outputs; ``grads``: g_d, g_v, g_c, g_h ``(B, H, W)`` (None: zero).
    """
    from fastsweep import reference

    X = V.double()
    P = torch.softmax(X, 1)
    z = torch.zeros_like(out64.index)
    gd, gv, gc, gh = (z if g is None else g.double()[:, None] for g in grads)
    gd, gv, gc, gh = (g if g.ndim == 4 else g[:, None] for g in (gd, gv, gc, gh))
    index, vhat, c, lse = (t.double()[:, None] for t in (out64.index, out64.expectation, out64.confidence,
                                                         out64.logsumexp))
    dev = torch.where(P > 0, X - vhat, torch.zeros_like(X))
    gv_eff = gv + lambda_v * c * (1 - c) * gc
    dV = reference.softargmax_confidence_backward(X, *(t[:, 0] for t in (index, vhat, c, lse)),
                                                  *[None if g is None else g.double() for g in grads], lambda_v)
    return (P * gd.abs() * index.abs().clamp(min=1) + P * (gv_eff - gh).abs() * vhat.abs().clamp(min=1)
            + dV.abs() * lse.abs().clamp(min=1) + P * (lambda_v * (1 - 2 * c) * gc).abs() * (1 + dev).abs())
