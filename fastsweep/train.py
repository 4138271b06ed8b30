"""``fastsweep train``: train :class:`fastsweep.nn.OmniMVSNet` with the paper's recipe.

The recipe (paper §IV-A, SPEC §3–4): SGD, lr 0.003, batch 4, λ_v = 0.5, λ_c = 1, λ_n = 1; the
loss is one of the paper's three guidances:

* ``conf``: ``L_conf = (1 + λ_c ĉ)·smoothL1(d̂, d*) − λ_c log ĉ``;
* ``ent``: the OmniMVS baseline ``L_ent = smoothL1(d̂, d*) + λ_h·max(ĥ − log k, 0)``, λ_h = 1, k = 10;
* ``conf+normal``: ``L_conf + λ_n·L_normal`` with the normal head (the paper's full model).

The paper gives no momentum; SGD here uses momentum 0.9 (``--momentum``; 0 is plain SGD).

Data: fresh synthetic scenes rendered on the training device every step (the default rig, or
``--rig config.yaml`` so the network learns *that* rig's geometry; ``--image-scale`` shrinks
the images), or ``--data DIR``, an OmniMVS-format dataset with ground truth. Validation on
held-out scenes (seeds disjoint from every training seed, the same for every run), or on the
dataset's test split.

Output folder (``--out``): ``checkpoint.pt`` (weights, optimiser, step, config, rig: what
``--resume`` continues from), ``model.pt`` at the end (no optimiser state: the file to ship or
pass to ``eval`` / ``predict``), ``metrics.jsonl`` (one JSON object per logged step and per
validation), ``loss.png`` and ``val.png`` (the curves), ``config.json``.

Multi-GPU: run under ``torchrun --nproc-per-node N -m fastsweep train ...``. ``--batch-size``
is the global batch (the paper's 4), split over the ranks; each rank renders its own share of
the step's scenes (seeds offset by rank, so N ranks see exactly the scenes of one process with
the whole batch); BatchNorm is synchronised on CUDA and the loss is normalised by the global
valid-pixel count, so the step is that of one process on the combined batch. Rank 0 writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

import torch

from . import data as fsdata
from . import losses, metrics
from .cameras import Rig
from .checkpoint import load_checkpoint, save_checkpoint, unwrap

__all__ = ["TrainConfig", "train", "main", "build_network", "compute_loss", "train_step", "validate",
           "LOSSES"]

LOSSES = ("conf", "ent", "conf+normal")

# fields of a run that a resumed run takes from its checkpoint (they define the run); the
# others (how long, how often, where, on what device) come from the new command
_RUN_FIELDS = ("loss", "base_channels", "num_indices", "size", "image_scale", "rig", "data", "split", "min_depth",
               "phi_max_deg", "seed", "scene_pool", "batch_size", "lr", "momentum", "weight_decay", "lambda_c",
               "lambda_h", "entropy_k", "lambda_n", "lambda_v", "val_scenes", "amp")


@dataclass
class TrainConfig:
    """Everything a training run depends on (``fastsweep train --help`` lists the same)."""

    out: str = "runs/train"
    steps: int = 10000
    time_budget_s: Optional[float] = None  # stop early once this much training time has passed
    batch_size: int = 4  # global batch (the paper's 4), split over DDP ranks
    lr: float = 0.003
    momentum: float = 0.9
    weight_decay: float = 0.0
    loss: str = "conf+normal"
    lambda_c: float = 1.0
    lambda_h: float = 1.0
    entropy_k: float = 10.0
    lambda_n: float = 1.0
    lambda_v: float = 0.5
    base_channels: int = 8
    num_indices: int = 96
    size: tuple = (160, 640)  # (H, W) of the equirect output
    image_scale: float = 1.0  # synthetic rig's image scale (0.5: 384×400 images of the default rig)
    rig: Optional[str] = None  # OmniMVS config.yaml of the rig to train for (synthetic data)
    data: Optional[str] = None  # OmniMVS-format dataset with ground truth instead of synthetic scenes
    split: Optional[str] = "train"  # of --data; None: every frame
    min_depth: Optional[float] = None  # default: the rig's (1 m for the default rig)
    phi_max_deg: float = 45.0
    seed: int = 0
    scene_pool: Optional[int] = None  # cycle through this many training scenes (1: one scene, to overfit)
    val_scenes: int = 8
    val_every: int = 500
    ckpt_every: int = 1000
    log_every: int = 10
    keep_checkpoints: bool = False  # also keep checkpoint-<step>.pt at every checkpoint
    device: str = "auto"
    amp: str = "none"  # or "bf16"
    ops: str = "fused"
    activation_checkpoint: bool = False
    resume: Optional[str] = None  # a checkpoint path, or "auto": <out>/checkpoint.pt
    progress: bool = True
    extra: dict = field(default_factory=dict)  # recorded in the checkpoints (e.g. the command line)

    def __post_init__(self):
        self.size = tuple(int(s) for s in self.size)
        if self.loss not in LOSSES:
            raise ValueError(f"loss: expected one of {LOSSES}, got {self.loss!r}")
        if self.amp not in ("none", "bf16"):
            raise ValueError(f"amp: expected 'none' or 'bf16', got {self.amp!r}")
        if self.batch_size < 1 or self.steps < 0:
            raise ValueError(f"batch_size, steps: expected >= 1 and >= 0, got {self.batch_size}, {self.steps}")
        if len(self.size) != 2:
            raise ValueError(f"size: expected (H, W), got {self.size}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["size"] = list(self.size)
        return d


# ---- distributed set-up (torchrun environment variables) ----------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialised_here: bool = False

    @property
    def active(self) -> bool:
        return self.world > 1

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.active:
            t = t.clone()
            torch.distributed.all_reduce(t)
        return t


def _setup_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    here = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")
        here = True
    return _Dist(rank=rank, world=world, local_rank=local, initialised_here=here)


def _device(cfg: TrainConfig, dist: _Dist) -> torch.device:
    name = cfg.device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(name)
    if dev.type == "cuda":
        if dev.index is None:
            dev = torch.device("cuda", dist.local_rank if dist.active else torch.cuda.current_device())
        torch.cuda.set_device(dev)
    return dev


# ---- the pieces of a step -----------------------------------------------------------------------


def training_rig(cfg: TrainConfig) -> Rig:
    """The rig the run trains for: ``--data``'s config, ``--rig``, or the default rig, scaled."""
    from . import synthetic

    if cfg.data is not None:
        if cfg.image_scale != 1.0:
            raise ValueError("image_scale: not supported with --data (the dataset's images are used as they are)")
        if not os.path.isdir(cfg.data):
            raise FileNotFoundError(f"{os.path.abspath(cfg.data)}: dataset folder not found")
        config = os.path.join(cfg.data, "config.yaml")
        if not os.path.isfile(config):
            raise FileNotFoundError(f"{os.path.abspath(config)}: OmniMVS config not found "
                                    "(the dataset folder needs config.yaml)")
        return Rig.from_omnimvs_config(config)
    if cfg.rig is not None:
        return fsdata.scale_rig(Rig.from_omnimvs_config(cfg.rig), cfg.image_scale)
    return synthetic.default_rig(cfg.image_scale, min_depth=1.0 if cfg.min_depth is None else cfg.min_depth)


def build_network(cfg: TrainConfig, rig: Rig):
    from .nn import OmniMVSNet

    return OmniMVSNet(rig, base_channels=cfg.base_channels, num_indices=cfg.num_indices, size=cfg.size,
                      normals=cfg.loss == "conf+normal", ops=cfg.ops, min_depth=cfg.min_depth,
                      phi_max_deg=cfg.phi_max_deg, lambda_v=cfg.lambda_v, checkpoint=cfg.activation_checkpoint)


def compute_loss(out, batch: dict, cfg: TrainConfig, dist: Optional[_Dist] = None):
    """The configured loss of one step: ``(loss, parts)``.

    ``loss`` is scaled so that averaging the ranks' gradients (DDP) gives the gradient of the
    mean over the valid pixels of the *combined* batch (each rank's mean is weighted by its
    share of the global valid-pixel count). ``parts``: the global means, detached tensors.
    """
    dist = dist or _Dist()
    valid = batch["valid"]
    index, gt = out.index.float(), batch["gt_index"]

    def share(mask):
        n_local = mask.sum().to(torch.float64)
        n_global = dist.all_sum(n_local)
        return (n_local * dist.world / n_global.clamp_min(1)).to(torch.float32)

    if cfg.loss == "ent":
        main = losses.entropy_loss(index, out.entropy.float(), gt, valid, lambda_h=cfg.lambda_h, k=cfg.entropy_k)
    else:
        main = losses.confidence_loss(index, out.confidence.float(), gt, valid, lambda_c=cfg.lambda_c)
    w = share(valid)
    loss = main * w
    parts = {cfg.loss.split("+")[0]: main.detach() * w}
    if cfg.loss == "conf+normal":
        if out.normals is None:
            raise ValueError("loss: 'conf+normal' needs a network with the normal head (normals=True)")
        nvalid = valid & torch.isfinite(batch["gt_normals"]).all(1)
        ln = losses.normal_loss(out.normals.float(), batch["gt_normals"], nvalid)
        wn = share(nvalid)
        loss = loss + cfg.lambda_n * ln * wn
        parts["normal"] = ln.detach() * wn
    parts = {k: dist.all_sum(v) / dist.world for k, v in parts.items()}
    parts["loss"] = sum(parts[k] * (cfg.lambda_n if k == "normal" else 1.0) for k in list(parts))
    return loss, parts


def _autocast(cfg: TrainConfig, device: torch.device):
    if cfg.amp == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return torch.autocast(device.type, enabled=False)


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def train_step(net, optimizer, batch: dict, cfg: TrainConfig, dist: Optional[_Dist] = None) -> dict:
    """One optimiser step on ``batch`` (this rank's share): returns the loss parts (tensors)."""
    device = batch["images"].device
    want_normals = cfg.loss == "conf+normal"
    optimizer.zero_grad(set_to_none=True)
    with _autocast(cfg, device):
        out = net(batch["images"], batch["masks"], normals=want_normals)
    loss, parts = compute_loss(out, batch, cfg, dist)
    loss.backward()
    optimizer.step()
    return parts


@torch.no_grad()
def validate(net, batches, num_indices: int, amp: str = "none") -> dict:
    """The paper's measures on held-out batches, averaged over frames: MAE, RMS, > 1/3/5 % of
    the index error (Table II) and the AUC of ĉ (Table I, with its OptAUC); the mean normal
    angle in degrees when the network has the head."""
    model = unwrap(net)
    was_training = model.training
    model.eval()
    has_head = getattr(model, "normals", False)
    rows = []
    try:
        for batch in batches:
            device = batch["images"].device
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp == "bf16"):
                out = model(batch["images"], batch["masks"], normals=bool(has_head))
            index, conf = out.index.float(), out.confidence.float()
            for b in range(index.shape[0]):
                v, gt = batch["valid"][b], batch["gt_index"][b]
                row = metrics.index_errors(index[b], gt, v, num_indices)
                err = metrics.percent_error(index[b], gt, num_indices)
                row["auc_conf"] = metrics.auc(conf[b], err, v)
                row["opt_auc"] = metrics.opt_auc(metrics.outlier_ratio(err, v))
                if has_head and out.normals is not None and batch.get("gt_normals") is not None:
                    nv = v & torch.isfinite(batch["gt_normals"][b]).all(0)
                    ang = losses.normal_angle(out.normals[b:b + 1].float(),
                                              batch["gt_normals"][b:b + 1].nan_to_num(0.0))[0]
                    row["normal_deg"] = float(torch.rad2deg(ang[nv]).mean()) if nv.any() else float("nan")
                rows.append(row)
    finally:
        model.train(was_training)
    return {k: float(sum(r[k] for r in rows) / len(rows)) for k in rows[0]} if rows else {}


# ---- data sources -------------------------------------------------------------------------------


class _SyntheticSource:
    def __init__(self, cfg: TrainConfig, rig: Rig, device, dist: _Dist):
        self.cfg, self.dist = cfg, dist
        self.scenes = fsdata.SyntheticScenes(rig, cfg.size, cfg.num_indices, device=device, min_depth=cfg.min_depth,
                                             phi_max_deg=cfg.phi_max_deg)
        self._cache = {}  # scene pools are rendered once

    def batch(self, step: int, per_rank: int) -> dict:
        seeds = fsdata.training_seeds(self.cfg.seed, step, self.dist.rank, self.dist.world, per_rank,
                                      pool=self.cfg.scene_pool)
        if self.cfg.scene_pool is None:
            return self.scenes(seeds)
        missing = [s for s in seeds if s not in self._cache]
        if missing:
            b = self.scenes(missing)
            for i, s in enumerate(missing):
                self._cache[s] = {k: v[i] for k, v in b.items()}
        parts = [self._cache[s] for s in seeds]
        out = {k: torch.stack([p[k] for p in parts]) for k in ("images", "masks", "gt_index", "valid", "gt_normals")}
        out["names"] = [p["names"] for p in parts]
        return out


class _DatasetSource:
    def __init__(self, cfg: TrainConfig, device, dist: _Dist):
        self.cfg, self.dist, self.device = cfg, dist, device
        self.ds = fsdata.OmniMVSDataset(cfg.data, size=cfg.size, num_indices=cfg.num_indices, split=cfg.split,
                                        min_depth=cfg.min_depth, require_gt=True, phi_max_deg=cfg.phi_max_deg)
        self._perms = {}

    def _item(self, position: int) -> int:
        import numpy as np

        n = len(self.ds)
        epoch, i = divmod(position, n)
        if epoch not in self._perms:
            self._perms = {epoch: np.random.default_rng([self.cfg.seed, epoch]).permutation(n)}
        return int(self._perms[epoch][i])

    def batch(self, step: int, per_rank: int) -> dict:
        first = (step * self.dist.world + self.dist.rank) * per_rank
        b = fsdata.collate([self.ds[self._item(first + i)] for i in range(per_rank)])
        return _to(b, self.device)


def _validation_batches(cfg: TrainConfig, rig: Rig, device, batch_size: int):
    if cfg.val_scenes <= 0:
        return [], "none"
    if cfg.data is not None:
        try:
            ds = fsdata.OmniMVSDataset(cfg.data, size=cfg.size, num_indices=cfg.num_indices, split="test",
                                       min_depth=cfg.min_depth, require_gt=True, phi_max_deg=cfg.phi_max_deg)
            idx = list(range(min(cfg.val_scenes, len(ds))))
            return [_to(b, device) for b in ds.batches(batch_size, idx)], f"{cfg.data} test split"
        except FileNotFoundError as e:
            print(f"fastsweep train: no test split for validation ({e}); validating on synthetic scenes",
                  file=sys.stderr)
    scenes = fsdata.SyntheticScenes(rig, cfg.size, cfg.num_indices, device=device, min_depth=cfg.min_depth,
                                    phi_max_deg=cfg.phi_max_deg)
    seeds = fsdata.validation_seeds(cfg.val_scenes)
    return [scenes(seeds[s:s + batch_size]) for s in range(0, len(seeds), batch_size)], \
        f"{cfg.val_scenes} held-out synthetic scenes"


# ---- logging and plots --------------------------------------------------------------------------


class _Progress:
    """tqdm when installed, else a one-line bar on stderr."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.enabled, self.bar = enabled, None
        self.total, self.n, self.t0 = total, initial, time.time()
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)
            except ImportError:
                self.bar = None

    def update(self, n: int, postfix: dict):
        self.n += n
        if not self.enabled:
            return
        text = " ".join(f"{k}={v}" for k, v in postfix.items())
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)
            self.bar.update(n)
        else:
            k = int(24 * self.n / max(self.total, 1))
            sys.stderr.write(f"\r[{'#' * k}{'.' * (24 - k)}] {self.n}/{self.total} {text}   ")
            sys.stderr.flush()

    def close(self):
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            sys.stderr.write("\n")


def _read_log(path: str, upto_step: Optional[int] = None) -> list:
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if line:
                r = json.loads(line)
                if upto_step is None or r.get("step", 0) <= upto_step:
                    rows.append(r)
    return rows


def plot_curves(path: str, series: dict, title: str, xlabel: str = "step", log_y: bool = False,
                size=(720, 420)) -> str:
    """A line plot PNG drawn with cv2 (no matplotlib): ``series = {name: (xs, ys)}``."""
    import cv2
    import numpy as np

    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 34, 44
    colours = [(180, 90, 30), (40, 130, 230), (60, 160, 60), (40, 40, 200), (150, 60, 150), (30, 170, 170)]
    pts = {k: [(float(x), float(y)) for x, y in zip(*v) if y is not None and math.isfinite(float(y))
               and (not log_y or float(y) > 0)] for k, v in series.items()}
    allp = [p for v in pts.values() for p in v]
    cv2.putText(img, title, (left, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if not allp:
        cv2.imwrite(path, img)
        return path
    tf = (lambda y: math.log10(y)) if log_y else (lambda y: y)
    xs, ys = [p[0] for p in allp], [tf(p[1]) for p in allp]
    x0, x1 = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    y0, y1 = min(ys), max(ys)
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def px(x, y):
        return (int(left + (x - x0) / (x1 - x0) * (W - left - right)),
                int(H - bottom - (tf(y) - y0) / (y1 - y0) * (H - top - bottom)))

    cv2.rectangle(img, (left, top), (W - right, H - bottom), (0, 0, 0), 1)
    for i in range(5):
        fy = y0 + (y1 - y0) * i / 4
        yy = int(H - bottom - i / 4 * (H - top - bottom))
        cv2.line(img, (left - 4, yy), (left, yy), (0, 0, 0), 1)
        label = f"{10 ** fy:.3g}" if log_y else f"{fy:.3g}"
        cv2.putText(img, label, (4, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        fx = x0 + (x1 - x0) * i / 4
        xx = int(left + i / 4 * (W - left - right))
        cv2.line(img, (xx, H - bottom), (xx, H - bottom + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{fx:.4g}", (xx - 14, H - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(img, xlabel, (W // 2 - 14, H - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for j, (name, p) in enumerate(pts.items()):
        c = colours[j % len(colours)]
        if len(p) > 1:
            cv2.polylines(img, [np.array([px(x, y) for x, y in p], np.int32)], False, c, 2, cv2.LINE_AA)
        elif p:
            cv2.circle(img, px(*p[0]), 3, c, -1)
        cv2.putText(img, name, (W - right - 150, top + 16 + 16 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1,
                    cv2.LINE_AA)
    cv2.imwrite(path, img)
    return path


def _plots(out: str, rows: list):
    try:
        import cv2  # noqa: F401
    except ImportError:  # plots are a convenience: a machine without OpenCV still trains
        return
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    if train:
        keys = [k for k in train[-1] if k.startswith("loss") or k in ("conf", "ent", "normal")]
        plot_curves(os.path.join(out, "loss.png"),
                    {k: ([r["step"] for r in train], [r.get(k) for r in train]) for k in keys}, "training loss")
    if val:
        keys = [k for k in ("mae", "rms", "over1", "over3", "auc_conf", "normal_deg") if k in val[-1]]
        plot_curves(os.path.join(out, "val.png"),
                    {k: ([r["step"] for r in val], [r.get(k) for r in val]) for k in keys},
                    "validation (MAE, RMS, >1/3 % in % of D; AUC; normal angle deg)")


# ---- the loop -----------------------------------------------------------------------------------


def _rng_state(device) -> dict:
    st = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def _resume_path(cfg: TrainConfig) -> Optional[str]:
    if cfg.resume is None:
        return None
    path = os.path.join(cfg.out, "checkpoint.pt") if cfg.resume == "auto" else cfg.resume
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: checkpoint to resume from not found")
    return path


def train(config: TrainConfig) -> dict:
    """Run (or resume) training; returns ``{"step", "out", "checkpoint", "model", "last_train",
    "last_val", "scenes_per_s", "peak_memory_mb", "history"}`` (history: the logged rows)."""
    cfg = dataclasses.replace(config)
    ckpt = None
    resume = _resume_path(cfg)
    if resume is not None:
        ckpt = load_checkpoint(resume)
        saved = (ckpt.get("extra") or {}).get("train_config")
        if saved is None:
            raise ValueError(f"{resume}: checkpoint has no train_config (not written by fastsweep train)")
        for name in _RUN_FIELDS:
            old = saved.get(name)
            new = getattr(cfg, name)
            if name == "size":
                old = tuple(old)
            if old != new and getattr(TrainConfig, name, None) != new:
                print(f"fastsweep train: --resume keeps the run's {name}={old!r} (not {new!r})", file=sys.stderr)
            setattr(cfg, name, old)
        cfg.__post_init__()

    probe = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    dist = _setup_distributed(torch.device(probe).type)
    try:
        return _train(cfg, ckpt, resume, dist)
    finally:
        if dist.initialised_here:
            torch.distributed.destroy_process_group()


def _train(cfg: TrainConfig, ckpt, resume, dist: _Dist) -> dict:
    device = _device(cfg, dist)
    main_rank = dist.rank == 0
    if cfg.batch_size % dist.world:
        raise ValueError(f"batch_size: the global batch {cfg.batch_size} must divide over {dist.world} ranks")
    per_rank = cfg.batch_size // dist.world
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True

    rig = training_rig(cfg)
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    net = build_network(cfg, rig).to(device)
    if dist.active and device.type == "cuda":
        net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
    optimizer = torch.optim.SGD(net.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    step = 0
    if ckpt is not None:
        unwrap(net).load_state_dict(ckpt["state_dict"])
        if ckpt.get("optimizer") is not None:
            optimizer.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        rng = (ckpt.get("extra") or {}).get("rng") or {}
        if "torch" in rng:
            torch.set_rng_state(rng["torch"])
        if "cuda" in rng and device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], device)
    model = net
    if dist.active:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda"
                                                          else None)
    model.train()

    source = _DatasetSource(cfg, device, dist) if cfg.data is not None else _SyntheticSource(cfg, rig, device, dist)
    val_batches, val_what = _validation_batches(cfg, rig, device, max(per_rank, 1)) if main_rank else ([], "")

    log_path = os.path.join(cfg.out, "metrics.jsonl")
    history = []
    if main_rank:
        os.makedirs(cfg.out, exist_ok=True)
        # a resumed run drops what the interrupted one logged after its checkpoint
        history = _read_log(log_path, upto_step=step) if resume is not None else []
        with open(log_path, "w") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in history)
        with open(os.path.join(cfg.out, "config.json"), "w") as fh:
            json.dump({"train_config": cfg.to_dict(), "model": unwrap(net).config, "rig": rig.to_dict(),
                       "world_size": dist.world, "validation": val_what}, fh, indent=1)

    def write(row):
        history.append(row)
        with open(log_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    def save(path_step):
        extra = {"train_config": cfg.to_dict(), "rng": _rng_state(device), "world_size": dist.world,
                 "last_val": last_val, "validation": val_what, **cfg.extra}
        path = save_checkpoint(os.path.join(cfg.out, "checkpoint.pt"), net, optimizer, path_step, extra)
        if cfg.keep_checkpoints:
            save_checkpoint(os.path.join(cfg.out, f"checkpoint-{path_step:07d}.pt"), net, optimizer, path_step, extra)
        return path

    def run_validation(at_step):
        nonlocal last_val
        if not val_batches:
            return
        last_val = validate(model, val_batches, cfg.num_indices, cfg.amp)
        write({"kind": "val", "step": at_step, **last_val})

    last_val, last_train = {}, {}
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    bar = _Progress(cfg.steps, step, cfg.progress and main_rank)
    t_start = time.time()

    def new_window():
        return {"t": time.time(), "scenes": 0, "data_s": 0.0, "sum": {}, "n": 0}

    def flush(window):
        # the only device sync of the loop: the window's loss sums, once per log line
        sums = {k: float(v) for k, v in window["sum"].items()}
        dt = max(time.time() - window["t"], 1e-9)
        row = {"kind": "train", "step": step, **{k: v / window["n"] for k, v in sums.items()},
               "scenes_per_s": window["scenes"] / dt,
               # host time spent rendering/loading: the share of the step when the host is the limit
               "data_cpu_share": window["data_s"] / dt, "lr": optimizer.param_groups[0]["lr"],
               "time_s": time.time() - t_start}
        if main_rank:
            if not math.isfinite(row["loss"]):
                raise FloatingPointError(f"loss is {row['loss']} at step {step}")
            write(row)
        bar.update(window["n"], {"loss": f"{row['loss']:.4f}", "scenes/s": f"{row['scenes_per_s']:.2f}"})
        return row

    def over_budget() -> bool:
        if cfg.time_budget_s is None:
            return False
        over = time.time() - t_start >= cfg.time_budget_s
        if dist.active:  # every rank stops at the same step, or the others would hang
            flag = torch.tensor(float(over), device=device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            over = bool(flag.item())
        return over

    if main_rank and step == 0 and cfg.steps > 0 and cfg.val_every > 0:
        run_validation(0)
    window = new_window()
    ckpt_path, ckpt_step = None, None
    # multi-rank runs agree on the budget at log steps only (a collective per step costs a sync)
    while step < cfg.steps and not ((not dist.active or step % cfg.log_every == 0) and over_budget()):
        t0 = time.time()
        batch = source.batch(step, per_rank)
        window["data_s"] += time.time() - t0
        parts = train_step(model, optimizer, batch, cfg, dist)
        step += 1
        window["scenes"] += cfg.batch_size
        window["n"] += 1
        for k, v in parts.items():
            window["sum"][k] = window["sum"].get(k, 0.0) + v.detach()
        if step % cfg.log_every == 0 or step == cfg.steps:
            last_train = flush(window)
            window = new_window()
        t_side = time.time()
        if main_rank and cfg.val_every > 0 and step % cfg.val_every == 0:
            run_validation(step)
        if main_rank and cfg.ckpt_every > 0 and step % cfg.ckpt_every == 0:
            ckpt_path, ckpt_step = save(step), step
            _plots(cfg.out, history)
        window["t"] += time.time() - t_side  # throughput counts training steps, not validation
    if window["n"]:  # stopped by the time budget inside a logging window
        last_train = flush(window)
    bar.close()

    result = {"step": step, "out": cfg.out, "checkpoint": None, "model": None, "last_train": last_train,
              "last_val": last_val, "history": history, "validation": val_what,
              "train_time_s": time.time() - t_start}
    if main_rank:
        if not history or history[-1].get("kind") != "val" or history[-1].get("step") != step:
            run_validation(step)
        if ckpt_step != step:
            ckpt_path = save(step)
        result["checkpoint"] = ckpt_path
        result["model"] = save_checkpoint(os.path.join(cfg.out, "model.pt"), net, None, step,
                                          {"train_config": cfg.to_dict(), "last_val": last_val,
                                           "validation": val_what, **cfg.extra})
        _plots(cfg.out, history)
        result["last_val"] = last_val
    trained = [r for r in history if r.get("kind") == "train"]
    if trained:
        result["scenes_per_s"] = sum(r["scenes_per_s"] for r in trained[-5:]) / len(trained[-5:])
    if device.type == "cuda":
        result["peak_memory_mb"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
    return result


# ---- command line -------------------------------------------------------------------------------


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH (e.g. 640x160), got {text!r}") from None
    return (h, w)


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="fastsweep train",
        description="Train the paper's network (OmniMVS + confidence + normal head) on fresh synthetic scenes "
                    "or an OmniMVS-format dataset. Recipe: SGD lr 0.003 (momentum 0.9), batch 4, "
                    "lambda_v=0.5, lambda_c=1, lambda_n=1.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default=d.out, help="output folder (checkpoints, metrics.jsonl, plots)")
    p.add_argument("--loss", choices=LOSSES, default=d.loss, help="the paper's guidance")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="stop after this much training time (then validate and save)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch, split over DDP ranks")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--momentum", type=float, default=d.momentum, help="SGD momentum (the paper gives none)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--lambda-c", type=float, default=d.lambda_c)
    p.add_argument("--lambda-h", type=float, default=d.lambda_h)
    p.add_argument("--entropy-k", type=float, default=d.entropy_k)
    p.add_argument("--lambda-n", type=float, default=d.lambda_n)
    p.add_argument("--lambda-v", type=float, default=d.lambda_v)
    p.add_argument("--base-channels", type=int, default=d.base_channels, help="C (the paper: 16, 8, 4)")
    p.add_argument("--num-indices", type=int, default=d.num_indices, help="D, a multiple of 8")
    p.add_argument("--size", type=_size, default=d.size, metavar="WxH", help="equirect output, multiples of 8")
    p.add_argument("--image-scale", type=float, default=d.image_scale,
                   help="scale of the synthetic rig's images (0.5: 384x400 for the default rig)")
    p.add_argument("--rig", default=None, metavar="CONFIG", help="OmniMVS config.yaml of the rig to train for")
    p.add_argument("--data", default=None, metavar="DIR", help="OmniMVS-format dataset with ground truth")
    p.add_argument("--split", default=d.split, help="split of --data to train on ('none': every frame)")
    p.add_argument("--min-depth", type=float, default=None, help="metres (default: the rig's)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--scene-pool", type=int, default=None, help="cycle through N training scenes (1: overfit one)")
    p.add_argument("--val-scenes", type=int, default=d.val_scenes, help="held-out scenes (or test frames)")
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--ckpt-every", type=int, default=d.ckpt_every)
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--keep-checkpoints", action="store_true", help="keep checkpoint-<step>.pt files too")
    p.add_argument("--device", default=d.device, help="auto, cpu, cuda, cuda:1 ...")
    p.add_argument("--amp", choices=("none", "bf16"), default=d.amp)
    p.add_argument("--ops", choices=("fused", "reference"), default=d.ops)
    p.add_argument("--activation-checkpoint", action="store_true", help="recompute the 3D blocks in backward")
    p.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="continue a run (default: <out>/checkpoint.pt)")
    p.add_argument("--no-progress", action="store_true")
    return p


def config_from_args(args: argparse.Namespace, argv=None) -> TrainConfig:
    return TrainConfig(
        out=args.out, steps=args.steps, time_budget_s=args.time_budget, batch_size=args.batch_size, lr=args.lr,
        momentum=args.momentum, weight_decay=args.weight_decay, loss=args.loss, lambda_c=args.lambda_c,
        lambda_h=args.lambda_h, entropy_k=args.entropy_k, lambda_n=args.lambda_n, lambda_v=args.lambda_v,
        base_channels=args.base_channels, num_indices=args.num_indices, size=args.size,
        image_scale=args.image_scale, rig=args.rig, data=args.data,
        split=None if str(args.split).lower() == "none" else args.split, min_depth=args.min_depth, seed=args.seed,
        scene_pool=args.scene_pool, val_scenes=args.val_scenes, val_every=args.val_every,
        ckpt_every=args.ckpt_every, log_every=args.log_every, keep_checkpoints=args.keep_checkpoints,
        device=args.device, amp=args.amp, ops=args.ops, activation_checkpoint=args.activation_checkpoint,
        resume=args.resume, progress=not args.no_progress,
        extra={"command": "fastsweep train " + " ".join(argv)} if argv is not None else {})


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args, argv)
        res = train(cfg)
    except (FileNotFoundError, ValueError) as e:
        print(f"fastsweep train: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        summary = {k: res.get(k) for k in ("step", "model", "checkpoint", "last_val", "scenes_per_s",
                                           "peak_memory_mb", "train_time_s")}
        print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
