"""``fastsweep predict``: run a trained network on every frame of a capture (no ground truth
needed) and write what it sees.

Per frame, in ``OUT/<frame:05d>/``: ``inverse_depth.png``, ``confidence.png``, ``normals.png``,
``panorama.png``, ``overview.png`` (:func:`fastsweep.pictures.frame_panels`);
``inverse_depth.npy`` ``(H, W)`` float32 in 1/m (0 = infinitely far), ``confidence.npy`` ``(H, W)``
float32 ĉ, ``normals.npy`` ``(H, W, 3)`` float32 unit normals in the rig frame (x right, y down, z
forward), facing the rig centre, NaN where undefined — or ``.tiff`` (float32) with ``--tiff``;
``points.ply``: the confident pixels (ĉ ≥ ``--min-confidence``) nearer than ``--max-depth`` as
3D points in metres in the rig frame (:mod:`fastsweep.export`). ``predict.json`` lists the frames,
files and the geometry used. The network is bound to the capture's rig by
:func:`fastsweep.inference.bind_network`.
"""

from __future__ import annotations

import os
import re
from typing import Optional

from .args import (ArgumentParser, add_network_options, capture_folder, output_folder, pick_frames, positive_float,
                   probability, run)

__all__ = ["build_parser", "parse_frames", "main"]

PROG = "fastsweep predict"


def parse_frames(specs) -> Optional[list]:
    """``["1", "3-5", "7,8"]`` -> ``[1, 3, 4, 5, 7, 8]``; None or empty -> None (every frame)."""
    if not specs:
        return None
    out = []
    for spec in specs:
        for part in (p.strip() for p in str(spec).split(",")):
            m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
            if m is None or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
                raise ValueError(f"--frames: expected frame numbers or ranges such as 1 3-5, got {part!r}")
            a = int(m.group(1))
            out.extend(range(a, int(m.group(2) or a) + 1))
    return out


def build_parser() -> ArgumentParser:
    ap = ArgumentParser(
        prog=PROG,
        description="Run a trained network on every frame of an OmniMVS-format capture (no ground truth "
                    "needed): inverse depth, confidence and normals as PNGs and arrays, and a PLY point cloud "
                    "of the confident pixels.")
    ap.add_argument("checkpoint", nargs="?", default="omnimvs_c4_synthetic", metavar="CKPT",
                    help="a checkpoint of fastsweep train or the name of a shipped model "
                         "(default: omnimvs_c4_synthetic)")
    ap.add_argument("--data", required=True, metavar="DIR",
                    help="the capture: a folder with config.yaml and cam1..camK/")
    ap.add_argument("--out", default="predict_out", metavar="DIR", help="output folder")
    ap.add_argument("--frames", nargs="+", default=None, metavar="F",
                    help="frame numbers or ranges (1 3-5); default every frame of the capture")
    add_network_options(ap)
    ap.add_argument("--min-depth", type=positive_float, default=None, metavar="M",
                    help="nearest sphere in metres (default: the capture's omnimvs_sweep_min_depth, else the "
                         "checkpoint's)")
    ap.add_argument("--image-scale", type=positive_float, default=None,
                    help="resize the capture's images by this factor (default: to the checkpoint rig's image height)")
    ap.add_argument("--tiff", action="store_true", help="write float32 TIFFs instead of .npy arrays")
    ap.add_argument("--min-confidence", type=probability, default=0.5,
                    help="confidence c_hat a pixel needs to enter the point cloud (0.5: v_hat > 0)")
    ap.add_argument("--max-depth", type=positive_float, default=None, metavar="M",
                    help="farthest point of the cloud in metres (default: the farthest finite hypothesis, "
                         "(D-1)*min_depth)")
    ap.add_argument("--ply-colour", choices=("image", "depth"), default="image",
                    help="colour the points from the stitched panorama or by inverse depth")
    ap.add_argument("--ascii-ply", action="store_true", help="write the PLY as ASCII instead of binary")
    ap.add_argument("--no-ply", action="store_true", help="no point cloud")
    ap.add_argument("--quiet", action="store_true", help="no line per frame")
    return ap


def predict_command(args) -> int:
    import json
    import time

    from ..models import resolve_checkpoint  # no torch: the checks below answer at once

    frames = parse_frames(args.frames)
    path = resolve_checkpoint(args.checkpoint)
    root = capture_folder("--data", args.data)
    output_folder(args.out)

    from .. import data
    from ..cameras import Rig
    from ..export import write_frame
    from ..inference import bind_network, capture_scale, load_network, predict_frame, resize_frame, stitch_panorama
    from .args import resolve_device

    dev = resolve_device(args.device)
    net, ckpt = load_network(path, map_location=dev, ops=args.ops)
    md_config = Rig.from_omnimvs_config(os.path.join(root, "config.yaml")).min_depth
    md = args.min_depth if args.min_depth is not None else (md_config if md_config is not None else net.min_depth)
    ds = data.OmniMVSDataset(root, size=net.size, num_indices=net.num_indices, split=None, min_depth=md,
                             require_gt=False, phi_max_deg=net.phi_max_deg)
    positions = pick_frames("--frames", ds.frames, frames)
    scale = args.image_scale if args.image_scale is not None else capture_scale(net.rig, ds.rig)
    rig = ds.rig.scaled(scale)
    net = bind_network(net, rig, min_depth=ds.min_depth).to(dev).eval()
    D, q_max = net.num_indices, 1.0 / net.min_depth
    max_depth = args.max_depth if args.max_depth is not None else (D - 1) * net.min_depth
    h, w = rig.cameras[0].image_size
    H, W = net.size
    print(f"{PROG}: {path} (step {ckpt.get('step')}) on {ds.root}: {len(positions)} frame"
          f"{'s' if len(positions) != 1 else ''}, {len(rig)} cameras at {w}x{h} (x{scale:.3g}), output {W}x{H}, "
          f"D={D}, min depth {net.min_depth:g} m, device {dev}")
    os.makedirs(args.out, exist_ok=True)
    listing = []
    for pos in positions:
        t0 = time.perf_counter()
        sample = resize_frame(ds[pos], rig, scale)
        pred = predict_frame(net, sample["images"], sample["masks"], amp=args.amp)
        ims = sample["images"].permute(0, 2, 3, 1).to(dev)
        pano = stitch_panorama(rig, ims, ~sample["masks"].to(dev), pred["index"], D, net.min_depth,
                               net.phi_max_deg)
        frame = ds.frames[pos]
        folder = os.path.join(args.out, f"{frame:05d}")
        res = write_frame(folder, pred, pano, q_max=q_max, min_confidence=args.min_confidence,
                          max_depth=max_depth, tiff=args.tiff, ply=not args.no_ply, ply_colour=args.ply_colour,
                          binary_ply=not args.ascii_ply, phi_max_deg=net.phi_max_deg)
        conf = pred["confidence"]
        listing.append({"frame": frame, "folder": folder, "files": [os.path.basename(f) for f in res["files"]],
                        "points": res["points"], "normals": pred["normals_source"],
                        "confidence_mean": float(conf.mean()), "seconds": time.perf_counter() - t0})
        if not args.quiet:
            print(f"  frame {frame:5d}: confidence mean {float(conf.mean()):.3f}, "
                  f"{100 * float((conf >= args.min_confidence).float().mean()):.1f}% >= {args.min_confidence:g}"
                  + (f", {res['points']} points" if not args.no_ply else "")
                  + f"  ({time.perf_counter() - t0:.2f}s) -> {folder}")
    with open(os.path.join(args.out, "predict.json"), "w") as fh:
        json.dump({"checkpoint": os.path.abspath(path), "step": ckpt.get("step"), "model": dict(net.config),
                   "capture": ds.root, "image_scale": scale, "image_size": [h, w], "size": [H, W],
                   "num_indices": D, "min_depth": net.min_depth, "q_max": q_max, "phi_max_deg": net.phi_max_deg,
                   "min_confidence": args.min_confidence, "max_depth": max_depth,
                   "arrays": "tiff" if args.tiff else "npy", "frames": listing}, fh, indent=1)
    n = len(listing)
    print(f"wrote {n} frame{'s' if n != 1 else ''} to {os.path.join(args.out, '')} (predict.json lists them)")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(PROG, predict_command, args)
