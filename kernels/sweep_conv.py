"""Triton kernels of the fused sweep + transfer convolution (issue 19): OmniMVS's full-resolution
spherical sweep and its learned 3×3 stride-2 convolution in one pass, without the
full-resolution volume ``(B, K·C, D, H, W)`` ever existing.

An *output point* is (camera k, sphere i, output pixel y·W2 + x), ``(H2, W2) = (⌈H/2⌉, ⌈W/2⌉)``.
Its nine *samples* (tap t = 3·(dy + 1) + dx + 1) are the full-resolution points
``(2y + dy, 2x + dx)``, dy, dx ∈ {−1, 0, 1}: rows outside read zero, columns wrap around the seam
when ``WRAP`` and read zero otherwise. Each sample is taken exactly as ``kernels/sweep.py`` takes
a point, through its helpers: the same coordinates (the grid, or the rig projected in float64 in
the kernel), the same four bilinear taps summed in the same order.

Forward: a program owns BLOCK_P output pixels of one camera, BLOCK_B batches (rows of the tile:
the coordinates are computed once per pixel and shared by the batches) and a chunk of BLOCK_D
spheres. Per sphere and tap it gathers the ``(BLOCK_B·BLOCK_P, C)`` samples and meets them with
the weight's ``(C, C_out)`` slice: ``tl.dot`` when C ≥ 16 and C_out ≥ 16, an FMA loop over the
channels below that. Float32 accumulation; the samples are rounded to the features' dtype first,
as the two-step path's volume is, and the weight is taken in the features' dtype, as
``conv2d`` / autocast take it (so float16/bfloat16 dots run on the tensor cores and float32 ones
in IEEE float32).

Backward:

* ``dW``, ``dB``: the forward's traversal with the samples met by the incoming gradient:
  per-program partial sums ``(9, C_out, C)`` and ``(C_out,)`` into a small buffer, then one
  ``torch.sum`` over the programs: no atomics on the weight, the same bits run to run.
* ``dF``, fast (``atomic``): the full-resolution points' traversal of the sweep's atomic backward.
  A point's gradient ``dS`` (C values) is the transposed convolution of the ≤ 4 output points
  that read it, ``Σ_t W_tᵀ g(t)``; it is scattered to the point's four taps with the sweep's
  run-length atomics (:func:`fastsweep.kernels.sweep.run_add_taps`).
* ``dF``, deterministic (``gather``, under ``torch.use_deterministic_algorithms(True)``): the
  sweep's inverse map over the full-resolution points (the same cache, keyed by the contents).
  Per feature pixel, each ``(point, tap)`` entry adds its bilinear weight times the gradients of
  the output points reading the point into ``Z (BLOCK_J, 16 taps, BLOCK_O)`` in the map's fixed
  order; one ``tl.dot`` with the weight per pixel block turns ``Z`` into ``dF``. Written once.

Nothing full-resolution is saved for the backward: the samples are gathered again. All offsets
are int64 (volumes past 2³¹ elements index correctly).
"""

from __future__ import annotations

import contextlib

import torch
import triton
import triton.language as tl

from fastsweep import checks
from fastsweep.kernels import sweep as sk
from fastsweep.kernels.sweep import (coords, map_entry, point_taps, point_tile, run_add_taps, run_flush,
                                     run_slots, sphere_q)
from fastsweep.kernels.tuning import INTERPRET, Tuned

#: the dF backward outside deterministic mode: "atomic" or "gather" (the GPU check times both)
FAST_BACKWARD = "atomic"
#: programs of the dW / dB pass (its partial-sum buffer holds 9·C_out·C float32 per program)
DW_PROGRAMS = 1024


# ---- where the samples are ---------------------------------------------------------------------


@triton.jit
def _sample_pixel(y, x, dy, dx, H, W, WRAP: tl.constexpr):
    # full-resolution pixel Y·W + X of output (y, x)'s tap (dy, dx), clamped into the map, and
    # whether it is inside (rows never wrap; columns wrap when WRAP)
    Y = 2 * y + dy
    X = 2 * x + dx
    ok = (Y >= 0) & (Y < H)
    if WRAP:
        X = tl.where(X < 0, X + W, tl.where(X >= W, X - W, X))
    else:
        ok = ok & (X >= 0) & (X < W)
    Y = tl.minimum(tl.maximum(Y, 0), H - 1)
    X = tl.minimum(tl.maximum(X, 0), W - 1)
    return Y * W + X, ok


@triton.jit
def _reader(Y, X, dy, dx, H2, W2, W, WRAP: tl.constexpr):
    # the output point (y, x) whose tap (dy, dx) is full-resolution pixel (Y, X): 2y + dy = Y and
    # 2x + dx = X, or ≡ X mod W when wrapping (then the tap left of column 0 is column W − 1 and,
    # for odd W, the one right of the last output column is column 0); at most one per tap
    dx = dx + tl.zeros_like(X)  # dy, dx: tap constants or (1, 16) tap slots
    m = Y - dy
    n = X - dx
    if WRAP:
        n = tl.where((dx == -1) & (X == W - 1), 0, tl.where((dx == 1) & (X == 0), W - 1, n))
    ok = (m >= 0) & (m % 2 == 0) & (m < 2 * H2) & (n >= 0) & (n % 2 == 0) & (n < 2 * W2)
    y = tl.minimum(tl.maximum(m, 0) // 2, H2 - 1)
    x = tl.minimum(tl.maximum(n, 0) // 2, W2 - 1)
    return y, x, ok


@triton.jit
def _gather3(F, brow, mb, crow, mc, off, m, wgt):
    # one tap of a (batch rows × points × channels) tile, weighted, float32
    f = tl.load(F + brow[:, None, None] + off[None, :, None] + crow[None, None, :],
                mask=mb[:, None, None] & m[None, :, None] & mc[None, None, :], other=0.0)
    return f.to(tl.float32) * wgt[None, :, None]


@triton.jit
def _sample_taps(GRID, CAM, Q, RAYS, kg, N, i, HW, y, x, mask_p, dy, dx, H, W, h, w,
                 s_h, s_w, WRAP: tl.constexpr, RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr):
    """The four taps (feature offsets, inside flags, weights) of tap (dy, dx) of the output points
    (y, x) on sphere i: computed once, gathered for every batch row and channel block."""
    pix, ok = _sample_pixel(y, x, dy, dx, H, W, WRAP)
    ok = ok & mask_p
    o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11 = point_taps(
        GRID, CAM, Q, RAYS, (kg * N + i) * HW + pix, i, pix, ok, h, w, s_h, s_w, RIG, COORD64, NCOEF)
    # in mode (b) a masked point still projects (its ray reads as the axis): its taps go too
    return o00, o01, o10, o11, m00 & ok, m01 & ok, m10 & ok, m11 & ok, w00, w01, w10, w11


@triton.jit
def _samples(F, brow, mb, crow, mc, o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11):
    """``(BLOCK_B, BLOCK_P, BLOCK_C)`` samples, float32 holding values of the features' dtype
    (the two-step volume's), the four taps summed in the sweep kernel's order."""
    a = _gather3(F, brow, mb, crow, mc, o00, m00, w00)
    a += _gather3(F, brow, mb, crow, mc, o01, m01, w01)
    a += _gather3(F, brow, mb, crow, mc, o10, m10, w10)
    a += _gather3(F, brow, mb, crow, mc, o11, m11, w11)
    return _rounded(a, F.dtype.element_ty)


if INTERPRET:
    @triton.jit
    def _rounded(x, DT: tl.constexpr):
        # the interpreter casts float32 to bfloat16 by truncation; the GPU (and torch) round to
        # nearest even, which is done here by hand so that the tests see the GPU's values
        if DT == tl.bfloat16:
            bits = x.to(tl.uint32, bitcast=True)
            bits = (bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000
            return bits.to(tl.float32, bitcast=True)
        return x.to(DT).to(tl.float32)
else:
    @triton.jit
    def _rounded(x, DT: tl.constexpr):
        return x.to(DT).to(tl.float32)


@triton.jit
def _rows(bb, BPG, BLOCK_B: tl.constexpr, BLOCK_P: tl.constexpr):
    # tile rows r = local batch · BLOCK_P + local pixel (the order tl.reshape of (B, P, ·) keeps)
    r = tl.arange(0, BLOCK_B * BLOCK_P).to(tl.int64)
    lb = bb * BLOCK_B + r // BLOCK_P
    return lb, r % BLOCK_P, lb < BPG


@triton.jit
def _dot(a, b, acc, HALF: tl.constexpr, DT: tl.constexpr):
    # a, b: float32 tiles. HALF: their values are DT's (float16/bfloat16), so the tensor cores take
    # them in DT and every product is exact in float32; otherwise IEEE float32 (tf32 would drop 13
    # bits of every product)
    if HALF:
        return tl.dot(a.to(DT), b.to(DT), acc)
    return tl.dot(a, b, acc, input_precision="ieee")


# ---- forward -----------------------------------------------------------------------------------


@triton.jit
def _sweep_conv_fwd_kernel(
    F,  # *fp16/bf16/fp32: features (B, K, C, h, w), any strides
    OUT,  # *out dtype: (B, K·C_out, N, H2, W2) contiguous
    WT,  # *fp32: weight (9, C, C_out), values in the features' dtype
    BIAS,  # *fp32: (C_out,) (unread without HAS_BIAS)
    GRID, CAMS, Q, RAYS,  # mode (a): grid (G, K, N, H, W, 2); mode (b): rig rows, q (N,), rays (H, W, 3) f64
    K, C, CO, N, H, W, H2, W2, h, w, BPG, NPARAM,
    s_b, s_k, s_c, s_h, s_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr, WRAP: tl.constexpr, DOT: tl.constexpr,
    HALF: tl.constexpr, HAS_BIAS: tl.constexpr, BLOCK_O: tl.constexpr,
    BLOCK_B: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr, MMA: tl.constexpr,
):
    # axis 2 = ((g·K + k)·⌈BPG/BLOCK_B⌉ + batch block)·⌈C_out/BLOCK_O⌉ + output-channel block
    NOB = tl.cdiv(CO, BLOCK_O)
    NBB = tl.cdiv(BPG, BLOCK_B)
    z = tl.program_id(2).to(tl.int64)
    ob = z % NOB
    bb = (z // NOB) % NBB
    kg = z // NOB // NBB
    k = kg % K
    g = kg // K
    HW = H * W
    P2 = H2 * W2
    p, mask_p, d0, d1 = point_tile(P2, N, BLOCK_P, BLOCK_D)
    y = p // W2
    x = p % W2
    CAM = CAMS + k * NPARAM
    lb = bb * BLOCK_B + tl.arange(0, BLOCK_B).to(tl.int64)
    mb = lb < BPG
    brow = (g * BPG + lb) * s_b + k * s_k
    oo = ob * BLOCK_O + tl.arange(0, BLOCK_O).to(tl.int64)
    mo = oo < CO
    rb, rp, mr = _rows(bb, BPG, BLOCK_B, BLOCK_P)
    pr = tl.program_id(0).to(tl.int64) * BLOCK_P + rp
    dst = (((g * BPG + rb) * K + k) * CO) * N * P2 + pr
    m_out = (mr & (pr < P2))[:, None] & mo[None, :]
    bias = tl.zeros([BLOCK_O], tl.float32)
    if HAS_BIAS:
        bias = tl.load(BIAS + oo, mask=mo, other=0.0)
    for i in range(d0, d1):
        acc = tl.zeros([BLOCK_B * BLOCK_P, BLOCK_O], tl.float32)
        for t in range(9):  # not unrolled: nine copies of the float64 projection would crowd the registers
            o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11 = _sample_taps(
                GRID, CAM, Q, RAYS, kg, N, i, HW, y, x, mask_p, t // 3 - 1, t % 3 - 1, H, W, h, w, s_h, s_w, WRAP,
                RIG, COORD64, NCOEF)
            if DOT and MMA and BLOCK_C >= 16:
                for c0 in range(0, C, BLOCK_C):
                    cc = c0 + tl.arange(0, BLOCK_C).to(tl.int64)
                    mc = cc < C
                    a = _samples(F, brow, mb, cc * s_c, mc, o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10,
                                 w11)
                    a = tl.reshape(a, (BLOCK_B * BLOCK_P, BLOCK_C))
                    wt = tl.load(WT + (t * C + cc)[:, None] * CO + oo[None, :], mask=mc[:, None] & mo[None, :],
                                 other=0.0)
                    acc = _dot(a, wt, acc, HALF, F.dtype.element_ty)
            else:
                one = tl.arange(0, 1).to(tl.int64)
                for c in range(0, C):
                    a = _samples(F, brow, mb, one + c * s_c, one == one, o00, o01, o10, o11, m00, m01, m10, m11,
                                 w00, w01, w10, w11)
                    wt = tl.load(WT + (t * C + c) * CO + oo, mask=mo, other=0.0)
                    acc += tl.reshape(a, (BLOCK_B * BLOCK_P, 1)) * wt[None, :]
        acc += bias[None, :]
        tl.store(OUT + (dst + i * P2)[:, None] + (oo * N * P2)[None, :], acc.to(OUT.dtype.element_ty), mask=m_out)


# ---- backward: weight and bias -----------------------------------------------------------------


@triton.jit
def _sweep_conv_bwd_dw_kernel(
    GRAD,  # *any float: incoming gradient (B, K·C_out, N, H2, W2), any strides
    F,  # *fp16/bf16/fp32: features (B, K, C, h, w), any strides
    PART,  # *fp32: (rows, 9·C_out·C + C_out) zero-filled: per-program partial sums of dW, then dB
    GRID, CAMS, Q, RAYS,
    K, C, CO, N, H, W, H2, W2, h, w, BPG, NPARAM,
    s_b, s_k, s_c, s_h, s_w,
    g_b, g_c, g_n, g_h, g_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr, WRAP: tl.constexpr, DOT: tl.constexpr,
    HALF: tl.constexpr, BLOCK_O: tl.constexpr, BLOCK_C: tl.constexpr,
    BLOCK_B: tl.constexpr, BLOCK_P: tl.constexpr, MMA: tl.constexpr,
):
    # axis 0: a group of pixel tiles (every n0-th), all spheres; axis 1 = (((g·K + k)·NBB + batch
    # block)·NOB + output-channel block)·NCB + channel block. Partial row = ((g·K + k)·NBB + batch
    # block)·n0 + tile group: rows past the last batch block stay zero. The nine taps' sums live in
    # one (16, BLOCK_O, BLOCK_C) accumulator, each tap's product added into its slice: a loop over
    # the taps, not nine unrolled copies of the sampling (and of the dot's staging buffers).
    n0 = tl.num_programs(0)
    j0 = tl.program_id(0)
    NCB = tl.cdiv(C, BLOCK_C)
    NOB = tl.cdiv(CO, BLOCK_O)
    NBB = tl.cdiv(BPG, BLOCK_B)
    z = tl.program_id(1).to(tl.int64)
    cb = z % NCB
    ob = (z // NCB) % NOB
    kgb = z // NCB // NOB
    bb = kgb % NBB
    kg = kgb // NBB
    k = kg % K
    g = kg // K
    row = kgb * n0 + j0
    HW = H * W
    P2 = H2 * W2
    NTILES = tl.cdiv(P2, BLOCK_P)
    CAM = CAMS + k * NPARAM
    lb = bb * BLOCK_B + tl.arange(0, BLOCK_B).to(tl.int64)
    mb = lb < BPG
    brow = (g * BPG + lb) * s_b + k * s_k
    cc = cb * BLOCK_C + tl.arange(0, BLOCK_C).to(tl.int64)
    mc = cc < C
    oo = ob * BLOCK_O + tl.arange(0, BLOCK_O).to(tl.int64)
    mo = oo < CO
    tt = tl.arange(0, 16)[:, None, None]  # tap slots, 9 used
    rb, rp, mr = _rows(bb, BPG, BLOCK_B, BLOCK_P)
    grow = (g * BPG + rb) * g_b
    gcol = (k * CO + oo) * g_c
    acc = tl.zeros([16, BLOCK_O, BLOCK_C], tl.float32)
    ab = tl.zeros([BLOCK_O], tl.float32)
    for tile in range(j0, NTILES, n0):
        p = tl.arange(0, BLOCK_P).to(tl.int64) + tile * BLOCK_P
        mask_p = p < P2
        y = p // W2
        x = p % W2
        pr = rp + tile * BLOCK_P
        gpix = (pr // W2) * g_h + (pr % W2) * g_w
        m_g = (mr & (pr < P2))[:, None] & mo[None, :]
        for i in range(0, N):
            gt = tl.load(GRAD + (grow + gpix + i * g_n)[:, None] + gcol[None, :], mask=m_g, other=0.0).to(tl.float32)
            ab += tl.sum(gt, 0)
            for t in range(9):
                o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11 = _sample_taps(
                    GRID, CAM, Q, RAYS, kg, N, i, HW, y, x, mask_p, t // 3 - 1, t % 3 - 1, H, W, h, w, s_h, s_w,
                    WRAP, RIG, COORD64, NCOEF)
                a = _samples(F, brow, mb, cc * s_c, mc, o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11)
                a = tl.reshape(a, (BLOCK_B * BLOCK_P, BLOCK_C))
                if DOT and MMA:
                    d = _dot(tl.trans(gt), a, tl.zeros([BLOCK_O, BLOCK_C], tl.float32), HALF, F.dtype.element_ty)
                else:
                    d = tl.sum(gt[:, :, None] * a[:, None, :], 0)
                acc += tl.where(tt == t, d[None, :, :], 0.0)
    step = CO * C
    prow = PART + row * (9 * step + CO)
    tl.store(prow + (tt * CO + oo[None, :, None]) * C + cc[None, None, :], acc,
             mask=(tt < 9) & mo[None, :, None] & mc[None, None, :])
    tl.store(prow + 9 * step + oo, ab, mask=mo & (cb == 0))


# ---- backward: features, atomic ----------------------------------------------------------------


@triton.jit
def _sweep_conv_bwd_atomic_kernel(
    GRAD,  # *any float: incoming gradient (B, K·C_out, N, H2, W2), any strides
    ACC,  # *fp32: feature-gradient accumulator (B, K, C, h, w), zero-filled, any strides
    WB,  # *fp32: weight (9, C_out, C), values in the features' dtype
    GRID, CAMS, Q, RAYS,
    B, K, C, CO, N, H, W, H2, W2, h, w, BPG, NPARAM,
    g_b, g_c, g_n, g_h, g_w,
    a_b, a_k, a_c, a_h, a_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr, WRAP: tl.constexpr, DOT: tl.constexpr,
    HALF: tl.constexpr, BLOCK_O: tl.constexpr,
    BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr, MMA: tl.constexpr,
):
    # the sweep's atomic backward over the full-resolution points, each point's gradient being
    # the transposed convolution dS = Σ_t W_tᵀ g(reader of the point through t)
    NCB = tl.cdiv(C, BLOCK_C)
    z = tl.program_id(2).to(tl.int64)
    cb = z % NCB
    kb = z // NCB
    b = kb % B
    k = kb // B
    g = b // BPG
    kg = g * K + k
    HW = H * W
    pix, mask_p, d0, d1 = point_tile(HW, N, BLOCK_P, BLOCK_D)
    Y = pix // W
    X = pix % W
    CAM = CAMS + k * NPARAM
    cc = cb * BLOCK_C + tl.arange(0, BLOCK_C).to(tl.int64)
    mc = cc < C
    arow = b * a_b + k * a_k + cc * a_c
    cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3 = run_slots(BLOCK_P, BLOCK_C)
    for i in range(d0, d1):
        u, v = coords(GRID, CAM, sphere_q(Q, i, RIG), RAYS, (kg * N + i) * HW + pix, pix, mask_p, RIG, COORD64,
                      NCOEF)
        ds = tl.zeros([BLOCK_P, BLOCK_C], tl.float32)
        for t in range(9):
            y, x, ok = _reader(Y, X, t // 3 - 1, t % 3 - 1, H2, W2, W, WRAP)
            ok = ok & mask_p
            gq = b * g_b + i * g_n + y * g_h + x * g_w
            if DOT and MMA and BLOCK_C >= 16:
                for o0 in range(0, CO, BLOCK_O):
                    oo = o0 + tl.arange(0, BLOCK_O).to(tl.int64)
                    mo = oo < CO
                    gt = tl.load(GRAD + gq[:, None] + ((k * CO + oo) * g_c)[None, :], mask=ok[:, None] & mo[None, :],
                                 other=0.0)
                    wt = tl.load(WB + (t * CO + oo)[:, None] * C + cc[None, :], mask=mo[:, None] & mc[None, :],
                                 other=0.0)
                    ds = _dot(gt.to(tl.float32), wt, ds, HALF, GRAD.dtype.element_ty)
            else:
                for o in range(0, CO):
                    gv = tl.load(GRAD + gq + (k * CO + o) * g_c, mask=ok, other=0.0).to(tl.float32)
                    wrow = tl.load(WB + (t * CO + o) * C + cc, mask=mc, other=0.0)
                    ds += gv[:, None] * wrow[None, :]
        cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3 = run_add_taps(
            ACC, arow, mc, cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3,
            u, v, mask_p, ds, h, w, a_h, a_w)
    run_flush(ACC, arow, mc, cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3)


# ---- backward: features, inverse map + gather (deterministic) ----------------------------------


@triton.jit
def _sweep_conv_bwd_gather_kernel(
    DF,  # *features dtype: feature gradient (B, K, C, h, w), any strides, written once
    GRAD,  # *any float: incoming gradient (B, K·C_out, N, H2, W2), any strides
    WB,  # *fp32: weight (9, C_out, C), values in the features' dtype
    ROWPTR, ENT, OK,  # the sweep's inverse map of the full-resolution points (kernels/sweep.py)
    GRID, CAMS, Q, RAYS,
    K, C, CO, N, H, W, H2, W2, h, w, BPG, NPARAM,
    g_b, g_c, g_n, g_h, g_w,
    t_b, t_k, t_c, t_h, t_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr, WRAP: tl.constexpr,
    BLOCK_O: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_J: tl.constexpr,
):
    # axis 1 = ((g·K + k)·BPG + batch)·NCB + channel block
    NCB = tl.cdiv(C, BLOCK_C)
    z = tl.program_id(1).to(tl.int64)
    cb = z % NCB
    lb = (z // NCB) % BPG
    kg = z // NCB // BPG
    k = kg % K
    g = kg // K
    b = g * BPG + lb
    HW = H * W
    hw = h * w
    offs = tl.program_id(0).to(tl.int64) * BLOCK_J + tl.arange(0, BLOCK_J).to(tl.int64)
    mj = offs < hw
    start = tl.load(ROWPTR + kg * hw + offs, mask=mj, other=0)
    cnt = tl.load(ROWPTR + kg * hw + offs + 1, mask=mj, other=0) - start
    n_max = tl.max(cnt, 0)
    CAM = CAMS + k * NPARAM
    ok_map = tl.load(OK) != 0
    cc = cb * BLOCK_C + tl.arange(0, BLOCK_C).to(tl.int64)
    mc = cc < C
    tt = tl.arange(0, 16).to(tl.int64)  # tap slots, 9 used
    dy = tt // 3 - 1
    dx = tt % 3 - 1
    rr = tl.arange(0, 16 * BLOCK_O).to(tl.int64)  # rows of Z reshaped: tap · BLOCK_O + output channel
    acc = tl.zeros([BLOCK_J, BLOCK_C], tl.float32)
    for o0 in range(0, CO, BLOCK_O):
        oo = o0 + tl.arange(0, BLOCK_O).to(tl.int64)
        mo = oo < CO
        Z = tl.zeros([BLOCK_J, 16, BLOCK_O], tl.float32)
        for e in range(0, n_max):
            me, i, pix, wgt = map_entry(ENT, start, e, cnt, mj, kg, N, HW, h, w, GRID, CAM, Q, RAYS, RIG, COORD64,
                                        NCOEF)
            y, x, okq = _reader((pix // W)[:, None], (pix % W)[:, None], dy[None, :], dx[None, :], H2, W2, W, WRAP)
            okq = okq & me[:, None] & (tt < 9)[None, :]
            gq = b * g_b + i[:, None] * g_n + y * g_h + x * g_w
            gt = tl.load(GRAD + gq[:, :, None] + ((k * CO + oo) * g_c)[None, None, :],
                         mask=okq[:, :, None] & mo[None, None, :], other=0.0)
            Z += wgt[:, None, None] * gt.to(tl.float32)
        t2 = rr // BLOCK_O
        o2 = o0 + rr % BLOCK_O
        wt = tl.load(WB + (t2 * CO + o2)[:, None] * C + cc[None, :], mask=((t2 < 9) & (o2 < CO))[:, None] & mc[None, :],
                     other=0.0)
        acc = _dot(tl.reshape(Z, (BLOCK_J, 16 * BLOCK_O)), wt, acc, False, tl.float32)
    acc = tl.where(ok_map, acc, float("nan"))
    dst = b * t_b + k * t_k + (offs // w) * t_h + (offs % w) * t_w
    tl.store(DF + dst[:, None] + (cc * t_c)[None, :], acc.to(DF.dtype.element_ty), mask=mj[:, None] & mc[None, :])


# ---- tiles -------------------------------------------------------------------------------------


def _tiles(names, rows):
    return [dict(zip(names, r)) for r in rows]


# Candidates (bench/tune_sweep.py --compile builds them all for sm_90, both modes, float32 and
# bfloat16, C = 4/8/16). MMA: the tl.dot form where the shapes allow it (C, C_out >= 16) or the FMA
# loop anyway: a float32 dot runs on the FMA units too (IEEE, no tensor cores) and its operand
# layouts cost registers (the dot forms of the dW and atomic kernels spill at 128-point tiles in
# float32), so the timing decides. BLOCK_C is the forward's dot channel block (unused by its FMA
# loop) and the atomic kernel's channel block; BLOCK_B batches share each pixel's coordinates (in
# mode b a float64 projection per sample).
_FWD_TILES = _tiles(("BLOCK_B", "BLOCK_C", "BLOCK_P", "BLOCK_D", "MMA", "num_warps"), [
    (1, 16, 128, 4, True, 4), (2, 16, 64, 4, True, 4), (4, 16, 32, 4, True, 4), (2, 16, 128, 2, True, 8),
    (1, 16, 128, 4, False, 4), (2, 16, 64, 4, False, 4), (4, 16, 32, 2, False, 4)])
_DW_TILES = _tiles(("BLOCK_B", "BLOCK_P", "MMA", "num_warps"), [
    (1, 128, True, 8), (2, 64, True, 4), (1, 64, True, 2), (1, 32, False, 4), (2, 16, False, 4)])
_BWD_ATOMIC_TILES = _tiles(("BLOCK_C", "BLOCK_P", "BLOCK_D", "MMA", "num_warps"), [
    (16, 128, 8, True, 8), (16, 64, 8, True, 4), (8, 128, 8, False, 4), (16, 128, 8, False, 4),
    (4, 128, 16, False, 4), (16, 64, 16, False, 2)])
# The gather holds Z (BLOCK_J, 16, BLOCK_O) and its gradient tile (16·BLOCK_O = 256 values a pixel at
# C_out = 16): BLOCK_J = 64 on 4 warps spills 296 bytes in mode (b), so more warps per pixel block.
_BWD_GATHER_TILES = _tiles(("BLOCK_C", "BLOCK_J", "num_warps"), [
    (16, 32, 4), (16, 32, 8), (32, 32, 8), (16, 16, 4), (16, 16, 2)])
# Under the interpreter small tiles make the tests cross tile, chunk, batch and channel blocks.
_fwd = Tuned(_sweep_conv_fwd_kernel, _FWD_TILES, {"BLOCK_B": 2, "BLOCK_C": 16, "BLOCK_P": 16, "BLOCK_D": 2,
                                                   "MMA": True})
_bwd_dw = Tuned(_sweep_conv_bwd_dw_kernel, _DW_TILES, {"BLOCK_B": 2, "BLOCK_P": 16, "MMA": True})
_bwd_atomic = Tuned(_sweep_conv_bwd_atomic_kernel, _BWD_ATOMIC_TILES, {"BLOCK_C": 16, "BLOCK_P": 16, "BLOCK_D": 2,
                                                                        "MMA": True})
_bwd_gather = Tuned(_sweep_conv_bwd_gather_kernel, _BWD_GATHER_TILES, {"BLOCK_C": 16, "BLOCK_J": 16})


#: the tiles of deterministic mode (fixed: a timing-based choice could change the bits)
DETERMINISTIC_TILES = {"dw": _DW_TILES[0], "gather": _BWD_GATHER_TILES[1]}


# ---- launchers ---------------------------------------------------------------------------------


def _block_o(n: int, dot: bool, cap: int = 64) -> int:
    # channels per program (output channels, or the dW pass's input channels): all of them up to
    # ``cap`` (a dot needs 16 or more)
    return min(max(triton.next_power_of_2(max(n, 1)), 16 if dot else 1), cap)


def _uses_dot(C: int, CO: int) -> bool:
    return C >= 16 and CO >= 16


def _is_half(dtype) -> bool:
    # the dots' half operands: the interpreter's tl.dot misreads bfloat16 (numpy has none), so
    # there the same exact products are taken in float32
    return dtype in (torch.float16, torch.bfloat16) and not INTERPRET


def _weights(weight: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """weight ``(C_out, C, 3, 3)`` in the features' dtype, as float32: ``(9, C, C_out)`` for the
    forward and ``(9, C_out, C)`` for the features' gradient (tap t = 3·row + column)."""
    Co, C = weight.shape[:2]
    wq = weight.detach().to(dtype).to(torch.float32)
    return (wq.permute(2, 3, 1, 0).reshape(9, C, Co).contiguous(),
            wq.permute(2, 3, 0, 1).reshape(9, Co, C).contiguous())


def _check(F: torch.Tensor, weight: torch.Tensor, bias) -> None:
    sk.check_features(F)
    checks.sweep_conv_weight(weight, bias, F)


def _launch_z(name: str, z: int) -> int:
    if z > 65535:
        raise ValueError(f"{name}: {z} programs on the launch grid's last axis exceed 65535 (fewer cameras, "
                         "batches or channels per call)")
    return z


def _forward(F: torch.Tensor, s: sk.Sampling, weight: torch.Tensor, bias, wrap_x: bool, out_dtype) -> torch.Tensor:
    # Traffic: writes the output once (B·K·C_out·N·H2·W2 · out elem bytes); reads the features (the
    # taps re-read from L1/L2: 9 samples × 4 taps per output point and channel) and, in mode (a),
    # the grid at every sample (8 bytes; each full-resolution point read 2.25 times on average).
    _check(F, weight, bias)
    B, K, C, h, w = F.shape
    Co = weight.shape[0]
    H2, W2 = (s.H + 1) // 2, (s.W + 1) // 2
    out_dtype = out_dtype or F.dtype
    out = torch.empty((B, K * Co, s.N, H2, W2), dtype=out_dtype, device=F.device)
    if out.numel() == 0:
        return out
    wt, _ = _weights(weight, F.dtype)
    b = bias.detach().to(F.dtype).to(torch.float32).contiguous() if bias is not None else wt
    dot = _uses_dot(C, Co)
    bo = _block_o(Co, dot)
    flags = {**s.flags, "WRAP": bool(wrap_x), "DOT": dot, "HALF": _is_half(F.dtype), "HAS_BIAS": bias is not None,
             "BLOCK_O": bo}
    BPG = B // s.G
    args = (F, out, wt, b, *s.ptrs, K, C, Co, s.N, s.H, s.W, H2, W2, h, w, BPG, s.nparam, *F.stride())
    key = (B, K, C, Co, s.N, s.H, s.W, h, w, s.G, F.dtype, out_dtype, sk.channels_last(F), *flags.values())

    def grid(cfg):
        z = K * s.G * triton.cdiv(BPG, cfg["BLOCK_B"]) * triton.cdiv(Co, bo)
        return triton.cdiv(H2 * W2, cfg["BLOCK_P"]), triton.cdiv(s.N, cfg["BLOCK_D"]), _launch_z("features", z)

    _fwd(key, grid, args, flags)
    return out


def sweep_conv_forward(features, grid, weight, bias=None, wrap_x: bool = True, out_dtype=None) -> torch.Tensor:
    """Mode (a). features ``(B, K, C, h, w)`` float16/bfloat16/float32, any strides; grid
    ``(K, N, H, W, 2)`` or ``(G, K, N, H, W, 2)`` (G ∈ {1, B}) of full-resolution feature-pixel
    coordinates, any float dtype, NaN = invalid; weight ``(C_out, C, 3, 3)``, bias ``(C_out,)``
    or None, any float dtype -> ``(B, K·C_out, N, ⌈H/2⌉, ⌈W/2⌉)`` in ``out_dtype`` (default the
    features'), accumulated in float32."""
    checks.same_device(features=features, grid=grid)
    return _forward(features, sk.grid_sampling(grid, features.shape[0], features.shape[1]), weight, bias, wrap_x,
                    out_dtype)


def sweep_conv_rig_forward(features, cameras, inverse_depths, rays, weight, bias=None, wrap_x: bool = True,
                           out_dtype=None) -> torch.Tensor:
    """Mode (b): cameras ``(K, P)`` float64 (pack_rig), inverse_depths ``(N,)`` float64, rays
    ``(H, W, 3)`` float64 at full resolution -> ``(B, K·C_out, N, ⌈H/2⌉, ⌈W/2⌉)``."""
    s = sk.rig_sampling(cameras, inverse_depths, rays, features.device)
    if s.K != features.shape[1]:
        raise ValueError(f"cameras: expected K={features.shape[1]} rows like features, got {s.K}")
    return _forward(features, s, weight, bias, wrap_x, out_dtype)


def _backward(grad: torch.Tensor, F: torch.Tensor, s: sk.Sampling, weight: torch.Tensor, bias, wrap_x: bool,
              needs=(True, True, True), deterministic: bool | None = None, path: str | None = None):
    _check(F, weight, bias)
    B, K, C, h, w = F.shape
    Co = weight.shape[0]
    H2, W2 = (s.H + 1) // 2, (s.W + 1) // 2
    if tuple(grad.shape) != (B, K * Co, s.N, H2, W2):
        raise ValueError(f"grad: expected shape (B={B}, K·C_out={K * Co}, {s.N}, {H2}, {W2}), got {tuple(grad.shape)}")
    sk.check_device("grad", grad)
    if s.G not in (1, B):
        raise ValueError(f"grid: expected batch 1 or B={B}, got {s.G}")
    if deterministic is None:
        deterministic = torch.are_deterministic_algorithms_enabled()
    wt, wb = _weights(weight, F.dtype)
    dF = torch.empty_like(F) if needs[0] else None  # the features' layout (the fake kernel's too)
    dW = torch.zeros_like(weight) if needs[1] else None
    dB = torch.zeros_like(bias) if bias is not None and needs[2] else None
    if grad.numel() == 0:
        return (dF.zero_() if dF is not None else None), dW, dB
    flags = {**s.flags, "WRAP": bool(wrap_x)}
    if C == 0:  # no samples: dB is the sum of the incoming gradient, there is no dW or dF
        if dB is not None:
            dB.copy_(grad.reshape(B, K, Co, -1).sum((0, 1, 3)))
        return dF, dW, dB
    path = path or ("gather" if deterministic else FAST_BACKWARD)
    if path not in ("atomic", "gather"):
        raise ValueError(f"path: expected 'atomic' or 'gather', got {path!r}")
    with contextlib.ExitStack() as pinned:
        if deterministic:
            # the bits must not depend on the tile the tuner's timing picked (in another process,
            # on another card): the dW partial sums' grouping and the gather's dot run fixed tiles
            pinned.enter_context(_bwd_dw.forcing(DETERMINISTIC_TILES["dw"]))
            pinned.enter_context(_bwd_gather.forcing(DETERMINISTIC_TILES["gather"]))
        if dW is not None or dB is not None:
            _weight_grads(grad, F, s, Co, flags, dW, dB)
        if dF is not None and dF.numel():
            (_gather_backward if path == "gather" else _atomic_backward)(grad, s, wb, flags, dF)
    return dF, dW, dB


def _weight_grads(grad, F, s: sk.Sampling, Co: int, flags: dict, dW, dB) -> None:
    # Traffic: reads grad once and, as the forward, the features' taps and the grid at every sample;
    # zero-fills, writes and sums rows·(9·C_out·C + C_out)·4 bytes of partial sums (~DW_PROGRAMS rows).
    B, K, C, h, w = F.shape
    H2, W2 = (s.H + 1) // 2, (s.W + 1) // 2
    BPG = B // s.G
    dot = _uses_dot(C, Co)
    flags = {**flags, "DOT": dot, "HALF": _is_half(F.dtype) and grad.dtype == F.dtype, "BLOCK_O": _block_o(Co, dot),
             "BLOCK_C": _block_o(C, dot)}
    key = (B, K, C, Co, s.N, s.H, s.W, h, w, s.G, F.dtype, grad.dtype, sk.channels_last(F), *flags.values())
    # rows for one batch per block, so that every tile's partials fit (and are zero elsewhere)
    n0 = max(1, min(DW_PROGRAMS // max(K * s.G * BPG, 1), triton.cdiv(H2 * W2, 16)))  # BLOCK_P >= 16
    part = torch.zeros((K * s.G * BPG * n0, 9 * Co * C + Co), dtype=torch.float32, device=F.device)
    args = (grad, F, part, *s.ptrs, K, C, Co, s.N, s.H, s.W, H2, W2, h, w, BPG, s.nparam, *F.stride(), *grad.stride())

    def grid(cfg):
        z = K * s.G * triton.cdiv(BPG, cfg["BLOCK_B"]) * triton.cdiv(Co, flags["BLOCK_O"])
        return n0, _launch_z("weight", z * triton.cdiv(C, flags["BLOCK_C"]))

    sk.launch_accumulating(_bwd_dw, key, grid, args, flags, part)  # tuning runs leave other tiles' rows
    total = part.sum(0)
    if dW is not None:
        dW.copy_(total[:9 * Co * C].view(9, Co, C).permute(1, 2, 0).reshape(dW.shape))
    if dB is not None:
        dB.copy_(total[9 * Co * C:])


def _atomic_backward(grad, s: sk.Sampling, wb, flags: dict, out) -> None:
    # Traffic: per full-resolution point, the gradients of its ≤ 4 readers (from L1/L2; grad read
    # from memory once) and the grid (mode a); fewer than 4 atomics per point and channel into a
    # float32 accumulator (run-length over the spheres); + zero fill and the copy into ``out``
    # when that is not float32 in the accumulator's layout.
    B, K, C, h, w = out.shape
    Co = wb.shape[1]
    H2, W2 = (s.H + 1) // 2, (s.W + 1) // 2
    layout = sk.channels_last(out)
    acc = out if out.dtype == torch.float32 else torch.empty_like(out, dtype=torch.float32)
    acc.zero_()
    dot = _uses_dot(C, Co)
    flags = {**flags, "DOT": dot, "HALF": _is_half(out.dtype) and grad.dtype == out.dtype,
             "BLOCK_O": _block_o(Co, dot)}
    args = (grad, acc, wb, *s.ptrs, B, K, C, Co, s.N, s.H, s.W, H2, W2, h, w, B // s.G, s.nparam, *grad.stride(),
            *acc.stride())
    key = (B, K, C, Co, s.N, s.H, s.W, h, w, s.G, grad.dtype, out.dtype, layout, *flags.values())

    def grid(cfg):
        z = _launch_z("grad", K * B * triton.cdiv(C, cfg["BLOCK_C"]))
        return triton.cdiv(s.HW, cfg["BLOCK_P"]), triton.cdiv(s.N, cfg["BLOCK_D"]), z

    sk.launch_accumulating(_bwd_atomic, key, grid, args, flags, acc)
    if acc is not out:
        out.copy_(acc)


def _gather_backward(grad, s: sk.Sampling, wb, flags: dict, out) -> None:
    # Traffic: the inverse map (4 bytes a tap + 8 a feature pixel), the grid at every tap (mode a),
    # per tap the gradients of the point's ≤ 4 readers (from L2), and the feature gradient written once.
    B, K, C, h, w = out.shape
    Co = wb.shape[1]
    H2, W2 = (s.H + 1) // 2, (s.W + 1) // 2
    rowptr, ent, ok = sk.inverse_map(s, h, w)
    flags = {**flags, "BLOCK_O": _block_o(Co, False, 32)}  # Z holds 16·BLOCK_O values a pixel
    BPG = B // s.G
    args = (out, grad, wb, rowptr, ent, ok, *s.ptrs, K, C, Co, s.N, s.H, s.W, H2, W2, h, w, BPG, s.nparam,
            *grad.stride(), *out.stride())
    key = (B, K, C, Co, s.N, s.H, s.W, h, w, s.G, grad.dtype, out.dtype, sk.channels_last(out), *flags.values())
    _bwd_gather(key, lambda cfg: (triton.cdiv(h * w, cfg["BLOCK_J"]),
                                  _launch_z("grad", K * s.G * BPG * triton.cdiv(C, cfg["BLOCK_C"]))), args, flags)


def sweep_conv_backward(grad, features, grid, weight, bias=None, wrap_x: bool = True, needs=(True, True, True),
                        deterministic: bool | None = None, path: str | None = None):
    """Mode (a) backward: grad ``(B, K·C_out, N, H2, W2)`` any float dtype and strides; features,
    grid, weight, bias as the forward's -> ``(dF, dW, dB)``: the feature gradient in the features'
    dtype and layout, dW in the weight's dtype, dB in the bias's (None where ``needs`` says so or
    there is no bias). ``deterministic`` (default ``torch.are_deterministic_algorithms_enabled()``)
    takes the inverse-map gather for dF; ``path`` forces "atomic" or "gather". dW and dB are
    per-program partial sums and one reduction: the same bits run to run always, and, in
    deterministic mode (which runs :data:`DETERMINISTIC_TILES`), whatever the tuner chose."""
    checks.same_device(grad=grad, grid=grid)
    return _backward(grad, features, sk.grid_sampling(grid, features.shape[0], features.shape[1]), weight, bias,
                     wrap_x, needs, deterministic, path)


def sweep_conv_rig_backward(grad, features, cameras, inverse_depths, rays, weight, bias=None, wrap_x: bool = True,
                            needs=(True, True, True), deterministic: bool | None = None, path: str | None = None):
    """Mode (b) backward (see :func:`sweep_conv_backward`); the samples are re-projected."""
    s = sk.rig_sampling(cameras, inverse_depths, rays, features.device)
    return _backward(grad, features, s, weight, bias, wrap_x, needs, deterministic, path)
