"""``fastsweep demo``: a classical (training-free) omnidirectional plane sweep built from the
library's own ops, on the embedded synthetic scene or on an OmniMVS-format capture.

1. features: each fisheye image's RGB at stride 2 (a [1, 2, 1] blur, then every other pixel, so
   feature pixel j sits on image pixel 2j as SPEC §1 wants), plus the camera's FoV mask;
2. :func:`fastsweep.sweep` onto D spheres around the rig centre;
3. a matching response from cross-camera agreement: ``V = b − var/σ² − κ·(n_max − n)`` with
   the variance of the n cameras that see a sample, averaged over a small window (columns wrap),
   and a penalty for hypotheses seen by fewer cameras than the pixel's best (see
   :func:`matching_response`);
4. :func:`fastsweep.softargmax_confidence` -> inverse-depth index, confidence, entropy, p̂;
5. :func:`fastsweep.resample` of the camera-averaged colour volume at the predicted index: a
   depth-aware stitched panorama;
6. the paper's measures against ground truth (synthetic scene only) and PNGs to look at.

``--model CKPT`` runs a trained network (:mod:`fastsweep.predict`) instead of steps 1–5, with the
same pictures (plus its normals: the head's, or the 11×11 plane fit of its index map) and the
same measures; the panorama is then stitched by :func:`stitch_panorama`.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from . import metrics
from .cameras import Rig, load_omnimvs_images
from .geometry import inverse_depths, sweep_grid
from .ops import resample, softargmax_confidence, sweep

__all__ = ["features_at_stride", "matching_response", "classical_stride", "run_pipeline", "stitch_panorama",
           "stack_panels", "main"]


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


def features_at_stride(images: torch.Tensor, stride: int = 2) -> torch.Tensor:
    """Images ``(K, h, w, C)`` in [0, 1] -> features ``(K, C, ceil(h/s), ceil(w/s))``.

    A separable binomial blur (a "same"-padded convolution), then every s-th pixel: feature
    pixel j is image pixel s·j.
    """
    x = images.permute(0, 3, 1, 2).float()
    if stride == 1:
        return x
    taps = {2: [1.0, 2.0, 1.0], 4: [1.0, 4.0, 6.0, 4.0, 1.0]}.get(stride)
    if taps is None:
        taps = [1.0] * (2 * (stride // 2) + 1)
    k = torch.tensor(taps, dtype=x.dtype, device=x.device)
    k = k / k.sum()
    C = x.shape[1]
    r = len(taps) // 2
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)
    return x[:, :, ::stride, ::stride]


def _box_filter(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k×k window of ``(B, D, H, W)``: columns wrap (360°), rows replicate."""
    if k <= 1:
        return x
    r = k // 2
    B, D, H, W = x.shape
    y = x.reshape(B * D, 1, H, W)
    y = F.pad(y, (r, r, 0, 0), mode="circular")
    y = F.pad(y, (0, 0, r, r), mode="replicate")
    return F.avg_pool2d(y, k, stride=1).reshape(B, D, H, W)


def matching_response(S: torch.Tensor, K: int, window: int = 3, sigma2: float = 3e-5, bias: float = 4.0,
                      view_penalty: float = 10.0):
    """Cross-camera agreement of a swept volume whose last channel per camera is its FoV mask.

    ``V = b − var/σ² − κ·(n_max − n)``: the variance over the n cameras that see a sample
    (window-averaged, columns wrapping), minus a penalty for each camera fewer than the most
    that see any hypothesis of that pixel — near spheres are seen by fewer cameras, and two
    cameras agree by chance far more often than three. Samples seen by fewer than two cameras
    get the lowest response of their pixel's range.

    Args:
        S: ``(B, K·(C+1), D, H, W)`` swept features, camera-major, mask last per camera.

    Returns:
        ``V (B, D, H, W)`` responses, ``mean (B, C, D, H, W)`` camera-averaged features,
        ``seen (B, D, H, W)`` number of cameras seeing each sample.
    """
    B, KC1, D, H, W = S.shape
    S = S.reshape(B, K, KC1 // K, D, H, W).float()
    feats, w = S[:, :, :-1], (S[:, :, -1:] > 0.999).float()
    seen = w.sum(1)[:, 0]
    mean = (feats * w).sum(1) / seen.clamp_min(1)[:, None]
    var = (((feats - mean[:, None]) ** 2) * w).sum(1).mean(1) / seen.clamp_min(1)
    var = _box_filter(var, window)
    n = _box_filter(seen, window)
    V = bias - var / sigma2 - view_penalty * (n.amax(1, keepdim=True) - n)
    V = torch.where(seen >= 2, V, V.amin(1, keepdim=True))
    return V, mean, seen


def classical_stride(image_height: int) -> int:
    """The feature stride the classical sweep uses on images of this height: a power of two
    that brings the features to about 192 rows (as the demo's synthetic frames, 384 rows at
    stride 2)."""
    return 1 << max(0, int(round(math.log2(max(image_height / 192, 1)))))


def run_pipeline(rig: Rig, images: torch.Tensor, masks: torch.Tensor, H: int, W: int, D: int,
                 stride: int = 2, device="cpu", quiet: bool = False, progress: Progress | None = None,
                 min_depth: float | None = None, phi_max_deg: float = 45.0):
    """The classical plane sweep on one frame; returns a dict of ``(H, W)`` maps and volumes.

    ``images (K, h, w, 3)`` in [0, 1], ``masks (K, h, w)`` bool, True = inside the FoV;
    ``min_depth`` defaults to ``rig.min_depth``.
    """
    progress = progress or Progress(5, quiet)
    feats = features_at_stride(torch.cat([images, masks[..., None].to(images.dtype)], -1), stride)
    feats = feats.to(device)[None]  # (1, K, C+1, h, w)
    q = inverse_depths(D, rig.min_depth if min_depth is None else min_depth)
    grid = sweep_grid(rig, q, H, W, stride=stride, phi_max_deg=phi_max_deg, device=device)
    progress.step("features and sweep grid")
    S = sweep(feats, grid)
    progress.step("sweep")
    V, mean, seen = matching_response(S, len(rig))
    progress.step("matching response")
    out = softargmax_confidence(V, lambda_v=0.5)
    progress.step("softargmax_confidence")
    pano = resample([mean], out.index, wrap_x=True)
    progress.step("resample (stitched panorama)")
    return {"out": out, "panorama": pano[0], "V": V, "seen": seen}


def stitch_panorama(rig: Rig, images: torch.Tensor, masks: torch.Tensor, index: torch.Tensor, num_indices: int,
                    min_depth: float | None = None, phi_max_deg: float = 45.0) -> torch.Tensor:
    """Colour of every output pixel at its predicted depth: ``(3, H, W)`` in [0, 1].

    The point at each pixel's inverse depth (``index (H, W)``; index 0 = the sphere at infinity:
    the direction alone) is projected into every camera with :func:`fastsweep.sweep` on a
    one-sphere grid ``(K, 1, H, W, 2)``, and the colours of the cameras that see it are averaged
    (no occlusion test: a camera whose view of the point is blocked still votes). ``images (K,
    h, w, 3)`` in [0, 1], ``masks (K, h, w)`` bool, True = inside the FoV.
    """
    from .geometry import equirect_rays, index_to_inverse_depth

    H, W = index.shape
    device = index.device
    q = index_to_inverse_depth(index.detach().double(), num_indices,
                               rig.min_depth if min_depth is None else min_depth).clamp_min(0)
    rays = equirect_rays(H, W, phi_max_deg, device=device)
    grid = []
    for k, cam in enumerate(rig.cameras):
        R, t = rig.rotations[k].to(device), rig.translations[k].to(device)
        grid.append(cam.project((rays - q[..., None] * t) @ R))  # R_kᵀ(r − q·t_k) ∝ R_kᵀ(r/q − t_k)
    grid = torch.stack(grid)[:, None].float()  # (K, 1, H, W, 2)
    feats = torch.cat([images, masks[..., None].to(images.dtype)], -1).permute(0, 3, 1, 2)[None].float()
    S = sweep(feats.to(device), grid).reshape(len(rig), 4, H, W)
    w = (S[:, 3:] > 0.999).float()
    return ((S[:, :3] * w).sum(0) / w.sum(0).clamp_min(1)).clamp(0, 1)


def evaluate(out, gt: dict, D: int) -> tuple[dict, dict]:
    """The paper's measures: index errors and the AUC of every confidence map, with OptAUC."""
    idx = out.index[0].cpu()
    gt_idx, valid = gt["index"], gt["valid"]
    errs = metrics.index_errors(idx, gt_idx, valid, D)
    pe = metrics.percent_error(idx, gt_idx, D)
    eps = metrics.outlier_ratio(pe, valid)
    conf = out.confidence[0].cpu()
    prob = out.prob_at_index[0].cpu()
    maps = {
        "c_hat (ours)": conf,
        "gamma_1,1e-6": metrics.combined_confidence(conf, prob, 1.0, 1e-6),
        "gamma_1,1e-3": metrics.combined_confidence(conf, prob, 1.0, 1e-3),
        "p_hat": prob,
        "-h_hat (entropy)": -out.entropy[0].cpu(),
    }
    aucs = {k: metrics.auc(v, pe, valid) for k, v in maps.items()}
    aucs["OptAUC"] = metrics.opt_auc(eps)
    aucs["random (100*eps)"] = 100 * eps
    return errs, aucs


# ---- pictures ---------------------------------------------------------------------------------


def _colourise(x: np.ndarray, lo: float, hi: float, cmap) -> np.ndarray:
    import cv2

    z = np.nan_to_num((x - lo) / max(hi - lo, 1e-12), nan=0.0).clip(0, 1)
    return cv2.applyColorMap((z * 255).astype(np.uint8), cmap)


def _with_bar(x: np.ndarray, title: str, lo: float, hi: float, cmap) -> np.ndarray:
    """A panel of the map ``x (H, W)`` coloured over [lo, hi]: title above, a colour bar with
    its range on the right."""
    import cv2

    img = _colourise(x, lo, hi, cmap)
    h, w = img.shape[:2]
    bar_w, pad = 14, 56
    canvas = np.full((h + 22, w + bar_w + pad, 3), 255, np.uint8)
    canvas[22:, :w] = img
    ramp = np.linspace(1, 0, h)[:, None].repeat(bar_w, 1)
    canvas[22:, w + 4:w + 4 + bar_w] = _colourise(ramp, 0, 1, cmap)
    cv2.putText(canvas, title, (2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for val, y in ((hi, 32), (lo, h + 18)):
        cv2.putText(canvas, f"{val:.3g}", (w + bar_w + 6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return canvas


def _rgb_panel(img: np.ndarray, title: str) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    canvas = np.full((h + 22, w + 70, 3), 255, np.uint8)
    canvas[22:, :w] = cv2.cvtColor((img.clip(0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    cv2.putText(canvas, title, (2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_pictures(out_dir: str, images: torch.Tensor, res: dict, D: int, gt: dict | None = None) -> list[str]:
    import cv2

    os.makedirs(out_dir, exist_ok=True)
    written = []

    def save(name, img):
        path = os.path.join(out_dir, name)
        cv2.imwrite(path, img)
        written.append(path)

    ims = (images.cpu().numpy().clip(0, 1) * 255).astype(np.uint8)
    K = ims.shape[0]
    cols = 2 if K > 1 else 1
    rows = [np.concatenate([ims[i] for i in range(r, min(r + cols, K))] +
                           [np.zeros_like(ims[0])] * (r + cols - min(r + cols, K)), 1) for r in range(0, K, cols)]
    save("inputs.png", cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
    out = res["out"]
    inv = out.index[0].cpu().numpy() / (D - 1)  # inverse depth / q_max
    conf = out.confidence[0].cpu().numpy()
    ent = out.entropy[0].cpu().numpy()
    pano = res["panorama"].permute(1, 2, 0).cpu().numpy()
    lo_c, hi_c = float(conf.min()), float(conf.max())
    panels = {
        "panorama.png": _rgb_panel(pano, "stitched panorama (resampled at the predicted depth)"),
        "inverse_depth.png": _with_bar(inv, "inverse depth / q_max", 0, 1, cv2.COLORMAP_MAGMA),
    }
    if gt is not None:
        g = np.where(gt["valid"].numpy(), gt["index"].numpy() / (D - 1), np.nan)
        err = metrics.percent_error(out.index[0].cpu(), gt["index"], D).numpy()
        panels["gt_inverse_depth.png"] = _with_bar(g, "ground truth inverse depth", 0, 1, cv2.COLORMAP_MAGMA)
        panels["error.png"] = _with_bar(err, "error (% of range)", 0, 5, cv2.COLORMAP_INFERNO)
    panels["confidence.png"] = _with_bar(conf, "confidence c_hat", lo_c, hi_c, cv2.COLORMAP_VIRIDIS)
    panels["entropy.png"] = _with_bar(ent, "entropy h_hat", 0, math.log(D), cv2.COLORMAP_VIRIDIS)
    if res.get("normals") is not None:
        n = res["normals"].permute(1, 2, 0).cpu().numpy()
        panels["normals.png"] = _rgb_panel(np.nan_to_num(0.5 - 0.5 * n, nan=1.0),
                                           f"normals ({res.get('normals_source', 'predicted')})")
    if gt is not None:
        panels["gt_normals.png"] = _rgb_panel(0.5 - 0.5 * gt["normals"].permute(1, 2, 0).numpy(),
                                              "ground truth normals")
    for name, p in panels.items():
        save(name, p)
    save("overview.png", stack_panels(list(panels.values())))
    return written


def stack_panels(panels: list) -> np.ndarray:
    """Panels (BGR uint8 images of any widths) one above the other on white, left-aligned."""
    width = max(p.shape[1] for p in panels)
    stack = [np.pad(p, ((0, 4), (0, width - p.shape[1]), (0, 0)), constant_values=255) for p in panels]
    return np.concatenate(stack, 0)


def _print_measures(res: dict, gt: dict | None, D: int) -> None:
    if gt is not None:
        errs, aucs = evaluate(res["out"], gt, D)
        print("\nindex error (% of the index range, valid pixels)")
        print("  MAE {mae:.2f}   RMS {rms:.2f}   >1 {over1:.1f}%   >3 {over3:.1f}%   >5 {over5:.1f}%".format(**errs))
        print("\nAUC of each confidence map (lower is better; tau = 1)")
        for k, v in aucs.items():
            print(f"  {k:<18s} {v:7.3f}")
        if res.get("normals") is not None:
            e = metrics.normal_errors(res["normals"][None].cpu(), gt["normals"][None], gt["valid"][None])
            print(f"\nnormal angle error ({res.get('normals_source', 'predicted')}): mean {e['mean']:.1f} deg, "
                  f"median {e['median']:.1f} deg, {e['under11.25']:.1f}% within 11.25 deg")
    else:
        c = res["out"].confidence
        print(f"\nconfidence: mean {float(c.mean()):.3f}, min {float(c.min()):.3f}, max {float(c.max()):.3f}")


def _main_model(args) -> int:
    """``--model``: the trained network instead of the classical sweep (same pictures and measures)."""
    from types import SimpleNamespace

    from . import synthetic
    from .checkpoint import load_model
    from .data import fov_mask, scale_rig
    from .models import resolve_checkpoint
    from .predict import bind_network, capture_scale, predict_frame, resize_frame

    t0 = time.time()
    device = torch.device(args.device)
    path = resolve_checkpoint(args.model)
    net, _ = load_model(path, map_location=device)
    H, W = net.size
    D = net.num_indices
    gt = None
    if args.data:
        cfg = os.path.join(args.data, "config.yaml") if os.path.isdir(args.data) else args.data
        capture = Rig.from_omnimvs_config(cfg)
        imgs = load_omnimvs_images(capture, args.frame)
        images = torch.stack([torch.from_numpy(im).float() / 255 for im in imgs]).permute(0, 3, 1, 2)
        invalid = ~torch.stack([fov_mask(c) for c in capture.cameras])
        scale = args.image_scale if args.image_scale is not None else capture_scale(net.rig, capture)
        rig = scale_rig(capture, scale)
        sample = resize_frame({"images": images.masked_fill(invalid[:, None], 0.0), "masks": invalid}, rig, scale)
        net = bind_network(net, rig, min_depth=capture.min_depth if capture.min_depth is not None else net.min_depth)
        source = f"{cfg} (no ground truth; images x{scale:.3g})"
    else:
        scene = synthetic.random_scene(args.seed)
        rig = net.rig  # the images the network was trained on: its own rig
        ims, valid = synthetic.render(scene, rig)
        sample = {"images": ims.permute(0, 3, 1, 2), "masks": ~valid}
        gt = synthetic.ground_truth(scene, H, W, D, net.min_depth, net.phi_max_deg)
        source = f"synthetic scene seed {args.seed} ({len(rig)} x {ims.shape[1]}x{ims.shape[2]} fisheye: the model's rig)"
    net = net.to(device).eval()
    pred = predict_frame(net, sample["images"], sample["masks"])
    images = sample["images"].permute(0, 2, 3, 1)
    pano = stitch_panorama(rig, images.to(device), ~sample["masks"].to(device), pred["index"], D, net.min_depth,
                           net.phi_max_deg)
    out = SimpleNamespace(**{k: pred[k][None] for k in ("index", "confidence", "entropy", "prob_at_index")})
    res = {"out": out, "panorama": pano, "normals": pred["normals"],
           "normals_source": "normal head" if pred["normals_source"] == "head" else "11x11 plane fit"}
    files = write_pictures(args.out, images, res, D, gt)
    print(f"fastsweep demo: network {path} (C={net.base_channels}) on {source}; output {W}x{H}, D={D}, "
          f"device {args.device}, {time.time() - t0:.1f}s")
    _print_measures(res, gt, D)
    print(f"\nwrote {len(files)} PNGs to {args.out}/ (overview.png has them all)")
    return 0


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="fastsweep demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="an OmniMVS-format capture (folder with config.yaml and images)")
    ap.add_argument("--frame", type=int, default=None, help="frame number of --data (default: dataset.start)")
    ap.add_argument("--size", default="320x80", help="output panorama W x H (default 320x80; the paper: 640x160)")
    ap.add_argument("--num-indices", type=int, default=64, help="inverse-depth hypotheses D (default 64)")
    ap.add_argument("--scale", type=float, default=0.5, help="synthetic image scale of the 768x800 rig")
    ap.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--out", default="demo_out", help="folder for the PNGs")
    ap.add_argument("--model", nargs="?", const="omnimvs_c4_synthetic", default=None, metavar="CKPT",
                    help="run a trained network instead of the classical sweep: a checkpoint of fastsweep train or "
                         "a shipped model's name (bare --model: omnimvs_c4_synthetic). Its output size and D replace "
                         "--size/--num-indices; synthetic scenes are rendered for its rig (--scale is unused)")
    ap.add_argument("--image-scale", type=float, default=None,
                    help="--model with --data: resize the capture's images (default: to the model rig's image height)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.model:
        return _main_model(args)
    try:
        W, H = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        ap.error(f"--size: expected WxH such as 320x80, got {args.size!r}")
    D = args.num_indices
    t0 = time.time()
    gt = None
    if args.data:
        progress = Progress(6, args.quiet)
        cfg = os.path.join(args.data, "config.yaml") if os.path.isdir(args.data) else args.data
        rig = Rig.from_omnimvs_config(cfg)
        if rig.min_depth is None:
            rig.min_depth = 0.5
        imgs = load_omnimvs_images(rig, args.frame)
        images = torch.stack([torch.from_numpy(im).float() / 255 for im in imgs])
        masks = rig.valid_masks()
        images = images * masks[..., None]
        h = images.shape[1]
        stride = 1 << max(0, int(round(math.log2(max(h / 384, 1)))))
        progress.step(f"loaded {len(rig)} images")
        source = f"{cfg} (no ground truth)"
    else:
        from . import synthetic

        progress = Progress(6, args.quiet)
        frame = synthetic.make_frame(args.seed, scale=args.scale)
        rig, images, masks = frame.rig, frame.images, frame.masks
        gt = synthetic.ground_truth(frame.scene, H, W, D, rig.min_depth)
        stride = 2
        progress.step("rendered the synthetic scene")
        source = f"synthetic scene seed {args.seed} ({len(rig)} x {images.shape[1]}x{images.shape[2]} fisheye)"
    res = run_pipeline(rig, images, masks, H, W, D, stride=stride, device=args.device, progress=progress)
    files = write_pictures(args.out, images, res, D, gt)
    print(f"fastsweep demo: {source}; output {W}x{H}, D={D}, stride {stride}, device {args.device}, "
          f"{time.time() - t0:.1f}s")
    _print_measures(res, gt, D)
    print(f"\nwrote {len(files)} PNGs to {args.out}/ (overview.png has them all)")
    return 0
