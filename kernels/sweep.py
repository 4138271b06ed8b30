"""Triton kernels of SPEC §2.1: the spherical sweep gather, forward and backward.

A *sampling point* is (camera k, sphere i, output pixel y·W + x). Mode (a) reads its
feature-pixel coordinates from a grid ``(G, K, N, H, W, 2)``; mode (b) (``RIG``) projects it
inside the kernel from the rig packed by :func:`fastsweep.reference.sweep.pack_rig`, in float64,
in the packed feature-pixel convention (its divisors; ``"omnimvs"`` also drops points with a
negative image coordinate), and rounds ``(u, v)`` to float32 exactly where
:func:`fastsweep.sweep_grid` rounds its float32 grid: both modes then sample the same points and
share every line after the coordinates.

Forward: a program owns BLOCK_P consecutive output pixels of one camera (and grid batch) and a
chunk of BLOCK_D spheres, one pixel per thread. Per sphere it computes the four taps and gathers
them for every (batch, channel) block that shares this grid, storing straight into the
camera-major ``(B, K·C, N, H, W)`` layout (each warp store 32 consecutive pixels). The tuner also
tries the spheres inside the channel blocks (``C_OUTER``): consecutive spheres hit nearly the same
feature pixels (far spheres differ by less than a pixel), so a block's taps re-read from L1, at
the price of recomputing the taps per block.

Backward to the features, two paths:

* ``atomic`` (fast, the default): the forward's traversal; per tap slot the program keeps the
  running sum for the feature pixel that slot hit at the previous sphere and adds it to the
  float32 accumulator only when the pixel changes: fewer atomics than one per tap, no inverse
  map. Float atomics make the result's last bits depend on their order.
* ``gather`` (deterministic, used whenever ``torch.are_deterministic_algorithms_enabled()``): an
  inverse map, for every feature pixel the (point, tap) pairs that read it in a stable-sorted CSR
  (built on the device and cached by the geometry's contents, see "the inverse map" below), turns
  the scatter into a gather that writes every gradient element once, summing in a fixed order (no
  zero fill). In mode (b) the gather re-projects each point from its index: the map holds 4 bytes
  per tap, no coordinates.

The coordinate, tap and run-length helpers (``coords``, ``point_taps``, ``run_add_taps``,
``map_entry``, ...) and the inverse map are public: ``kernels/sweep_conv.py`` samples its points
with them (one projection code for both ops).

All offsets are int64 (volumes past 2³¹ elements index correctly).
"""

from __future__ import annotations

import weakref
from collections import OrderedDict

import torch
import triton
import triton.language as tl

from fastsweep import checks
from fastsweep.kernels.tuning import INTERPRET, Tuned
from fastsweep.reference.sweep import COEF, DIVISORS, INTRINSICS, MODEL, PIXELS, THETA_MAX, R, T

#: the backward used outside deterministic mode: "atomic" or "gather" (the GPU check times both)
FAST_BACKWARD = "atomic"
#: layout of the atomic path's float32 accumulator: "features" (the gradient's own layout: no
#: copy when the features are float32), "channels_last" or "contiguous" (then copied into it)
ACC_LAYOUT = "features"

assert (MODEL, T, R, THETA_MAX, PIXELS, DIVISORS, INTRINSICS, COEF) == (0, 4, 7, 17, 21, 22, 24, 30), \
    "_project reads the packed rig's columns (reference/sweep.py) by these numbers: update it"


# ---- float64 projection (mode b) -------------------------------------------------------------
# Python float literals in a Triton kernel are float32 constants: every inexact float64 constant
# below is made with tl.full(..., tl.float64).


@triton.jit
def _atan_f64(x):
    # fdlibm's s_atan.c, branch-free: atan(|x|) = atan(c) + atan((|x| − c)/(1 + c·|x|)) for
    # c ∈ {0, 0.5, 1, 1.5, ∞}, then an odd polynomial of degree 23; < 1 ulp in float64.
    ax = tl.abs(x)
    c0 = ax < 0.4375
    c1 = ax < 0.6875
    c2 = ax < 1.1875
    c3 = ax < 2.4375
    safe = tl.where(ax == 0.0, 1.0, ax)
    af = tl.where(c3, ax, 1.0)  # the unselected reductions stay finite (no inf/inf)
    xr = tl.where(c0, ax, tl.where(c1, (2.0 * af - 1.0) / (2.0 + af),
                                   tl.where(c2, (af - 1.0) / (af + 1.0),
                                            tl.where(c3, (af - 1.5) / (1.0 + 1.5 * af), -1.0 / safe))))
    hi = tl.where(c1, tl.full([], 4.63647609000806093515e-01, tl.float64),
                  tl.where(c2, tl.full([], 7.85398163397448278999e-01, tl.float64),
                           tl.where(c3, tl.full([], 9.82793723247329054082e-01, tl.float64),
                                    tl.full([], 1.57079632679489655800e+00, tl.float64))))
    lo = tl.where(c1, tl.full([], 2.26987774529616870924e-17, tl.float64),
                  tl.where(c2, tl.full([], 3.06161699786838301793e-17, tl.float64),
                           tl.where(c3, tl.full([], 1.39033110312309984516e-17, tl.float64),
                                    tl.full([], 6.12323399573676603587e-17, tl.float64))))
    z = xr * xr
    w = z * z
    s1 = z * (tl.full([], 3.33333333333329318027e-01, tl.float64) + w * (
        tl.full([], 1.42857142725034663711e-01, tl.float64) + w * (
            tl.full([], 9.09088713343650656196e-02, tl.float64) + w * (
                tl.full([], 6.66107313738753120669e-02, tl.float64) + w * (
                    tl.full([], 4.97687799461593236017e-02, tl.float64) + w * (
                        tl.full([], 1.62858201153657823623e-02, tl.float64)))))))
    s2 = w * (tl.full([], -1.99999999998764832476e-01, tl.float64) + w * (
        tl.full([], -1.11111104054623557880e-01, tl.float64) + w * (
            tl.full([], -7.69187620504482999495e-02, tl.float64) + w * (
                tl.full([], -5.83357013379057348645e-02, tl.float64) + w * (
                    tl.full([], -3.65315727442169155270e-02, tl.float64))))))
    s = s1 + s2
    res = tl.where(c0, xr - xr * s, hi - ((xr * s - lo) - xr))
    return tl.where(x < 0.0, -res, res)


@triton.jit
def _horner(COEF, x, NCOEF: tl.constexpr):
    # Σ coef_j x^j, highest first, as cameras._horner (zero-padded leading terms change no bit)
    acc = tl.zeros_like(x) + tl.load(COEF + (NCOEF - 1))
    for j in tl.static_range(1, NCOEF):
        acc = acc * x + tl.load(COEF + (NCOEF - 1 - j))
    return acc


@triton.jit
def _project(CAM, q, rx, ry, rz, NCOEF: tl.constexpr):
    """Camera row ``CAM`` (packed rig), inverse depth q, rig-frame rays -> (u, v) float32
    feature pixels, NaN outside the field of view; float64 throughout, as sweep_grid."""
    half_pi = tl.full([], 1.57079632679489655800e+00, tl.float64)
    # the point r/q seen from the camera: R_kᵀ(r − q·t_k) (q = 0: the ray direction alone)
    dx = rx - q * tl.load(CAM + 4)
    dy = ry - q * tl.load(CAM + 5)
    dz = rz - q * tl.load(CAM + 6)
    X = dx * tl.load(CAM + 7) + dy * tl.load(CAM + 10) + dz * tl.load(CAM + 13)
    Y = dx * tl.load(CAM + 8) + dy * tl.load(CAM + 11) + dz * tl.load(CAM + 14)
    Z = dx * tl.load(CAM + 9) + dy * tl.load(CAM + 12) + dz * tl.load(CAM + 15)
    r = tl.sqrt(X * X + Y * Y)  # float64: sqrt.rn.f64 (the fast path is float32's)
    on_axis = r == 0.0
    safe_r = tl.where(on_axis, 1.0, r)
    p0 = tl.load(CAM + 24)
    p1 = tl.load(CAM + 25)
    p2 = tl.load(CAM + 26)
    p3 = tl.load(CAM + 27)
    p4 = tl.load(CAM + 28)
    if tl.load(CAM + 0) == 0.0:
        # OCam (SPEC §1): θ = atan2(−Z, r) (r ≥ 0), ρ = Σ a_i θ^i, x = Y/r·ρ, y = X/r·ρ,
        # row = c·x + d·y + row_c, col = e·x + y + col_c
        t = _atan_f64(-Z / safe_r)
        theta = tl.where(on_axis, tl.where(Z > 0.0, -half_pi, tl.where(Z < 0.0, half_pi, 0.0)), t)
        scale = tl.where(on_axis, 0.0, _horner(CAM + 30, theta, NCOEF) / safe_r)
        xo = Y * scale
        yo = X * scale
        row = p0 * xo + p1 * yo + p3
        col = p2 * xo + yo + p4
    else:
        # Kannala–Brandt: θ = atan2(r, Z), θ_d = Σ c_i θ^i, (x', y') = θ_d/r·(X, Y),
        # u = fx(x' + α·y') + cx, v = fy·y' + cy
        a = _atan_f64(r / tl.where(Z == 0.0, 1.0, tl.abs(Z)))
        pi = tl.full([], 3.14159265358979311600e+00, tl.float64)
        pi_lo = tl.full([], 1.22464679914735317720e-16, tl.float64)
        theta = tl.where(Z > 0.0, a, tl.where(Z < 0.0, pi - (a - pi_lo), tl.where(r > 0.0, half_pi, 0.0)))
        scale = tl.where(on_axis, 0.0, _horner(CAM + 30, theta, NCOEF) / safe_r)
        xd = X * scale
        yd = Y * scale
        col = p0 * (xd + p4 * yd) + p2
        row = p1 * yd + p3
    finite = (tl.abs(X) < float("inf")) & (tl.abs(Y) < float("inf")) & (tl.abs(Z) < float("inf"))
    invalid = (theta > tl.load(CAM + 17)) | (on_axis & (Z <= 0.0)) | ~finite
    # feature pixels (fastsweep.geometry.image_to_feature_pixels): the packed divisors, the stride
    # for "centre"; "omnimvs" (code 1) also drops points with a negative image coordinate
    if tl.load(CAM + 21) != 0.0:
        invalid = invalid | (col < 0.0) | (row < 0.0)
    u = tl.where(invalid, float("nan"), (col / tl.load(CAM + 22)).to(tl.float32))
    v = tl.where(invalid, float("nan"), (row / tl.load(CAM + 23)).to(tl.float32))
    return u, v


@triton.jit
def _rays(RAYS, pix, mask):
    # rays (H, W, 3) float64 contiguous: pixel y·W + x
    rx = tl.load(RAYS + pix * 3, mask=mask, other=0.0)
    ry = tl.load(RAYS + pix * 3 + 1, mask=mask, other=0.0)
    rz = tl.load(RAYS + pix * 3 + 2, mask=mask, other=1.0)
    return rx, ry, rz


@triton.jit
def _grid_uv(GRID, point, mask, COORD64: tl.constexpr):
    # grid (G, K, N, H, W, 2) contiguous, point = ((g·K + k)·N + i)·H·W + pixel
    u = tl.load(GRID + point * 2, mask=mask, other=float("nan"))
    v = tl.load(GRID + point * 2 + 1, mask=mask, other=float("nan"))
    if COORD64:
        u = u.to(tl.float64)
        v = v.to(tl.float64)
    else:
        u = u.to(tl.float32)
        v = v.to(tl.float32)
    return u, v


@triton.jit
def coords(GRID, CAM, q, RAYS, point, pix, mask, RIG: tl.constexpr, COORD64: tl.constexpr,
           NCOEF: tl.constexpr):
    # q: the sphere's inverse depth (mode b; unused in mode a)
    if RIG:
        rx, ry, rz = _rays(RAYS, pix, mask)
        u, v = _project(CAM, q, rx, ry, rz, NCOEF)
    else:
        u, v = _grid_uv(GRID, point, mask, COORD64)
    return u, v


@triton.jit
def sphere_q(Q, i, RIG: tl.constexpr):
    q = 0.0
    if RIG:
        q = tl.load(Q + i)
    return q


# ---- bilinear taps (the reference's bilinear_taps, SPEC §2.1) ----------------------------------


@triton.jit
def taps(u, v, h, w):
    """(u, v) -> top-left tap (iu, iv) int32, the four weights float32 (0 outside the map) and
    the four inside flags, in the order (u0, v0), (u0+1, v0), (u0, v0+1), (u0+1, v0+1)."""
    ok = (u == u) & (v == v) & (tl.abs(u) < float("inf")) & (tl.abs(v) < float("inf"))
    # beyond a pixel outside the map both taps are outside: clamping keeps floor() finite
    u = tl.minimum(tl.maximum(tl.where(ok, u, -2.0), -2.0), w + 1.0)
    v = tl.minimum(tl.maximum(tl.where(ok, v, -2.0), -2.0), h + 1.0)
    u0 = tl.floor(u)
    v0 = tl.floor(v)
    fu = u - u0
    fv = v - v0
    gu = 1.0 - fu
    gv = 1.0 - fv
    iu = u0.to(tl.int32)
    iv = v0.to(tl.int32)
    inu0 = (iu >= 0) & (iu < w)
    inu1 = (iu >= -1) & (iu < w - 1)
    inv0 = (iv >= 0) & (iv < h)
    inv1 = (iv >= -1) & (iv < h - 1)
    m00 = inu0 & inv0
    m01 = inu1 & inv0
    m10 = inu0 & inv1
    m11 = inu1 & inv1
    w00 = tl.where(m00, gu * gv, 0.0).to(tl.float32)
    w01 = tl.where(m01, fu * gv, 0.0).to(tl.float32)
    w10 = tl.where(m10, gu * fv, 0.0).to(tl.float32)
    w11 = tl.where(m11, fu * fv, 0.0).to(tl.float32)
    return iu, iv, w00, w01, w10, w11, m00, m01, m10, m11


@triton.jit
def tap_offset(iu, iv, du: tl.constexpr, dv: tl.constexpr, h, w, s_h, s_w):
    # clamped so that even a masked-off address stays inside the map
    uu = tl.minimum(tl.maximum(iu + du, 0), w - 1).to(tl.int64)
    vv = tl.minimum(tl.maximum(iv + dv, 0), h - 1).to(tl.int64)
    return vv * s_h + uu * s_w


@triton.jit
def _gather_tap(F, rows, mrows, off, m, wgt):
    # tiles are (pixels × rows), pixels first: with no provable contiguity either way (channel-
    # first features), Triton puts the lanes along the first axis, neighbouring pixels. The
    # offset stays a clamped multiple of the strides (a sentinel would hide the alignment that
    # lets channels-last rows load as vectors); the mask says inside or not.
    f = tl.load(F + off[:, None] + rows[None, :], mask=m[:, None] & mrows[None, :], other=0.0)
    return f.to(tl.float32) * wgt[:, None]


@triton.jit
def _row_tile(BLOCK_B: tl.constexpr, BLOCK_C: tl.constexpr):
    # a tile's rows are (batch, channel) pairs, channel fastest: with a unit channel stride
    # (channels-last features) a row block is contiguous in memory
    r = tl.arange(0, BLOCK_B * BLOCK_C)
    if BLOCK_B == 1:  # keeps the channel offsets provably contiguous (vector loads)
        return tl.zeros_like(r).to(tl.int64), r.to(tl.int64)
    return (r // BLOCK_C).to(tl.int64), (r % BLOCK_C).to(tl.int64)


@triton.jit
def _row_block(b0, c0, ob, oc, g, k, BPG, C, s_b, s_k, s_c):
    # the block's rows: batch b (of grid batch g), channel cc, their mask and feature offsets
    bb = b0 + ob
    b = g * BPG + bb
    cc = c0 + oc
    return b, cc, (bb < BPG) & (cc < C), b * s_b + k * s_k + cc * s_c


@triton.jit
def point_tile(HW, N, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr):
    # grid = (pixel tiles, sphere chunks, ...); int64 from here on
    pix = tl.program_id(0).to(tl.int64) * BLOCK_P + tl.arange(0, BLOCK_P).to(tl.int64)
    d0 = tl.program_id(1) * BLOCK_D
    d1 = tl.minimum(d0 + BLOCK_D, N)
    return pix, pix < HW, d0, d1


# ---- forward -----------------------------------------------------------------------------------


@triton.jit
def point_taps(GRID, CAM, Q, RAYS, point, i, pix, mask_p, h, w, s_h, s_w, RIG: tl.constexpr,
               COORD64: tl.constexpr, NCOEF: tl.constexpr):
    u, v = coords(GRID, CAM, sphere_q(Q, i, RIG), RAYS, point, pix, mask_p, RIG, COORD64, NCOEF)
    iu, iv, w00, w01, w10, w11, m00, m01, m10, m11 = taps(u, v, h, w)
    return (tap_offset(iu, iv, 0, 0, h, w, s_h, s_w), tap_offset(iu, iv, 1, 0, h, w, s_h, s_w),
            tap_offset(iu, iv, 0, 1, h, w, s_h, s_w), tap_offset(iu, iv, 1, 1, h, w, s_h, s_w),
            m00, m01, m10, m11, w00, w01, w10, w11)


@triton.jit
def _fwd_rows(F, OUT, rows, mrows, dst, pix, mask_p, o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11):
    acc = _gather_tap(F, rows, mrows, o00, m00, w00)
    acc += _gather_tap(F, rows, mrows, o01, m01, w01)
    acc += _gather_tap(F, rows, mrows, o10, m10, w10)
    acc += _gather_tap(F, rows, mrows, o11, m11, w11)
    tl.store(OUT + pix[:, None] + dst[None, :], acc.to(OUT.dtype.element_ty), mask=mask_p[:, None] & mrows[None, :])


@triton.jit
def _sweep_fwd_kernel(
    F,  # *fp16/bf16/fp32: features (B, K, C, h, w), any strides
    OUT,  # *out dtype: (B, K·C, N, H, W) contiguous
    GRID, CAMS, Q, RAYS,  # mode (a): grid (G, K, N, H, W, 2); mode (b): rig rows, q (N,), rays (H, W, 3) f64
    K, C, N, HW, h, w, BPG, NPARAM,  # BPG: batches per grid batch (B or 1)
    s_b, s_k, s_c, s_h, s_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr,
    BLOCK_B: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr,
    C_OUTER: tl.constexpr,
):
    # C_OUTER: the sphere loop inside the (batch, channel) blocks, so that one block's taps at
    # consecutive spheres (< 1 px apart) hit L1; the taps are recomputed per block. Otherwise the
    # taps are computed once per sphere and every block gathers them.
    kg = tl.program_id(2).to(tl.int64)  # g·K + k
    k = kg % K
    g = kg // K
    pix, mask_p, d0, d1 = point_tile(HW, N, BLOCK_P, BLOCK_D)
    CAM = CAMS + k * NPARAM
    ob, oc = _row_tile(BLOCK_B, BLOCK_C)
    if C_OUTER:
        for b0 in range(0, BPG, BLOCK_B):
            for c0 in range(0, C, BLOCK_C):
                b, cc, mrows, rows = _row_block(b0, c0, ob, oc, g, k, BPG, C, s_b, s_k, s_c)
                for i in range(d0, d1):
                    o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11 = point_taps(
                        GRID, CAM, Q, RAYS, (kg * N + i) * HW + pix, i, pix, mask_p, h, w, s_h, s_w, RIG, COORD64,
                        NCOEF)
                    _fwd_rows(F, OUT, rows, mrows, (((b * K + k) * C + cc) * N + i) * HW, pix, mask_p,
                              o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11)
    else:
        for i in range(d0, d1):
            o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11 = point_taps(
                GRID, CAM, Q, RAYS, (kg * N + i) * HW + pix, i, pix, mask_p, h, w, s_h, s_w, RIG, COORD64, NCOEF)
            for b0 in range(0, BPG, BLOCK_B):
                for c0 in range(0, C, BLOCK_C):
                    b, cc, mrows, rows = _row_block(b0, c0, ob, oc, g, k, BPG, C, s_b, s_k, s_c)
                    _fwd_rows(F, OUT, rows, mrows, (((b * K + k) * C + cc) * N + i) * HW, pix, mask_p,
                              o00, o01, o10, o11, m00, m01, m10, m11, w00, w01, w10, w11)


# ---- backward, atomic --------------------------------------------------------------------------


@triton.jit
def run_add(ACC, arow, mc, cur, live, acc, new, new_live, wgt, gr):
    # a slot that moves to another feature pixel adds what it summed for the previous one. The
    # offsets stay clamped multiples of the strides (alignment: channels-last accumulators take
    # vector atomics); `live` says whether the slot's pixel lies inside the map.
    moved = (new != cur) | (new_live != live)
    tl.atomic_add(ACC + cur[:, None] + arow[None, :], acc, mask=(moved & live)[:, None] & mc[None, :], sem="relaxed")
    contrib = wgt[:, None] * gr
    return new, new_live, tl.where(moved[:, None], contrib, acc + contrib)


@triton.jit
def run_slots(BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr):
    # the four tap slots of the run-length scatter: feature-pixel offsets, inside flags, sums
    off0 = tl.zeros([BLOCK_P], tl.int64)
    dead = off0 != off0
    acc = tl.zeros([BLOCK_P, BLOCK_C], tl.float32)
    return off0, off0, off0, off0, dead, dead, dead, dead, acc, acc, acc, acc


@triton.jit
def run_add_taps(ACC, arow, mc, cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3,
                 u, v, mask_p, gr, h, w, a_h, a_w):
    """One point's gradient ``gr (BLOCK_P, BLOCK_C)`` into its four bilinear taps at ``(u, v)``
    (slots from :func:`run_slots`); ACC is the float32 feature-gradient accumulator."""
    iu, iv, w00, w01, w10, w11, m00, m01, m10, m11 = taps(u, v, h, w)
    cur0, live0, acc0 = run_add(ACC, arow, mc, cur0, live0, acc0, tap_offset(iu, iv, 0, 0, h, w, a_h, a_w),
                                m00 & mask_p, w00, gr)
    cur1, live1, acc1 = run_add(ACC, arow, mc, cur1, live1, acc1, tap_offset(iu, iv, 1, 0, h, w, a_h, a_w),
                                m01 & mask_p, w01, gr)
    cur2, live2, acc2 = run_add(ACC, arow, mc, cur2, live2, acc2, tap_offset(iu, iv, 0, 1, h, w, a_h, a_w),
                                m10 & mask_p, w10, gr)
    cur3, live3, acc3 = run_add(ACC, arow, mc, cur3, live3, acc3, tap_offset(iu, iv, 1, 1, h, w, a_h, a_w),
                                m11 & mask_p, w11, gr)
    return cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3


@triton.jit
def run_flush(ACC, arow, mc, cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3):
    # what the slots still hold, added at the end of the program's run
    off0 = tl.zeros_like(cur0)
    dead = off0 != off0
    zw = tl.zeros(cur0.shape, tl.float32)
    zero = tl.zeros_like(acc0)
    run_add(ACC, arow, mc, cur0, live0, acc0, off0, dead, zw, zero)
    run_add(ACC, arow, mc, cur1, live1, acc1, off0, dead, zw, zero)
    run_add(ACC, arow, mc, cur2, live2, acc2, off0, dead, zw, zero)
    run_add(ACC, arow, mc, cur3, live3, acc3, off0, dead, zw, zero)


@triton.jit
def _sweep_bwd_atomic_kernel(
    GRAD,  # *any float: incoming gradient (B, K·C, N, H, W), any strides
    ACC,  # *fp32: feature-gradient accumulator (B, K, C, h, w), zero-filled, any strides
    GRID, CAMS, Q, RAYS,
    B, K, C, N, HW, W, h, w, BPG, NPARAM,
    g_b, g_c, g_n, g_h, g_w,
    a_b, a_k, a_c, a_h, a_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr,
    BLOCK_C: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr,
):
    # axis 2 = (k·B + b)·NCB + channel block: one camera's accumulator at a time stays in L2
    NCB = tl.cdiv(C, BLOCK_C)
    z = tl.program_id(2).to(tl.int64)
    cb = z % NCB
    kb = z // NCB
    b = kb % B
    k = kb // B
    g = b // BPG
    kg = g * K + k
    pix, mask_p, d0, d1 = point_tile(HW, N, BLOCK_P, BLOCK_D)
    CAM = CAMS + k * NPARAM
    gpix = (pix // W) * g_h + (pix % W) * g_w
    cc = cb * BLOCK_C + tl.arange(0, BLOCK_C).to(tl.int64)
    mc = cc < C
    grow = b * g_b + (k * C + cc) * g_c
    arow = b * a_b + k * a_k + cc * a_c
    m2 = mask_p[:, None] & mc[None, :]
    cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3 = run_slots(BLOCK_P, BLOCK_C)
    for i in range(d0, d1):
        u, v = coords(GRID, CAM, sphere_q(Q, i, RIG), RAYS, (kg * N + i) * HW + pix, pix, mask_p, RIG, COORD64,
                      NCOEF)
        gr = tl.load(GRAD + (i * g_n + gpix)[:, None] + grow[None, :], mask=m2, other=0.0).to(tl.float32)
        cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3 = run_add_taps(
            ACC, arow, mc, cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3,
            u, v, mask_p, gr, h, w, a_h, a_w)
    run_flush(ACC, arow, mc, cur0, cur1, cur2, cur3, live0, live1, live2, live3, acc0, acc1, acc2, acc3)


# ---- backward, inverse map + gather (deterministic) --------------------------------------------


@triton.jit
def _sweep_keys_kernel(
    KEYS,  # *int32/int64: (G, K, N, H, W, 4) the feature pixel (g·K + k)·h·w + v·w + u each tap reads
    GRID, CAMS, Q, RAYS,
    K, N, HW, h, w, NPARAM, SENTINEL,  # SENTINEL (= G·K·h·w, sorts last): a tap outside the map
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr,
    BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr,
):
    kg = tl.program_id(2).to(tl.int64)
    k = kg % K
    pix, mask_p, d0, d1 = point_tile(HW, N, BLOCK_P, BLOCK_D)
    CAM = CAMS + k * NPARAM
    base = kg * h * w
    for i in range(d0, d1):
        point = (kg * N + i) * HW + pix
        u, v = coords(GRID, CAM, sphere_q(Q, i, RIG), RAYS, point, pix, mask_p, RIG, COORD64, NCOEF)
        iu, iv, w00, w01, w10, w11, m00, m01, m10, m11 = taps(u, v, h, w)
        dst = KEYS + point * 4
        ty = KEYS.dtype.element_ty
        tl.store(dst, tl.where(m00, base + tap_offset(iu, iv, 0, 0, h, w, w, 1), SENTINEL).to(ty), mask=mask_p)
        tl.store(dst + 1, tl.where(m01, base + tap_offset(iu, iv, 1, 0, h, w, w, 1), SENTINEL).to(ty), mask=mask_p)
        tl.store(dst + 2, tl.where(m10, base + tap_offset(iu, iv, 0, 1, h, w, w, 1), SENTINEL).to(ty), mask=mask_p)
        tl.store(dst + 3, tl.where(m11, base + tap_offset(iu, iv, 1, 1, h, w, w, 1), SENTINEL).to(ty), mask=mask_p)


@triton.jit
def map_entry(ENT, start, e, cnt, mj, kg, N, HW, h, w, GRID, CAM, Q, RAYS, RIG: tl.constexpr, COORD64: tl.constexpr,
              NCOEF: tl.constexpr):
    """The e-th inverse-map entry of each feature pixel of the block (mask ``mj``): whether it
    exists, its point's sphere i and output pixel, and the bilinear weight of its tap there
    (the point re-sampled from the grid or re-projected)."""
    me = mj & (e < cnt)
    ent = tl.load(ENT + start + e, mask=me, other=0).to(tl.int64)
    point = ent // 4
    tap = ent % 4
    p = point - kg * N * HW
    i = p // HW
    pix = p % HW
    q = 0.0
    if RIG:
        q = tl.load(Q + i, mask=me, other=0.0)
    u, v = coords(GRID, CAM, q, RAYS, point, pix, me, RIG, COORD64, NCOEF)
    iu, iv, w00, w01, w10, w11, m00, m01, m10, m11 = taps(u, v, h, w)
    return me, i, pix, tl.where(tap == 0, w00, tl.where(tap == 1, w01, tl.where(tap == 2, w10, w11)))


@triton.jit
def _sweep_bwd_gather_kernel(
    DF,  # *features dtype: feature gradient (B, K, C, h, w), any strides, written once
    GRAD,  # *any float: incoming gradient (B, K·C, N, H, W), any strides
    ROWPTR,  # *int64: (G·K·h·w + 1) CSR row starts
    ENT,  # *int32/int64: entries ((g·K + k)·N·H·W + point)·4 + tap, sorted by feature pixel
    OK,  # *int32 (1,): 0 when the map is not the geometry's (see inverse_map): NaN is written
    GRID, CAMS, Q, RAYS,
    K, C, N, HW, W, h, w, BPG, NPARAM,
    g_b, g_c, g_n, g_h, g_w,
    t_b, t_k, t_c, t_h, t_w,
    RIG: tl.constexpr, COORD64: tl.constexpr, NCOEF: tl.constexpr,
    BLOCK_B: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_J: tl.constexpr,
):
    kg = tl.program_id(1).to(tl.int64)
    k = kg % K
    g = kg // K
    hw = h * w
    offs = tl.program_id(0).to(tl.int64) * BLOCK_J + tl.arange(0, BLOCK_J).to(tl.int64)
    mj = offs < hw
    start = tl.load(ROWPTR + kg * hw + offs, mask=mj, other=0)
    cnt = tl.load(ROWPTR + kg * hw + offs + 1, mask=mj, other=0) - start
    n_max = tl.max(cnt, 0)
    dst = (offs // w) * t_h + (offs % w) * t_w
    CAM = CAMS + k * NPARAM
    ok = tl.load(OK) != 0
    ob, oc = _row_tile(BLOCK_B, BLOCK_C)
    for b0 in range(0, BPG, BLOCK_B):
        for c0 in range(0, C, BLOCK_C):
            b, cc, mrows, rows = _row_block(b0, c0, ob, oc, g, k, BPG, C, t_b, t_k, t_c)
            grow = b * g_b + (k * C + cc) * g_c
            acc = tl.zeros([BLOCK_J, BLOCK_B * BLOCK_C], tl.float32)
            for e in range(0, n_max):
                me, i, pix, wgt = map_entry(ENT, start, e, cnt, mj, kg, N, HW, h, w, GRID, CAM, Q, RAYS, RIG, COORD64,
                                            NCOEF)
                goff = i * g_n + (pix // W) * g_h + (pix % W) * g_w
                gr = tl.load(GRAD + goff[:, None] + grow[None, :], mask=me[:, None] & mrows[None, :], other=0.0)
                acc += wgt[:, None] * gr.to(tl.float32)
            acc = tl.where(ok, acc, float("nan"))
            tl.store(DF + dst[:, None] + rows[None, :], acc.to(DF.dtype.element_ty), mask=mj[:, None] & mrows[None, :])


@triton.jit
def _project_kernel(
    OUT,  # *fp32: (K, N, H, W, 2), what mode (b) samples (tests and the GPU check only)
    CAMS, Q, RAYS, N, HW, NPARAM,
    NCOEF: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr,
):
    k = tl.program_id(2).to(tl.int64)
    pix, mask_p, d0, d1 = point_tile(HW, N, BLOCK_P, BLOCK_D)
    CAM = CAMS + k * NPARAM
    for i in range(d0, d1):
        u, v = coords(OUT, CAM, tl.load(Q + i), RAYS, 0, pix, mask_p, True, False, NCOEF)
        point = (k * N + i) * HW + pix
        tl.store(OUT + point * 2, u, mask=mask_p)
        tl.store(OUT + point * 2 + 1, v, mask=mask_p)


# ---- tiles -------------------------------------------------------------------------------------


def _tiles(names, rows):
    return [dict(zip(names, r)) for r in rows]


# Candidates (bench/tune_sweep.py --compile builds them all for sm_90, every variant: no failures;
# at most 8 bytes of stack at the benchmark's variants, up to 48 B — 40 B of spill stores — with
# Kannala–Brandt rigs, float64 grids or channels-last features in mode b). Tiles are
# (pixels × rows) with BLOCK_P = 32·num_warps or more: each thread then owns whole pixels, and
# Triton keeps the per-pixel coordinates (the float64 projection in mode b) in their own layout,
# computed once per pixel (PTX: one sqrt.rn.f64 per thread), instead of recomputing them on every
# lane of a channel tile (16 per thread at BLOCK_P = 64 on 4 warps). Rows (batch × channel
# blocks) of 4–16 keep the 64-bit tap addresses in registers (32 rows: 255 registers + spills).
# Forward: BLOCK_D spheres per program; C_OUTER loops them inside each (batch, channel) block so
# that a block's taps at consecutive spheres re-read from L1 (the gather's L2 traffic is 4 taps ×
# the element size per output element: 2.5 GB at B = 1, C = 32, against 0.6 GB written).
_FWD_TILES = _tiles(("BLOCK_B", "BLOCK_C", "BLOCK_P", "BLOCK_D", "C_OUTER", "num_warps"), [
    (1, 8, 128, 4, False, 4), (1, 16, 128, 4, False, 4), (1, 8, 128, 8, True, 4), (1, 16, 128, 8, True, 4),
    (1, 8, 256, 4, False, 8), (2, 8, 128, 4, False, 4), (4, 4, 128, 2, False, 4), (1, 4, 128, 4, False, 4)])
# Atomic backward: BLOCK_D is the run over which a slot's sum is kept before it is added (1: a
# plain scatter, the baseline of the run-length idea).
_BWD_ATOMIC_TILES = _tiles(("BLOCK_C", "BLOCK_P", "BLOCK_D", "num_warps"), [
    (8, 128, 8, 4), (8, 128, 16, 4), (4, 128, 16, 4), (8, 128, 1, 4), (8, 256, 8, 8), (4, 256, 16, 8)])
_BWD_GATHER_TILES = _tiles(("BLOCK_B", "BLOCK_C", "BLOCK_J", "num_warps"), [
    (1, 8, 128, 4), (1, 16, 128, 4), (4, 4, 128, 4), (2, 8, 128, 4), (1, 8, 64, 2), (1, 16, 256, 8)])
_POINT_TILES = _tiles(("BLOCK_P", "BLOCK_D", "num_warps"), [(128, 4, 4), (256, 2, 4)])
# Under the interpreter small tiles make the tests cross tile, chunk and channel-block edges.
_fwd = Tuned(_sweep_fwd_kernel, _FWD_TILES, {"BLOCK_B": 2, "BLOCK_C": 2, "BLOCK_P": 16, "BLOCK_D": 2,
                                              "C_OUTER": False})
_bwd_atomic = Tuned(_sweep_bwd_atomic_kernel, _BWD_ATOMIC_TILES, {"BLOCK_C": 2, "BLOCK_P": 16, "BLOCK_D": 2})
_bwd_gather = Tuned(_sweep_bwd_gather_kernel, _BWD_GATHER_TILES, {"BLOCK_B": 2, "BLOCK_C": 2, "BLOCK_J": 16})
_keys = Tuned(_sweep_keys_kernel, _POINT_TILES, {"BLOCK_P": 16, "BLOCK_D": 2})
_proj = Tuned(_project_kernel, _POINT_TILES, {"BLOCK_P": 16, "BLOCK_D": 2})


# ---- where to sample ---------------------------------------------------------------------------


class Sampling:
    """Mode (a) or (b), as kernel arguments: pointers, sizes, constexpr flags, cache identity."""

    def __init__(self, grid=None, cameras=None, inverse_depths=None, rays=None):
        if grid is not None:
            self.rig = False
            self.G, self.K, self.N, self.H, self.W = grid.shape[:5]
            self.tensors = (grid,)
            # unused pointers of the other mode: any tensor stands in (never read)
            self.ptrs = (grid, grid, grid, grid)
            self.nparam, self.ncoef = 0, 1
            self.coord64 = grid.dtype == torch.float64
        else:
            self.rig = True
            self.G, (self.K, self.nparam) = 1, cameras.shape
            self.N, (self.H, self.W) = inverse_depths.shape[0], rays.shape[:2]
            self.tensors = (cameras, inverse_depths, rays)
            self.ptrs = (cameras, cameras, inverse_depths, rays)
            self.ncoef = self.nparam - COEF
            self.coord64 = False

    @property
    def flags(self) -> dict:
        return {"RIG": self.rig, "COORD64": self.coord64, "NCOEF": self.ncoef}

    @property
    def HW(self) -> int:
        return self.H * self.W


def grid_sampling(grid: torch.Tensor, B: int, K: int) -> Sampling:
    if grid.ndim == 5:
        grid = grid.unsqueeze(0)
    if grid.ndim != 6 or grid.shape[1] != K or grid.shape[-1] != 2 or grid.shape[0] not in (1, B):
        raise ValueError(f"grid: expected shape (K={K}, D, H, W, 2) or (B={B}, K, D, H, W, 2), got {tuple(grid.shape)}")
    if grid.shape[0] > 1 and grid.stride(0) == 0:
        grid = grid[:1]  # one grid expanded over the batch: read it once
    return Sampling(grid=grid.contiguous())


def rig_sampling(cameras, inverse_depths, rays, device) -> Sampling:
    K = cameras.shape[0] if isinstance(cameras, torch.Tensor) and cameras.ndim == 2 else -1
    checks.sweep_packed_args(cameras, inverse_depths, rays, K, device)
    return Sampling(cameras=cameras.contiguous(), inverse_depths=inverse_depths.contiguous(),
                     rays=rays.contiguous())


def check_device(name: str, t: torch.Tensor) -> None:
    if t.device.type != "cuda" and not INTERPRET:
        raise RuntimeError(f"{name}: on {t.device} the Triton kernel needs TRITON_INTERPRET=1 set before triton is "
                           "imported (or FASTSWEEP_BACKEND=reference)")


def check_features(F: torch.Tensor) -> None:
    if F.ndim != 5:
        raise ValueError(f"features: expected shape (B, K, C, h, w), got {tuple(F.shape)}")
    if F.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        raise TypeError(f"features: the Triton kernel takes float16/bfloat16/float32 (B, K, C, h, w), got {F.dtype}")
    checks.sweep_cameras(F)
    check_device("features", F)


def channels_last(t: torch.Tensor) -> bool:
    return t.shape[2] > 1 and t.stride(2) == 1


def launch_accumulating(tuned: Tuned, key, grid, args, flags, acc: torch.Tensor) -> None:
    # Tuned times its candidates on the real arguments, which an accumulating kernel adds into
    # acc once per timing run: when this launch chose a tile, start again from zero.
    n = len(tuned.cache)
    tuned(key, grid, args, flags)
    if len(tuned.cache) != n:
        acc.zero_()
        tuned(key, grid, args, flags)


# ---- forward launchers -------------------------------------------------------------------------


def _forward(F: torch.Tensor, s: Sampling, out_dtype) -> torch.Tensor:
    # Traffic: writes the volume once (B·K·C·N·H·W·out elem bytes), reads the features once
    # (taps re-read from L1/L2) and, in mode (a), the grid once (8 bytes a point, float32).
    check_features(F)
    B, K, C, h, w = F.shape
    out_dtype = out_dtype or F.dtype
    out = torch.empty((B, K * C, s.N, s.H, s.W), dtype=out_dtype, device=F.device)
    if out.numel() == 0:
        return out
    HW = s.HW
    args = (F, out, *s.ptrs, K, C, s.N, HW, h, w, B // s.G, s.nparam, *F.stride())
    key = (B, K, C, s.N, HW, h, w, s.G, F.dtype, out_dtype, channels_last(F), *s.flags.values())
    _fwd(key, lambda cfg: (triton.cdiv(HW, cfg["BLOCK_P"]), triton.cdiv(s.N, cfg["BLOCK_D"]), K * s.G), args, s.flags)
    return out


def sweep_forward(features: torch.Tensor, grid: torch.Tensor, out_dtype=None) -> torch.Tensor:
    """Mode (a). features ``(B, K, C, h, w)`` float16/bfloat16/float32, any strides (contiguous
    and channels-last are the fast ones); grid ``(K, N, H, W, 2)`` or ``(G, K, N, H, W, 2)``
    (G ∈ {1, B}), any float dtype (float64 grids interpolate in float64), NaN = invalid
    -> ``(B, K·C, N, H, W)`` in ``out_dtype`` (default the features'), accumulated in float32."""
    checks.same_device(features=features, grid=grid)
    return _forward(features, grid_sampling(grid, features.shape[0], features.shape[1]), out_dtype)


def sweep_rig_forward(features: torch.Tensor, cameras: torch.Tensor, inverse_depths: torch.Tensor,
                      rays: torch.Tensor, out_dtype=None) -> torch.Tensor:
    """Mode (b): the points projected in the kernel. cameras ``(K, P)`` float64 (pack_rig),
    inverse_depths ``(N,)`` float64, rays ``(H, W, 3)`` float64 -> ``(B, K·C, N, H, W)``."""
    s = rig_sampling(cameras, inverse_depths, rays, features.device)
    if s.K != features.shape[1]:
        raise ValueError(f"cameras: expected K={features.shape[1]} rows like features, got {s.K}")
    return _forward(features, s, out_dtype)


def project_rig(cameras: torch.Tensor, inverse_depths: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """The coordinates mode (b) samples, written out: ``(K, N, H, W, 2)`` float32 (for tests and
    the GPU check; the sweep itself never stores them)."""
    s = rig_sampling(cameras, inverse_depths, rays, cameras.device)
    check_device("cameras", cameras)
    out = torch.empty((s.K, s.N, s.H, s.W, 2), dtype=torch.float32, device=cameras.device)
    if out.numel():
        HW = s.HW
        _proj((s.K, s.N, HW, s.ncoef), lambda cfg: (triton.cdiv(HW, cfg["BLOCK_P"]), triton.cdiv(s.N, cfg["BLOCK_D"]),
                                                     s.K),
              (out, *s.tensors, s.N, HW, s.nparam), {"NCOEF": s.ncoef})
    return out


# ---- backward launchers ------------------------------------------------------------------------


def new_features(B, K, C, h, w, dtype, channels_last, device) -> torch.Tensor:
    if channels_last:
        return torch.empty((B, K, h, w, C), dtype=dtype, device=device).permute(0, 1, 4, 2, 3)
    return torch.empty((B, K, C, h, w), dtype=dtype, device=device)


def _backward(grad: torch.Tensor, s: Sampling, h: int, w: int, dtype, channels_last: bool,
              deterministic: bool, path: str | None = None) -> torch.Tensor:
    if grad.ndim != 5 or grad.shape[1] % s.K or tuple(grad.shape[2:]) != (s.N, s.H, s.W):
        raise ValueError(f"grad: expected shape (B, K·C, {s.N}, {s.H}, {s.W}) with K={s.K}, got {tuple(grad.shape)}")
    check_device("grad", grad)
    B, KC = grad.shape[:2]
    K, C = s.K, KC // s.K
    if s.G not in (1, B):
        raise ValueError(f"grid: expected batch 1 or B={B}, got {s.G}")
    out = new_features(B, K, C, h, w, dtype, channels_last, grad.device)
    if out.numel() == 0:
        return out
    if grad.numel() == 0:
        return out.zero_()
    path = path or ("gather" if deterministic else FAST_BACKWARD)
    if path == "gather":
        _gather_backward(grad, s, out)
    elif path == "atomic":
        _atomic_backward(grad, s, out)
    else:
        raise ValueError(f"path: expected 'atomic' or 'gather', got {path!r}")
    return out


def _atomic_backward(grad, s: Sampling, out) -> None:
    # Traffic: reads grad once and the grid once (mode a), adds into a float32 accumulator that
    # stays in L2 per camera (fewer than 4 atomics per grad element, see the module docstring);
    # + zero fill, and a copy when the accumulator is not the output itself.
    B, K, C, h, w = out.shape
    layout = {"features": channels_last(out), "channels_last": True, "contiguous": False}[ACC_LAYOUT]
    if out.dtype == torch.float32 and layout == channels_last(out):
        acc = out
    else:
        acc = new_features(B, K, C, h, w, torch.float32, layout, out.device)
    acc.zero_()
    HW = s.HW
    args = (grad, acc, *s.ptrs, B, K, C, s.N, HW, s.W, h, w, B // s.G, s.nparam, *grad.stride(), *acc.stride())
    key = (B, K, C, s.N, HW, h, w, s.G, grad.dtype, layout, *s.flags.values())

    def launch_grid(cfg):
        z = K * B * triton.cdiv(C, cfg["BLOCK_C"])
        if z > 65535:
            raise ValueError(f"grad: K·B·⌈C/{cfg['BLOCK_C']}⌉ = {z} programs exceed the launch grid (65535)")
        return triton.cdiv(HW, cfg["BLOCK_P"]), triton.cdiv(s.N, cfg["BLOCK_D"]), z

    launch_accumulating(_bwd_atomic, key, launch_grid, args, s.flags, acc)
    if acc is not out:
        out.copy_(acc)


def _gather_backward(grad, s: Sampling, out) -> None:
    # Traffic: reads grad once (gathered: each element by its ≤ 4 taps, from L2 after the first),
    # the map (4 bytes a tap + 8 a feature pixel), the grid at every tap (mode a), and writes the
    # feature gradient once.
    B, K, C, h, w = out.shape
    rowptr, ent, ok = inverse_map(s, h, w)
    args = (out, grad, rowptr, ent, ok, *s.ptrs, K, C, s.N, s.HW, s.W, h, w, B // s.G, s.nparam, *grad.stride(),
            *out.stride())
    key = (B, K, C, s.N, s.HW, h, w, s.G, grad.dtype, out.dtype, channels_last(out), *s.flags.values())
    _bwd_gather(key, lambda cfg: (triton.cdiv(h * w, cfg["BLOCK_J"]), K * s.G), args, s.flags)


def sweep_backward(grad: torch.Tensor, grid: torch.Tensor, h: int, w: int, dtype, channels_last: bool = False,
                   deterministic: bool | None = None, path: str | None = None) -> torch.Tensor:
    """Mode (a) backward: grad ``(B, K·C, N, H, W)`` any float dtype and strides, grid as the
    forward's -> feature gradient ``(B, K, C, h, w)`` in ``dtype`` (channels-last memory when
    ``channels_last``), accumulated in float32. ``deterministic`` (default
    ``torch.are_deterministic_algorithms_enabled()``) takes the inverse-map gather; ``path``
    forces "atomic" or "gather"."""
    if deterministic is None:
        deterministic = torch.are_deterministic_algorithms_enabled()
    K = grid.shape[-5]
    return _backward(grad, grid_sampling(grid, grad.shape[0], K), h, w, dtype, channels_last, deterministic, path)


def sweep_rig_backward(grad: torch.Tensor, cameras: torch.Tensor, inverse_depths: torch.Tensor, rays: torch.Tensor,
                       h: int, w: int, dtype, channels_last: bool = False, deterministic: bool | None = None,
                       path: str | None = None) -> torch.Tensor:
    """Mode (b) backward (see :func:`sweep_backward`); the gather re-projects every tap's point."""
    if deterministic is None:
        deterministic = torch.are_deterministic_algorithms_enabled()
    s = rig_sampling(cameras, inverse_depths, rays, grad.device)
    return _backward(grad, s, h, w, dtype, channels_last, deterministic, path)


# ---- the inverse map ---------------------------------------------------------------------------
# The map depends on the *values* of the grid / rig tensors, and PyTorch cannot say when those
# change: ``grid.data.copy_(...)``, a NumPy write into a ``torch.from_numpy`` buffer or the refill
# of a CUDA graph's static input leave the version counter alone (issue 16.5: a key of identity +
# version handed back the old grid's map). So the cache is keyed on the contents: a fingerprint
# computed on the device at every lookup, one read of the geometry (8 bytes a point in mode (a);
# the packed rig, inverse depths and rays in mode (b), a few MB) and a 16-byte copy to the host.
# Rebuilding at every call instead costs the keys pass (8 B read + 16 B written a point), a stable
# radix sort of 4 int32 keys a point with int64 values (~400 B a point moved over its passes) and
# the row search: ~50x the fingerprint's traffic, milliseconds against tens of microseconds at
# the full-resolution sizes of sweep_conv. The price is one host sync per deterministic backward.
# Under CUDA-graph capture there can be no sync: the map last found for the same tensors is used
# and the fingerprint is compared on the device; a replay whose geometry no longer matches the
# map writes NaN gradients, never silently wrong ones.


@triton.jit
def _fingerprint_kernel(
    X,  # *int32: the tensor's words
    n,  # words
    PART,  # *int64: (programs, 2) partial sums
    BLOCK: tl.constexpr,
):
    # two position-weighted sums of the words, wrapping mod 2^64 (so their order does not matter);
    # the weights 2i + 1 are odd, so one changed word always changes the first
    pid = tl.program_id(0)
    step = tl.num_programs(0).to(tl.int64) * BLOCK
    h1 = tl.zeros([BLOCK], tl.int64)
    h2 = tl.zeros([BLOCK], tl.int64)
    for start in range(pid.to(tl.int64) * BLOCK, n, step):
        i = start + tl.arange(0, BLOCK).to(tl.int64)
        m = i < n
        x = tl.load(X + i, mask=m, other=0).to(tl.int64)
        y = (x ^ (i * 40503)) * 2654435761
        h1 += tl.where(m, (x + 1) * (2 * i + 1), 0)
        h2 += tl.where(m, y ^ (y >> 29), 0)
    tl.store(PART + pid * 2, tl.sum(h1, 0))
    tl.store(PART + pid * 2 + 1, tl.sum(h2, 0))


@triton.jit
def _fingerprint_sum_kernel(PART, nparts, OUT, BLOCK: tl.constexpr):
    h1 = tl.zeros([BLOCK], tl.int64)
    h2 = tl.zeros([BLOCK], tl.int64)
    for start in range(0, nparts, BLOCK):
        j = start + tl.arange(0, BLOCK)
        m = j < nparts
        h1 += tl.load(PART + j * 2, mask=m, other=0)
        h2 += tl.load(PART + j * 2 + 1, mask=m, other=0)
    tl.store(OUT, tl.sum(h1, 0))
    tl.store(OUT + 1, tl.sum(h2, 0))


_FP_BLOCK, _FP_PROGRAMS = 1024, 256


def _words(t: torch.Tensor) -> torch.Tensor:
    flat = t.contiguous().reshape(-1)
    if flat.numel() <= 1:  # "contiguous" whatever its stride (one sphere of q[::2]): the element alone
        flat = flat.as_strided(flat.shape, (1,))
    if flat.numel() * flat.element_size() % 4 == 0:
        return flat.view(torch.int32)
    return flat.view(torch.int16).to(torch.int32)  # 2-byte dtypes of odd length (never a grid)


def fingerprint(tensors) -> torch.Tensor:
    """``(2·len(tensors),)`` int64 on the tensors' device: per tensor, two position-weighted sums
    of its 32-bit words (wrapping): its contents, whatever its identity or version counter."""
    device = tensors[0].device
    out = torch.zeros(2 * len(tensors), dtype=torch.int64, device=device)
    for j, t in enumerate(tensors):
        words = _words(t)
        n = words.numel()
        if n == 0:
            continue
        nprog = min(triton.cdiv(n, _FP_BLOCK), _FP_PROGRAMS)
        part = torch.empty((nprog, 2), dtype=torch.int64, device=device)
        _fingerprint_kernel[(nprog,)](words, n, part, BLOCK=_FP_BLOCK)
        _fingerprint_sum_kernel[(1,)](part, nprog, out[2 * j:], BLOCK=triton.next_power_of_2(nprog))
    return out


class _MapEntry:
    __slots__ = ("fp", "rowptr", "ent", "owners")

    def __init__(self, fp, rowptr, ent):
        self.fp, self.rowptr, self.ent, self.owners = fp, rowptr, ent, {}


_MAPS: OrderedDict = OrderedDict()  # (meta, fingerprint) -> _MapEntry, least recently used first
_MAX_MAPS = 4  # maps are large (4 bytes a tap): keep the few grids/rigs in use
_LAST: OrderedDict = OrderedDict()  # the caller's tensors (identity) -> key of the map last found for them
_OK: dict = {}  # device -> int32 (1,) ones: "the map matches", when the host has checked it


def _root(t: torch.Tensor) -> torch.Tensor:
    # the tensor the caller holds: the op often gets a fresh view of it (the grid unsqueezed to
    # (1, K, D, H, W, 2))
    return t._base if t._base is not None else t


def _capturing() -> bool:
    return torch.cuda.is_available() and torch.cuda.is_current_stream_capturing()


def _disown(key, tid: int) -> None:
    # a tensor that used the map was freed: the map goes with the last of them
    entry = _MAPS.get(key)
    if entry is not None:
        entry.owners.pop(tid, None)
        if not entry.owners:
            _MAPS.pop(key, None)


def _drop(key) -> None:
    entry = _MAPS.pop(key, None)
    if entry is not None:
        for fin in entry.owners.values():
            fin.detach()


def inverse_map(s: Sampling, h: int, w: int):
    """``(rowptr (G·K·h·w + 1,) int64, entries (taps inside the map,) int32/int64, ok (1,) int32)``:
    for feature pixel j of camera k (grid batch g), the entries ``rowptr[r]:rowptr[r+1]``
    (r = (g·K + k)·h·w + j) are ``point·4 + tap`` in increasing order; ``ok`` is 0 where the map
    does not belong to the tensors' current contents (only under CUDA-graph capture, see above).

    Cached by content (:func:`fingerprint`) while a tensor that used it lives."""
    fp = fingerprint(s.tensors)
    meta = (h, w, s.G, s.K, s.N, s.H, s.W, s.rig, fp.device,
            tuple((tuple(t.shape), t.dtype) for t in s.tensors))
    ident = (meta, tuple((id(_root(t)), t.data_ptr()) for t in s.tensors))
    if _capturing():
        entry = _MAPS.get(_LAST.get(ident))
        if entry is None:
            raise RuntimeError("sweep: the deterministic backward cannot build its inverse map inside a CUDA graph "
                               "capture: run it once before capturing (the map is then found again)")
        return entry.rowptr, entry.ent, (fp == entry.fp).all().to(torch.int32).reshape(1)
    key = (meta, tuple(fp.tolist()))
    entry = _MAPS.get(key)
    if entry is None:
        while len(_MAPS) >= _MAX_MAPS:
            _drop(next(iter(_MAPS)))
        entry = _MAPS[key] = _MapEntry(fp, *_build_inverse_map(s, h, w))
    _MAPS.move_to_end(key)
    for t in s.tensors:
        root = _root(t)
        if id(root) not in entry.owners:
            entry.owners[id(root)] = weakref.finalize(root, _disown, key, id(root))
    _LAST[ident] = key
    _LAST.move_to_end(ident)
    while len(_LAST) > 8 * _MAX_MAPS:
        _LAST.popitem(last=False)
    ok = _OK.get(fp.device)
    if ok is None:
        ok = _OK[fp.device] = torch.ones(1, dtype=torch.int32, device=fp.device)
    return entry.rowptr, entry.ent, ok


def clear_inverse_maps() -> None:
    """Free every cached inverse map."""
    for key in list(_MAPS):
        _drop(key)
    _LAST.clear()


def _build_inverse_map(s: Sampling, h: int, w: int):
    # keys (G, K, N, H, W, 4) -> stable sort (the entries of a pixel stay in point order: the
    # gather's summation order) -> row starts by binary search (no atomics: deterministic)
    device = s.ptrs[0].device
    rows = s.G * s.K * h * w
    n = s.G * s.K * s.N * s.HW * 4
    kdtype = torch.int32 if rows < 2**31 - 1 else torch.int64
    keys = torch.empty(n, dtype=kdtype, device=device)
    HW = s.HW
    _keys((s.G, s.K, s.N, HW, h, w, *s.flags.values()),
          lambda cfg: (triton.cdiv(HW, cfg["BLOCK_P"]), triton.cdiv(s.N, cfg["BLOCK_D"]), s.K * s.G),
          (keys, *s.ptrs, s.K, s.N, HW, h, w, s.nparam, rows), s.flags)
    sorted_keys, order = torch.sort(keys, stable=True)
    del keys
    rowptr = torch.searchsorted(sorted_keys, torch.arange(rows + 1, dtype=kdtype, device=device))
    del sorted_keys
    valid = order[: int(rowptr[-1])]
    ent = valid.to(torch.int32) if n < 2**31 else valid.clone()
    return rowptr, ent
