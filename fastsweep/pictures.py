"""Pictures: colour-mapped panels with titles and bars, the demo's and predict's PNGs, the
training curves (OpenCV drawing; no plotting library)."""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from . import metrics

__all__ = ["colourise", "map_panel", "rgb_panel", "stack_panels", "write_pictures", "frame_panels",
           "plot_curves", "training_plots"]


def colourise(x: np.ndarray, lo: float, hi: float, cmap) -> np.ndarray:
    """``x (H, W)`` coloured by the OpenCV colour map ``cmap`` over ``[lo, hi]`` (NaN as ``lo``):
    ``(H, W, 3)`` BGR uint8."""
    import cv2

    z = np.nan_to_num((x - lo) / max(hi - lo, 1e-12), nan=0.0).clip(0, 1)
    return cv2.applyColorMap((z * 255).astype(np.uint8), cmap)


def map_panel(x: np.ndarray, title: str, lo: float, hi: float, cmap) -> np.ndarray:
    """A panel of the map ``x (H, W)`` coloured over [lo, hi]: title above, a colour bar with
    its range on the right."""
    import cv2

    img = colourise(x, lo, hi, cmap)
    h, w = img.shape[:2]
    bar_w, pad = 14, 56
    canvas = np.full((h + 22, w + bar_w + pad, 3), 255, np.uint8)
    canvas[22:, :w] = img
    ramp = np.linspace(1, 0, h)[:, None].repeat(bar_w, 1)
    canvas[22:, w + 4:w + 4 + bar_w] = colourise(ramp, 0, 1, cmap)
    cv2.putText(canvas, title, (2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for val, y in ((hi, 32), (lo, h + 18)):
        cv2.putText(canvas, f"{val:.3g}", (w + bar_w + 6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return canvas


def rgb_panel(img: np.ndarray, title: str) -> np.ndarray:
    """A panel of the RGB image ``img (H, W, 3)`` in [0, 1], title above: BGR uint8."""
    import cv2

    h, w = img.shape[:2]
    canvas = np.full((h + 22, w + 70, 3), 255, np.uint8)
    canvas[22:, :w] = cv2.cvtColor((img.clip(0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    cv2.putText(canvas, title, (2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_pictures(out_dir: str, images: torch.Tensor, res: dict, D: int, gt: dict | None = None) -> list[str]:
    """The demo's PNGs in ``out_dir``: ``inputs.png`` (``images (K, h, w, 3)`` in [0, 1]), a panel
    per map of ``res`` (``out``: a ``SoftArgmaxOutput`` of ``(1, H, W)`` maps, ``panorama (3, H,
    W)``, optional ``normals (3, H, W)`` and ``normals_source``) and of the ground truth ``gt``
    (:func:`fastsweep.synthetic.ground_truth`), and ``overview.png`` with them all. Returns the
    paths written."""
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
        "panorama.png": rgb_panel(pano, "stitched panorama (resampled at the predicted depth)"),
        "inverse_depth.png": map_panel(inv, "inverse depth / q_max", 0, 1, cv2.COLORMAP_MAGMA),
    }
    if gt is not None:
        g = np.where(gt["valid"].numpy(), gt["index"].numpy() / (D - 1), np.nan)
        err = metrics.percent_error(out.index[0].cpu(), gt["index"], D).numpy()
        panels["gt_inverse_depth.png"] = map_panel(g, "ground truth inverse depth", 0, 1, cv2.COLORMAP_MAGMA)
        panels["error.png"] = map_panel(err, "error (% of range)", 0, 5, cv2.COLORMAP_INFERNO)
    panels["confidence.png"] = map_panel(conf, "confidence c_hat", lo_c, hi_c, cv2.COLORMAP_VIRIDIS)
    panels["entropy.png"] = map_panel(ent, "entropy h_hat", 0, math.log(D), cv2.COLORMAP_VIRIDIS)
    if res.get("normals") is not None:
        n = res["normals"].permute(1, 2, 0).cpu().numpy()
        panels["normals.png"] = rgb_panel(np.nan_to_num(0.5 - 0.5 * n, nan=1.0),
                                           f"normals ({res.get('normals_source', 'predicted')})")
    if gt is not None:
        panels["gt_normals.png"] = rgb_panel(0.5 - 0.5 * gt["normals"].permute(1, 2, 0).numpy(),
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


def frame_panels(pred: dict, panorama: torch.Tensor, q_max: float) -> dict:
    """``predict``'s panels of one frame: ``{file name: BGR uint8 image}`` for the panorama
    ``(3, H, W)``, inverse depth over ``[0, q_max]`` (1/m), confidence over ``[0, 1]`` and normals
    of ``pred`` (:func:`fastsweep.inference.predict_frame`'s dict), plus ``overview.png``."""
    import cv2

    inv = pred["inverse_depth"].cpu().numpy()
    conf = pred["confidence"].cpu().numpy()
    normals = pred["normals"].permute(1, 2, 0).cpu().numpy()
    pano = panorama.permute(1, 2, 0).cpu().numpy()
    src = "normal head" if pred["normals_source"] == "head" else "11x11 plane fit"
    panels = {
        "panorama.png": rgb_panel(pano, "panorama at the predicted depth"),
        "inverse_depth.png": map_panel(inv, "inverse depth (1/m)", 0.0, q_max, cv2.COLORMAP_MAGMA),
        "confidence.png": map_panel(conf, "confidence c_hat", 0.0, 1.0, cv2.COLORMAP_VIRIDIS),
        "normals.png": rgb_panel(np.nan_to_num(0.5 - 0.5 * normals, nan=1.0), f"normals ({src})"),
    }
    panels["overview.png"] = stack_panels(list(panels.values()))
    return panels


def plot_curves(path: str, series: dict, title: str, xlabel: str = "step", log_y: bool = False,
                size=(720, 420)) -> str:
    """A line plot PNG drawn with cv2 (no matplotlib): ``series = {name: (xs, ys)}``."""
    import cv2
    import numpy as np

    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 34, 44
    colours = [(180, 90, 30), (40, 130, 230), (60, 160, 60), (40, 40, 200), (150, 60, 150), (30, 170, 170)]
    pts = {k: [(float(x), float(y)) for x, y in zip(*v) if y is not None and math.isfinite(float(y))
               and (not log_y or float(y) > 0)] for k, v in series.items()}
    allp = [p for v in pts.values() for p in v]
    cv2.putText(img, title, (left, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if not allp:
        cv2.imwrite(path, img)
        return path
    tf = (lambda y: math.log10(y)) if log_y else (lambda y: y)
    xs, ys = [p[0] for p in allp], [tf(p[1]) for p in allp]
    x0, x1 = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    y0, y1 = min(ys), max(ys)
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def px(x, y):
        return (int(left + (x - x0) / (x1 - x0) * (W - left - right)),
                int(H - bottom - (tf(y) - y0) / (y1 - y0) * (H - top - bottom)))

    cv2.rectangle(img, (left, top), (W - right, H - bottom), (0, 0, 0), 1)
    for i in range(5):
        fy = y0 + (y1 - y0) * i / 4
        yy = int(H - bottom - i / 4 * (H - top - bottom))
        cv2.line(img, (left - 4, yy), (left, yy), (0, 0, 0), 1)
        label = f"{10 ** fy:.3g}" if log_y else f"{fy:.3g}"
        cv2.putText(img, label, (4, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        fx = x0 + (x1 - x0) * i / 4
        xx = int(left + i / 4 * (W - left - right))
        cv2.line(img, (xx, H - bottom), (xx, H - bottom + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{fx:.4g}", (xx - 14, H - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(img, xlabel, (W // 2 - 14, H - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for j, (name, p) in enumerate(pts.items()):
        c = colours[j % len(colours)]
        if len(p) > 1:
            cv2.polylines(img, [np.array([px(x, y) for x, y in p], np.int32)], False, c, 2, cv2.LINE_AA)
        elif p:
            cv2.circle(img, px(*p[0]), 3, c, -1)
        cv2.putText(img, name, (W - right - 150, top + 16 + 16 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1,
                    cv2.LINE_AA)
    cv2.imwrite(path, img)
    return path


def training_plots(out: str, rows: list) -> None:
    """``loss.png`` and ``val.png`` in ``out`` from the rows of a run's ``metrics.jsonl``."""
    try:
        import cv2  # noqa: F401
    except ImportError:  # plots are a convenience: a machine without OpenCV still trains
        return
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    if train:
        keys = [k for k in train[-1] if k.startswith("loss") or k in ("conf", "ent", "normal")]
        plot_curves(os.path.join(out, "loss.png"),
                    {k: ([r["step"] for r in train], [r.get(k) for r in train]) for k in keys}, "training loss")
    if val:
        keys = [k for k in ("mae", "rms", "over1", "over3", "auc_conf", "normal_deg") if k in val[-1]]
        plot_curves(os.path.join(out, "val.png"),
                    {k: ([r["step"] for r in val], [r.get(k) for r in val]) for k in keys},
                    "validation (MAE, RMS, >1/3 % in % of D; AUC; normal angle deg)")
