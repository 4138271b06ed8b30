"""``fastsweep predict`` and ``demo --model`` on a tiny checkpoint: the real sample captures at a
tiny size, the files (PNG, .npy / TIFF, PLY parsed back by a reader written here), the binding
of a checkpoint to another rig, the image resizing's pixel mapping, the shipped-model loader."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import fastsweep as fs
from conftest import sample_config
from fastsweep import data as fsdata
from fastsweep import models, synthetic
from fastsweep.checkpoint import load_model, save_checkpoint
from fastsweep.cli import main
from fastsweep.nn import OmniMVSNet
from fastsweep.commands.predict import parse_frames
from fastsweep.export import write_ply
from fastsweep.inference import bind_network, resize_frame

TINY = dict(base_channels=2, num_indices=32, size=(32, 64))
PLY_BINARY = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt")
    rig = synthetic.default_rig(0.05)
    torch.manual_seed(0)
    return {head: str(save_checkpoint(folder / f"tiny_{int(head)}.pt", OmniMVSNet(rig, normals=head, **TINY), step=5))
            for head in (True, False)}


def read_ply(path):
    """A PLY reader for the x y z red green blue vertices fastsweep writes (binary or ASCII)."""
    raw = open(path, "rb").read()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    assert header[0] == "ply"
    fmt = header[1].split()[1]
    n = int(next(ln for ln in header if ln.startswith("element vertex")).split()[2])
    props = [ln.split()[1:] for ln in header if ln.startswith("property")]
    assert props == [["float", "x"], ["float", "y"], ["float", "z"], ["uchar", "red"], ["uchar", "green"],
                     ["uchar", "blue"]]
    body = raw[end:]
    if fmt == "binary_little_endian":
        assert len(body) == n * PLY_BINARY.itemsize
        rec = np.frombuffer(body, PLY_BINARY)
        return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["r"], rec["g"], rec["b"]], 1)
    assert fmt == "ascii"
    rows = [ln.split() for ln in body.decode("ascii").splitlines() if ln.strip()]
    assert len(rows) == n
    arr = np.array(rows, dtype=np.float64).reshape(n, 6)
    return arr[:, :3], arr[:, 3:].astype(np.uint8)


def read_tiff(path):
    """A baseline-TIFF reader written here that swaps no channel (OpenCV's imread turns a
    3-channel file into BGR): the first page's strips, uncompressed, as ``(H, W)`` or
    ``(H, W, C)`` in the file's own sample order."""
    import struct

    raw = open(path, "rb").read()
    end = {b"II": "<", b"MM": ">"}[raw[:2]]
    assert struct.unpack(end + "H", raw[2:4])[0] == 42
    ifd = struct.unpack(end + "I", raw[4:8])[0]
    sizes = {1: 1, 3: 2, 4: 4}  # BYTE, SHORT, LONG
    codes = {1: "B", 3: "H", 4: "I"}
    tags = {}
    for i in range(struct.unpack(end + "H", raw[ifd:ifd + 2])[0]):
        tag, typ, count = struct.unpack(end + "HHI", raw[ifd + 2 + 12 * i:ifd + 10 + 12 * i])
        at = ifd + 10 + 12 * i
        if sizes[typ] * count > 4:
            at = struct.unpack(end + "I", raw[at:at + 4])[0]
        tags[tag] = struct.unpack(end + codes[typ] * count, raw[at:at + sizes[typ] * count])
    width, height, spp = tags[256][0], tags[257][0], tags.get(277, (1,))[0]
    assert tags.get(259, (1,))[0] == 1, "compressed"
    assert tags.get(284, (1,))[0] == 1 or spp == 1, "planar"
    assert set(tags[258]) == {32} and set(tags.get(339, (3,))) == {3}, "not float32"
    body = b"".join(raw[o:o + n] for o, n in zip(tags[273], tags[279]))
    arr = np.frombuffer(body, end + "f4").reshape(height, width, spp).astype(np.float32)
    return arr[..., 0] if spp == 1 else arr


def test_tiff_arrays_hold_the_npy_arrays_channels_in_order(tmp_path):
    """Issue 24 item 2: ``--tiff`` writes the same arrays as the ``.npy`` files, normals as
    (x, y, z), read by a reader that swaps nothing; inverse depth and confidence alike."""
    from fastsweep.export import write_frame

    H, W = 6, 10
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(3, H, W, generator=g), dim=0)
    n[:, 0, 0] = float("nan")
    # x, y, z told apart: x > 0, y < 0, z in between, so a swapped channel cannot pass
    n[0], n[1], n[2] = n[0].abs() + 0.5, -n[1].abs() - 0.5, n[2].clamp(-0.4, 0.4)
    pred = {"inverse_depth": torch.rand(H, W, generator=g), "confidence": torch.rand(H, W, generator=g),
            "normals": n, "normals_source": "head"}
    pano = torch.rand(3, H, W, generator=g)
    for tiff in (False, True):
        write_frame(str(tmp_path / ("tiff" if tiff else "npy")), pred, pano, q_max=1.0, tiff=tiff, ply=False)
    for name in ("inverse_depth", "confidence", "normals"):
        want = np.load(tmp_path / "npy" / f"{name}.npy")
        got = read_tiff(tmp_path / "tiff" / f"{name}.tiff")
        assert got.shape == want.shape and got.dtype == want.dtype == np.float32, name
        np.testing.assert_array_equal(got, want, err_msg=name)  # NaN where NaN, every bit else
    np.testing.assert_array_equal(np.load(tmp_path / "npy" / "normals.npy"), n.permute(1, 2, 0).numpy())


def _check_frame(folder, H, W, q_max, min_conf, max_depth, arrays="npy"):
    import cv2

    for name in ("inverse_depth.png", "confidence.png", "normals.png", "panorama.png", "overview.png"):
        img = cv2.imread(str(folder / name))
        assert img is not None and img.shape[0] > H and img.shape[1] >= W, name
    if arrays == "npy":
        inv, conf, normals = (np.load(folder / f"{n}.npy") for n in ("inverse_depth", "confidence", "normals"))
    else:
        inv, conf, normals = (read_tiff(folder / f"{n}.tiff") for n in ("inverse_depth", "confidence", "normals"))
    assert inv.shape == (H, W) and conf.shape == (H, W) and normals.shape == (H, W, 3)
    assert inv.dtype == conf.dtype == normals.dtype == np.float32
    assert np.all((inv >= 0) & (inv <= q_max * (1 + 1e-6))) and np.all((conf > 0) & (conf < 1))
    unit = np.isfinite(normals).all(-1)
    assert unit.mean() > 0.5 and np.allclose(np.linalg.norm(normals[unit], axis=-1), 1, atol=1e-4)
    pts, col = read_ply(folder / "points.ply")
    keep = (conf >= min_conf) & (inv >= 1 / max_depth) & (inv > 0)
    assert len(pts) == int(keep.sum())
    # the cloud's points are the kept pixels' rays at depth 1/q
    np.testing.assert_allclose(np.sort(np.linalg.norm(pts, axis=1)), np.sort(1 / inv[keep].astype(np.float64)),
                               rtol=1e-4)
    return pts, col


def test_predict_real_capture(checkpoints, tmp_path, capsys):
    cfg = sample_config("itbt_sample")  # three frames of a real 1532x1600 rig, no ground truth
    out = tmp_path / "pred"
    assert main(["predict", checkpoints[True], "--data", str(cfg.parent), "--out", str(out), "--device", "cpu",
                 "--min-confidence", "0", "--quiet"]) == 0
    listing = json.loads((out / "predict.json").read_text())
    assert [f["frame"] for f in listing["frames"]] == [1, 2, 3]
    assert listing["image_size"] == [38, 40] and listing["min_depth"] == 0.5  # the capture's own min depth
    H, W = listing["size"]
    for f in listing["frames"]:
        assert f["normals"] == "head"
        pts, col = _check_frame(out / f"{f['frame']:05d}", H, W, listing["q_max"], 0.0, listing["max_depth"])
        assert f["points"] == len(pts) > 0
        assert col.max() > 0  # coloured from the panorama
    assert "3 frames" in capsys.readouterr().out


def test_predict_tiff_ascii_plane_fit_and_frame_selection(checkpoints, tmp_path, capsys):
    cfg = sample_config("sunny_single")
    out = tmp_path / "pred"
    assert main(["predict", checkpoints[False], "--data", str(cfg.parent), "--out", str(out), "--device", "cpu",
                 "--frames", "1", "--tiff", "--ascii-ply", "--ply-colour", "depth", "--min-confidence", "0.2",
                 "--max-depth", "30", "--quiet"]) == 0
    listing = json.loads((out / "predict.json").read_text())
    (f,) = listing["frames"]
    assert f["normals"] == "plane_fit" and listing["arrays"] == "tiff" and listing["max_depth"] == 30
    assert "normals.tiff" in f["files"] and "normals.npy" not in f["files"]
    _check_frame(out / "00001", *listing["size"], listing["q_max"], 0.2, 30.0, arrays="tiff")
    # the normals are the plane fit of the inverse depth written beside them, channels x y z
    from fastsweep.geometry import normals_from_index_plane_fit

    q = torch.from_numpy(read_tiff(out / "00001" / "inverse_depth.tiff"))
    D = listing["num_indices"]
    fit = normals_from_index_plane_fit((q / listing["q_max"] * (D - 1))[None], D, listing["min_depth"])[0]
    got = torch.from_numpy(read_tiff(out / "00001" / "normals.tiff"))
    assert torch.allclose(got, fit.permute(1, 2, 0), atol=1e-4, equal_nan=True)
    capsys.readouterr()
    assert main(["predict", checkpoints[False], "--data", str(cfg.parent), "--out", str(out), "--frames", "2",
                 "--device", "cpu", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not in the capture" in err[0], err


def test_parse_frames_and_ply_writer(tmp_path):
    assert parse_frames(None) is None and parse_frames(["1", "3-5", "7,8"]) == [1, 3, 4, 5, 7, 8]
    for bad in ("x", "5-3", "-1"):
        with pytest.raises(ValueError, match="--frames"):
            parse_frames([bad])
    g = np.random.default_rng(0)
    pts = g.normal(size=(17, 3)).astype(np.float32)
    col = g.integers(0, 256, size=(17, 3)).astype(np.uint8)
    for binary in (True, False):
        p = write_ply(str(tmp_path / f"c{int(binary)}.ply"), pts, col, binary=binary, comments=["test"])
        got_p, got_c = read_ply(p)
        np.testing.assert_allclose(got_p, pts, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(got_c, col)
    with pytest.raises(ValueError, match="colours"):
        write_ply(str(tmp_path / "bad.ply"), pts, col[:3])


def test_bind_network_keeps_weights_and_rebuilds_geometry(checkpoints):
    net, _ = load_model(checkpoints[True])
    assert bind_network(net, net.rig) is net
    rig = synthetic.default_rig(0.1).scaled(0.5)  # another rig object, other image size (38x40)
    bound = bind_network(net, rig, min_depth=0.7)
    assert bound.rig is rig and bound.min_depth == 0.7 and not bound.training
    fresh = OmniMVSNet(rig, **{**net.config, "min_depth": 0.7})
    old = dict(net.named_parameters())
    for name, p in bound.named_parameters():
        assert torch.equal(p, old[name]), name
    assert torch.equal(bound.features.stem[1].running_mean, net.features.stem[1].running_mean)
    # what follows from the rig and the hypotheses (every other buffer: the sweep's packed
    # cameras and inverse depths, ray tables) is the new rig's, not the checkpoint's
    bn = {n for n, _ in bound.named_buffers() if "running_" in n or "num_batches_tracked" in n}
    others = {n: b for n, b in bound.named_buffers() if n not in bn}
    fresh_buffers, net_buffers = dict(fresh.named_buffers()), dict(net.named_buffers())
    assert "sweep.inverse_depths" in others
    for n, b in others.items():
        assert torch.allclose(b, fresh_buffers[n], rtol=0, atol=0, equal_nan=True), n
    assert not torch.equal(bound.sweep.inverse_depths, net_buffers["sweep.inverse_depths"])
    with torch.no_grad():
        batch = fsdata.synthetic_batch(rig, [3], bound.size, bound.num_indices, min_depth=0.7)
        fresh.load_state_dict({k: v for k, v in net.state_dict().items() if k not in others}, strict=False)
        a, b = bound.eval()(batch["images"], batch["masks"]), fresh.eval()(batch["images"], batch["masks"])
    assert torch.equal(a.index, b.index) and torch.equal(a.confidence, b.confidence)


def _ray_image(rig):
    """Images whose colour is a smooth function of each pixel's ray: any two rigs of the same
    lenses agree on it, so a resized image must match the scaled rig's own."""
    imgs, invalid = [], []
    for cam in rig.cameras:
        h, w = cam.image_size
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                              indexing="ij")
        r = cam.unproject(torch.stack([u, v], -1))
        invalid.append(~torch.isfinite(r).all(-1))
        r = torch.nan_to_num(r)
        imgs.append(torch.stack([0.5 + 0.5 * torch.sin(3 * r[..., 0]), 0.5 + 0.5 * torch.sin(3 * r[..., 1]),
                                 0.5 + 0.5 * r[..., 2]]).float())
    return torch.stack(imgs), torch.stack(invalid)


@pytest.mark.parametrize("scale", [0.5, 0.37])
def test_resize_frame_matches_the_scaled_rig(scale):
    rig = synthetic.default_rig(0.1)
    big, invalid = _ray_image(rig)
    small_rig = rig.scaled(scale)
    want, want_invalid = _ray_image(small_rig)
    got = resize_frame({"images": big, "masks": invalid, "name": "x"}, small_rig, scale)
    assert got["name"] == "x" and got["images"].shape == want.shape
    assert not (got["masks"] == False)[want_invalid].any()  # noqa: E712  (never valid outside the FoV)
    ok = ~got["masks"]
    assert ok.float().mean() > 0.6
    err = (got["images"] - want).abs().amax(1)[ok]
    # the corner-aligned mapping, half a pixel off at the edges, is several times worse
    other = F.interpolate(big, size=want.shape[-2:], mode="bilinear", align_corners=True)
    assert float(err.mean()) < 5e-3 and float(err.mean()) < 0.25 * float((other - want).abs().amax(1)[ok].mean())
    assert torch.all(got["images"][got["masks"][:, None].expand_as(got["images"])] == 0)


def test_demo_with_a_model(checkpoints, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--model", checkpoints[True], "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "MAE" in text and "OptAUC" in text and "normal head" in text and "network" in text
    for name in ("inputs.png", "panorama.png", "inverse_depth.png", "confidence.png", "entropy.png",
                 "normals.png", "gt_inverse_depth.png", "error.png", "overview.png"):
        assert (out / name).stat().st_size > 300, name
    cfg = sample_config("sunny_single")
    out2 = tmp_path / "demo2"
    assert main(["demo", "--model", checkpoints[False], "--data", str(cfg.parent), "--out", str(out2),
                 "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "no ground truth" in text and "plane fit" not in text  # the measures need ground truth
    assert (out2 / "normals.png").exists() and not (out2 / "gt_inverse_depth.png").exists()


def test_shipped_model_loader(checkpoints, tmp_path, capsys):
    folder = str(tmp_path / "models")
    with pytest.raises(FileNotFoundError, match="no shipped model 'omnimvs_c4_synthetic'.*no model is installed"):
        models.model_info(folder=folder)
    ev = {"source": "2 held-out synthetic scenes",
          "results": {"network": {"measures": {"mae": 3.0, "rms": 4.5}, "frames": [{"mae": 2.0}, {"mae": 4.0}]}}}
    eval_json = tmp_path / "eval.json"
    eval_json.write_text(json.dumps(ev))
    info = models.package(checkpoints[True], "tiny_test", description="a test model", command="fastsweep train --x",
                          eval_results=str(eval_json), folder=folder)
    assert info.installed and info.recipe["command"] == "fastsweep train --x"
    assert info.measures["network"]["measures"]["mae"] == 3.0 and info.meta["measured_on"] == ev["source"]
    assert "frames" not in info.measures["network"]  # the per-frame rows stay in the eval JSON
    # printing the info gives the recipe and the headline measures in a few lines, not the JSON
    text = repr(info).splitlines()
    assert text[0] == "tiny_test: a test model" and "fastsweep train --x" in text[1]
    assert any(ln.strip() == "network: MAE 3.00, RMS 4.50" for ln in text) and len(text) <= 6, text
    assert models.list_models(folder) == ["tiny_test"]
    assert torch.load(info.path, weights_only=True)["optimizer"] is None
    net = models.load_pretrained("tiny_test", folder=folder)
    ref, _ = load_model(checkpoints[True])
    assert not net.training and all(torch.equal(a, b) for a, b in zip(net.state_dict().values(),
                                                                        ref.state_dict().values()))
    assert models.resolve_checkpoint("tiny_test", folder=folder) == info.path
    assert models.resolve_checkpoint(checkpoints[True]) == checkpoints[True]
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        models.resolve_checkpoint(str(tmp_path / "nothing.pt"))
    with pytest.raises(FileNotFoundError, match="no shipped model 'nope'.*shipped models: tiny_test"):
        models.resolve_checkpoint("nope", folder=folder)
    # a damaged weights file fails its hash; a missing one names the file
    with open(info.path, "ab") as fh:
        fh.write(b"x")
    with pytest.raises(ValueError, match="sha256"):
        models.load_pretrained("tiny_test", folder=folder)
    (tmp_path / "models" / "tiny_test.pt").unlink()
    with pytest.raises(FileNotFoundError, match="tiny_test.pt: the weights of shipped model 'tiny_test' are not installed"):
        models.load_pretrained("tiny_test", folder=folder)
    # the commands take a shipped name where they take a checkpoint, with the same clear error (one
    # line, exit status 2)
    capsys.readouterr()
    assert main(["predict", "no_such_model", "--data", str(tmp_path), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no shipped model 'no_such_model'" in err[0], err


def test_stitched_panorama_at_the_true_depth_is_the_scene():
    from fastsweep.inference import stitch_panorama

    frame = synthetic.make_frame(3, scale=0.15)  # 115x120 images: texture aliasing leaves ~1 % error
    H, W, D = 32, 128, 48
    gt = synthetic.ground_truth(frame.scene, H, W, D, frame.rig.min_depth)
    pano = stitch_panorama(frame.rig, frame.images, frame.masks, gt["index"], D)
    assert pano.shape == (3, H, W)
    err = (pano - gt["colour"]).abs().mean(0)
    # cameras whose view is blocked still vote (no occlusion test): a few pixels are off
    assert float(err.median()) < 0.02 and float((err < 0.05).float().mean()) > 0.85
    wrong = (stitch_panorama(frame.rig, frame.images, frame.masks, 0.6 * gt["index"], D) - gt["colour"]).abs()
    assert float(wrong.mean(0).median()) > 3 * float(err.median())


def test_the_shipped_model_works_out_of_the_box(tmp_path):
    """The model in the package (fastsweep/models) loads with its checksum, predicts on a real
    capture, and is a trained network: on held-out synthetic scenes its index error is far below
    what the same architecture reaches untrained (~23 % MAE at these sizes)."""
    info = models.model_info()
    assert info.installed, "the shipped model's weights are missing from fastsweep/models"
    net = models.load_pretrained()
    assert not net.training and net.config["base_channels"] in (4, 8)
    from fastsweep.evaluate import evaluate_network

    H, W = net.config["size"]
    batch = fsdata.synthetic_batch(net.rig, fsdata.validation_seeds(2), (H, W), net.config["num_indices"])
    with torch.no_grad():
        res = evaluate_network(net, [batch], plane_fit=False)
    assert res["measures"]["mae"] < 8.0, res["measures"]
    cfg = sample_config("itbt_sample")
    assert main(["predict", "--data", str(cfg.parent), "--out", str(tmp_path / "pred"), "--frames", "1",
                 "--device", "cpu"]) == 0
    conf = np.load(tmp_path / "pred" / "00001" / "confidence.npy")
    assert conf.shape == (H, W) and np.isfinite(conf).all() and 0 < conf.min() and conf.max() < 1
    assert (tmp_path / "pred" / "00001" / "points.ply").stat().st_size > 1000


def test_checkpoint_files_that_are_not_checkpoints_name_the_file(tmp_path, checkpoints):
    import pickle

    from fastsweep.checkpoint import load_checkpoint

    (tmp_path / "text.pt").write_text("hello\n")
    good = open(checkpoints[True], "rb").read()
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) // 2])
    with open(tmp_path / "foreign.pt", "wb") as fh:
        pickle.dump({1: {1, 2}}, fh)  # a pickle of objects torch.load(weights_only=True) refuses
    torch.save({"state": 1}, tmp_path / "other.pt")
    for name in ("text.pt", "truncated.pt", "foreign.pt", "other.pt"):
        with pytest.raises(ValueError, match=rf"{name}: not a fastsweep checkpoint"):
            load_checkpoint(tmp_path / name)


def test_a_failed_save_leaves_no_partial_file(tmp_path, checkpoints):
    net, _ = load_model(checkpoints[True])
    (tmp_path / "taken").mkdir()
    with pytest.raises(IsADirectoryError, match="taken: is a folder"):
        save_checkpoint(tmp_path / "taken", net)

    def full_disk(obj, f, *a, **k):
        open(f, "wb").write(b"partial")
        raise OSError(28, "No space left on device")

    import unittest.mock

    with unittest.mock.patch("torch.save", full_disk), pytest.raises(OSError, match="No space left"):
        save_checkpoint(tmp_path / "model.pt", net)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_a_model_for_four_cameras_refuses_a_two_camera_rig(checkpoints):
    net, _ = load_model(checkpoints[True])
    two = fs.Rig(net.rig.cameras[:2], net.rig.poses[:2], min_depth=net.rig.min_depth)
    with pytest.raises(ValueError, match="trained for 4 cameras, the capture has 2"):
        bind_network(net, two)
