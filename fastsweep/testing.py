"""Helpers to check a kernel against its reference (used by the tests and the GPU check).

The tolerance rule (flash-attention's, STYLE.md), applied element by element and relative at
every magnitude: a kernel's error against the float64 reference is at most about twice the error
the reference itself makes in the same dtype *at that element*, plus a few float32 units of the
element's scale — its own size, or the size of what it is made from (``scale=``). A bound taken
over the whole tensor lets one extreme pixel (logits at 1e4, say) excuse any error at every
ordinary pixel, and an absolute allowance lets a 10 % error through at 3e-5; this one does neither.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import torch

__all__ = ["max_err", "outputs_check", "tolerance_check", "tolerance_report", "REL_FLOOR", "confidence_cases",
           "confidence_check", "masked_prefixes", "confidence_forward_reports", "confidence_scales",
           "confidence_dV_scale", "confidence_saved_maps", "parameter_gradient_scales", "gradients_check"]

# 32 float32 units of the element's scale: a float32 kernel's chunked online sums differ from the
# reference's reduction order by up to 13 units (measured under the interpreter, whose tl.sum adds
# the 128 rows of a BLOCK_D = 128 chunk one after another: d̂ at D = 272, logits at 1e8), while a
# 1e-4 relative error at one pixel exceeds the floor 26-fold (tests/test_testing.py).
REL_FLOOR = 32 * 2.0 ** -23

Dims = Union[int, Sequence[int], None]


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


def _normalise_dims(dims: Dims, ndim: int) -> tuple:
    """``dims`` as a tuple of non-negative dimensions of an ``ndim``-D tensor: an int or a
    sequence of ints, negative counting from the end (as ``torch.amax``)."""
    if dims is None:
        return ()
    seq = (dims,) if isinstance(dims, int) and not isinstance(dims, bool) else dims
    if isinstance(seq, (str, bytes)) or not isinstance(seq, Sequence) or any(
            isinstance(d, bool) or not isinstance(d, int) for d in seq):
        raise TypeError(f"dims: expected an int or a sequence of ints, got {dims!r}")
    out = []
    for d in seq:
        if not -ndim <= d < ndim:
            raise ValueError(f"dims: dimension {d} is out of range for a {ndim}-D tensor "
                             f"(expected {-ndim}..{ndim - 1})")
        out.append(d % ndim)
    return tuple(sorted(set(out)))


def tolerance_report(out, ref_same_dtype, ref64, *, scale=None, dims: Dims = None,
                     rel_floor: float = REL_FLOOR) -> dict:
    """The numbers behind :func:`tolerance_check`, without raising.

    Returns ``{"ok", "nan_ok", "max_err", "worst_ratio", "worst_index", "worst_err", "worst_bound",
    "worst_ref_err", ...}``: ``worst_ratio`` is the largest ``err / bound`` (ok means <= 1).
    """
    a = out.detach()
    if not a.is_floating_point():
        raise TypeError(f"out: expected a floating tensor, got {a.dtype}")
    finfo = torch.finfo(a.dtype)
    a = a.double()
    r = ref_same_dtype.detach().double().to(a.device)
    r64 = ref64.detach().double().to(a.device)
    if a.shape != r64.shape or r.shape != r64.shape:
        raise ValueError(f"shapes differ: out {tuple(a.shape)}, ref_same_dtype {tuple(r.shape)}, "
                         f"ref64 {tuple(r64.shape)}")
    dims = _normalise_dims(dims, a.ndim)
    nan64 = torch.isnan(r64)
    rep = {"nan_ok": torch.equal(torch.isnan(a), nan64), "nan_out": int(torch.isnan(a).sum()),
           "nan_ref": int(nan64.sum())}
    err = torch.where(nan64, torch.zeros_like(a), _abs_err(a, r64))
    err = torch.where(torch.isnan(err), torch.full_like(err, math.inf), err)  # NaN out where ref64 is not
    # the same-dtype reference's own error; where it is not finite (NaN, overflow) it excuses nothing
    e_ref = torch.where(nan64, torch.zeros_like(r), _abs_err(r, r64))
    e_ref = torch.where(torch.isfinite(e_ref), e_ref, torch.zeros_like(e_ref))
    mag = torch.where(torch.isfinite(r64), r64.abs(), torch.zeros_like(r64))
    s = mag
    if scale is not None:
        s = torch.as_tensor(scale, dtype=torch.float64, device=a.device).detach().abs().expand_as(a)
        s = torch.where(torch.isfinite(s), s, torch.zeros_like(s))
    if dims:  # the scale (never the reference's error) shared over dims
        s = s.amax(dim=dims, keepdim=True).expand_as(a)
    # below the dtype's smallest normal number values are held to a fixed spacing: that spacing
    # (eps·tiny) is the only absolute allowance, so an exact 0 passes and 0/0 never happens
    tiny = finfo.smallest_normal
    bound = (2 * e_ref + finfo.eps * mag.clamp(min=tiny) + rel_floor * torch.maximum(s, mag).clamp(min=tiny))
    ratio = torch.where(err == 0, torch.zeros_like(err), err / bound)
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


def tolerance_check(name, out, ref_same_dtype, ref64, rel_floor: float = REL_FLOOR, *, scale=None,
                    dims: Dims = None) -> float:
    """Assert the kernel's output is as close to the float64 reference as the rule allows.

    Element by element, with ``e_ref = |ref_same_dtype − ref64|``, ``s = max(|ref64|, |scale|)``
    and ``tiny`` the smallest normal number of ``out``'s dtype::

        |out − ref64| <= 2·e_ref + eps(out)·max(|ref64|, tiny) + rel_floor·max(s, tiny)

    twice the same-dtype reference's own error at that element, one unit in the last place of
    the output's dtype (float16/bfloat16 dV: two roundings of one float32 value may land on
    neighbouring values), plus ``rel_floor`` (32 float32 units) of the element's scale.

    Relative at every magnitude. A value that float64 computes as (nearly) 0 but float32 does
    not is a cancellation — terms that (nearly) cancel, each rounded to its own size — and no
    absolute floor is right for it: 1e-8 is exact for a difference of two numbers of 1e-9 and
    wrong by orders for one of two numbers of size 1. Its allowance comes from the size of what
    it is made from, passed as ``scale`` (a tensor broadcastable to ``out``, or a number: e.g.
    ``Σ w·|f|`` for an interpolation ``Σ w·f``, a gradient's ``Σ |terms|``), or from the
    same-dtype reference's own error where the reference cancels the same way. The one absolute
    allowance is the dtype's own: below its smallest normal number (1.2e-38 in float32, 6.1e-5
    in float16) a dtype holds values to a fixed spacing, ``eps·tiny``. So an exact 0 passes and
    any error at a 0 is judged against ``scale`` alone.

    ``dims`` (an int or a sequence of ints) shares the *scale* over those dimensions — for an
    output whose every element is made from the whole group, e.g. the components of a
    normalised vector, each rounded to the vector's norm. The reference's error is never shared:
    one element's rounding excuses no other. dV of softargmax_confidence needs no ``dims``: its
    per-element scale is :func:`confidence_dV_scale`.

    NaN must appear exactly where ``ref64`` has NaN; ±inf equal to ``ref64`` is no error, ±inf
    elsewhere fails. Where the same-dtype reference is itself NaN or infinitely off, it excuses
    nothing. Returns the largest error.
    """
    rep = tolerance_report(out, ref_same_dtype, ref64, dims=dims, rel_floor=rel_floor, scale=scale)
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


def confidence_scales(V: torch.Tensor, lambda_v: float = 0.5) -> dict:
    """The magnitudes softargmax_confidence's outputs are made from, float64 ``(B, H, W)`` per
    pixel (in float32 units: :func:`tolerance_check` multiplies by ``rel_floor``), keyed by output
    name, plus ``"log_s"``, the float64 ``"P"``, ``"z"`` = V − m and ``"dev"`` = V − v̂ (both 0
    where P = 0) ``(B, D, H, W)`` and the float64 reference's ``"out"``.

    A float32 computation from V must round each shifted logit ``z_d = V_d − m`` (to ``|z_d|``)
    and each ``e^{z_d}`` (to itself): P_d is known to ``r_d = |z_d| + 1`` units. Each output's
    scale is its first-order response to those roundings, ``Σ_d |∂o/∂V_d|·r_d``, plus the
    size of the terms it sums:

    * ``log s`` (s = Σ e^z >= 1, rounded to s): ``1 + Σ P_d·r_d``;
    * d̂ = Σ d·P_d: ``d̂ + Σ P_d·|d − d̂|·r_d``;
    * v̂ = m + Σ z_d·P_d: ``|m| + Σ P_d·|z_d| + Σ P_d·|1 + V_d − v̂|·r_d`` (the one output, with ℓ,
      that carries the logits' offset);
    * ĉ = σ(λ·v̂): ``ĉ + λ·ĉ(1 − ĉ)·scale(v̂)``;
    * ĥ = log s − Σ z_d·P_d: ``scale(log s) + Σ P_d·|z_d| + Σ P_d·|V_d − v̂|·r_d`` — no
      cancellation (both terms >= 0), but log s is known to one unit of 1 only (s >= 1 is
      rounded to its size: at a peaked pixel s = 1 + 1e-10 is 1), whatever ĥ's own size;
    * ℓ = m + log s: ``|ℓ| + |m| + scale(log s)``;
    * p̂ = P at d̂, P_i = e^{z_i}/s: ``P_i·(r_i + scale(log s))`` interpolated at the float64 d̂,
      plus the slope ``|P_⌈d̂⌉ − P_⌊d̂⌋|·scale(d̂)``: a p̂ taken at a float32 d̂ moves with it
      (:func:`confidence_forward_reports` judges p̂ at the output's own d̂, without the slope).
    """
    from fastsweep import reference

    X = V.detach().double()
    out = reference.softargmax_confidence(X, lambda_v)
    P = reference.confidence.probabilities(X)
    live = P > 0  # false where masked, underflowed, or the pixel has no distribution (NaN)
    m = X.amax(1)
    z = torch.where(live, X - m[:, None], torch.zeros_like(X))
    Pl = torch.where(live, P, torch.zeros_like(P))
    r = z.abs() + 1
    D = X.shape[1]
    d = torch.arange(D, dtype=X.dtype, device=X.device).view(1, D, 1, 1)
    dev = torch.where(live, X - out.expectation[:, None], torch.zeros_like(X))
    vz = (Pl * z.abs()).sum(1)
    sc = {"log_s": 1 + (Pl * r).sum(1)}
    sc["index"] = out.index.abs() + (Pl * (d - out.index[:, None]).abs() * r).sum(1)
    sc["expectation"] = m.abs() + vz + (Pl * (1 + dev).abs() * r).sum(1)
    c = out.confidence
    sc["confidence"] = c + lambda_v * c * (1 - c) * sc["expectation"]
    sc["entropy"] = sc["log_s"] + vz + (Pl * dev.abs() * r).sum(1)
    sc["logsumexp"] = out.logsumexp.abs() + m.abs() + sc["log_s"]
    sc["prob_at_index"] = (_prob_scale(Pl, z, sc["log_s"], out.index)
                           + _prob_slope(Pl, out.index) * sc["index"])
    sc = {k: torch.where(torch.isfinite(v), v, torch.zeros_like(v)) for k, v in sc.items()}
    sc.update(P=Pl, z=z, dev=dev, out=out)
    return sc


def _prob_scale(P, z, log_s_scale, index):
    """P_i's magnitudes ``P_i·(|z_i| + 1 + scale(log s))`` ``(B, D, H, W)``, interpolated at
    ``index`` ``(B, H, W)`` as p̂ is."""
    from fastsweep.reference.confidence import prob_at

    return prob_at(P * (z.abs() + 1 + log_s_scale[:, None]), index)


def _prob_slope(P, index):
    """|P_⌈d̂⌉ − P_⌊d̂⌋| ``(B, H, W)``: how far p̂ moves per unit of d̂."""
    from fastsweep.reference.confidence import prob_at

    i0 = torch.floor(torch.nan_to_num(index, nan=0.0).clamp(0, P.shape[1] - 1))
    return (prob_at(P, (i0 + 1).clamp(max=P.shape[1] - 1)) - prob_at(P, i0)).abs()


def confidence_forward_reports(out, V: torch.Tensor, lambda_v: float = 0.5) -> dict:
    """``{output name: tolerance_report}`` of the six forward outputs ``out`` (kernel's, or the
    public op's; a seventh, ℓ_lo, is ignored) against the float32 and float64 references of V,
    each at its scale (:func:`confidence_scales`).

    ``prob_at_index`` is judged as P at the output's own d̂: p̂ moves with d̂ at the slope
    ``P_⌈d̂⌉ − P_⌊d̂⌋`` (up to 1), which would charge d̂'s rounding, judged already, to p̂ as
    well (2.5 ulp of d̂ = 17.9 is 3.6e-6 of p̂ = 0.69, five times the reference's own error). Its
    scale is that of P_i = e^{z_i}/s interpolated: ``P_i·(|z_i| + 1 + scale(log s))``.
    """
    from fastsweep import reference
    from fastsweep.reference.confidence import prob_at

    ref = reference.softargmax_confidence(V, lambda_v)
    sc = confidence_scales(V, lambda_v)
    ref64 = sc["out"]
    reps = {n: tolerance_report(a, r, r64, scale=sc.get(n)) for n, a, r, r64 in zip(CONFIDENCE_NAMES, out, ref, ref64)}
    idx = out[0].detach()
    # P from torch.softmax, a peer of the reference's own
    reps["prob_at_index"] = tolerance_report(out[4], prob_at(torch.softmax(V.float(), 1), idx),
                                             prob_at(torch.softmax(V.double(), 1), idx.double()),
                                             scale=_prob_scale(sc["P"], sc["z"], sc["log_s"], idx.double()))
    return reps


def confidence_saved_maps(out) -> list:
    """The backward's saved maps d̂, ĥ, ĉ, ℓ, ℓ_lo from the outputs of a forward (the op's seven,
    or a :class:`SoftArgmaxOutput`, whose ℓ is taken as exact: ℓ_lo = 0)."""
    lse_lo = out[6] if len(out) > 6 else torch.zeros_like(out[5])
    return [out[0], out[3], out[2], out[5], lse_lo]


def confidence_check(V: torch.Tensor, lambda_v: float = 0.5, seed: int = 0) -> dict:
    """The Triton kernels against the float32 and float64 references on one V ``(B, D, H, W)``:
    ``{output name: tolerance_report}`` for the six outputs and ``dV``.

    The backward is judged given one set of saved maps (the float64 reference's, rounded to
    float32, ℓ as the pair ℓ + ℓ_lo) for all three, so that only its own arithmetic counts: with
    each forward's own maps, a 1-ulp difference of ℓ at |V| = 1e4 is already a 1e-3 relative
    difference of every P_k. Judged per element at :func:`confidence_dV_scale` (given_maps).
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
    lse_hi = ref64.logsumexp.float()
    lse_lo = torch.where(torch.isfinite(lse_hi), ref64.logsumexp - lse_hi.double(), 0.0).float()
    saved = [ref64.index.float(), ref64.entropy.float(), ref64.confidence.float(), lse_hi, lse_lo]
    dV = K.softargmax_confidence_backward(V, *saved, *gs, lambda_v)
    d32 = reference.softargmax_confidence_backward(V, *saved, *gs, lambda_v)
    d64 = reference.softargmax_confidence_backward(V.double(), *[t.double() for t in saved],
                                                   *[g.double() for g in gs], lambda_v)
    reps["dV"] = tolerance_report(dV, d32, d64, scale=confidence_dV_scale(V, gs, lambda_v, given_maps=True))
    return reps


def confidence_dV_scale(V, grads, lambda_v: float = 0.5, given_maps: bool = False) -> torch.Tensor:
    """The magnitudes ``dV_k = P_k·w_k``, ``w_k = g_d(k − d̂) + g_v + a·(V_k − v̂)``, is made
    from, per element ``(B, D, H, W)`` float64 (``a = g_v − g_h``, g_c folded into g_v as
    ``λ·ĉ(1−ĉ)·g_c``). Every term carries its own P_k: a hypothesis far below the peak is judged
    at its own size, not at its pixel's largest gradient.

    The backward's own arithmetic (the saved maps taken as exact): ``log P_k`` rounded to
    ``|log P_k|`` and e^{log P_k} to itself, each sum and product to its operands::

        P_k·[|g_d|·(k + d̂) + (|g_v| + |λĉ(1−ĉ)g_c| + |g_h|)·(1 + |V_k − v̂| + |log P_k|)]
        + |dV_k|·(|log P_k| + 1)

    and, unless ``given_maps`` (a backward run on its own forward's float32 maps), each map's
    rounding (:func:`confidence_scales`) times dV_k's response to it::

        + P_k·[|g_d|·scale(d̂) + |a|·scale(ĥ) + |λ(1−2ĉ)g_c|·|1 + V_k − v̂|·scale(ĉ)]
        + |dV_k|·scale(log s)

    (ℓ enters as ℓ + ℓ_lo, known to log s's rounding; the offset m is exact.) Use as
    ``tolerance_check(..., scale=...)``; ``grads``: g_d, g_v, g_c, g_h ``(B, H, W)`` (None: zero).
    """
    sc = confidence_scales(V, lambda_v)
    out64, P = sc["out"], sc["P"]
    zero = torch.zeros_like(out64.index)
    gd, gv, gc, gh = ((zero if g is None else g.detach().double().to(zero.device))[:, None] for g in grads)
    index, c = out64.index[:, None], out64.confidence[:, None]
    D = P.shape[1]
    k = torch.arange(D, dtype=P.dtype, device=P.device).view(1, D, 1, 1)
    live = P > 0
    log_p = torch.where(live, torch.log(torch.where(live, P, torch.ones_like(P))), torch.zeros_like(P)).abs()
    dev = sc["dev"]  # V_k − v̂, 0 where P_k = 0
    fold = lambda_v * c * (1 - c) * gc
    gv_eff = gv + fold
    a = gv_eff - gh
    w = gd * (k - index) + gv_eff + a * dev
    dV = P * w
    s = (P * (gd.abs() * (k + index) + (gv.abs() + fold.abs() + gh.abs()) * (1 + dev.abs() + log_p))
         + dV.abs() * (log_p + 1))
    if not given_maps:
        sm = {n: sc[n][:, None] for n in ("index", "entropy", "confidence", "log_s")}
        s = s + (P * (gd.abs() * sm["index"] + a.abs() * sm["entropy"]
                      + (lambda_v * (1 - 2 * c) * gc).abs() * (1 + dev).abs() * sm["confidence"])
                 + dV.abs() * sm["log_s"])
    return torch.where(torch.isfinite(s), s, torch.zeros_like(s))


def parameter_gradient_scales(model: torch.nn.Module, loss_of_model) -> tuple[list, list]:
    """Each parameter's gradient and the size of what it is summed from, in one backward.

    A parameter's gradient is a sum over every pixel (and batch row) of products of a layer's
    input and its output's gradient; where the terms cancel — a BatchNorm weight, a bias before
    training-mode BatchNorm — the result is far smaller than its terms, and its rounding error
    relative to the result says nothing about the arithmetic (it moved 30-fold between inputs 1e-3
    apart, and more between CPUs). The tolerance rule's scale for such a sum is Σ|terms|: here, for
    every module holding parameters, the gradient of ``Σ |g| · module(|x|, ...)`` (x its first
    input, the others as it was called with them; g its output's gradient; the modules are linear
    in their parameters for a fixed input) and, for a
    BatchNorm, ``Σ |g|·|x̂|`` and ``Σ |g|`` (x̂ normalised as its forward normalises: the batch's
    statistics in training mode, the running ones in eval mode).

    Args:
        model: the network, best in float64 (the scales are then exact sums).
        loss_of_model: ``model -> scalar loss``, running the model's forward once.

    Returns:
        ``(grads, scales)``: lists in ``model.parameters()`` order, each tensor of its parameter's
        shape and dtype; a module called more than once adds its calls' terms.
    """
    calls = []

    def record(module, inputs, kwargs, output):
        rec = {"module": module, "x": inputs[0].detach(), "rest": (inputs[1:], kwargs)}
        calls.append(rec)
        output.register_hook(lambda g: rec.__setitem__("g", g.detach()))

    holders = [m for m in model.modules() if any(True for _ in m.parameters(recurse=False))]
    hooks = [m.register_forward_hook(record, with_kwargs=True) for m in holders]
    try:
        params = list(model.parameters())
        grads = torch.autograd.grad(loss_of_model(model), params)
    finally:
        for h in hooks:
            h.remove()
    terms = {}
    for rec in calls:
        m, x, g, (args, kwargs) = rec["module"], rec["x"], rec["g"].abs(), rec["rest"]
        own = dict(m.named_parameters(recurse=False))
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            dims = [0, *range(2, x.dim())]
            if m.training or m.running_mean is None:
                mean, var = x.mean(dims, keepdim=True), x.var(dims, unbiased=False, keepdim=True)
            else:
                shape = [1, -1] + [1] * (x.dim() - 2)
                mean, var = m.running_mean.view(shape), m.running_var.view(shape)
            x_hat = ((x - mean) / torch.sqrt(var + m.eps)).abs()
            parts = {"weight": (g * x_hat).sum(dims), "bias": g.sum(dims)}
        else:
            with torch.enable_grad():
                total = (m(x.abs(), *args, **kwargs) * g).sum()
                parts = dict(zip(own, torch.autograd.grad(total, list(own.values()), allow_unused=True)))
        for name, t in parts.items():
            if t is not None and name in own:
                key = id(own[name])
                terms[key] = terms.get(key, 0) + t.detach()
    scales = [terms.get(id(p), torch.zeros_like(p)) for p in params]
    return list(grads), scales


def gradients_check(names, grads, grads_same_dtype, grads64, scales, factor: float = 2.0) -> float:
    """The tolerance rule for a network's parameter gradients: every tensor's error against the
    float64 run, relative to Σ|terms| of its gradient (:func:`parameter_gradient_scales`), is at
    most ``factor`` times the worst such error the same-dtype reference run makes over the whole
    network. Per tensor and against the network's worst because a tensor's own reference error
    can be accidentally tiny (its rounding errors cancel), which would make a per-tensor ratio
    meaningless; relative to the terms the worst is stable (0.98-1.02x between two float32 paths
    over eight inputs, tests/test_nn.py).

    Args:
        names: one name per parameter (the messages).
        grads, grads_same_dtype, grads64: the gradients under test, of the reference in the same
            dtype, of the float64 reference; sequences of tensors in ``names`` order.
        scales: Σ|terms| per parameter (from the float64 run).

    Returns:
        The reference's worst relative error (the bound is ``factor`` times it).
    """
    norms = [float(t.double().norm()) for t in scales]
    for name, n in zip(names, norms):
        if not n > 0:
            raise AssertionError(f"gradient of {name}: no terms (scale {n})")
    ref_worst = max(float((r.double() - r64.double()).norm()) / n for r, r64, n in zip(grads_same_dtype, grads64, norms))
    for name, a, r64, n in zip(names, grads, grads64, norms):
        err = float((a.double() - r64.double()).norm()) / n
        if not err <= factor * ref_worst:
            raise AssertionError(f"gradient of {name}: {err:.2e} of its terms > {factor:g} x {ref_worst:.2e} "
                                 f"(the reference's worst in the same dtype)")
    return ref_worst


def outputs_check(name, out, out_same_dtype, out64, factor: float = 2.0) -> float:
    """The tolerance rule for a whole network's outputs computed two ways in one dtype (the fused
    and reference paths, a compiled graph and eager): the tensor's worst error against the
    float64 run is at most ``factor`` times the same-dtype reference run's worst, plus one unit
    in the last place of that element's own value (its storage rounding). Per tensor, as
    :func:`gradients_check`, because an output is carried through thirty layers whose sums the
    two paths order otherwise: at one element the reference's own error can be accidentally tiny
    (a pixel whose expectation is 4e-4 was off by 3e-9 in one path and 1.5e-7 in the other, while
    both paths' worst errors over the map were 5.4e-6 and 5.9e-6), so a per-element bound
    (:func:`tolerance_check`, the op tests' rule) would judge the rounding's luck. Absolute,
    since these outputs are positions (index, expectation), probabilities, entropies and unit
    vectors whose errors come from the cost volume's, not from their own size. NaN must be where
    the float64 run has it, and an infinite value equal to it. (The rule bounds each tensor's
    worst error, not where it lies: the ops' own tests bound each element.)

    Returns:
        The reference's worst error (the bound is ``factor`` times it plus each element's ulp).
    """
    a, r, r64 = (t.detach().double() for t in (out, out_same_dtype, out64))
    nan, inf, fin = r64.isnan(), r64.isinf(), r64.isfinite()
    for t, what in ((a, "output"), (r, "same-dtype reference")):
        if not torch.equal(t.isnan(), nan):
            raise AssertionError(f"{name}: NaN pattern of the {what} differs from the float64 run")
        if not torch.equal(t[inf], r64[inf]):
            raise AssertionError(f"{name}: the {what} differs from the float64 run where that is infinite")
    if not fin.any():
        return 0.0
    ref_worst = float((r - r64)[fin].abs().max())
    # the error past each element's own storage rounding, against the reference's worst
    excess = float(((a - r64).abs() - torch.finfo(out.dtype).eps * r64.abs())[fin].max())
    if not excess <= factor * ref_worst:
        raise AssertionError(f"{name}: worst error past one ulp {excess:.3e} > {factor:g} x {ref_worst:.3e} (the "
                             f"same-dtype reference's worst)")
    return ref_worst
