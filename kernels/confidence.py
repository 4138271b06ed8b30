"""Triton kernels of SPEC §2.2: soft-argmax / expectation / confidence / entropy, fused.

Forward: one pass over ``V (B, D, H, W)``. A program owns a tile of pixels and walks the depth
axis in chunks of ``BLOCK_D`` rows, keeping the running max ``m``, ``s = Σ e^{V−m}``,
``Σ d·e^{V−m}`` and ``Σ (V−m)·e^{V−m}`` (rebased whenever ``m`` grows, as in flash attention).
Keeping v̂ relative to m gives the entropy as ``log s − Σ(V−m)e^{V−m}/s`` with no cancellation of
two large numbers. p̂ needs V at ⌊d̂⌋ and ⌈d̂⌉: two gathers per pixel after the pass, taken as
``exp((V − m) − log s)`` so that its error does not grow with |V|.

The forward also writes ``ℓ_lo``, the rounding error of ``ℓ = m + log s`` (two-sum, four
additions per pixel after the pass): ℓ alone is off by up to ulp(|V|)/2, which is ulp(c) for
logits with a common offset c.

Backward: one more pass, ``dV_k = P_k·[g_d(k − d̂) + g_v + (g_v − g_h)(V_k − v̂)]`` with
``log P_k = (V_k − ℓ) − ℓ_lo`` recomputed from the saved ℓ, ℓ_lo (P is never stored) and
``V_k − v̂ = log P_k + ĥ`` from the saved entropy: both are as exact as ``V_k − ℓ`` itself at
any offset (the saved ℓ and v̂ alone, each off by ulp(c), made dV's error at c = 1e4 770 times
the float32 autograd's). Differences are formed before any product, so the error is relative
to ``P_k·(V_k − v̂)``, not to ``|V|`` (a folded ``c + a·V_k`` lost 1e-3 at |V| = 1e4 and
overflowed to NaN at 3e38).

All offsets are int64 (volumes past 2³¹ elements index correctly). The batch is folded into the
grid's x axis (no 65535 limit). Conventions (reference/confidence.py): ``V = −inf`` is a masked
hypothesis (P = 0, contributes nothing, also as a prefix of any length); an all-``−inf`` pixel
yields NaN outputs (ℓ = −inf) and NaN dV; a ``+inf`` or NaN response makes the pixel's every
output and dV NaN; finite logits of any size, ``−3e38`` beside ``3e38`` included, stay finite.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from fastsweep import checks
from fastsweep.kernels.tuning import INTERPRET, Tuned


def _tiles(triples):
    return [{"BLOCK_P": bp, "BLOCK_D": bd, "num_warps": nw} for bp, bd, nw in triples]


# Candidates measured on an H100 (bench/tune_confidence.py, bench/RESULTS.md runs 5–6): many
# small programs (32–64 pixels × 64–128 hypotheses on 2 warps) balance the 132 SMs from batch 2
# up (1600 programs of 256 pixels left a 1.5-wave tail at batch 4: 80 % -> 87 % of copy); wide
# 512 × 16 / 256 × 32 tiles on 4 warps win at batch 1, where there are few pixels to spread.
_FWD_TILES = _tiles([(32, 128, 2), (64, 128, 4), (32, 64, 2), (64, 64, 2), (16, 128, 2), (256, 32, 4), (512, 16, 4),
                     (128, 32, 4)])
_BWD_TILES = _tiles([(256, 32, 4), (128, 32, 4), (32, 128, 2), (64, 64, 2), (64, 128, 4)])
# Small tiles under the interpreter make the awkward-shape tests cross several chunks and tiles.
_INTERPRET_TILE = {"BLOCK_P": 16, "BLOCK_D": 8}


@triton.jit
def _pixel_offsets(offs_p, W, s_h, s_w, FLAT: tl.constexpr):
    # FLAT: rows are contiguous in pixels (s_h == W·s_w), so one stride walks the whole image
    if FLAT:
        off = offs_p * s_w
    else:
        off = (offs_p // W) * s_h + (offs_p % W) * s_w
    return off


@triton.jit
def _pixel_tile(HW, BLOCK_P: tl.constexpr):
    # grid = (batch × pixel tiles,): the batch folded into x, whose limit is 2³¹ − 1 (y stops at
    # 65535); one division per program. int64 from here on so offsets never wrap past 2³¹
    pid = tl.program_id(0)
    n_tiles = tl.cdiv(HW, BLOCK_P)
    b = (pid // n_tiles).to(tl.int64)
    offs_p = (pid % n_tiles).to(tl.int64) * BLOCK_P + tl.arange(0, BLOCK_P).to(tl.int64)
    return b, offs_p, offs_p < HW


@triton.jit
def _softargmax_fwd_kernel(
    V,  # *fp16/bf16/fp32: responses (B, D, H, W), any strides
    IDX, EXP, CONF, ENT, PROB, LSE, LSE_LO,  # *fp32: (B, H, W) contiguous outputs
    D, HW, W,  # sizes
    s_b, s_d, s_h, s_w,  # V's strides (elements)
    lambda_v,  # confidence scale
    FLAT: tl.constexpr,
    BLOCK_P: tl.constexpr,
    BLOCK_D: tl.constexpr,
):
    b, offs_p, mask_p = _pixel_tile(HW, BLOCK_P)
    v_base = V + b * s_b + _pixel_offsets(offs_p, W, s_h, s_w, FLAT)

    m = tl.full([BLOCK_P], float("-inf"), tl.float32)
    s = tl.zeros([BLOCK_P], tl.float32)  # Σ e^{V−m}
    sd = tl.zeros([BLOCK_P], tl.float32)  # Σ d·e^{V−m}
    sv = tl.zeros([BLOCK_P], tl.float32)  # Σ (V−m)·e^{V−m}
    for d0 in range(0, D, BLOCK_D):
        offs_d = d0 + tl.arange(0, BLOCK_D)
        mask = (offs_d < D)[:, None] & mask_p[None, :]
        v = tl.load(v_base[None, :] + offs_d.to(tl.int64)[:, None] * s_d, mask=mask,
                    other=float("-inf")).to(tl.float32)
        m_new = tl.maximum(m, tl.max(v, 0))
        # while every hypothesis so far is −inf, m_new = −inf: shift by 0 so nothing is NaN, but
        # keep m = −inf, so that a masked prefix leaves no trace (a shift of 0 kept as the max
        # underflowed every later e^{V−m} for logits below −104)
        m_ref = tl.where(m_new == float("-inf"), 0.0, m_new)
        # m − m_ref is −inf after a masked prefix, and overflows to −inf on a jump from −3e38 to
        # 3e38; clamped, alpha is still 0 and alpha·(m − m_ref)·s is 0 instead of 0·inf = NaN
        dm = tl.maximum(m - m_ref, -1e30)
        alpha = tl.exp(dm)
        e = tl.exp(v - m_ref[None, :])
        rel = tl.where(e > 0, v - m_ref[None, :], 0.0)
        sv = alpha * (sv + dm * s) + tl.sum(rel * e, 0)
        s = alpha * s + tl.sum(e, 0)
        sd = alpha * sd + tl.sum(offs_d.to(tl.float32)[:, None] * e, 0)
        m = m_new

    index = sd / s
    vrel = sv / s
    expectation = m + vrel
    log_s = tl.log(s)
    lse = m + log_s
    # two-sum: lse + lse_lo = m + log_s exactly (0 where ℓ is ±inf or NaN: dV is NaN there anyway)
    b_virtual = lse - m
    lse_lo = (m - (lse - b_virtual)) + (log_s - b_virtual)
    lse_lo = tl.where((lse_lo == lse_lo) & (tl.abs(lse) < float("inf")), lse_lo, 0.0)
    entropy = log_s - vrel
    confidence = tl.sigmoid(lambda_v * expectation)

    # p̂: P at ⌊d̂⌋ and ⌈d̂⌉, linearly interpolated
    d = tl.where(index == index, index, 0.0)
    d = tl.minimum(tl.maximum(d, 0.0), D * 1.0 - 1.0)
    i0 = tl.floor(d)
    t = d - i0
    i0 = i0.to(tl.int64)
    i1 = tl.minimum(i0 + 1, D - 1)
    v0 = tl.load(v_base + i0 * s_d, mask=mask_p, other=0.0).to(tl.float32)
    v1 = tl.load(v_base + i1 * s_d, mask=mask_p, other=0.0).to(tl.float32)
    # V − m is exact-ish at any |V|; V − ℓ would carry ℓ's rounding, ulp(|V|)
    prob = (1.0 - t) * tl.exp((v0 - m) - log_s) + t * tl.exp((v1 - m) - log_s)
    prob = tl.where(index == index, prob, index)

    out = b * HW + offs_p
    tl.store(IDX + out, index, mask=mask_p)
    tl.store(EXP + out, expectation, mask=mask_p)
    tl.store(CONF + out, confidence, mask=mask_p)
    tl.store(ENT + out, entropy, mask=mask_p)
    tl.store(PROB + out, prob, mask=mask_p)
    tl.store(LSE + out, lse, mask=mask_p)
    tl.store(LSE_LO + out, lse_lo, mask=mask_p)


@triton.jit
def _softargmax_bwd_kernel(
    V,  # *fp16/bf16/fp32: responses (B, D, H, W), any strides
    DV,  # *V.dtype: gradient (B, D, H, W), own strides
    IDX, ENT, CONF, LSE, LSE_LO,  # *fp32: saved d̂, ĥ, ĉ, ℓ, ℓ_lo (B, H, W) contiguous
    GD, GV, GC, GH,  # *fp32: incoming g_d, g_v, g_c, g_h (B, H, W) contiguous; unread when HAS_* is off
    D, HW, W,
    s_b, s_d, s_h, s_w,
    t_b, t_d, t_h, t_w,  # DV's strides
    lambda_v,
    FLAT: tl.constexpr,
    FLAT_DV: tl.constexpr,
    HAS_GD: tl.constexpr,
    HAS_GV: tl.constexpr,
    HAS_GC: tl.constexpr,
    HAS_GH: tl.constexpr,
    BLOCK_P: tl.constexpr,
    BLOCK_D: tl.constexpr,
):
    b, offs_p, mask_p = _pixel_tile(HW, BLOCK_P)
    pix = b * HW + offs_p
    lse = tl.load(LSE + pix, mask=mask_p, other=0.0)
    lse_lo = tl.load(LSE_LO + pix, mask=mask_p, other=0.0)
    index = tl.zeros([BLOCK_P], tl.float32)
    ent = tl.zeros([BLOCK_P], tl.float32)
    if HAS_GD:  # d̂ only enters through g_d, ĥ only through g_v − g_h and g_v
        index = tl.load(IDX + pix, mask=mask_p, other=0.0)
    if HAS_GV or HAS_GC or HAS_GH:
        ent = tl.load(ENT + pix, mask=mask_p, other=0.0)
    gd = tl.zeros([BLOCK_P], tl.float32)
    gv = tl.zeros([BLOCK_P], tl.float32)
    gh = tl.zeros([BLOCK_P], tl.float32)
    if HAS_GD:
        gd = tl.load(GD + pix, mask=mask_p, other=0.0)
    if HAS_GV:
        gv = tl.load(GV + pix, mask=mask_p, other=0.0)
    if HAS_GC:
        # ĉ = σ(λ_v·v̂) enters only through v̂: g_v += λ_v·ĉ(1−ĉ)·g_c
        c = tl.load(CONF + pix, mask=mask_p, other=0.0)
        gv += lambda_v * c * (1.0 - c) * tl.load(GC + pix, mask=mask_p, other=0.0)
    if HAS_GH:
        gh = tl.load(GH + pix, mask=mask_p, other=0.0)
    a = gv - gh
    v_base = V + b * s_b + _pixel_offsets(offs_p, W, s_h, s_w, FLAT)
    g_base = DV + b * t_b + _pixel_offsets(offs_p, W, t_h, t_w, FLAT_DV)
    for d0 in range(0, D, BLOCK_D):
        offs_d = d0 + tl.arange(0, BLOCK_D)
        mask = (offs_d < D)[:, None] & mask_p[None, :]
        od = offs_d.to(tl.int64)[:, None]
        v = tl.load(v_base[None, :] + od * s_d, mask=mask, other=0.0).to(tl.float32)
        # V_k − ℓ is exact near the maximum (Sterbenz) and rounded to its own size elsewhere;
        # ℓ_lo then takes off ℓ's rounding: log P_k and V_k − v̂ = log P_k + ĥ carry no ulp(|V|)
        log_p = (v - lse[None, :]) - lse_lo[None, :]
        p = tl.exp(log_p)
        # differences first, then products: the error is relative to P_k·(V_k − v̂) and
        # P_k·(k − d̂), whatever |V| (no c + a·V_k cancelling two numbers of |V|'s size)
        w = gv[None, :] + a[None, :] * (log_p + ent[None, :])
        if HAS_GD:
            w += gd[None, :] * (offs_d.to(tl.float32)[:, None] - index[None, :])
        dv = p * w
        # masked or underflowed hypotheses: exactly 0, not 0·inf (V_k − v̂ = −inf for −3e38
        # beside 3e38); a pixel with ℓ = ±inf or NaN has p = NaN and keeps its NaN
        dv = tl.where(p == 0, 0.0, dv)
        tl.store(g_base[None, :] + od * t_d, dv.to(DV.dtype.element_ty), mask=mask)


_fwd = Tuned(_softargmax_fwd_kernel, _FWD_TILES, _INTERPRET_TILE)
_bwd = Tuned(_softargmax_bwd_kernel, _BWD_TILES, _INTERPRET_TILE)


_MAX_PROGRAMS = 2**31 - 1  # the grid's x axis


def _grid(HW: int, B: int):
    def grid(cfg):
        n = B * triton.cdiv(HW, cfg["BLOCK_P"])
        if n > _MAX_PROGRAMS:
            raise ValueError(f"V: batch {B} × {HW} pixels needs {n} programs of {cfg['BLOCK_P']} pixels, more than "
                             f"the grid's 2^31 − 1: split the batch")
        return (n,)
    return grid


def _flat(t: torch.Tensor) -> bool:
    return t.shape[2] == 1 or t.stride(2) == t.shape[3] * t.stride(3)


def _layout(t: torch.Tensor) -> str:
    # what the best tile depends on beyond the sizes: pixels contiguous (each chunk of BLOCK_D
    # rows is BLOCK_D coalesced row segments) or D innermost (channels-last: each pixel's
    # hypotheses are contiguous, a chunk is BLOCK_P short runs)
    if t.shape[1] > 1 and t.stride(1) == 1:
        return "d_inner"
    return "w_inner" if t.stride(3) == 1 or t.shape[3] == 1 else "strided"


def _check_kernel_input(V: torch.Tensor) -> None:
    checks.confidence_args(V)
    if V.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        raise TypeError(f"V: the Triton kernel takes float16/bfloat16/float32 (B, D, H, W), got {V.dtype}")
    if V.device.type != "cuda" and not INTERPRET:
        raise RuntimeError(f"V: on {V.device} the Triton kernel needs TRITON_INTERPRET=1 set before triton is "
                           "imported (or FASTSWEEP_BACKEND=reference)")


def softargmax_confidence_forward(V: torch.Tensor, lambda_v: float):
    """Launch the forward. V ``(B, D, H, W)`` fp16/bf16/fp32 -> seven ``(B, H, W)`` float32:
    index, expectation, confidence, entropy, prob_at_index, logsumexp, and logsumexp_lo (ℓ's
    rounding error, for the backward: ``logsumexp + logsumexp_lo = m + log s`` exactly).

    Traffic: reads V once (D·elem bytes per pixel, +2·elem for p̂'s gathers, mostly cache hits)
    and writes 7·4 bytes per pixel.
    """
    _check_kernel_input(V)
    B, D, H, W = V.shape
    HW = H * W
    outs = [torch.empty((B, H, W), dtype=torch.float32, device=V.device) for _ in range(7)]
    if B == 0 or HW == 0:
        return tuple(outs)
    args = (V, *outs, D, HW, W, *V.stride(), float(lambda_v))
    flags = {"FLAT": _flat(V)}
    _fwd((B, D, HW, V.dtype, _layout(V), *flags.values()), _grid(HW, B), args, flags)
    return tuple(outs)


def softargmax_confidence_backward(V, index, entropy, confidence, logsumexp, logsumexp_lo, g_index, g_expectation,
                                   g_confidence, g_entropy, lambda_v: float):
    """Launch the backward. V ``(B, D, H, W)``; saved d̂, ĥ, ĉ, ℓ, ℓ_lo (the forward's outputs)
    and the incoming gradients ``(B, H, W)`` (any of the four gradients may be None: skipped,
    not read) -> dV ``(B, D, H, W)`` in V's dtype. g_c is folded into g_v inside the kernel.

    Traffic: reads V once and writes dV once (2·D·elem bytes per pixel) plus 4·(2 + given
    gradients, + d̂ with g_d, + ĥ with g_v/g_c/g_h, + ĉ with g_c) bytes per pixel (9 maps, 36 B,
    with all four gradients).
    """
    _check_kernel_input(V)
    B, D, H, W = V.shape
    HW = H * W

    def per_pixel(name, t):
        if t is None:
            return None
        if t.shape != (B, H, W):
            raise ValueError(f"{name}: expected shape ({B}, {H}, {W}), got {tuple(t.shape)}")
        # checked in Python first: each no-op .to()/.contiguous() is an aten call, ~10 µs of host
        # time apiece on the H100 machine, eight maps per backward
        if t.dtype != torch.float32 or t.device != V.device or not t.is_contiguous():
            t = t.to(device=V.device, dtype=torch.float32).contiguous()
        return t

    saved = [per_pixel(n, t) for n, t in (("index", index), ("entropy", entropy), ("confidence", confidence),
                                          ("logsumexp", logsumexp), ("logsumexp_lo", logsumexp_lo))]
    if any(t is None for t in saved):
        raise ValueError("index, entropy, confidence, logsumexp, logsumexp_lo: the saved forward maps are required")
    grads = [per_pixel(n, t) for n, t in (("g_index", g_index), ("g_expectation", g_expectation),
                                          ("g_confidence", g_confidence), ("g_entropy", g_entropy))]
    dV = torch.empty_like(V)
    if dV.numel() == 0:
        return dV
    flags = {"FLAT": _flat(V), "FLAT_DV": _flat(dV)}
    flags.update({f"HAS_{k}": g is not None for k, g in zip(("GD", "GV", "GC", "GH"), grads)})
    # an absent gradient's pointer is never read: any float32 map stands in for it
    grads = [saved[0] if g is None else g for g in grads]
    args = (V, dV, *saved, *grads, D, HW, W, *V.stride(), *dV.stride(), float(lambda_v))
    _bwd((B, D, HW, V.dtype, _layout(V), _layout(dV), *flags.values()), _grid(HW, B), args, flags)
    return dV
