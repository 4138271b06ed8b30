"""``fastsweep::sweep`` and ``fastsweep::sweep_rig``: SPEC §2.1 as registered ops with their own
backward ops (CPU kernel = the reference, CUDA kernel = Triton).

Two ways to say where to sample: ``sweep`` takes a grid ``(G, K, D, H, W, 2)`` of feature
pixels; ``sweep_rig`` takes the rig packed into a ``(K, P)`` float64 tensor
(:func:`fastsweep.reference.sweep.pack_rig`), the inverse depths and the output rays, and
projects inside the kernel (no grid is stored; on the CPU the reference computes one).

The backward to the features is deterministic (an inverse-map gather, bit for bit the same run to
run) whenever ``torch.are_deterministic_algorithms_enabled()``; otherwise the faster atomic path.
The backward ops are differentiable in their incoming gradient (sweep is linear in the features:
the second derivative is the sweep again), so double backward works.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import Tensor

from fastsweep import backend, checks
from fastsweep.geometry import equirect_rays
from fastsweep.ops.eager import plain_eager
from fastsweep.reference.sweep import grid_from_packed, pack_rig
from fastsweep.reference.sweep import sweep_backward as _ref_backward, sweep_forward as _ref_forward


def _channels_last(t: Tensor) -> bool:
    # (B, K, C, h, w) with unit channel stride: what a channels_last 2D CNN over B·K images gives
    return t.shape[2] > 1 and t.stride(2) == 1


def _empty_features(shape, dtype, channels_last: bool, device) -> Tensor:
    B, K, C, h, w = shape
    if channels_last:
        return torch.empty((B, K, h, w, C), dtype=dtype, device=device).permute(0, 1, 4, 2, 3)
    return torch.empty((B, K, C, h, w), dtype=dtype, device=device)


def _in_layout(t: Tensor, channels_last: bool) -> Tensor:
    if _channels_last(t) == channels_last and (channels_last or t.is_contiguous()):
        return t
    return _empty_features(t.shape, t.dtype, channels_last, t.device).copy_(t)


# ---- implementations: the backend switch -------------------------------------------------------
# geom is (grid,) in mode (a), (cameras, inverse_depths, rays) in mode (b).


def _kernels():
    from fastsweep.kernels import sweep as _k

    return _k


def _forward(features: Tensor, geom: tuple, out_dtype: torch.dtype) -> Tensor:
    if backend.use_triton(features):
        k = _kernels()
        return k.sweep_forward(features, *geom, out_dtype) if len(geom) == 1 else \
            k.sweep_rig_forward(features, *geom, out_dtype)
    grid = geom[0] if len(geom) == 1 else grid_from_packed(*geom, dtype=checks.acc_dtype(features))[None]
    return _ref_forward(features, grid, out_dtype)


def _backward(grad: Tensor, geom: tuple, h: int, w: int, dtype: torch.dtype, channels_last: bool) -> Tensor:
    if backend.use_triton(grad) and dtype != torch.float64:
        k = _kernels()
        if len(geom) == 1:
            return k.sweep_backward(grad, *geom, h, w, dtype, channels_last)
        return k.sweep_rig_backward(grad, *geom, h, w, dtype, channels_last)
    # the forward's coordinates: float64 for float64 features, float32 otherwise
    coords = torch.float64 if dtype == torch.float64 else torch.float32
    grid = geom[0] if len(geom) == 1 else grid_from_packed(*geom, dtype=coords)[None]
    return _in_layout(_ref_backward(grad, grid, h, w, dtype), channels_last)


def _volume_fake(features: Tensor, N: int, H: int, W: int, out_dtype) -> Tensor:
    B, K, C = features.shape[:3]
    return features.new_empty((B, K * C, N, H, W), dtype=out_dtype)


def _grad_fake(grad: Tensor, K: int, h: int, w: int, dtype, channels_last: bool) -> Tensor:
    B, KC = grad.shape[:2]
    return _empty_features((B, K, KC // K, h, w), dtype, channels_last, grad.device)


# ---- mode (a): fastsweep::sweep ----------------------------------------------------------------


@torch.library.custom_op("fastsweep::sweep", mutates_args=(), device_types="cpu")
def _op(features: Tensor, grid: Tensor, out_dtype: torch.dtype) -> Tensor:
    return _forward(features, (grid,), out_dtype)


@_op.register_kernel("cuda")
def _op_cuda(features, grid, out_dtype):
    return _forward(features, (grid,), out_dtype)


@_op.register_fake
def _op_fake(features, grid, out_dtype):
    return _volume_fake(features, *grid.shape[2:5], out_dtype)


@torch.library.custom_op("fastsweep::sweep_backward", mutates_args=(), device_types="cpu")
def _bwd_op(grad: Tensor, grid: Tensor, h: int, w: int, dtype: torch.dtype, channels_last: bool) -> Tensor:
    return _backward(grad, (grid,), h, w, dtype, channels_last)


@_bwd_op.register_kernel("cuda")
def _bwd_op_cuda(grad, grid, h, w, dtype, channels_last):
    return _backward(grad, (grid,), h, w, dtype, channels_last)


@_bwd_op.register_fake
def _bwd_op_fake(grad, grid, h, w, dtype, channels_last):
    return _grad_fake(grad, grid.shape[1], h, w, dtype, channels_last)


# ---- mode (b): fastsweep::sweep_rig ------------------------------------------------------------


@torch.library.custom_op("fastsweep::sweep_rig", mutates_args=(), device_types="cpu")
def _rig_op(features: Tensor, cameras: Tensor, inverse_depths: Tensor, rays: Tensor, out_dtype: torch.dtype) -> Tensor:
    return _forward(features, (cameras, inverse_depths, rays), out_dtype)


@_rig_op.register_kernel("cuda")
def _rig_op_cuda(features, cameras, inverse_depths, rays, out_dtype):
    return _forward(features, (cameras, inverse_depths, rays), out_dtype)


@_rig_op.register_fake
def _rig_op_fake(features, cameras, inverse_depths, rays, out_dtype):
    return _volume_fake(features, inverse_depths.shape[0], rays.shape[0], rays.shape[1], out_dtype)


@torch.library.custom_op("fastsweep::sweep_rig_backward", mutates_args=(), device_types="cpu")
def _rig_bwd_op(grad: Tensor, cameras: Tensor, inverse_depths: Tensor, rays: Tensor, h: int, w: int,
                dtype: torch.dtype, channels_last: bool) -> Tensor:
    return _backward(grad, (cameras, inverse_depths, rays), h, w, dtype, channels_last)


@_rig_bwd_op.register_kernel("cuda")
def _rig_bwd_op_cuda(grad, cameras, inverse_depths, rays, h, w, dtype, channels_last):
    return _backward(grad, (cameras, inverse_depths, rays), h, w, dtype, channels_last)


@_rig_bwd_op.register_fake
def _rig_bwd_op_fake(grad, cameras, inverse_depths, rays, h, w, dtype, channels_last):
    return _grad_fake(grad, cameras.shape[0], h, w, dtype, channels_last)


# ---- autograd of the four ops ------------------------------------------------------------------
# ∂S/∂F is the backward op, and the backward op is linear in its gradient, its derivative the
# forward op again: the pair differentiates to any order.

_FORWARD_OPS = {1: lambda F, geom, out_dtype: _op(F, *geom, out_dtype),
                3: lambda F, geom, out_dtype: _rig_op(F, *geom, out_dtype)}
_BACKWARD_OPS = {1: lambda g, geom, *meta: _bwd_op(g, *geom, *meta),
                 3: lambda g, geom, *meta: _rig_bwd_op(g, *geom, *meta)}


def _fwd_setup(ctx, features, geom):
    ctx.save_for_backward(*geom)
    ctx.meta = (features.shape[-2], features.shape[-1], features.dtype, _channels_last(features))


def _bwd_setup(ctx, grad, geom):
    ctx.save_for_backward(*geom)
    ctx.grad_dtype = grad.dtype


def _setup_grid(ctx, inputs, output):
    _fwd_setup(ctx, inputs[0], inputs[1:2])


def _setup_rig(ctx, inputs, output):
    _fwd_setup(ctx, inputs[0], inputs[1:4])


def _setup_grid_bwd(ctx, inputs, output):
    _bwd_setup(ctx, inputs[0], inputs[1:2])


def _setup_rig_bwd(ctx, inputs, output):
    _bwd_setup(ctx, inputs[0], inputs[1:4])


def _autograd_fwd(ctx, grad):
    geom = ctx.saved_tensors
    return (_BACKWARD_OPS[len(geom)](grad, geom, *ctx.meta),) + (None,) * (len(geom) + 1)


def _autograd_bwd(ctx, gg):
    geom = ctx.saved_tensors
    return (_FORWARD_OPS[len(geom)](gg, geom, ctx.grad_dtype),) + (None,) * (len(geom) + 4)


_op.register_autograd(_autograd_fwd, setup_context=_setup_grid)
_rig_op.register_autograd(_autograd_fwd, setup_context=_setup_rig)
_bwd_op.register_autograd(_autograd_bwd, setup_context=_setup_grid_bwd)
_rig_bwd_op.register_autograd(_autograd_bwd, setup_context=_setup_rig_bwd)


class _Eager(torch.autograd.Function):
    """The registered ops' forward and backward without torch.library's Python dispatch.

    Same launchers, same saved tensors as ``fastsweep::sweep`` / ``sweep_rig``; it exists for
    host time alone (custom_op's wrappers cost ~0.3 ms per forward+backward on the H100 machine,
    bench/RESULTS.md run 6). Only plain eager calls take it (:func:`plain_eager`).
    """

    @staticmethod
    def forward(ctx, features, out_dtype, *geom):
        _fwd_setup(ctx, features, geom)
        return _forward(features, geom, out_dtype)

    @staticmethod
    def backward(ctx, grad):
        geom = ctx.saved_tensors
        return (_EagerBackward.apply(grad, *ctx.meta, *geom), None) + (None,) * len(geom)


class _EagerBackward(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grad, h, w, dtype, channels_last, *geom):
        _bwd_setup(ctx, grad, geom)
        return _backward(grad, geom, h, w, dtype, channels_last)

    @staticmethod
    def backward(ctx, gg):
        geom = ctx.saved_tensors
        return (_Eager.apply(gg, ctx.grad_dtype, *geom),) + (None,) * (4 + len(geom))


# ---- public functions --------------------------------------------------------------------------

_RIG_CONSTANTS: OrderedDict = OrderedDict()
_DEVICE_Q: OrderedDict = OrderedDict()


@torch.compiler.assume_constant_result
def _rig_constants(rig, stride: int, H: int, W: int, phi_max_deg: float, device: torch.device,
                   feature_pixels: str = "centre"):
    # Under torch.compile the packed rig and the rays are constants of the graph (traced, the
    # packing would put hundreds of tiny ops in it); eagerly they are cached by value (the
    # packed rig holds the feature-pixel convention).
    cams = pack_rig(rig, stride, feature_pixels)
    key = (cams.numpy().tobytes(), H, W, phi_max_deg, device)
    hit = _RIG_CONSTANTS.get(key)
    if hit is None:
        hit = _RIG_CONSTANTS[key] = (cams.to(device), equirect_rays(H, W, phi_max_deg, device=device))
        if len(_RIG_CONSTANTS) > 8:
            _RIG_CONSTANTS.popitem(last=False)
    return hit


def rig_tensors(rig, inverse_depths, size, stride: int = 1, phi_max_deg: float = 45.0, device=None,
                feature_pixels: str = "centre"):
    """The packed inputs of mode (b): ``(cameras (K, P), inverse_depths (N,), rays (H, W, 3))``,
    all float64 on ``device``; ``feature_pixels`` (``"centre"`` / ``"omnimvs"``) is packed with the
    cameras. Eager calls with the same rig and values get the same tensors back (so the
    deterministic backward finds its cached inverse map again)."""
    q = torch.as_tensor(inverse_depths, dtype=torch.float64)
    device = torch.device(device) if device is not None else q.device
    cams, rays = _rig_constants(rig, int(stride), int(size[0]), int(size[1]), float(phi_max_deg), device,
                                checks.feature_pixels(feature_pixels))
    if q.device.type == "cpu" and device.type != "cpu" and not torch.compiler.is_compiling():
        key = (q.numpy().tobytes(), device)
        hit = _DEVICE_Q.get(key)
        if hit is None:
            hit = _DEVICE_Q[key] = q.to(device)
            if len(_DEVICE_Q) > 8:
                _DEVICE_Q.popitem(last=False)
        return cams, hit, rays
    return cams, q.to(device), rays


def sweep_packed(features, cameras: Tensor, inverse_depths: Tensor, rays: Tensor, out_dtype=None) -> Tensor:
    """Mode (b) from the packed tensors (:func:`rig_tensors`; what
    :class:`fastsweep.nn.SphericalSweep` keeps as buffers)."""
    F = checks.sweep_cameras(checks.sweep_features(features))
    out_dtype = checks.sweep_out_dtype(out_dtype, F)
    checks.sweep_packed_args(cameras, inverse_depths, rays, F.shape[1], F.device)
    if plain_eager(F, cameras, inverse_depths, rays):
        return _Eager.apply(F, out_dtype, cameras, inverse_depths, rays)
    return _rig_op(F, cameras, inverse_depths, rays, out_dtype)


def sweep(features, grid: Tensor | None = None, *, rig=None, inverse_depths=None, size=None,
          stride: int = 1, phi_max_deg: float = 45.0, out_dtype: torch.dtype | None = None,
          feature_pixels: str = "centre") -> Tensor:
    """Sweep fisheye feature maps onto spheres around the rig centre (SPEC §2.1).

    Args:
        features: ``(B, K, C, h, w)`` or a list of K ``(B, C, h, w)``; float32/float16/bfloat16
            on CUDA (float64 runs the reference), contiguous or channels-last (unit channel
            stride, as ``channels_last`` CNN features over ``B·K`` images reshaped give).
        grid: mode (a): ``(K, D, H, W, 2)`` or ``(B, K, D, H, W, 2)`` feature-pixel ``(u, v)``
            from :func:`fastsweep.sweep_grid` or any camera model, any float dtype; NaN = invalid.
        rig, inverse_depths, size, stride, phi_max_deg: mode (b), instead of ``grid``: a
            :class:`fastsweep.Rig` of OCam / Kannala–Brandt cameras, ``(D,)`` inverse depths
            (1/m), ``size=(H, W)`` and the features' stride. On CUDA the cameras are projected
            inside the kernel in float64 (no grid exists); the result equals mode (a) on
            ``fs.sweep_grid(rig, inverse_depths, H, W, stride, phi_max_deg,
            feature_pixels=feature_pixels)`` (float32; float64 for float64 features).
        out_dtype: the volume's dtype (default the features'); accumulation is float32 always.
        feature_pixels: mode (b): ``"centre"`` (image pixel u is feature pixel u/s, SPEC §1) or
            ``"omnimvs"`` (OmniMVS's ``u·(w_f − 1)/(w − 1)``, for networks trained with it;
            :mod:`fastsweep.geometry`). A grid holds feature pixels already: make it with
            ``fs.sweep_grid(..., feature_pixels=...)``.

    Returns:
        ``S (B, K·C, D, H, W)`` in ``out_dtype``, camera-major channels:
        ``S[b, k·C+c, i, y, x] = bilinear(F[b, k, c], u, v)``, zero outside the map.
        Differentiable in the features (in the features' dtype and layout; the grid and the rig
        get none). Deterministic backward under ``torch.use_deterministic_algorithms(True)``.

    Example::

        >>> q = fs.inverse_depths(48, rig.min_depth)
        >>> S = fs.sweep(features, rig=rig, inverse_depths=q, size=(80, 320), stride=2,
        ...              out_dtype=torch.bfloat16)   # features (1, 4, 32, 384, 400) on CUDA
        >>> S.shape
        torch.Size([1, 128, 48, 80, 320])
    """
    F = checks.sweep_cameras(checks.sweep_features(features))
    out_dtype = checks.sweep_out_dtype(out_dtype, F)
    checks.grid_feature_pixels(grid, feature_pixels)
    if grid is None:
        rig, q, size, stride, phi = checks.sweep_rig_args(F, rig, inverse_depths, size, stride, phi_max_deg)
        return sweep_packed(F, *rig_tensors(rig, q, size, stride, phi, F.device, feature_pixels), out_dtype)
    if rig is not None:
        raise ValueError("grid: pass either a grid or rig=, inverse_depths=, size= (not both)")
    F, grid = checks.sweep_args(F, grid)
    if plain_eager(F, grid):
        return _Eager.apply(F, out_dtype, grid)
    return _op(F, grid, out_dtype)
