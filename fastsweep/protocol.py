"""The evaluation protocol as one object: which ground-truth pixels count, how the ground truth is
cleaned up and fitted to the output grid, how per-frame measures pool over frames and datasets,
and which frames are evaluated.

:func:`fastsweep.evaluate.evaluate` applies a :class:`Protocol` (``protocol="omnimvs"`` by
default), so ``fastsweep eval``, ``train``'s validation and a user's own loop measure alike;
:class:`fastsweep.data.OmniMVSDataset` applies its rule for the ``valid`` mask the training loss
uses.

``PROTOCOLS["omnimvs"]`` — the paper's and the public OmniMVS code's (``dataset.py``
``invdepthToIndex``, ``loadGTInvdepthIndex``, ``loadSample``, ``evalError``):

* the GT index of inverse depth ``q`` (1/m) is ``(q − q_min)/((q_max − q_min)/(D − 1))`` with
  ``q_max = 1/min_depth`` and ``q_min = ε`` (float64 machine epsilon: OmniMVS's hypotheses run
  from ``max_depth = 1/ε``), D the number of hypotheses (the network's ``num_indices``); so sky
  and anything else at infinity (``q = 0``) lands below index 0;
* a pixel counts when its GT index lies in ``[0, D]`` (D itself included: depth a little nearer
  than ``min_depth``) and the prediction is finite (OmniMVS drops NaN predictions; fastsweep
  drops ±inf too, and counts what it drops);
* GT clean-up: "infinite" pixels (``q < 1e-3``, beyond 1000 m) inside holes that a 5×5 binary
  closing of the finite-depth mask fills are out (GT noise); the closing reads zeros past every
  border, as ``scipy.ndimage.binary_closing`` does (OpenCV's ``morphologyEx`` here);
* a GT map taller than the output and of its width is centre-cropped, rows
  ``round((g_h − H)/2)`` on (Python's round, halves to even), before the clean-up;
* per frame MAE, MSE, RMS = √MSE, >1/3/5 %, the AUCs; over frames, and over datasets weighted
  by their frames (the paper's Overall column), every measure is the mean except RMS =
  √(mean MSE);
* frames: the dataset's test split (OmniMVS's official one for the public datasets);
  ``with_frames("paper")`` takes the paper's instead: the first 300 frames of Sunny, Cloudy and
  Sunset and the first 500 of OmniHouse (:data:`PAPER_FRAMES`).

``PROTOCOLS["fastsweep"]`` — the rule fastsweep measured with before, for comparing with numbers
taken then: the GT index has ``q_min = 0`` (sky is index 0 and counts), the index range stops
at ``D − 1``, the closing's columns wrap around the 360° panorama, a taller GT is resampled by
latitude, RMS over frames is the mean of the per-frame RMS (non-finite predictions are dropped
under it too).

Synthetic scenes (:mod:`fastsweep.data.scenes`) carry a GT index and their own ``valid``
(depth ≥ ``min_depth``, so index ≤ D − 1) but no inverse-depth map: they have no sky and no
infinite holes, so only the index rules apply (:meth:`Protocol.index_rule`), and the two
protocols count the same pixels there; the default, ``omnimvs``, pools them.

Beyond OmniMVS, which needs the GT at the output's width and angular step: any other GT grid is
resampled by latitude, nearest (:meth:`Protocol.fit`), under both protocols. The fit is made once,
from the map as read (whose latitude span follows from its shape, as the public files are made):
:meth:`Protocol.ground_truth` fits and measures a map as read, :meth:`Protocol.inverse_depth_rule`
measures one already on the output grid, and ``OmniMVSDataset`` samples carry the map as read.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from typing import Iterable, Union

import numpy as np
import torch

__all__ = ["Protocol", "PROTOCOLS", "PAPER_FRAMES", "OMNIMVS_Q_MIN", "COUNT_KEYS", "resolve_protocol",
           "paper_frames"]

# OmniMVS's EPS (utils/common.py): its sweep's max_depth is 1/EPS, its first inverse depth EPS
OMNIMVS_Q_MIN = sys.float_info.epsilon

# the paper's frames (§IV-A: "the first 300 frames starting from the first frame" of Sunny,
# Cloudy, Sunset; the first 500 of OmniHouse), by dataset folder name
PAPER_FRAMES = {"sunny": 300, "cloudy": 300, "sunset": 300, "omnihouse": 500}

# per-frame pixel counts: summed when pooled, never averaged
COUNT_KEYS = ("valid_pixels", "nonfinite_pixels")

_CHOICES = {"max_index": ("D", "D-1"), "hole_border": ("zero", "wrap"), "taller_gt": ("crop", "latitude"),
            "pooling": ("mse", "mean"), "frames": ("test", "paper")}


def paper_frames(name: str) -> list:
    """The frame numbers the paper evaluates of the dataset folder ``name`` (case-insensitive):
    1..300 of sunny / cloudy / sunset, 1..500 of omnihouse; ``ValueError`` for another name."""
    key = str(name).lower()
    if key not in PAPER_FRAMES:
        raise ValueError(f"name: the paper evaluates the datasets {', '.join(PAPER_FRAMES)} (by folder name); "
                         f"{name!r} is none of them")
    return list(range(1, PAPER_FRAMES[key] + 1))


@dataclass(frozen=True)
class Protocol:
    """An evaluation protocol (module docstring); ``PROTOCOLS`` holds the named ones.

    Fields:
        name: what results record.
        sky_counts: whether GT pixels at infinity (``q = 0``) count, as index 0 (False:
            ``q_min = ε``, OmniMVS's, and they fall below index 0).
        max_index: ``"D"`` (OmniMVS: GT index in ``[0, D]`` counts) or ``"D-1"``.
        infinite_below: GT inverse depth below this (1/m) is "infinite" for the clean-up.
        hole_window: side of the square closing that finds infinite holes (0: no clean-up).
        hole_border: ``"zero"`` (the closing reads zeros past every border, OmniMVS's) or
            ``"wrap"`` (columns wrap around the panorama; zeros past the top and bottom rows).
        taller_gt: ``"crop"`` (a GT of the output's width and angular step, taller than the
            output, is centre-cropped, OmniMVS's) or ``"latitude"`` (every output row takes
            the GT row at its latitude, nearest).
        pooling: ``"mse"`` (RMS over frames and datasets = √(mean MSE), the paper's) or
            ``"mean"`` (the mean of the per-frame RMS).
        frames: ``"test"`` (the dataset's test split) or ``"paper"`` (:data:`PAPER_FRAMES`).
    """

    name: str
    sky_counts: bool
    max_index: str
    infinite_below: float = 1e-3
    hole_window: int = 5
    hole_border: str = "zero"
    taller_gt: str = "crop"
    pooling: str = "mse"
    frames: str = "test"

    def __post_init__(self):
        for field, allowed in _CHOICES.items():
            if getattr(self, field) not in allowed:
                raise ValueError(f"{field}: expected one of {allowed}, got {getattr(self, field)!r}")
        if not (isinstance(self.hole_window, int) and self.hole_window >= 0):
            raise ValueError(f"hole_window: expected an integer >= 0, got {self.hole_window!r}")
        if not (math.isfinite(self.infinite_below) and self.infinite_below >= 0):
            raise ValueError(f"infinite_below: expected a finite inverse depth >= 0, got {self.infinite_below!r}")

    # -- the parts --------------------------------------------------------------------------------
    @property
    def q_min(self) -> float:
        """The inverse depth of GT index 0."""
        return 0.0 if self.sky_counts else OMNIMVS_Q_MIN

    def upper_index(self, num_indices: int) -> float:
        """The largest GT index that counts."""
        return float(num_indices if self.max_index == "D" else num_indices - 1)

    def with_frames(self, frames: str) -> "Protocol":
        """The same protocol on another frame selection (``"test"`` or ``"paper"``)."""
        return dataclasses.replace(self, frames=frames)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def fit(self, inverse_depth: np.ndarray, size, phi_max_deg: float = 45.0,
            where: str = "ground truth") -> np.ndarray:
        """A GT map ``(g_h, g_w)`` (any dtype) on the output grid ``size = (H, W)`` at
        ±``phi_max_deg``: as it is, centre-cropped (``taller_gt="crop"``, same width and angular
        step, OmniMVS's) or resampled by latitude, nearest (inverse depth must not blend across
        edges). The GT's latitude range follows from its shape (same angular step both ways:
        ±45° at 640×160, ±90° at 640×320, W × H); output row y looks at latitude
        ``(y − (H−1)/2)/((H−1)/2)·φ_max`` (SPEC §1). ``where`` names the map in errors.

        For maps as read only, and once: a map already on an output grid whose rows are finer
        than its columns (2:1 at ±45°) would be taken for one covering ±90°
        (:meth:`inverse_depth_rule` measures those)."""
        inv = np.asarray(inverse_depth)
        if inv.ndim != 2:
            raise ValueError(f"{where}: expected a 2-D map, got shape {inv.shape}")
        H, W = int(size[0]), int(size[1])
        gh, gw = inv.shape
        same_step = abs(180.0 * H / W - phi_max_deg) < 1e-9
        if self.taller_gt == "crop" and gw == W and gh >= H and same_step:
            sh = int(round((gh - H) / 2.0))
            return inv[sh:sh + H]
        if (gh, gw) == (H, W) and abs(180.0 * gh / gw - phi_max_deg) < 1e-9:
            return inv
        gt_phi = 180.0 * gh / gw
        if gt_phi + 1e-9 < phi_max_deg:
            raise ValueError(f"{where}: ground truth of {gw}x{gh} (W x H) covers ±{gt_phi:g}°, less than the "
                             f"output's ±{phi_max_deg:g}°")
        y = np.arange(H, dtype=np.float64)
        lat = (y - (H - 1) / 2) / ((H - 1) / 2) * phi_max_deg if H > 1 else np.zeros(1)
        rows = np.rint(lat / gt_phi * ((gh - 1) / 2) + (gh - 1) / 2).astype(np.int64).clip(0, gh - 1)
        # lon(x) = (x − W/2)/(W/2)·π + π/2 on both grids: column x of W sits on column x·gw/W of gw
        cols = np.rint(np.arange(W, dtype=np.float64) * gw / W).astype(np.int64) % gw
        return inv[rows][:, cols]

    def infinite_holes(self, inverse_depth: np.ndarray) -> np.ndarray:
        """``(H, W)`` bool: the "infinite" GT pixels (``q < infinite_below``, NaN included)
        inside holes that a ``hole_window``² binary closing of the finite-depth mask fills."""
        import cv2

        q = np.asarray(inverse_depth, dtype=np.float64)
        finite = q >= self.infinite_below
        if self.hole_window == 0 or finite.size == 0:
            return np.zeros(q.shape, bool)
        kernel = np.ones((self.hole_window, self.hole_window), np.uint8)
        mask = finite.astype(np.uint8)
        pad = 2 * (self.hole_window // 2)  # the dilation's reach plus the erosion's
        if self.hole_border == "wrap":
            mask = np.pad(mask, ((0, 0), (pad, pad)), mode="wrap")
        closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        if self.hole_border == "wrap":
            closed = closed[:, pad:pad + q.shape[1]]
        return closed.astype(bool) & ~finite

    def gt_index(self, inverse_depth, num_indices: int, min_depth: float) -> torch.Tensor:
        """GT inverse depth (any shape, array or tensor, 1/m) -> its index, float64:
        ``(q − q_min)·(D − 1)/(q_max − q_min)``, ``q_max = 1/min_depth``."""
        if not (min_depth is not None and math.isfinite(min_depth) and min_depth > 0):
            raise ValueError(f"min_depth: expected a positive depth, got {min_depth!r}")
        q = torch.as_tensor(np.asarray(inverse_depth) if not isinstance(inverse_depth, torch.Tensor)
                            else inverse_depth).double()
        step = (1.0 / min_depth - self.q_min) / (num_indices - 1)
        return (q - self.q_min) / step

    def ground_truth(self, inverse_depth, size, num_indices: int, min_depth: float, phi_max_deg: float = 45.0,
                     where: str = "ground truth"):
        """GT inverse depth ``(g_h, g_w)`` (1/m, as read from its file) -> ``(gt_index, valid)``,
        both ``(H, W)`` on the output grid: :meth:`fit`, then :meth:`inverse_depth_rule`. The
        prediction's rule (finite) is :func:`fastsweep.metrics.index_errors`'."""
        return self.inverse_depth_rule(self.fit(np.asarray(inverse_depth, dtype=np.float64), size, phi_max_deg,
                                                where), num_indices, min_depth)

    def inverse_depth_rule(self, inverse_depth, num_indices: int, min_depth: float):
        """GT inverse depth already on the output grid ``(H, W)`` (1/m; what :meth:`fit`
        returns) -> ``(gt_index, valid)`` ``(H, W)``: float64 index, bool valid (index in range,
        finite, not an infinite hole). No fitting: a map on the output grid is not a map as read
        (:meth:`fit` would take its latitude span from its shape)."""
        q = np.asarray(inverse_depth, dtype=np.float64)
        index = self.gt_index(q, num_indices, min_depth)
        valid = torch.isfinite(index) & (index >= 0) & (index <= self.upper_index(num_indices))
        return index, valid & ~torch.from_numpy(self.infinite_holes(q))

    def index_rule(self, gt_index: torch.Tensor, valid: torch.Tensor, num_indices: int) -> torch.Tensor:
        """The rule for ground truth given as an index on the network's hypotheses (``q_0 = 0``:
        index 0 is infinity) with its own ``valid`` (synthetic scenes): ``valid``, finite, at
        most :meth:`upper_index`, and above 0 unless ``sky_counts`` (at least 0 then)."""
        ok = valid.to(torch.bool) & torch.isfinite(gt_index) & (gt_index <= self.upper_index(num_indices))
        return ok & ((gt_index >= 0) if self.sky_counts else (gt_index > 0))

    def pool(self, items: Iterable) -> dict:
        """Measures of frames or datasets ``[(measures: dict, weight)]`` pooled into one dict:
        every key the weighted mean of its finite values (a key NaN in an item — e.g. normals
        undefined in a frame — leaves that item out of that key), counts (:data:`COUNT_KEYS`)
        summed, and under ``pooling="mse"`` ``mse`` the weighted mean (from ``rms²`` where an
        item gives only RMS) and ``rms = √mse``."""
        items = [(m, float(w)) for m, w in items]
        keys = list(dict.fromkeys(k for m, _ in items for k in m))
        out = {}
        for k in keys:
            if k in COUNT_KEYS:
                out[k] = int(sum(m.get(k, 0) for m, _ in items))
                continue
            vals = [(float(m[k]), w) for m, w in items if k in m and m[k] is not None and math.isfinite(m[k])]
            total = sum(w for _, w in vals)
            out[k] = sum(v * w for v, w in vals) / total if vals and total > 0 else float("nan")
        if self.pooling == "mse" and any("mse" in m or "rms" in m for m, _ in items):
            vals = []
            for m, w in items:
                mse = m.get("mse")
                if mse is None and m.get("rms") is not None:
                    mse = float(m["rms"]) ** 2
                if mse is not None and math.isfinite(mse):
                    vals.append((float(mse), w))
            total = sum(w for _, w in vals)
            out["mse"] = sum(v * w for v, w in vals) / total if vals and total > 0 else float("nan")
            out["rms"] = math.sqrt(out["mse"]) if math.isfinite(out["mse"]) else float("nan")
        return out


PROTOCOLS = {
    "omnimvs": Protocol("omnimvs", sky_counts=False, max_index="D", hole_border="zero", taller_gt="crop",
                        pooling="mse"),
    "fastsweep": Protocol("fastsweep", sky_counts=True, max_index="D-1", hole_border="wrap", taller_gt="latitude",
                          pooling="mean"),
}


def resolve_protocol(protocol: Union[str, Protocol]) -> Protocol:
    """A :class:`Protocol` from itself or its name in :data:`PROTOCOLS`."""
    if isinstance(protocol, Protocol):
        return protocol
    if isinstance(protocol, str) and protocol in PROTOCOLS:
        return PROTOCOLS[protocol]
    raise ValueError(f"protocol: expected one of {sorted(PROTOCOLS)} or a fastsweep.protocol.Protocol, "
                     f"got {protocol!r}")
