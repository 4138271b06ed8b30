"""``fastsweep predict``: run a trained network on every frame of a capture (no ground truth
needed) and write what it sees.

Per frame, in ``OUT/<frame:05d>/``:

* ``inverse_depth.png``, ``confidence.png``, ``normals.png``, ``panorama.png``,
  ``overview.png`` — colour-mapped as the demo's (magma inverse depth over ``[0, q_max]``,
  viridis confidence over ``[0, 1]``, normals as ``0.5 − 0.5·n`` RGB, the panorama stitched from
  the cameras at the predicted depth);
* ``inverse_depth.npy`` ``(H, W)`` float32 in 1/m (0 = infinitely far), ``confidence.npy``
  ``(H, W)`` float32 ĉ, ``normals.npy`` ``(H, W, 3)`` float32 unit normals in the rig frame
  (x right, y down, z forward), facing the rig centre, NaN where undefined — or ``.tiff``
  (float32; normals three-channel, x y z as ``cv2.imread(path, cv2.IMREAD_UNCHANGED)`` reads
  them back) with ``--tiff``;
* ``points.ply``: the confident pixels (ĉ ≥ ``--min-confidence``, default 0.5, i.e. a positive
  expected matching response v̂ > 0) nearer than ``--max-depth`` (default: the farthest finite
  hypothesis, ``(D − 1)·min_depth``) as 3D points in metres in the rig frame, coloured from the
  panorama (``--ply-colour depth``: by inverse depth), binary little-endian (``--ascii-ply``).

Normals come from the network's head when it has one, else from the 11×11 plane fit of the
predicted index map (the paper's baseline). ``predict.json`` lists the frames, files and the
geometry used.

A checkpoint is bound to the capture's own rig (:func:`bind_network`): the sweep is rebuilt
for the capture's cameras, its images are resized to the checkpoint rig's image height
(:func:`capture_scale`, ``--image-scale`` overrides) and the hypotheses follow the capture's
``omnimvs_sweep_min_depth`` (``--min-depth`` overrides; the checkpoint's when the config has
none).
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from .cameras import Rig
from .geometry import equirect_rays, index_to_inverse_depth, normals_from_index_plane_fit

__all__ = ["bind_network", "capture_scale", "resize_frame", "predict_frame", "point_cloud", "write_ply",
           "write_frame", "parse_frames", "main"]


# ---- binding a network to a capture --------------------------------------------------------------


def bind_network(net, rig: Rig, min_depth: Optional[float] = None):
    """``net`` (an ``OmniMVSNet``) rebuilt for ``rig`` (and ``min_depth``), same weights.

    What is learnt — the parameters and BatchNorm's running statistics — is copied; what is
    derived from the rig and the hypotheses (the sweep's grid and inverse depths, the head's
    ray frames) is computed afresh for the new cameras. Returns ``net`` itself when nothing
    changes. The result is in ``net``'s mode and on its device.
    """
    from .checkpoint import unwrap
    from .nn import OmniMVSNet

    net = unwrap(net)
    md = net.min_depth if min_depth is None else float(min_depth)
    if rig is net.rig and md == net.min_depth:
        return net
    device = next(net.parameters()).device
    fresh = OmniMVSNet(rig, **{**net.config, "min_depth": md})
    learnt = {n for n, _ in fresh.named_parameters()}
    for mn, m in fresh.named_modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            learnt |= {f"{mn}.{bn}" if mn else bn for bn, _ in m.named_buffers(recurse=False)}
    state = net.state_dict()
    missing = sorted(learnt - state.keys())
    if missing:
        raise ValueError(f"net: cannot rebind, its state has no {missing[:3]}")
    fresh.load_state_dict({k: v for k, v in state.items() if k in learnt}, strict=False)
    return fresh.to(device).train(net.training)


def capture_scale(model_rig: Rig, capture_rig: Rig) -> float:
    """The factor that brings the capture's images to the model rig's image height (the
    network learnt its features at that pixel density; the default rig's lenses and the real
    samples' have about the same pixels per radian per image height)."""
    return float(model_rig.cameras[0].image_size[0]) / float(capture_rig.cameras[0].image_size[0])


def resize_frame(sample: dict, rig: Rig, scale: float) -> dict:
    """A dataset sample (``images (K, 3, h, w)``, ``masks (K, h, w)`` True = invalid) resized by
    ``scale`` to ``rig = fastsweep.data.scale_rig(capture_rig, scale)``'s image size.

    Antialiased bilinear with the pixel-centre mapping of :func:`fastsweep.data.scale_rig`
    (output pixel j samples input ``(j + 0.5)/scale − 0.5``, whatever the rounding of the size;
    a last row or column that rounding adds is left black and invalid). A pixel is invalid where
    any of the full-size pixels under it was, or outside the scaled camera's FoV. Other entries
    pass through; ``scale == 1`` returns the sample as it is.
    """
    from .data import fov_mask

    h, w = (int(v) for v in rig.cameras[0].image_size)
    images, masks = sample["images"], sample["masks"]
    if float(scale) == 1.0 and tuple(images.shape[-2:]) == (h, w):
        return sample

    def resize(x, fill: float):
        y = F.interpolate(x, scale_factor=float(scale), mode="bilinear", antialias=True, align_corners=False,
                          recompute_scale_factor=False)
        if y.shape[-2] > h or y.shape[-1] > w or y.shape[-2] < h - 1 or y.shape[-1] < w - 1:
            raise ValueError(f"scale: images of {tuple(x.shape[-2:])} scaled by {scale} give "
                             f"{tuple(y.shape[-2:])}, not the rig's {(h, w)}")
        return F.pad(y, (0, w - y.shape[-1], 0, h - y.shape[-2]), value=fill)

    out = dict(sample)
    imgs = resize(images.float(), 0.0)
    inv = ~torch.stack([fov_mask(c, device=images.device) for c in rig.cameras])
    full = masks.float() if masks is not None else torch.zeros(images.shape[0], *images.shape[-2:],
                                                                device=images.device)
    inv = inv | (resize(full[:, None], 1.0)[:, 0] > 1e-3)
    out["images"] = imgs.clamp(0, 1).masked_fill(inv[:, None], 0.0)
    out["masks"] = inv
    return out


# ---- one frame -----------------------------------------------------------------------------------


@torch.no_grad()
def predict_frame(net, images: torch.Tensor, masks: Optional[torch.Tensor], amp: str = "none") -> dict:
    """Run the network on one frame: ``images (K, 3, h, w)``, ``masks (K, h, w)`` True = invalid.

    Returns ``(H, W)`` float32 maps ``index``, ``inverse_depth`` (1/m), ``confidence``,
    ``entropy``, ``prob_at_index``; ``normals (3, H, W)`` and ``normals_source`` (``"head"`` or
    ``"plane_fit"``).
    """
    from .evaluate import network_predictor

    device = next(net.parameters()).device
    pred = network_predictor(net, amp=amp)({"images": images[None].to(device),
                                            "masks": None if masks is None else masks[None].to(device)})
    index = pred.index[0]
    if pred.normals is not None:
        normals, source = pred.normals[0], "head"
    else:
        normals = normals_from_index_plane_fit(index[None], net.num_indices, net.min_depth,
                                               phi_max_deg=net.phi_max_deg)[0].float()
        source = "plane_fit"
    q = index_to_inverse_depth(index, net.num_indices, net.min_depth).clamp_min(0)
    return {"index": index, "inverse_depth": q.float(), "confidence": pred.confidence[0],
            "entropy": pred.entropy[0], "prob_at_index": pred.prob_at_index[0], "normals": normals,
            "normals_source": source}


def point_cloud(inverse_depth: torch.Tensor, keep: torch.Tensor, colours: torch.Tensor,
                phi_max_deg: float = 45.0):
    """Points ``(N, 3)`` float32 (metres, rig frame) and colours ``(N, 3)`` uint8 of the pixels
    in ``keep (H, W)`` bool with ``inverse_depth (H, W)`` > 0; ``colours (3, H, W)`` in [0, 1]."""
    H, W = inverse_depth.shape
    q = inverse_depth.double()
    keep = keep & (q > 0)
    rays = equirect_rays(H, W, phi_max_deg, device=q.device)
    pts = (rays[keep] / q[keep][:, None]).float()
    col = (colours.permute(1, 2, 0)[keep].clamp(0, 1) * 255).round().to(torch.uint8)
    return pts.cpu().numpy(), col.cpu().numpy()


def write_ply(path: str, points: np.ndarray, colours: np.ndarray, binary: bool = True,
              comments=()) -> str:
    """A PLY point cloud: ``points (N, 3)`` float32 ``x y z``, ``colours (N, 3)`` uint8
    ``red green blue``; binary little-endian or ASCII."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colours = np.asarray(colours, np.uint8).reshape(-1, 3)
    if len(points) != len(colours):
        raise ValueError(f"colours: expected {len(points)} rows like points, got {len(colours)}")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [f"element vertex {len(points)}", "property float x", "property float y", "property float z",
               "property uchar red", "property uchar green", "property uchar blue", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            rec = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                ("r", "u1"), ("g", "u1"), ("b", "u1")])
            rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
            rec["r"], rec["g"], rec["b"] = colours[:, 0], colours[:, 1], colours[:, 2]
            fh.write(rec.tobytes())
        else:
            for p, c in zip(points, colours):
                fh.write(f"{p[0]:.6g} {p[1]:.6g} {p[2]:.6g} {c[0]} {c[1]} {c[2]}\n".encode("ascii"))
    return path


def _save_array(folder: str, name: str, arr: np.ndarray, tiff: bool) -> str:
    import cv2

    if tiff:
        path = os.path.join(folder, f"{name}.tiff")
        if not cv2.imwrite(path, np.ascontiguousarray(arr, np.float32)):
            raise OSError(f"{path}: could not write the TIFF")
    else:
        path = os.path.join(folder, f"{name}.npy")
        np.save(path, np.ascontiguousarray(arr, np.float32))
    return path


def write_frame(folder: str, pred: dict, panorama: torch.Tensor, *, q_max: float,
                min_confidence: float = 0.5, max_depth: Optional[float] = None, tiff: bool = False,
                ply: bool = True, ply_colour: str = "image", binary_ply: bool = True,
                phi_max_deg: float = 45.0) -> dict:
    """Write one frame's PNGs, arrays and point cloud into ``folder``; returns what was written
    (``{"files": [...], "points": N}``)."""
    import cv2

    from .demo import _colourise, _rgb_panel, _with_bar, stack_panels

    os.makedirs(folder, exist_ok=True)
    files = []
    inv = pred["inverse_depth"].cpu().numpy()
    conf = pred["confidence"].cpu().numpy()
    normals = pred["normals"].permute(1, 2, 0).cpu().numpy()
    pano = panorama.permute(1, 2, 0).cpu().numpy()
    src = "normal head" if pred["normals_source"] == "head" else "11x11 plane fit"
    panels = {
        "panorama.png": _rgb_panel(pano, "panorama at the predicted depth"),
        "inverse_depth.png": _with_bar(inv, "inverse depth (1/m)", 0.0, q_max, cv2.COLORMAP_MAGMA),
        "confidence.png": _with_bar(conf, "confidence c_hat", 0.0, 1.0, cv2.COLORMAP_VIRIDIS),
        "normals.png": _rgb_panel(np.nan_to_num(0.5 - 0.5 * normals, nan=1.0), f"normals ({src})"),
    }
    for name, img in list(panels.items()) + [("overview.png", stack_panels(list(panels.values())))]:
        path = os.path.join(folder, name)
        cv2.imwrite(path, img)
        files.append(path)
    files.append(_save_array(folder, "inverse_depth", inv, tiff))
    files.append(_save_array(folder, "confidence", conf, tiff))
    files.append(_save_array(folder, "normals", normals, tiff))
    n_points = 0
    if ply:
        q = pred["inverse_depth"]
        keep = pred["confidence"] >= min_confidence
        if max_depth is not None:
            keep = keep & (q >= 1.0 / max_depth)
        if ply_colour == "image":
            colours = panorama
        elif ply_colour == "depth":
            bgr = _colourise(inv, 0.0, q_max, cv2.COLORMAP_MAGMA)
            colours = torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1).float() / 255
        else:
            raise ValueError(f"ply_colour: expected 'image' or 'depth', got {ply_colour!r}")
        pts, col = point_cloud(q, keep.to(q.device), colours.to(q.device), phi_max_deg)
        path = write_ply(os.path.join(folder, "points.ply"), pts, col, binary=binary_ply,
                         comments=["fastsweep predict: rig frame (x right, y down, z forward), metres",
                                   f"confidence >= {min_confidence:g}"
                                   + (f", depth <= {max_depth:g} m" if max_depth is not None else "")])
        files.append(path)
        n_points = len(pts)
    return {"files": files, "points": n_points}


# ---- the command -----------------------------------------------------------------------------------


def parse_frames(specs) -> Optional[list]:
    """``["1", "3-5", "7,8"]`` -> ``[1, 3, 4, 5, 7, 8]``; None or empty -> None (every frame)."""
    import re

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


def build_parser():
    import argparse

    ap = argparse.ArgumentParser(
        prog="fastsweep predict",
        description="Run a trained network on every frame of an OmniMVS-format capture (no ground truth "
                    "needed): inverse depth, confidence and normals as PNGs and arrays, and a PLY point cloud "
                    "of the confident pixels.")
    ap.add_argument("checkpoint", nargs="?", default="omnimvs_c4_synthetic", metavar="CKPT",
                    help="a checkpoint of fastsweep train or the name of a shipped model "
                         "(default: omnimvs_c4_synthetic)")
    ap.add_argument("--data", required=True, metavar="DIR", help="the capture: a folder with config.yaml and cam1..camK/")
    ap.add_argument("--out", default="predict_out", metavar="DIR", help="output folder (default predict_out)")
    ap.add_argument("--frames", nargs="+", default=None, metavar="F",
                    help="frame numbers or ranges (1 3-5); default every frame of the capture")
    ap.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    ap.add_argument("--ops", choices=("fused", "reference"), default=None, help="override the checkpoint's op choice")
    ap.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none", help="autocast the network")
    ap.add_argument("--min-depth", type=float, default=None,
                    help="nearest sphere in metres (default: the capture's omnimvs_sweep_min_depth, else the "
                         "checkpoint's)")
    ap.add_argument("--image-scale", type=float, default=None,
                    help="resize the capture's images by this factor (default: to the checkpoint rig's image height)")
    ap.add_argument("--tiff", action="store_true", help="write float32 TIFFs instead of .npy arrays")
    ap.add_argument("--min-confidence", type=float, default=0.5,
                    help="confidence c_hat a pixel needs to enter the point cloud (default 0.5: v_hat > 0)")
    ap.add_argument("--max-depth", type=float, default=None,
                    help="farthest point of the cloud in metres (default: the farthest finite hypothesis, "
                         "(D-1)*min_depth)")
    ap.add_argument("--ply-colour", choices=("image", "depth"), default="image",
                    help="colour the points from the stitched panorama (default) or by inverse depth")
    ap.add_argument("--ascii-ply", action="store_true", help="write the PLY as ASCII instead of binary")
    ap.add_argument("--no-ply", action="store_true", help="no point cloud")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> int:
    from . import data as fsdata
    from .checkpoint import load_model
    from .demo import stitch_panorama
    from .models import resolve_checkpoint

    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        frames = parse_frames(args.frames)
    except ValueError as e:
        ap.error(str(e))
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    path = resolve_checkpoint(args.checkpoint)
    net, ckpt = load_model(path, map_location=device, ops=args.ops)
    root = os.path.dirname(os.path.abspath(args.data)) if os.path.isfile(args.data) else args.data
    md_config = Rig.from_omnimvs_config(os.path.join(root, "config.yaml")).min_depth \
        if os.path.isfile(os.path.join(root, "config.yaml")) else None
    md = args.min_depth if args.min_depth is not None else (md_config if md_config is not None else net.min_depth)
    ds = fsdata.OmniMVSDataset(root, size=net.size, num_indices=net.num_indices, split=None, min_depth=md,
                               require_gt=False, phi_max_deg=net.phi_max_deg)
    if frames is None:
        positions = list(range(len(ds)))
    else:
        where = {f: i for i, f in enumerate(ds.frames)}
        absent = [f for f in frames if f not in where]
        if absent:
            raise SystemExit(f"fastsweep predict: --frames {absent} not in the capture (it has frames "
                             f"{ds.frames[0]}..{ds.frames[-1]})")
        positions = [where[f] for f in frames]
    scale = args.image_scale if args.image_scale is not None else capture_scale(net.rig, ds.rig)
    rig = fsdata.scale_rig(ds.rig, scale)
    net = bind_network(net, rig, min_depth=ds.min_depth).to(device).eval()
    D, q_max = net.num_indices, 1.0 / net.min_depth
    max_depth = args.max_depth if args.max_depth is not None else (D - 1) * net.min_depth
    h, w = rig.cameras[0].image_size
    H, W = net.size
    print(f"fastsweep predict: {path} (step {ckpt.get('step')}) on {ds.root}: {len(positions)} frames, "
          f"{len(rig)} cameras at {w}x{h} (x{scale:.3g}), output {W}x{H}, D={D}, min depth {net.min_depth:g} m, "
          f"device {device}")
    os.makedirs(args.out, exist_ok=True)
    listing = []
    for n, pos in enumerate(positions):
        t0 = time.perf_counter()
        sample = resize_frame(ds[pos], rig, scale)
        pred = predict_frame(net, sample["images"], sample["masks"], amp=args.amp)
        ims = sample["images"].permute(0, 2, 3, 1).to(device)
        pano = stitch_panorama(rig, ims, ~sample["masks"].to(device), pred["index"], D, net.min_depth,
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
                  + f"  ({time.perf_counter() - t0:.2f}s) -> {folder}/")
    with open(os.path.join(args.out, "predict.json"), "w") as fh:
        json.dump({"checkpoint": os.path.abspath(path), "step": ckpt.get("step"), "model": dict(net.config),
                   "capture": ds.root, "image_scale": scale, "image_size": [h, w], "size": [H, W],
                   "num_indices": D, "min_depth": net.min_depth, "q_max": q_max, "phi_max_deg": net.phi_max_deg,
                   "min_confidence": args.min_confidence, "max_depth": max_depth,
                   "arrays": "tiff" if args.tiff else "npy", "frames": listing}, fh, indent=1)
    print(f"wrote {len(listing)} frames to {args.out}/ (predict.json lists them)", file=sys.stdout)
    return 0
