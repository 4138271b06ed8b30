"""Pictures for a talk: the demo's and ``predict``'s panorama panels and the training curves.

Text, ticks, bars, legends and layout are matplotlib's (its Agg canvas, imported inside the
functions, so importing this module or ``fastsweep --help`` loads no plotting library; no pyplot,
so a user's own matplotlib state is left alone): real fonts with ∞, °, ĉ, rounded tick locators,
legends placed outside the axes — what hand-drawn OpenCV panels (Hershey fonts without those
glyphs, every tick and label placed by hand) did badly. A map's pixels are not resampled by it:
they are coloured here (:func:`colourise`, OpenCV's colour maps, the same function that colours
``predict``'s point clouds), enlarged by an integer factor and put on the canvas as they are, and
the colour bar is drawn from the same function, so a value has one colour in every picture.
Panels come back as BGR uint8 arrays, which callers write with ``cv2.imwrite``.

Fixed, stated ranges per quantity, the same for every frame and method (:func:`inverse_depth_scale`,
:func:`error_scale`, :func:`confidence_scale`, :func:`entropy_scale`):

- inverse depth over ``[0, q_max]`` (1/m), the bar ticked in metres of depth (∞, 10, 5, 2, 1 m, …
  placed at their inverse depths);
- index error over 0–5 % of the index range (larger errors saturate);
- confidence over 0–1; entropy over 0–ln D (nats).

Panorama panels carry the equirectangular grid's axes (SPEC §1, :func:`azimuth_ticks`,
:func:`elevation_ticks`): **azimuth** in degrees, 0° looking forward (+z), +90° right (+x),
−90° left (−x), ±180° back (−z), increasing to the right as the panorama is read;
**elevation** in degrees, positive up (−y, the rig frame's y points down): the top row is +φ_max.

Normals are coloured ``RGB = 0.5 − 0.5·n`` (rig frame, x right, y down, z forward;
:func:`normal_colours`): red grows as n points left (−x), green as it points up (−y), blue as it
points back towards a forward-looking viewer (−z); a wall straight ahead is (0.5, 0.5, 1) blue, the
floor (0.5, 1, 0.5) green. Each normals panel carries the key (:func:`normal_key`): the two
hemispheres of a unit sphere, seen looking forward (+z), coloured by their own normals.
"""

from __future__ import annotations

import math
import os
import textwrap
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from . import metrics

__all__ = ["colourise", "map_panel", "rgb_panel", "normals_panel", "stack_panels", "write_pictures",
           "frame_panels", "plot_curves", "curves_figure", "training_figures", "training_plots", "ColourScale",
           "inverse_depth_scale", "error_scale", "confidence_scale", "entropy_scale", "depth_ticks",
           "azimuth_ticks", "elevation_ticks", "normal_colours", "normal_key", "auto_zoom", "NAN_COLOUR",
           "inputs_picture", "camera_labels", "sheet_zoom"]

NAN_COLOUR = (0.78, 0.78, 0.78)  # RGB of pixels without a value (no estimate, no ground truth)
DPI = 100
# font sizes in points (at DPI 100 one point is 1.39 px)
TITLE_PT, LABEL_PT, TICK_PT = 15, 12, 11
# pixel layout of a panel: left (elevation axis), bottom (azimuth axis), right (bar or key)
LEFT_PX, BOTTOM_PX, RIGHT_PX, TOP_PAD_PX, TITLE_LINE_PX = 92, 66, 200, 12, 26
BAR_GAP_PX, BAR_W_PX = 18, 22  # the colour bar: its distance from the map, its width
MIN_MAP_PX = 1024  # a map is enlarged by an integer factor to at least this width (and at least 2x)
# An overview sheet (two columns of panels) is laid out to about slide width, so that its text,
# set in the points above, reads at that size when the sheet fills a slide: a sheet of the
# panels at MIN_MAP_PX would be 3000+ px wide, its text a third of its size on the slide.
SHEET_PX = 1920
SERIES_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


# -- colours -----------------------------------------------------------------------------------
def colourise(x: np.ndarray, lo: float, hi: float, cmap, nan_colour: Optional[Sequence[float]] = None) -> np.ndarray:
    """``x (H, W)`` coloured by the OpenCV colour map ``cmap`` over ``[lo, hi]`` (values outside
    clipped): ``(H, W, 3)`` BGR uint8. NaN takes the colour of ``lo``, or ``nan_colour`` (RGB in
    [0, 1]) when given."""
    import cv2

    x = np.asarray(x, np.float64)
    z = np.nan_to_num((x - lo) / max(hi - lo, 1e-12), nan=0.0).clip(0, 1)
    out = cv2.applyColorMap((z * 255).astype(np.uint8), cmap)
    if nan_colour is not None:
        out[np.isnan(x)] = _bgr255(nan_colour)
    return out


def _bgr255(rgb) -> np.ndarray:
    return (np.asarray(rgb, np.float64)[::-1] * 255).round().astype(np.uint8)


def normal_colours(n: np.ndarray) -> np.ndarray:
    """The colour of each normal: ``n (..., 3)`` (rig frame, unit length) -> RGB ``(..., 3)``
    float in [0, 1], ``0.5 − 0.5·n`` (see the module docstring); NaN normals -> :data:`NAN_COLOUR`."""
    n = np.asarray(n, np.float64)
    rgb = (0.5 - 0.5 * n).clip(0, 1)
    bad = ~np.isfinite(n).all(-1)
    rgb[bad] = NAN_COLOUR
    return rgb


def normal_key(size: int, hemisphere: int = -1) -> np.ndarray:
    """The normal-colour key: a unit sphere seen looking forward (+z), x to the right, y down,
    ``(size, size, 3)`` RGB float in [0, 1], white outside the disc. Pixel ``(row i, col j)`` at
    ``u = (j + ½ − size/2)/(size/2)``, ``v = (i + ½ − size/2)/(size/2)`` inside the disc shows
    :func:`normal_colours` of ``n = (u, v, hemisphere·√(1 − u² − v²))``: ``hemisphere = −1``
    the half facing the viewer (normals with n_z < 0, the surfaces a forward view sees), ``+1``
    the far half (n_z > 0)."""
    if hemisphere not in (-1, 1):
        raise ValueError(f"hemisphere: expected -1 or 1, got {hemisphere!r}")
    c = (np.arange(size) + 0.5 - size / 2) / (size / 2)
    u, v = np.meshgrid(c, c)
    r2 = u * u + v * v
    inside = r2 <= 1.0
    n = np.stack([u, v, hemisphere * np.sqrt(np.clip(1.0 - r2, 0, None))], -1)
    rgb = normal_colours(n)
    rgb[~inside] = 1.0
    return rgb


# -- fixed ranges --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ColourScale:
    """A quantity's fixed colour range: values over ``[lo, hi]`` coloured by the OpenCV colour
    map ``cmap``; the bar ticked at ``ticks`` (in the map's units) labelled ``tick_labels`` and
    titled ``label``."""

    lo: float
    hi: float
    cmap: int
    ticks: tuple
    tick_labels: tuple
    label: str


def _cv2_cmap(name: str) -> int:
    import cv2

    return getattr(cv2, f"COLORMAP_{name}")


def depth_ticks(q_max: float, min_gap: float = 0.08) -> tuple[list, list]:
    """Ticks of an inverse-depth bar over ``[0, q_max]`` (1/m) in metres of depth: ``(positions
    in 1/m, labels)``, ∞ at 0, the minimum depth ``1/q_max`` at the top, and between them the
    depths of the 1-2-5 series (…, 0.5, 1, 2, 5, 10, 20, … m) placed at their inverse depths, the
    nearest first, keeping those at least ``min_gap·q_max`` from every tick already placed."""
    if not q_max > 0 or not math.isfinite(q_max):
        raise ValueError(f"q_max: expected a positive inverse depth in 1/m, got {q_max!r}")
    ticks = {0.0: "∞", float(q_max): _metres(1.0 / q_max)}
    e0 = math.floor(math.log10(1.0 / q_max))
    nice = sorted({m * 10.0 ** e for e in range(e0, e0 + 6) for m in (1, 2, 5)})
    for d in nice:  # nearest first: they are the widest apart on the bar
        q = 1.0 / d
        if q < q_max and all(abs(q - t) >= min_gap * q_max for t in ticks):
            ticks[q] = _metres(d)
    pos = sorted(ticks)
    return pos, [ticks[p] for p in pos]


def _metres(d: float) -> str:
    return f"{d:.3g} m"


def inverse_depth_scale(q_max: Optional[float]) -> ColourScale:
    """Inverse depth over ``[0, q_max]`` (1/m), magma, the bar in metres of depth
    (:func:`depth_ticks`). ``q_max = None``: the map is in units of q_max (0–1) and the bar says so."""
    if q_max is None:
        t = tuple(i / 4 for i in range(5))
        return ColourScale(0.0, 1.0, _cv2_cmap("MAGMA"), t, tuple(f"{v:g}" for v in t),
                           "inverse depth / q_max")
    pos, lab = depth_ticks(q_max)
    return ColourScale(0.0, float(q_max), _cv2_cmap("MAGMA"), tuple(pos), tuple(lab),
                       "depth (colour linear in 1/depth)")


def error_scale() -> ColourScale:
    """Index error ``ε = 100/D·|d̂ − d*|`` over 0–5 % of the index range (inferno; more saturates)."""
    t = tuple(range(6))
    return ColourScale(0.0, 5.0, _cv2_cmap("INFERNO"), t, tuple(f"{v}" for v in t[:-1]) + ("≥5",),
                       "error (% of index range)")


def confidence_scale() -> ColourScale:
    """Confidence over 0–1 (viridis)."""
    t = tuple(i / 5 for i in range(6))
    return ColourScale(0.0, 1.0, _cv2_cmap("VIRIDIS"), t, tuple(f"{v:g}" for v in t), "confidence ĉ")


def entropy_scale(num_indices: int) -> ColourScale:
    """Entropy of the index distribution over 0–ln D nats (viridis), ``D = num_indices``."""
    hi = math.log(num_indices)
    t = [float(v) for v in range(int(math.floor(hi)) + 1) if hi - v >= 0.08 * hi]  # no label over ln D
    return ColourScale(0.0, hi, _cv2_cmap("VIRIDIS"), tuple(t) + (hi,),
                       tuple(f"{v:g}" for v in t) + (f"ln {num_indices}",), "entropy ĥ (nats)")


# -- the equirectangular axes -------------------------------------------------------------------
def _deg(a: float) -> str:
    """``a`` degrees rounded, signed (0 without a sign), with a true minus."""
    r = int(round(a))
    return (f"{r:+d}°" if r else "0°").replace("-", "−")


def azimuth_ticks(W: int, step_deg: float = 45.0) -> tuple[list, list]:
    """Azimuth ticks of a ``W``-wide panorama: ``(x positions in pixels, labels)``. The column of
    azimuth ``a`` is ``x = W/2 + a/180°·W/2`` (SPEC §1: ``lon(x) = (x − W/2)/(W/2)·π + π/2``,
    ``a = lon − π/2``); 0° looks forward (+z), +90° right (+x), −90° left, ±180° back. Ticks at
    the multiples of ``step_deg`` in [−180°, 180°): the image's right edge is half a pixel short of
    +180°, which is the left edge's −180° (labelled ±180°)."""
    angles = np.arange(-180.0, 180.0, step_deg)
    xs = [W / 2 + a / 180.0 * W / 2 for a in angles]
    labels = ["±180°" if a == -180 else _deg(a) for a in angles]
    return xs, labels


def elevation_ticks(H: int, phi_max_deg: float = 45.0, step_deg: Optional[float] = None) -> tuple[list, list]:
    """Elevation ticks of an ``H``-high panorama of half-height ``phi_max_deg``: ``(y positions in
    pixels, labels)``. Elevation is positive up, ``e = −lat`` with SPEC §1's ``lat(y) = (y −
    (H−1)/2)/((H−1)/2)·φ_max`` (row 0 looks up, at lat −φ_max), so ``y = (H−1)/2·(1 − e/φ_max)``.
    Ticks at the multiples of ``step_deg`` (default 15°, 30° beyond φ_max = 50°) in [−φ_max, φ_max]."""
    step = (15.0 if phi_max_deg <= 50 else 30.0) if step_deg is None else float(step_deg)
    k = int(math.floor(phi_max_deg / step + 1e-9))
    es = [i * step for i in range(k, -k - 1, -1)]
    ys = [(H - 1) / 2 * (1 - e / phi_max_deg) for e in es]
    return ys, [_deg(e) for e in es]


def auto_zoom(W: int) -> int:
    """The integer enlargement of a ``W``-wide map: at least 2, and enough for ``MIN_MAP_PX``."""
    return max(2, math.ceil(MIN_MAP_PX / max(int(W), 1)))


def sheet_zoom(W: int) -> int:
    """The integer enlargement of a ``W``-wide map in an overview sheet: the largest whose two
    columns of panels (the map, its axes and its bar or key) fit in ``SHEET_PX``; at least 1
    (a map wider than that keeps its pixels and the sheet grows past slide width)."""
    room = (SHEET_PX - 8) // 2 - LEFT_PX - RIGHT_PX  # one column's map; 8 px between the columns
    return max(1, room // max(int(W), 1))


# -- figures ------------------------------------------------------------------------------------
def _figure(width_px: int, height_px: int):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI, facecolor="white")


def _to_bgr(fig) -> np.ndarray:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., 2::-1])


def _wrap(title: str, width_px: int, pt: float = TITLE_PT) -> str:
    # DejaVu Sans averages about 0.6 em per character: wrap so that no title runs off the figure
    chars = max(10, int(width_px / (0.62 * pt * DPI / 72)))
    return "\n".join(textwrap.fill(part, chars) for part in title.split("\n"))


def _panel(title: str, H: int, W: int, zoom: Optional[int], phi_max_deg: Optional[float]):
    """A panel figure laid out in pixels: the title (wrapped to the figure's width) above, the map
    axes of ``zoom``·W by ``zoom``·H pixels (with the azimuth/elevation ticks when ``phi_max_deg``
    is given), room on the right (``RIGHT_PX``) for a bar or key: ``(fig, map axes, (fig w, fig
    h), (x0, y0, w, h) of the map in pixels from the bottom left)``."""
    s = auto_zoom(W) if zoom is None else int(zoom)
    if s < 1:
        raise ValueError(f"zoom: expected a positive integer, got {zoom!r}")
    mw, mh = s * W, s * H
    axes = phi_max_deg is not None
    left, bottom = (LEFT_PX, BOTTOM_PX) if axes else (12, 12)
    xlabel = _wrap("azimuth: 0° forward (+z), +90° right (+x), −90° left, ±180° back", mw + left, LABEL_PT)
    bottom += 20 * xlabel.count("\n") if axes else 0
    fw = left + mw + RIGHT_PX
    text = _wrap(title, fw - 16)
    top = TOP_PAD_PX + TITLE_LINE_PX * (text.count("\n") + 1) + 6
    fh = bottom + mh + top
    fig = _figure(fw, fh)
    fig.text(8 / fw, 1 - TOP_PAD_PX / fh, text, ha="left", va="top", fontsize=TITLE_PT)
    ax = fig.add_axes((left / fw, bottom / fh, mw / fw, mh / fh))
    if axes:
        # as many ticks as the enlarged map has room for: ~90 px per azimuth label, ~30 px per elevation
        xs, xl = azimuth_ticks(W, next((a for a in (45.0, 90.0) if mw * a / 360 >= 90), 180.0))
        steps = (15.0, 30.0, 45.0) if phi_max_deg <= 50 else (30.0, 45.0)
        ys, yl = elevation_ticks(H, phi_max_deg,
                                 next((e for e in steps if mh * e / (2 * phi_max_deg) >= 30), 90.0))
        ax.set_xticks(xs, xl, fontsize=TICK_PT)
        ax.set_yticks(ys, yl, fontsize=TICK_PT)
        ax.set_xlabel(xlabel, fontsize=LABEL_PT)
        ax.set_ylabel("elevation (+ up)" if mh >= 140 else "elev.", fontsize=LABEL_PT)
    else:
        ax.set_xticks([])
        ax.set_yticks([])
    return fig, ax, (fw, fh), (left, bottom, mw, mh)


def _frame_outside(ax) -> None:
    # the axes' frame just outside the image, so that no line covers the map's edge pixels
    for sp in ax.spines.values():
        sp.set_position(("outward", 1.0))


def _show(ax, rgb: np.ndarray, rect) -> None:
    """The map ``rgb (H, W, 3)`` uint8 placed pixel for pixel in the axes ``ax`` at ``rect``
    (``(x0, y0, w, h)`` pixels from the figure's bottom left, ``w, h`` integer multiples of ``W,
    H``): enlarged here by repeating pixels and put on the canvas as it is, so that no resampling
    blends a map's pixels (the axes, transparent, carry only the frame and the ticks)."""
    H, W = rgb.shape[:2]
    x0, y0, w, h = rect
    big = np.repeat(np.repeat(rgb, h // H, 0), w // W, 1)
    _frame_outside(ax)
    ax.patch.set_alpha(0.0)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.figure.figimage(big, xo=x0, yo=y0, origin="upper", zorder=1)


def map_panel(x: np.ndarray, title: str, lo: float, hi: float, cmap, *, ticks: Optional[Sequence[float]] = None,
              tick_labels: Optional[Sequence[str]] = None, bar_label: str = "", phi_max_deg: Optional[float] = 45.0,
              zoom: Optional[int] = None) -> np.ndarray:
    """A panel of the map ``x (H, W)`` (float; NaN drawn in :data:`NAN_COLOUR`) coloured by
    :func:`colourise` over the fixed range ``[lo, hi]``: title above, the map enlarged ``zoom``
    times (default :func:`auto_zoom`), the panorama's azimuth/elevation axes (``phi_max_deg``;
    ``None``: no axes), and a colour bar on the right ticked at ``ticks`` (default: 6 even steps)
    labelled ``tick_labels`` and titled ``bar_label``. Returns a BGR uint8 image."""
    x = np.asarray(x, np.float64)
    H, W = x.shape
    fig, ax, (fw, fh), rect = _panel(title, H, W, zoom, phi_max_deg)
    x0, y0, mw, mh = rect
    _show(ax, colourise(x, lo, hi, cmap, NAN_COLOUR)[..., ::-1], rect)
    bar = fig.add_axes(((x0 + mw + BAR_GAP_PX) / fw, y0 / fh, BAR_W_PX / fw, mh / fh))
    ramp = np.linspace(hi, lo, max(mh, 2))[:, None].repeat(2, 1)
    bar.imshow(colourise(ramp, lo, hi, cmap)[..., ::-1], aspect="auto", interpolation="nearest",
               extent=(0, 1, lo, hi))
    bar.set_ylim(lo, hi)
    bar.set_xticks([])
    bar.yaxis.tick_right()
    bar.yaxis.set_label_position("right")
    ticks = list(np.linspace(lo, hi, 6)) if ticks is None else list(ticks)
    labels = [f"{t:.3g}" for t in ticks] if tick_labels is None else list(tick_labels)
    # a short bar keeps the ends and, from the top down, the ticks at least 16 px from those kept
    px = mh / max(hi - lo, 1e-12)
    keep = {0, len(ticks) - 1}
    for i in range(len(ticks) - 2, 0, -1):
        if all(abs(ticks[i] - ticks[j]) * px >= 16 for j in keep):
            keep.add(i)
    keep = sorted(keep)
    bar.set_yticks([ticks[i] for i in keep], [labels[i] for i in keep], fontsize=TICK_PT)
    if bar_label:
        bar.set_ylabel(_wrap(bar_label, mh, LABEL_PT), fontsize=LABEL_PT)
    return _to_bgr(fig)


def _scale_panel(x, title: str, scale: ColourScale, **kw) -> np.ndarray:
    return map_panel(x, title, scale.lo, scale.hi, scale.cmap, ticks=scale.ticks, tick_labels=scale.tick_labels,
                     bar_label=scale.label, **kw)


def rgb_panel(img: np.ndarray, title: str, *, phi_max_deg: Optional[float] = 45.0,
              zoom: Optional[int] = None) -> np.ndarray:
    """A panel of the RGB panorama ``img (H, W, 3)`` in [0, 1] (NaN in :data:`NAN_COLOUR`): title
    above, enlarged ``zoom`` times, azimuth/elevation axes (``phi_max_deg``; ``None``: none).
    Returns a BGR uint8 image."""
    img = np.asarray(img, np.float64)
    H, W = img.shape[:2]
    fig, ax, _, rect = _panel(title, H, W, zoom, phi_max_deg)
    _show(ax, _rgb8(img), rect)
    return _to_bgr(fig)


def _rgb8(img: np.ndarray) -> np.ndarray:
    img = np.where(np.isfinite(img), img, np.asarray(NAN_COLOUR))
    return (img.clip(0, 1) * 255).round().astype(np.uint8)


def normals_panel(n: np.ndarray, title: str, *, phi_max_deg: Optional[float] = 45.0,
                  zoom: Optional[int] = None) -> np.ndarray:
    """A panel of the normals ``n (H, W, 3)`` (rig frame; NaN where there are none) coloured by
    :func:`normal_colours`, with azimuth/elevation axes and the key (:func:`normal_key`, both
    hemispheres, their axes labelled) on the right. Returns a BGR uint8 image."""
    n = np.asarray(n, np.float64)
    H, W = n.shape[:2]
    fig, ax, (fw, fh), rect = _panel(title, H, W, zoom, phi_max_deg)
    x0, y0, mw, mh = rect
    _show(ax, _rgb8(normal_colours(n)), rect)
    # the two discs in the right margin, each headed by its half and with its axes named around it:
    # stacked when the map is tall enough, side by side (smaller) when not
    r0, label_px = x0 + mw + 12, 17  # where the margin starts; the height of one line of key text
    if mh >= 250:
        d = int(min(mh / 2 - 56, RIGHT_PX - 90))
        cx = r0 + 32 + d / 2
        spots = [(cx, y0 + mh - i * mh / 2 - 2 * label_px - 2 - d / 2) for i in range(2)]
        heads = ("front half, n_z < 0", "back half, n_z > 0")
    else:
        d = int(max(24, min(40, mh - 4 * label_px)))
        cy = y0 + mh / 2 - label_px / 2
        spots = [(r0 + 22 + d / 2, cy), (r0 + 82 + 1.5 * d, cy)]
        heads = ("n_z < 0", "n_z > 0")
    for (cx, cy), hemi, head in zip(spots, (-1, 1), heads):
        k = fig.add_axes(((cx - d / 2) / fw, (cy - d / 2) / fh, d / fw, d / fh))
        k.imshow(normal_key(d, hemi), interpolation="bilinear", extent=(-1, 1, 1, -1))
        k.set_axis_off()
        kw = dict(fontsize=TICK_PT - 1, transform=k.transAxes)
        k.text(1.05, 0.5, "+x", ha="left", va="center", **kw)
        k.text(-0.05, 0.5, "−x", ha="right", va="center", **kw)
        k.text(0.5, -0.03, "+y (down)" if d >= 60 else "+y", ha="center", va="top", **kw)
        k.text(0.5, 1.03, "−y (up)" if d >= 60 else "−y", ha="center", va="bottom", **kw)
        k.text(0.5, 1.03 + label_px / d, head, ha="center", va="bottom", fontweight="bold", **kw)
    d_mid = (spots[0][0] + spots[-1][0]) / 2
    fig.text(d_mid / fw, (y0 - 10) / fh, "RGB = 0.5 − 0.5·n\n(x right, y down, z forward)",
             ha="center", va="top", fontsize=TICK_PT - 1)
    return _to_bgr(fig)


def inputs_picture(images: np.ndarray, labels: Sequence[str], max_side: int = 640,
                   min_side: int = 360) -> np.ndarray:
    """The input images ``(K, h, w, 3)`` uint8 RGB in a grid of two columns, each titled by its
    label: larger ones shrunk to ``max_side`` px, smaller ones enlarged by an integer factor to at
    least ``min_side`` (pixels repeated). Returns a BGR uint8 image."""
    import cv2

    K, h, w = images.shape[:3]
    side = max(h, w)
    f = max_side / side if side > max_side else float(max(1, math.ceil(min_side / side)))
    cw, ch = int(round(w * f)), int(round(h * f))
    cols = 2 if K > 1 else 1
    rows = math.ceil(K / cols)
    wrapped = [_wrap(t, cw, LABEL_PT) for t in labels]
    title_px = 14 + 20 * max(t.count("\n") + 1 for t in wrapped)
    gap = 16
    fw, fh = cols * cw + (cols + 1) * gap, rows * (ch + title_px) + (rows + 1) * gap // 2
    fig = _figure(fw, fh)
    for k in range(K):
        r, c = divmod(k, cols)
        x0 = gap + c * (cw + gap)
        y0 = fh - (gap // 2 + (r + 1) * (ch + title_px) + r * gap // 2)
        ax = fig.add_axes((x0 / fw, y0 / fh, cw / fw, ch / fh))
        _frame_outside(ax)
        ax.patch.set_alpha(0.0)
        im = (cv2.resize(images[k], (cw, ch), interpolation=cv2.INTER_AREA) if f < 1 else
              np.repeat(np.repeat(images[k], int(f), 0), int(f), 1))
        fig.figimage(im, xo=x0, yo=y0, origin="upper", zorder=1)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.text(x0 / fw, (y0 + ch + 6) / fh, wrapped[k], ha="left", va="bottom", fontsize=LABEL_PT)
    return _to_bgr(fig)


def camera_labels(K: int, h: int, w: int, rig=None) -> list:
    """The titles of ``K`` input images of ``h × w`` pixels: ``cam k · w×h px`` and, with ``rig``
    (a :class:`fastsweep.cameras.Rig`), the azimuth (and elevation, when not 0) its optical axis
    faces in the panorama's terms (:func:`azimuth_ticks`), its position in the rig frame, and its
    image file when the rig knows it."""
    labels = []
    for k in range(K):
        text = f"cam {k} · {w}×{h} px"
        if rig is not None:
            axis = rig.rotations[k][:, 2].tolist()  # the optical axis (camera +z) in the rig frame
            az = math.degrees(math.atan2(axis[0], axis[2]))
            el = math.degrees(math.atan2(-axis[1], math.hypot(axis[0], axis[2])))
            t = [round(v, 2) + 0.0 for v in rig.translations[k].tolist()]  # + 0.0: no "−0.00"
            text += f"\nfaces azimuth {_deg(az)}" + (f", elevation {_deg(el)}" if round(el) else "")
            text += f"\nat x {t[0]:+.2f}, y {t[1]:+.2f}, z {t[2]:+.2f} m".replace("-", "−")
            if getattr(rig, "image_paths", None):
                text += "\n" + "/".join(rig.image_paths[k].replace(os.sep, "/").split("/")[-2:])
        labels.append(text)
    return labels


def stack_panels(panels: list, columns: int = 1) -> np.ndarray:
    """Panels (BGR uint8 images of any sizes) on white, ``columns`` to a row (filled row by row),
    each left-aligned in its cell."""
    if columns < 1:
        raise ValueError(f"columns: expected at least 1, got {columns}")
    cols = [panels[c::columns] for c in range(columns)]
    widths = [max(p.shape[1] for p in col) if col else 0 for col in cols]
    rows = [panels[r:r + columns] for r in range(0, len(panels), columns)]
    out = []
    for row in rows:
        h = max(p.shape[0] for p in row)
        cells = [np.pad(p, ((0, h - p.shape[0] + 8), (0, widths[c] - p.shape[1] + (8 if c < columns - 1 else 0)),
                            (0, 0)), constant_values=255) for c, p in enumerate(row)]
        line = np.concatenate(cells, 1)
        out.append(np.pad(line, ((0, 0), (0, sum(widths) + 8 * (columns - 1) - line.shape[1]), (0, 0)),
                          constant_values=255))
    return np.concatenate(out, 0)


def write_pictures(out_dir: str, images: torch.Tensor, res: dict, D: int, gt: dict | None = None, *,
                   q_max: Optional[float] = None, phi_max_deg: float = 45.0, rig=None,
                   zoom: Optional[int] = None) -> list[str]:
    """The demo's PNGs in ``out_dir``: ``inputs.png`` (``images (K, h, w, 3)`` in [0, 1], each
    camera titled with its index and size, and with ``rig`` its viewing direction and position),
    a panel per map of ``res`` (``out``: a ``SoftArgmaxOutput`` of ``(1, H, W)`` maps, ``panorama
    (3, H, W)``, optional ``normals (3, H, W)`` and ``normals_source``) and of the ground truth
    ``gt`` (:func:`fastsweep.synthetic.ground_truth`), and ``overview.png`` with them all in two
    columns. ``q_max`` (1/m, the inverse depth of index D−1) puts the depth maps in metres; without
    it they are in units of q_max. Ranges are fixed (module docstring). Returns the paths written."""
    import cv2

    os.makedirs(out_dir, exist_ok=True)
    written = []

    def save(name, img):
        path = os.path.join(out_dir, name)
        if not cv2.imwrite(path, img):
            raise OSError(f"{path}: could not write the PNG")
        written.append(path)

    ims = (images.detach().cpu().numpy().clip(0, 1) * 255).round().astype(np.uint8)
    save("inputs.png", inputs_picture(ims, camera_labels(*ims.shape[:3], rig=rig)))
    out = res["out"]
    unit = (q_max if q_max is not None else 1.0) / (D - 1)  # inverse depth per index step
    inv = out.index[0].detach().cpu().double().numpy() * unit
    conf = out.confidence[0].detach().cpu().numpy()
    ent = out.entropy[0].detach().cpu().numpy()
    pano = res["panorama"].detach().permute(1, 2, 0).cpu().numpy()
    depth = inverse_depth_scale(q_max)
    maps = {"panorama.png": (rgb_panel, pano, "stitched panorama (the cameras resampled at the estimated depth)"),
            "inverse_depth.png": (_scale_panel, inv, "inverse depth (estimated)", depth)}
    if gt is not None:
        g = np.where(gt["valid"].numpy(), gt["index"].double().numpy() * unit, np.nan)
        err = metrics.percent_error(out.index[0].detach().cpu(), gt["index"], D).numpy()
        err = np.where(gt["valid"].numpy(), err, np.nan)
        maps["gt_inverse_depth.png"] = (_scale_panel, g, "inverse depth (ground truth)", depth)
        maps["error.png"] = (_scale_panel, err, "index error ε = 100/D·|d̂ − d*|", error_scale())
    maps["confidence.png"] = (_scale_panel, conf, "confidence ĉ", confidence_scale())
    maps["entropy.png"] = (_scale_panel, ent, f"entropy ĥ of the index distribution (D = {D})", entropy_scale(D))
    if res.get("normals") is not None:
        n = res["normals"].detach().permute(1, 2, 0).cpu().numpy()
        maps["normals.png"] = (normals_panel, n, f"normals ({res.get('normals_source', 'predicted')})")
    if gt is not None:
        maps["gt_normals.png"] = (normals_panel, gt["normals"].permute(1, 2, 0).numpy(), "normals (ground truth)")
    # two columns, estimate beside what it is judged by: panorama | error, estimate | truth, ĉ | ĥ, …
    order = ["panorama.png", "error.png", "inverse_depth.png", "gt_inverse_depth.png", "confidence.png",
             "entropy.png", "normals.png", "gt_normals.png"]
    panels, sheet = _draw_panels(maps, [k for k in order if k in maps], inv.shape[1], phi_max_deg, zoom)
    for name, p in panels.items():
        save(name, p)
    save("overview.png", sheet)
    return written


def _draw_panels(maps: dict, order: list, W: int, phi_max_deg: float, zoom: Optional[int]):
    """``maps = {file name: (panel function, map, title, *its scale)}`` drawn as panels at
    ``zoom`` (None: :func:`auto_zoom`), and the overview sheet of those in ``order`` in two
    columns, its panels drawn again at :func:`sheet_zoom` where that differs: ``(panels,
    sheet)``, BGR uint8 images."""
    def draw(z):
        return {name: fn(x, title, *scale, phi_max_deg=phi_max_deg, zoom=z)
                for name, (fn, x, title, *scale) in maps.items()}

    panels = draw(zoom)
    z = sheet_zoom(W)
    small = panels if z == (auto_zoom(W) if zoom is None else zoom) else draw(z)
    return panels, stack_panels([small[k] for k in order], columns=2)


def frame_panels(pred: dict, panorama: torch.Tensor, q_max: float, *, phi_max_deg: float = 45.0,
                 zoom: Optional[int] = None) -> dict:
    """``predict``'s panels of one frame: ``{file name: BGR uint8 image}`` for the panorama
    ``(3, H, W)``, inverse depth over ``[0, q_max]`` (1/m, the bar in metres), confidence over
    ``[0, 1]`` and normals (with their key) of ``pred`` (:func:`fastsweep.inference.predict_frame`'s
    dict), plus ``overview.png`` (two columns). The same fixed ranges as the demo's pictures."""
    inv = pred["inverse_depth"].detach().cpu().double().numpy()
    conf = pred["confidence"].detach().cpu().numpy()
    normals = pred["normals"].detach().permute(1, 2, 0).cpu().numpy()
    pano = panorama.detach().permute(1, 2, 0).cpu().numpy()
    src = "normal head" if pred["normals_source"] == "head" else "11×11 plane fit"
    maps = {
        "panorama.png": (rgb_panel, pano, "panorama (the cameras resampled at the predicted depth)"),
        "inverse_depth.png": (_scale_panel, inv, "inverse depth (predicted)", inverse_depth_scale(q_max)),
        "confidence.png": (_scale_panel, conf, "confidence ĉ", confidence_scale()),
        "normals.png": (normals_panel, normals, f"normals ({src})"),
    }
    order = ["panorama.png", "confidence.png", "inverse_depth.png", "normals.png"]
    panels, sheet = _draw_panels(maps, order, inv.shape[1], phi_max_deg, zoom)
    return {**panels, "overview.png": sheet}


# -- curves -------------------------------------------------------------------------------------
def _clean(xs, ys, log_y: bool) -> list:
    out = []
    for x, y in zip(xs, ys):
        if x is None or y is None:
            continue
        x, y = float(x), float(y)
        if math.isfinite(x) and math.isfinite(y) and (not log_y or y > 0):
            out.append((x, y))
    return out


def _draw_series(ax, series: dict, log_y: bool, ylabel: Optional[str], xlabel: str, title: str) -> None:
    from matplotlib.ticker import MaxNLocator

    pts = {k: _clean(*v, log_y) for k, v in series.items()}
    xs = [x for p in pts.values() for x, _ in p]
    for j, (name, p) in enumerate(pts.items()):
        if not p:
            continue
        x, y = zip(*p)
        few = len(p) <= 25
        ax.plot(x, y, color=SERIES_COLOURS[j % len(SERIES_COLOURS)], lw=2.0, marker="o" if few else None,
                ms=7 if len(p) <= 5 else 5, label=f"{name}  (last {y[-1]:.4g})")
    if log_y:
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(nbins=8, steps=[1, 2, 5, 10], integer=True))
    if xs and max(xs) - min(xs) < 1:  # one step: a window around it, not a zero-width axis
        ax.set_xlim(min(xs) - 1, max(xs) + 1)
    elif xs:
        pad = 0.03 * (max(xs) - min(xs))
        ax.set_xlim(min(xs) - pad, max(xs) + pad)
    ax.margins(y=0.12)
    ax.grid(True, color="#dddddd", lw=0.8)
    ax.set_axisbelow(True)
    ax.tick_params(labelsize=TICK_PT)
    if xlabel:
        ax.set_xlabel(xlabel, fontsize=LABEL_PT)
    if ylabel:
        ax.set_ylabel(ylabel, fontsize=LABEL_PT)
    ax.set_title(title, fontsize=LABEL_PT + 1, loc="left")
    if any(pts.values()):
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, frameon=False,
                  fontsize=TICK_PT)
    else:
        ax.text(0.5, 0.5, "no finite values yet", ha="center", va="center", transform=ax.transAxes,
                fontsize=LABEL_PT, color="#888888")


def curves_figure(series: dict, title: str, xlabel: str = "step", log_y: bool = False, size=(1200, 600), *,
                  ylabel: Optional[str] = None):
    """A line plot of ``series = {name: (xs, ys)}`` (None and non-finite values skipped; with
    ``log_y`` also values <= 0): axis labels, rounded ticks (integer steps), the legend with each
    series' last value outside the axes, markers on series of at most 25 points (larger at most
    5), and a window of ±1 step around a single step. ``size`` in pixels. Returns the matplotlib
    ``Figure`` (Agg; no pyplot)."""
    fig = _figure(*size)
    fig.set_layout_engine("constrained")
    ax = fig.add_subplot(1, 1, 1)
    _draw_series(ax, series, log_y, ylabel, xlabel, title)
    return fig


def _save(path: str, fig) -> str:
    import cv2

    if not cv2.imwrite(path, _to_bgr(fig)):
        raise OSError(f"{path}: could not write the PNG")
    return path


def plot_curves(path: str, series: dict, title: str, xlabel: str = "step", log_y: bool = False,
                size=(1200, 600), *, ylabel: Optional[str] = None) -> str:
    """:func:`curves_figure` written as a PNG at ``path``. Returns ``path``."""
    return _save(path, curves_figure(series, title, xlabel, log_y, size, ylabel=ylabel))


# validation measures by panel: (title, y label, {key: legend name}); units as in metrics.index_errors
VAL_PANELS = (
    ("index error", "% of the index range", {"mae": "MAE", "rms": "RMS"}),
    ("pixels with a large error", "% of valid pixels", {"over1": "ε > 1", "over3": "ε > 3", "over5": "ε > 5"}),
    ("confidence ranking (lower is better)", "AUC", {"auc_conf": "AUC of ĉ", "opt_auc": "OptAUC"}),
    ("normal head", "mean angle (°)", {"normal_deg": "mean angle"}),
)


def training_figures(rows: list) -> dict:
    """``{"loss.png": Figure, "val.png": Figure}`` from the rows of a run's ``metrics.jsonl``
    (each only when the rows have its kind): the training loss and its terms on one axes (a term
    equal to the loss throughout is drawn once, as the loss), and the validation measures of
    :data:`VAL_PANELS` one axes per unit, the steps shared."""
    figs = {}
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    if train:
        keys = [k for k in train[-1] if k.startswith("loss") or k in ("conf", "ent", "normal")]
        steps = [r["step"] for r in train]
        total = [r.get("loss") for r in train]
        same = [k for k in keys if k != "loss" and [r.get(k) for r in train] == total]
        series = {}
        for k in keys:
            if k in same:
                continue
            name = f"loss (= {same[0]} term)" if k == "loss" and same else k
            series[name] = (steps, [r.get(k) for r in train])
        figs["loss.png"] = curves_figure(series, "training loss (mean over each logging window)", ylabel="loss")
    groups = [(t, yl, {k: n for k, n in names.items() if k in val[-1]}) for t, yl, names in VAL_PANELS] if val else []
    groups = [g for g in groups if g[2]]
    if groups:
        fig = _figure(1200, 70 + 270 * len(groups))
        fig.set_layout_engine("constrained")
        fig.suptitle(f"validation measures ({len(val)} evaluation{'s' if len(val) != 1 else ''})",
                     fontsize=TITLE_PT, x=0.01, ha="left")
        axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
        for i, (ax, (t, yl, names)) in enumerate(zip(axes, groups)):
            _draw_series(ax, {n: ([r["step"] for r in val], [r.get(k) for r in val]) for k, n in names.items()},
                         False, yl, "step" if i == len(groups) - 1 else "", t)
        figs["val.png"] = fig
    return figs


def training_plots(out: str, rows: list) -> None:
    """``loss.png`` and ``val.png`` (:func:`training_figures`) in ``out`` from the rows of a run's
    ``metrics.jsonl``. Without matplotlib or OpenCV nothing is drawn: a machine without them still
    trains."""
    try:
        import cv2  # noqa: F401
        import matplotlib  # noqa: F401
    except ImportError:
        return
    for name, fig in training_figures(rows).items():
        _save(os.path.join(out, name), fig)
