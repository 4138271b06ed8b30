"""The pictures (fastsweep.pictures): fixed ranges, the depth bar in metres, the equirect axes,
the normal key, the curves, the sizes — checked on the pixels the functions return."""

import math
import re
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

pytest.importorskip("matplotlib")

from fastsweep import pictures as P  # noqa: E402
from fastsweep.geometry import equirect_rays  # noqa: E402


def map_box(img: np.ndarray, H: int, W: int, zoom: int):
    """``(top, left)`` of the map in a panel of an ``H × W`` map enlarged ``zoom`` times (rows
    and columns from the top left): the panel's pixel layout."""
    return img.shape[0] - P.BOTTOM_PX - zoom * H, P.LEFT_PX


def map_pixel(img, i, j, H, W, zoom):
    top, left = map_box(img, H, W, zoom)
    return img[top + int((i + 0.5) * zoom), left + int((j + 0.5) * zoom)]


def dark_runs(line: np.ndarray, lo: int, hi: int, level: int = 100) -> list:
    """Centres of the runs of dark pixels (all channels < ``level``) of ``line (N, 3)`` in [lo, hi)."""
    idx = [i for i in np.where(line.max(-1) < level)[0] if lo <= i < hi]
    runs, start = [], None
    for a, b in zip([None] + idx, idx + [None]):  # (previous, current) dark pixel
        if a is not None and (b is None or b != a + 1):
            runs.append((start + a) / 2)
        if b is not None and (a is None or b != a + 1):
            start = b
    return runs


def degrees(label: str) -> float:
    return -180.0 if label == "±180°" else float(label.replace("−", "-").rstrip("°"))


# -- fixed ranges -------------------------------------------------------------------------------
def _demo_inputs(H, W, D, peak):
    """``res`` and ``gt`` for write_pictures whose maps hold the same values except one pixel, which
    holds ``peak`` (a fraction of each map's range): so the maps' maxima differ, their minima not."""
    idx = torch.full((H, W), 0.25 * (D - 1))
    conf = torch.full((H, W), 0.3)
    ent = torch.full((H, W), 1.0)
    idx[0, 0], conf[0, 0], ent[0, 0] = peak * (D - 1), peak, peak * math.log(D)
    idx[0, 1], conf[0, 1], ent[0, 1] = 0.0, 0.05, 0.0  # and a common low one: a per-map range shows
    out = SimpleNamespace(index=idx[None], confidence=conf[None], entropy=ent[None])
    n = torch.zeros(3, H, W)
    n[2] = -1
    res = {"out": out, "panorama": torch.rand(3, H, W, generator=torch.Generator().manual_seed(0)), "normals": n,
           "normals_source": "test"}
    gt = {"index": torch.full((H, W), 0.25 * (D - 1) + 0.02 * D), "valid": torch.ones(H, W, dtype=torch.bool),
          "normals": n.clone()}
    return res, gt


def test_fixed_ranges_give_one_colour_per_value(tmp_path):
    """Two demo results whose maps reach different maxima colour the same value the same, and
    that colour is the stated range's (inverse depth over [0, q_max], error 0-5 %, confidence
    0-1, entropy 0-ln D)."""
    H, W, D, q_max = 4, 16, 32, 2.0
    zoom = P.auto_zoom(W)
    images = torch.rand(2, 20, 24, 3)
    pics = []
    for k, peak in enumerate((0.5, 1.0)):
        res, gt = _demo_inputs(H, W, D, peak)
        files = P.write_pictures(str(tmp_path / f"r{k}"), images, res, D, gt, q_max=q_max)
        pics.append({f.rsplit("/", 1)[-1]: cv2.imread(f) for f in files})
    expect = {"inverse_depth.png": P.colourise(np.array([[0.25 * q_max]]), 0, q_max, cv2.COLORMAP_MAGMA),
              "confidence.png": P.colourise(np.array([[0.3]]), 0, 1, cv2.COLORMAP_VIRIDIS),
              "entropy.png": P.colourise(np.array([[1.0]]), 0, math.log(D), cv2.COLORMAP_VIRIDIS),
              "error.png": P.colourise(np.array([[2.0]]), 0, 5, cv2.COLORMAP_INFERNO)}
    for name, colour in expect.items():
        a, b = (map_pixel(p[name], 2, 9, H, W, zoom) for p in pics)
        assert (a == b).all(), f"{name}: {a} vs {b} for the same value"
        assert (np.abs(a.astype(int) - colour[0, 0].astype(int)) <= 1).all(), f"{name}: {a}, expected {colour[0, 0]}"
        # and the peaks differ, so the maps really had different maxima
        pa, pb = (map_pixel(p[name], 0, 0, H, W, zoom) for p in pics)
        assert name == "error.png" or not (pa == pb).all()
    assert set(pics[0]) == {"inputs.png", "panorama.png", "inverse_depth.png", "gt_inverse_depth.png", "error.png",
                            "confidence.png", "entropy.png", "normals.png", "gt_normals.png", "overview.png"}


def test_predict_panels_use_the_same_fixed_ranges():
    H, W, q_max = 4, 16, 2.0
    zoom = P.auto_zoom(W)
    panels = []
    for peak in (0.5, 2.0):
        inv = torch.full((H, W), 0.7)
        inv[0, 0] = peak
        n = torch.zeros(3, H, W)
        n[0] = 1
        pred = {"inverse_depth": inv, "confidence": torch.full((H, W), peak / 2), "normals": n,
                "normals_source": "head"}
        panels.append(P.frame_panels(pred, torch.rand(3, H, W), q_max))
    assert set(panels[0]) == {"panorama.png", "inverse_depth.png", "confidence.png", "normals.png", "overview.png"}
    a, b = (map_pixel(p["inverse_depth.png"], 3, 7, H, W, zoom) for p in panels)
    assert (a == b).all()
    assert (a == P.colourise(np.array([[0.7]]), 0, q_max, cv2.COLORMAP_MAGMA)[0, 0]).all()
    c = map_pixel(panels[0]["confidence.png"], 3, 7, H, W, zoom)
    assert (c == P.colourise(np.array([[0.25]]), 0, 1, cv2.COLORMAP_VIRIDIS)[0, 0]).all()


# -- the depth bar ------------------------------------------------------------------------------
@pytest.mark.parametrize("q_max", [1.0, 2.0, 1 / 0.3, 0.1])
def test_depth_bar_ticks_sit_at_the_inverse_depths_of_their_metres(q_max):
    pos, labels = P.depth_ticks(q_max)
    assert labels[0] == "∞" and pos[0] == 0.0 and pos[-1] == pytest.approx(q_max)
    assert pos == sorted(pos) and len(pos) >= 3
    for p, lab in zip(pos[1:], labels[1:]):
        d = float(re.fullmatch(r"([0-9.]+) m", lab).group(1))
        assert p == pytest.approx(1.0 / d, rel=1e-3 if lab != labels[-1] else 2e-3), lab
    assert min(np.diff(pos)) >= 0.08 * q_max - 1e-12
    if q_max == 1.0:
        assert labels == ["∞", "10 m", "5 m", "2 m", "1 m"]


def test_depth_bar_is_drawn_with_those_ticks():
    """The tick marks right of the drawn bar are at the rows of the inverse depths of their metres."""
    H, W, q_max = 16, 64, 1.0
    zoom = P.auto_zoom(W)
    sc = P.inverse_depth_scale(q_max)
    img = P.map_panel(np.zeros((H, W)), "t", sc.lo, sc.hi, sc.cmap, ticks=sc.ticks, tick_labels=sc.tick_labels,
                      bar_label=sc.label)
    top, left = map_box(img, H, W, zoom)
    mh = zoom * H
    col = left + zoom * W + P.BAR_GAP_PX + P.BAR_W_PX + 3  # just outside the bar's right edge
    found = dark_runs(img[:, col], top - 2, top + mh + 2)
    want = [top + mh * (1 - q / q_max) for q in P.depth_ticks(q_max)[0]]
    assert len(found) == len(want), (found, want)
    assert np.allclose(sorted(found), sorted(want), atol=1.0), (found, want)


# -- the equirect axes ---------------------------------------------------------------------------
@pytest.mark.parametrize("W", [32, 256, 320, 640])
def test_azimuth_ticks_follow_the_equirect_grid(W):
    H = 13
    xs, labels = P.azimuth_ticks(W)
    rays = equirect_rays(H, W, 45.0).double()
    assert labels[0] == "±180°" and "0°" in labels and "+90°" in labels and "−90°" in labels
    for x, lab in zip(xs, labels):
        a = degrees(lab)
        lon = (x - W / 2) / (W / 2) * math.pi + math.pi / 2  # SPEC §1
        assert math.degrees(lon) - 90 == pytest.approx(a)
        # and the library's ray of that column looks that way: 0° forward (+z), +90° right (+x)
        r = rays[(H - 1) // 2, int(x)]
        assert x == int(x)
        got = math.degrees(math.atan2(r[0], r[2]))
        assert (got - a + 180) % 360 - 180 == pytest.approx(0, abs=1e-6)


@pytest.mark.parametrize("phi", [45.0, 30.0, 90.0])
def test_elevation_ticks_follow_the_equirect_grid(phi):
    H, W = 13, 32
    ys, labels = P.elevation_ticks(H, phi)
    rays = equirect_rays(H, W, phi).double()
    assert degrees(labels[0]) > 0 and ys[0] == pytest.approx(min(ys))  # up is at the top
    for y, lab in zip(ys, labels):
        e = degrees(lab)
        lat = (y - (H - 1) / 2) / ((H - 1) / 2) * math.radians(phi)  # SPEC §1
        assert -math.degrees(lat) == pytest.approx(e)
        if abs(y - round(y)) < 1e-9:  # the library's ray of that row: y down, so up is −y
            r = rays[int(round(y)), 0]
            assert math.degrees(math.asin(-r[1])) == pytest.approx(e, abs=1e-6)


def test_panels_draw_their_axes_ticks_where_the_formula_puts_them():
    H, W = 8, 32
    zoom = P.auto_zoom(W)
    img = P.rgb_panel(np.full((H, W, 3), 0.5), "t")
    top, left = map_box(img, H, W, zoom)
    bottom = top + zoom * H
    found_x = dark_runs(img[bottom + 3], left, left + zoom * W)
    want_x = [left + (x + 0.5) * zoom for x in P.azimuth_ticks(W)[0]]
    assert np.allclose(found_x, want_x, atol=1.0), (found_x, want_x)
    found_y = dark_runs(img[:, left - 4], top, bottom)
    want_y = [top + (y + 0.5) * zoom for y in P.elevation_ticks(H)[0]]
    assert np.allclose(found_y, want_y, atol=1.0), (found_y, want_y)


# -- the normal key ------------------------------------------------------------------------------
@pytest.mark.parametrize("H,W,zoom", [(4, 16, None), (12, 96, 10)])  # the key stacked; side by side
def test_normal_key_maps_known_directions_to_the_panels_colours(H, W, zoom):
    c = P.normal_colours
    # what the docstring says: a floor (facing up, −y) is green, a wall ahead facing the rig (−z) blue
    assert np.argmax(c(np.array([0.0, -1.0, 0.0]))) == 1 and np.argmax(c(np.array([0.0, 0.0, -1.0]))) == 2
    assert np.allclose(c(np.array([[np.nan, 0, 0]])), [P.NAN_COLOUR])
    size = 101
    front, back = P.normal_key(size, -1), P.normal_key(size, 1)
    m = size // 2
    assert np.allclose(front[m, m], c(np.array([0.0, 0.0, -1.0])))
    assert np.allclose(back[m, m], c(np.array([0.0, 0.0, 1.0])))
    for (i, j), n in {(m, size - 1): (1, 0, 0), (m, 0): (-1, 0, 0), (size - 1, m): (0, 1, 0),
                      (0, m): (0, -1, 0)}.items():
        assert np.abs(front[i, j] - c(np.array(n, float))).max() < 0.08, (i, j, n)
        assert np.abs(back[i, j] - c(np.array(n, float))).max() < 0.08, (i, j, n)
    assert (front[0, 0] == 1).all()  # outside the disc: white

    # the panel colours its normals by the same function and shows the key beside them
    n = np.zeros((H, W, 3))
    n[..., 0] = 1.0
    n[0, 0] = np.nan
    img = P.normals_panel(n, "t", zoom=zoom)
    zoom = zoom or P.auto_zoom(W)
    want = np.round(c(np.array([1.0, 0, 0]))[::-1] * 255)
    assert (map_pixel(img, 2, 5, H, W, zoom).astype(int) == want).all()
    assert (map_pixel(img, 0, 0, H, W, zoom).astype(int) == np.round(np.array(P.NAN_COLOUR)[::-1] * 255)).all()
    right = img[:, P.LEFT_PX + zoom * W + 10:].reshape(-1, 3).astype(int)
    # the key's colours are there: its centres and directions 0.8 of the way to its rims
    for d in ((0, 0, -1), (0, 0, 1), (0, -0.8, -0.6), (-0.8, 0, -0.6), (0.8, 0, 0.6), (0, 0.8, 0.6)):
        rgb = np.round(c(np.array(d, float)) * 255)[::-1]
        assert np.abs(right - rgb).max(-1).min() <= 6, d


# -- the curves ----------------------------------------------------------------------------------
BLUE = np.array([180, 119, 31])  # SERIES_COLOURS[0] #1f77b4 in BGR


def _axes_box(img):
    """Rows and columns of the axes' frame: the longest near-black lines."""
    dark = img.max(-1) < 60
    cols = np.where(dark.sum(0) > 0.5 * dark.sum(0).max())[0]
    rows = np.where(dark.sum(1) > 0.5 * dark.sum(1).max())[0]
    return rows.min(), rows.max(), cols.min(), cols.max()


def _series_pixels(img):
    return np.abs(img.astype(int) - BLUE).max(-1) < 40


@pytest.mark.parametrize("n", [1, 3, 300])
def test_curves_draw_the_series_with_axes_labels_and_the_legend_outside(n, tmp_path):
    xs = list(range(5, 5 + n))
    ys = [10.0 / (1 + 0.01 * i) for i in range(n)]
    fig = P.curves_figure({"loss": (xs, ys)}, "training loss", ylabel="loss")
    ax = fig.axes[0]
    assert ax.get_xlabel() == "step" and ax.get_ylabel() == "loss"
    (line,) = ax.get_lines()
    assert (line.get_marker() == "o") == (n <= 25)
    ticks = ax.get_yticks()  # rounded ticks: multiples of 1, 2, 2.5 or 5 times a power of ten
    step = ticks[1] - ticks[0]
    assert np.allclose(np.diff(ticks), step)
    mantissa = step / 10 ** math.floor(math.log10(step))
    assert any(abs(mantissa - m) < 1e-9 for m in (1, 2, 2.5, 5)), ticks
    assert np.allclose(ticks / step, np.round(ticks / step)), ticks
    assert all(float(t).is_integer() for t in ax.get_xticks())

    path = P.plot_curves(str(tmp_path / "c.png"), {"loss": (xs, ys)}, "training loss", ylabel="loss")
    img = cv2.imread(path)
    r0, r1, c0, c1 = _axes_box(img)
    blue = _series_pixels(img)
    inside = blue[r0 + 2:r1 - 1, c0 + 2:c1 - 1]
    assert inside.sum() >= 30, "the series is not drawn"
    cols = np.where(inside.any(0))[0]
    if n == 1:  # one step: its marker in the middle of a window around it
        assert abs(cols.mean() - (c1 - c0) / 2) < 0.1 * (c1 - c0)
    else:
        assert cols.max() - cols.min() > 0.8 * (c1 - c0)
    assert blue[:, c1 + 2:].sum() > 0, "no legend outside the axes"


def test_training_figures_of_a_short_run(tmp_path):
    rows = [{"kind": "val", "step": 0, "mae": 24.2, "rms": 26.5, "over1": 98.1, "over3": 94.0, "over5": 90.5,
             "auc_conf": 97.8, "opt_auc": 90.8},
            {"kind": "train", "step": 1, "conf": 11.5, "loss": 11.5, "lr": 0.003}]
    figs = P.training_figures(rows)
    assert set(figs) == {"loss.png", "val.png"}
    (line,) = figs["loss.png"].axes[0].get_lines()  # the one term equal to the loss is drawn once
    assert line.get_label().startswith("loss (= conf term)") and line.get_marker() == "o"
    val_axes = [a for a in figs["val.png"].axes if a.get_lines()]
    assert [a.get_ylabel() for a in val_axes] == ["% of the index range", "% of valid pixels", "AUC"]
    P.training_plots(str(tmp_path), rows)
    img = cv2.imread(str(tmp_path / "loss.png"))
    assert cv2.imread(str(tmp_path / "val.png")) is not None
    r0, r1, c0, c1 = _axes_box(img)
    assert _series_pixels(img)[r0 + 2:r1 - 1, c0 + 2:c1 - 1].sum() >= 30


# -- sizes, titles, inputs ----------------------------------------------------------------------
@pytest.mark.parametrize("H,W", [(80, 320), (64, 256), (160, 640)])
def test_maps_are_at_least_twice_the_old_size(H, W):
    """The old panels drew a map 1:1 (320x80 in the demo); now a constant map fills a block of at
    least 2H x 2W pixels of its colour."""
    img = P.map_panel(np.full((H, W), 0.5), "t", 0, 1, cv2.COLORMAP_VIRIDIS)
    colour = P.colourise(np.array([[0.5]]), 0, 1, cv2.COLORMAP_VIRIDIS)[0, 0]
    rows, cols = np.where((img == colour).all(-1))
    assert rows.max() - rows.min() + 1 >= 2 * H and cols.max() - cols.min() + 1 >= 2 * W
    assert P.auto_zoom(W) >= 2


def test_long_titles_wrap_inside_the_picture():
    img = P.rgb_panel(np.zeros((4, 16, 3)), "stitched panorama (resampled at the predicted depth) " * 3, zoom=2)
    assert (img[:, -3:] == 255).all() and (img[:2] == 255).all(), "the title runs off the picture"


def test_inputs_are_labelled_with_camera_and_size():
    from fastsweep.synthetic import default_rig

    rig = default_rig(scale=0.1)
    K = len(rig)
    labels = P.camera_labels(K, 40, 50, rig=rig)
    for k, lab in enumerate(labels):
        assert lab.startswith(f"cam {k} · 50×40 px")
        axis = rig.rotations[k][:, 2].tolist()
        az = math.degrees(math.atan2(axis[0], axis[2]))
        got = re.search(r"faces azimuth ([^,\n]+)", lab).group(1)
        assert degrees(got) == pytest.approx(round(az)) or abs(abs(az) - 180) < 0.5
    ims = np.full((3, 40, 50, 3), 128, np.uint8)
    pic = P.inputs_picture(ims, ["cam 0", "cam 1", "cam 2"])
    assert pic.shape[0] >= 2 * 40 and pic.shape[1] >= 2 * 50
    assert ((pic == 128).all(-1)).sum() >= 3 * (2 * 40) * (2 * 50)  # the three images, small ones enlarged


# -- overview sheets and the docs' pictures ------------------------------------------------------
def _predict_inputs(H, W):
    n = torch.zeros(3, H, W)
    n[2] = -1
    pred = {"inverse_depth": torch.full((H, W), 0.5), "confidence": torch.full((H, W), 0.3), "normals": n,
            "normals_source": "head"}
    return pred, torch.rand(3, H, W, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("H,W", [(80, 320), (160, 640)])
def test_overview_sheets_are_about_slide_width_and_the_panels_keep_their_size(H, W):
    """A sheet of two columns of panels at their own zoom was 3000+ px wide, its text a third of
    its size when the sheet fills a slide; the sheet's panels are drawn again at sheet_zoom so
    it fits SHEET_PX, while each panel's own file keeps auto_zoom."""
    panels = P.frame_panels(*_predict_inputs(H, W), 2.0)
    z = P.sheet_zoom(W)
    assert panels["confidence.png"].shape[1] == P.LEFT_PX + P.auto_zoom(W) * W + P.RIGHT_PX
    sheet = panels["overview.png"]
    assert sheet.shape[1] == 2 * (P.LEFT_PX + z * W + P.RIGHT_PX) + 8  # both columns at the sheet's zoom
    assert 0.6 * P.SHEET_PX <= sheet.shape[1] <= P.SHEET_PX


def test_the_docs_pictures_are_laid_out_as_the_commands_write_them(tmp_path):
    """docs/demo_overview.png is the demo's overview.png (320x80 with ground truth, no estimated
    normals) and docs/predict_overview.png predict's (the shipped model's 256x64): the sheets
    the functions the commands call draw now have their sizes. Every docs picture is under
    300 kB (they travel in the repository)."""
    import pathlib

    docs = pathlib.Path(__file__).resolve().parents[1] / "docs"
    H, W, D = 80, 320, 64
    res, gt = _demo_inputs(H, W, D, 0.5)
    del res["normals"]  # the classical sweep estimates none; the ground truth has them
    files = P.write_pictures(str(tmp_path), torch.rand(4, 24, 25, 3), res, D, gt, q_max=1.0)
    demo = cv2.imread(next(f for f in files if f.endswith("overview.png")))
    assert cv2.imread(str(docs / "demo_overview.png")).shape == demo.shape
    predict = P.frame_panels(*_predict_inputs(64, 256), 1.0)["overview.png"]
    assert cv2.imread(str(docs / "predict_overview.png")).shape == predict.shape
    for png in docs.glob("*.png"):
        assert png.stat().st_size < 300_000, f"{png.name}: {png.stat().st_size} bytes"
