"""``fastsweep train``: train :class:`fastsweep.nn.OmniMVSNet` with the paper's recipe
(:mod:`fastsweep.train` holds the loop; this is its command line)."""

from __future__ import annotations

import os

from .args import (ArgumentParser, device, given_options, nonnegative_float, nonnegative_int, output_folder,
                   positive_float, positive_int, run, seed, size_wh)

__all__ = ["build_parser", "config_from_args", "summary", "main"]

PROG = "fastsweep train"
LOSSES = ("conf", "ent", "conf+normal")  # fastsweep.train.LOSSES (not imported: --help needs no torch)
# the flags of TrainConfig fields whose flag is not "--" + the field's name (fastsweep.train.config.flag)
RENAMED = {"time_budget": "time_budget_s", "no_transfer": "transfer", "no_progress": "progress"}

EXAMPLES = """\
  # on a CPU: the shipped model's recipe (C=4, D=32, 256x64 output, 4 x 200x192 images; its 670 steps took
  # 106 min on one CPU thread). The defaults (C=8, D=96, 640x160) are the paper's, sized for a GPU
  OMP_NUM_THREADS=1 fastsweep train --out runs/c4 --base-channels 4 --num-indices 32 --size 256x64 \\
      --image-scale 0.25 --scene-pool 512 --steps 670 --val-every 100 --ckpt-every 50 --device cpu
  # on a GPU: the paper's network at C=8
  fastsweep train --out runs/c8 --steps 20000 --device cuda
  # continue a run that stopped
  fastsweep train --out runs/c8 --resume --steps 30000 --device cuda
  # the paper's second stage: fine-tune those weights on an OmniMVS-format dataset (fresh optimiser, step 0)
  fastsweep train --out runs/c8_sunny --init runs/c8/model.pt --data data/sunny --steps 5000 --device cuda
"""


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description="Train the paper's network (OmniMVS + confidence + normal head) on fresh synthetic scenes "
                    "or an OmniMVS-format dataset. Recipe: SGD lr 0.003 (momentum 0.9), batch 4, "
                    "lambda_v=0.5, lambda_c=1, lambda_n=1.",
        examples=EXAMPLES)
    p.add_argument("--out", default="runs/train", metavar="DIR",
                   help="output folder (checkpoints, metrics.jsonl, plots); a fresh run refuses one that holds a run")
    p.add_argument("--loss", choices=LOSSES, default="conf+normal",
                   help="the paper's guidance: L_conf, L_ent (OmniMVS), or L_conf + lambda_n L_normal")
    p.add_argument("--steps", type=positive_int, default=10000,
                   help="optimiser steps of the whole run (a resumed run counts from its start)")
    p.add_argument("--time-budget", type=positive_float, default=None, metavar="SECONDS",
                   help="stop after this much training time, then save and validate (default: none)")
    p.add_argument("--batch-size", type=positive_int, default=4, help="global batch, split over DDP ranks")
    p.add_argument("--lr", type=positive_float, default=0.003, help="SGD learning rate")
    p.add_argument("--momentum", type=nonnegative_float, default=0.9, help="SGD momentum in [0, 1) (the paper gives none)")
    p.add_argument("--weight-decay", type=nonnegative_float, default=0.0, help="SGD weight decay")
    p.add_argument("--lambda-c", type=nonnegative_float, default=1.0, help="weight of -log c_hat in L_conf")
    p.add_argument("--lambda-h", type=nonnegative_float, default=1.0, help="weight of the entropy term in L_ent")
    p.add_argument("--entropy-k", type=positive_float, default=10.0, help="k of L_ent's max(h_hat - log k, 0)")
    p.add_argument("--lambda-n", type=nonnegative_float, default=1.0, help="weight of L_normal")
    p.add_argument("--lambda-v", type=positive_float, default=0.5, help="lambda_v of the confidence sigma(lambda_v v_hat)")
    p.add_argument("--base-channels", type=positive_int, default=8, metavar="C", help="C (the paper: 16, 8, 4)")
    p.add_argument("--variant", choices=("paper", "omnimvs"), default="paper",
                   help="the paper's network (separable 3D convolutions, ELU, the normal head) or OmniMVS itself")
    p.add_argument("--in-channels", type=int, choices=(1, 3), default=1, help="1: grey images (OmniMVS), 3: colour")
    p.add_argument("--no-transfer", action="store_true",
                   help="sweep straight at half resolution instead of the full-resolution sweep + transfer conv "
                        "(4x fewer sweep samples; a deviation from the paper)")
    p.add_argument("--num-indices", type=positive_int, default=96, metavar="D", help="inverse-depth hypotheses D")
    p.add_argument("--size", type=size_wh, default="640x160", metavar="WxH", help="equirect output width x height")
    p.add_argument("--image-scale", type=positive_float, default=1.0,
                   help="scale of the synthetic rig's images (0.5: 400x384 for the default rig)")
    p.add_argument("--rig", default=None, metavar="CONFIG",
                   help="OmniMVS config.yaml of the rig to train for (default: the embedded rig)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="OmniMVS-format dataset with ground truth (default: fresh synthetic scenes)")
    p.add_argument("--split", default="train", help="split of --data to train on ('none': every frame)")
    p.add_argument("--min-depth", type=positive_float, default=None, metavar="M",
                   help="nearest sphere in metres (default: the rig's)")
    p.add_argument("--seed", type=seed, default=0, help="scene seeds and initial weights, 0 to 2**29 - 1")
    p.add_argument("--scene-pool", type=positive_int, default=None, metavar="N",
                   help="cycle through N training scenes (1: overfit one; default: a fresh scene every time)")
    p.add_argument("--val-scenes", type=nonnegative_int, default=8, help="held-out scenes (or test frames); 0: none")
    p.add_argument("--val-every", type=nonnegative_int, default=500, help="validate every N steps (0: at the end only)")
    p.add_argument("--ckpt-every", type=nonnegative_int, default=1000,
                   help="write checkpoint.pt every N steps (0: at the end only)")
    p.add_argument("--ckpt-every-s", type=positive_float, default=None, metavar="SECONDS",
                   help="also write checkpoint.pt every SECONDS of training (for runs that may be cut off; default: "
                        "by steps only)")
    p.add_argument("--log-every", type=positive_int, default=10, help="one metrics.jsonl row per N steps")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep checkpoint-<step>.pt files too")
    p.add_argument("--device", type=device, default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    p.add_argument("--amp", choices=("none", "bf16"), default="none", help="bfloat16 autocast")
    p.add_argument("--ops", choices=("fused", "reference"), default="fused",
                   help="the fastsweep kernels, or the pure-PyTorch references")
    p.add_argument("--activation-checkpoint", action="store_true", help="recompute the 3D blocks in backward")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                       help="continue a run from its checkpoint (bare --resume: <out>/checkpoint.pt), in its own "
                            "folder or an empty --out (which receives its history)")
    start.add_argument("--init", default=None, metavar="WEIGHTS",
                       help="start a new run (step 0, fresh optimiser) from weights: a fastsweep checkpoint or "
                            "model.pt, a shipped model's name, or OmniMVS's released weights (.pt/.pth); the network's "
                            "variant, C, D, input channels, transfer and size are the weights' unless given")
    p.add_argument("--no-progress", action="store_true", help="no progress bar and no phase lines on stderr")
    return p


def config_from_args(args, argv=None):
    """The run's ``TrainConfig``; with ``argv``, the fields its flags set are ``given`` (what
    ``--resume`` and ``--init`` hold against the run and the weights)."""
    from ..train import TrainConfig

    given = None
    if argv is not None:
        given = tuple(sorted(RENAMED.get(d, d) for d in given_options(build_parser(), argv)))
    return TrainConfig(
        out=args.out, steps=args.steps, time_budget_s=args.time_budget, batch_size=args.batch_size, lr=args.lr,
        momentum=args.momentum, weight_decay=args.weight_decay, loss=args.loss, lambda_c=args.lambda_c,
        lambda_h=args.lambda_h, entropy_k=args.entropy_k, lambda_n=args.lambda_n, lambda_v=args.lambda_v,
        base_channels=args.base_channels, variant=args.variant, in_channels=args.in_channels,
        transfer=not args.no_transfer, num_indices=args.num_indices, size=args.size,
        image_scale=args.image_scale, rig=args.rig, data=args.data,
        split=None if str(args.split).lower() == "none" else args.split, min_depth=args.min_depth, seed=args.seed,
        scene_pool=args.scene_pool, val_scenes=args.val_scenes, val_every=args.val_every,
        ckpt_every=args.ckpt_every, ckpt_every_s=args.ckpt_every_s, log_every=args.log_every,
        keep_checkpoints=args.keep_checkpoints,
        device=args.device, amp=args.amp, ops=args.ops, activation_checkpoint=args.activation_checkpoint,
        resume=args.resume, init=args.init, progress=not args.no_progress, given=given,
        extra={"command": "fastsweep train " + " ".join(argv)} if argv is not None else {})


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{seconds:.1f} s" if seconds < 60 else f"{s // 60}m{s % 60:02d}s" if s < 3600 else \
        f"{s // 3600}h{s % 3600 // 60:02d}m"


def summary(res: dict) -> str:
    """What a run did, in a few lines for a person (``summary.json`` in the run folder has it
    as JSON)."""
    from ..train.validation import describe

    first, last = res["start_step"] + 1, res["step"]
    steps = f"steps {first}-{last}" if last >= first else "no steps"
    speed = f", {res['scenes_per_s']:.2f} scenes/s" if res.get("scenes_per_s") else ""
    loss = res.get("last_train", {}).get("loss")
    lines = [f"{PROG}: {steps} in {_duration(res['train_time_s'])}{speed}"
             + (f"; loss {loss:.4f} at step {res['last_train']['step']}" if loss is not None else "")]
    if res.get("peak_memory_mb"):
        lines[0] += f"; peak GPU memory {res['peak_memory_mb']:.0f} MB"
    if res.get("last_val"):
        lines.append(f"  validation ({res['validation']}, step {last}): {describe(res['last_val'])}")
    out = os.path.join(res["out"], "")
    lines.append(f"  {out}: model.pt (for eval and predict), checkpoint.pt (--resume), metrics.jsonl, "
                 "summary.json, loss.png, val.png")
    lines.append(f"  next: fastsweep eval {res['model']}")
    return "\n".join(lines)


def train_command(args, argv) -> int:
    output_folder(args.out)  # before torch loads: the likeliest mistake costs no set-up
    from ..train import train

    res = train(config_from_args(args, argv))
    if int(os.environ.get("RANK", "0")) == 0:
        print(summary(res))
    return 0


def main(argv=None) -> int:
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    return run(PROG, train_command, args, argv)
