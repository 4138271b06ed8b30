"""Fisheye camera models and multi-camera rigs (SPEC §1).

Conventions (those of the public OmniMVS code and datasets):

* camera frame: x right, y down, z forward (optical axis);
* pixels are ``(u, v) = (col, row)``, 0-based, an integer is a pixel centre;
* a rig pose ``[rx, ry, rz, tx, ty, tz]`` is a Rodrigues vector and a translation that map camera
  coordinates to rig coordinates, ``p_rig = R p_cam + t``.

Every model works on any leading shape, device and dtype and is differentiable in the points.
Float64 inputs are computed in float64; float32/float16/bfloat16 inputs are computed in float32
(the real rigs' 12th–17th degree polynomials lose up to 7e-3 px in float32; use float64 points
where that matters, as :func:`fastsweep.sweep_grid` does).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Sequence

import torch

from .dtypes import acc_dtype

__all__ = [
    "CameraModel",
    "OCamModel",
    "KannalaBrandtModel",
    "Rig",
    "camera_from_dict",
    "rodrigues",
    "load_omnimvs_images",
]


def _check_points(name: str, x: torch.Tensor, last: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x)
    if x.ndim < 1 or x.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    return x


def _horner(coeffs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Σ coeffs[i]·x^i (coeffs ascending)."""
    acc = torch.zeros_like(x) + coeffs[-1]
    for c in coeffs.flip(0)[1:]:
        acc = acc * x + c
    return acc


def _horner_with_derivative(coeffs: torch.Tensor, x: torch.Tensor):
    acc = torch.zeros_like(x) + coeffs[-1]
    der = torch.zeros_like(x)
    for c in coeffs.flip(0)[1:]:
        der = der * x + acc
        acc = acc * x + c
    return acc, der


def _solve_monotone(coeffs: torch.Tensor, target: torch.Tensor, lo: float, hi: float,
                    seed: torch.Tensor, iters: int = 60) -> torch.Tensor:
    """Solve Σ coeffs_i θ^i = target for θ in [lo, hi] (polynomial increasing there).

    Safeguarded Newton: a Newton step that leaves the bracket becomes a bisection, so the
    iteration converges wherever a root is bracketed. Runs without autograd; the caller attaches
    the gradient with one implicit-function step.
    """
    with torch.no_grad():
        lo_t = torch.full_like(target, lo)
        hi_t = torch.full_like(target, hi)
        theta = seed.clamp(lo, hi)
        tol = 1e-13 if target.dtype == torch.float64 else 1e-6
        for _ in range(iters):
            f, df = _horner_with_derivative(coeffs, theta)
            f = f - target
            above = f > 0
            hi_t = torch.where(above, theta, hi_t)
            lo_t = torch.where(above, lo_t, theta)
            step = f / torch.where(df > 0, df, torch.ones_like(df))
            newton = theta - step
            bad = (df <= 0) | (newton <= lo_t) | (newton >= hi_t) | ~torch.isfinite(newton)
            new = torch.where(bad, 0.5 * (lo_t + hi_t), newton)
            delta = (new - theta).abs()
            theta = new
            finite = torch.isfinite(delta)
            if not bool((delta[finite] > tol).any()):
                break
    return theta


class CameraModel:
    """Base class of the camera models: ``project`` / ``unproject`` and the valid-pixel mask."""

    image_size: tuple[int, int]  # (h, w)
    max_fov: float  # degrees

    def project(self, points: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _params(self, like: torch.Tensor, *names: str):
        dt = acc_dtype(like)
        return [getattr(self, n).to(device=like.device, dtype=dt) for n in names]

    def valid_mask(self, stride: int = 1, device=None) -> torch.Tensor:
        """Pixels whose ray lies inside ``max_fov``: ``(ceil(h/s), ceil(w/s))`` bool.

        Replaces the ``invalid_mask`` PNGs that OmniMVS configs name (derived from the model).
        Feature pixel j sits on image pixel ``s·j`` (SPEC §1, stride convention). Both shipped
        models answer in closed form (:meth:`_inside_fov`): a full-resolution mask of the real
        rigs costs milliseconds, where unprojecting every pixel (the fallback for other models)
        costs its Newton solves — seconds to minutes on a loaded CPU.
        """
        if int(stride) < 1:
            raise ValueError(f"stride: expected a positive integer, got {stride}")
        h, w = self.image_size
        v = torch.arange(0, h, int(stride), dtype=torch.float64, device=device)
        u = torch.arange(0, w, int(stride), dtype=torch.float64, device=device)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        return self._inside_fov(uu, vv)

    def _inside_fov(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``u, v`` float64 pixel coordinates (same shape) -> bool: the ray is inside ``max_fov``."""
        return torch.isfinite(self.unproject(torch.stack([u, v], -1))).all(-1)


@dataclass(eq=False)
class OCamModel(CameraModel):
    """Scaramuzza's OCamCalib omnidirectional model, as in the OmniMVS datasets.

    Args:
        inv_poly: a_0..a_n, ascending, the ``invpol`` world-to-image polynomial ρ(θ).
        poly: p_0..p_m, ascending, the direct (image-to-world) polynomial z(ρ), ``ss`` in MATLAB.
        center: ``(row_c, col_c)``.
        affine: ``(c, d, e)``.
        image_size: ``(h, w)``.
        max_fov: full field of view in degrees (220 for the OmniMVS rigs).

    Projection (SPEC §1): ``r = sqrt(X²+Y²)``, ``θ = atan2(−Z, r)``, ``ρ = Σ a_i θ^i``,
    ``x = Y/r·ρ``, ``y = X/r·ρ``, ``row = c·x + d·y + row_c``, ``col = e·x + y + col_c``; NaN
    where ``θ + π/2 > max_fov/2``.
    """

    inv_poly: Sequence[float]
    poly: Sequence[float]
    center: Sequence[float]
    affine: Sequence[float] = (1.0, 0.0, 0.0)
    image_size: Sequence[int] = (768, 800)
    max_fov: float = 220.0

    def __post_init__(self):
        self.inv_poly = torch.as_tensor(list(self.inv_poly), dtype=torch.float64)
        self.poly = torch.as_tensor(list(self.poly), dtype=torch.float64)
        if self.inv_poly.ndim != 1 or self.inv_poly.numel() < 2:
            raise ValueError(f"inv_poly: expected at least 2 coefficients, got {self.inv_poly.tolist()}")
        if self.poly.ndim != 1 or self.poly.numel() < 1:
            raise ValueError(f"poly: expected at least 1 coefficient, got {self.poly.tolist()}")
        center = [float(x) for x in self.center]
        affine = [float(x) for x in self.affine]
        if len(center) != 2:
            raise ValueError(f"center: expected [row_c, col_c], got {center}")
        if len(affine) != 3:
            raise ValueError(f"affine: expected [c, d, e], got {affine}")
        self.center = tuple(center)
        self.affine = tuple(affine)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.max_fov = float(self.max_fov)
        self.theta_max = self.max_fov / 2.0 * math.pi / 180.0 - math.pi / 2.0
        self._rho_max = float(_horner(self.inv_poly, torch.tensor(self.theta_max, dtype=torch.float64)))

    # θ is the elevation from the image plane: θ = -π/2 on the optical axis.
    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Camera-frame points ``(..., 3)`` -> pixels ``(..., 2)`` ``(u, v)``, NaN outside the FoV."""
        points = _check_points("points", points, 3)
        out_dtype = points.dtype
        p = points.to(acc_dtype(points))
        (a,) = self._params(p, "inv_poly")
        c, d, e = self.affine
        row_c, col_c = self.center
        X, Y, Z = p.unbind(-1)
        r = torch.sqrt(X * X + Y * Y)
        theta = torch.atan2(-Z, r)
        rho = _horner(a, theta)
        on_axis = r == 0
        scale = torch.where(on_axis, torch.zeros_like(rho), rho / torch.where(on_axis, torch.ones_like(r), r))
        x = Y * scale
        y = X * scale
        row = c * x + d * y + row_c
        col = e * x + y + col_c
        uv = torch.stack([col, row], -1)
        invalid = (theta > self.theta_max) | (on_axis & (Z <= 0)) | ~torch.isfinite(p).all(-1)
        uv = torch.where(invalid[..., None], torch.full_like(uv, float("nan")), uv)
        return uv.to(out_dtype)

    def _undo_affine(self, uv: torch.Tensor):
        c, d, e = self.affine
        row_c, col_c = self.center
        u, v = uv.unbind(-1)
        dr, dc = v - row_c, u - col_c
        det = c - d * e
        x = (dr - d * dc) / det
        y = (c * dc - e * dr) / det
        return x, y

    def _inside_fov(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        # ρ(θ) grows monotonically on the valid range, so a pixel is inside max_fov exactly when
        # its radius (affine undone) is at most ρ(θ_max): the test unproject() makes after its
        # Newton solve, without the solve (tested equal on both real rigs)
        x, y = self._undo_affine(torch.stack([u, v], -1))
        return torch.sqrt(x * x + y * y) <= self._rho_max

    def unproject(self, uv: torch.Tensor, method: str = "exact") -> torch.Tensor:
        """Pixels ``(..., 2)`` -> unit camera-frame rays ``(..., 3)``, NaN outside the FoV.

        ``method="exact"`` (default) inverts :meth:`project` (Newton on ``Σ a_i θ^i = ρ``, seeded
        by the direct polynomial), so ``project(unproject(uv)) == uv``. ``method="poly"`` is the
        OmniMVS unprojection through ``poly``: ``z = Σ p_i ρ^i``, ray = ``(y, x, −z)``
        normalised; it differs from the exact inverse by up to a few pixels on real rigs.

        Pixels within ``a_0``-ish of the centre (where the fitted ``inv_poly`` does not reach 0)
        map to the optical axis.
        """
        uv = _check_points("uv", uv, 2)
        out_dtype = uv.dtype
        q = uv.to(acc_dtype(uv))
        x, y = self._undo_affine(q)
        rho = torch.sqrt(x * x + y * y)
        a, p = self._params(q, "inv_poly", "poly")
        z = _horner(p, rho)
        if method == "poly":
            ray = torch.stack([y, x, -z], -1)
            ray = ray / torch.linalg.vector_norm(ray, dim=-1, keepdim=True)
            # the direct polynomial's own angle decides the FoV check for this option
            theta = torch.atan2(z, rho)
        elif method == "exact":
            seed = torch.atan2(z, rho)
            theta0 = _solve_monotone(a, rho.detach(), -math.pi / 2, self.theta_max, seed.detach())
            # one implicit-function step attaches dθ/dρ = 1/a'(θ) for autograd
            f, df = _horner_with_derivative(a, theta0)
            theta = theta0 - (f - rho) / df
            cos_t, sin_t = torch.cos(theta), torch.sin(theta)
            centre = rho == 0
            inv_rho = 1.0 / torch.where(centre, torch.ones_like(rho), rho)
            ray = torch.stack([
                torch.where(centre, torch.zeros_like(rho), cos_t * y * inv_rho),
                torch.where(centre, torch.zeros_like(rho), cos_t * x * inv_rho),
                torch.where(centre, torch.ones_like(rho), -sin_t),
            ], -1)
            theta = torch.where(rho > self._rho_max, torch.full_like(theta, math.inf), theta)
        else:
            raise ValueError(f"method: expected 'exact' or 'poly', got {method!r}")
        invalid = (theta > self.theta_max) | ~torch.isfinite(q).all(-1)
        ray = torch.where(invalid[..., None], torch.full_like(ray, float("nan")), ray)
        return ray.to(out_dtype)

    @classmethod
    def from_ocamcalib(cls, path: str | os.PathLike, max_fov: float = 220.0) -> "OCamModel":
        """Read an OCamCalib ``calib_results.txt``: direct poly, inverse poly, centre, affine, size.

        Each of the five blocks is the first non-comment line after the previous block; the
        polynomials start with their coefficient count, as OCamCalib writes them.
        """
        with open(path) as fh:
            rows = [ln.split() for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
        if len(rows) < 5:
            raise ValueError(f"{path}: expected 5 blocks (poly, inv_poly, center, affine, size), got {len(rows)}")
        poly = _counted(rows[0], f"{path}: direct polynomial")
        inv_poly = _counted(rows[1], f"{path}: inverse polynomial")
        center = [float(v) for v in rows[2][:2]]
        affine = [float(v) for v in rows[3][:3]]
        size = [int(float(v)) for v in rows[4][:2]]
        return cls(inv_poly=inv_poly, poly=poly, center=center, affine=affine, image_size=size,
                   max_fov=max_fov)


    def to_dict(self) -> dict:
        """Plain JSON/YAML-able parameters (Python floats: an exact round trip through
        :func:`camera_from_dict`, JSON and YAML)."""
        return {"model": "ocam", "inv_poly": self.inv_poly.tolist(), "poly": self.poly.tolist(),
                "center": list(self.center), "affine": list(self.affine),
                "image_size": list(self.image_size), "max_fov": self.max_fov}

def _counted(values, what: str) -> list[float]:
    vals = [float(v) for v in values]
    if not vals:
        raise ValueError(f"{what}: expected the coefficient count followed by the coefficients, got nothing")
    n = int(vals[0])
    if n != len(vals) - 1:
        raise ValueError(f"{what}: leading count {n} does not match {len(vals) - 1} coefficients")
    return vals[1:]


@dataclass(eq=False)
class KannalaBrandtModel(CameraModel):
    """OpenCV's fisheye model (``cv2.fisheye``, Kannala–Brandt, K and D = k1..k4).

    ``θ = atan2(sqrt(X²+Y²), Z)``, ``θ_d = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸)``,
    ``(x', y') = θ_d·(X, Y)/sqrt(X²+Y²)``, ``u = fx(x' + α·y') + cx``, ``v = fy·y' + cy``.
    Equal to ``cv2.fisheye.projectPoints`` in front of the camera; unlike it, also defined past
    90° (up to ``max_fov/2``) as long as ``θ_d`` keeps increasing.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k: Sequence[float] = (0.0, 0.0, 0.0, 0.0)
    alpha: float = 0.0
    image_size: Sequence[int] = (768, 800)
    max_fov: float = 180.0

    def __post_init__(self):
        k = [float(v) for v in self.k]
        if len(k) != 4:
            raise ValueError(f"k: expected 4 coefficients k1..k4, got {k}")
        # θ_d = Σ c_i θ^i with c = [0, 1, 0, k1, 0, k2, 0, k3, 0, k4]
        coeffs = [0.0, 1.0, 0.0, k[0], 0.0, k[1], 0.0, k[2], 0.0, k[3]]
        self.k = tuple(k)
        self.coeffs = torch.tensor(coeffs, dtype=torch.float64)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.max_fov = float(self.max_fov)
        self.theta_max = self.max_fov / 2.0 * math.pi / 180.0
        self._thetad_max = float(_horner(self.coeffs, torch.tensor(self.theta_max, dtype=torch.float64)))

    @classmethod
    def from_opencv(cls, K, D, image_size, max_fov: float = 180.0) -> "KannalaBrandtModel":
        """From OpenCV's ``K`` (3×3) and ``D`` (4 values); ``image_size = (h, w)``."""
        K = torch.as_tensor(K, dtype=torch.float64).reshape(3, 3)
        D = torch.as_tensor(D, dtype=torch.float64).reshape(-1)
        if D.numel() != 4:
            raise ValueError(f"D: expected 4 coefficients k1..k4, got {D.numel()}")
        fx, fy = float(K[0, 0]), float(K[1, 1])
        return cls(fx=fx, fy=fy, cx=float(K[0, 2]), cy=float(K[1, 2]), k=D.tolist(),
                   alpha=float(K[0, 1]) / fx, image_size=image_size, max_fov=max_fov)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Camera-frame points ``(..., 3)`` -> pixels ``(..., 2)``, NaN outside ``max_fov``."""
        points = _check_points("points", points, 3)
        out_dtype = points.dtype
        p = points.to(acc_dtype(points))
        (c,) = self._params(p, "coeffs")
        X, Y, Z = p.unbind(-1)
        r = torch.sqrt(X * X + Y * Y)
        theta = torch.atan2(r, Z)
        thetad = _horner(c, theta)
        on_axis = r == 0
        scale = torch.where(on_axis, torch.zeros_like(r), thetad / torch.where(on_axis, torch.ones_like(r), r))
        xd, yd = X * scale, Y * scale
        u = self.fx * (xd + self.alpha * yd) + self.cx
        v = self.fy * yd + self.cy
        uv = torch.stack([u, v], -1)
        invalid = (theta > self.theta_max) | (on_axis & (Z <= 0)) | ~torch.isfinite(p).all(-1)
        uv = torch.where(invalid[..., None], torch.full_like(uv, float("nan")), uv)
        return uv.to(out_dtype)

    def _inside_fov(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        # θ_d(θ) increases on the valid range: inside max_fov iff the distorted radius is at most
        # θ_d(θ_max), the test unproject() makes after its solve
        yd = (v - self.cy) / self.fy
        xd = (u - self.cx) / self.fx - self.alpha * yd
        return torch.sqrt(xd * xd + yd * yd) <= self._thetad_max

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``, NaN outside ``max_fov``."""
        uv = _check_points("uv", uv, 2)
        out_dtype = uv.dtype
        q = uv.to(acc_dtype(uv))
        (c,) = self._params(q, "coeffs")
        u, v = q.unbind(-1)
        yd = (v - self.cy) / self.fy
        xd = (u - self.cx) / self.fx - self.alpha * yd
        thetad = torch.sqrt(xd * xd + yd * yd)
        theta0 = _solve_monotone(c, thetad.detach(), 0.0, self.theta_max, thetad.detach())
        f, df = _horner_with_derivative(c, theta0)
        theta = theta0 - (f - thetad) / df
        centre = thetad == 0
        inv = 1.0 / torch.where(centre, torch.ones_like(thetad), thetad)
        s = torch.sin(theta)
        ray = torch.stack([
            torch.where(centre, torch.zeros_like(s), s * xd * inv),
            torch.where(centre, torch.zeros_like(s), s * yd * inv),
            torch.where(centre, torch.ones_like(s), torch.cos(theta)),
        ], -1)
        invalid = (thetad > self._thetad_max) | ~torch.isfinite(q).all(-1)
        ray = torch.where(invalid[..., None], torch.full_like(ray, float("nan")), ray)
        return ray.to(out_dtype)


    def to_dict(self) -> dict:
        """Plain JSON/YAML-able parameters (see :func:`camera_from_dict`)."""
        return {"model": "kannala_brandt", "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "k": list(self.k), "alpha": self.alpha, "image_size": list(self.image_size),
                "max_fov": self.max_fov}


_CAMERA_MODELS = {"ocam": OCamModel, "kannala_brandt": KannalaBrandtModel}


def camera_from_dict(d: dict) -> CameraModel:
    """The camera model of ``d = camera.to_dict()`` (``d["model"]``: ``"ocam"`` or
    ``"kannala_brandt"``; the other keys are the model's constructor arguments)."""
    if not isinstance(d, dict) or "model" not in d:
        raise ValueError(f"camera: expected a dict with a 'model' key, got {d!r}")
    kind = d["model"]
    if kind not in _CAMERA_MODELS:
        raise ValueError(f"camera: model {kind!r} is not supported (expected one of {sorted(_CAMERA_MODELS)})")
    params = {k: v for k, v in d.items() if k != "model"}
    try:
        return _CAMERA_MODELS[kind](**params)
    except TypeError as e:
        raise ValueError(f"camera: bad parameters for model {kind!r}: {e}") from None

def rodrigues(rvec: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``(..., 3)`` -> rotation matrices ``(..., 3, 3)`` (same dtype)."""
    rvec = _check_points("rvec", rvec, 3)
    theta = torch.linalg.vector_norm(rvec, dim=-1, keepdim=True)
    small = theta < 1e-12
    k = rvec / torch.where(small, torch.ones_like(theta), theta)
    kx, ky, kz = k.unbind(-1)
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*k.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rvec.dtype, device=rvec.device).expand_as(Kx)
    s = torch.sin(theta)[..., None]
    c = (1 - torch.cos(theta))[..., None]
    R = eye + s * Kx + c * (Kx @ Kx)
    return torch.where(small[..., None], eye, R)


class Rig:
    """K cameras with poses around the rig centre (rig frame: y down, cameras in the x–z plane).

    Args:
        cameras: K camera models.
        poses: ``(K, 6)`` ``[rx, ry, rz, tx, ty, tz]`` camera-to-rig (``p_rig = R p_cam + t``).
        min_depth: the sweep's minimum depth in metres (``omnimvs_sweep_min_depth``), if known.
    """

    def __init__(self, cameras: Sequence[CameraModel], poses, min_depth: float | None = None,
                 image_paths: Sequence[str] | None = None):
        self.cameras = list(cameras)
        poses = torch.as_tensor(poses, dtype=torch.float64)
        if poses.shape != (len(self.cameras), 6):
            raise ValueError(f"poses: expected shape ({len(self.cameras)}, 6) for {len(self.cameras)} "
                             f"cameras, got {tuple(poses.shape)}")
        self.poses = poses
        self.rotations = rodrigues(poses[:, :3])  # (K, 3, 3) camera -> rig
        self.translations = poses[:, 3:].clone()  # (K, 3) camera centres in the rig frame
        self.min_depth = min_depth
        self.image_paths = list(image_paths) if image_paths is not None else None

    def __len__(self) -> int:
        return len(self.cameras)

    def __repr__(self) -> str:
        kinds = ", ".join(type(c).__name__ for c in self.cameras)
        return f"Rig({len(self)} cameras: {kinds}; min_depth={self.min_depth})"

    def _pose(self, k: int, like: torch.Tensor):
        if not 0 <= k < len(self):
            raise IndexError(f"k: camera index {k} out of range for a rig of {len(self)} cameras")
        dt = acc_dtype(like)
        return (self.rotations[k].to(like.device, dt), self.translations[k].to(like.device, dt))

    def rig_to_camera(self, k: int, p_rig: torch.Tensor) -> torch.Tensor:
        """Rig-frame points ``(..., 3)`` -> camera k's frame, ``R_kᵀ (p − t_k)``."""
        p_rig = _check_points("p_rig", p_rig, 3)
        R, t = self._pose(k, p_rig)
        return ((p_rig.to(R.dtype) - t) @ R).to(p_rig.dtype)

    def camera_to_rig(self, k: int, p_cam: torch.Tensor) -> torch.Tensor:
        """Camera k's points ``(..., 3)`` -> rig frame, ``R_k p + t_k``."""
        p_cam = _check_points("p_cam", p_cam, 3)
        R, t = self._pose(k, p_cam)
        return (p_cam.to(R.dtype) @ R.T + t).to(p_cam.dtype)

    def valid_masks(self, stride: int = 1, device=None) -> torch.Tensor:
        """``(K, ceil(h/s), ceil(w/s))`` bool: pixels inside each camera's FoV (same image size)."""
        masks = [cam.valid_mask(stride, device=device) for cam in self.cameras]
        shapes = {tuple(m.shape) for m in masks}
        if len(shapes) != 1:
            raise ValueError(f"cameras: valid_masks needs one image size for all cameras, got {shapes}")
        return torch.stack(masks)

    def scaled(self, scale: float) -> "Rig":
        """The same lenses and poses with images resized by ``scale`` (to train or run small).

        A full-resolution pixel ``u`` lands on ``(u + 0.5)·s − 0.5`` (pixel centres, as
        ``cv2.resize`` maps them); OCam: centre likewise, ρ polynomial ``inv_poly·s``, direct
        polynomial ``p_i·s^(1−i)``; Kannala–Brandt: ``fx, fy·s``, centre likewise. Image sizes
        round to the nearest pixel. ``scale == 1`` returns the rig itself.
        """
        s = float(scale)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"scale: expected a positive finite factor, got {scale}")
        if s == 1.0:
            return self
        cams = []
        for cam in self.cameras:
            h, w = cam.image_size
            size = (int(round(h * s)), int(round(w * s)))
            if min(size) < 1:
                raise ValueError(f"scale: {scale} shrinks the {w}x{h} (W x H) images to nothing")
            if isinstance(cam, OCamModel):
                poly = [p * s ** (1 - i) for i, p in enumerate(cam.poly.tolist())]
                cams.append(OCamModel(inv_poly=[a * s for a in cam.inv_poly.tolist()], poly=poly,
                                      center=[(c + 0.5) * s - 0.5 for c in cam.center], affine=list(cam.affine),
                                      image_size=size, max_fov=cam.max_fov))
            elif isinstance(cam, KannalaBrandtModel):
                cams.append(KannalaBrandtModel(fx=cam.fx * s, fy=cam.fy * s, cx=(cam.cx + 0.5) * s - 0.5,
                                               cy=(cam.cy + 0.5) * s - 0.5, k=list(cam.k), alpha=cam.alpha,
                                               image_size=size, max_fov=cam.max_fov))
            else:
                raise TypeError(f"rig: cannot scale a {type(cam).__name__} camera")
        return Rig(cams, self.poses.clone(), min_depth=self.min_depth)

    # ---- loaders -------------------------------------------------------------------------
    @classmethod
    def from_omnimvs_config(cls, path: str | os.PathLike) -> "Rig":
        """An OmniMVS ``config.yaml`` (``cameras: [{model: ocam, poly, inv_poly, center, ...}]``).

        The leading value of ``poly``/``inv_poly`` is the coefficient count. Image paths of every
        frame follow ``dataset.img_fmt`` (see :func:`load_omnimvs_images`).
        """
        import yaml

        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: OmniMVS config not found")
        try:
            with open(path) as fh:
                cfg = yaml.safe_load(fh)
        except (yaml.YAMLError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not a YAML file ({type(e).__name__})") from None
        if not isinstance(cfg, dict) or not isinstance(cfg.get("cameras"), list) or not cfg["cameras"]:
            raise ValueError(f"{path}: not an OmniMVS config (no 'cameras' list)")
        cams, poses = [], []
        for i, cam in enumerate(cfg["cameras"]):
            where = f"{path}: camera {i}"
            if not isinstance(cam, dict):
                raise ValueError(f"{where}: expected a mapping of camera fields, got {type(cam).__name__}")
            model = str(cam.get("model", "ocam")).lower()
            if model != "ocam":
                raise ValueError(f"{where}: model {model!r} is not supported (expected 'ocam')")
            missing = [k for k in ("poly", "inv_poly", "center", "image_size", "pose") if k not in cam]
            if missing:
                raise ValueError(f"{where}: missing {', '.join(missing)} (an OmniMVS camera needs poly, inv_poly, "
                                 "center, image_size and pose)")
            try:
                pose = [float(v) for v in cam["pose"]]
                if len(pose) != 6:
                    raise ValueError(f"expected 6 values [rx, ry, rz, tx, ty, tz], got {len(pose)}")
                cams.append(OCamModel(
                    inv_poly=_counted(cam["inv_poly"], "inv_poly"), poly=_counted(cam["poly"], "poly"),
                    center=[float(v) for v in cam["center"]],
                    affine=[float(v) for v in cam.get("affine", [1.0, 0.0, 0.0])],
                    image_size=[int(v) for v in cam["image_size"]], max_fov=float(cam.get("max_fov", 220.0)),
                ))
            except (TypeError, ValueError) as e:
                field = "pose" if "6 values" in str(e) else None
                raise ValueError(f"{where}: {field + ': ' if field else ''}{e}") from None
            poses.append(pose)
        min_depth = (cfg.get("config") or {}).get("omnimvs_sweep_min_depth")
        rig = cls(cams, poses, min_depth=float(min_depth) if min_depth is not None else None)
        rig.config_path = path
        rig.config = cfg
        return rig

    @classmethod
    def from_ocamcalib(cls, calib_paths: Sequence[str | os.PathLike], poses_path: str | os.PathLike,
                       max_fov: float = 220.0, min_depth: float | None = None) -> "Rig":
        """OCamCalib ``calib_results.txt`` files (one per camera) and a ``poses.txt``.

        ``poses.txt``: one line per camera, six numbers ``rx ry rz tx ty tz`` (commas or
        spaces; ``#`` comments), camera-to-rig as in OmniMVS configs.
        """
        cams = [OCamModel.from_ocamcalib(p, max_fov=max_fov) for p in calib_paths]
        with open(poses_path) as fh:
            rows = [ln.split("#")[0].replace(",", " ").split() for ln in fh]
        poses = [[float(v) for v in r] for r in rows if r]
        if len(poses) != len(cams) or any(len(p) != 6 for p in poses):
            raise ValueError(f"{poses_path}: expected {len(cams)} lines of 6 numbers (rx ry rz tx ty tz)")
        return cls(cams, poses, min_depth=min_depth)

    @classmethod
    def from_opencv(cls, Ks, Ds, poses, image_sizes, max_fov: float = 180.0,
                    min_depth: float | None = None) -> "Rig":
        """Cameras calibrated with ``cv2.fisheye``: K (3×3) and D (k1..k4) per camera."""
        if not (len(Ks) == len(Ds) == len(image_sizes)):
            raise ValueError(f"Ks, Ds, image_sizes: expected one per camera, got {len(Ks)}, {len(Ds)}, "
                             f"{len(image_sizes)}")
        cams = [KannalaBrandtModel.from_opencv(K, D, s, max_fov=max_fov)
                for K, D, s in zip(Ks, Ds, image_sizes)]
        return cls(cams, poses, min_depth=min_depth)


    # ---- plain-container form (checkpoints, JSON, YAML) -----------------------------------
    FORMAT = "fastsweep-rig/1"

    def to_dict(self) -> dict:
        """The rig as plain lists/floats/strings: every camera's model and parameters, its pose,
        ``min_depth``. ``Rig.from_dict(rig.to_dict())`` rebuilds it exactly (Python floats keep
        float64, and JSON/YAML write floats with ``repr``, so the round trip through either is
        exact too). Loads with ``torch.load(weights_only=True)`` inside a checkpoint.

        ``{"format": "fastsweep-rig/1", "min_depth": float | None,
        "cameras": [{"model": "ocam" | "kannala_brandt", ...parameters, "pose": [rx, ry, rz, tx, ty, tz]}],
        "image_paths": [...]}`` (``image_paths`` only when set).
        """
        cams = []
        for cam, pose in zip(self.cameras, self.poses.tolist()):
            if not hasattr(cam, "to_dict"):
                raise TypeError(f"cameras: {type(cam).__name__} has no to_dict(); cannot serialise this rig")
            cams.append({**cam.to_dict(), "pose": pose})
        d = {"format": self.FORMAT, "min_depth": None if self.min_depth is None else float(self.min_depth),
             "cameras": cams}
        if self.image_paths is not None:
            d["image_paths"] = list(self.image_paths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Rig":
        """The rig of ``d = rig.to_dict()``; a clear error names what is missing or wrong."""
        if not isinstance(d, dict):
            raise TypeError(f"d: expected a dict from Rig.to_dict(), got {type(d).__name__}")
        fmt = d.get("format")
        if fmt != cls.FORMAT:
            raise ValueError(f"d: format {fmt!r} is not {cls.FORMAT!r} (not a Rig.to_dict() dict?)")
        if not isinstance(d.get("cameras"), list) or not d["cameras"]:
            raise ValueError("d: 'cameras' must be a non-empty list")
        cams, poses = [], []
        for i, c in enumerate(d["cameras"]):
            if not isinstance(c, dict) or "pose" not in c:
                raise ValueError(f"d: camera {i}: expected a dict with a 'pose' key")
            poses.append([float(v) for v in c["pose"]])
            cams.append(camera_from_dict({k: v for k, v in c.items() if k != "pose"}))
        min_depth = d.get("min_depth")
        return cls(cams, poses, min_depth=None if min_depth is None else float(min_depth),
                   image_paths=d.get("image_paths"))

def load_omnimvs_images(rig_or_config, frame: int | None = None, grey: bool = False) -> list:
    """Read one frame of an OmniMVS-format capture: K images (``numpy`` uint8, RGB or grey).

    Paths follow ``dataset.img_fmt % (cam_id, frame)`` relative to the config's folder (the
    format the public datasets use, e.g. ``cam%d/%04d.png``); ``frame`` defaults to
    ``dataset.start``.
    """
    import cv2

    rig = rig_or_config if isinstance(rig_or_config, Rig) else Rig.from_omnimvs_config(rig_or_config)
    cfg = getattr(rig, "config", None)
    if cfg is None:
        raise ValueError("rig_or_config: this rig was not loaded from an OmniMVS config.yaml")
    ds = cfg.get("dataset") or {}
    fmt = ds.get("img_fmt", "cam%d/%04d.png")
    frame = int(ds.get("start", 1)) if frame is None else int(frame)
    root = os.path.dirname(os.path.abspath(rig.config_path))
    images = []
    for i, cam in enumerate(cfg["cameras"]):
        cam_id = int(cam.get("cam_id", i + 1))  # the number in the folder name (cam1), as the dataset names it
        p = os.path.join(root, fmt % (cam_id, frame))
        if not os.path.isfile(p):  # asked first: cv2.imread would print its own warning on stderr
            raise FileNotFoundError(f"{p}: image of camera {cam_id}, frame {frame} not found")
        img = cv2.imread(p, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{p}: image of camera {cam_id}, frame {frame} could not be read")
        images.append(img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return images
