"""``fastsweep eval``: the paper's measures of a trained network on a test set, beside the
classical sweep on the same frames (:mod:`fastsweep.evaluate` does the measuring)."""

from __future__ import annotations

import os
import sys

from .args import ArgumentParser, CommandError, device, positive_float, positive_int, run

__all__ = ["build_parser", "main"]

PROG = "fastsweep eval"


def build_parser() -> ArgumentParser:
    ap = ArgumentParser(
        prog=PROG,
        description="The paper's measures of a trained network on a test set (MAE, RMS, >1/3/5 %; the AUC of "
                    "gamma, c_hat, p_hat, h_hat with OptAUC; normal angle errors), beside the classical sweep on "
                    "the same frames. Prints the tables and writes them as JSON.")
    ap.add_argument("checkpoint", nargs="?", default="omnimvs_c4_synthetic", metavar="CKPT",
                    help="a checkpoint of fastsweep train (model.pt / checkpoint.pt) or the name of a shipped "
                         "model (default: omnimvs_c4_synthetic)")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", help="an OmniMVS-format dataset with ground truth")
    src.add_argument("--synthetic", type=positive_int, metavar="N", default=None,
                     help="N held-out synthetic scenes rendered for the checkpoint's rig (the scenes training "
                          "validates on; default 8 when --data is not given)")
    ap.add_argument("--split", default=None,
                    help="split of --data: test, train, all, or a list file (default: test when the dataset has "
                         "one, else all frames)")
    ap.add_argument("--frames", type=positive_int, default=None, metavar="N",
                    help="evaluate only the first N frames (default: all)")
    ap.add_argument("--batch-size", type=positive_int, default=1, help="frames per network call")
    ap.add_argument("--device", type=device, default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    ap.add_argument("--ops", choices=("fused", "reference"), default=None,
                    help="override the checkpoint's op choice (default: the checkpoint's)")
    ap.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none", help="autocast the network")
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


def _check_out(path):
    if path is None:
        return
    if os.path.isdir(path):
        raise CommandError(f"--out: {path} is a folder; expected a file name such as {os.path.join(path, 'eval.json')}")
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise CommandError(f"--out: {folder} is not a folder")


def _data_source(args, net):
    """The network bound to the dataset's rig and its batches (frames loaded lazily)."""
    from .. import data
    from ..inference import bind_network, capture_scale, resize_frame

    def dataset(split):
        return data.OmniMVSDataset(args.data, size=net.size, num_indices=net.num_indices, split=split,
                                   min_depth=args.min_depth, require_gt=True, phi_max_deg=net.phi_max_deg)

    if not os.path.isdir(args.data):
        raise CommandError(f"--data: {args.data}: no such folder")
    if args.split is None:
        try:
            ds, what = dataset("test"), "test split"
        except FileNotFoundError as e:
            if "split=" not in str(e):
                raise  # a missing image or ground truth, not a missing split list
            ds, what = dataset(None), "all frames: no test split"
    else:
        split = None if args.split in ("all", "none", "None") else args.split
        ds, what = dataset(split), f"split {args.split}"
    scale = args.image_scale if args.image_scale is not None else capture_scale(net.rig, ds.rig)
    rig = ds.rig.scaled(scale)
    bound = bind_network(net, rig, min_depth=ds.min_depth)
    n = len(ds) if args.frames is None else min(args.frames, len(ds))

    def batches():
        for s in range(0, n, args.batch_size):
            items = [resize_frame(ds[i], rig, scale) for i in range(s, min(s + args.batch_size, n))]
            yield data.collate(items)

    return bound, rig, batches, n, f"{ds.root} ({what}, {n} frames, images x{scale:.3g})"


def _synthetic_source(args, net, dev):
    from .. import data

    n = args.synthetic if args.synthetic is not None else 8
    if args.frames is not None:
        n = min(n, args.frames)
    seeds = data.validation_seeds(n)

    def batches():
        for s in range(0, n, args.batch_size):
            yield data.synthetic_batch(net.rig, seeds[s:s + args.batch_size], net.size, net.num_indices,
                                       device=dev, min_depth=net.min_depth, phi_max_deg=net.phi_max_deg)

    return net, net.rig, batches, n, f"{n} held-out synthetic scenes (fastsweep.data.validation_seeds)"


def _progress(what: str, n: int, quiet: bool):
    def step(done):
        if not quiet:
            sys.stderr.write(f"\r{what}: {done}/{n} frames")
            sys.stderr.flush()
            if done >= n:
                sys.stderr.write("\n")
    return step


def evaluate_command(args) -> int:
    import json

    from ..checkpoint import load_model
    from ..evaluate import evaluate_classical, evaluate_network, format_table, json_safe
    from ..models import resolve_checkpoint
    from .args import resolve_device

    _check_out(args.out)
    dev = resolve_device(args.device)
    path = resolve_checkpoint(args.checkpoint)
    net, ckpt = load_model(path, map_location=dev, ops=args.ops)
    if args.data is not None:
        net, rig, batches, n, source = _data_source(args, net)
    else:
        net, rig, batches, n, source = _synthetic_source(args, net, dev)
    net = net.to(dev).eval()
    label = f"network C={net.base_channels}" + (" +normals" if net.normals else "")
    results = {label: evaluate_network(net, batches(), amp=args.amp, plane_fit=not args.no_plane_fit,
                                       progress=_progress(label, n, args.quiet))}
    if not args.no_classical:
        results["classical sweep"] = evaluate_classical(
            rig, batches(), net.size, net.num_indices, min_depth=net.min_depth, phi_max_deg=net.phi_max_deg,
            stride=args.classical_stride, device=dev, plane_fit=not args.no_plane_fit,
            progress=_progress("classical sweep", n, args.quiet))
    H, W = net.size
    print(f"{PROG}: {path} (step {ckpt.get('step')}) on {source}; output {W}x{H}, D={net.num_indices}, "
          f"device {dev}\n")
    print(format_table(results))
    if args.out:
        report = {"checkpoint": os.path.abspath(path), "step": ckpt.get("step"), "model": dict(net.config),
                  "source": source, "device": str(dev), "size": [H, W], "num_indices": net.num_indices,
                  "min_depth": net.min_depth, "tau": 1.0, "results": results}
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(json_safe(report), fh, indent=1, allow_nan=False)
        print(f"\nwrote {args.out}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(PROG, evaluate_command, args)
