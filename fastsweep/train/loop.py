"""The training loop (:func:`train`), with checkpoint/resume beside it.

The loop reads top to bottom in :meth:`Run.loop`: next batch, step, then the three things that
happen between steps — a log row every ``log_every`` steps, validation every ``val_every``, a
checkpoint every ``ckpt_every``. Everything else is set up in :meth:`Run.__init__` and closed in
:meth:`Run.finish`, which saves the weights before it measures anything.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Callable, Optional

import torch

from ..checkpoint import load_checkpoint, save_checkpoint, unwrap
from ..pictures import training_plots
from .config import RUN_FIELDS, TrainConfig
from .distributed import Dist, setup_distributed, training_device
from .log import MetricsLog, Progress, Window
from .sources import build_network, training_rig, training_source, validation_batches
from .step import train_step
from .validation import validate

__all__ = ["train", "RUN_FILES"]

# what a run writes into its folder: a fresh run refuses a folder that holds any of them
RUN_FILES = ("checkpoint.pt", "model.pt", "metrics.jsonl", "config.json")


# ---- checkpoint / resume --------------------------------------------------------------------------


def _resume(cfg: TrainConfig):
    """``(cfg with the run's fields from the checkpoint, checkpoint, path)``, or ``(cfg, None,
    None)`` for a fresh run, which must not land on an earlier run's files."""
    if cfg.resume is None:
        existing = [f for f in RUN_FILES if os.path.exists(os.path.join(cfg.out, f))]
        if existing:
            raise FileExistsError(f"out: {os.path.abspath(cfg.out)} already holds a training run ({', '.join(existing)}); "
                                  "pass --resume to continue it, or choose a new --out")
        return cfg, None, None
    path = os.path.join(cfg.out, "checkpoint.pt") if cfg.resume == "auto" else cfg.resume
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: checkpoint to resume from not found")
    ckpt = load_checkpoint(path)
    saved = (ckpt.get("extra") or {}).get("train_config")
    if saved is None:
        raise ValueError(f"{path}: checkpoint has no train_config (not written by fastsweep train)")
    if ckpt.get("optimizer") is None:
        raise ValueError(f"{path}: no optimiser state (a model.pt, for eval and predict): resume from the run's "
                         "checkpoint.pt, or start a new run from scratch")
    cfg = dataclasses.replace(cfg)
    for name in RUN_FIELDS:
        if name not in saved:  # a field newer than the checkpoint: the run had its default
            continue
        old, new = saved[name], getattr(cfg, name)
        if name == "size":
            old = tuple(old)
        if old != new and getattr(TrainConfig, name, None) != new:
            print(f"fastsweep train: --resume keeps the run's {name}={old!r} (not {new!r})", file=sys.stderr)
        setattr(cfg, name, old)
    cfg.__post_init__()
    return cfg, ckpt, path


def _rng_state(device) -> dict:
    st = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def _restore(net, optimizer, ckpt: dict, device) -> int:
    unwrap(net).load_state_dict(ckpt["state_dict"])
    optimizer.load_state_dict(ckpt["optimizer"])
    rng = (ckpt.get("extra") or {}).get("rng") or {}
    if "torch" in rng:
        torch.set_rng_state(rng["torch"])
    if "cuda" in rng and device.type == "cuda":
        torch.cuda.set_rng_state(rng["cuda"], device)
    return int(ckpt["step"])


# ---- the run ----------------------------------------------------------------------------------------


class Run:
    """One training run's state: device, network, optimiser, data, log."""

    def __init__(self, cfg: TrainConfig, ckpt: Optional[dict], dist: Dist, device: torch.device,
                 on_checkpoint: Optional[Callable[[str, int], None]] = None):
        self.cfg, self.dist, self.device = cfg, dist, device
        self.on_checkpoint = on_checkpoint
        self.main = dist.rank == 0
        if cfg.batch_size % dist.world:
            raise ValueError(f"batch_size: the global batch {cfg.batch_size} must divide over {dist.world} ranks")
        self.per_rank = cfg.batch_size // dist.world
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        self.rig = training_rig(cfg)
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank
        self.net = build_network(cfg, self.rig).to(self.device)
        if dist.active and self.device.type == "cuda":
            self.net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.net)
        self.optimizer = torch.optim.SGD(self.net.parameters(), lr=cfg.lr, momentum=cfg.momentum,
                                         weight_decay=cfg.weight_decay)
        self.step = _restore(self.net, self.optimizer, ckpt, self.device) if ckpt is not None else 0
        self.model = self.net
        if dist.active:
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.net, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.model.train()
        self.source = training_source(cfg, self.rig, self.device, dist)
        self.val_batches, self.val_what = (validation_batches(cfg, self.rig, self.device, max(self.per_rank, 1))
                                           if self.main else ([], ""))
        if self.main:
            os.makedirs(cfg.out, exist_ok=True)
            with open(os.path.join(cfg.out, "config.json"), "w") as fh:
                json.dump({"train_config": cfg.to_dict(), "model": unwrap(self.net).config,
                           "rig": self.rig.to_dict(), "world_size": dist.world, "validation": self.val_what},
                          fh, indent=1)
        self.log = MetricsLog(os.path.join(cfg.out, "metrics.jsonl"), None if ckpt is None else self.step, self.main)
        self.last_val = dict((ckpt.get("extra") or {}).get("last_val") or {}) if ckpt is not None else {}
        self.window = Window((ckpt.get("extra") or {}).get("window") if ckpt is not None else None)
        self.checkpoint_path, self.checkpoint_step = None, None
        self.t_start = self.t_checkpoint = time.time()

    # -- the loop ------------------------------------------------------------------------------------
    def loop(self) -> None:
        cfg = self.cfg
        if self.step == 0 and cfg.steps > 0 and cfg.val_every > 0:
            self.validate()
        bar = Progress(cfg.steps, self.step, cfg.progress and self.main)
        while self.step < cfg.steps and not self.over_budget():
            t0 = time.time()
            batch = self.source.batch(self.step, self.per_rank)
            self.window.data_s += time.time() - t0
            parts = train_step(self.model, self.optimizer, batch, cfg, self.dist)
            self.step += 1
            self.window.add(parts, cfg.batch_size)
            t_side = time.time()
            if self.step % cfg.log_every == 0:
                n, row = self.window.n, self.flush()
                bar.update(n, {"loss": f"{row['loss']:.4f}", "scenes/s": f"{row['scenes_per_s']:.2f}"})
            if cfg.val_every > 0 and self.step % cfg.val_every == 0:
                self.validate()
            if (cfg.ckpt_every > 0 and self.step % cfg.ckpt_every == 0) or self.checkpoint_due():
                self.save_checkpoint()
            self.window.t += time.time() - t_side  # throughput counts training steps, not validation
        bar.close()

    def over_budget(self) -> bool:
        if self.cfg.time_budget_s is None:
            return False
        # multi-rank runs agree at log steps only (a collective per step costs a sync)
        if self.dist.active and self.step % self.cfg.log_every:
            return False
        return self.dist.any(time.time() - self.t_start >= self.cfg.time_budget_s, self.device)

    def checkpoint_due(self) -> bool:
        """A time-based checkpoint (``ckpt_every_s``), decided at log steps so that every rank
        agrees and the partial window is empty (a resumed log then needs no carried window)."""
        if self.cfg.ckpt_every_s is None or self.step % self.cfg.log_every:
            return False
        return self.dist.any(time.time() - self.t_checkpoint >= self.cfg.ckpt_every_s, self.device)

    # -- between steps ----------------------------------------------------------------------------
    def flush(self) -> dict:
        row = self.window.row(self.step, self.optimizer.param_groups[0]["lr"], self.t_start)
        self.window = Window()
        if self.main:
            self.log.write(row)
        return row

    def validate(self, final: bool = False) -> None:
        if not self.main or not self.val_batches:
            return
        self.last_val = validate(self.model, self.val_batches, self.cfg.amp)
        self.log.write({"kind": "val", "step": self.step, **self.last_val, **({"final": True} if final else {})})

    def extra(self, window_state: Optional[dict] = None) -> dict:
        return {"train_config": self.cfg.to_dict(), "rng": _rng_state(self.device), "world_size": self.dist.world,
                "last_val": self.last_val, "validation": self.val_what, "window": window_state or self.window.state(),
                **self.cfg.extra}

    def save_checkpoint(self, window_state: Optional[dict] = None) -> None:
        if not self.main:
            return
        extra = self.extra(window_state)
        path = os.path.join(self.cfg.out, "checkpoint.pt")
        self.checkpoint_path = save_checkpoint(path, self.net, self.optimizer, self.step, extra)
        self.checkpoint_step, self.t_checkpoint = self.step, time.time()
        if self.cfg.keep_checkpoints:
            save_checkpoint(os.path.join(self.cfg.out, f"checkpoint-{self.step:07d}.pt"), self.net, self.optimizer,
                            self.step, extra)
        training_plots(self.cfg.out, self.log.rows)
        if self.on_checkpoint is not None:
            self.on_checkpoint(self.checkpoint_path, self.step)

    def save_model(self) -> str:
        return save_checkpoint(os.path.join(self.cfg.out, "model.pt"), self.net, None, self.step,
                               {"train_config": self.cfg.to_dict(), "last_val": self.last_val,
                                "validation": self.val_what, **self.cfg.extra})

    # -- the end ----------------------------------------------------------------------------------
    def finish(self) -> dict:
        """The end of a run, in an order that loses no weights: the partial window's loss is read
        (a non-finite loss stops here, before its weights could replace the last checkpoint), the
        weights are saved (checkpoint.pt with the partial window, model.pt), then the end-of-run
        log row and validation are written and model.pt is saved again with the final measures."""
        partial = self.window.state() if self.window.n else None
        row = self.window.row(self.step, self.optimizer.param_groups[0]["lr"], self.t_start) if partial else None
        result = {"step": self.step, "out": self.cfg.out, "checkpoint": None, "model": None,
                  "validation": self.val_what}
        if self.main:
            if self.checkpoint_step != self.step:
                self.save_checkpoint(partial)
            result["checkpoint"], result["model"] = self.checkpoint_path, self.save_model()
            # rows only the end of a run writes: a resumed run drops them (MetricsLog)
            if row is not None:
                self.log.write({**row, "final": True})
            last = self.log.last("val")
            if last is None or last.get("step") != self.step:
                self.validate(final=True)
            self.save_model()
            training_plots(self.cfg.out, self.log.rows)
        trained = [r for r in self.log.rows if r.get("kind") == "train"]
        result.update(last_val=self.last_val, last_train=trained[-1] if trained else {}, history=self.log.rows,
                      train_time_s=time.time() - self.t_start)
        if trained:
            result["scenes_per_s"] = sum(r["scenes_per_s"] for r in trained[-5:]) / len(trained[-5:])
        if self.device.type == "cuda":
            result["peak_memory_mb"] = torch.cuda.max_memory_allocated(self.device) / 2 ** 20
        return result


def train(config: TrainConfig, on_checkpoint: Optional[Callable[[str, int], None]] = None) -> dict:
    """Run (or resume, ``config.resume``) training; returns ``{"step", "out", "checkpoint",
    "model", "last_train", "last_val", "scenes_per_s", "peak_memory_mb", "history",
    "validation", "train_time_s"}`` (history: the logged rows).

    Refuses, before any work: a fresh run into a folder that holds a run (:data:`RUN_FILES`), a
    resume from a file without optimiser state, a bad config (``TrainConfig`` checks).
    ``on_checkpoint(path, step)`` is called on rank 0 after every checkpoint.pt is written (e.g.
    to copy it where a run that may be cut off keeps its files).
    """
    for name in ("data", "rig"):  # the inputs first: their absence is the likelier mistake
        where = getattr(config, name)
        if where is not None and not os.path.exists(where):
            raise FileNotFoundError(f"{os.path.abspath(where)}: {'dataset folder' if name == 'data' else 'rig config'} "
                                    "not found")
    try:
        cfg, ckpt, _ = _resume(config)
        refused = None
    except FileExistsError as e:  # decided with the other ranks below: none may start alone
        cfg, ckpt, refused = config, None, e
    probe = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    dist = setup_distributed(torch.device(probe).type)
    try:
        device = training_device(cfg.device, dist)
        if dist.any(refused is not None, device):
            raise refused or FileExistsError(f"out: {os.path.abspath(cfg.out)} already holds a training run")
        run = Run(cfg, ckpt, dist, device, on_checkpoint)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        run.loop()
        return run.finish()
    finally:
        if dist.initialised_here:
            torch.distributed.destroy_process_group()
