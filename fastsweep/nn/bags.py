"""The CPU sweep for the transfer convolution, as bags of rows (issue 29).

The reference sweep (:mod:`fastsweep.reference.sweep`) forms each camera's volume tap by tap:
four gathers, products and sums over the whole volume forward, four products and scatters
backward, and the taps recomputed from the grid each time. On the CPU training step that was a
quarter of the time (C = 4, D = 32, 256×64, batch 4: 0.47 s of 2.1 s on one thread, with the
transfer convolution's padded copies around it). The grid is fixed by the rig, so its taps are
too: here they are found once and kept as two bag lists, all cameras in each,

* forward, one bag per sample point ``p`` of the (wrap-padded) grid: its taps inside the map, in
  the reference's tap order, with their bilinear weights;
* backward, one bag per feature pixel ``j``: the ``(p, tap)`` pairs that read it, in ``(p, tap)``
  order,

and each direction is one ``F.embedding_bag(mode="sum", per_sample_weights=...)`` over rows of
``B·C`` values (the batch and channels of one pixel). The sums are the reference's
(taps outside the map contribute nothing, inside ones ``w·F`` in tap order); only their rounding
may differ (fused multiply-adds). Non-finite features give what the reference gives: an inside
tap of weight 0 beside an inf is NaN in both.

The volume comes out as ``(K, B·C, N, H, W + 2·pad)`` in ``channels_last_3d`` — memory
``(K, N, H, W + 2·pad, B·C)``, the bags' rows — which is what the transfer convolution reads as a
convolution of ``B`` groups (``TransferConv(x, batch=B)``); the
``pad`` columns each side are the wrapped ones (its circular padding), so there is no padded copy,
and its gradient comes back in the same layout, the backward bags' rows.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from fastsweep.reference.sweep import bilinear_taps

__all__ = ["SweepBags", "build_bags", "bag_sweep", "MAX_ENTRIES"]

# Above this many bag entries (all cameras, one direction) the bags are not built and the
# reference runs: ~8 bytes an entry (index and weight) each way. The CPU training recipe needs
# 3.7 M; the paper's full size (640×160, D = 96) ~56 M.
MAX_ENTRIES = 1 << 26


class SweepBags:
    """The bags of one grid: ``grid (K, N, H, W, 2)`` feature pixels of maps ``(h, w)``, wrapped
    by ``pad`` columns each side (0 or 1), all cameras in one list: camera k's rows follow camera
    k − 1's. ``forward()`` / ``backward()``: ``(indices, offsets, weights)`` (offsets with the last
    one included); the backward bags are built at the first backward."""

    def __init__(self, grid: Tensor, h: int, w: int, pad: int):
        K, N, H, W, _ = grid.shape
        if pad:
            grid = torch.cat([grid[..., W - pad:, :], grid, grid[..., :pad, :]], -2)
        self.K, self.shape, self.h, self.w = K, (N, H, W + 2 * pad), h, w
        self.points = N * H * (W + 2 * pad)
        # every camera's taps inside its map, sample-major and in the reference's tap order within
        # a sample (bilinear_taps is the reference's own), camera k's pixels and points offset by
        # k·h·w and k·points: one list for all cameras
        taps = bilinear_taps(grid.reshape(K, self.points, 2), h, w)
        idx = torch.stack([t[0] for t in taps], -1)
        idx += (torch.arange(K) * (h * w))[:, None, None]
        inside = torch.stack([t[2] for t in taps], -1)
        self._pix, self._wgt = idx[inside], torch.stack([t[1] for t in taps], -1)[inside]
        self._count = inside.sum(-1).reshape(-1)
        # int32 reads half the bytes; int64 once a row or an entry could pass 2^31 - 1
        biggest = max(self._pix.numel(), K * self.points, K * h * w)
        self._index = torch.int32 if biggest < 2 ** 31 - 1 else torch.int64
        self._fwd = self._bwd = None

    def forward(self):
        if self._fwd is None:
            offsets = torch.zeros(self._count.numel() + 1, dtype=torch.int64)
            torch.cumsum(self._count, 0, out=offsets[1:])
            self._fwd = (self._pix.to(self._index), offsets.to(self._index), self._wgt)
        return self._fwd

    def backward(self):
        if self._bwd is None:
            rows = self.K * self.h * self.w
            point = torch.repeat_interleave(torch.arange(self._count.numel()), self._count)
            order = torch.argsort(self._pix, stable=True)  # by feature pixel, then (p, tap) as in the forward
            offsets = torch.zeros(rows + 1, dtype=torch.int64)
            torch.cumsum(torch.bincount(self._pix, minlength=rows), 0, out=offsets[1:])
            self._bwd = (point[order].to(self._index), offsets.to(self._index), self._wgt[order])
        return self._bwd


def build_bags(grid: Tensor, h: int, w: int, pad: int) -> Optional[SweepBags]:
    """:class:`SweepBags` of ``grid (K, N, H, W, 2)``, or None where they would pass
    :data:`MAX_ENTRIES` (at most four per sample point, counted before building)."""
    K, N, H, W, _ = grid.shape
    if 4 * K * N * H * (W + 2 * pad) > MAX_ENTRIES:
        return None
    return SweepBags(grid, h, w, pad)


def _bag_sum(table: Tensor, bags) -> Tensor:
    idx, offsets, wgt = bags
    return F.embedding_bag(idx, table, offsets, mode="sum", per_sample_weights=wgt.to(table.dtype),
                           include_last_offset=True)


class _BagSweep(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features: Tensor, bags: SweepBags) -> Tensor:
        B, K, C, h, w = features.shape
        ctx.bags, ctx.shape = bags, features.shape
        rows = features.permute(1, 3, 4, 0, 2).reshape(K * h * w, B * C)
        out = _bag_sum(rows, bags.forward())  # (K·points, B·C)
        return out.view(K, *bags.shape, B * C).permute(0, 4, 1, 2, 3)

    @staticmethod
    def backward(ctx, g: Tensor):
        bags = ctx.bags
        B, K, C, h, w = ctx.shape
        rows = g.permute(0, 2, 3, 4, 1).reshape(K * bags.points, B * C)
        d = _bag_sum(rows, bags.backward())  # (K·h·w, B·C)
        return d.view(K, h, w, B, C).permute(3, 0, 4, 1, 2).contiguous(), None


def bag_sweep(features: Tensor, bags: SweepBags) -> Tensor:
    """The sweep of ``features (B, K, C, h, w)`` (float32 or float64, CPU) on the bags' grid:
    ``(K, B·C, N, H, W + 2·pad)`` in ``channels_last_3d`` (batch and channel innermost; camera
    k's volume of batch element b is channels ``b·C .. b·C + C − 1`` of row k), the ``pad``
    wrapped columns each side included. Differentiable in ``features``: the backward is the
    backward bags, plain ops (so a double backward runs, through ``embedding_bag``'s own)."""
    return _BagSweep.apply(features, bags)
