"""Pure-PyTorch reference of swept feature volume resampling (SPEC §2.3).

``F̄_i(c, y, x) = trilinear(F_i[c], d̂(y, x)/r_i, y/r_i, x/r_i)`` in index space. Depth and rows
clamp to the border; columns wrap around (the panorama is 360°: column ``W_i`` is column 0) unless
``wrap_x=False``, when they clamp too — then this equals 5-D ``grid_sample(padding_mode="border",
align_corners=True)``.
"""

from __future__ import annotations

import torch

from fastsweep import checks


def _axis_taps(coord: torch.Tensor, n: int, wrap: bool):
    """Two taps along one axis: (i0, i1, t, inside) with ``coord = i0 + t``.

    ``inside`` is where the coordinate was not clamped (its derivative passes). A NaN coordinate
    gets taps 0, 1 and t = NaN: its samples are NaN.
    """
    if wrap:
        c = torch.remainder(coord, n)
        inside = torch.ones_like(c, dtype=torch.bool)
    else:
        c = coord.clamp(0, n - 1)
        inside = (coord >= 0) & (coord <= n - 1)
    i0 = torch.floor(c).nan_to_num(0.0).clamp(0, n - 1)
    t = c - i0
    i0 = i0.long()
    i1 = (i0 + 1) % n if wrap else (i0 + 1).clamp(max=n - 1)
    return i0, i1, t, inside


def level_taps(shape, index: torch.Tensor, r: int, wrap_x: bool):
    """Taps of one level of ``shape (B, C, D_i, H_i, W_i)`` at reduction ``r`` for index
    ``(B, H, W)``: eight (flat voxel index ``(B, H·W)`` long, weight, d weight / d index) triples
    (weights in the accumulation dtype). The benchmark counts the voxels a forward must read
    from them."""
    _, _, Di, Hi, Wi = shape
    B, H, W = index.shape
    acc = checks.acc_dtype(index)
    dev = index.device
    z = index.to(acc) / r
    y = (torch.arange(H, dtype=acc, device=dev) / r).view(1, H, 1).expand(B, H, W)
    x = (torch.arange(W, dtype=acc, device=dev) / r).view(1, 1, W).expand(B, H, W)
    z0, z1, tz, zin = _axis_taps(z, Di, False)
    y0, y1, ty, _ = _axis_taps(y, Hi, False)
    x0, x1, tx, _ = _axis_taps(x, Wi, wrap_x)
    dz = zin.to(acc) / r  # d z / d index
    taps = []
    for zi, wz, dwz in ((z0, 1 - tz, -dz), (z1, tz, dz)):
        for yi, wy in ((y0, 1 - ty), (y1, ty)):
            for xi, wx in ((x0, 1 - tx), (x1, tx)):
                flat = ((zi * Hi + yi) * Wi + xi).reshape(B, H * W)
                taps.append((flat, (wz * wy * wx).reshape(B, H * W), (dwz * wy * wx).reshape(B, H * W)))
    return taps


def _voxels(vol: torch.Tensor) -> int:
    return vol.shape[2] * vol.shape[3] * vol.shape[4]


def resample_forward(volumes: list[torch.Tensor], index: torch.Tensor, reductions: list[int],
                     wrap_x: bool = True) -> torch.Tensor:
    """volumes ``[(B, C_i, D_i, H/r_i, W/r_i)]``, index ``(B, H, W)`` -> ``(B, ΣC_i, H, W)``."""
    B, H, W = index.shape
    outs = []
    for vol, r in zip(volumes, reductions):
        C = vol.shape[1]
        acc = checks.acc_dtype(vol)
        flat = vol.reshape(B, C, _voxels(vol)).to(acc)  # explicit sizes: B = 0 or C = 0 is an empty result
        out = flat.new_zeros((B, C, H * W))
        for idx, wgt, _ in level_taps(vol.shape, index, r, wrap_x):
            out += flat.gather(2, idx[:, None].expand(B, C, -1)) * wgt[:, None].to(acc)
        outs.append(out.reshape(B, C, H, W).to(vol.dtype))
    return torch.cat(outs, 1)


def resample_backward(grad: torch.Tensor, volumes: list[torch.Tensor], index: torch.Tensor,
                      reductions: list[int], wrap_x: bool = True):
    """Gradients of :func:`resample_forward`: grad ``(B, ΣC_i, H, W)`` ->
    (``[(B, C_i, D_i, H_i, W_i)]`` in the volumes' dtype, ``(B, H, W)`` in the index's dtype)."""
    B, H, W = index.shape
    acc = checks.acc_dtype(index)
    g_index = torch.zeros((B, H * W), dtype=acc, device=index.device)
    g_vols = []
    c0 = 0
    for vol, r in zip(volumes, reductions):
        C = vol.shape[1]
        g = grad[:, c0:c0 + C].reshape(B, C, H * W).to(acc)
        c0 += C
        flat = vol.reshape(B, C, _voxels(vol)).to(acc)
        gv = torch.zeros_like(flat)
        for idx, wgt, dwgt in level_taps(vol.shape, index, r, wrap_x):
            e = idx[:, None].expand(B, C, -1)
            gv.scatter_add_(2, e, g * wgt[:, None].to(acc))
            g_index += (g * flat.gather(2, e)).sum(1) * dwgt.to(acc)
        g_vols.append(gv.reshape(vol.shape).to(vol.dtype))
    return g_vols, g_index.reshape(B, H, W).to(index.dtype)


def resample(volumes, index: torch.Tensor, wrap_x: bool = True, reductions=None) -> torch.Tensor:
    """Reference of :func:`fastsweep.resample` (same signature), differentiable through plain ops.

    Args:
        volumes: list of ``(B, C_i, D_i, H/r_i, W/r_i)`` (one dtype), or one such tensor.
        index: ``(B, H, W)`` fractional inverse-depth index at full resolution.
        wrap_x: columns wrap around (360° panorama); False clamps them to the border.
        reductions: r_i per volume; inferred as ``H / H_i`` when omitted.

    Returns:
        ``(B, ΣC_i, H, W)`` in the volumes' dtype.
    """
    volumes, index, rs = checks.resample_args(volumes, index, reductions)
    return resample_forward(volumes, index, rs, wrap_x)
