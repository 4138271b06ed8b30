"""The OmniMVS-format reader (:class:`OmniMVSDataset`): folders as the public datasets (OmniThings,
OmniHouse, Sunny/Cloudy/Sunset) ship them::

    root/config.yaml                       rig (OCam models, poses), omnimvs_sweep_min_depth,
                                           dataset.img_fmt ("cam%d/%04d.png"), start/step/end
    root/cam1 .. camK/                     the fisheye images (img_fmt % (cam_id, frame))
    root/omnidepth_gt_640/00001.tiff       inverse depth in 1/m on the equirect grid, float32
                                           (optional: predict needs none)
    root/train.txt, root/test.txt          split lists (optional; see below)

Ground truth, as the official OmniMVS code reads and writes it (hyu-cvlab/omnimvs-pytorch,
``dataset.py`` ``gt_depth_fmt = 'omnidepth_gt_%d/%05d.tiff'`` and ``utils/image.py``
``writeImageFloat``): a two-page TIFF, page 0 an 8-bit RGB thumbnail (colour-mapped, half
size), page 1 the float32 inverse depth in 1/m, one channel, deflate-compressed; the folder
is named by the GT width and the file by the frame number with 5 digits whatever the images'
format. ``cv2.imread`` reads only the first page (the thumbnail!): pages are read with
``cv2.imreadmulti`` and the float page is taken. Sunny/Cloudy/Sunset GT covers ±45° (640×160, W × H),
OmniThings/OmniHouse ±90° (640×320, centre-cropped to 640×160 for ±45°, as the official loader
does). A ``.png`` GT (uint16, ``q = value·q_max/65500``, the official quantised form) is read too.

Which GT pixels count is the evaluation protocol's (:mod:`fastsweep.protocol`), not the
loader's: a sample carries the inverse depth as read (``gt_inverse_depth``, the file's grid),
and :func:`fastsweep.evaluate.evaluate` fits it to the output grid and decides from it. A GT
map's latitude span follows from its shape, as the public files are made (equal steps: 640×160
covers ±45°, 640×320 ±90°), so it fits any output size the network takes (64×32, 128×32,
256×32, ...). The sample's ``gt_index``, ``valid`` and ``gt_normals`` are on the output grid,
from one fit of that map by the dataset's protocol (``protocol=``, default ``"omnimvs"``: GT
index in ``[0, D]``, sky and infinite holes out) — ``valid`` is the mask the training loss
uses, equal to the one :func:`~fastsweep.evaluate.evaluate` measures with under the same
protocol, as the official code trains with the mask it evaluates with.

Split lists: the public archives ship none; the official code hard-codes the frames
(``utils/dbhelper.py``): Sunny/Cloudy/Sunset train 1–700, test 701–1000; OmniThings train
1–4096 and 5121–10240, test 4097–5120; OmniHouse train 1–2048, test 2049–2560. Unofficial
loaders use text lists of file names (``omnithings_train.txt``: ``00001.png`` per line).
``split="train"`` looks for ``root/train.txt`` (also ``root/<name>_train.txt``,
``root/splits/train.txt``), else uses the official ranges when the folder is one of those
datasets. A list line is a frame number or a file name / path whose stem is the number.
"""

from __future__ import annotations

import os
import re
from typing import Sequence

import numpy as np
import torch

from ..cameras import Rig
from ..geometry import inverse_depth_to_index, normals_from_index
from ..protocol import resolve_protocol

__all__ = ["OmniMVSDataset", "collate", "read_inverse_depth", "OFFICIAL_SPLITS"]

# (train frames, test frames) of the public datasets, as the official OmniMVS code fixes them
OFFICIAL_SPLITS = {
    "sunny": (list(range(1, 701)), list(range(701, 1001))),
    "cloudy": (list(range(1, 701)), list(range(701, 1001))),
    "sunset": (list(range(1, 701)), list(range(701, 1001))),
    "omnithings": (list(range(1, 4097)) + list(range(5121, 10241)), list(range(4097, 5121))),
    "omnihouse": (list(range(1, 2049)), list(range(2049, 2561))),
}


def read_inverse_depth(path: str) -> np.ndarray:
    """Inverse depth ``(H, W)`` float32 in 1/m from an OmniMVS ground-truth file.

    ``.tif``/``.tiff``: the float page of a (possibly multi-page) TIFF — the official files have
    an 8-bit thumbnail first, which ``cv2.imread`` would return instead. ``.png``: the official
    uint16 quantisation, returned as the quantised value (the caller scales it, it needs q_max).
    """
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: ground-truth file not found")
    ext = os.path.splitext(path)[1].lower()
    if ext in (".tif", ".tiff"):
        ok, pages = cv2.imreadmulti(path, flags=cv2.IMREAD_UNCHANGED)
        floats = [p for p in (pages if ok else []) if p.dtype in (np.float32, np.float64) and p.ndim == 2]
        if not floats:
            kinds = [(p.dtype.name, p.shape) for p in (pages if ok else [])]
            raise ValueError(f"{path}: no single-channel float page in this TIFF (pages: {kinds})")
        return floats[0].astype(np.float32)
    if ext == ".png":
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.ndim != 2:
            raise ValueError(f"{path}: expected a one-channel 16-bit PNG of quantised inverse depth")
        return img.astype(np.float32)
    raise ValueError(f"{path}: unknown ground-truth format {ext!r} (expected .tiff, .tif or .png)")


def _frame_number(entry: str, where: str) -> int:
    entry = entry.strip()
    stem = os.path.splitext(os.path.basename(entry))[0]
    m = re.search(r"(\d+)$", stem)
    if m is None:
        raise ValueError(f"{where}: cannot read a frame number from {entry!r}")
    return int(m.group(1))


def to_device(batch: dict, device) -> dict:
    """A batch dict with its tensors on ``device`` (other entries as they are); copies to a GPU do
    not wait for the host, copies to the host do (a non-blocking one may be read before it lands)."""
    non_blocking = torch.device(device).type != "cpu"
    return {k: (v.to(device, non_blocking=non_blocking) if isinstance(v, torch.Tensor) else v)
            for k, v in batch.items()}


def collate(samples: Sequence[dict]) -> dict:
    """Stack :meth:`OmniMVSDataset.__getitem__` samples into a batch dict (``None`` stays None)."""
    if not samples:
        raise ValueError("samples: expected at least one sample")
    out = {}
    for key in ("images", "masks", "gt_inverse_depth", "gt_index", "valid", "gt_normals"):
        vals = [s.get(key) for s in samples]
        if all(v is None for v in vals):
            out[key] = None
        elif any(v is None for v in vals):
            raise ValueError(f"samples: {key!r} is missing in some samples and present in others")
        elif len({tuple(v.shape) for v in vals}) > 1:
            # GT maps as read keep their files' shapes: one batch needs one shape
            raise ValueError(f"samples: {key!r} has shapes {sorted({tuple(v.shape) for v in vals})} in one batch; "
                             "expected one shape")
        else:
            out[key] = torch.stack(vals)
    out["names"] = [s["name"] for s in samples]
    return out


class OmniMVSDataset(torch.utils.data.Dataset):
    """Frames of an OmniMVS-format folder (format in the module docstring).

    Args:
        root: the folder holding ``config.yaml``.
        size: ``(H, W)`` of the ground truth returned (the network's output size).
        num_indices: D, for the inverse-depth index ``(D−1)·q/q_max``, ``q_max = 1/min_depth``.
        split: None (the config's ``dataset.start..end`` frames, or every frame of ``cam1`` when
            the config gives no range), ``"train"``/``"test"``/``"val"`` (a list file, else the
            official split of a public dataset), the path of a list file, or a sequence of frame
            numbers (e.g. :func:`fastsweep.protocol.paper_frames`).
        min_depth: overrides the config's ``omnimvs_sweep_min_depth``.
        require_gt: raise (naming the folder) when there is no ground truth; otherwise frames
            come without it (``gt_*`` None), as ``predict`` needs.
        phi_max_deg: half-height of the output grid (the paper's ±45°).
        protocol: the :class:`fastsweep.protocol.Protocol` (or its name) that fits the GT to
            the output grid and whose rule makes ``valid``.
        max_frames: keep only the first this many frames of the selection (their files alone
            are checked).

    ``ds[i]``: ``{"images": (K, 3, h, w), "masks": (K, h, w) True = invalid,
    "gt_inverse_depth": (g_h, g_w) float32 1/m as read (the file's grid; the evaluation fits
    it) | None, "gt_index": (H, W) float32 on the network's hypotheses (q_0 = 0) | None,
    "valid": (H, W) bool | None, "gt_normals": (3, H, W) | None, "name": str}`` (``gt_index``,
    ``valid``, ``gt_normals``: the GT fitted once to the output grid) — the batch dict without the
    batch axis; :func:`collate` stacks them. Missing files and folders raise
    ``FileNotFoundError`` naming them, when the dataset is built.
    """

    GT_FOLDER = "omnidepth_gt_{width}"
    GT_NAME = "{frame:05d}"

    def __init__(self, root, size=(160, 640), num_indices: int = 96, split=None, min_depth=None,
                 require_gt: bool = False, phi_max_deg: float = 45.0, protocol="omnimvs", max_frames=None):
        self.protocol = resolve_protocol(protocol)
        self.root = os.path.abspath(os.fspath(root))
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{self.root}: dataset folder not found")
        config = os.path.join(self.root, "config.yaml")
        if not os.path.isfile(config):
            raise FileNotFoundError(f"{config}: OmniMVS config not found (the dataset folder needs config.yaml)")
        self.rig = Rig.from_omnimvs_config(config)
        self.size = (int(size[0]), int(size[1]))
        self.num_indices = int(num_indices)
        md = self.rig.min_depth if min_depth is None else min_depth
        if md is None:
            raise ValueError(f"{config}: no omnimvs_sweep_min_depth in the config; pass min_depth")
        self.min_depth = float(md)
        self.phi_max_deg = float(phi_max_deg)
        cfg = self.rig.config
        ds = cfg.get("dataset") or {}
        self.img_fmt = ds.get("img_fmt", "cam%d/%04d.png")
        self.cam_ids = [int(c.get("cam_id", i + 1)) for i, c in enumerate(cfg["cameras"])]
        for cid in self.cam_ids:
            folder = os.path.dirname(os.path.join(self.root, self.img_fmt % (cid, 0)))
            if not os.path.isdir(folder):
                raise FileNotFoundError(f"{folder}: image folder of camera {cid} not found")
        self.frames = self._frames(split, ds)
        if max_frames is not None:
            if not (isinstance(max_frames, int) and max_frames >= 1):
                raise ValueError(f"max_frames: expected a positive integer, got {max_frames!r}")
            self.frames = self.frames[:max_frames]
        if not self.frames:
            raise ValueError(f"{self.root}: no frames (split={split!r})")
        for f in self.frames:
            for cid in self.cam_ids:
                p = self.image_path(cid, f)
                if not os.path.isfile(p):
                    raise FileNotFoundError(f"{p}: image of camera {cid}, frame {f} not found")
        self.gt_dir = self._find_gt_dir()
        if self.gt_dir is None and require_gt:
            raise FileNotFoundError(f"{os.path.join(self.root, self.GT_FOLDER.format(width=self.size[1]))}: "
                                    "ground-truth folder not found (omnidepth_gt_<W>/ with <frame:05d>.tiff)")
        if self.gt_dir is not None:
            for f in self.frames:
                self.gt_path(f)  # raises naming the first missing file
        self._masks = None

    # -- listing ----------------------------------------------------------------------------------
    def image_path(self, cam_id: int, frame: int) -> str:
        return os.path.join(self.root, self.img_fmt % (cam_id, frame))

    def _frames(self, split, ds) -> list:
        if split is not None and not isinstance(split, (str, os.PathLike)):
            try:
                return [int(f) for f in split]
            except (TypeError, ValueError):
                raise ValueError(f"split: expected None, a split name, a list file or frame numbers, got {split!r}") \
                    from None
        if split is None:
            if "start" in ds and "end" in ds:
                return list(range(int(ds["start"]), int(ds["end"]) + 1, int(ds.get("step", 1))))
            first = os.path.dirname(self.image_path(self.cam_ids[0], 0))
            ext = os.path.splitext(self.img_fmt)[1]
            return sorted(_frame_number(n, first) for n in os.listdir(first) if n.endswith(ext))
        split = os.fspath(split)
        if os.path.isfile(split):
            return self._read_list(split)
        name = os.path.basename(self.root).lower()
        candidates = [os.path.join(self.root, f"{split}.txt"), os.path.join(self.root, f"{name}_{split}.txt"),
                      os.path.join(self.root, "splits", f"{split}.txt")]
        for c in candidates:
            if os.path.isfile(c):
                return self._read_list(c)
        if name in OFFICIAL_SPLITS and split in ("train", "test"):
            return list(OFFICIAL_SPLITS[name][0 if split == "train" else 1])
        raise FileNotFoundError(f"split={split!r}: no list file found (looked for {', '.join(candidates)}) and "
                                f"{os.path.basename(self.root)!r} is not one of the public datasets "
                                f"{sorted(OFFICIAL_SPLITS)} whose official split is known")

    @staticmethod
    def _read_list(path: str) -> list:
        with open(path) as fh:
            lines = [ln.split("#")[0].strip() for ln in fh]
        return [_frame_number(ln, path) for ln in lines if ln]

    def _find_gt_dir(self):
        preferred = os.path.join(self.root, self.GT_FOLDER.format(width=self.size[1]))
        if os.path.isdir(preferred):
            return preferred
        others = sorted(n for n in os.listdir(self.root)
                        if re.fullmatch(r"omnidepth_gt_\d+", n) and os.path.isdir(os.path.join(self.root, n)))
        # the widest ground truth, resampled to the output size
        return os.path.join(self.root, max(others, key=lambda n: int(n.rsplit("_", 1)[1]))) if others else None

    def gt_path(self, frame: int) -> str:
        stem = os.path.join(self.gt_dir, self.GT_NAME.format(frame=frame))
        for ext in (".tiff", ".tif", ".png"):
            if os.path.isfile(stem + ext):
                return stem + ext
        raise FileNotFoundError(f"{stem}.tiff: ground truth of frame {frame} not found")

    # -- loading ----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.frames)

    @property
    def has_gt(self) -> bool:
        return self.gt_dir is not None

    def masks(self) -> torch.Tensor:
        """``(K, h, w)`` bool, True = invalid: the config's ``invalid_mask`` PNGs where present
        (nonzero = invalid, as the official code writes them), else derived from the models."""
        import cv2

        if self._masks is None:
            out = []
            for k, c in enumerate(self.rig.config["cameras"]):
                name = c.get("invalid_mask")
                path = os.path.join(self.root, name) if name else None
                img = cv2.imread(path, cv2.IMREAD_GRAYSCALE) if path and os.path.isfile(path) else None
                if img is not None and tuple(img.shape) == tuple(self.rig.cameras[k].image_size):
                    out.append(torch.from_numpy(img != 0))
                else:
                    out.append(~self.rig.cameras[k].valid_mask())
            self._masks = torch.stack(out)
        return self._masks

    def _images(self, frame: int) -> torch.Tensor:
        import cv2

        imgs = []
        for k, cid in enumerate(self.cam_ids):
            p = self.image_path(cid, frame)
            img = cv2.imread(p, cv2.IMREAD_COLOR)
            if img is None:
                raise FileNotFoundError(f"{p}: image of camera {cid}, frame {frame} could not be read")
            want = tuple(self.rig.cameras[k].image_size)
            if img.shape[:2] != want:
                raise ValueError(f"{p}: image is {img.shape[1]}x{img.shape[0]} (W x H), the config says "
                                 f"{want[1]}x{want[0]}")
            imgs.append(torch.from_numpy(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
        return torch.stack(imgs).permute(0, 3, 1, 2).float().div_(255.0)

    def _ground_truth(self, frame: int):
        path = self.gt_path(frame)
        inv = read_inverse_depth(path)
        if path.lower().endswith(".png"):
            inv = inv * ((1.0 / self.min_depth) / 65500.0)
        # the one fit of this frame's GT to the output grid (OmniMVS: a taller map centre-cropped);
        # the map on the grid is measured as it is: fitting it again would read its span from its
        # new shape. evaluate() fits the map as read by its own protocol, which may be another.
        q = self.protocol.fit(inv, self.size, self.phi_max_deg, where=path)
        _, valid = self.protocol.inverse_depth_rule(q, self.num_indices, self.min_depth)
        # the index on the network's own hypotheses (q_0 = 0: index 0 is infinity), what the loss
        # regresses and the normals are made from
        index = inverse_depth_to_index(torch.from_numpy(q.astype(np.float64)), self.num_indices, self.min_depth)
        normals = normals_from_index(index[None], self.num_indices, self.min_depth,
                                     phi_max_deg=self.phi_max_deg)[0]
        return torch.from_numpy(np.ascontiguousarray(inv, dtype=np.float32)), index.float(), valid, normals.float()

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"i: frame index {i} out of range for {len(self)} frames")
        frame = self.frames[i]
        masks = self.masks()
        # zero outside the FoV, as the synthetic renderer (and the official loader) leave it
        images = self._images(frame).masked_fill_(masks[:, None], 0.0)
        sample = {"images": images, "masks": masks, "gt_inverse_depth": None, "gt_index": None, "valid": None,
                  "gt_normals": None, "name": f"{os.path.basename(self.root)}/{frame:05d}"}
        if self.gt_dir is not None:
            sample["gt_inverse_depth"], sample["gt_index"], sample["valid"], sample["gt_normals"] = \
                self._ground_truth(frame)
        return sample

    def batches(self, batch_size: int, indices: Sequence[int] | None = None):
        """Consecutive batches (dicts) of ``indices`` (default: every frame, in order)."""
        idx = list(range(len(self))) if indices is None else list(indices)
        for s in range(0, len(idx), batch_size):
            yield collate([self[j] for j in idx[s:s + batch_size]])
