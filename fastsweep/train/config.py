"""What a training run depends on: :class:`TrainConfig`, checked in full before any work."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Optional

__all__ = ["TrainConfig", "LOSSES", "RUN_FIELDS", "INIT_FIELDS", "DEFAULTS", "flag", "show", "given_fields"]

LOSSES = ("conf", "ent", "conf+normal")

# fields of a run that a resumed run takes from its checkpoint (they define the run); the
# others (how long, how often, where, on what device) come from the new command
RUN_FIELDS = ("loss", "base_channels", "variant", "in_channels", "transfer", "num_indices", "size", "image_scale", "rig", "data", "split", "min_depth",
              "phi_max_deg", "seed", "scene_pool", "batch_size", "lr", "momentum", "weight_decay", "lambda_c",
              "lambda_h", "entropy_k", "lambda_n", "lambda_v", "val_scenes", "amp")

# fields of the network that ``init`` weights fix: a run from them takes theirs, and refuses a
# given value that differs (the weights would not fit, or would answer for other hypotheses)
INIT_FIELDS = ("variant", "base_channels", "num_indices", "in_channels", "transfer")

# the command-line flag of a field where it is not "--" + the name with dashes
_FLAGS = {"transfer": "--no-transfer", "time_budget_s": "--time-budget", "progress": "--no-progress",
          "phi_max_deg": "phi_max_deg"}  # no flag: the field's name


@dataclass
class TrainConfig:
    """Everything a training run depends on (``fastsweep train --help`` lists the same).

    Every field is checked when the config is made (a ``ValueError`` naming the field), so a bad
    value stops the run before it renders a scene or builds a network.
    """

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
    variant: str = "paper"  # or "omnimvs": OmniMVS itself (3x3x3 convolutions, ReLU; no normal head)
    in_channels: int = 1  # grey, as OmniMVS; 3: colour
    transfer: bool = True  # False: sweep straight at half resolution (a deviation from the paper)
    num_indices: int = 96
    size: tuple = (160, 640)  # (H, W) of the equirect output
    image_scale: float = 1.0  # synthetic rig's image scale (0.5: 400×384 images of the default rig)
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
    ckpt_every_s: Optional[float] = None  # also write checkpoint.pt when this much time passed since the last
    log_every: int = 10
    keep_checkpoints: bool = False  # also keep checkpoint-<step>.pt at every checkpoint
    device: str = "auto"
    amp: str = "none"  # or "bf16"
    ops: str = "fused"
    activation_checkpoint: bool = False
    resume: Optional[str] = None  # a checkpoint path, or "auto": <out>/checkpoint.pt
    init: Optional[str] = None  # weights to start from (fresh optimiser, step 0): see fastsweep.inference.read_weights
    progress: bool = True
    extra: dict = field(default_factory=dict)  # recorded in the checkpoints (e.g. the command line)
    # the fields the user set (the command line's flags); None: those that differ from their
    # default. resume and init refuse a given value that conflicts with the run or the weights
    given: Optional[tuple] = None

    def __post_init__(self):
        self.size = tuple(int(s) for s in self.size)
        if len(self.size) != 2 or min(self.size) < 1:
            raise ValueError(f"size: expected (H, W) of positive sizes, got {self.size}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: expected one of {LOSSES}, got {self.loss!r}")
        if self.amp not in ("none", "bf16"):
            raise ValueError(f"amp: expected 'none' or 'bf16', got {self.amp!r}")
        if self.variant not in ("paper", "omnimvs"):
            raise ValueError(f"variant: expected 'paper' or 'omnimvs', got {self.variant!r}")
        if self.variant == "omnimvs" and self.loss == "conf+normal":
            raise ValueError("loss: 'conf+normal' needs the normal head, which variant 'omnimvs' does not have "
                             "(use --loss conf or ent)")
        if self.in_channels not in (1, 3):
            raise ValueError(f"in_channels: expected 1 (grey) or 3 (colour), got {self.in_channels!r}")
        if self.ops not in ("fused", "reference"):
            raise ValueError(f"ops: expected 'fused' or 'reference', got {self.ops!r}")
        # steps >= 1: a run of no steps would only validate (minutes at the default sizes) and
        # save the initial weights
        at_least = {"batch_size": 1, "base_channels": 1, "num_indices": 2, "log_every": 1, "steps": 1,
                    "val_scenes": 0, "val_every": 0, "ckpt_every": 0}
        for name, lo in at_least.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
        if self.scene_pool is not None and (not isinstance(self.scene_pool, int) or self.scene_pool < 1):
            raise ValueError(f"scene_pool: expected an integer >= 1 (or None: fresh scenes), got {self.scene_pool!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < (1 << 29)):
            raise ValueError(f"seed: expected an integer in [0, 2**29), got {self.seed!r}")
        finite = {"lr": (0.0, False), "weight_decay": (0.0, True), "lambda_c": (0.0, True), "lambda_h": (0.0, True),
                  "lambda_n": (0.0, True), "lambda_v": (0.0, False), "entropy_k": (1.0, True),
                  "image_scale": (0.0, False), "phi_max_deg": (0.0, False)}
        for name, (lo, inclusive) in finite.items():
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < lo or (v == lo and not inclusive):
                raise ValueError(f"{name}: expected a finite number {'>=' if inclusive else '>'} {lo:g}, "
                                 f"got {getattr(self, name)!r}")
        if not (math.isfinite(float(self.momentum)) and 0.0 <= self.momentum < 1.0):
            raise ValueError(f"momentum: expected a number in [0, 1), got {self.momentum!r}")
        if self.phi_max_deg > 90.0:
            raise ValueError(f"phi_max_deg: expected at most 90 degrees, got {self.phi_max_deg!r}")
        if self.min_depth is not None and not (math.isfinite(float(self.min_depth)) and self.min_depth > 0):
            raise ValueError(f"min_depth: expected a positive number of metres, got {self.min_depth!r}")
        if self.ckpt_every_s is not None and not (float(self.ckpt_every_s) > 0):
            raise ValueError(f"ckpt_every_s: expected a positive number of seconds, got {self.ckpt_every_s!r}")
        if self.time_budget_s is not None and not (float(self.time_budget_s) > 0):
            raise ValueError(f"time_budget_s: expected a positive number of seconds, got {self.time_budget_s!r}")
        if self.data is not None and self.image_scale != 1.0:
            raise ValueError("image_scale: not supported with data (the dataset's images are used as they are)")
        if self.init is not None and self.resume is not None:
            raise ValueError("init: --init starts a new run from weights, --resume continues a run from its "
                             "checkpoint: give one of them")
        if self.given is not None:
            self.given = tuple(self.given)
            unknown = sorted(set(self.given) - set(DEFAULTS))
            if unknown:
                raise ValueError(f"given: {unknown} are not TrainConfig fields")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["size"] = list(self.size)
        return d


DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}


def given_fields(cfg: TrainConfig) -> set:
    """The fields the user set: ``cfg.given``, or, when None (a config made in Python), the
    fields whose value differs from their default."""
    if cfg.given is not None:
        return set(cfg.given)
    return {name for name, default in DEFAULTS.items() if getattr(cfg, name) != default}


def flag(name: str) -> str:
    """The ``fastsweep train`` flag of field ``name`` (``size`` -> ``--size``)."""
    return _FLAGS.get(name, "--" + name.replace("_", "-"))


def show(name: str, value) -> str:
    """A field's value as its flag takes it (``size`` as WxH)."""
    if name == "size" and value is not None:
        h, w = value
        return f"{w}x{h}"
    if isinstance(value, bool) or value is None:
        return f"{name}={value}"
    return str(value)
