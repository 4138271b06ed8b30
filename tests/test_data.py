"""Rig serialisation, the data module (synthetic batches, the OmniMVS-format dataset) and its
clear errors."""

import json
import math

import cv2
import numpy as np
import pytest
import torch
import yaml

import fastsweep as fs
import fastsweep.data  # noqa: F401  (fs.data)
from conftest import sample_config
from fastsweep import synthetic


def kannala_brandt_rig():
    K1 = [[210.5, 0.25, 401.3], [0.0, 209.75, 383.9], [0.0, 0.0, 1.0]]
    K2 = [[198.125, 0.0, 399.0], [0.0, 198.5, 384.25], [0.0, 0.0, 1.0]]
    D1 = [0.013, -0.0071, 0.0012, -0.00031]
    D2 = [-0.021, 0.0045, -0.00077, 0.0001]
    poses = [[0.01, 0.02, -0.03, 0.1, 0.0, 0.2], [0.0, math.pi, 0.0, -0.1, 0.003, -0.2]]
    return fs.Rig.from_opencv([K1, K2], [D1, D2], poses, [(768, 800), (768, 800)], max_fov=200.0,
                              min_depth=0.75)


def make_rig(name):
    if name in ("sunny_single", "itbt_sample"):
        return fs.Rig.from_omnimvs_config(sample_config(name))
    return {"default": lambda: synthetic.default_rig(0.25, min_depth=1.25),
            "kannala_brandt": kannala_brandt_rig}[name]()


def assert_same_rig(a: fs.Rig, b: fs.Rig):
    assert a.min_depth == b.min_depth
    assert len(a) == len(b)
    assert torch.equal(a.poses, b.poses)
    assert torch.equal(a.rotations, b.rotations) and torch.equal(a.translations, b.translations)
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(500, 3, generator=g, dtype=torch.float64)
    for k, (ca, cb) in enumerate(zip(a.cameras, b.cameras)):
        assert type(ca) is type(cb)
        assert ca.image_size == cb.image_size and ca.max_fov == cb.max_fov
        # bitwise-equal projections and unprojections through the rebuilt models
        uv = ca.project(pts)
        assert torch.equal(uv.nan_to_num(-1.0), cb.project(pts).nan_to_num(-1.0))
        ok = torch.isfinite(uv).all(-1)
        assert ok.sum() > 50
        assert torch.equal(ca.unproject(uv[ok]).nan_to_num(7.0), cb.unproject(uv[ok]).nan_to_num(7.0))
        assert torch.equal(a.rig_to_camera(k, pts), b.rig_to_camera(k, pts))


@pytest.mark.parametrize("name", ["default", "kannala_brandt", "sunny_single", "itbt_sample"])
def test_rig_dict_roundtrip_exact(name):
    rig = make_rig(name)
    d = rig.to_dict()
    assert d["format"] == "fastsweep-rig/1"
    assert all("pose" in c and "model" in c for c in d["cameras"])
    back = fs.Rig.from_dict(d)
    assert_same_rig(rig, back)
    assert back.to_dict() == d
    # through JSON and YAML text: still exact (floats are written with repr)
    for text, load in ((json.dumps(d), json.loads), (yaml.safe_dump(d), yaml.safe_load)):
        again = fs.Rig.from_dict(load(text))
        assert again.to_dict() == d
        assert_same_rig(rig, again)


def test_rig_dict_real_config_values():
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))
    d = rig.to_dict()
    assert d["min_depth"] == 1.65
    c = d["cameras"][1]
    assert c["model"] == "ocam" and c["image_size"] == [768, 800] and c["max_fov"] == 220.0
    assert c["pose"] == [0.0, 1.570796326794897, 0.0, 0.6, 0.0, 0.0]
    assert c["poly"] == [-1.952845e+02, 0.0, 3.144000e-03, -1.200000e-05, 2.486384e-08]
    assert len(c["inv_poly"]) == 18


def test_rig_from_dict_clear_errors():
    d = synthetic.default_rig(0.25).to_dict()
    with pytest.raises(ValueError, match="format"):
        fs.Rig.from_dict({**d, "format": "something-else"})
    with pytest.raises(ValueError, match="cameras"):
        fs.Rig.from_dict({**d, "cameras": []})
    bad = json.loads(json.dumps(d))
    bad["cameras"][0]["model"] = "pinhole"
    with pytest.raises(ValueError, match="pinhole"):
        fs.Rig.from_dict(bad)
    bad = json.loads(json.dumps(d))
    del bad["cameras"][2]["pose"]
    with pytest.raises(ValueError, match="camera 2"):
        fs.Rig.from_dict(bad)


# ---- synthetic batches ---------------------------------------------------------------------------

@pytest.mark.parametrize("batched", [False, True], ids=["per-scene", "scene-batch"])
def test_synthetic_batch_matches_render_and_ground_truth(batched):
    rig = synthetic.default_rig(0.08, min_depth=1.0)
    b = fs.data.synthetic_batch(rig, [3, 11], (12, 48), 32, batched=batched)
    K, (h, w) = len(rig), rig.cameras[0].image_size
    assert b["images"].shape == (2, K, 3, h, w) and b["images"].dtype == torch.float32
    assert b["masks"].shape == (2, K, h, w) and b["masks"].dtype == torch.bool
    assert b["gt_index"].shape == (2, 12, 48) and b["gt_normals"].shape == (2, 3, 12, 48)
    assert b["names"] == ["synthetic-3", "synthetic-11"]
    for i, seed in enumerate((3, 11)):
        scene = synthetic.random_scene(seed)
        images, valid = synthetic.render(scene, rig)
        # float32 rays: the batched box transform rounds differently (~3e-6, far below 1/255)
        torch.testing.assert_close(b["images"][i], images.permute(0, 3, 1, 2), rtol=0, atol=2e-5)
        assert torch.equal(b["masks"][i], ~valid)
        gt = synthetic.ground_truth(scene, 12, 48, 32, 1.0)
        torch.testing.assert_close(b["gt_index"][i], gt["index"], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(b["gt_normals"][i], gt["normals"], rtol=0, atol=1e-6)
        assert torch.equal(b["valid"][i], gt["valid"])
    # inverse-depth index from the depth: (D−1)·min_depth/depth, in range, unit normals
    assert float(b["gt_index"].min()) > 0 and float(b["gt_index"].max()) <= 31
    torch.testing.assert_close(b["gt_normals"].norm(dim=1), torch.ones(2, 12, 48))
    # the same seeds give the same batch; other seeds another one
    again = fs.data.synthetic_batch(rig, [3, 11], (12, 48), 32, batched=batched)
    assert torch.equal(again["images"], b["images"]) and torch.equal(again["gt_index"], b["gt_index"])
    other = fs.data.synthetic_batch(rig, [4], (12, 48), 32, batched=batched)
    assert not torch.equal(other["gt_index"][0], b["gt_index"][0])


def test_scene_batch_refuses_mixed_layouts_and_matches_cast():
    a, b = synthetic.random_scene(1), synthetic.random_scene(2, n_boxes=2)
    with pytest.raises(ValueError, match="one layout"):
        synthetic.SceneBatch([a, b])
    rig = synthetic.default_rig(0.05)
    _, o, d = synthetic.camera_rays(rig, dtype=torch.float64)
    sb = synthetic.SceneBatch([a, synthetic.random_scene(7)], dtype=torch.float64)
    which = torch.arange(d.shape[0]) % 2  # rays of the two scenes interleaved
    rgb, t, n = sb.cast(o, d, which)
    for k, sc in enumerate((a, synthetic.random_scene(7))):
        r_rgb, r_t, r_n = synthetic.cast(sc, o[which == k], d[which == k])
        torch.testing.assert_close(rgb[which == k], r_rgb, rtol=0, atol=1e-12)
        torch.testing.assert_close(t[which == k], r_t, rtol=1e-12, atol=0)
        torch.testing.assert_close(n[which == k], r_n, rtol=0, atol=1e-12)


def test_valid_mask_closed_form_equals_unprojection():
    rigs = [kannala_brandt_rig()] + [fs.Rig.from_omnimvs_config(sample_config(n))
                                     for n in ("sunny_single", "itbt_sample")]
    for rig in rigs:
        for cam in rig.cameras:
            fast = cam.valid_mask(stride=7)
            h, w = cam.image_size
            vv, uu = torch.meshgrid(torch.arange(0, h, 7, dtype=torch.float64),
                                    torch.arange(0, w, 7, dtype=torch.float64), indexing="ij")
            # the definition: pixels whose exact unprojection is a ray inside max_fov
            assert torch.equal(fast, torch.isfinite(cam.unproject(torch.stack([uu, vv], -1))).all(-1))
            assert 0.2 < float(fast.float().mean()) < 1.0


# ---- OmniMVS-format folders ----------------------------------------------------------------------

def _counted_list(t):
    vals = [float(v) for v in (t.tolist() if hasattr(t, "tolist") else t)]
    return [len(vals)] + vals


def write_omnimvs_folder(root, rig, seeds, gt_size, num_indices, gt_phi_deg=None, gt_frames=None,
                         split_lists=None, img_digits=4):
    """A tiny dataset in the public format, written by hand (not by fastsweep): PNG images in
    cam1..camK, config.yaml, two-page GT TIFFs (8-bit thumbnail first, float32 inverse depth
    second, deflate) in omnidepth_gt_<W>/<frame:05d>.tiff, split lists. The GT rows are at
    the columns' angular step, as the public files' (160x640 covers ±45°, 320x640 ±90°):
    ``gt_phi_deg`` defaults to 180·H/W."""
    if gt_phi_deg is None:
        gt_phi_deg = 180.0 * gt_size[0] / gt_size[1]
    root.mkdir(parents=True, exist_ok=True)
    cams = []
    for k, (cam, pose) in enumerate(zip(rig.cameras, rig.poses.tolist())):
        cams.append({"cam_id": k + 1, "img_dir": f"cam{k + 1}", "model": "ocam", "poly": _counted_list(cam.poly),
                     "inv_poly": _counted_list(cam.inv_poly), "center": list(cam.center),
                     "affine": list(cam.affine), "image_size": list(cam.image_size),
                     "invalid_mask": f"mask{k + 1}.png", "pose": pose, "max_fov": cam.max_fov})
    cfg = {"config": {"omnimvs_sweep_min_depth": rig.min_depth},
           "dataset": {"img_fmt": f"cam%d/%0{img_digits}d.png", "start": 1, "step": 1, "end": len(seeds)},
           "cameras": cams}
    (root / "config.yaml").write_text(yaml.safe_dump(cfg))
    H, W = gt_size
    written = {}
    for frame, seed in enumerate(seeds, start=1):
        scene = synthetic.random_scene(seed)
        images, _ = synthetic.render(scene, rig)
        for k in range(len(rig)):
            (root / f"cam{k + 1}").mkdir(exist_ok=True)
            rgb = (images[k].numpy() * 255).round().astype(np.uint8)
            cv2.imwrite(str(root / f"cam{k + 1}" / f"{frame:0{img_digits}d}.png"), rgb[..., ::-1])
            written[(k, frame)] = rgb
        if gt_frames is not None and frame not in gt_frames:
            continue
        gt = synthetic.ground_truth(scene, H, W, num_indices, rig.min_depth, phi_max_deg=gt_phi_deg)
        inv = (1.0 / gt["depth"].double()).numpy().astype(np.float32)
        inv[0, :3] = 0.0  # a little "sky" at the border: infinitely far, still valid (index 0)
        thumb = np.zeros((H // 2, W // 2, 3), np.uint8)
        gt_dir = root / f"omnidepth_gt_{W}"
        gt_dir.mkdir(exist_ok=True)
        assert cv2.imwritemulti(str(gt_dir / f"{frame:05d}.tiff"), [thumb, inv],
                                [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_ADOBE_DEFLATE])
        written[("inv", frame)] = inv
        written[("normals", frame)] = gt["normals"]
    for name, frames in (split_lists or {}).items():
        (root / f"{name}.txt").write_text("".join(f"{f:05d}.png\n" for f in frames))
    return written


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    rig = synthetic.default_rig(0.08, min_depth=1.0)
    root = tmp_path_factory.mktemp("omni") / "tinyset"
    written = write_omnimvs_folder(root, rig, seeds=[5, 6, 7], gt_size=(12, 48), num_indices=32,
                                   split_lists={"train": [1, 3], "test": [2]})
    return root, rig, written


def test_dataset_loads_fixture_exactly(tiny_dataset):
    root, rig, written = tiny_dataset
    ds = fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32)
    assert len(ds) == 3 and ds.has_gt and ds.frames == [1, 2, 3]
    assert ds.rig.to_dict()["cameras"][0]["inv_poly"] == rig.to_dict()["cameras"][0]["inv_poly"]
    s = ds[1]
    K, (h, w) = len(rig), rig.cameras[0].image_size
    assert s["images"].shape == (K, 3, h, w) and s["masks"].shape == (K, h, w)
    for k in range(K):
        expect = torch.from_numpy(written[(k, 2)]).permute(2, 0, 1).float() / 255
        expect[:, s["masks"][k]] = 0
        assert torch.equal(s["images"][k], expect)
    assert torch.equal(s["masks"], ~rig.valid_masks())
    inv = written[("inv", 2)].astype(np.float64)
    expect_index = torch.from_numpy(inv * 31 * 1.0)  # (D−1)·q/q_max with q_max = 1/min_depth = 1
    torch.testing.assert_close(s["gt_index"].double(), expect_index, rtol=1e-6, atol=1e-6)
    assert torch.equal(s["gt_inverse_depth"], torch.from_numpy(written[("inv", 2)]))  # as read, for the protocol
    # the sky corner (q = 0): below index 0 under the paper's protocol (the default), out of the
    # valid mask; the earlier rule counted it as index 0. Not an enclosed hole either way.
    sky = torch.zeros(12, 48, dtype=torch.bool)
    sky[0, :3] = True
    assert torch.equal(s["valid"], ~sky)
    earlier = fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32, protocol="fastsweep")[1]
    assert earlier["valid"].all() and torch.equal(earlier["gt_index"], s["gt_index"])
    # SPEC §3 normals from the GT index against the renderer's analytic normals
    ang = torch.rad2deg(fs.losses.normal_angle(s["gt_normals"][None], written[("normals", 2)][None]))[0]
    ok = torch.isfinite(ang)
    assert ok.float().mean() > 0.9 and float(ang[ok].median()) < 3.0
    b = fs.data.collate([ds[0], ds[2]])
    assert b["images"].shape == (2, K, 3, h, w) and b["gt_index"].shape == (2, 12, 48)
    assert b["gt_inverse_depth"].shape == (2, 12, 48) and b["gt_inverse_depth"].dtype == torch.float32
    assert b["names"] == ["tinyset/00001", "tinyset/00003"]
    # split lists of file names
    assert fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32, split="train").frames == [1, 3]
    assert fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32, split="test").frames == [2]
    assert fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32, split=root / "test.txt").frames == [2]


def test_dataset_gt_resampled_rows(tmp_path):
    """A ±90° ground truth (OmniThings/OmniHouse) read at ±45°: each output row is the GT row at
    its latitude, which at the paper's 160×640 from 320×640 is the official central crop."""
    rig = synthetic.default_rig(0.06, min_depth=1.0)
    write_omnimvs_folder(tmp_path / "d", rig, seeds=[9], gt_size=(32, 64), num_indices=32, gt_phi_deg=90.0)
    inv = fs.data.read_inverse_depth(str(tmp_path / "d" / "omnidepth_gt_64" / "00001.tiff"))
    assert inv.shape == (32, 64) and inv.dtype == np.float32
    ds = fs.data.OmniMVSDataset(tmp_path / "d", size=(16, 64), num_indices=32)
    rows = np.rint((np.arange(16) - 7.5) / 7.5 * 0.5 * 15.5 + 15.5).astype(int)
    torch.testing.assert_close(ds[0]["gt_index"].double(), torch.from_numpy(inv[rows].astype(np.float64) * 31),
                               rtol=1e-6, atol=1e-6)
    # and the resampled GT agrees with ground truth rendered directly at ±45°
    direct = synthetic.ground_truth(synthetic.random_scene(9), 16, 64, 32, 1.0)["index"]
    assert float((ds[0]["gt_index"] - direct).abs().median()) < 0.5
    # the paper's sizes: 320×640 GT -> 160×640 output samples rows 80..239, the official crop
    H, gh = 160, 320
    lat = (np.arange(H) - (H - 1) / 2) / ((H - 1) / 2) * 45.0
    rows = np.rint(lat / 90.0 * ((gh - 1) / 2) + (gh - 1) / 2).astype(int)
    assert rows.tolist() == list(range(80, 240))


@pytest.fixture(scope="module")
def public_gt(tmp_path_factory):
    """A folder whose GT is in the public format's shape: 64x256, ±45° (rows at the columns'
    angular step, as Sunny's 160x640)."""
    rig = synthetic.default_rig(0.06, min_depth=1.0)
    root = tmp_path_factory.mktemp("public") / "sunny"
    written = write_omnimvs_folder(root, rig, seeds=[3], gt_size=(64, 256), num_indices=32)
    return root, written[("inv", 1)]


@pytest.mark.parametrize("size", [(32, 128), (32, 64), (32, 256)], ids=["4to1", "2to1", "8to1"])
def test_an_exact_prediction_scores_zero_at_every_output_size(public_gt, size):
    """Issue 24 item 1: the GT is fitted to the output grid once. At 4:1, 2:1 and 8:1 output
    sizes (all of which the network takes), a prediction equal to the GT index at each output
    pixel's own latitude and longitude scores 0 through the dataset and the evaluation loop, and
    the training mask and gt_index are what the evaluation measures with."""
    from fastsweep import evaluate as ev

    root, inv = public_gt
    (H, W), D, md = size, 32, 1.0
    gh, gw = inv.shape
    # the exact GT of each output pixel, from the geometry alone: the GT row nearest to the
    # output row's latitude (SPEC §1: rows span ±φ_max end to end, the GT's ±180·g_h/g_w°), and
    # the GT column at the same longitude ((x − W/2)/(W/2)·π + π/2 on both grids; W divides g_w)
    lat_gt = (np.arange(gh) - (gh - 1) / 2) / ((gh - 1) / 2) * (180.0 * gh / gw)
    lat_out = (np.arange(H) - (H - 1) / 2) / ((H - 1) / 2) * 45.0
    rows = np.abs(lat_out[:, None] - lat_gt[None, :]).argmin(1)
    q = inv[rows][:, np.arange(W) * (gw // W)].astype(np.float64)
    eps = np.finfo(np.float64).eps  # the paper's protocol: index 0 at q = ε (OmniMVS's max depth 1/ε)
    exact = (q - eps) * (D - 1) / (1.0 / md - eps)
    counts = (exact >= 0) & (exact <= D)
    assert not counts.all() and counts.mean() > 0.9  # the sky corner is out, the rest counts

    ds = fs.data.OmniMVSDataset(root, size=size, num_indices=D)
    s = ds[0]
    assert s["gt_index"].shape == s["valid"].shape == (H, W) and s["gt_normals"].shape == (3, H, W)
    # the training mask is the evaluation's, and both are the exact rule
    batch = fs.data.collate([s])
    gt, valid = ev.frame_ground_truth(batch, size, D, "omnimvs", md)
    assert torch.equal(s["valid"], valid[0]) and torch.equal(s["valid"], torch.from_numpy(counts))
    # gt_index (on the network's hypotheses, q_0 = 0) is the exact index up to its float32
    # rounding and the protocol's ε offset of index 0
    target = s["gt_index"].double().numpy()
    allow = 2.0 ** -24 * np.abs(exact) + np.abs(q * (D - 1) * md - exact)
    assert np.all(np.abs(target - exact) <= allow)
    # an exact prediction (a float32 map: half a float32 unit of the index range at most) scores
    # 0, and so does the training target
    one = torch.ones(1, H, W)
    for pred in (torch.from_numpy(exact).float()[None], s["gt_index"][None]):
        r = ev.evaluate(lambda b: ev.Prediction(pred, one, one, one), ds.batches(1), D, min_depth=md,
                        plane_fit=False)
        m = r["measures"]
        assert m["valid_pixels"] == int(counts.sum())
        assert (m["over1"], m["over3"], m["over5"]) == (0.0, 0.0, 0.0)
        bound = 100.0 / D * float(allow[counts].max() + 2.0 ** -24 * D)
        assert 0 <= m["mae"] <= bound and 0 <= m["rms"] <= bound, (m["mae"], m["rms"], bound)
    assert torch.equal(s["gt_inverse_depth"], torch.from_numpy(inv))  # as read: the evaluation fits it


def test_dataset_taller_gt_is_centre_cropped_and_frames_by_number(tmp_path):
    """A GT map taller than the output, of its width and angular step: centre-cropped before
    anything else under the paper's protocol (OmniMVS ``loadGTInvdepthIndex``: rows from
    ``int(round((g_h − H)/2))``, Python's round: 2.5 -> 2), resampled by latitude under the
    earlier rule; the valid mask follows from the cropped map."""
    rig = synthetic.default_rig(0.06, min_depth=1.0)
    # 13 rows at the step of 32 columns cover ±73.125°; the output 8x32 covers ±45°
    written = write_omnimvs_folder(tmp_path / "tall", rig, seeds=[4, 8], gt_size=(13, 32), num_indices=8,
                                   gt_phi_deg=180.0 * 13 / 32)
    inv = written[("inv", 2)]
    assert inv.shape == (13, 32) and int(round((13 - 8) / 2.0)) == 2
    ds = fs.data.OmniMVSDataset(tmp_path / "tall", size=(8, 32), num_indices=8, split=[2])
    assert ds.frames == [2]
    s = ds[0]
    assert torch.equal(s["gt_inverse_depth"], torch.from_numpy(inv))  # as read; the crop is in gt_index
    q = inv[2:10].astype(np.float64)
    torch.testing.assert_close(s["gt_index"].double(), torch.from_numpy(q * 7), rtol=1e-6, atol=1e-6)
    # the written sky corner sits in the cropped-away row 0: every output pixel counts
    assert s["valid"].all()
    lat = fs.data.OmniMVSDataset(tmp_path / "tall", size=(8, 32), num_indices=8, protocol="fastsweep")[1]
    rows = np.rint((np.arange(8) - 3.5) / 3.5 * 45.0 / (180.0 * 13 / 32) * 6 + 6).astype(int)
    assert rows.tolist() != list(range(2, 10))  # the two rules pick other rows here
    torch.testing.assert_close(lat["gt_index"].double(), torch.from_numpy(inv[rows].astype(np.float64) * 7),
                               rtol=1e-6, atol=1e-6)
    assert fs.data.OmniMVSDataset(tmp_path / "tall", size=(8, 32), num_indices=8, max_frames=1).frames == [1]
    with pytest.raises(ValueError, match="split"):
        fs.data.OmniMVSDataset(tmp_path / "tall", size=(8, 32), num_indices=8, split=[object()])


def test_dataset_clear_errors(tiny_dataset, tmp_path):
    root, rig, _ = tiny_dataset
    with pytest.raises(FileNotFoundError, match="nowhere"):
        fs.data.OmniMVSDataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty/config\.yaml"):
        fs.data.OmniMVSDataset(tmp_path / "empty")
    # a missing camera folder, image, GT file, GT folder and split list, each named
    import shutil

    def copy(name):
        dst = tmp_path / name
        shutil.copytree(root, dst)
        return dst

    d = copy("nocam")
    shutil.rmtree(d / "cam3")
    with pytest.raises(FileNotFoundError, match=r"cam3: image folder of camera 3"):
        fs.data.OmniMVSDataset(d, size=(12, 48), num_indices=32)
    d = copy("noimage")
    (d / "cam2" / "0003.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"cam2/0003\.png"):
        fs.data.OmniMVSDataset(d, size=(12, 48), num_indices=32)
    d = copy("nogtfile")
    (d / "omnidepth_gt_48" / "00002.tiff").unlink()
    with pytest.raises(FileNotFoundError, match=r"omnidepth_gt_48/00002\.tiff"):
        fs.data.OmniMVSDataset(d, size=(12, 48), num_indices=32)
    d = copy("nogt")
    shutil.rmtree(d / "omnidepth_gt_48")
    ds = fs.data.OmniMVSDataset(d, size=(12, 48), num_indices=32)  # predict: no GT needed
    assert not ds.has_gt and ds[0]["gt_index"] is None and ds[0]["valid"] is None
    assert fs.data.collate([ds[0]])["gt_normals"] is None
    with pytest.raises(FileNotFoundError, match=r"omnidepth_gt_48: ground-truth folder not found"):
        fs.data.OmniMVSDataset(d, size=(12, 48), num_indices=32, require_gt=True)
    with pytest.raises(FileNotFoundError, match=r"val\.txt"):
        fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32, split="val")
    # a TIFF without a float page (e.g. only the thumbnail) is refused, not read as depth
    bad = tmp_path / "thumb.tiff"
    cv2.imwrite(str(bad), np.zeros((4, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="no single-channel float page"):
        fs.data.read_inverse_depth(str(bad))
    # GT maps as read keep their files' shapes: two shapes in one batch are refused by name
    s = fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32)[0]
    with pytest.raises(ValueError, match=r"'gt_inverse_depth' has shapes \[\(6, 48\), \(12, 48\)\]"):
        fs.data.collate([s, dict(s, gt_inverse_depth=s["gt_inverse_depth"][:6])])


def test_official_splits_and_enclosed_sky_holes(tmp_path):
    rig = synthetic.default_rig(0.06, min_depth=1.0)
    root = tmp_path / "omnihouse"
    write_omnimvs_folder(root, rig, seeds=[1], gt_size=(12, 48), num_indices=32)
    # official split frames are not on disk here: the loader names the first missing image
    with pytest.raises(FileNotFoundError, match=r"cam1/2049\.png"):
        fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32, split="test")
    train, test = fs.data.OFFICIAL_SPLITS["omnithings"]
    assert len(train) == 4096 + 5120 and test[0] == 4097 and test[-1] == 5120
    # an enclosed infinite-depth hole (GT noise in the official data) becomes invalid
    p = root / "omnidepth_gt_48" / "00001.tiff"
    ok, pages = cv2.imreadmulti(str(p), flags=cv2.IMREAD_UNCHANGED)
    inv = pages[1].copy()
    inv[6, 20] = 0.0
    cv2.imwritemulti(str(p), [pages[0], inv])
    s = fs.data.OmniMVSDataset(root, size=(12, 48), num_indices=32)[0]
    assert not bool(s["valid"][6, 20]) and int((~s["valid"]).sum()) == 1 + 3  # the hole and the sky corner
    assert float(s["gt_inverse_depth"][6, 20]) == 0.0  # the GT as read: the protocol decides


def test_real_captures_load_without_gt():
    for name, frames, (h, w) in (("sunny_single", 1, (768, 800)), ("itbt_sample", 3, (1532, 1600))):
        root = sample_config(name).parent
        ds = fs.data.OmniMVSDataset(root, size=(160, 640), num_indices=96)
        assert len(ds) == frames and not ds.has_gt
        assert ds.rig.min_depth == {"sunny_single": 1.65, "itbt_sample": 0.5}[name]
        s = ds[len(ds) - 1]
        assert s["images"].shape == (4, 3, h, w) and s["images"].dtype == torch.float32
        assert 0.25 < float(s["masks"].float().mean()) < 0.35
        assert float(s["images"][:, :, ~s["masks"][0]].mean()) > 0.05  # real pixels inside the FoV
        assert s["gt_index"] is None and s["name"].endswith(f"{frames:05d}")


def test_seeds_disjoint_and_rank_split():
    # ranks of a step cover exactly the scenes of one process with the whole batch
    one = fs.data.training_seeds(3, step=5, rank=0, world=1, per_rank=4)
    two = fs.data.training_seeds(3, 5, 0, 2, 2) + fs.data.training_seeds(3, 5, 1, 2, 2)
    assert one == two and len(set(one)) == 4
    assert fs.data.training_seeds(3, 6, 0, 1, 4)[0] == one[-1] + 1
    assert fs.data.training_seeds(0, 9, per_rank=2, pool=1) == [0, 0]
    val = fs.data.validation_seeds(5)
    assert val == fs.data.validation_seeds(5)
    largest_train = fs.data.training_seeds((1 << 29) - 1, step=10 ** 8, per_rank=8)[-1]
    assert largest_train < min(val)
    with pytest.raises(ValueError, match="seed"):
        fs.data.training_seeds(1 << 29, 0)


def test_scale_rig_matches_the_default_rig_at_that_scale():
    big, small = synthetic.default_rig(1.0), synthetic.default_rig(0.5)
    scaled = big.scaled(0.5)
    pts = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for a, b in zip(scaled.cameras, small.cameras):
        assert a.image_size == b.image_size
        torch.testing.assert_close(a.project(pts), b.project(pts), rtol=0, atol=1e-9, equal_nan=True)
    kb = kannala_brandt_rig().scaled(0.25)
    cam, ref = kb.cameras[0], kannala_brandt_rig().cameras[0]
    uv, uv_ref = cam.project(pts), ref.project(pts)
    # pixel centres: u_small = (u + 0.5)·s − 0.5
    torch.testing.assert_close(uv, (uv_ref + 0.5) * 0.25 - 0.5, rtol=0, atol=1e-9, equal_nan=True)
    assert big.scaled(1.0) is big
