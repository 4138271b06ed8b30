"""Triton kernels of SPEC §2.3: swept feature volume resampling, every level in one launch.

Forward (``_resample_fwd_kernel``): a program owns a tile of output pixels of one level. It
computes each pixel's eight trilinear taps once (depth ``d̂/r`` and rows clamp, columns wrap
unless ``WRAP`` is off) and gathers them for the level's channels, a small block at a time,
writing straight into that level's channel range of the concatenated ``(B, ΣC_i, H, W)`` output.
The grid is the union of every level's programs (up to :data:`MAX_LEVELS` per launch), so one
launch serves the whole pyramid and no per-level output or ``torch.cat`` exists.

Volume gradients (``_resample_bwd_kernel``) are a gather, not a scatter: a program owns one
low-resolution row ``yi`` of ``BX`` voxel columns of one level (a block of channels) and reads
the output pixels that can reach them, the ``(2r−1) × 2r`` window per column: pixels whose x0 is
the column ("own", weight 1 − t_x) and whose x1 is ("left", weight t_x), on the rows whose y0 or
y1 is ``yi``. Each voxel gradient is a fixed-order sum written exactly once, zeros included, so
the result is deterministic, needs no atomics and no zero-fill pass. A pixel touches only two
depths, so the program first finds each column's depth band ``[lo, hi]`` (the taps of its
window) and accumulates only ``BLOCK_D`` depths of that band at a time (one chunk for a smooth
index map); the depths outside the band are stored as zeros. The reduction ``r`` of each level
is a compile-time constant here, so a window row is one ``(BX, 2r)`` block of pixels.

Index gradient: a per-pixel kernel (``_resample_index_grad_kernel``) that re-reads the incoming
gradient and the eight taps and writes each pixel once (deterministic; always used under
``torch.are_deterministic_algorithms_enabled()``), or fused into the volume-gradient kernel, each
program adding its columns' share to a float32 map with atomics (order-dependent; a candidate the
GPU check times, see :data:`DEFAULT_INDEX_GRAD`).

Offsets are int32 when every element offset of every tensor of the call fits in 31 bits (one
instruction per address) and int64 otherwise (``OFF_T``, chosen by the launchers), so tensors
past 2³¹ elements index correctly; pixel counts per image (``H·W``) must stay below 2³¹.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from fastsweep import checks
from fastsweep.kernels.tuning import INTERPRET, Tuned

# Levels per launch: each level's code is unrolled into the kernel, so the cap bounds its size and
# compile time. Eight covers the network's five encoder levels (and deeper pyramids) in one
# launch; more levels are served by several launches (see the launchers).
MAX_LEVELS = 8


# ---- taps, shared by the three kernels -------------------------------------------------------


@triton.jit
def _axis_taps(p, r, n, WRAP: tl.constexpr):
    """Two taps of pixel coordinate ``p`` (int, 0 <= p < r·n) at reduction ``r`` on an axis of
    ``n`` samples: (i0, i1, t), value = (1 − t)·f[i0] + t·f[i1]. Integer arithmetic, so exact."""
    i0 = p // r
    t = tl.math.div_rn((p - i0 * r).to(tl.float32), r * 1.0)
    if WRAP:
        i1 = tl.where(i0 + 1 >= n, 0, i0 + 1)
    else:
        last = i0 >= n - 1  # past the last sample: clamped, t = 0
        i0 = tl.where(last, n - 1, i0)
        t = tl.where(last, 0.0, t)
        i1 = tl.minimum(i0 + 1, n - 1)
    return i0, i1, t


@triton.jit
def _tap_weight(p, col, r, n, WRAP: tl.constexpr):
    """Weight with which pixel coordinate ``p`` samples low-resolution index ``col`` (0 when
    ``col`` is neither of its taps): the forward's interpolation weight, seen from the voxel."""
    i0, i1, t = _axis_taps(p, r, n, WRAP)
    return tl.where(i0 == col, 1.0 - t, 0.0) + tl.where(i1 == col, t, 0.0)


@triton.jit
def _over(x, r, POW2: tl.constexpr):
    # x / r correctly rounded; a power-of-two r (a constexpr) makes it an exact multiplication
    if POW2:
        return x * (1.0 / r)
    else:
        return tl.math.div_rn(x, r * 1.0)


@triton.jit
def _depth_taps(iv, r, Di, POW2: tl.constexpr):
    """Depth taps of index values ``iv`` (float32) at reduction ``r``: (z0, z1, t, dz) with
    ``dz = d z / d index`` (1/r inside the volume, 0 where clamped). A NaN index gives taps 0, 1
    and t = NaN (NaN output), like the reference."""
    z = _over(iv, r, POW2)
    nan = z != z
    top = (Di - 1) * 1.0
    zc = tl.minimum(tl.maximum(tl.where(nan, 0.0, z), 0.0), top)
    z0f = tl.floor(zc)
    t = tl.where(nan, z, zc - z0f)
    z0 = z0f.to(tl.int32)
    z1 = tl.minimum(z0 + 1, Di - 1)
    dz = tl.where((z >= 0.0) & (z <= top), _over(1.0, r, POW2), 0.0)
    return z0, z1, t, dz


@triton.jit
def _pixel_taps(IDX, b, p, p_ok, W, i_b, i_h, i_w, Di, Hi, Wi, r, s_d, s_h, s_w,
                WRAP: tl.constexpr, OFF_T: tl.constexpr):
    """The eight trilinear taps of a tile of pixels at one level: offsets (z·s_d + y·s_h +
    x·s_w, OFF_T, in the reference's tap order), the depth weights 1 − t_z and t_z, the four
    w_y·w_x, and dz."""
    y = p // W
    x = p - y * W
    iv = tl.load(IDX + b * i_b + y.to(OFF_T) * i_h + x.to(OFF_T) * i_w, mask=p_ok, other=0.0).to(tl.float32)
    z0, z1, tz, dz = _depth_taps(iv, r, Di, False)
    y0, y1, ty = _axis_taps(y, r, Hi, False)
    x0, x1, tx = _axis_taps(x, r, Wi, WRAP)
    oz0 = z0.to(OFF_T) * s_d
    oz1 = z1.to(OFF_T) * s_d
    oy0 = y0.to(OFF_T) * s_h
    oy1 = y1.to(OFF_T) * s_h
    ox0 = x0.to(OFF_T) * s_w
    ox1 = x1.to(OFF_T) * s_w
    wz0 = 1.0 - tz
    wy0 = 1.0 - ty
    wx0 = 1.0 - tx
    # as rows [1, BLOCK_P], to broadcast against a block of channels
    offs = ((oz0 + oy0 + ox0)[None, :], (oz0 + oy0 + ox1)[None, :], (oz0 + oy1 + ox0)[None, :],
            (oz0 + oy1 + ox1)[None, :], (oz1 + oy0 + ox0)[None, :], (oz1 + oy0 + ox1)[None, :],
            (oz1 + oy1 + ox0)[None, :], (oz1 + oy1 + ox1)[None, :])
    wyx = ((wy0 * wx0)[None, :], (wy0 * tx)[None, :], (ty * wx0)[None, :], (ty * tx)[None, :])
    return y, x, offs, wz0[None, :], tz[None, :], wyx, dz


# ---- forward ---------------------------------------------------------------------------------


@triton.jit
def _fwd_level(
    pid,  # program id within this level
    OUT, IDX, B, H, W, C_tot, i_b, i_h, i_w,
    V, C, Di, Hi, Wi, r, coff, s_b, s_c, s_d, s_h, s_w,
    WRAP: tl.constexpr, OFF_T: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr,
):
    HW = H * W
    n_pt = tl.cdiv(HW, BLOCK_P)
    pt = pid % n_pt
    b = (pid // n_pt).to(OFF_T)
    p = pt * BLOCK_P + tl.arange(0, BLOCK_P)
    p_ok = p < HW
    y, x, o, wz0, tz, wyx, _ = _pixel_taps(IDX, b, p, p_ok, W, i_b, i_h, i_w, Di, Hi, Wi, r, s_d, s_h, s_w,
                                           WRAP, OFF_T)
    w = (wz0 * wyx[0], wz0 * wyx[1], wz0 * wyx[2], wz0 * wyx[3], tz * wyx[0], tz * wyx[1], tz * wyx[2], tz * wyx[3])
    # the taps are computed once; the channels go by in small blocks (few registers per thread),
    # the pointers stepping by BLOCK_C channels
    c = tl.arange(0, BLOCK_C)
    vb = V + b * s_b + c.to(OFF_T)[:, None] * s_c
    ob = OUT + (b * C_tot + coff + c.to(OFF_T))[:, None] * HW + p[None, :]
    v_step = BLOCK_C * tl.cast(s_c, OFF_T)
    o_step = BLOCK_C * tl.cast(HW, OFF_T)
    for c0 in range(0, C, BLOCK_C):
        m = (c0 + c < C)[:, None] & p_ok[None, :]
        acc = tl.load(vb + o[0], mask=m, other=0.0).to(tl.float32) * w[0]
        for k in tl.static_range(1, 8):
            acc += tl.load(vb + o[k], mask=m, other=0.0).to(tl.float32) * w[k]
        tl.store(ob, acc.to(OUT.dtype.element_ty), mask=m)
        vb += v_step
        ob += o_step


@triton.jit(do_not_specialize=["B"])  # batch 1 and 4 share one binary
def _resample_fwd_kernel(
    OUT,  # *dtype: (B, C_tot, H, W) contiguous, the concatenated output
    IDX,  # *fp16/bf16/fp32: index (B, H, W), strides i_b, i_h, i_w
    B, H, W, C_tot, i_b, i_h, i_w,
    LEVELS,  # per level: (volume (B, C, D, H/r, W/r) any strides, C, D, H/r, W/r, r, first channel, 5 strides)
    NUM_LEVELS: tl.constexpr,
    WRAP: tl.constexpr,
    OFF_T: tl.constexpr,  # offset type: int32 when every offset of every tensor fits, else int64
    BLOCK_P: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    # grid = every level's (pixel tile, batch) programs, level after level; a program walks all
    # of its level's channels (the launcher puts the widest levels first)
    pid = tl.program_id(0)
    per_level = tl.cdiv(H * W, BLOCK_P) * B
    for lv in tl.static_range(NUM_LEVELS):
        if (pid >= lv * per_level) & (pid < (lv + 1) * per_level):
            V, C, Di, Hi, Wi, r, coff, s_b, s_c, s_d, s_h, s_w = LEVELS[lv]
            _fwd_level(pid - lv * per_level, OUT, IDX, B, H, W, C_tot, i_b, i_h, i_w,
                       V, C, Di, Hi, Wi, r, coff, s_b, s_c, s_d, s_h, s_w, WRAP, OFF_T, BLOCK_P, BLOCK_C)


# ---- backward: volume gradients by gather (+ the index gradient, fused, by atomics) ------------


@triton.jit
def _window_row(yi, ky, R: tl.constexpr, Hi, wx, POW2: tl.constexpr):
    """Pixel row ``yy`` of window row ``ky`` and its pixels' weights ``w_y·w_x`` towards row yi.
    ky < R: block yi − 1 (weight t_y; ky = 0 has t_y = 0 and is never asked for); ky >= R:
    block yi (weight 1 − t_y; 1 on the clamped last row) — what the forward's _axis_taps gives."""
    yy = yi * R - R + ky
    ty = _over((ky % R) * 1.0, R, POW2)
    wy = tl.where(ky < R, ty, tl.where(yi == Hi - 1, 1.0, 1.0 - ty))
    return yy, tl.where(yy >= 0, wy, 0.0) * wx


@triton.jit
def _bwd_level(
    pid,  # program id within this level
    GRAD, g_b, g_c, g_h, g_w,  # incoming gradient (B, C_tot, H, W), any strides
    IDX, i_b, i_h, i_w,
    GI,  # *fp32 (B, H, W) contiguous: index-gradient accumulator (IG only)
    H, W,
    V, s_b, s_c, s_d, s_h, s_w,  # the level's volume (read for the index gradient only)
    GV, t_b, t_c, t_d, t_h, t_w,  # its gradient, written once
    C, Di, Hi, Wi, coff,
    R: tl.constexpr,  # reduction
    RP: tl.constexpr,  # R rounded up to a power of two
    WRAP: tl.constexpr,
    IG: tl.constexpr,
    OFF_T: tl.constexpr,
    BLOCK_PIX: tl.constexpr,
    BLOCK_C: tl.constexpr,
    BLOCK_D: tl.constexpr,
    BLOCK_Z: tl.constexpr,
):
    BX: tl.constexpr = BLOCK_PIX // RP if BLOCK_PIX >= RP else 1  # voxel columns per program
    POW2: tl.constexpr = R == RP
    n_xt = tl.cdiv(Wi, BX)
    n_cb = tl.cdiv(C, BLOCK_C)
    xt = pid % n_xt
    rest = pid // n_xt
    yi = rest % Hi
    rest = rest // Hi
    cb = rest % n_cb
    b = (rest // n_cb).to(OFF_T)

    # Each column's window along x: the 2R pixels of blocks col − 1 (whose x1 is col, weight t_x)
    # and col (whose x0 is col, weight 1 − t_x), as [BX, 2·RP]; lanes past R are padding.
    cols = xt * BX + tl.arange(0, BX)
    col_ok = cols < Wi
    kx = tl.arange(0, 2 * RP)
    k = kx % RP
    px = (cols[:, None] - 1) * R + tl.where(kx >= RP, R, 0)[None, :] + k[None, :]
    ok = col_ok[:, None] & (k < R)[None, :]
    if WRAP:
        # one column (Wi = 1) is its own left neighbour: its left block is its own block again,
        # whose weights (1 − t_x) + t_x = 1 the own lanes already carry in full
        ok = ok & ((kx >= RP) | (Wi > 1))[None, :]
        px = tl.where(px < 0, px + W, px)
    else:
        ok = ok & (px >= 0)
        px = tl.maximum(px, 0)
    wx = tl.where(ok, _tap_weight(px, cols[:, None], R, Wi, WRAP), 0.0)

    c = cb * BLOCK_C + tl.arange(0, BLOCK_C)
    c_ok = c < C
    g_rows = GRAD + b * g_b + (coff + c).to(OFF_T)[:, None, None] * g_c  # [BC, 1, 1]
    gx = px.to(OFF_T) * g_w
    ix = px.to(OFF_T) * i_w
    i_img = IDX + b * i_b
    v_cols = (V + b * s_b + yi.to(OFF_T) * s_h + c.to(OFF_T)[:, None, None] * s_c
              + cols.to(OFF_T)[None, :, None] * s_w)  # [BC, BX, 1]
    m_c = c_ok[:, None, None]

    # Pass 1: each column's depth band over the pixels that reach it, and the fused index
    # gradient. Window row ky = 0 never contributes (see _window_row).
    lo = tl.full([BX, 2 * RP], 2147483647, tl.int32)
    hi = tl.full([BX, 2 * RP], -1, tl.int32)
    for ky in range(1, 2 * R):
        yy, w = _window_row(yi, ky, R, Hi, wx, POW2)
        on = w != 0.0
        iv = tl.load(i_img + (yy.to(OFF_T) * i_h + ix), mask=on, other=0.0).to(tl.float32)
        z0, z1, _, dz = _depth_taps(iv, R, Di, POW2)
        lo = tl.minimum(lo, tl.where(on, z0, 2147483647))
        hi = tl.maximum(hi, tl.where(on, z1, -1))
        if IG:
            # this column's share of d loss / d index: Σ_c g·(V[z1] − V[z0])·w_y·w_x·dz
            m = m_c & on[None, :, :]
            g = tl.load(g_rows + (yy.to(OFF_T) * g_h + gx)[None, :, :], mask=m, other=0.0).to(tl.float32)
            dv = (tl.load(v_cols + (z1.to(OFF_T) * s_d)[None, :, :], mask=m, other=0.0).to(tl.float32)
                  - tl.load(v_cols + (z0.to(OFF_T) * s_d)[None, :, :], mask=m, other=0.0).to(tl.float32))
            tl.atomic_add(GI + ((b * H + yy) * W + px), tl.sum(g * dv, 0) * (w * dz), mask=on)
    lo = tl.min(lo, 1)
    hi = tl.max(hi, 1)
    band_ok = col_ok & (hi >= 0)
    lo = tl.where(band_ok, lo, 0)
    n_chunks = tl.cdiv(tl.max(tl.where(band_ok, hi - lo + 1, 0), 0), BLOCK_D)

    # Pass 2: the band, BLOCK_D depths at a time. A pixel feeds two consecutive slots (z0 and
    # z0 + 1, or only z0 with t = 0 on the top clamp); acc keeps the window's pixel axis and is
    # summed over it once per chunk.
    gv_cols = (GV + b * t_b + yi.to(OFF_T) * t_h + c.to(OFF_T)[:, None, None] * t_c
               + cols.to(OFF_T)[None, None, :] * t_w)  # [BC, 1, BX]
    m_cols = m_c & col_ok[None, None, :]
    slot = tl.arange(0, BLOCK_D)[:, None, None]
    for j in range(n_chunks):
        first = lo + j * BLOCK_D  # [BX] depth of each column's slot 0
        acc = tl.zeros([BLOCK_C, BLOCK_D, BX, 2 * RP], tl.float32)
        for ky in range(1, 2 * R):
            yy, w = _window_row(yi, ky, R, Hi, wx, POW2)
            on = w != 0.0
            iv = tl.load(i_img + (yy.to(OFF_T) * i_h + ix), mask=on, other=0.0).to(tl.float32)
            z0, _, tz, _ = _depth_taps(iv, R, Di, POW2)
            s0 = (z0 - first[:, None])[None, :, :]
            a = tl.where(slot == s0, ((1.0 - tz) * w)[None, :, :], tl.where(slot == s0 + 1, (tz * w)[None, :, :], 0.0))
            g = tl.load(g_rows + (yy.to(OFF_T) * g_h + gx)[None, :, :], mask=m_c & on[None, :, :],
                        other=0.0).to(tl.float32)
            acc += g[:, None, :, :] * a[None, :, :, :]
        dk = first[None, :] + tl.arange(0, BLOCK_D)[:, None]  # [BD, BX]
        tl.store(gv_cols + (dk.to(OFF_T) * t_d)[None, :, :], tl.sum(acc, 3).to(GV.dtype.element_ty),
                 mask=m_cols & (dk < Di)[None, :, :])

    # Pass 3: zeros outside the band, so every element is written exactly once
    band_end = lo + n_chunks * BLOCK_D
    zeros = tl.zeros([BLOCK_C, BLOCK_Z, BX], GV.dtype.element_ty)
    for d0 in range(0, Di, BLOCK_Z):
        d = d0 + tl.arange(0, BLOCK_Z)
        outside = (d[:, None] < lo[None, :]) | (d[:, None] >= band_end[None, :])
        tl.store(gv_cols + (d.to(OFF_T) * t_d)[None, :, None], zeros,
                 mask=m_cols & (outside & (d < Di)[:, None])[None, :, :])


@triton.constexpr_function
def _next_pow2_c(r):
    return 1 << (int(r) - 1).bit_length()


@triton.jit
def _bwd_programs(B, C, Hi, Wi, RP: tl.constexpr, BLOCK_PIX: tl.constexpr, BLOCK_C: tl.constexpr):
    # as _bwd_level decomposes its program id (and the launcher's grid counts them)
    BX: tl.constexpr = BLOCK_PIX // RP if BLOCK_PIX >= RP else 1
    return B * Hi * tl.cdiv(C, BLOCK_C) * tl.cdiv(Wi, BX)


@triton.jit(do_not_specialize=["B"])  # batch 1 and 4 share one binary
def _resample_bwd_kernel(
    GRAD, g_b, g_c, g_h, g_w,  # *dtype: incoming gradient (B, C_tot, H, W), any strides
    IDX, i_b, i_h, i_w,  # *fp16/bf16/fp32: index (B, H, W)
    GI,  # *fp32 (B, H, W) contiguous, zeroed: index gradient (IG only)
    B, H, W,
    LEVELS,  # per level: (volume, 5 strides, its gradient, 5 strides, C, D, H/r, W/r, first channel)
    RS: tl.constexpr,  # per level: the reduction r
    NUM_LEVELS: tl.constexpr,
    WRAP: tl.constexpr,
    IG: tl.constexpr,
    OFF_T: tl.constexpr,
    BLOCK_PIX: tl.constexpr,  # pixels per half window row (BX·RP), shared by the levels
    BLOCK_C: tl.constexpr,
    BLOCK_D: tl.constexpr,
    BLOCK_Z: tl.constexpr,
):
    # grid = every level's (column tile, row, channel block, batch) programs, level after level;
    # the launcher puts the levels with the widest windows (the longest programs) first
    pid = tl.program_id(0)
    start = 0
    for lv in tl.static_range(NUM_LEVELS):  # (constexprs cannot be rebound in it: RS[lv] inline)
        V, s_b, s_c, s_d, s_h, s_w, GV, t_b, t_c, t_d, t_h, t_w, C, Di, Hi, Wi, coff = LEVELS[lv]
        end = start + _bwd_programs(B, C, Hi, Wi, _next_pow2_c(RS[lv]), BLOCK_PIX, BLOCK_C)
        if (pid >= start) & (pid < end):
            _bwd_level(pid - start, GRAD, g_b, g_c, g_h, g_w, IDX, i_b, i_h, i_w, GI, H, W,
                       V, s_b, s_c, s_d, s_h, s_w, GV, t_b, t_c, t_d, t_h, t_w, C, Di, Hi, Wi, coff,
                       RS[lv], _next_pow2_c(RS[lv]), WRAP, IG, OFF_T, BLOCK_PIX, BLOCK_C, BLOCK_D, BLOCK_Z)
        start = end


# ---- backward: the index gradient per pixel (deterministic) -----------------------------------


@triton.jit
def _index_grad_level(
    b, p, p_ok, IDX, i_b, i_h, i_w, GRAD, g_b, g_c, g_h, g_w, H, W,
    V, C, Di, Hi, Wi, r, coff, s_b, s_c, s_d, s_h, s_w,
    WRAP: tl.constexpr, OFF_T: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr,
):
    """Σ_c g(c, p)·d out(c, p)/d index of one level, for a tile of pixels: [BLOCK_P] float32."""
    y, x, o, _, _, wyx, dz = _pixel_taps(IDX, b, p, p_ok, W, i_b, i_h, i_w, Di, Hi, Wi, r, s_d, s_h, s_w,
                                         WRAP, OFF_T)
    c = tl.arange(0, BLOCK_C)
    vb = V + b * s_b + c.to(OFF_T)[:, None] * s_c
    gb = GRAD + b * g_b + (coff + c).to(OFF_T)[:, None] * g_c + (y.to(OFF_T) * g_h + x.to(OFF_T) * g_w)[None, :]
    v_step = BLOCK_C * tl.cast(s_c, OFF_T)
    g_step = BLOCK_C * tl.cast(g_c, OFF_T)
    acc = tl.zeros([BLOCK_C, BLOCK_P], tl.float32)
    for c0 in range(0, C, BLOCK_C):
        m = (c0 + c < C)[:, None] & p_ok[None, :]
        g = tl.load(gb, mask=m, other=0.0).to(tl.float32)
        # d out / d z: V at the far depth minus V at the near one, bilinear in (y, x)
        dv = (tl.load(vb + o[4], mask=m, other=0.0).to(tl.float32)
              - tl.load(vb + o[0], mask=m, other=0.0).to(tl.float32)) * wyx[0]
        for k in tl.static_range(1, 4):
            dv += (tl.load(vb + o[4 + k], mask=m, other=0.0).to(tl.float32)
                   - tl.load(vb + o[k], mask=m, other=0.0).to(tl.float32)) * wyx[k]
        acc += g * dv
        vb += v_step
        gb += g_step
    return tl.sum(acc, 0) * dz


@triton.jit(do_not_specialize=["B"])  # batch 1 and 4 share one binary
def _resample_index_grad_kernel(
    GI,  # *fp32: index gradient (B, H, W) contiguous, written once (read first if ACCUMULATE)
    GRAD, g_b, g_c, g_h, g_w,  # incoming gradient (B, C_tot, H, W), any strides
    IDX, i_b, i_h, i_w,
    B, H, W,
    LEVELS,  # per level: as the forward's
    NUM_LEVELS: tl.constexpr,
    WRAP: tl.constexpr,
    ACCUMULATE: tl.constexpr,  # add to GI: the fused path's map, or a pyramid of more than MAX_LEVELS
    OFF_T: tl.constexpr,
    BLOCK_P: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    HW = H * W
    pt = tl.program_id(0)
    b = tl.program_id(1).to(OFF_T)
    p = pt * BLOCK_P + tl.arange(0, BLOCK_P)
    p_ok = p < HW
    acc = tl.zeros([BLOCK_P], tl.float32)
    for lv in tl.static_range(NUM_LEVELS):
        V, C, Di, Hi, Wi, r, coff, s_b, s_c, s_d, s_h, s_w = LEVELS[lv]
        acc += _index_grad_level(b, p, p_ok, IDX, i_b, i_h, i_w, GRAD, g_b, g_c, g_h, g_w, H, W,
                                 V, C, Di, Hi, Wi, r, coff, s_b, s_c, s_d, s_h, s_w, WRAP, OFF_T, BLOCK_P, BLOCK_C)
    out = GI + b * HW + p
    if ACCUMULATE:
        acc += tl.load(out, mask=p_ok, other=0.0)
    tl.store(out, acc, mask=p_ok)


# ---- launchers -------------------------------------------------------------------------------


def _tiles(names, rows):
    return [dict(zip(names, row)) for row in rows]


# Candidates for the tuner (kernels/tuning.py), timed once per problem key on the device.
# Tiles with one pixel and several channels per thread: the eight tap offsets are shared by the
# thread's channels (sm_90 build: 34–38 instructions per output element; tiles with several pixels
# per thread need 50–70). bench/compile_kernels.py, every variant: no spills with 32-bit offsets
# (128–254 registers at the network's five levels); with 64-bit offsets (tensors past 2³¹
# elements) (32, 16, 2), (32, 32, 4) spill 1380 B and (128, 16, 8) 72 B.
_FWD_TILES = _tiles(("BLOCK_P", "BLOCK_C", "num_warps"),
                    [(32, 8, 2), (64, 8, 4), (32, 16, 4), (32, 16, 2), (32, 32, 4), (128, 16, 8)])
# The accumulator holds BLOCK_C·BLOCK_D·2·BLOCK_PIX floats: 32 or 64 per thread here (about 4 or
# 3 instructions per accumulated value in the sm_90 build, 69–246 registers; bench/compile_kernels.py,
# every variant: at most 40 B of spill stores — at the network's five levels 8 B for (64, 8, 2),
# 36–40 B for (64, 16, 4) in bfloat16 or with the fused index gradient, none for the rest;
# up to 28 B at other level counts and with 64-bit offsets). BLOCK_D
# 8 takes the benchmark's smooth map in one chunk per column tile (bands of 4–5 depths, up to 9),
# 4 in two, at half the channels per thread.
_BWD_TILES = _tiles(("BLOCK_PIX", "BLOCK_C", "BLOCK_D", "BLOCK_Z", "num_warps"),
                    [(64, 8, 4, 16, 4), (32, 8, 4, 16, 2), (64, 16, 4, 16, 4), (64, 8, 2, 16, 4),
                     (64, 4, 4, 16, 4), (64, 4, 8, 16, 4), (64, 8, 8, 16, 8)])
_IG_TILES = _tiles(("BLOCK_P", "BLOCK_C", "num_warps"), [(32, 8, 2), (64, 8, 4), (32, 16, 4), (32, 16, 2)])
# Small tiles under the interpreter, so the tests' tiny shapes cross several tiles, channel
# blocks, band chunks and zero chunks.
_INTERPRET_FWD = {"BLOCK_P": 16, "BLOCK_C": 4}
_INTERPRET_BWD = {"BLOCK_PIX": 8, "BLOCK_C": 4, "BLOCK_D": 4, "BLOCK_Z": 8}
_INTERPRET_IG = {"BLOCK_P": 16, "BLOCK_C": 4}
# a window row is 2·next_pow2(r) pixels in one tensor and 2r − 1 rows long: past 32 (an encoder
# level at 1/32 of the panorama) the reference serves better than a giant specialisation
MAX_KERNEL_REDUCTION = 32

_fwd = Tuned(_resample_fwd_kernel, _FWD_TILES, _INTERPRET_FWD)
_bwd = Tuned(_resample_bwd_kernel, _BWD_TILES, _INTERPRET_BWD)
_ig = Tuned(_resample_index_grad_kernel, _IG_TILES, _INTERPRET_IG)

KERNEL_DTYPES = (torch.float16, torch.bfloat16, torch.float32)
INDEX_GRAD_MODES = ("fused", "separate")
# How the non-deterministic path gets the index gradient; the GPU check times both
# (bench/bench_resample.py) and this holds the faster. "separate" until measured: in the sm_90
# build the fused pass costs ~290 instructions per window row for 8 channels of a pixel-column
# pair (every pixel is visited by its 2×2 columns) plus an atomic per pixel, column and channel
# block, against ~38 per pixel and channel for the per-pixel kernel.
DEFAULT_INDEX_GRAD = "separate"


def _next_pow2(n: int) -> int:
    return 1 << (int(n) - 1).bit_length()


def _empty(shape, like: torch.Tensor, dtype=None) -> torch.Tensor:
    return _no_fill(torch.empty, shape, dtype=dtype or like.dtype, device=like.device)


def _empty_like(t: torch.Tensor) -> torch.Tensor:
    return _no_fill(torch.empty_like, t)


def _no_fill(fn, *args, **kwargs):
    # Under torch.use_deterministic_algorithms(True) torch.empty fills its memory (NaN) unless
    # torch.utils.deterministic.fill_uninitialized_memory is off. These buffers are written in
    # full by the kernels (the tests poison them with NaN to prove it), so the fill would only
    # add one more write of each: 0.8 GB of volume gradients at the benchmark's batch 4.
    import torch.utils.deterministic as det

    if not (det.fill_uninitialized_memory and torch.are_deterministic_algorithms_enabled()):
        return fn(*args, **kwargs)
    det.fill_uninitialized_memory = False
    try:
        return fn(*args, **kwargs)
    finally:
        det.fill_uninitialized_memory = True


def _check_kernel_input(volumes, index, reductions):
    for i, (v, r) in enumerate(zip(volumes, reductions)):
        if v.dtype not in KERNEL_DTYPES:
            raise TypeError(f"volumes[{i}]: the Triton kernel takes float16/bfloat16/float32 (B, C, D, H/r, W/r), "
                            f"got {v.dtype}")
        if r > MAX_KERNEL_REDUCTION:
            raise ValueError(f"volumes[{i}]: the Triton kernel takes reductions up to {MAX_KERNEL_REDUCTION}, got "
                             f"r={r} (FASTSWEEP_BACKEND=reference runs any)")
    if index.dtype not in KERNEL_DTYPES:
        raise TypeError(f"index: the Triton kernel takes float16/bfloat16/float32 (B, H, W), got {index.dtype}")
    if index.device.type != "cuda" and not INTERPRET:
        raise RuntimeError(f"index: on {index.device} the Triton kernel needs TRITON_INTERPRET=1 set before triton "
                           "is imported (or FASTSWEEP_BACKEND=reference)")
    if index.shape[1] * index.shape[2] >= 2**31:
        raise ValueError(f"index: the Triton kernel takes fewer than 2^31 pixels per image, got {tuple(index.shape)}")


def _groups(items):
    return [items[i:i + MAX_LEVELS] for i in range(0, len(items), MAX_LEVELS)]


def _strides(t: torch.Tensor) -> tuple:
    # a size-1 axis is never stepped along: stride 0, so no offset arithmetic on it can overflow
    return tuple(0 if n == 1 else st for n, st in zip(t.shape, t.stride()))


def _offset_type(*tensors):
    """tl.int32 when every element offset of every tensor fits in 31 bits (cheaper addressing:
    one instruction per load), else tl.int64. The margin of _STEP_ROWS channel strides (axis 1)
    covers the kernels' pointer steps, BLOCK_C channels at a time, which may pass the end once."""
    top = max(sum((n - 1) * st for n, st in zip(t.shape, _strides(t)) if n > 0) + _STEP_ROWS * t.stride(1)
              for t in tensors if t is not None)
    return tl.int32 if top < _INT32_OFFSETS_BELOW else tl.int64


_STEP_ROWS = 64
assert all(cfg["BLOCK_C"] <= _STEP_ROWS for cfg in (*_FWD_TILES, *_BWD_TILES, *_IG_TILES, _INTERPRET_FWD,
                                                    _INTERPRET_BWD, _INTERPRET_IG))


_INT32_OFFSETS_BELOW = 2**31  # the tests lower it to run the int64 path on small tensors


def _gather_args(group) -> tuple:
    """LEVELS of the forward and index-gradient kernels, from [(volume, r, first channel)]."""
    return tuple((v, v.shape[1], v.shape[2], v.shape[3], v.shape[4], r, coff, *_strides(v)) for v, r, coff in group)


def _layout_key(v: torch.Tensor):
    return (v.is_contiguous(), v.is_contiguous(memory_format=torch.channels_last_3d))


def resample_forward(volumes, index: torch.Tensor, reductions, wrap_x: bool = True) -> torch.Tensor:
    """Launch the forward. volumes ``[(B, C_i, D_i, H/r_i, W/r_i)]`` fp16/bf16/fp32 (one dtype, any
    strides), index ``(B, H, W)`` fp16/bf16/fp32 -> ``(B, ΣC_i, H, W)`` contiguous, volumes' dtype.

    One launch per :data:`MAX_LEVELS` (8) levels: one for the network's five.

    Traffic: writes the output once (ΣC_i·elem bytes per pixel), reads the index once and
    gathers 8 voxels per output element, of which only the distinct ones need leave DRAM: about
    four depths per voxel column and channel for the benchmark's smooth map (a quarter of the
    output's bytes there).
    """
    volumes, index, rs = checks.resample_args(volumes, index, reductions)
    _check_kernel_input(volumes, index, rs)
    B, H, W = index.shape
    C_tot = sum(v.shape[1] for v in volumes)
    out = _empty((B, C_tot, H, W), volumes[0])
    if out.numel() == 0:
        return out
    levels, coff = [], 0
    for v, r in zip(volumes, rs):
        if v.shape[1] > 0:
            levels.append((v, r, coff))
        coff += v.shape[1]
    HW = H * W
    # a program walks all of its level's channels: the widest levels (longest programs) first
    levels.sort(key=lambda lv: -lv[0].shape[1])
    off_t = _offset_type(out, index, *volumes)
    for group in _groups(levels):
        args = (out, index, B, H, W, C_tot, *_strides(index), _gather_args(group))
        flags = {"WRAP": bool(wrap_x), "NUM_LEVELS": len(group), "OFF_T": off_t}
        key = ("fwd", B, H, W, tuple((tuple(v.shape[1:]), r, _layout_key(v)) for v, r, _ in group), out.dtype,
               index.dtype, bool(wrap_x), str(off_t))
        n = len(group)

        def grid(cfg, n=n):
            return (n * B * triton.cdiv(HW, cfg["BLOCK_P"]),)

        _fwd(key, grid, args, flags)
    return out


def _launch_index_grad(gi32, grad, index, group, wrap_x, accumulate, off_t):
    B, H, W = index.shape
    args = (gi32, grad, *_strides(grad), index, *_strides(index), B, H, W, _gather_args(group))
    flags = {"WRAP": bool(wrap_x), "NUM_LEVELS": len(group), "ACCUMULATE": bool(accumulate), "OFF_T": off_t}
    key = ("ig", B, H, W, tuple((tuple(v.shape[1:]), r, _layout_key(v)) for v, r, _ in group), grad.dtype,
           index.dtype, bool(wrap_x), bool(accumulate), str(off_t))
    _ig(key, lambda cfg: (triton.cdiv(H * W, cfg["BLOCK_P"]), B), args, flags)


def _will_time(tuned: Tuned, key, t: torch.Tensor) -> bool:
    """Whether this launch makes the tuner time its candidates (many launches) first."""
    if INTERPRET or getattr(tuned, "_forced", None) is not None or torch.cuda.is_current_stream_capturing():
        return False
    return key not in tuned.cache and (t.get_device(), key) not in tuned.cache


def _launch_volume_grads(grad, index, group, gi32, wrap_x, off_t):
    """group: [(volume, r, first channel, its gradient)], the widest windows first."""
    B, H, W = index.shape
    levels = tuple((v, *_strides(v), gv, *_strides(gv), v.shape[1], v.shape[2], v.shape[3], v.shape[4], coff)
                   for v, r, coff, gv in group)
    rs = [r for _, r, _, _ in group]
    ig = gi32 is not None
    flags = dict(RS=tuple(rs), NUM_LEVELS=len(group), WRAP=bool(wrap_x), IG=ig, OFF_T=off_t)
    shapes = [(v.shape[1], v.shape[3], v.shape[4]) for v, _, _, _ in group]

    def grid(cfg):
        return (sum(B * h * triton.cdiv(c, cfg["BLOCK_C"]) * triton.cdiv(w, max(cfg["BLOCK_PIX"] // _next_pow2(r), 1))
                    for (c, h, w), r in zip(shapes, rs)),)

    key = ("bwd", B, H, W, tuple((tuple(v.shape[1:]), r, _layout_key(v)) for v, r, _, _ in group), grad.dtype,
           index.dtype, bool(wrap_x), ig, str(off_t))

    def args(gi):
        return (grad, *_strides(grad), index, *_strides(index), gi if ig else index, B, H, W, levels)

    if ig and _will_time(_bwd, key, grad):
        # the tuner launches the kernel many times: let its atomics land in a scratch map
        _bwd(key, grid, args(torch.zeros_like(gi32)), flags)
    _bwd(key, grid, args(gi32), flags)


def resample_backward(grad: torch.Tensor, volumes, index: torch.Tensor, reductions, wrap_x: bool = True,
                      volume_grads=None, index_grad: bool = True, index_grad_mode: str | None = None):
    """Launch the backward. grad ``(B, ΣC_i, H, W)`` (any strides), the forward's volumes and
    index -> (``[(B, C_i, D_i, H_i, W_i)]`` volume gradients in the volumes' dtype and layout,
    ``(B, H, W)`` index gradient in the index's dtype).

    ``volume_grads[i]`` False skips level i's gradient (None in its place); ``index_grad`` False
    skips the index gradient (None). ``index_grad_mode``: "fused" (atomics in the volume-gradient
    kernel) or "separate" (a per-pixel kernel, deterministic); None = "separate" when
    ``torch.are_deterministic_algorithms_enabled()``, else :data:`DEFAULT_INDEX_GRAD`.
    The volume gradients are deterministic either way.

    Traffic: every volume gradient written once (zeros included, no fill pass); the incoming
    gradient read by the two voxel rows each pixel row feeds, once per pass over the depth band
    (from DRAM once, the rest from L1/L2), the index likewise per level; the index gradient adds
    4 bytes per pixel written, plus with "separate" one more read of the incoming gradient and the
    8 taps per element (the forward's voxels).
    """
    volumes, index, rs = checks.resample_args(volumes, index, reductions)
    _check_kernel_input(volumes, index, rs)
    B, H, W = index.shape
    C_tot = sum(v.shape[1] for v in volumes)
    if tuple(grad.shape) != (B, C_tot, H, W):
        raise ValueError(f"grad: expected shape ({B}, {C_tot}, {H}, {W}), got {tuple(grad.shape)}")
    if grad.device != index.device:
        raise ValueError(f"grad: expected device {index.device}, got {grad.device}")
    if volume_grads is None:
        volume_grads = [True] * len(volumes)
    if index_grad_mode is None:
        index_grad_mode = "separate" if torch.are_deterministic_algorithms_enabled() else DEFAULT_INDEX_GRAD
    if index_grad_mode not in INDEX_GRAD_MODES:
        raise ValueError(f"index_grad_mode: expected one of {INDEX_GRAD_MODES}, got {index_grad_mode!r}")
    g_vols = [_empty_like(v) if need else None for v, need in zip(volumes, volume_grads)]
    with_vg, without_vg, coff = [], [], 0
    for v, r, gv in zip(volumes, rs, g_vols):
        if v.shape[1] > 0 and v.numel() > 0:
            (with_vg if gv is not None else without_vg).append((v, r, coff, gv))
        coff += v.shape[1]
    if B * H * W == 0:
        return g_vols, (_empty_like(index) if index_grad else None)
    fused = index_grad and index_grad_mode == "fused"
    gi32 = None
    if fused:
        gi32 = torch.zeros((B, H, W), dtype=torch.float32, device=index.device)
    elif index_grad:
        gi32 = _empty((B, H, W), index, torch.float32)
    off_t = _offset_type(grad, index, gi32, *volumes, *g_vols)
    # the widest windows (largest r) make the longest programs: start them first
    with_vg.sort(key=lambda lv: -lv[1])
    for group in _groups(with_vg):
        _launch_volume_grads(grad, index, group, gi32 if fused else None, wrap_x, off_t)
    if index_grad:
        rest = without_vg if fused else with_vg + without_vg
        for n, group in enumerate(_groups([(v, r, coff) for v, r, coff, _ in rest])):
            _launch_index_grad(gi32, grad, index, group, wrap_x, fused or n > 0, off_t)
        if not rest and not fused:
            gi32.zero_()  # no level with channels: the index gradient is zero
    g_index = None
    if index_grad:
        g_index = gi32 if index.dtype == torch.float32 else gi32.to(index.dtype)
    return g_vols, g_index
