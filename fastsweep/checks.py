"""Argument checks shared by the public ops, the references and the kernels' launchers (the
accumulation-dtype rule lives in :mod:`fastsweep.dtypes`, below the camera models).

Each check names the argument and the expected shape, and runs before any kernel launch.
"""

from __future__ import annotations

import math

import torch

from .dtypes import FLOAT_DTYPES, acc_dtype  # noqa: F401  (re-exported: the ops and references use them from here)
from .packed_rig import FEATURE_PIXELS


def _shape(t) -> str:
    return str(tuple(t.shape)) if isinstance(t, torch.Tensor) else type(t).__name__


def check_float(name: str, t, expected: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor of shape {expected}, got {type(t).__name__}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name}: expected a floating tensor (float16/bfloat16/float32/float64) of shape "
                        f"{expected}, got dtype {t.dtype}")
    return t


def _finite(value):
    # a finite float of a Python / NumPy / one-element tensor number, else None (bools and
    # strings are not numbers here: float(True) and float("32") would pass them)
    if isinstance(value, (bool, str)):
        return None
    try:
        f = float(value)
    except (TypeError, ValueError, RuntimeError):
        return None
    return f if math.isfinite(f) else None


def integer(name: str, value, expected: str = "an integer") -> int:
    """``value`` as an ``int``: an int or an integral float / NumPy / tensor scalar (32, 32.0);
    anything else (32.5, nan, "32", True) is refused naming ``name`` instead of truncated."""
    f = _finite(value)
    if f is None or f != int(f):
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
    return int(f)


def finite_float(name: str, value, expected: str = "a finite number") -> float:
    """``value`` as a finite ``float``; NaN, ±inf, bools and non-numbers are refused naming ``name``."""
    f = _finite(value)
    if f is None:
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
    return f


def feature_pixels(value) -> str:
    """The feature-pixel convention of a sweep (:mod:`fastsweep.geometry`): ``"centre"`` or ``"omnimvs"``."""
    if not isinstance(value, str) or value not in FEATURE_PIXELS:
        raise ValueError(f"feature_pixels: expected 'centre' (feature pixel j on image pixel s·j, SPEC §1) or "
                         f"'omnimvs' (OmniMVS's u·(w_f − 1)/(w − 1)), got {value!r}")
    return value


def grid_feature_pixels(grid, value) -> str:
    """``feature_pixels`` of a sweep: any convention for the rig mode; a grid holds feature pixels
    already, so with one only the default is taken (another would be silently ignored)."""
    feature_pixels(value)
    if grid is not None and value != "centre":
        raise ValueError(f"feature_pixels: {value!r} applies to the rig mode (rig=, inverse_depths=, size=); a grid "
                         "holds feature pixels already: make it with fs.sweep_grid(..., feature_pixels=...)")
    return value


def same_device(**tensors: torch.Tensor) -> None:
    devs = {n: t.device for n, t in tensors.items()}
    if len(set(devs.values())) > 1:
        raise ValueError("tensors on different devices: " + ", ".join(f"{n} on {d}" for n, d in devs.items()))


def sweep_features(features) -> torch.Tensor:
    """``(B, K, C, h, w)`` tensor, or a list of K ``(B, C, h, w)`` tensors -> ``(B, K, C, h, w)``."""
    if isinstance(features, (list, tuple)):
        if len(features) == 0:
            raise ValueError("features: expected a list of K (B, C, h, w) tensors, got an empty list")
        for k, f in enumerate(features):
            check_float(f"features[{k}]", f, "(B, C, h, w)")
            if f.ndim != 4:
                raise ValueError(f"features[{k}]: expected shape (B, C, h, w), got {_shape(f)}")
            if f.shape != features[0].shape or f.dtype != features[0].dtype:
                raise ValueError(f"features[{k}]: expected the shape and dtype of features[0] "
                                 f"{_shape(features[0])} {features[0].dtype}, got {_shape(f)} {f.dtype}")
        same_device(**{f"features[{k}]": f for k, f in enumerate(features)})
        return torch.stack(list(features), 1)
    check_float("features", features, "(B, K, C, h, w)")
    if features.ndim != 5:
        raise ValueError(f"features: expected shape (B, K, C, h, w) or a list of K (B, C, h, w), "
                         f"got {_shape(features)}")
    return features


def sweep_cameras(features: torch.Tensor) -> torch.Tensor:
    """``(B, K, C, h, w)`` with K >= 1: the camera-major output's channel count K·C must name C
    (every other axis may be empty)."""
    if features.shape[1] < 1:
        raise ValueError(f"features: expected at least one camera (B, K >= 1, C, h, w), got {_shape(features)}")
    return features


def sweep_args(features, grid) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns features ``(B, K, C, h, w)`` and grid ``(G, K, D, H, W, 2)`` with G ∈ {1, B}."""
    F = sweep_features(features)
    B, K = F.shape[:2]
    check_float("grid", grid, "(K, D, H, W, 2) or (B, K, D, H, W, 2)")
    if grid.ndim == 5:
        grid = grid.unsqueeze(0)
    if grid.ndim != 6 or grid.shape[-1] != 2:
        raise ValueError(f"grid: expected shape (K, D, H, W, 2) or (B, K, D, H, W, 2), got {_shape(grid)}")
    if grid.shape[1] != K:
        raise ValueError(f"grid: expected K={K} cameras (features has {K}), got shape {_shape(grid)}")
    if grid.shape[0] not in (1, B):
        raise ValueError(f"grid: expected batch 1 or B={B}, got shape {_shape(grid)}")
    same_device(features=F, grid=grid)
    return F, grid


def sweep_conv_weight(weight, bias, features: torch.Tensor) -> None:
    """The transfer convolution of :func:`fastsweep.sweep_conv`: weight ``(C_out, C, 3, 3)`` with
    the features' C, bias ``(C_out,)`` or None, floating, on the features' device."""
    C = features.shape[2]
    check_float("weight", weight, f"(C_out, C={C}, 3, 3)")
    if weight.ndim != 4 or tuple(weight.shape[1:]) != (C, 3, 3):
        raise ValueError(f"weight: expected shape (C_out, C={C}, 3, 3) (a 3x3 convolution of the features' "
                         f"{C} channels), got {_shape(weight)}")
    if bias is not None:
        check_float("bias", bias, f"(C_out={weight.shape[0]},) or None")
        if bias.ndim != 1 or bias.shape[0] != weight.shape[0]:
            raise ValueError(f"bias: expected shape (C_out={weight.shape[0]},) like weight, or None, got {_shape(bias)}")
        same_device(features=features, weight=weight, bias=bias)
    else:
        same_device(features=features, weight=weight)


def sweep_out_dtype(out_dtype, features: torch.Tensor) -> torch.dtype:
    """``out_dtype`` of :func:`fastsweep.sweep`: None -> the features' dtype."""
    if out_dtype is None:
        return features.dtype
    if not isinstance(out_dtype, torch.dtype) or out_dtype not in FLOAT_DTYPES:
        raise TypeError(f"out_dtype: expected one of float16/bfloat16/float32/float64 (or None for the features' "
                        f"dtype {features.dtype}), got {out_dtype!r}")
    return out_dtype


def sweep_rig_args(features: torch.Tensor, rig, inverse_depths, size, stride, phi_max_deg):
    """Mode (b) of the sweep: returns ``(rig, q (N,) float64, (H, W), stride, phi_max_deg)``.

    The rig's cameras must be :class:`~fastsweep.OCamModel` or :class:`~fastsweep.KannalaBrandtModel`
    (the in-kernel projection knows those two; any model works through ``fs.sweep_grid``).
    """
    from fastsweep.cameras import KannalaBrandtModel, OCamModel, Rig

    if rig is None or inverse_depths is None or size is None:
        raise ValueError("grid: pass a grid (K, D, H, W, 2), or rig=, inverse_depths= and size=(H, W)")
    if not isinstance(rig, Rig):
        raise TypeError(f"rig: expected a fastsweep.Rig, got {type(rig).__name__}")
    K = features.shape[1]
    if len(rig) != K:
        raise ValueError(f"rig: expected K={K} cameras like features {_shape(features)}, got {len(rig)}")
    for k, cam in enumerate(rig.cameras):
        if type(cam) not in (OCamModel, KannalaBrandtModel):
            raise TypeError(f"rig.cameras[{k}]: the in-kernel projection supports OCamModel and KannalaBrandtModel, "
                            f"got {type(cam).__name__}; pass grid=fs.sweep_grid(rig, ...) instead")
    q = (inverse_depths if isinstance(inverse_depths, torch.Tensor)
         else torch.as_tensor(inverse_depths, dtype=torch.float64))
    # D = 0 is an empty volume, as in the grid mode (size-0 hypothesis axes, README's empty-input rule)
    if q.ndim != 1 or not (q.is_floating_point() or q.dtype in (torch.int32, torch.int64)):
        raise ValueError(f"inverse_depths: expected a (D,) tensor of inverse depths (1/m), got {_shape(q)} {q.dtype}")
    q = q.to(torch.float64)
    if q.device.type == "cpu" and not torch.compiler.is_compiling() and not bool(torch.isfinite(q).all()):
        raise ValueError(f"inverse_depths: expected finite values (0 = the sphere at infinity), got {q.tolist()}")
    if (not isinstance(size, (tuple, list, torch.Size)) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in size)):
        raise ValueError(f"size: expected (H, W), two positive integers, got {size!r}")
    if not isinstance(stride, int) or isinstance(stride, bool) or stride < 1:
        raise ValueError(f"stride: expected a positive integer (the features' total stride), got {stride!r}")
    phi = float(phi_max_deg)
    if not 0.0 < phi <= 90.0:
        raise ValueError(f"phi_max_deg: expected a half-height in (0, 90] degrees, got {phi_max_deg!r}")
    return rig, q, (int(size[0]), int(size[1])), int(stride), phi


def sweep_packed_args(cameras, inverse_depths, rays, K: int, device) -> None:
    """Mode (b)'s packed inputs: cameras ``(K, P)``, inverse depths ``(D,)``, rays ``(H, W, 3)``,
    all float64 on the features' device (``fastsweep.reference.sweep.pack_rig``, ``fs.equirect_rays``)."""
    from fastsweep.packed_rig import COEF

    for name, t in (("cameras", cameras), ("inverse_depths", inverse_depths), ("rays", rays)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name}: expected a float64 tensor, got {type(t).__name__}")
    if cameras.ndim != 2 or cameras.shape[0] != K or cameras.shape[1] <= COEF or cameras.dtype != torch.float64:
        raise ValueError(f"cameras: expected the packed rig (K={K}, >{COEF}) float64 (reference.sweep.pack_rig), "
                         f"got {_shape(cameras)} {cameras.dtype}")
    if inverse_depths.ndim != 1 or inverse_depths.dtype != torch.float64:
        raise ValueError(f"inverse_depths: expected (D,) float64, got {_shape(inverse_depths)} {inverse_depths.dtype}")
    if rays.ndim != 3 or rays.shape[-1] != 3 or rays.dtype != torch.float64:
        raise ValueError(f"rays: expected (H, W, 3) float64 (fs.equirect_rays), got {_shape(rays)} {rays.dtype}")
    for name, t in (("cameras", cameras), ("inverse_depths", inverse_depths), ("rays", rays)):
        if t.device != torch.device(device):
            raise ValueError(f"{name}: expected device {device} like the features, got {t.device}")


def confidence_args(V) -> torch.Tensor:
    check_float("V", V, "(B, D, H, W)")
    if V.ndim != 4:
        raise ValueError(f"V: expected shape (B, D, H, W), got {_shape(V)}")
    if V.shape[1] < 1:
        raise ValueError(f"V: expected at least one hypothesis (D >= 1), got shape {_shape(V)}")
    return V


def resample_args(volumes, index, reductions=None) -> tuple[list[torch.Tensor], torch.Tensor, list[int]]:
    """Returns the volumes ``[(B, C_i, D_i, H_i, W_i)]``, index ``(B, H, W)`` and r_i."""
    if isinstance(volumes, torch.Tensor):
        volumes = [volumes]
    if not isinstance(volumes, (list, tuple)) or len(volumes) == 0:
        raise ValueError("volumes: expected a non-empty list of (B, C_i, D_i, H_i, W_i) tensors")
    check_float("index", index, "(B, H, W)")
    if index.ndim != 3:
        raise ValueError(f"index: expected shape (B, H, W), got {_shape(index)}")
    B, H, W = index.shape
    if reductions is not None and len(reductions) != len(volumes):
        raise ValueError(f"reductions: expected {len(volumes)} values (one per volume), got {list(reductions)}")
    rs = []
    for i, v in enumerate(volumes):
        check_float(f"volumes[{i}]", v, "(B, C, D, H/r, W/r)")
        if v.ndim != 5 or v.shape[0] != B:
            raise ValueError(f"volumes[{i}]: expected shape (B={B}, C, D, H/r, W/r), got {_shape(v)}")
        if v.dtype != volumes[0].dtype:
            raise ValueError(f"volumes[{i}]: expected dtype {volumes[0].dtype} like volumes[0], got {v.dtype}")
        if v.shape[2] < 1:
            raise ValueError(f"volumes[{i}]: expected at least one depth (B, C, D >= 1, H/r, W/r), got {_shape(v)}")
        Hi, Wi = v.shape[3], v.shape[4]
        if reductions is not None:
            r = int(reductions[i])
            if r < 1 or H != Hi * r or W != Wi * r:
                raise ValueError(f"volumes[{i}]: expected spatial size (H/r, W/r) = ({H}/{r}, {W}/{r}), got "
                                 f"{_shape(v)}")
        else:
            if Hi < 1 or Wi < 1 or H % Hi or W % Wi or H // Hi != W // Wi:
                raise ValueError(f"volumes[{i}]: expected spatial size (H/r, W/r) for one integer r with "
                                 f"index (B, H, W) = {_shape(index)}, got {_shape(v)}")
            r = H // Hi
        rs.append(r)
    same_device(index=index, **{f"volumes[{i}]": v for i, v in enumerate(volumes)})
    return list(volumes), index, rs


def image_masks(masks, B: int, K: int, h: int, w: int, device=None) -> torch.Tensor:
    """Invalid-pixel masks of K images ``(h, w)``: ``(K, h, w)`` or ``(B, K, h, w)`` bool, True =
    invalid -> ``(1 or B, K, h, w)``; ``device``, when given, must be theirs."""
    if not isinstance(masks, torch.Tensor) or masks.dtype != torch.bool:
        got = masks.dtype if isinstance(masks, torch.Tensor) else type(masks).__name__
        raise TypeError(f"masks: expected a bool tensor of shape ({K}, {h}, {w}) or ({B}, {K}, {h}, {w}) "
                        f"(True = invalid), got {got}")
    if masks.ndim == 3:
        masks = masks[None]
    if masks.ndim != 4 or tuple(masks.shape[1:]) != (K, h, w) or masks.shape[0] not in (1, B):
        raise ValueError(f"masks: expected shape ({K}, {h}, {w}) or ({B}, {K}, {h}, {w}), got {_shape(masks)}")
    if device is not None and masks.device != torch.device(device):
        raise ValueError(f"masks: expected device {device} like images, got {masks.device}")
    return masks
