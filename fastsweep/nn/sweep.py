"""``SphericalSweep``: the module over :func:`fastsweep.sweep`."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from fastsweep import backend, checks
from fastsweep.cameras import Rig
from fastsweep.geometry import equirect_rays, feature_pixel_divisors
from fastsweep.nn.bags import SweepBags, build_bags
from fastsweep.ops import sweep as _sweep
from fastsweep.ops.sweep import sweep_packed
from fastsweep.packed_rig import FEATURE_PIXELS, IMAGE_SIZE, INTRINSICS, SAVED_INTRINSICS, STRIDE
from fastsweep.reference.sweep import grid_from_packed, pack_rig

_GEOMETRY = ("cameras", "inverse_depths", "rays")


def _same_key(a: tuple, b: tuple) -> bool:
    """Cache keys of :meth:`SphericalSweep._cache_key` (plus plain values) are equal: the same
    buffer objects at the same versions (tensors compared by ``is``, never elementwise)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if isinstance(x, tuple):
            if not (isinstance(y, tuple) and len(x) == len(y)
                    and all(t is u and v == z for (t, v), (u, z) in zip(x, y))):
                return False
        elif x != y:
            return False
    return True


class SphericalSweep(nn.Module):
    """Sweep K fisheye feature maps onto spheres around the rig centre (SPEC §2.1).

    Args:
        rig: the K cameras (:class:`fastsweep.Rig`; OCam or Kannala–Brandt models).
        inverse_depths: ``(N,)`` sphere inverse depths (1/m).
        size: ``(H, W)`` of the equirect grid (:func:`fastsweep.equirect_rays`).
        stride: total stride s of the feature maps.
        phi_max_deg: half-height of the equirect grid.
        out_dtype: the volume's dtype (default the features'; ``torch.bfloat16`` halves what the
            3D network reads).
        output_stride: r: sample the grid's pixels ``(r·y, r·x)`` only, a ``(⌈H/r⌉, ⌈W/r⌉)``
            volume whose point ``(y, x)`` lies on pixel ``(r·y, r·x)`` of the ``(H, W)`` grid,
            where a stride-r layer over the full-size sweep centres its output (not the
            ``(H/r, W/r)`` grid's own rays, whose rows span the full ±φ_max).
        feature_pixels: ``"centre"`` (image pixel u is feature pixel u/s, SPEC §1) or
            ``"omnimvs"`` (OmniMVS's ``u·(w_f − 1)/(w − 1)``, for weights trained with it;
            :mod:`fastsweep.geometry`); packed into ``cameras``.

    ``forward(features)``: ``(B, K, C, h, w)`` (or a list of K ``(B, C, h, w)``) ->
    ``(B, K·C, N, ⌈H/r⌉, ⌈W/r⌉)``; ``self.size`` is that volume's ``(⌈H/r⌉, ⌈W/r⌉)``. On CUDA the
    cameras are projected inside the kernel (mode (b): no grid exists); on the CPU the reference
    samples the :meth:`grid` it builds once per device and keeps (not a buffer): float32, float64
    for float64 features.

    Buffers, all float64 (``.half()`` / ``.to(dtype)`` move them but never cast them: the
    projection needs float64): ``cameras`` ``(K, P)`` (the packed rig,
    :func:`fastsweep.reference.sweep.pack_rig`) and ``inverse_depths`` ``(N,)``, both saved in
    ``state_dict``; ``rays`` ``(⌈H/r⌉, ⌈W/r⌉, 3)``, recomputed from ``size``, ``output_stride`` and
    ``phi_max_deg``, not saved. ``state_dict`` saves ``cameras`` without the convention's columns
    (the layout of checkpoints from before it existed; the convention is this module's
    ``feature_pixels``, in ``net.config``), and loading puts this module's back.
    """

    def __init__(self, rig: Rig, inverse_depths, size, stride: int = 1, phi_max_deg: float = 45.0,
                 out_dtype: torch.dtype | None = None, output_stride: int = 1, feature_pixels: str = "centre"):
        super().__init__()
        probe = torch.empty((1, len(rig) if isinstance(rig, Rig) else 0, 1, 1, 1))
        rig, q, size, stride, phi = checks.sweep_rig_args(probe, rig, inverse_depths, tuple(size), stride,
                                                             phi_max_deg)
        if not isinstance(output_stride, int) or isinstance(output_stride, bool) or output_stride < 1:
            raise ValueError(f"output_stride: expected a positive integer, got {output_stride!r}")
        r = output_stride
        self.rig = rig
        self.size = (-(-size[0] // r), -(-size[1] // r))
        self.stride, self.phi_max_deg, self.output_stride = stride, phi, r
        self.feature_pixels = checks.feature_pixels(feature_pixels)
        self.out_dtype = None if out_dtype is None else checks.sweep_out_dtype(out_dtype, probe)
        self.register_buffer("cameras", pack_rig(rig, stride, feature_pixels))
        self.register_buffer("inverse_depths", q.clone())
        rays = equirect_rays(*size, phi, dtype=torch.float64)[::r, ::r].contiguous()
        self.register_buffer("rays", rays, persistent=False)
        self._grid = None  # (key, grid): the CPU reference's grid
        self._bags = None  # (key, SweepBags or None): the CPU sweep's bags of that grid

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        # the rows without the convention's columns (packed_rig.SAVED_INTRINSICS): the convention is
        # this module's argument, and checkpoints keep the one layout they have always had
        t = destination[prefix + "cameras"]
        destination[prefix + "cameras"] = torch.cat([t[:, :SAVED_INTRINSICS], t[:, INTRINSICS:]], 1)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the saved rows get this module's convention columns back (from their own stride and sizes)
        key = prefix + "cameras"
        saved = state_dict.get(key)
        if (isinstance(saved, torch.Tensor) and saved.ndim == 2 and saved.dtype == torch.float64
                and saved.shape[1] == self.cameras.shape[1] - (INTRINSICS - SAVED_INTRINSICS)):
            cols = []
            for row in saved.detach().to("cpu").tolist():
                size = (int(row[IMAGE_SIZE]), int(row[IMAGE_SIZE + 1]))
                div = feature_pixel_divisors(size, int(row[STRIDE]), self.feature_pixels)
                cols.append([float(FEATURE_PIXELS.index(self.feature_pixels)), *div])
            new = torch.tensor(cols, dtype=torch.float64).to(saved.device)
            state_dict[key] = torch.cat([saved[:, :SAVED_INTRINSICS], new, saved[:, SAVED_INTRINSICS:]], 1)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _apply(self, fn, recurse=True):
        # follow device moves, ignore dtype casts: float64 geometry is what the kernels project
        geometry = {n: self._buffers[n] for n in _GEOMETRY}
        self._grid = self._bags = None
        super()._apply(fn, recurse)
        for n, t in geometry.items():
            moved = self._buffers[n]
            self._buffers[n] = t.to(moved.device) if moved.dtype != torch.float64 else moved
        return self

    def grid(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """The sampling grid of the buffers: ``(K, N, H, W, 2)`` feature pixels in ``dtype``
        (float32, or float64: what float64 features sample), NaN outside the field of view
        (:func:`fastsweep.reference.sweep.grid_from_packed`), on the buffers' device. What the
        CPU path samples, and what ``fastsweep.reference.sweep`` needs to run this sweep; kept
        between calls while the buffers (and ``dtype``) are unchanged.

        Always an ordinary tensor, also when built under ``torch.inference_mode()`` (a cached
        inference tensor could not be used by autograd afterwards). Buffers that are inference
        tensors themselves (a module built or moved under ``inference_mode``) carry no version
        counter to validate a cache with: the grid is then rebuilt at every call.
        """
        geometry = (self.cameras, self.inverse_depths, self.rays)
        if torch.compiler.is_compiling():
            return grid_from_packed(*geometry, dtype=dtype)
        key = self._cache_key(dtype)
        if key is None:
            with torch.inference_mode(False):
                return grid_from_packed(*geometry, dtype=dtype)
        if self._grid is None or not _same_key(self._grid[0], key):
            with torch.inference_mode(False):
                self._grid = (key, grid_from_packed(*geometry, dtype=dtype))
        return self._grid[1]

    def _cache_key(self, dtype: torch.dtype):
        # what the grid (and its bags) are kept under: the buffers themselves (compared by
        # identity: a replaced buffer's id can be reused by its successor) and their versions (an
        # in-place rewrite bumps the version); None where nothing can be kept (under compile, or
        # inference-tensor buffers, which carry no version counter)
        geometry = (self.cameras, self.inverse_depths, self.rays)
        if torch.compiler.is_compiling() or any(t.is_inference() for t in geometry):
            return None
        return (self.cameras.device, dtype, tuple((t, t._version) for t in geometry))

    def bags(self, h: int, w: int, pad: int, dtype: torch.dtype = torch.float32) -> Optional[SweepBags]:
        """The :meth:`grid`'s taps as bags (:mod:`fastsweep.nn.bags`) for ``(h, w)`` feature maps,
        wrapped by ``pad`` columns each side: what the CPU training step sweeps with. Kept while
        the grid is; None where they would be too large (:data:`fastsweep.nn.bags.MAX_ENTRIES`)
        or could not be kept (building them costs more than the reference's sweep)."""
        key = self._cache_key(dtype)
        if key is None:
            return None
        key = (*key, h, w, pad)
        if self._bags is None or not _same_key(self._bags[0], key):
            grid = self.grid(dtype)
            with torch.inference_mode(False):
                self._bags = (key, build_bags(grid, h, w, pad))
        return self._bags[1]

    def forward(self, features) -> Tensor:
        F = checks.sweep_features(features)
        if backend.use_triton(F) or torch.compiler.is_compiling():
            return sweep_packed(F, self.cameras, self.inverse_depths, self.rays, self.out_dtype)
        return _sweep(F, self.grid(checks.acc_dtype(F)), out_dtype=self.out_dtype)

    def extra_repr(self) -> str:
        return (f"cameras={len(self.rig)}, num_spheres={self.inverse_depths.numel()}, size={self.size}, "
                f"stride={self.stride}, output_stride={self.output_stride}, feature_pixels={self.feature_pixels!r}")
