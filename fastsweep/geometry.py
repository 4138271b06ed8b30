"""Sweep geometry at the rig centre (SPEC §1): equirect rays, hypotheses, sweep grids.

The equirectangular grid of ``H × W`` pixels with half-height ``φ_max``::

    lon(x) = (x − W/2)/(W/2)·π + π/2,   lat(y) = (y − (H−1)/2)/((H−1)/2)·φ_max
    ray(y, x) = (−cos lat·cos lon, sin lat, cos lat·sin lon)

Row 0 looks up (−φ_max), column W/2 along +z; column W is column 0 again (360°).

Inverse-depth hypotheses ``q_i = q_min + i·(q_max − q_min)/(N−1)`` with ``q_min = 1/max_depth``
(0 by default: index 0 is the sphere at infinity) and ``q_max = 1/min_depth``.

Feature pixels of a stride-s map, two conventions (``feature_pixels=``):

* ``"centre"`` (SPEC §1, the default): feature pixel j is centred on image pixel s·j, so image
  pixel u is feature pixel u/s.
* ``"omnimvs"``: what OmniMVS's code samples (hyu-cvlab/omnimvs-pytorch: ``pixelToGrid``
  normalises by the full image, ``2u/(w−1) − 1``, and ``grid_sample(align_corners=True)`` reads
  that on the stride-2 map): image pixel u is feature pixel ``u·(w_f − 1)/(w − 1)``, with
  ``w_f = ⌈w/s⌉``, up to half a feature pixel from u/s at the far edge; and a point with a
  negative image coordinate reads zero (OmniMVS sets ``p < 0`` to −1e5). Networks trained that
  way (OmniMVS's released weights) need it to run as they were trained.
"""

from __future__ import annotations

import math

import torch

from . import checks
from .cameras import Rig
from .packed_rig import FEATURE_PIXELS

__all__ = [
    "equirect_rays",
    "inverse_depths",
    "index_to_inverse_depth",
    "inverse_depth_to_index",
    "index_to_depth",
    "depth_to_index",
    "sweep_grid",
    "feature_pixel_divisors",
    "image_to_feature_pixels",
    "index_to_points",
    "normals_from_index",
    "normals_from_index_plane_fit",
]


def equirect_rays(H: int, W: int, phi_max_deg: float = 45.0, dtype=torch.float64, device=None) -> torch.Tensor:
    """Unit rays of the equirectangular output grid: ``(H, W, 3)`` in the rig frame."""
    if H < 1 or W < 1:
        raise ValueError(f"H, W: expected positive sizes, got H={H}, W={W}")
    x = torch.arange(W, dtype=torch.float64, device=device)
    y = torch.arange(H, dtype=torch.float64, device=device)
    lon = (x - W / 2) / (W / 2) * math.pi + math.pi / 2
    half = (H - 1) / 2
    lat = (y - half) / half * math.radians(phi_max_deg) if H > 1 else torch.zeros_like(y)
    lat, lon = torch.meshgrid(lat, lon, indexing="ij")
    rays = torch.stack([-torch.cos(lat) * torch.cos(lon), torch.sin(lat), torch.cos(lat) * torch.sin(lon)], -1)
    return rays.to(dtype)


def _q_range(min_depth: float, max_depth: float) -> tuple[float, float]:
    if not min_depth > 0:
        raise ValueError(f"min_depth: expected a positive depth, got {min_depth}")
    if not max_depth > min_depth:
        raise ValueError(f"max_depth: expected > min_depth={min_depth}, got {max_depth}")
    return (0.0 if math.isinf(max_depth) else 1.0 / max_depth), 1.0 / min_depth


def inverse_depths(N: int, min_depth: float, max_depth: float = float("inf"), dtype=torch.float64,
                   device=None) -> torch.Tensor:
    """``(N,)`` inverse depths ``q_0 = 1/max_depth`` (0 by default) .. ``q_{N−1} = 1/min_depth``."""
    if N < 2:
        raise ValueError(f"N: expected at least 2 hypotheses, got {N}")
    q_min, q_max = _q_range(min_depth, max_depth)
    i = torch.arange(N, dtype=torch.float64, device=device)
    return (q_min + i * (q_max - q_min) / (N - 1)).to(dtype)


def index_to_inverse_depth(index: torch.Tensor, num_indices: int, min_depth: float,
                           max_depth: float = float("inf")) -> torch.Tensor:
    """Fractional index ``d ∈ [0, N−1]`` (any shape) -> inverse depth ``q`` (same shape)."""
    q_min, q_max = _q_range(min_depth, max_depth)
    return q_min + index * ((q_max - q_min) / (num_indices - 1))


def inverse_depth_to_index(q: torch.Tensor, num_indices: int, min_depth: float,
                           max_depth: float = float("inf")) -> torch.Tensor:
    """Inverse depth (any shape) -> fractional index (same shape), not clamped."""
    q_min, q_max = _q_range(min_depth, max_depth)
    return (q - q_min) * ((num_indices - 1) / (q_max - q_min))


def index_to_depth(index: torch.Tensor, num_indices: int, min_depth: float,
                   max_depth: float = float("inf")) -> torch.Tensor:
    """Fractional index -> depth in metres (``inf`` where the inverse depth is 0)."""
    return 1.0 / index_to_inverse_depth(index, num_indices, min_depth, max_depth)


def depth_to_index(depth: torch.Tensor, num_indices: int, min_depth: float,
                   max_depth: float = float("inf")) -> torch.Tensor:
    """Depth in metres (``inf`` allowed) -> fractional index."""
    return inverse_depth_to_index(1.0 / depth, num_indices, min_depth, max_depth)


def feature_pixel_divisors(image_size, stride: int, feature_pixels: str = "centre") -> tuple[float, float]:
    """``(d_u, d_v)``: image pixel ``(u, v)`` of an ``image_size = (h, w)`` camera is feature
    pixel ``(u/d_u, v/d_v)`` of its stride-s feature map.

    ``"centre"``: ``(s, s)``. ``"omnimvs"``: ``((w − 1)/(w_f − 1), (h − 1)/(h_f − 1))``, with
    ``(h_f, w_f) = (⌈h/s⌉, ⌈w/s⌉)`` the map a same-padded stride-s network gives (OmniMVS's 5×5
    stride-2 convolution padded by 2 gives ⌈w/2⌉); ``inf`` along an axis where that map is one
    pixel (every sample at 0, as ``align_corners=True`` reads a map of one pixel). Odd sizes give
    exactly s: there the two conventions agree.
    """
    checks.feature_pixels(feature_pixels)
    if feature_pixels == "centre":
        return float(stride), float(stride)

    def divisor(n: int) -> float:
        nf = -(-int(n) // int(stride))
        return (int(n) - 1) / (nf - 1) if nf > 1 else math.inf

    h, w = image_size
    return divisor(w), divisor(h)


def image_to_feature_pixels(uv: torch.Tensor, divisors, feature_pixels: str = "centre") -> torch.Tensor:
    """Image pixels ``uv (..., 2)`` (float64, NaN = invalid) -> feature pixels, same shape:
    ``(u/d_u, v/d_v)`` (:func:`feature_pixel_divisors`); ``"omnimvs"`` also makes a point with a
    negative image coordinate NaN (it reads zero there). The divisions are the ones the sweep
    kernels make, in the same order: both modes of the sweep sample the same points."""
    out = uv / torch.tensor([float(divisors[0]), float(divisors[1])], dtype=uv.dtype, device=uv.device)
    if checks.feature_pixels(feature_pixels) == "omnimvs":
        out = torch.where((uv < 0).any(-1, keepdim=True), torch.full_like(out, math.nan), out)
    return out


def sweep_grid(rig: Rig, inverse_depths: torch.Tensor, H: int, W: int, stride: int = 1,
               phi_max_deg: float = 45.0, dtype=torch.float32, device=None,
               feature_pixels: str = "centre") -> torch.Tensor:
    """Feature-pixel coordinates of every camera, hypothesis and output pixel.

    Args:
        rig: K cameras.
        inverse_depths: ``(N,)`` sphere inverse depths in 1/m (0 = the sphere at infinity).
        H, W: output equirect size.
        stride: total stride s of the feature maps: image pixel ``(u, v)`` is feature pixel
            ``(u/s, v/s)`` (SPEC §1) with ``feature_pixels="centre"``.
        feature_pixels: ``"centre"`` (SPEC §1) or ``"omnimvs"`` (OmniMVS's normalisation, for
            networks trained with it: ``u·(w_f − 1)/(w − 1)``, negative image coordinates read
            zero); see the module docstring and :func:`feature_pixel_divisors`.

    Returns:
        ``(K, N, H, W, 2)`` ``(u, v)`` feature pixels in ``dtype``, NaN where the ray lies outside
        the camera's field of view. Computed in float64.

    The point at inverse depth q along ray r is ``r/q``; camera k sees it along
    ``R_kᵀ(r/q − t_k) ∝ R_kᵀ(r − q·t_k)``, so ``q = 0`` needs no huge finite depth.
    """
    if not isinstance(rig, Rig):
        raise TypeError(f"rig: expected a fastsweep.Rig, got {type(rig).__name__}")
    if stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride}")
    checks.feature_pixels(feature_pixels)
    q = torch.as_tensor(inverse_depths, dtype=torch.float64)
    if q.ndim != 1:
        raise ValueError(f"inverse_depths: expected shape (N,), got {tuple(q.shape)}")
    device = device if device is not None else (inverse_depths.device if isinstance(inverse_depths, torch.Tensor) else None)
    q = q.to(device)
    rays = equirect_rays(H, W, phi_max_deg, device=device)
    out = []
    for k, cam in enumerate(rig.cameras):
        R, t = rig.rotations[k].to(device), rig.translations[k].to(device)
        dirs = rays[None] - q[:, None, None, None] * t  # (N, H, W, 3), rig frame
        uv = cam.project(dirs @ R)  # R_kᵀ·dirs, row vectors
        divisors = feature_pixel_divisors(cam.image_size, stride, feature_pixels)
        out.append(image_to_feature_pixels(uv, divisors, feature_pixels))
    return torch.stack(out).to(dtype)


def index_to_points(index: torch.Tensor, num_indices: int, min_depth: float,
                    max_depth: float = float("inf"), phi_max_deg: float = 45.0) -> torch.Tensor:
    """Index map ``(B, H, W)`` -> rig-frame 3D points ``(B, H, W, 3)`` along the equirect rays."""
    B, H, W = index.shape
    rays = equirect_rays(H, W, phi_max_deg, dtype=index.dtype, device=index.device)
    depth = index_to_depth(index, num_indices, min_depth, max_depth)
    return rays[None] * depth[..., None]


def normals_from_index(index: torch.Tensor, num_indices: int, min_depth: float,
                       max_depth: float = float("inf"), phi_max_deg: float = 45.0) -> torch.Tensor:
    """Ground-truth-style normals from an index map (SPEC §3).

    Index ``(B, H, W)`` -> 3D points along the rays -> cross product of central differences of the
    neighbouring points (columns wrap, rows one-sided at the border), facing the rig centre.
    Returns ``(B, 3, H, W)`` unit normals (NaN where a point is at infinity).
    """
    P = index_to_points(index, num_indices, min_depth, max_depth, phi_max_deg)  # (B, H, W, 3)
    dx = torch.roll(P, -1, dims=2) - torch.roll(P, 1, dims=2)
    dy = torch.cat([P[:, 1:2] - P[:, 0:1], P[:, 2:] - P[:, :-2], P[:, -1:] - P[:, -2:-1]], 1) \
        if P.shape[1] > 1 else torch.zeros_like(P)
    n = torch.linalg.cross(dx, dy, dim=-1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    flip = (n * P).sum(-1, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    return n.permute(0, 3, 1, 2)


def _window_sums(x: torch.Tensor, window: int) -> torch.Tensor:
    """Sums of ``(B, C, H, W)`` over ``window × window`` neighbourhoods: columns wrap (360°),
    rows past the border contribute nothing (the window is cut off, not padded with copies)."""
    r = window // 2
    B, C, H, W = x.shape
    cols = torch.arange(-r, W + r, device=x.device) % W  # any W, even one narrower than the window
    x = torch.nn.functional.pad(x[..., cols], (0, 0, r, r))
    box = torch.ones(1, 1, window, 1, dtype=x.dtype, device=x.device)
    x = torch.nn.functional.conv2d(x.reshape(B * C, 1, H + 2 * r, W + 2 * r), box)
    return torch.nn.functional.conv2d(x, box.transpose(2, 3)).reshape(B, C, H, W)


def normals_from_index_plane_fit(index: torch.Tensor, num_indices: int, min_depth: float,
                                 max_depth: float = float("inf"), phi_max_deg: float = 45.0,
                                 window: int = 11, valid: torch.Tensor | None = None) -> torch.Tensor:
    """The paper's baseline normals: the least-squares plane of the 3D points in a
    ``window × window`` neighbourhood of an index map (SPEC §3; paper: 11×11).

    Args:
        index: ``(B, H, W)`` fractional inverse-depth index (float16/bfloat16/float32/float64).
        num_indices, min_depth, max_depth, phi_max_deg: the index's hypotheses and equirect grid.
        window: odd side of the neighbourhood.
        valid: optional ``(B, H, W)`` bool; pixels outside it take no part in any fit.

    Returns:
        ``(B, 3, H, W)`` unit normals in the index's dtype (float32 for half inputs), rig frame,
        facing the rig centre (``n·p < 0`` at the pixel's own point ``p``). NaN where undefined:
        the pixel's own point is at infinity (index ≤ 0), non-finite or outside ``valid``, fewer
        than 3 points of the window are usable, or the usable points lie on a line.

    The fit is the eigenvector of the smallest eigenvalue of the points' 3×3 covariance (total
    least squares: distances measured perpendicular to the plane), computed in float64 from
    window sums of the first and second moments. Columns wrap around the 360° panorama; at the
    top and bottom rows the window is cut off at the border (an 11×11 window on row 0 holds the
    6×11 points that exist), so no point is counted twice. Points at infinity and invalid pixels
    are left out of every window they fall in. Differentiable in ``index`` where defined (the
    undefined pixels get a zero gradient, never NaN).
    """
    checks.check_float("index", index, "(B, H, W)")
    if index.ndim != 3:
        raise ValueError(f"index: expected shape (B, H, W), got {tuple(index.shape)}")
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window: expected an odd size >= 3, got {window}")
    if valid is not None and (valid.shape != index.shape or valid.dtype != torch.bool):
        raise ValueError(f"valid: expected a bool tensor of shape {tuple(index.shape)}, got "
                         f"{getattr(valid, 'dtype', type(valid).__name__)} {tuple(getattr(valid, 'shape', ()))}")
    out_dtype = index.dtype if index.dtype in (torch.float32, torch.float64) else torch.float32
    B, H, W = index.shape
    q = index_to_inverse_depth(index.double(), num_indices, min_depth, max_depth)
    ok = torch.isfinite(q) & (q > 0)
    if valid is not None:
        ok = ok & valid.to(ok.device)
    # 1/q only where defined: a where() after the division would send NaN gradients back
    depth = 1.0 / torch.where(ok, q, torch.ones_like(q))
    rays = equirect_rays(H, W, phi_max_deg, dtype=torch.float64, device=index.device)
    P = torch.where(ok[..., None], rays[None] * depth[..., None], torch.zeros_like(rays[None]))  # (B, H, W, 3)
    w = ok.double()
    x, y, z = P.unbind(-1)
    moments = torch.stack([w, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], 1)
    S = _window_sums(moments, window)
    n = S[:, 0]
    enough = ok & (n >= 3)
    n_safe = torch.where(enough, n, torch.ones_like(n))
    m = S[:, 1:4] / n_safe[:, None]  # (B, 3, H, W) window means
    i, j = torch.triu_indices(3, 3)
    second = torch.zeros(B, 3, 3, H, W, dtype=torch.float64, device=index.device)
    second[:, i, j] = S[:, 4:] / n_safe[:, None]
    second[:, j, i] = S[:, 4:] / n_safe[:, None]
    cov = second - m[:, :, None] * m[:, None, :]
    cov = cov.permute(0, 3, 4, 1, 2)  # (B, H, W, 3, 3)
    # undefined pixels get a harmless matrix with distinct eigenvalues, so that eigh's backward
    # (which divides by eigenvalue gaps) stays finite there
    spare = torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, device=index.device))
    cov = torch.where(enough[..., None, None], cov, spare)
    evals, evecs = torch.linalg.eigh(cov)
    normal = evecs[..., 0]  # (B, H, W, 3), smallest eigenvalue first
    # collinear points: the two smallest eigenvalues both vanish against the largest
    scale = evals[..., 2].detach().clamp_min(torch.finfo(torch.float64).tiny)
    planar = evals[..., 1].detach() > 1e-10 * scale
    defined = enough & planar
    facing = (normal * P).sum(-1, keepdim=True) > 0
    normal = torch.where(facing, -normal, normal)
    normal = torch.where(defined[..., None], normal, torch.full_like(normal, float("nan")))
    return normal.permute(0, 3, 1, 2).to(out_dtype)
