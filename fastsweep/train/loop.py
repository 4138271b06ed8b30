"""The training loop (:func:`train`), with checkpoint/resume beside it.

The loop reads top to bottom in :meth:`Run.loop`: next batch, step, then the three things that
happen between steps — a log row every ``log_every`` steps, validation every ``val_every``, a
checkpoint every ``ckpt_every``. Everything else is set up in :meth:`Run.__init__` and closed in
:meth:`Run.finish`, which saves the weights before it measures anything. No checkpoint is written
before the loss of its steps and the weights themselves are found finite.

Where a run's state comes from: a fresh run (its seed), ``resume`` (a checkpoint of the run: the
same run goes on, in its own folder or an empty one, which receives its history), or ``init``
(weights of another run, a shipped model or OmniMVS's: a new run, step 0, fresh optimiser).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from typing import Callable, Optional

import torch

from ..checkpoint import load_checkpoint, load_learnt, nonfinite_learnt, save_checkpoint, unwrap
from ..evaluate import json_safe
from ..inference import read_weights
from ..pictures import training_plots
from .config import DEFAULTS, INIT_FIELDS, RUN_FIELDS, TrainConfig, flag, given_fields, show
from .distributed import Dist, setup_distributed, training_device
from .log import MetricsLog, Progress, Window
from .sources import build_network, training_rig, training_source, validation_batches
from .step import train_step
from .validation import describe, validate

__all__ = ["train", "RUN_FILES"]

# what a run writes into its folder: a fresh run refuses a folder that holds any of them
RUN_FILES = ("checkpoint.pt", "model.pt", "metrics.jsonl", "config.json")


# ---- checkpoint / resume --------------------------------------------------------------------------


def _run_files(folder: str) -> list:
    return [f for f in RUN_FILES if os.path.exists(os.path.join(folder, f))]


def _check_out(cfg: TrainConfig) -> None:
    """The output folder can be one: not a file, nor below one (before any work)."""
    where = os.path.abspath(cfg.out)
    while not os.path.exists(where):
        where = os.path.dirname(where)
    if not os.path.isdir(where):
        raise NotADirectoryError(f"out: {where} is a file, not a folder (choose another --out)")


def _resume(cfg: TrainConfig):
    """``(cfg with the run's fields from the checkpoint, checkpoint, path)``, or ``(cfg, None,
    None)`` for a fresh run, which must not land on an earlier run's files.

    A run resumes in its checkpoint's own folder, or in a folder that holds no run (its history
    is copied there by :class:`Run`); a folder holding another run is refused, naming both. The
    run's fields (:data:`RUN_FIELDS`) are the checkpoint's — one it does not record (a field
    newer than the checkpoint) had its default — and a field the command sets to another value
    is refused, naming the flag and both values."""
    out = os.path.abspath(cfg.out)
    if cfg.resume is None:
        existing = _run_files(out)
        if existing:
            raise FileExistsError(f"out: {out} already holds a training run ({', '.join(existing)}); "
                                  "pass --resume to continue it, or choose a new --out")
        return cfg, None, None
    path = os.path.join(cfg.out, "checkpoint.pt") if cfg.resume == "auto" else cfg.resume
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: checkpoint to resume from not found")
    source = os.path.dirname(os.path.abspath(path))
    existing = _run_files(out) if source != out else []
    if existing:
        raise FileExistsError(f"out: {out} already holds another training run ({', '.join(existing)}), not the run of "
                              f"--resume {path} (in {source}): resume it there (--out {source}) or into an empty folder")
    ckpt = load_checkpoint(path)
    saved = (ckpt.get("extra") or {}).get("train_config")
    if saved is None:
        raise ValueError(f"{path}: checkpoint has no train_config (not written by fastsweep train)")
    if ckpt.get("optimizer") is None:
        raise ValueError(f"{path}: no optimiser state (a model.pt, for eval and predict): resume from the run's "
                         "checkpoint.pt, or start a new run from scratch (or from its weights: --init)")
    given = given_fields(cfg)
    cfg = dataclasses.replace(cfg)
    conflicts = []
    for name in RUN_FIELDS:
        old = saved.get(name, DEFAULTS[name])  # a field newer than the checkpoint: the run had its default
        if name == "size":
            old = tuple(old)
        new = getattr(cfg, name)
        if name in given and new != old:
            conflicts.append(f"{flag(name)}: the run being resumed has {show(name, old)}, the command gives "
                             f"{show(name, new)}")
        setattr(cfg, name, old)
    if conflicts:
        raise ValueError("; ".join(conflicts) + f" (--resume {path} continues that run as it was: leave "
                         f"{'these flags' if len(conflicts) > 1 else 'the flag'} out, or start a new run)")
    cfg.__post_init__()
    return cfg, ckpt, path


def _init(cfg: TrainConfig):
    """``(cfg, weights)``: a run from ``cfg.init`` takes the network's shape from the weights
    (:func:`fastsweep.inference.read_weights`: a fastsweep checkpoint or model, a shipped model,
    OmniMVS's weights) — :data:`INIT_FIELDS` and the output size, latitudes and λ_v — where the
    command does not set them; a set :data:`INIT_FIELDS` value that differs is refused naming
    both. OmniMVS's weights do not fix D (their D is the official default, 192): the command
    may choose another. ``(cfg, None)`` without ``init``."""
    if cfg.init is None:
        return cfg, None
    weights = read_weights(cfg.init)
    model, kind = weights["model"], weights["weights"]["kind"]
    fixed = tuple(n for n in INIT_FIELDS if not (kind == "OmniMVS snapshot" and n == "num_indices"))
    given = given_fields(cfg)
    taken, conflicts = {}, []
    for name in INIT_FIELDS + ("size", "phi_max_deg", "lambda_v"):
        value = tuple(model[name]) if name == "size" else model[name]
        if name not in given:
            taken[name] = value
        elif name in fixed and value != getattr(cfg, name):
            conflicts.append(f"{flag(name)}: the --init weights ({cfg.init}, {kind}) have {show(name, value)}, "
                             f"the command gives {show(name, getattr(cfg, name))}")
    if conflicts:
        raise ValueError("; ".join(conflicts) + " (leave the flag out to take the weights' network)")
    try:
        cfg = dataclasses.replace(cfg, **taken)
    except ValueError as e:
        raise ValueError(f"--init {cfg.init} ({kind}, variant {model['variant']}): {e}") from None
    return cfg, weights

def _rng_state(device) -> dict:
    st = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def _restore(net, optimizer, ckpt: dict, device, path: str) -> int:
    load_learnt(net, ckpt["state_dict"], path, strict=True)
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
                 on_checkpoint: Optional[Callable[[str, int], None]] = None, resumed_from: Optional[str] = None,
                 init: Optional[dict] = None):
        self.cfg, self.dist, self.device = cfg, dist, device
        self.on_checkpoint = on_checkpoint
        self.main = dist.rank == 0
        self.progress = Progress(cfg.progress and self.main)
        if cfg.batch_size % dist.world:
            raise ValueError(f"batch_size: the global batch {cfg.batch_size} must divide over {dist.world} ranks")
        self.per_rank = cfg.batch_size // dist.world
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        self.rig = training_rig(cfg)
        if init is not None and len(init["rig"]["cameras"]) != len(self.rig):
            raise ValueError(f"--init: {cfg.init} was trained for {len(init['rig']['cameras'])} cameras, the run's rig "
                             f"has {len(self.rig)}")
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank
        self.net = build_network(cfg, self.rig).to(self.device)
        self.init_info = dict((ckpt.get("extra") or {}).get("init") or {}) if ckpt is not None else {}
        if init is not None:
            # what the weights learnt; the sweep is the run's rig's. A head the weights lack starts fresh
            fresh = load_learnt(self.net, init["state_dict"], f"--init {cfg.init}", fresh_ok=("normal_head.",))
            self.init_info = {**init["weights"], "step": init.get("step"),
                              "fresh": sorted({k.split(".")[0] for k in fresh})}
        if dist.active and self.device.type == "cuda":
            self.net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.net)
        self.optimizer = torch.optim.SGD(self.net.parameters(), lr=cfg.lr, momentum=cfg.momentum,
                                         weight_decay=cfg.weight_decay)
        self.step = _restore(self.net, self.optimizer, ckpt, self.device, resumed_from) if ckpt is not None else 0
        self.start_step = self.step
        self.model = self.net
        if dist.active:
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.net, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.model.train()
        self.say_what()
        self.source = training_source(cfg, self.rig, self.device, dist)
        t0 = time.time()
        if self.main and cfg.val_scenes > 0:
            self.progress.say(f"validation: loading up to {cfg.val_scenes} test frames of {cfg.data} ..." if cfg.data
                              else f"validation: rendering {cfg.val_scenes} held-out synthetic scenes ...")
        self.val_batches, self.val_what = (validation_batches(cfg, self.rig, self.device, max(self.per_rank, 1))
                                           if self.main else ([], ""))
        if self.val_batches:
            self.progress.say(f"validation: {self.val_what} ready ({time.time() - t0:.1f} s)")
        moved = resumed_from is not None and os.path.dirname(os.path.abspath(resumed_from)) != os.path.abspath(cfg.out)
        if self.main:
            os.makedirs(cfg.out, exist_ok=True)
            if moved:  # the run goes on here: its checkpoint first, so that this folder resumes too
                shutil.copyfile(resumed_from, os.path.join(cfg.out, "checkpoint.pt"))
            with open(os.path.join(cfg.out, "config.json"), "w") as fh:
                json.dump({"train_config": cfg.to_dict(), "model": unwrap(self.net).config,
                           "rig": self.rig.to_dict(), "world_size": dist.world, "validation": self.val_what,
                           "init": self.init_info or None}, fh, indent=1)
        history = os.path.join(os.path.dirname(os.path.abspath(resumed_from)), "metrics.jsonl") if moved else None
        self.log = MetricsLog(os.path.join(cfg.out, "metrics.jsonl"), None if ckpt is None else self.step, self.main,
                              source=history)
        self.last_val = dict((ckpt.get("extra") or {}).get("last_val") or {}) if ckpt is not None else {}
        self.window = Window((ckpt.get("extra") or {}).get("window") if ckpt is not None else None)
        self.checkpoint_path, self.checkpoint_step = None, None
        self.t_start = self.t_checkpoint = time.time()

    def say_what(self) -> None:
        """The run in two lines: the network and the rig; the steps and where they start from."""
        cfg, net = self.cfg, unwrap(self.net)
        H, W = net.size
        h, w = net.image_size
        params = sum(p.numel() for p in net.parameters())
        self.progress.say(f"fastsweep train: {net.variant} network C={net.base_channels}, D={net.num_indices}, output "
                          f"{W}x{H}{', normal head' if net.normals else ''} ({params / 1e3:.0f} k parameters); "
                          f"{len(self.rig)} cameras of {w}x{h}; device {self.device}"
                          + (f", {self.dist.world} ranks" if self.dist.active else ""))
        data = (f"OmniMVS-format data {cfg.data}" if cfg.data else
                f"a pool of {cfg.scene_pool} synthetic scenes" if cfg.scene_pool else "fresh synthetic scenes")
        start = (f"resumed at step {self.step}" if self.step else
                 f"from the weights of {cfg.init} ({self.init_info['kind']})"
                 + "".join(f", {name} initialised afresh" for name in self.init_info["fresh"])
                 if cfg.init else f"from scratch (seed {cfg.seed})")
        self.progress.say(f"steps {self.step + 1}-{cfg.steps} on {data}, batch {cfg.batch_size}, loss {cfg.loss}; "
                          f"{start}; writing to {cfg.out}")

    # -- the loop ------------------------------------------------------------------------------------
    def loop(self) -> None:
        cfg = self.cfg
        if self.step == 0 and cfg.val_every > 0:
            self.validate()
        self.progress.start(cfg.steps, self.step)
        # the bar's loss every step where reading it costs nothing (CPU); elsewhere at log rows,
        # as a per-step read would make the host wait for each step before queueing the next
        every_step = self.device.type == "cpu"
        while self.step < cfg.steps and not self.over_budget():
            t0 = time.time()
            batch = self.source.batch(self.step, self.per_rank)
            self.window.data_s += time.time() - t0
            parts = train_step(self.model, self.optimizer, batch, cfg, self.dist)
            self.step += 1
            self.window.add(parts, cfg.batch_size)
            t_side = time.time()
            shown = {"loss": float(parts["loss"])} if every_step and self.progress.enabled else {}
            if self.step % cfg.log_every == 0:
                row = self.flush()
                shown = {"loss": row["loss"], "scenes/s": row["scenes_per_s"], **shown}
            self.progress.step(shown)
            if cfg.val_every > 0 and self.step % cfg.val_every == 0:
                self.validate()
            if (cfg.ckpt_every > 0 and self.step % cfg.ckpt_every == 0) or self.checkpoint_due():
                self.save_checkpoint()
            self.window.t += time.time() - t_side  # throughput counts training steps, not validation
        self.progress.close()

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
    def kept(self) -> str:
        """What a run stopped now leaves behind, for its error message."""
        if self.checkpoint_step is not None:
            return f"the last checkpoint, step {self.checkpoint_step}, is kept"
        return "no checkpoint of this run was written" + (f" after the resumed step {self.start_step}"
                                                          if self.start_step else "")

    def flush(self) -> dict:
        row = self.window.row(self.step, self.optimizer.param_groups[0]["lr"], self.t_start, self.kept())
        self.window = Window()
        if self.main:
            self.log.write(row)
        return row

    def validate(self, final: bool = False) -> None:
        if not self.main or not self.val_batches:
            return
        t0 = time.time()
        self.progress.say(f"validating at step {self.step} on {self.val_what} ...")
        self.last_val = validate(self.model, self.val_batches, self.cfg.amp)
        self.log.write({"kind": "val", "step": self.step, **self.last_val, **({"final": True} if final else {})})
        self.progress.say(f"validation at step {self.step}: {describe(self.last_val)} ({time.time() - t0:.1f} s)")

    def extra(self, window_state: Optional[dict] = None) -> dict:
        return {"train_config": self.cfg.to_dict(), "rng": _rng_state(self.device), "world_size": self.dist.world,
                "last_val": self.last_val, "validation": self.val_what, "window": window_state or self.window.state(),
                "init": self.init_info or None, **self.cfg.extra}

    def check_finite(self) -> None:
        """Before weights are kept: the loss of the steps since the last log row (the rows check
        their own) and the weights after this step's update (which only the next step's loss
        would test) must be finite; ``FloatingPointError`` naming the step otherwise, so the
        last good checkpoint stays. Every rank decides alike (the losses are all-reduced, the
        weights equal)."""
        self.window.check(self.step, self.kept())
        bad = nonfinite_learnt(self.net)
        if bad is not None:
            raise FloatingPointError(f"weights: {bad} is not finite after step {self.step}'s update (its loss was "
                                     f"finite); {self.kept()}")

    def save_checkpoint(self, window_state: Optional[dict] = None) -> None:
        self.check_finite()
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
                                "validation": self.val_what, "init": self.init_info or None, **self.cfg.extra})

    # -- the end ----------------------------------------------------------------------------------
    def finish(self) -> dict:
        """The end of a run, in an order that loses no weights: the partial window's loss is read
        (a non-finite loss stops here, before its weights could replace the last checkpoint), the
        weights are saved (checkpoint.pt with the partial window, model.pt), then the end-of-run
        log row and validation are written and model.pt is saved again with the final measures.
        ``summary.json`` in the run folder holds the returned dict less the history."""
        partial = self.window.state() if self.window.n else None
        row = (self.window.row(self.step, self.optimizer.param_groups[0]["lr"], self.t_start, self.kept())
               if partial else None)
        result = {"step": self.step, "start_step": self.start_step, "out": self.cfg.out, "checkpoint": None,
                  "model": None, "validation": self.val_what, "init": self.init_info or None}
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
        result.update(last_val=self.last_val, last_train=trained[-1] if trained else {},
                      train_time_s=time.time() - self.t_start)
        if trained:
            result["scenes_per_s"] = sum(r["scenes_per_s"] for r in trained[-5:]) / len(trained[-5:])
        if self.device.type == "cuda":
            result["peak_memory_mb"] = torch.cuda.max_memory_allocated(self.device) / 2 ** 20
        if self.main:
            with open(os.path.join(self.cfg.out, "summary.json"), "w") as fh:
                json.dump(json_safe(result), fh, indent=1, allow_nan=False)
        result["history"] = self.log.rows
        return result


def train(config: TrainConfig, on_checkpoint: Optional[Callable[[str, int], None]] = None) -> dict:
    """Run (or resume, ``config.resume``, or start from weights, ``config.init``) training;
    returns ``{"step", "start_step", "out", "checkpoint", "model", "last_train", "last_val",
    "scenes_per_s", "peak_memory_mb", "history", "validation", "init", "train_time_s"}``
    (history: the logged rows; the rest is also the run folder's ``summary.json``).

    Refuses, before any work: an ``out`` that is a file; a fresh run into a folder that holds a
    run (:data:`RUN_FILES`); a resume into a folder that holds another run, from a file without
    optimiser state, or with a run field set to another value than the run's; ``init`` weights of
    another network; a bad config (``TrainConfig`` checks). ``on_checkpoint(path, step)`` is
    called on rank 0 after every checkpoint.pt is written (e.g. to copy it where a run that may
    be cut off keeps its files).
    """
    _check_out(config)
    for name in ("data", "rig"):  # the inputs first: their absence is the likelier mistake
        where = getattr(config, name)
        if where is not None and not os.path.exists(where):
            raise FileNotFoundError(f"{os.path.abspath(where)}: {'dataset folder' if name == 'data' else 'rig config'} "
                                    "not found")
    try:
        cfg, ckpt, path = _resume(config)
        refused = None
    except FileExistsError as e:  # decided with the other ranks below: none may start alone
        cfg, ckpt, path, refused = config, None, None, e
    cfg, init = _init(cfg)
    probe = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    dist = setup_distributed(torch.device(probe).type)
    try:
        device = training_device(cfg.device, dist)
        if dist.any(refused is not None, device):
            raise refused or FileExistsError(f"out: {os.path.abspath(cfg.out)} already holds a training run")
        run = Run(cfg, ckpt, dist, device, on_checkpoint, resumed_from=path, init=init)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        run.loop()
        return run.finish()
    finally:
        if dist.initialised_here:
            torch.distributed.destroy_process_group()
