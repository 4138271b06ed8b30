import math

import cv2
import numpy as np
import pytest
import torch
import yaml

import fastsweep as fs
from conftest import sample_config


def pixel_grid(cam, step=5.0):
    h, w = cam.image_size
    v, u = torch.meshgrid(torch.arange(0, h, step, dtype=torch.float64),
                          torch.arange(0, w, step, dtype=torch.float64), indexing="ij")
    return torch.stack([u, v], -1).reshape(-1, 2) + 0.37  # off the integer lattice


@pytest.mark.parametrize("name", ["sunny_single", "itbt_sample"])
def test_ocam_roundtrip_whole_fov(name):
    rig = fs.Rig.from_omnimvs_config(sample_config(name))
    for cam in rig.cameras:
        uv = pixel_grid(cam)
        ray = cam.unproject(uv)
        ok = torch.isfinite(ray).all(-1)
        x, y = cam._undo_affine(uv)
        # pixels inside the FoV (and off the sub-pixel disc where inv_poly does not reach 0)
        assert ok.float().mean() > 0.5
        ok &= torch.hypot(x, y) > 1.0
        back = cam.project(ray[ok])
        err = (back - uv[ok]).norm(dim=-1)
        assert float(err.max()) < 1e-3, f"{name}: round-trip error {float(err.max()):.2e} px"
        # rays -> pixels -> rays: the same directions
        assert torch.allclose(cam.unproject(back), ray[ok], atol=1e-9)
        # unit rays, and outside the FoV NaN in both directions
        assert torch.allclose(ray[ok].norm(dim=-1), torch.ones(int(ok.sum()), dtype=torch.float64))
        theta = torch.atan2(-ray[ok][:, 2], ray[ok][:, :2].norm(dim=-1))
        assert float(theta.max()) <= cam.theta_max + 1e-9


@pytest.mark.parametrize("name,lo,hi", [("sunny_single", 0.0, 0.05), ("itbt_sample", 1.0, 5.0)])
def test_ocam_poly_option_is_the_omnimvs_formula(name, lo, hi):
    cfg = yaml.safe_load(open(sample_config(name)))
    rig = fs.Rig.from_omnimvs_config(sample_config(name))
    for c, cam in zip(cfg["cameras"], rig.cameras):
        uv = pixel_grid(cam, 9.0)
        # the OmniMVS cam2world, written out in numpy from the config's own numbers
        p = np.array(c["poly"][1:], dtype=np.float64)
        cc, d, e = c["affine"]
        row_c, col_c = c["center"]
        u, v = uv[:, 0].numpy(), uv[:, 1].numpy()
        inv_det = 1.0 / (cc - d * e)
        xp = inv_det * ((v - row_c) - d * (u - col_c))
        yp = inv_det * (-e * (v - row_c) + cc * (u - col_c))
        rho = np.sqrt(xp ** 2 + yp ** 2)
        z = np.polyval(p[::-1], rho)
        ray = np.stack([yp, xp, -z], -1)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        got = cam.unproject(uv, method="poly")
        ok = torch.isfinite(got).all(-1)
        assert ok.float().mean() > 0.5
        np.testing.assert_allclose(got[ok].numpy(), ray[ok.numpy()], atol=1e-12)
        # poly and inv_poly are separate fits: projecting poly rays back lands off by (SPEC §1)
        back = cam.project(got[ok])
        inside = torch.isfinite(back).all(-1)
        off = (back[inside] - uv[ok][inside]).norm(dim=-1)
        assert lo <= float(off.max()) <= hi, f"{name}: poly/inv_poly disagreement {float(off.max()):.3f} px"


def test_float32_points_match_float64():
    cam = fs.Rig.from_omnimvs_config(sample_config("sunny_single")).cameras[0]
    p = torch.randn(1000, 3, dtype=torch.float64)
    p[:, 2] = p[:, 2].abs()
    uv64 = cam.project(p)
    uv32 = cam.project(p.float())
    assert uv32.dtype == torch.float32
    assert float((uv32.double() - uv64).abs().max()) < 0.05


def random_kb(seed=0):
    g = np.random.default_rng(seed)
    K = np.array([[300 + 20 * g.random(), 0.3, 400 + g.random()], [0, 305 + 20 * g.random(), 380 + g.random()],
                  [0, 0, 1]])
    D = np.array([0.05, -0.01, 0.002, -0.0005]) * (1 + 0.2 * g.standard_normal(4))
    return K, D


def test_kannala_brandt_matches_cv2_fisheye():
    K, D = random_kb()
    cam = fs.KannalaBrandtModel.from_opencv(K, D, (768, 800))
    g = np.random.default_rng(1)
    # directions within 80° of the axis: cv2.fisheye's valid range
    ang = np.radians(80) * np.sqrt(g.random(500))
    phi = 2 * np.pi * g.random(500)
    pts = np.stack([np.sin(ang) * np.cos(phi), np.sin(ang) * np.sin(phi), np.cos(ang)], -1) * (1 + 5 * g.random((500, 1)))
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D, alpha=K[0, 1] / K[0, 0])
    uv = cam.project(torch.from_numpy(pts))
    np.testing.assert_allclose(uv.numpy(), ref.reshape(-1, 2), atol=1e-6)
    ray = cam.unproject(uv)
    np.testing.assert_allclose(ray.numpy(), pts / np.linalg.norm(pts, axis=-1, keepdims=True), atol=1e-9)
    # cv2.fisheye.undistortPoints ignores the skew: compare on a camera without it
    K0 = K.copy()
    K0[0, 1] = 0.0
    cam0 = fs.KannalaBrandtModel.from_opencv(K0, D, (768, 800))
    ref0, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K0, D)
    und = cv2.fisheye.undistortPoints(ref0.reshape(-1, 1, 2), K0, D).reshape(-1, 2)
    ray = cam0.unproject(torch.from_numpy(ref0.reshape(-1, 2)))
    np.testing.assert_allclose((ray[:, :2] / ray[:, 2:]).numpy(), und, rtol=1e-5, atol=1e-6)


def test_kannala_brandt_past_90_degrees_and_fov():
    K, D = random_kb(3)
    cam = fs.KannalaBrandtModel.from_opencv(K, D, (768, 800), max_fov=200)
    p = torch.tensor([[1.0, 0.2, -0.1], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    uv = cam.project(p)
    assert torch.isfinite(uv[0]).all() and torch.isnan(uv[1]).all()
    assert torch.allclose(uv[2], torch.tensor([K[0, 2], K[1, 2]], dtype=torch.float64))
    ray = cam.unproject(uv[:1])
    assert torch.allclose(ray, p[:1] / p[:1].norm(), atol=1e-10)


def test_projection_gradients():
    cam = fs.Rig.from_omnimvs_config(sample_config("sunny_single")).cameras[1]
    p = torch.tensor([[0.3, -0.2, 1.0], [1.0, 0.5, -0.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cam.project, (p,))
    uv = torch.tensor([[300.3, 200.7], [500.2, 420.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cam.unproject, (uv,))
    K, D = random_kb()
    kb = fs.KannalaBrandtModel.from_opencv(K, D, (768, 800))
    p = torch.tensor([[0.3, -0.2, 1.0], [1.0, 0.5, 0.2]], dtype=torch.float64, requires_grad=True)
    uv = torch.tensor([[450.3, 400.7], [380.2, 350.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(kb.project, (p,))
    assert torch.autograd.gradcheck(kb.unproject, (uv,))


def test_rodrigues_matches_cv2():
    g = np.random.default_rng(0)
    r = g.standard_normal((20, 3))
    R = fs.rodrigues(torch.from_numpy(r)).numpy()
    for ri, Ri in zip(r, R):
        np.testing.assert_allclose(Ri, cv2.Rodrigues(ri)[0], atol=1e-12)
    assert torch.equal(fs.rodrigues(torch.zeros(3, dtype=torch.float64)), torch.eye(3, dtype=torch.float64))


@pytest.mark.parametrize("name,K,min_depth", [("sunny_single", 4, 1.65), ("itbt_sample", 4, 0.5)])
def test_load_real_configs(name, K, min_depth):
    rig = fs.Rig.from_omnimvs_config(sample_config(name))
    assert len(rig) == K and rig.min_depth == min_depth
    p = torch.randn(10, 3, dtype=torch.float64)
    for k in range(K):
        assert torch.allclose(rig.camera_to_rig(k, rig.rig_to_camera(k, p)), p)
        # the camera's optical axis in the rig frame is horizontal (cameras around the rig in x–z)
        axis = rig.rotations[k] @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        assert abs(float(axis[1])) < 0.1
    images = fs.load_omnimvs_images(rig)
    assert len(images) == K and images[0].shape == (*rig.cameras[0].image_size, 3)


def test_sunny_rig_geometry():
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))
    # four cameras 0.6 m from the centre, each looking outwards
    assert torch.allclose(rig.translations.norm(dim=-1), torch.full((4,), 0.6, dtype=torch.float64))
    for k in range(4):
        axis = rig.rotations[k] @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        assert float(axis @ rig.translations[k]) == pytest.approx(0.6, abs=1e-9)


def _write_ocamcalib(path, cam):
    def line(vals):
        return " ".join(f"{v:.17g}" for v in vals)

    path.write_text(
        "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB)\n\n"
        f"{len(cam.poly)} {line(cam.poly.tolist())}\n\n"
        "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB)\n\n"
        f"{len(cam.inv_poly)} {line(cam.inv_poly.tolist())}\n\n"
        "#center: \"row\" and \"column\", starting from 0 (C convention)\n\n"
        f"{line(cam.center)}\n\n#affine parameters \"c\", \"d\", \"e\"\n\n{line(cam.affine)}\n\n"
        f"#image size: \"height\" and \"width\"\n\n{cam.image_size[0]} {cam.image_size[1]}\n")


def test_ocamcalib_text_files_and_poses(tmp_path):
    rig = fs.Rig.from_omnimvs_config(sample_config("itbt_sample"))
    paths = []
    for k, cam in enumerate(rig.cameras):
        p = tmp_path / f"calib_results_{k}.txt"
        _write_ocamcalib(p, cam)
        paths.append(p)
    (tmp_path / "poses.txt").write_text("# rx ry rz tx ty tz\n" + "\n".join(
        ", ".join(f"{v:.17g}" for v in pose) for pose in rig.poses.tolist()) + "\n")
    rig2 = fs.Rig.from_ocamcalib(paths, tmp_path / "poses.txt", max_fov=220.0)
    pts = torch.randn(100, 3, dtype=torch.float64)
    for k in range(4):
        a = rig.cameras[k].project(rig.rig_to_camera(k, pts))
        b = rig2.cameras[k].project(rig2.rig_to_camera(k, pts))
        assert torch.allclose(a, b, equal_nan=True)
    (tmp_path / "bad.txt").write_text("1 2 3 4 5 6\n")
    with pytest.raises(ValueError, match="bad.txt"):
        fs.Rig.from_ocamcalib(paths, tmp_path / "bad.txt")


def test_opencv_rig():
    K, D = random_kb()
    rig = fs.Rig.from_opencv([K, K], [D, D], [[0, 0, 0, 0.1, 0, 0], [0, math.pi, 0, -0.1, 0, 0]],
                             [(768, 800)] * 2, max_fov=190)
    assert isinstance(rig.cameras[1], fs.KannalaBrandtModel)
    assert rig.cameras[0].max_fov == 190


def test_valid_mask_from_model():
    cam = fs.Rig.from_omnimvs_config(sample_config("sunny_single")).cameras[0]
    m = cam.valid_mask()
    assert m.shape == cam.image_size and m.dtype == torch.bool
    assert m[383, 399] and not m[0, 0] and not m[-1, -1]
    m2 = cam.valid_mask(stride=2)
    assert m2.shape == (384, 400) and torch.equal(m2, m[::2, ::2])


def test_bad_camera_inputs():
    cam = fs.OCamModel(inv_poly=[100.0, 60.0], poly=[-60.0, 0.0, 0.001], center=[50, 60], image_size=(100, 120))
    with pytest.raises(ValueError, match=r"points: expected shape \(\.\.\., 3\)"):
        cam.project(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"uv: expected shape \(\.\.\., 2\)"):
        cam.unproject(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="poses"):
        fs.Rig([cam, cam], torch.zeros(3, 6))
    with pytest.raises(ValueError, match="method"):
        cam.unproject(torch.zeros(1, 2), method="fast")


def test_broken_omnimvs_configs_name_the_file_and_camera(tmp_path):
    import yaml

    good = yaml.safe_load(open(sample_config("sunny_single")))

    def write(name, mutate):
        cfg = yaml.safe_load(yaml.safe_dump(good))
        mutate(cfg)
        path = tmp_path / name
        path.write_text(yaml.safe_dump(cfg))
        return path

    cases = [
        (write("no_poly.yaml", lambda c: c["cameras"][1].pop("poly")), r"no_poly.yaml: camera 1: missing poly"),
        (write("pose5.yaml", lambda c: c["cameras"][2].update(pose=c["cameras"][2]["pose"][:5])),
         r"pose5.yaml: camera 2: pose: expected 6 values"),
        (write("count.yaml", lambda c: c["cameras"][0].update(inv_poly=[3, 1.0, 2.0])),
         r"count.yaml: camera 0: inv_poly: leading count 3 does not match 2"),
        (write("nocams.yaml", lambda c: c.update(cameras=[])), r"nocams.yaml: not an OmniMVS config"),
    ]
    (tmp_path / "binary.yaml").write_bytes(b"\x00\xff\xfe: [")
    cases.append((tmp_path / "binary.yaml", r"binary.yaml: not a YAML file"))
    for path, msg in cases:
        with pytest.raises(ValueError, match=msg):
            fs.Rig.from_omnimvs_config(path)
    with pytest.raises(FileNotFoundError, match="nowhere.yaml: OmniMVS config not found"):
        fs.Rig.from_omnimvs_config(tmp_path / "nowhere.yaml")


def test_valid_masks_on_the_real_rigs_are_the_unprojection_test():
    # the closed form Rig.valid_masks uses is the same test unproject() makes (item 2 of issue 17:
    # one implementation, the fast one), at full resolution on both captures' first camera
    for name in ("sunny_single", "itbt_sample"):
        cam = fs.Rig.from_omnimvs_config(sample_config(name)).cameras[0]
        h, w = cam.image_size
        rows = torch.arange(0, h, 3, dtype=torch.float64)
        vv, uu = torch.meshgrid(rows, torch.arange(w, dtype=torch.float64), indexing="ij")
        slow = torch.isfinite(cam.unproject(torch.stack([uu, vv], -1))).all(-1)
        assert torch.equal(cam.valid_mask()[::3], slow), name
