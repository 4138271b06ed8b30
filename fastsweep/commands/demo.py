"""``fastsweep demo``: the classical (training-free) omnidirectional plane sweep
(:mod:`fastsweep.classical`) on the embedded synthetic scene or an OmniMVS-format capture, with the
paper's measures against the exact ground truth and PNGs to look at; ``--model`` runs a trained
network instead (:mod:`fastsweep.inference`), with the same pictures and measures."""

from __future__ import annotations

import os
import sys
import time

from .args import (ArgumentParser, CommandError, capture_folder, device, output_folder, pick_frames, positive_float,
                   positive_int, run, seed, size_wh)

__all__ = ["build_parser", "main"]

PROG = "fastsweep demo"
# --help's text: the module docstring's first paragraph without its Sphinx roles
DESCRIPTION = ("The classical (training-free) omnidirectional plane sweep on the embedded synthetic scene or an "
               "OmniMVS-format capture (--data), with the paper's measures against the exact ground truth and PNGs "
               "to look at; --model runs a trained network instead, with the same pictures and measures.")


class Progress:
    """A one-line progress bar on stderr for the slow steps."""

    def __init__(self, total: int, quiet: bool = False):
        self.total, self.done, self.quiet, self.t0 = total, 0, quiet, time.time()

    def step(self, what: str):
        self.done += 1
        if self.quiet:
            return
        n = 24
        k = int(n * self.done / self.total)
        sys.stderr.write(f"\r[{'#' * k}{'.' * (n - k)}] {self.done}/{self.total} {what:<34s} "
                         f"{time.time() - self.t0:5.1f}s")
        if self.done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def build_parser() -> ArgumentParser:
    ap = ArgumentParser(prog=PROG, description=DESCRIPTION)
    ap.add_argument("--data", metavar="DIR", help="an OmniMVS-format capture (folder with config.yaml and images)")
    ap.add_argument("--frame", type=int, default=None, help="frame number of --data (default: the capture's first)")
    ap.add_argument("--size", type=size_wh, default="320x80", metavar="WxH",
                    help="output panorama width x height (the paper: 640x160)")
    ap.add_argument("--num-indices", type=positive_int, default=64, metavar="D",
                    help="inverse-depth hypotheses (at least 2)")
    ap.add_argument("--scale", type=positive_float, default=0.5,
                    help="image scale of the synthetic rig (1: 800x768 images)")
    ap.add_argument("--seed", type=seed, default=0, help="synthetic scene seed, 0 to 2**29 - 1")
    ap.add_argument("--device", type=device, default="cpu", help="cpu, cuda, cuda:N or auto")
    ap.add_argument("--out", default="demo_out", metavar="DIR", help="folder for the PNGs")
    ap.add_argument("--model", nargs="?", const="omnimvs_c4_synthetic", default=None, metavar="CKPT",
                    help="run a trained network instead of the classical sweep: a checkpoint of fastsweep train or "
                         "a shipped model's name (bare --model: omnimvs_c4_synthetic). Its output size and D replace "
                         "--size/--num-indices; synthetic scenes are rendered for its rig (--scale is unused)")
    ap.add_argument("--image-scale", type=positive_float, default=None,
                    help="--model with --data: resize the capture's images (default: to the model rig's image height)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def _print_measures(res: dict, gt, D: int) -> None:
    from .. import metrics
    from ..evaluate import frame_measures

    if gt is None:
        c = res["out"].confidence
        print(f"\nconfidence: mean {float(c.mean()):.3f}, min {float(c.min()):.3f}, max {float(c.max()):.3f}")
        return
    out = res["out"]
    m = frame_measures(out.index[0].cpu(), out.confidence[0].cpu(), out.entropy[0].cpu(),
                       out.prob_at_index[0].cpu(), gt["index"], gt["valid"], D)
    print("\nindex error (% of the index range, valid pixels)")
    print("  MAE {mae:.2f}   RMS {rms:.2f}   >1 {over1:.1f}%   >3 {over3:.1f}%   >5 {over5:.1f}%".format(**m))
    print("\nAUC of each confidence map (lower is better; tau = 1)")
    for label, key in (("c_hat (ours)", "auc_c"), ("gamma_1,1e-6", "auc_gamma_1e-6"), ("gamma_1,1e-3", "auc_gamma_1e-3"),
                       ("p_hat", "auc_p"), ("-h_hat (entropy)", "auc_h"), ("OptAUC", "opt_auc"),
                       ("random (100*eps)", "auc_random")):
        print(f"  {label:<18s} {m[key]:7.3f}")
    if res.get("normals") is not None:
        e = metrics.normal_errors(res["normals"][None].cpu(), gt["normals"][None], gt["valid"][None])
        print(f"\nnormal angle error ({res.get('normals_source', 'predicted')}): mean {e['mean']:.1f} deg, "
              f"median {e['median']:.1f} deg, {e['under11.25']:.1f}% within 11.25 deg")


def _capture_frame(root: str, frame):
    """``(rig, images (K, h, w, 3) float32 in [0, 1], valid masks (K, h, w) bool, frame number)``
    of a capture's frame (``None``: its first), refused by ``--frame`` when the capture lacks it
    (as predict's ``--frames``)."""
    import torch

    from ..cameras import Rig, load_omnimvs_images
    from ..data import OmniMVSDataset

    rig = Rig.from_omnimvs_config(os.path.join(root, "config.yaml"))
    # the frames the capture has, listed as predict lists them (a config without a min depth
    # still lists: the demo's default 0.5 m only names the sweep's nearest sphere)
    have = OmniMVSDataset(root, split=None, min_depth=rig.min_depth or 0.5).frames
    frame = have[pick_frames("--frame", have, None if frame is None else [frame])[0]]
    imgs = load_omnimvs_images(rig, frame)
    images = torch.stack([torch.from_numpy(im).float() / 255 for im in imgs])
    masks = rig.valid_masks()
    return rig, images * masks[..., None], masks, frame


def _fisheye_text(images) -> str:
    """``images (K, h, w, ...)`` as a person reads them: ``4 fisheye images of 400x384`` (W x H)."""
    return f"{images.shape[0]} fisheye images of {images.shape[2]}x{images.shape[1]}"


def _classical(args, root) -> int:
    from .. import synthetic
    from ..classical import STEPS, classical_sweep
    from ..pictures import write_pictures

    H, W = args.size
    D = args.num_indices
    t0 = time.time()
    progress = Progress(len(STEPS) + 1, args.quiet)
    gt = None
    if root is not None:
        rig, images, masks, number = _capture_frame(root, args.frame)
        if rig.min_depth is None:
            rig.min_depth = 0.5
        progress.step(f"loaded {len(rig)} images")
        source = f"{root} frame {number} ({_fisheye_text(images)}, no ground truth)"
    else:
        frame = synthetic.make_frame(args.seed, scale=args.scale)
        rig, images, masks = frame.rig, frame.images, frame.masks
        gt = synthetic.ground_truth(frame.scene, H, W, D, rig.min_depth)
        progress.step("rendered the synthetic scene")
        source = f"synthetic scene seed {args.seed} ({_fisheye_text(images)})"
    res = classical_sweep(rig, images, masks, H, W, D, device=args.device, progress=progress.step)
    files = write_pictures(args.out, images, res, D, gt, q_max=1 / rig.min_depth, rig=rig)
    print(f"{PROG}: {source}; output {W}x{H}, D={D}, stride {res['stride']}, device {args.device}, "
          f"{time.time() - t0:.1f}s")
    _print_measures(res, gt, D)
    print(f"\nwrote {len(files)} PNGs to {os.path.join(args.out, '')} (overview.png has them all)")
    return 0


def _network(args, root, path) -> int:
    from types import SimpleNamespace

    import torch

    from .. import synthetic
    from ..checkpoint import load_model
    from ..inference import bind_network, capture_scale, predict_frame, resize_frame, stitch_panorama
    from ..pictures import write_pictures

    t0 = time.time()
    dev = torch.device(args.device)
    net, _ = load_model(path, map_location=dev)
    H, W = net.size
    D = net.num_indices
    gt = None
    if root is not None:
        capture, images, masks, number = _capture_frame(root, args.frame)
        scale = args.image_scale if args.image_scale is not None else capture_scale(net.rig, capture)
        rig = capture.scaled(scale)
        sample = resize_frame({"images": images.permute(0, 3, 1, 2), "masks": ~masks}, rig, scale)
        net = bind_network(net, rig, min_depth=capture.min_depth if capture.min_depth is not None else net.min_depth)
        source = f"{root} frame {number} ({_fisheye_text(images)} resized x{scale:.3g}, no ground truth)"
    else:
        scene = synthetic.random_scene(args.seed)
        rig = net.rig  # the images the network was trained on: its own rig
        ims, valid = synthetic.render(scene, rig)
        sample = {"images": ims.permute(0, 3, 1, 2), "masks": ~valid}
        gt = synthetic.ground_truth(scene, H, W, D, net.min_depth, net.phi_max_deg)
        source = f"synthetic scene seed {args.seed} ({_fisheye_text(ims)}: the model's rig)"
    net = net.to(dev).eval()
    pred = predict_frame(net, sample["images"], sample["masks"])
    images = sample["images"].permute(0, 2, 3, 1)
    pano = stitch_panorama(rig, images.to(dev), ~sample["masks"].to(dev), pred["index"], D, net.min_depth,
                           net.phi_max_deg)
    out = SimpleNamespace(**{k: pred[k][None] for k in ("index", "confidence", "entropy", "prob_at_index")})
    res = {"out": out, "panorama": pano, "normals": pred["normals"],
           "normals_source": "normal head" if pred["normals_source"] == "head" else "11x11 plane fit"}
    files = write_pictures(args.out, images, res, D, gt, q_max=1 / net.min_depth, phi_max_deg=net.phi_max_deg,
                           rig=rig)
    print(f"{PROG}: network {path} (C={net.base_channels}) on {source}; output {W}x{H}, D={D}, "
          f"device {dev}, {time.time() - t0:.1f}s")
    _print_measures(res, gt, D)
    print(f"\nwrote {len(files)} PNGs to {os.path.join(args.out, '')} (overview.png has them all)")
    return 0


def demo_command(args) -> int:
    from ..models import resolve_checkpoint  # no torch: a shipped name is checked from its metadata
    from .args import resolve_device

    # every check that needs no torch first: a mistake answers at once, not after torch's import
    output_folder(args.out)
    root = capture_folder("--data", args.data) if args.data else None
    if args.frame is not None and root is None:
        raise CommandError("--frame: picks a frame of a capture; give the capture with --data")
    path = resolve_checkpoint(args.model) if args.model else None
    if path is None and args.num_indices < 2:
        raise CommandError(f"--num-indices: expected at least 2 hypotheses, got {args.num_indices}")
    args.device = str(resolve_device(args.device))
    return _network(args, root, path) if path else _classical(args, root)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(PROG, demo_command, args)
