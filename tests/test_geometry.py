import math

import pytest
import torch

import fastsweep as fs
from fastsweep.geometry import feature_pixel_divisors, image_to_feature_pixels
from conftest import sample_config


def test_equirect_rays_frame():
    H, W = 9, 16
    rays = fs.equirect_rays(H, W, phi_max_deg=45.0)
    assert rays.shape == (H, W, 3)
    assert torch.allclose(rays.norm(dim=-1), torch.ones(H, W, dtype=torch.float64))
    c = (H - 1) // 2
    assert torch.allclose(rays[c, W // 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rays[c, 0], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rays[c, W // 4], torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    # row 0 looks up (y down): latitude −φ_max
    assert float(rays[0, W // 2, 1]) == pytest.approx(-math.sin(math.pi / 4))
    assert float(rays[-1, W // 2, 1]) == pytest.approx(math.sin(math.pi / 4))


def test_inverse_depths_and_conversions():
    q = fs.inverse_depths(96, 0.5)
    assert q[0] == 0 and float(q[-1]) == pytest.approx(2.0) and q.shape == (96,)
    assert torch.allclose(torch.diff(q), torch.full((95,), 2.0 / 95, dtype=torch.float64))
    q2 = fs.inverse_depths(5, 1.0, 10.0)
    assert float(q2[0]) == pytest.approx(0.1)
    idx = torch.tensor([0.0, 1.5, 4.0], dtype=torch.float64)
    depth = fs.index_to_depth(idx, 5, 1.0, 10.0)
    assert float(depth[0]) == pytest.approx(10.0) and float(depth[-1]) == pytest.approx(1.0)
    assert torch.allclose(fs.depth_to_index(depth, 5, 1.0, 10.0), idx)
    assert torch.allclose(fs.inverse_depth_to_index(fs.index_to_inverse_depth(idx, 96, 0.5), 96, 0.5), idx)
    assert math.isinf(float(fs.index_to_depth(torch.tensor(0.0), 96, 0.5)))
    with pytest.raises(ValueError, match="min_depth"):
        fs.inverse_depths(10, 0.0)
    with pytest.raises(ValueError, match="N"):
        fs.inverse_depths(1, 1.0)


def test_sweep_grid_projects_sphere_points():
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))
    q = fs.inverse_depths(4, rig.min_depth)
    H, W = 6, 20
    grid = fs.sweep_grid(rig, q, H, W, dtype=torch.float64)
    assert grid.shape == (4, 4, H, W, 2) and grid.dtype == torch.float64
    rays = fs.equirect_rays(H, W)
    for k in range(4):
        for i in range(1, 4):
            pts = rays / q[i]
            uv = rig.cameras[k].project(rig.rig_to_camera(k, pts))
            assert torch.allclose(grid[k, i], uv, equal_nan=True, atol=1e-9)
        # q = 0: the direction alone, camera translation drops out
        uv_inf = rig.cameras[k].project(rays @ rig.rotations[k])
        assert torch.allclose(grid[k, 0], uv_inf, equal_nan=True)
    # each camera sees about 220° of the 360° panorama
    seen = torch.isfinite(grid[..., 0]).float().mean(dim=(1, 2, 3))
    assert torch.all(seen > 0.4) and torch.all(seen < 0.8)


def test_sweep_grid_stride_convention():
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))
    q = fs.inverse_depths(3, rig.min_depth)
    g1 = fs.sweep_grid(rig, q, 5, 12, stride=1, dtype=torch.float64)
    g4 = fs.sweep_grid(rig, q, 5, 12, stride=4, dtype=torch.float64)
    # image pixel (u, v) is feature pixel (u/s, v/s): no half-pixel shift
    assert torch.allclose(g4 * 4, g1, equal_nan=True)


@pytest.mark.parametrize("stride", [2, 4])
def test_sweep_grid_omnimvs_feature_pixels(stride):
    """Issue 26: OmniMVS maps image pixel u to feature pixel u·(w_f − 1)/(w − 1), w_f = ⌈w/s⌉ (its
    grid 2u/(w − 1) − 1 read by grid_sample(align_corners=True) on the stride-s map), and a
    negative image coordinate reads zero; the image's first and last pixels land on the map's.
    At odd sizes (w − 1 = s·(w_f − 1)) it is the centre convention."""
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))  # 768×800
    q = fs.inverse_depths(3, rig.min_depth)
    image = fs.sweep_grid(rig, q, 5, 12, dtype=torch.float64)
    omni = fs.sweep_grid(rig, q, 5, 12, stride=stride, dtype=torch.float64, feature_pixels="omnimvs")
    h, w = 768, 800
    hf, wf = -(-h // stride), -(-w // stride)
    assert feature_pixel_divisors((h, w), stride, "omnimvs") == ((w - 1) / (wf - 1), (h - 1) / (hf - 1))
    assert feature_pixel_divisors((h, w), stride) == (stride, stride)
    want = image * torch.tensor([(wf - 1) / (w - 1), (hf - 1) / (h - 1)], dtype=torch.float64)
    torch.testing.assert_close(omni, want, rtol=1e-15, atol=1e-12, equal_nan=True)
    edges = torch.tensor([[0.0, 0.0], [w - 1.0, h - 1.0]], dtype=torch.float64)
    torch.testing.assert_close(image_to_feature_pixels(edges, feature_pixel_divisors((h, w), stride, "omnimvs"),
                                                       "omnimvs"),
                               torch.tensor([[0.0, 0.0], [wf - 1.0, hf - 1.0]], dtype=torch.float64), rtol=1e-15, atol=0)
    centre = fs.sweep_grid(rig, q, 5, 12, stride=stride, dtype=torch.float64)
    assert (omni - centre).abs().nan_to_num().max() > 0.2  # up to half a feature pixel at the far edge
    negative = torch.tensor([[-0.25, 10.0], [10.0, -1e-9], [3.0, 4.0]], dtype=torch.float64)
    out = image_to_feature_pixels(negative, (2.5, 2.5), "omnimvs")
    assert out[:2].isnan().all() and out[2].tolist() == [1.2, 1.6]
    assert image_to_feature_pixels(negative, (2.5, 2.5), "centre")[:2].isfinite().all()
    assert feature_pixel_divisors((767, 799), 2, "omnimvs") == (2.0, 2.0)  # odd sizes: u/2 exactly
    assert feature_pixel_divisors((3, 2), 2, "omnimvs") == (math.inf, 2.0)  # a one-pixel-wide map: all at 0


def test_normals_from_index_plane():
    # a horizontal floor 1 m below the rig: index map from the exact depth along each ray
    H, W, D, min_depth = 31, 64, 96, 0.5
    rays = fs.equirect_rays(H, W, phi_max_deg=45.0)
    depth = torch.where(rays[..., 1] > 0.05, 1.0 / rays[..., 1].clamp_min(1e-9), torch.full_like(rays[..., 1], math.inf))
    idx = fs.depth_to_index(depth, D, min_depth)[None]
    n = fs.normals_from_index(idx, D, min_depth)
    floor = rays[..., 1] > 0.3
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    assert torch.allclose(n[0].permute(1, 2, 0)[floor], up.expand(int(floor.sum()), 3), atol=1e-6)


# ---- the 11×11 plane fit (the paper's baseline normals) -----------------------------------------


def _plane_index(H, W, normal, offset, D=96, min_depth=0.5, phi_max_deg=45.0):
    """The index map of the plane ``n·p = offset`` seen from the rig centre (inf where the ray
    misses it), rendered through the equirect rays."""
    rays = fs.equirect_rays(H, W, phi_max_deg)
    t = offset / (rays @ normal)
    depth = torch.where(t > 0, t, torch.full_like(t, math.inf))
    return fs.depth_to_index(depth, D, min_depth)[None]


@pytest.mark.parametrize("normal", [(0.3, 0.8, -0.5), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (-0.2, 0.1, 0.97)])
def test_plane_fit_recovers_a_plane(normal):
    H, W, D, md = 31, 64, 96, 0.5
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    idx = _plane_index(H, W, n, 1.5, D, md)
    fit = fs.geometry.normals_from_index_plane_fit(idx, D, md)
    assert fit.shape == (1, 3, H, W) and fit.dtype == torch.float64
    seen = idx[0] > 0  # index 0: the ray misses the plane (infinitely far)
    defined = torch.isfinite(fit[0]).all(0)
    # defined exactly where the pixel's own point is finite (its window has plenty of points)
    assert torch.equal(defined, seen) and int(seen.sum()) > 100
    # facing the rig centre: the plane's points p have n·p = 1.5 > 0, so the normal is −n, at
    # every defined pixel: the seam columns (windows that wrap) and the top and bottom rows
    # (windows cut off at the border) included
    got = fit[0].permute(1, 2, 0)[defined]
    assert torch.allclose(got, (-n).expand_as(got), atol=1e-9, rtol=0)
    # float32 index maps give float32 normals, still tight
    fit32 = fs.geometry.normals_from_index_plane_fit(idx.float(), D, md)
    assert fit32.dtype == torch.float32
    assert torch.allclose(fit32[0].permute(1, 2, 0)[defined], (-n).float().expand_as(got), atol=2e-4, rtol=0)


def test_plane_fit_sphere_is_radial_and_curvature_sensible():
    H, W, D, md = 41, 160, 96, 0.5
    rays = fs.equirect_rays(H, W)
    # a sphere of radius 3 around the rig centre: every window is symmetric in longitude, so the
    # normal is radial up to the latitude asymmetry; the truncated border rows tilt (one-sided
    # windows on a curved surface)
    idx = fs.depth_to_index(torch.full((H, W), 3.0, dtype=torch.float64), D, md)[None]
    fit = fs.geometry.normals_from_index_plane_fit(idx, D, md)[0].permute(1, 2, 0)
    ang = torch.rad2deg(torch.acos((fit * -rays).sum(-1).clamp(-1, 1)))
    interior = ang[5:-5]
    assert float(interior.max()) < 0.3, float(interior.max())
    assert torch.allclose(fit[H // 2], -rays[H // 2], atol=1e-9)  # the equator: symmetric both ways
    assert float(ang[0].max()) < 10.0 and float(ang[0].max()) > float(interior.max())
    # an object: a unit sphere off the centre; the plane fit approximates its radial normals,
    # worse for the bigger window (more curvature inside it) and at the silhouette
    c = torch.tensor([2.0, 0.3, 1.0], dtype=torch.float64)
    b = rays @ c
    disc = b * b - (c @ c - 1.0)
    t = b - torch.sqrt(disc.clamp_min(0))
    depth = torch.where((disc > 0) & (t > 0), t, torch.full_like(t, math.inf))
    idx = fs.depth_to_index(depth, D, md)[None]
    P = rays * depth[..., None]
    true = torch.nn.functional.normalize(P - c, dim=-1)  # outward: the side the rig centre sees
    med = {}
    for window in (5, 11):
        fit = fs.geometry.normals_from_index_plane_fit(idx, D, md, window=window)[0].permute(1, 2, 0)
        ok = torch.isfinite(fit).all(-1)
        on = torch.isfinite(depth)
        assert not (ok & ~on).any() and ok.sum() >= 0.95 * on.sum()  # lone silhouette tips may lack 3 points
        assert torch.all((fit[ok] * P[ok]).sum(-1) < 0)  # facing the centre
        a = torch.rad2deg(torch.acos((fit[ok] * true[ok]).sum(-1).clamp(-1, 1)))
        med[window] = float(a.median())
    assert med[5] < med[11] < 6.0, med


def test_plane_fit_columns_wrap():
    # rotating the scene about the vertical axis by k columns rolls the map by k and rotates the
    # normals by the same angle, at every column (the seam is nowhere special)
    H, W, D, md, k = 21, 48, 32, 0.5, 7
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 1, 4, 8, generator=g, dtype=torch.float64) * 20 + 5
    smooth = torch.nn.functional.interpolate(base, size=(H, W), mode="bicubic", align_corners=False)[:, 0]
    fit = fs.geometry.normals_from_index_plane_fit(smooth, D, md)
    fit_r = fs.geometry.normals_from_index_plane_fit(torch.roll(smooth, k, dims=2), D, md)
    a = 2 * math.pi * k / W  # ray(y, x + k) = R ray(y, x), lon = x·2π/W + const, ray_x = −cos lon, ray_z = sin lon
    c, s = math.cos(a), math.sin(a)
    R = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
    rays = fs.equirect_rays(H, W)
    assert torch.allclose(R @ torch.roll(rays, k, dims=1)[..., None], rays[..., None], atol=1e-12)  # R ray(x-k) = ray(x)
    want = torch.roll(torch.einsum("ij,bjhw->bihw", R, fit), k, dims=3)
    assert torch.allclose(fit_r, want, atol=1e-9)


def test_plane_fit_undefined_pixels_and_gradient():
    H, W, D, md = 9, 16, 16, 0.5
    idx = torch.full((2, H, W), 6.0, dtype=torch.float64)
    idx[0, 2:5, 3:6] = 0.0  # a hole at infinity
    valid = torch.ones(2, H, W, dtype=torch.bool)
    valid[1, :, 10] = False
    fit = fs.geometry.normals_from_index_plane_fit(idx, D, md, window=3, valid=valid)
    undefined = ~torch.isfinite(fit).all(1)
    assert torch.equal(undefined[0, 2:5, 3:6], torch.ones(3, 3, dtype=torch.bool))
    assert undefined[1, :, 10].all() and not undefined[1, :, 9].any()
    assert torch.allclose(fit.norm(dim=1)[~undefined], torch.ones(int((~undefined).sum()), dtype=torch.float64))
    # a single row: the points of a constant-depth row lie on a circle, a plane exists; one column
    # whose points lie on a vertical line (depth 2/cos lat), all else at infinity: no plane
    row = fs.geometry.normals_from_index_plane_fit(torch.full((1, 1, 12), 6.0, dtype=torch.float64), D, md, window=3)
    assert torch.isfinite(row).all()
    lat = torch.asin(fs.equirect_rays(5, 12)[:, 4, 1])
    line = torch.zeros(1, 5, 12, dtype=torch.float64)
    line[0, :, 4] = fs.depth_to_index(2.0 / torch.cos(lat), D, md)
    assert torch.isnan(fs.geometry.normals_from_index_plane_fit(line, D, md, window=3)).all()
    line[0, 2, 5] = line[0, 2, 4]  # one point off the line: a plane again where the window sees it
    assert torch.isfinite(fs.geometry.normals_from_index_plane_fit(line, D, md, window=3)[0, :, 1:4, 4]).all()
    # gradients: finite everywhere (zero at undefined pixels), and right where defined
    x = (idx + 0.3 * torch.rand(2, H, W, dtype=torch.float64)).requires_grad_(True)
    n = fs.geometry.normals_from_index_plane_fit(x, D, md, window=3)
    ok = torch.isfinite(n).all(1)
    loss = torch.where(ok[:, None], n, 0.0).sum()
    (gx,) = torch.autograd.grad(loss, x)
    assert torch.isfinite(gx).all()
    small = (torch.rand(1, 5, 7, dtype=torch.float64) * 4 + 4).requires_grad_(True)
    w = torch.randn(1, 3, 5, 7, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: (fs.geometry.normals_from_index_plane_fit(t, D, md, window=3) * w).sum(),
                                    (small,))
    with pytest.raises(ValueError, match="window"):
        fs.geometry.normals_from_index_plane_fit(idx, D, md, window=4)
    with pytest.raises(ValueError, match=r"index: expected shape \(B, H, W\)"):
        fs.geometry.normals_from_index_plane_fit(idx[0], D, md)


def test_plane_fit_normal_loss():
    H, W, D, md = 15, 40, 32, 0.5
    n = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)  # the floor y = 1 m: its normal facing the rig is up
    idx = _plane_index(H, W, -n, 1.0, D, md)
    gt = n.view(1, 3, 1, 1).expand(1, 3, H, W).clone()
    valid = idx > 0
    loss = fs.losses.plane_fit_normal_loss(idx, gt, valid, D, md)
    assert float(loss) < 1e-9
    # tilt the ground truth by 0.1 rad: the loss is that angle
    t = torch.tensor([0.0, -math.cos(0.1), math.sin(0.1)], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, H, W)
    assert float(fs.losses.plane_fit_normal_loss(idx, t, valid, D, md)) == pytest.approx(0.1, abs=1e-9)
    # differentiable in the index, NaN-free although most pixels (the sky) have no plane
    x = (idx + 0.2 * torch.rand(idx.shape, dtype=torch.float64) * valid).requires_grad_(True)
    fs.losses.plane_fit_normal_loss(x, gt, valid, D, md).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
