import math

import pytest
import torch
import torch.nn.functional as F

import fastsweep as fs
from fastsweep import synthetic
from fastsweep.classical import classical_sweep
from fastsweep.evaluate import frame_measures


@pytest.fixture(scope="module")
def frame():
    return synthetic.make_frame(seed=3, scale=0.25)


def test_default_rig_is_the_omnimvs_geometry():
    rig = synthetic.default_rig()
    assert len(rig) == 4 and rig.cameras[0].image_size == (768, 800) and rig.cameras[0].max_fov == 220
    assert torch.allclose(rig.translations.norm(dim=-1), torch.full((4,), 0.6, dtype=torch.float64))
    cam = rig.cameras[0]
    # the lens reaches 110° from the axis inside the image
    edge = cam.project(torch.tensor([[math.sin(math.radians(109.9)), 0.0, math.cos(math.radians(109.9))]],
                                    dtype=torch.float64))
    assert torch.isfinite(edge).all() and 0 <= float(edge[0, 0]) < 800
    # the direct polynomial (the OmniMVS unprojection option) agrees with the exact inverse
    uv = torch.tensor([[500.0, 300.0], [700.0, 383.5]], dtype=torch.float64)
    assert torch.allclose(cam.unproject(uv, method="poly"), cam.unproject(uv), atol=1e-3)


def test_scenes_are_seeded_and_reproducible():
    a, b, c = synthetic.random_scene(1), synthetic.random_scene(1), synthetic.random_scene(2)
    assert a.objects == b.objects and a.room_lo == b.room_lo
    assert a.objects != c.objects
    rig = synthetic.default_rig(0.125)
    ia, _ = synthetic.render(a, rig)
    ib, _ = synthetic.render(b, rig)
    assert torch.equal(ia, ib)


def test_objects_close_to_the_rig_occlude(frame):
    gt = synthetic.ground_truth(frame.scene, 40, 160, 64, frame.rig.min_depth)
    assert gt["valid"].all()
    assert float(gt["depth"].min()) < 2.0  # objects within 2 m of the centre
    # depth discontinuities (occluding contours) exist
    jump = (gt["depth"][:, 1:] - gt["depth"][:, :-1]).abs()
    assert int((jump > 1.0).sum()) > 10


def test_ground_truth_reprojects_onto_the_same_colour_in_every_camera(frame):
    """The rig-centre ground truth is consistent with the camera images: the 3D point at the
    ground-truth depth lands, in each camera that sees it unoccluded, on the surface's colour."""
    H, W = 40, 160
    rig, scene = frame.rig, frame.scene
    gt = synthetic.ground_truth(scene, H, W, 64, rig.min_depth)
    rays = fs.equirect_rays(H, W)
    checked = 0
    for scale, must_match in ((1.0, True), (1.25, False)):
        P = rays * (gt["depth"].double() * scale)[..., None]
        for k, cam in enumerate(rig.cameras):
            uv = cam.project(rig.rig_to_camera(k, P))
            h, w = cam.image_size
            g = torch.stack([2 * uv[..., 0] / (w - 1) - 1, 2 * uv[..., 1] / (h - 1) - 1], -1)
            img = frame.images[k].permute(2, 0, 1)[None].double()
            seen = F.grid_sample(img, torch.nan_to_num(g, nan=-5.0)[None], align_corners=True)[0]
            c = rig.translations[k]
            d = P - c
            dist = d.norm(dim=-1)
            t, _, _ = scene.intersect(c.expand(H * W, 3).clone(), (d / dist[..., None]).reshape(-1, 3))
            visible = torch.isfinite(uv[..., 0]) & ((t.reshape(H, W) - dist).abs() < 1e-3)
            diff = (seen - gt["colour"].double()).abs().mean(0)[visible]
            if must_match:
                assert visible.float().mean() > 0.3
                assert float(diff.median()) < 0.02
                checked += 1
            else:
                # off the true depth no point is even on a surface: the 'visible' test fails
                assert visible.float().mean() < 0.05
    assert checked == 4


def test_classical_pipeline_beats_constant_and_confidence_ranks(frame):
    H, W, D = 40, 160, 48
    gt = synthetic.ground_truth(frame.scene, H, W, D, frame.rig.min_depth)
    res = classical_sweep(frame.rig, frame.images, frame.masks, H, W, D, stride=1)
    out = res["out"]
    m = frame_measures(out.index[0], out.confidence[0], out.entropy[0], out.prob_at_index[0], gt["index"],
                       gt["valid"], D)
    const = torch.full_like(gt["index"], float(gt["index"].median()))
    const_mae = fs.metrics.index_errors(const, gt["index"], gt["valid"], D)["mae"]
    assert m["mae"] < 0.6 * const_mae, (m, const_mae)
    assert m["auc_c"] < 0.6 * m["auc_random"], m
    assert m["auc_c"] >= m["opt_auc"] - 1e-9
    assert res["panorama"].shape == (3, H, W)


def test_demo_cli_writes_its_files(tmp_path, capsys):
    from fastsweep.cli import main

    rc = main(["demo", "--size", "128x32", "--num-indices", "32", "--scale", "0.25", "--out", str(tmp_path),
               "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "MAE" in text and "OptAUC" in text
    for name in ("inputs.png", "panorama.png", "inverse_depth.png", "confidence.png", "entropy.png",
                 "gt_inverse_depth.png", "overview.png"):
        assert (tmp_path / name).stat().st_size > 1000, name


def test_demo_on_a_real_capture(tmp_path, capsys):
    from conftest import sample_config
    from fastsweep.cli import main

    cfg = sample_config("sunny_single")
    rc = main(["demo", "--data", str(cfg.parent), "--size", "128x32", "--num-indices", "24", "--out",
               str(tmp_path), "--quiet"])
    assert rc == 0
    assert "no ground truth" in capsys.readouterr().out
    assert (tmp_path / "overview.png").exists() and not (tmp_path / "gt_inverse_depth.png").exists()
