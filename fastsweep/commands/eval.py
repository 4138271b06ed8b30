"""``fastsweep eval``: the paper's measures of a trained network on test sets, under the paper's
evaluation protocol (:mod:`fastsweep.protocol`), beside the classical sweep on the same frames
(:mod:`fastsweep.evaluate` does the measuring): one dataset, several with the frame-weighted
Overall in the paper's layout, or held-out synthetic scenes; ``--compare paper`` prints the
paper's own numbers beside."""

from __future__ import annotations

import os
import sys

from .args import ArgumentParser, CommandError, add_network_options, positive_float, positive_int, run

__all__ = ["build_parser", "main"]

PROG = "fastsweep eval"
LOSS_CHOICES = ("ent", "conf", "conf+normal")


def build_parser() -> ArgumentParser:
    ap = ArgumentParser(
        prog=PROG,
        description="The paper's measures of a trained network on test sets (MAE, RMS, >1/3/5 %; the AUC of "
                    "gamma, c_hat, p_hat, h_hat with OptAUC; normal angle errors) under the paper's evaluation "
                    "protocol, beside the classical sweep on the same frames. Several --data give one row per "
                    "dataset and the frame-weighted Overall in the paper's layout (Tables I-II). Prints the tables "
                    "and writes them, with every frame's row, as JSON.")
    ap.add_argument("checkpoint", nargs="?", default="omnimvs_c4_synthetic", metavar="CKPT",
                    help="a checkpoint of fastsweep train (model.pt / checkpoint.pt) or the name of a shipped "
                         "model (default: omnimvs_c4_synthetic)")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", action="append", default=None,
                     help="an OmniMVS-format dataset with ground truth; repeat for several (one row each, and the "
                          "frame-weighted Overall)")
    src.add_argument("--synthetic", type=positive_int, metavar="N", default=None,
                     help="N held-out synthetic scenes rendered for the checkpoint's rig (the scenes training "
                          "validates on; default 8 when --data is not given)")
    ap.add_argument("--protocol", choices=("omnimvs", "fastsweep"), default="omnimvs",
                    help="omnimvs: the paper's and OmniMVS's (GT index in [0, D], sky and infinite holes out, "
                         "RMS = sqrt(mean MSE)); fastsweep: the rule fastsweep used before (sky counts as index 0, "
                         "index up to D-1, RMS = mean of the frames' RMS)")
    ap.add_argument("--split", default=None,
                    help="split of --data: test, train, all, or a list file (default: test when the dataset has "
                         "one, else all frames)")
    ap.add_argument("--paper-frames", action="store_true",
                    help="the paper's frames instead of the test split: the first 300 of sunny, cloudy, sunset and "
                         "the first 500 of omnihouse (by dataset folder name)")
    ap.add_argument("--frames", type=positive_int, default=None, metavar="N",
                    help="evaluate only the first N frames of the selection (default: all)")
    ap.add_argument("--compare", choices=("paper",), default=None,
                    help="print the paper's own numbers for the same configuration (C, training loss, fine-tuned "
                         "or not) beside the measured ones")
    ap.add_argument("--compare-loss", choices=LOSS_CHOICES, default=None,
                    help="--compare: the training loss of the paper's row (default: the checkpoint's)")
    ap.add_argument("--fine-tuned", action="store_true",
                    help="--compare: the paper's fine-tuned networks (Table I; Table II has none)")
    ap.add_argument("--batch-size", type=positive_int, default=1, help="frames per network call")
    add_network_options(ap)
    ap.add_argument("--min-depth", type=positive_float, default=None, metavar="M",
                    help="--data: the sweep's nearest depth in metres (default: the dataset's "
                         "omnimvs_sweep_min_depth)")
    ap.add_argument("--image-scale", type=positive_float, default=None,
                    help="--data: resize the dataset's images by this factor (default: to the checkpoint rig's "
                         "image height)")
    ap.add_argument("--no-classical", action="store_true", help="skip the classical sweep")
    ap.add_argument("--classical-stride", type=positive_int, default=None,
                    help="feature stride of the classical sweep (default: by image height)")
    ap.add_argument("--no-plane-fit", action="store_true", help="skip the plane-fit normals")
    ap.add_argument("--out", metavar="FILE.json", default=None, help="write the results here as JSON")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return ap


def _check_args(args):
    """Every mistake in the arguments alone, before a model is loaded."""
    if args.out is not None:
        if os.path.isdir(args.out):
            raise CommandError(f"--out: {args.out} is a folder; expected a file name such as "
                               f"{os.path.join(args.out, 'eval.json')}")
        folder = os.path.dirname(os.path.abspath(args.out))
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise CommandError(f"--out: {folder} is not a folder")
    if args.data is None:
        for flag, given in (("--paper-frames", args.paper_frames), ("--split", args.split is not None),
                            ("--compare paper", args.compare is not None)):
            if given:
                raise CommandError(f"{flag}: needs --data (an OmniMVS-format dataset with ground truth)")
        return
    if args.paper_frames and args.split is not None:
        raise CommandError("--paper-frames: the paper's frames replace the split; give --split or --paper-frames")
    if (args.compare_loss or args.fine_tuned) and args.compare is None:
        raise CommandError("--compare-loss / --fine-tuned: only with --compare paper")
    for root in args.data:
        if not os.path.isdir(root):
            raise CommandError(f"--data: {root}: no such folder")
        if args.paper_frames:
            from ..protocol import paper_frames  # imports torch: only when there is a name to look up

            try:
                paper_frames(os.path.basename(os.path.normpath(root)))
            except ValueError as e:
                raise CommandError(f"--paper-frames: {root}: {str(e).removeprefix('name: ')}") from None


def _names(roots) -> list:
    """Dataset names as the tables show them: the folder names (the paths where two share one)."""
    base = [os.path.basename(os.path.normpath(r)) for r in roots]
    return [b if base.count(b) == 1 else os.path.normpath(r) for b, r in zip(base, roots)]


def _data_source(args, net, root, protocol):
    """The network bound to the dataset's rig and its batches (frames loaded lazily)."""
    from .. import data
    from ..inference import bind_network, capture_scale, resize_frame
    from ..protocol import paper_frames

    def dataset(split, what):
        try:
            return data.OmniMVSDataset(root, size=net.size, num_indices=net.num_indices, split=split,
                                       min_depth=args.min_depth, require_gt=True, phi_max_deg=net.phi_max_deg,
                                       protocol=protocol, max_frames=args.frames)
        except FileNotFoundError as e:
            if "split=" in str(e):
                raise
            raise CommandError(f"--data {root} ({what}): {e}") from None

    name = os.path.basename(os.path.normpath(root))
    if args.paper_frames:
        frames = paper_frames(name)
        ds, what = dataset(frames, f"the paper's frames 1-{len(frames)}"), f"the paper's frames 1-{len(frames)}"
    elif args.split is None:
        try:
            ds, what = dataset("test", "test split"), "test split"
        except FileNotFoundError:  # no test list and not a public dataset: every frame
            ds, what = dataset(None, "all frames"), "all frames: no test split"
    else:
        split = None if args.split in ("all", "none", "None") else args.split
        try:
            ds, what = dataset(split, f"split {args.split}"), f"split {args.split}"
        except FileNotFoundError as e:
            raise CommandError(f"--split: {e}") from None
    scale = args.image_scale if args.image_scale is not None else capture_scale(net.rig, ds.rig)
    rig = ds.rig.scaled(scale)
    bound = bind_network(net, rig, min_depth=ds.min_depth)
    n = len(ds)

    def batches():
        for s in range(0, n, args.batch_size):
            items = [resize_frame(ds[i], rig, scale) for i in range(s, min(s + args.batch_size, n))]
            yield data.collate(items)

    return {"net": bound, "rig": rig, "batches": batches, "n": n, "min_depth": ds.min_depth,
            "source": f"{ds.root} ({what}, {n} frames, images x{scale:.3g})"}


def _synthetic_source(args, net, dev):
    """The held-out scenes, rendered once (a phase with its own bar) for every method."""
    from .. import data

    n = args.synthetic if args.synthetic is not None else 8
    if args.frames is not None:
        n = min(n, args.frames)
    seeds = data.validation_seeds(n)
    rendered, done = [], _progress(f"rendering {n} held-out scenes", n, args.quiet, unit="scene")
    for s in range(0, n, args.batch_size):
        # rendered on the device, kept in host memory (~30 MB a scene at the default rig's full
        # images: a GPU would hold every scene at once), moved back a batch at a time
        rendered.append(data.to_device(data.synthetic_batch(
            net.rig, seeds[s:s + args.batch_size], net.size, net.num_indices, device=dev, min_depth=net.min_depth,
            phi_max_deg=net.phi_max_deg), "cpu"))
        done(min(s + args.batch_size, n))
    return {"net": net, "rig": net.rig, "batches": lambda: (data.to_device(b, dev) for b in rendered), "n": n,
            "min_depth": net.min_depth, "source": f"{n} held-out synthetic scenes (fastsweep.data.validation_seeds)"}


def _progress(what: str, n: int, quiet: bool, unit: str = "frame"):
    """``done -> None`` moving a bar on stderr (rate and time left, tqdm) over ``n`` items,
    closed at ``n``; silent with ``--quiet``. The bar starts when this is called."""
    from tqdm import tqdm

    bar = tqdm(total=n, desc=what, unit=unit, dynamic_ncols=True, disable=quiet, file=sys.stderr)

    def step(done):
        bar.update(done - bar.n)
        if done >= n:
            bar.close()
    return step


def _paper_config(args, net, ckpt):
    """``(C, loss, fine-tuned)`` of the paper's rows to compare with."""
    loss = args.compare_loss or ((ckpt.get("extra") or {}).get("train_config") or {}).get("loss")
    if loss is None:
        raise CommandError("--compare paper: the checkpoint records no training loss; give --compare-loss "
                           f"({', '.join(LOSS_CHOICES)})")
    return net.base_channels, loss, bool(args.fine_tuned)


def evaluate_command(args) -> int:
    import json

    from ..models import resolve_checkpoint  # no torch: the argument checks answer at once

    _check_args(args)
    path = resolve_checkpoint(args.checkpoint)

    from ..inference import load_network
    from ..evaluate import (evaluate_classical, evaluate_network, format_paper_tables, format_table, json_safe,
                            overall, paper_rows)
    from ..protocol import PROTOCOLS
    from .args import resolve_device

    protocol = PROTOCOLS[args.protocol].with_frames("paper" if args.paper_frames else "test")
    dev = resolve_device(args.device)
    net, ckpt = load_network(path, map_location=dev, ops=args.ops)
    config = _paper_config(args, net, ckpt) if args.compare else None
    # every dataset's files are checked before any frame is evaluated
    if args.data is not None:
        names = _names(args.data)
        sources = {name: _data_source(args, net, root, protocol) for name, root in zip(names, args.data)}
    else:
        sources = {"synthetic": _synthetic_source(args, net, dev)}
    label = f"network C={net.base_channels}" + (" +normals" if net.normals else "")
    per_dataset = {}
    for name, src in sources.items():
        bound = src["net"].to(dev).eval()
        tag = f"{label} on {name}" if len(sources) > 1 else label
        res = {label: evaluate_network(bound, src["batches"](), amp=args.amp, plane_fit=not args.no_plane_fit,
                                       protocol=protocol, progress=_progress(tag, src["n"], args.quiet))}
        if not args.no_classical:
            tag = f"classical sweep on {name}" if len(sources) > 1 else "classical sweep"
            res["classical sweep"] = evaluate_classical(
                src["rig"], src["batches"](), net.size, net.num_indices, min_depth=src["min_depth"],
                phi_max_deg=net.phi_max_deg, stride=args.classical_stride, device=dev,
                plane_fit=not args.no_plane_fit, protocol=protocol, progress=_progress(tag, src["n"], args.quiet))
        per_dataset[name] = res
    totals = {m: overall({d: res[m] for d, res in per_dataset.items()}) for m in per_dataset[next(iter(per_dataset))]}
    paper = paper_rows(*config) if config else None

    H, W = net.size
    head = (f"{PROG}: {path} (step {ckpt.get('step')}); output {W}x{H}, D={net.num_indices}, device {dev}; "
            f"protocol {protocol.name}")
    if len(sources) == 1:
        print(f"{PROG}: {path} (step {ckpt.get('step')}) on {next(iter(sources.values()))['source']}; output "
              f"{W}x{H}, D={net.num_indices}, device {dev}; protocol {protocol.name}\n")
    else:
        print(head)
        for name, src in sources.items():
            print(f"  {name}: {src['source']}")
        print()
    for name, res in per_dataset.items():
        if len(sources) > 1:
            print(f"== {name}")
        print(format_table(res))
        print()
    if len(sources) > 1 or paper is not None:
        if paper is not None:
            C, loss, tuned = config
            print(f"the paper's numbers for C={C}, loss {loss}, {'fine-tuned' if tuned else 'not fine-tuned'} "
                  f"(fastsweep/paper_tables.json; the paper: D=96, 640x160, its frames of each dataset)\n")
        print(format_paper_tables(per_dataset, totals, paper))
    if args.out:
        report = {"checkpoint": os.path.abspath(path), "step": ckpt.get("step"), "model": dict(net.config),
                  "device": str(dev), "size": [H, W], "num_indices": net.num_indices, "min_depth": net.min_depth,
                  "tau": 1.0, "protocol": protocol.to_dict(),
                  "datasets": {name: {"source": src["source"], "results": per_dataset[name]}
                               for name, src in sources.items()},
                  "overall": totals}
        if len(sources) == 1:  # the layout of one source, as before
            only = next(iter(sources))
            report.update(source=sources[only]["source"], results=per_dataset[only])
        if paper is not None:
            report["paper"] = {"config": dict(zip(("C", "loss", "fine_tuned"), config)), **paper}
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(json_safe(report), fh, indent=1, allow_nan=False)
        print(f"\nwrote {args.out}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(PROG, evaluate_command, args)
