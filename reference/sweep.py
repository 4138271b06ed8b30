"""Pure-PyTorch reference of the spherical sweep gather (SPEC §2.1).

``S[b, k·C+c, i, y, x] = bilinear(F[b, k, c], u, v)`` with zero padding: a tap outside
``[0, w−1] × [0, h−1]`` contributes zero, a NaN coordinate gives zero. This is
``grid_sample(padding_mode="zeros", align_corners=True)`` on ``2u/(w−1)−1, 2v/(h−1)−1``, written
out tap by tap so that it is defined for w = 1 or h = 1 too and its backward can be stated.

Mode (b), sampling where the rig's cameras see each sphere point, is defined here as mode (a) on
the grid :func:`fastsweep.sweep_grid` computes (float64, rounded to float32; kept in float64 for
float64 features), in the rig's feature-pixel convention (``"centre"`` or ``"omnimvs"``,
:mod:`fastsweep.geometry`). The registered op
takes the rig *packed* into a small float64 tensor (:func:`pack_rig`, one row per camera; the
kernels read the same rows), so this module also states that format and its inverse.
"""

from __future__ import annotations

import torch

from fastsweep import checks


def bilinear_taps(grid: torch.Tensor, h: int, w: int):
    """The four taps of every sample point.

    Args:
        grid: ``(..., 2)`` feature-pixel coordinates ``(u, v)``, NaN = invalid.

    Returns:
        four ``(flat_index, weight, inside)`` triples, each ``(...)``, in the order
        ``(u0, v0), (u0+1, v0), (u0, v0+1), (u0+1, v0+1)``: ``int64`` index ``v·w + u`` into the
        flattened map (clamped into range), the weight in the grid's computation dtype (0 for a
        tap outside the map) and whether the tap lies inside the map.
    """
    g = grid.to(checks.acc_dtype(grid))
    u, v = g.unbind(-1)
    valid = torch.isfinite(u) & torch.isfinite(v)
    # Any coordinate beyond one pixel outside the map has both taps outside: clamping there keeps
    # floor() finite (NaN, ±inf, 1e30) without changing the result.
    u = torch.where(valid, u, torch.full_like(u, -2.0)).clamp(-2.0, w + 1.0)
    v = torch.where(valid, v, torch.full_like(v, -2.0)).clamp(-2.0, h + 1.0)
    u0, v0 = torch.floor(u), torch.floor(v)
    fu, fv = u - u0, v - v0
    taps = []
    for dv, wv in ((0, 1 - fv), (1, fv)):
        for du, wu in ((0, 1 - fu), (1, fu)):
            ui, vi = u0 + du, v0 + dv
            inside = (ui >= 0) & (ui <= w - 1) & (vi >= 0) & (vi <= h - 1)
            idx = (vi.clamp(0, h - 1) * w + ui.clamp(0, w - 1)).long()
            taps.append((idx, torch.where(inside, wu * wv, torch.zeros_like(wu)), inside))
    return taps


def sweep_forward(features: torch.Tensor, grid: torch.Tensor, out_dtype=None) -> torch.Tensor:
    """features ``(B, K, C, h, w)``, grid ``(G, K, D, H, W, 2)`` (G ∈ {1, B}) -> ``(B, K·C, D, H, W)``.

    Accumulates in float32 (float64 for float64 features); returns ``out_dtype`` (default the
    features' dtype). A tap outside the map adds an exact zero, whatever the feature value
    beside it (an inf there does not turn into NaN).
    """
    B, K, C, h, w = features.shape
    G, _, D, H, W, _ = grid.shape
    acc = checks.acc_dtype(features)
    out = features.new_zeros((B, K, C, D * H * W), dtype=acc)
    # A tap outside the map has weight 0, which zeroes a finite feature exactly: only maps holding
    # inf or NaN need each term masked. A finite sum proves every element finite (an inf or NaN
    # makes it non-finite; an overflowing sum only costs the masks): one reduction, no temporaries.
    finite = bool(torch.isfinite(features.sum(dtype=acc)))
    for k in range(K if h * w else 0):  # a map of no pixels has no taps: every sample is 0
        fk = features[:, k].reshape(B, C, h * w).to(acc)
        for idx, wgt, inside in bilinear_taps(grid[:, k].reshape(G, D * H * W, 2), h, w):
            idx = idx[:, None, :].expand(B, C, -1)
            term = fk.gather(2, idx) * wgt[:, None, :].to(acc)
            out[:, k] += term if finite else term.masked_fill_(~inside[:, None, :], 0)
    return out.reshape(B, K * C, D, H, W).to(out_dtype or features.dtype)


def sweep_backward(grad: torch.Tensor, grid: torch.Tensor, h: int, w: int, dtype=None) -> torch.Tensor:
    """Gradient to the features: grad ``(B, K·C, D, H, W)``, grid ``(G, K, D, H, W, 2)``
    -> ``(B, K, C, h, w)`` in ``dtype`` (default grad's): each output scatters its bilinear
    weights back (taps outside the map scatter nothing)."""
    B, KC, D, H, W = grad.shape
    G, K = grid.shape[:2]
    C = KC // K
    acc = checks.acc_dtype(grad)
    g = grad.reshape(B, K, C, D * H * W).to(acc)
    out = grad.new_zeros((B, K, C, h * w), dtype=acc)
    finite = bool(torch.isfinite(g.sum()))  # as in the forward: weight 0 zeroes a finite gradient
    for k in range(K if h * w else 0):  # nothing to scatter into
        for idx, wgt, inside in bilinear_taps(grid[:, k].reshape(G, D * H * W, 2), h, w):
            idx = idx[:, None, :].expand(B, C, -1)
            term = g[:, k] * wgt[:, None, :].to(acc)
            out[:, k].scatter_add_(2, idx, term if finite else term.masked_fill_(~inside[:, None, :], 0))
    return out.reshape(B, K, C, h, w).to(dtype or grad.dtype)


def sweep(features, grid=None, *, rig=None, inverse_depths=None, size=None, stride: int = 1,
          phi_max_deg: float = 45.0, out_dtype=None, feature_pixels: str = "centre") -> torch.Tensor:
    """Reference of :func:`fastsweep.sweep` (same signature): differentiable through plain ops.

    Args:
        features: ``(B, K, C, h, w)`` or a list of K ``(B, C, h, w)``.
        grid: ``(K, D, H, W, 2)`` or ``(B, K, D, H, W, 2)`` feature-pixel ``(u, v)``, NaN = invalid;
            or instead ``rig``, ``inverse_depths (D,)``, ``size=(H, W)``, ``stride``, ``phi_max_deg``
            and ``feature_pixels`` (``"centre"`` or ``"omnimvs"``, :mod:`fastsweep.geometry`).
        out_dtype: the volume's dtype (default the features').

    Returns:
        ``(B, K·C, D, H, W)`` in ``out_dtype``, camera-major channels.
    """
    F, grid, out_dtype = sweep_inputs(features, grid, rig, inverse_depths, size, stride, phi_max_deg, out_dtype,
                                      feature_pixels)
    return sweep_forward(F, grid, out_dtype)


def sweep_inputs(features, grid, rig, inverse_depths, size, stride, phi_max_deg, out_dtype,
                 feature_pixels: str = "centre"):
    """The public arguments of the sweep's references, checked: ``(features (B, K, C, h, w),
    grid (G, K, D, H, W, 2), out_dtype)``; mode (b)'s rig becomes the grid :func:`fastsweep.sweep_grid`
    computes (float64, rounded to float32; kept in float64 for float64 features)."""
    F = checks.sweep_cameras(checks.sweep_features(features))
    out_dtype = checks.sweep_out_dtype(out_dtype, F)
    checks.grid_feature_pixels(grid, feature_pixels)
    if grid is None:
        rig, q, (H, W), stride, phi_max_deg = checks.sweep_rig_args(F, rig, inverse_depths, size, stride,
                                                                        phi_max_deg)
        from fastsweep.geometry import sweep_grid

        grid = sweep_grid(rig, q, H, W, stride=stride, phi_max_deg=phi_max_deg, dtype=checks.acc_dtype(F),
                          device=F.device, feature_pixels=feature_pixels)
    elif rig is not None:
        raise ValueError("grid: pass either a grid or rig=, inverse_depths=, size= (not both)")
    F, grid = checks.sweep_args(F, grid)
    return F, grid, out_dtype


# ---- mode (b): the rig as one float64 row per camera -------------------------------------------
# the columns (fastsweep.packed_rig; the kernels read the same ones)
from fastsweep.packed_rig import (  # noqa: E402,F401
    COEF, DIVISORS, FEATURE_PIXELS, IMAGE_SIZE, INTRINSICS, KANNALA_BRANDT, MAX_FOV, MODEL, NCOEF, OCAM, PIXELS, RVEC,
    STRIDE, THETA_MAX, R, T)


def pack_rig(rig, stride: int = 1, feature_pixels: str = "centre") -> torch.Tensor:
    """A :class:`fastsweep.Rig` of OCam / Kannala–Brandt cameras -> ``(K, COEF + n)`` float64 (CPU).

    ``R`` is the rig's own camera-to-rig rotation (row-major), so projecting from the packed rows
    repeats :func:`fastsweep.sweep_grid`'s arithmetic. ``feature_pixels`` (``"centre"`` or
    ``"omnimvs"``, :mod:`fastsweep.geometry`) is stored with its divisors.
    """
    from fastsweep.cameras import KannalaBrandtModel, OCamModel
    from fastsweep.geometry import feature_pixel_divisors

    checks.feature_pixels(feature_pixels)

    n = max(int(_coefficients(cam).numel()) for cam in rig.cameras)
    rows = torch.zeros(len(rig), COEF + n, dtype=torch.float64)
    for k, cam in enumerate(rig.cameras):
        row = rows[k]
        if type(cam) is OCamModel:
            row[MODEL] = OCAM
            row[INTRINSICS:INTRINSICS + 5] = torch.tensor([*cam.affine, *cam.center], dtype=torch.float64)
        elif type(cam) is KannalaBrandtModel:
            row[MODEL] = KANNALA_BRANDT
            row[INTRINSICS:INTRINSICS + 5] = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy, cam.alpha],
                                                          dtype=torch.float64)
        else:  # checked by checks.sweep_rig_args; kept for direct callers
            raise TypeError(f"rig.cameras[{k}]: in-kernel projection supports OCamModel and KannalaBrandtModel, "
                            f"got {type(cam).__name__} (use fs.sweep_grid and the grid mode)")
        row[RVEC:RVEC + 3] = rig.poses[k, :3]
        row[T:T + 3] = rig.translations[k]
        row[R:R + 9] = rig.rotations[k].reshape(9)
        row[MAX_FOV] = cam.max_fov
        row[THETA_MAX] = cam.theta_max
        row[STRIDE] = stride
        row[IMAGE_SIZE:IMAGE_SIZE + 2] = torch.tensor(cam.image_size, dtype=torch.float64)
        row[PIXELS] = FEATURE_PIXELS.index(feature_pixels)
        row[DIVISORS:DIVISORS + 2] = torch.tensor(feature_pixel_divisors(cam.image_size, stride, feature_pixels),
                                                  dtype=torch.float64)
        coef = _coefficients(cam)
        row[NCOEF] = coef.numel()
        row[COEF:COEF + coef.numel()] = coef
    return rows


def _coefficients(cam) -> torch.Tensor:
    return cam.inv_poly if hasattr(cam, "inv_poly") else cam.coeffs


def unpack_rig(cameras: torch.Tensor):
    """Inverse of :func:`pack_rig`: ``(Rig, stride)`` with the same projection, poses and
    rotations (bit for bit: the rotations are recomputed from the same Rodrigues vectors);
    :func:`packed_feature_pixels` gives the convention.

    The OCam cameras come back without their direct polynomial (projection does not use it).
    """
    from fastsweep.cameras import KannalaBrandtModel, OCamModel, Rig

    rows = cameras.detach().to("cpu", torch.float64)
    cams, poses = [], []
    for row in rows:
        vals = row.tolist()
        a = vals[INTRINSICS:INTRINSICS + 5]
        coef = vals[COEF:COEF + int(vals[NCOEF])]
        size = (int(vals[IMAGE_SIZE]), int(vals[IMAGE_SIZE + 1]))
        if int(vals[MODEL]) == OCAM:
            cams.append(OCamModel(inv_poly=coef, poly=[0.0], center=a[3:5], affine=a[0:3], image_size=size,
                                  max_fov=vals[MAX_FOV]))
        else:
            cams.append(KannalaBrandtModel(fx=a[0], fy=a[1], cx=a[2], cy=a[3], alpha=a[4], k=coef[3::2],
                                           image_size=size, max_fov=vals[MAX_FOV]))
        poses.append(vals[RVEC:RVEC + 3] + vals[T:T + 3])
    strides = {int(s) for s in rows[:, STRIDE].tolist()}
    return Rig(cams, poses), strides.pop()


def packed_feature_pixels(cameras: torch.Tensor) -> str:
    """The feature-pixel convention a packed rig was made with (``"centre"`` or ``"omnimvs"``)."""
    codes = {int(c) for c in cameras[:, PIXELS].tolist()}
    if len(codes) != 1 or not codes <= set(range(len(FEATURE_PIXELS))):
        raise ValueError(f"cameras: expected one feature-pixel convention code in column {PIXELS}, got {sorted(codes)}")
    return FEATURE_PIXELS[codes.pop()]


def grid_from_packed(cameras: torch.Tensor, inverse_depths: torch.Tensor, rays: torch.Tensor,
                     dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The grid that mode (b) samples: ``(K, N, H, W, 2)`` in ``dtype`` on ``rays``' device.

    Args:
        cameras: ``(K, COEF + n)`` float64 from :func:`pack_rig`.
        inverse_depths: ``(N,)`` float64, 1/m.
        rays: ``(H, W, 3)`` float64 unit rays of the output grid (:func:`fastsweep.equirect_rays`).
        dtype: float32 (what the float32/float16/bfloat16 paths sample) or float64 (what float64
            features sample: the sweep is float64 throughout for them).

    Equal to :func:`fastsweep.sweep_grid` of the packed rig: the camera's own ``project`` on
    ``R_kᵀ(r − q·t_k)`` in float64, divided by the packed divisors (the stride, or OmniMVS's
    normalisation), rounded to ``dtype``.
    """
    from fastsweep.geometry import image_to_feature_pixels

    rig, _ = unpack_rig(cameras)
    convention = packed_feature_pixels(cameras)
    divisors = cameras.detach().to("cpu", torch.float64)[:, DIVISORS:DIVISORS + 2].tolist()
    q = inverse_depths.to(rays.device, torch.float64)
    out = []
    for k, cam in enumerate(rig.cameras):
        R, t = rig.rotations[k].to(rays.device), rig.translations[k].to(rays.device)
        dirs = rays[None] - q[:, None, None, None] * t
        out.append(image_to_feature_pixels(cam.project(dirs @ R), divisors[k], convention))
    return torch.stack(out).to(dtype)


__all__ = ["bilinear_taps", "sweep_forward", "sweep_backward", "sweep", "sweep_inputs", "pack_rig", "unpack_rig",
           "packed_feature_pixels", "grid_from_packed"]
