"""fastsweep.nn: the wrap-around and transfer convolutions, the 3D blocks, the input
standardisation, the normal head and OmniMVSNet — OmniMVS's layout checked tensor by tensor
against the official network (hyu-cvlab/omnimvs-pytorch ``module/network.py``, read here as a
list of names and shapes and a functional forward) — at a tiny size that keeps all five levels
(C = 2, D = 32, 64×256 output: 1×2×8 at 1/32; 4 cameras of 48×50)."""

import copy
import io
import math
import warnings

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import fastsweep as fs
import fastsweep.nn.network as network_module
import fastsweep.nn.resample as resample_module
from conftest import tolerance_check
from fastsweep.testing import gradients_check, outputs_check, parameter_gradient_scales
from fastsweep import synthetic
from fastsweep.checkpoint import load_checkpoint, load_model, save_checkpoint
from fastsweep.models import convert_omnimvs, omnimvs_config
from fastsweep.nn import NormalHead, OmniMVSNet, OmniMVSOutput, TransferConv, standardize_images
from fastsweep.nn.heads import ray_frames
from fastsweep.nn.layers import ConvTranspose3dBlock, SepConv3d, WrapConv2d, WrapConv3d, WrapConvTranspose3d

SIZE = (64, 256)
D = 32
C = 2
GEOMETRY = ["sweep.cameras", "sweep.inverse_depths"]  # derived from the rig, not weights


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # at these sizes intra-op threads only add synchronisation (20x slower on a busy 2-core box)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def frame():
    f = synthetic.make_frame(seed=0, scale=1 / 16)  # 4 × 48×50 fisheye images
    gt = synthetic.ground_truth(f.scene, *SIZE, D, f.rig.min_depth)
    images = f.images.permute(0, 3, 1, 2)[None].contiguous()  # (1, K, 3, h, w)
    return f.rig, images, ~f.masks, gt


def make_net(rig, seed=0, **kw):
    torch.manual_seed(seed)
    kw = {"base_channels": C, "num_indices": D, "size": SIZE, **kw}
    return OmniMVSNet(rig, **kw)


def batch(images, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.cat([images, torch.rand(images.shape, generator=g)])  # the frame and a random one


def paper_loss(out, gt, lambda_n=1.0):
    B = out.index.shape[0]
    valid = gt["valid"].expand(B, *SIZE)
    loss = fs.losses.confidence_loss(out.index, out.confidence, gt["index"].expand(B, *SIZE), valid)
    if out.normals is not None:
        loss = loss + lambda_n * fs.losses.normal_loss(out.normals, gt["normals"].expand(B, 3, *SIZE), valid)
    return loss


def circular(x, p):
    return x.index_select(-1, torch.arange(-p, x.shape[-1] + p) % x.shape[-1])


# ---- OmniMVS as its public code builds it (module/network.py, module/basic.py) ------------------
# Every Conv2D/Conv3D/DeConv3D there is an nn.Conv* with bias, then (unless bn=False) a BatchNorm,
# the residual (if given), ReLU (unless relu=False).


def official_layout(C, in_channels=1, K=4):
    """{name: shape} of every tensor of the official OmniMVSNet's state dict at CH = C."""
    out = {}

    def layer(name, shape, bn=True, transposed=False):
        co = shape[1] if transposed else shape[0]
        out[f"{name}.conv.weight"], out[f"{name}.conv.bias"] = shape, (co,)
        if bn:
            for t in ("weight", "bias", "running_mean", "running_var"):
                out[f"{name}.bn.{t}"] = (co,)
            out[f"{name}.bn.num_batches_tracked"] = ()

    layer("feature_layers.layers.0", (C, in_channels, 5, 5))  # conv[1]: 5x5, stride 2
    for i in range(1, 17):  # conv[2-17]: 3x3 (dilated 2, 3, 4 in the last six)
        layer(f"feature_layers.layers.{i}", (C, C, 3, 3))
    layer("feature_layers.layers.17", (C, C, 3, 3), bn=False)
    layer("spherical_sweep.transfer_conv", (C, C, 3, 3), bn=False)
    c2 = 2 * C  # CostCompute doubles CH first
    layer("cost_computes.fusion", (c2, K * C, 3, 3, 3))
    io_ = [(c2, c2)] * 3 + [(2 * c2, c2)] + [(2 * c2, 2 * c2)] * 8 + [(4 * c2, 2 * c2)] + [(4 * c2, 4 * c2)] * 2
    for i, (co, ci) in enumerate(io_):
        layer(f"cost_computes.convs.{i}", (co, ci, 3, 3, 3))
    for i, (ci, co) in enumerate([(4 * c2, 2 * c2), (2 * c2, 2 * c2), (2 * c2, 2 * c2), (2 * c2, c2)], 1):
        layer(f"cost_computes.deconv{i}", (ci, co, 3, 3, 3), transposed=True)
    layer("cost_computes.deconv5", (c2, 1, 3, 3, 3), bn=False, transposed=True)
    return out


def official_state_dict(C, in_channels=1, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for name, shape in official_layout(C, in_channels).items():
        if name.endswith("num_batches_tracked"):
            sd[name] = torch.tensor(7)
        elif name.endswith("running_var"):
            sd[name] = torch.rand(shape, generator=g, dtype=dtype) + 0.5
        else:
            sd[name] = 0.3 * torch.randn(shape, generator=g, dtype=dtype)
    return sd


def _layer(sd, name, x, conv, bn=True, relu=True, residual=None, train=False, **kw):
    y = conv(x, sd[f"{name}.conv.weight"], sd[f"{name}.conv.bias"], **kw)
    if bn:
        # training: the batch's statistics, and nn.BatchNorm's update of sd's running statistics
        # (momentum 0.1, in place) and of its counter
        y = F.batch_norm(y, sd[f"{name}.bn.running_mean"], sd[f"{name}.bn.running_var"], sd[f"{name}.bn.weight"],
                         sd[f"{name}.bn.bias"], training=train, momentum=0.1, eps=1e-5)
        if train:
            sd[f"{name}.bn.num_batches_tracked"] += 1
    if residual is not None:
        y = y + residual
    return F.relu(y) if relu else y


def official_features(sd, im, train=False):
    """FeatureLayers.forward: layer 0, then pairs (i, i+1) with the pair's input as residual of i+1."""
    L = "feature_layers.layers."
    x = _layer(sd, L + "0", im, F.conv2d, train=train, stride=2, padding=2)
    for i in range(1, 17, 2):
        d = 1 if i < 11 else 2 + (i - 11) // 2
        y = _layer(sd, L + str(i), x, F.conv2d, train=train, padding=d, dilation=d)
        x = _layer(sd, L + str(i + 1), y, F.conv2d, residual=x, train=train, padding=d, dilation=d)
    return _layer(sd, L + "17", x, F.conv2d, bn=False, relu=False, padding=1)


def official_transfer(sd, S, K):
    """SphericalSweep.forward's transfer_conv on each camera's (N/2, C, H, W) sweep; cameras
    concatenated along channels and permuted to (K·C, N/2, H/2, W/2), as OmniMVSNet.forward does."""
    per_cam = [_layer(sd, "spherical_sweep.transfer_conv", s.permute(1, 0, 2, 3), F.conv2d, bn=False, relu=False,
                      stride=2, padding=1) for s in S[0].chunk(K, 0)]
    return torch.cat(per_cam, 1).permute(1, 0, 2, 3)[None]


def official_costs(sd, feats, train=False):
    """CostCompute.forward."""
    P = "cost_computes."

    def conv(i, x, stride=1, residual=None):
        return _layer(sd, f"{P}convs.{i}", x, F.conv3d, stride=stride, padding=1, residual=residual, train=train)

    def deconv(i, x, residual=None, last=False):
        return _layer(sd, f"{P}deconv{i}", x, F.conv_transpose3d, bn=not last, relu=not last, residual=residual,
                      train=train, stride=2, padding=1, output_padding=1)

    c = conv(0, _layer(sd, P + "fusion", feats, F.conv3d, padding=1, train=train))
    skips = []
    for k in range(5):
        if k:
            c = conv(3 * k, c, stride=2)
        skips.append(conv(3 * k + 2, conv(3 * k + 1, c)))
    u = skips[4]
    for i, s in zip(range(1, 5), reversed(skips[:4])):
        u = deconv(i, u, residual=s)
    return deconv(5, u, last=True)


# ---- OmniMVS's whole pipeline, restated from its formulas (issue 26) ---------------------------
# dataset.py (makeSphericalRays, buildLookupTable, loadImages), utils/ocam.py (rayToPixel,
# pixelToRay, makeInvisibleMask), utils/image.py (rgb2gray, normalizeImage, pixelToGrid),
# module/network.py (OmniMVSNet.forward): facts of the GPL code, written out here in float64.

EPS = float(np.finfo(np.float64).eps)  # utils/common.py: sys.float_info.epsilon


def official_ray_to_pixel(cam, P):
    """OcamModel.rayToPixel: camera-frame points ``P (3, n)`` -> ``(col, row)`` ``(2, n)``, −1
    where θ from the optical axis passes max_fov/2."""
    norm = torch.sqrt(P[0] ** 2 + P[1] ** 2) + EPS
    theta = torch.atan2(-P[2], norm)
    rho = sum(a * theta ** i for i, a in enumerate(cam.inv_poly.tolist()))  # np.polyval of the reversed list
    theta = theta + math.pi / 2
    x, y = P[1] / norm * rho, P[0] / norm * rho
    (xc, yc), (c, d, e) = cam.center, cam.affine
    out = torch.stack([x * e + y + yc, x * c + y * d + xc])
    return torch.where(theta > math.radians(cam.max_fov) / 2, torch.full_like(out, -1.0), out)


def official_invalid_mask(cam):
    """OcamModel.makeInvisibleMask (what dbhelper writes when a camera has no mask file): each
    pixel through pixelToRay (the direct polynomial), invalid where θ = atan2(ρ, −z) > max_fov/2."""
    h, w = cam.image_size
    rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                                indexing="ij")
    (xc, yc), (c, d, e) = cam.center, cam.affine
    x, y = rows - xc, cols - yc
    invdet = 1.0 / (c - d * e)
    px, py = invdet * (x - d * y), invdet * (-e * x + c * y)
    rho = torch.sqrt(px ** 2 + py ** 2)
    z = sum(p * rho ** i for i, p in enumerate(cam.poly.tolist()))
    return torch.atan2(rho, -z) > math.radians(cam.max_fov) / 2


def official_grids(rig, H, W, D, phi_deg=45.0):
    """Dataset.buildLookupTable: per camera ``(D/2, H, W, 2)`` normalised grids on spheres
    invdepths[2d] (``np.arange(EPS, 1/min_depth + step, step)``: max_depth is 1/EPS), points
    ``depth·rays`` taken to the camera by the inverse pose, ``p[p < 0] = −1e5``, pixelToGrid."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    lon = (xs - W / 2.0) / (W / 2.0) * math.pi + math.pi / 2
    lat = (ys - (H - 1) / 2.0) / ((H - 1) / 2.0) * math.radians(phi_deg)
    rays = torch.stack([-torch.cos(lat) * torch.cos(lon), torch.sin(lat), torch.cos(lat) * torch.sin(lon)]).reshape(3, -1)
    step = (1.0 / rig.min_depth - EPS) / (D - 1)
    grids = []
    for k, cam in enumerate(rig.cameras):
        pose = rig.poses[k].tolist()
        R = torch.from_numpy(cv2.Rodrigues(np.array(pose[:3]))[0])
        t = torch.tensor(pose[3:], dtype=torch.float64)[:, None]
        h, w = cam.image_size
        g = []
        for d in range(D // 2):
            pts = rays / (EPS + 2 * d * step)
            p = official_ray_to_pixel(cam, R.T @ pts - R.T @ t)
            p = torch.where(p < 0, torch.full_like(p, -1e5), p)
            g.append(torch.stack([p[0] / (w - 1) * 2 - 1, p[1] / (h - 1) * 2 - 1], -1).reshape(H, W, 2))
        grids.append(torch.stack(g))
    return grids


def official_inputs(images_u8, masks):
    """Dataset.loadImages: rgb2gray (the channel mean in float64, cast back to uint8: truncated),
    normalizeImage (NaN at the invalid pixels, (x − nanmean)/nanstd, 0 there), here in float64:
    ``(K, h, w, 3)`` uint8 and ``(K, h, w)`` bool -> K ``(1, 1, h, w)``."""
    out = []
    for im, m in zip(images_u8, masks):
        g = torch.from_numpy(im.numpy().astype(np.float64).mean(2).astype(np.uint8)).double()
        v = g[~m]
        out.append(torch.where(m, torch.zeros_like(g), (g - v.mean()) / v.std(unbiased=False))[None, None])
    return out


def official_forward(sd, imgs, grids, train=False):
    """OmniMVSNet.forward (batch 1): the feature layers once per camera, each camera's sweep by
    grid_sample(align_corners=True) sphere by sphere, its transfer convolution, the cameras
    concatenated, CostCompute, softmax over the hypotheses -> (costs (1, D, H, W), index)."""
    K = len(imgs)
    feats = [official_features(sd, x, train) for x in imgs]
    S = torch.cat([torch.cat([F.grid_sample(f, g[d][None], align_corners=True) for d in range(g.shape[0])], 0)
                   .permute(1, 0, 2, 3) for f, g in zip(feats, grids)], 0)[None]  # (1, K·C, D/2, H, W)
    costs = official_costs(sd, official_transfer(sd, S, K), train)[:, 0]
    prob = F.softmax(costs, 1)
    index = (prob * torch.arange(costs.shape[1], dtype=costs.dtype).view(1, -1, 1, 1)).sum(1)
    return costs, index


# ---- building blocks ----------------------------------------------------------------------


@pytest.fixture(params=["seam slabs", "padded copy"])
def wrap_path(request, monkeypatch):
    """Both ways of wrapping the columns: the seam slabs (CUDA's) and the padded copy (the CPU's)."""
    import fastsweep.nn.layers as layers
    monkeypatch.setattr(layers, "CPU_PADDED_COPY", request.param == "padded copy")
    return request.param


@pytest.mark.parametrize("W", [5, 8, 9, 13])
def test_wrap_convolutions_equal_circular_padding(W, wrap_path):
    """The zero-padded convolution with its seam columns recomputed equals the convolution of the
    circularly padded input (and so does the narrow-input fallback, and the CPU's padded copy),
    forward and gradient."""
    torch.manual_seed(0)
    for stride in (1, 2):
        for k, p in ((3, 1), (5, 2), (4, 1), (3, 0)):
            m = WrapConv2d(3, 4, k, stride=stride, padding=p).double()
            x = torch.randn(2, 3, 6, W, dtype=torch.float64)
            ref = F.conv2d(circular(x, p), m.weight, m.bias, stride, (p, 0))
            assert m(x).shape == ref.shape
            assert torch.allclose(m(x), ref, rtol=0, atol=1e-12), (W, stride, k, p)
        m3 = WrapConv3d(3, 4, (1, 3, 3), stride=(1, stride, stride), padding=(0, 1, 1)).double()
        x = torch.randn(2, 3, 3, 5, W, dtype=torch.float64)
        ref = F.conv3d(circular(x, 1), m3.weight, m3.bias, (1, stride, stride), (0, 1, 0))
        assert torch.allclose(m3(x), ref, rtol=0, atol=1e-12)
    for ks in ((1, 3, 3), (3, 3, 3)):
        half = tuple(k // 2 for k in ks)
        mt = WrapConvTranspose3d(3, 4, ks, stride=(ks[0] // 2 + 1, 2, 2), padding=half, output_padding=half).double()
        x = torch.randn(2, 3, 3, 4, W, dtype=torch.float64)
        # circular: column 0 appended on the right; full column o = 2i + k is output column o − 1
        full = F.conv_transpose3d(torch.cat([x, x[..., :1]], -1), mt.weight, mt.bias, mt.stride,
                                  mt.padding[:2] + (0,), mt.output_padding[:2] + (0,))
        ref = full[..., 1:1 + 2 * W]
        assert mt(x).shape == ref.shape
        assert torch.allclose(mt(x), ref, rtol=0, atol=1e-12), (W, ks)
    # the in-place seam fix keeps autograd right
    m = WrapConv2d(2, 2, 3, stride=2, padding=1).double()
    assert torch.autograd.gradcheck(m, (torch.randn(1, 2, 3, W, dtype=torch.float64, requires_grad=True),))
    mt = WrapConvTranspose3d(2, 2, 3, stride=2, padding=1, output_padding=1).double()
    assert torch.autograd.gradcheck(mt, (torch.randn(1, 2, 2, 2, W, dtype=torch.float64, requires_grad=True),))


def test_wrap_convolutions_under_bfloat16_autocast(wrap_path):
    """The seam slabs run in half precision too (CPU bfloat16 convolutions of output width 1 with
    stride 2 are wrong in torch 2.13: the slabs are kept two columns wide)."""
    torch.manual_seed(0)
    for W in (5, 9, 16):
        for stride in (1, 2):
            m = WrapConv3d(4, 8, (1, 3, 3), stride=(1, stride, stride), padding=(0, 1, 1))
            x = torch.randn(2, 4, 3, 9, W)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out = m(x)
            assert out.dtype == torch.bfloat16
            bf = [t.bfloat16().double() for t in (x, m.weight, m.bias)]
            ref = F.conv3d(circular(bf[0], 1), bf[1], bf[2], (1, stride, stride), (0, 1, 0))
            assert torch.allclose(out.double(), ref, rtol=2e-2, atol=5e-2), (W, stride)


@pytest.mark.parametrize("W", [6, 16])
def test_transfer_conv_is_a_per_camera_per_sphere_conv2d(W):
    """TransferConv on the camera-major volume = OmniMVS's Conv2d(C, C, 3, stride 2, padding 1)
    on each camera's (N, C, H, W) sweep, with circular columns under wrap_x (the narrow-input
    fallback at W = 6), forward and gradient; shapes as OmniMVS's weights."""
    torch.manual_seed(0)
    K, Cc, N, H = 3, 2, 4, 6
    S = torch.randn(2, K * Cc, N, H, W, dtype=torch.float64)
    for wrap in (False, True):
        m = TransferConv(Cc, wrap_x=wrap).double()
        assert m.weight.shape == (Cc, Cc, 3, 3) and m.bias.shape == (Cc,)
        out = m(S)
        assert out.shape == (2, K * Cc, N, H // 2, W // 2)
        for b in range(2):
            for k in range(K):
                x = S[b, k * Cc:(k + 1) * Cc].transpose(0, 1)  # (N, C, H, W): spheres as a batch
                ref = (F.conv2d(circular(x, 1), m.weight, m.bias, 2, (1, 0)) if wrap
                       else F.conv2d(x, m.weight, m.bias, 2, 1))
                assert torch.allclose(out[b, k * Cc:(k + 1) * Cc].transpose(0, 1), ref, rtol=0, atol=1e-12), (wrap, b, k)
        assert torch.autograd.gradcheck(m, (S[:1, :, :2].clone().requires_grad_(),))
    with pytest.raises(ValueError, match=r"S: expected a swept volume \(B, K·2"):
        TransferConv(2)(torch.randn(1, 3, 2, 4, 4))


def test_separable_block_has_17_taps_along_the_hypotheses():
    """SepConv3d's long kernel runs along D (the hypotheses), its 3×3 over (H, W): a single voxel
    reaches ±8 depths and ±1 row and column (columns across the seam), nothing further; the
    stride-2 block lands input 2j on output j. BatchNorm in eval with unit statistics, so ELU(0)
    = 0 keeps the support."""
    torch.manual_seed(0)
    blk = SepConv3d(2, 3).double().eval()
    assert blk.spatial.weight.shape == (3, 2, 1, 3, 3) and blk.depth.weight.shape == (3, 3, 17, 1, 1)
    x = torch.zeros(1, 2, 24, 5, 8, dtype=torch.float64)
    x[0, :, 12, 2, 0] = 1.0
    with torch.no_grad():
        y = blk(x).abs().sum(1)[0]
    nz = y.nonzero()
    assert set(nz[:, 0].tolist()) == set(range(4, 21))  # depths 12 ± 8
    assert set(nz[:, 1].tolist()) == {1, 2, 3} and set(nz[:, 2].tolist()) == {7, 0, 1}  # x wraps
    y2 = blk(x)
    r = blk(x, residual=torch.ones_like(y2))
    assert torch.allclose(r, F.elu(blk.bn2(blk.depth(F.elu(blk.bn1(blk.spatial(x))))) + 1))
    down = SepConv3d(2, 2, stride=2).double().eval()
    assert down(x).shape == (1, 2, 12, 3, 4)
    last = ConvTranspose3dBlock(4, 1, norm_act=False)
    assert last.bn is None and last.conv.bias is not None


def test_hourglass_commutes_with_panorama_rotation():
    """Columns wrap at every level of the paper's variant: rotating the swept volume by 16 columns
    (one column of the deepest level, 1/16 of the volume) rotates the responses by 32 and every
    level by its share — no seam. OmniMVS's variant zero-pads: the rotation shows."""
    torch.manual_seed(0)
    hg = network_module.Hourglass3d(8, C).double().eval()
    S = torch.randn(1, 8, D // 2, SIZE[0] // 2, SIZE[1] // 2, dtype=torch.float64)
    with torch.no_grad():
        V, levels = hg(S)
        V2, levels2 = hg(torch.roll(S, 16, dims=-1))
    assert V.shape == (1, D, *SIZE)
    assert torch.allclose(V2, torch.roll(V, 32, dims=-1), atol=1e-10)
    for r, c, a, b in zip((2, 4, 8, 16, 32), (2, 4, 4, 4, 8), levels, levels2):
        assert a.shape[1:] == (c * C, D // r, SIZE[0] // r, SIZE[1] // r)
        assert torch.allclose(b, torch.roll(a, 32 // r, dims=-1), atol=1e-10)
    zero = network_module.Hourglass3d(8, C, variant="omnimvs", wrap_x=False).double().eval()
    with torch.no_grad():
        assert not torch.allclose(zero(torch.roll(S, 16, dims=-1))[0], torch.roll(zero(S)[0], 32, dims=-1), atol=1e-6)


def test_ray_frames_and_normal_head():
    fr = ray_frames(*SIZE)
    assert fr.shape == (3, 3, *SIZE)
    gram = torch.einsum("aihw,bihw->abhw", fr.double(), fr.double())
    assert torch.allclose(gram, torch.eye(3, dtype=torch.float64)[..., None, None].expand_as(gram), atol=1e-6)
    assert torch.allclose(torch.linalg.cross(fr[0], fr[1], dim=0), fr[2], atol=1e-6)  # right-handed
    assert torch.allclose(fr[2], fs.equirect_rays(*SIZE).permute(2, 0, 1).float(), atol=1e-6)
    assert (fr[1, 1] > 0).all()  # the second axis points down (+y) at every pixel

    torch.manual_seed(0)
    head = NormalHead(6, hidden=(5, 4), num_indices=D, size=SIZE).double().eval()
    x = torch.randn(2, 6, *SIZE, dtype=torch.float64)
    idx = torch.rand(2, *SIZE, dtype=torch.float64) * (D - 1)
    n = head(x, idx)
    assert n.shape == (2, 3, *SIZE) and n.dtype == torch.float64
    assert torch.allclose(n.norm(dim=1), torch.ones(2, *SIZE, dtype=torch.float64), atol=1e-12)
    # without size the head answers in each pixel's ray frame: equivariant to rotating the panorama
    ray_head = NormalHead(6, hidden=(5,), num_indices=D).double().eval()
    a = ray_head(torch.roll(x, 5, dims=-1), torch.roll(idx, 5, dims=-1))
    assert torch.allclose(a, torch.roll(ray_head(x, idx), 5, dims=-1), atol=1e-12)
    with pytest.raises(ValueError, match="index"):
        head(x)
    with pytest.raises(ValueError, match="features"):
        head(x[:, :5], idx)


# ---- the input ----------------------------------------------------------------------------


def test_standardize_images_as_omnimvs():
    """OmniMVS's normalizeImage per image (np.nanmean / np.nanstd over the valid pixels, invalid
    pixels 0) after rgb2gray's channel mean; colour keeps each channel; grey repeats to three."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 3, 7, 9, generator=g, dtype=torch.float64) * 0.6 + 0.2
    masks = torch.rand(2, 3, 7, 9, generator=g) < 0.3
    grey = standardize_images(images, masks)
    colour = standardize_images(images, masks, channels=3)
    assert grey.shape == (2, 3, 1, 7, 9) and colour.shape == (2, 3, 3, 7, 9) and grey.dtype == torch.float64
    def omnimvs(a, m):
        a = a.numpy().copy()
        a[m.numpy()] = np.nan
        return np.nan_to_num((a - np.nanmean(a)) / np.nanstd(a), nan=0.0)

    for b in range(2):
        for k in range(3):
            m = masks[b, k]
            assert np.allclose(grey[b, k, 0].numpy(), omnimvs(images[b, k].mean(0), m), atol=1e-12), (b, k)
            for c in range(3):
                assert np.allclose(colour[b, k, c].numpy(), omnimvs(images[b, k, c], m), atol=1e-12), (b, k, c)
    # scale-free; no masks = every pixel; a constant image and one without valid pixels give 0
    assert torch.allclose(standardize_images(3 * images - 1, masks), grey, atol=1e-12)
    full = standardize_images(images)
    assert torch.allclose(full.mean((-2, -1)), torch.zeros(2, 3, 1, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(full.std((-2, -1), unbiased=False), torch.ones(2, 3, 1, dtype=torch.float64))
    flat = images.clone()
    flat[0, 1] = 0.4
    all_out = masks.clone()
    all_out[1, 2] = True
    z = standardize_images(flat, all_out)
    assert torch.equal(z[0, 1], torch.zeros_like(z[0, 1])) and torch.equal(z[1, 2], torch.zeros_like(z[1, 2]))
    assert torch.isfinite(z).all()
    assert torch.allclose(standardize_images(images[:, :, :1], masks, channels=3),
                          standardize_images(images[:, :, :1], masks).expand(-1, -1, 3, -1, -1))
    assert standardize_images(images.half(), masks).dtype == torch.float32
    with pytest.raises(ValueError, match="channels"):
        standardize_images(images, channels=2)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, K, 1 or 3, h, w\)"):
        standardize_images(images[:, :, :2])
    with pytest.raises(TypeError, match="masks"):
        standardize_images(images, masks.float())
    with pytest.raises(ValueError, match="masks"):
        standardize_images(images, masks[:, :2])


# ---- OmniMVS's parameters, layer for layer --------------------------------------------------

OMNIMVS_PARAMETERS = {4: 171_721, 8: 683_857, 16: 2_729_377, 32: 10_905_409}  # 0.17 M, 0.68 M, 2.73 M, 10.9 M
PARTS = {"features": "feature_layers.", "transfer": "spherical_sweep.", "hourglass": "cost_computes."}


def _count(layout, prefix):
    return sum(math.prod(s) for n, s in layout.items() if n.startswith(prefix) and ".running_" not in n
               and not n.endswith("num_batches_tracked"))


def test_parameter_counts_equal_omnimvs_per_part(frame, capsys):
    """variant="omnimvs" has OmniMVS's parameters at C = 4/8/16/32, part by part (the feature
    layers, the transfer convolution, the cost computation), tensor by tensor through the
    converter; the totals are the issue's 0.17 / 0.68 / 2.73 / 10.9 M. The paper's separable
    network's counts are printed beside them."""
    rig = frame[0]
    rows = []
    for c, total in OMNIMVS_PARAMETERS.items():
        layout = official_layout(c)
        assert sum(_count(layout, p) for p in PARTS.values()) == total
        net = make_net(rig, base_channels=c, variant="omnimvs")
        assert net.normal_head is None
        for part, prefix in PARTS.items():
            assert sum(p.numel() for p in getattr(net, part).parameters()) == _count(layout, prefix), (c, part)
        assert sum(p.numel() for p in net.parameters()) == total
        # layer for layer: every official tensor has a fastsweep tensor of its shape, none left over
        sd = {n: torch.zeros(s) for n, s in layout.items()}
        missing, unexpected = net.load_state_dict(convert_omnimvs(sd), strict=False)
        assert missing == GEOMETRY and unexpected == []
        paper = make_net(rig, base_channels=c, normals=True)
        rows.append((c, total, {part: sum(p.numel() for p in getattr(paper, part).parameters())
                                for part in ("features", "transfer", "hourglass", "normal_head")}))
    assert [round(t / 1e6, 2) for _, t, _ in rows[:3]] == [0.17, 0.68, 2.73] and round(rows[3][1] / 1e6, 1) == 10.9
    with capsys.disabled():
        for c, total, parts in rows:
            print(f"\nC={c}: OmniMVS {total:,} parameters; the paper's separable network {sum(parts.values()):,} "
                  f"({', '.join(f'{k} {v:,}' for k, v in parts.items())})", end="")
        print()


def test_convert_omnimvs_loads_every_official_tensor(frame):
    """Each official tensor lands, unchanged, in exactly one fastsweep tensor of its shape; the
    DataParallel prefix and run_test_omnimvs.py's snapshot are understood; wrong input is named."""
    rig = frame[0]
    sd = official_state_dict(C)
    out = convert_omnimvs(sd)
    assert len(out) == len(sd) and len({id(v) for v in out.values()}) == len(sd)
    assert sorted(id(v) for v in out.values()) == sorted(id(v) for v in sd.values())
    cfg = omnimvs_config(sd)
    assert cfg == {"variant": "omnimvs", "base_channels": C, "in_channels": 1}
    net = make_net(rig, **cfg)
    missing, unexpected = net.load_state_dict(out, strict=False)
    assert missing == GEOMETRY and unexpected == []
    state = net.state_dict()
    for k, v in out.items():
        assert torch.equal(state[k], v), k
    wrapped = {"CH": C, "net_state_dict": {f"module.{k}": v for k, v in sd.items()}}
    assert all(torch.equal(a, b) for a, b in zip(convert_omnimvs(wrapped).values(), out.values()))
    rgb = official_state_dict(C, in_channels=3)
    assert omnimvs_config(rgb)["in_channels"] == 3 and convert_omnimvs(rgb)["features.stem.0.weight"].shape[1] == 3
    with pytest.raises(ValueError, match=r"cost_computes.convs.15.conv.weight: not a tensor of OmniMVS's network"):
        convert_omnimvs({**sd, "cost_computes.convs.15.conv.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"cost_computes.deconv2.conv.weight: expected shape"):
        convert_omnimvs({**sd, "cost_computes.deconv2.conv.weight": torch.zeros(8, 4, 3, 3, 3)})
    with pytest.raises(ValueError, match=r"cost_computes.deconv5.conv.bias is missing"):
        convert_omnimvs({k: v for k, v in sd.items() if k != "cost_computes.deconv5.conv.bias"})
    with pytest.raises(ValueError, match="not OmniMVS's network"):
        convert_omnimvs({"conv.weight": torch.zeros(1)})


def test_converted_weights_compute_what_omnimvs_computes(frame):
    """With converted weights (eval, float64), fastsweep's feature extractor, transfer convolution
    and hourglass give what OmniMVS's forward gives on the same inputs, computed here from the
    official tensors by their names alone."""
    rig = frame[0]
    sd = official_state_dict(C, dtype=torch.float64, seed=3)
    net = make_net(rig, variant="omnimvs").double().eval()
    net.load_state_dict(convert_omnimvs(sd), strict=False)
    g = torch.Generator().manual_seed(4)
    im = torch.randn(2, 1, 48, 50, generator=g, dtype=torch.float64)
    S_full = torch.randn(1, 4 * C, 4, 16, 32, generator=g, dtype=torch.float64)
    S = torch.randn(1, 4 * C, D // 2, 16, 32, generator=g, dtype=torch.float64)
    with torch.no_grad():
        assert torch.allclose(net.features(im), official_features(sd, im), atol=1e-10)
        assert torch.allclose(net.transfer(S_full), official_transfer(sd, S_full, 4), atol=1e-10)
        V, _ = net.hourglass(S)
        ref = official_costs(sd, S)
        assert V.shape == ref.shape[:1] + ref.shape[2:]
        assert torch.allclose(V, ref[:, 0], atol=1e-9)


# 192×200 images (the captures' 768×800 and 1532×1600 scaled): the feature layers at full size
# take 2 and 12 s per float64 forward on one thread, and each capture needs a dozen forwards
CAPTURE_SCALE = {"sunny_single": 0.25, "itbt_sample": 0.125}


def omnimvs_capture(name):
    """A shared capture at CAPTURE_SCALE: ``(rig, images (K, h, w, 3) uint8)`` (its first frame,
    resized with cv2.INTER_AREA and kept 8-bit, what OmniMVS reads)."""
    from conftest import sample_config  # skips when ../shared is absent

    full = fs.Rig.from_omnimvs_config(sample_config(name))
    rig = full.scaled(CAPTURE_SCALE[name])
    h, w = rig.cameras[0].image_size
    u8 = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in fs.load_omnimvs_images(full)]
    return rig, torch.from_numpy(np.stack(u8))


@pytest.mark.parametrize("name", ["sunny_single", "itbt_sample"])
def test_converted_network_is_omnimvs_on_its_own_geometry(name):
    """Issue 26: OmniMVS's network, its whole forward restated from its formulas (its sweep grid
    normalised by the full image and read by grid_sample(align_corners=True) on the half-resolution
    map, its 2D network once per camera, its 8-bit grey), with random weights and non-trivial
    BatchNorm state, beside fastsweep's variant="omnimvs" loaded through convert_omnimvs, each on
    its own geometry and input pipeline (fastsweep: its rig, its [0, 1] float images, its sweep):
    equal to float64 rounding in eval and in train mode (outputs, and every BatchNorm's running
    statistics and counter after the forward), on the reference and the fused ops paths. The
    paper's choices — pixel centres (SPEC §1), pooled BatchNorm, the float grey mean — do not give
    OmniMVS's numbers. The invalid masks are an input of both (OmniMVS's rule: pixelToRay through
    the direct polynomial)."""
    rig, u8 = omnimvs_capture(name)
    H, W, Dn = 32, 64, 32
    masks = torch.stack([official_invalid_mask(cam) for cam in rig.cameras])  # (K, h, w) True = invalid
    sd = official_state_dict(C, dtype=torch.float64, seed=5)
    grids = official_grids(rig, H, W, Dn)
    imgs = official_inputs(u8, masks)
    # what fastsweep's reader gives (8-bit / 255 in float32), run in float64
    images = (u8.permute(0, 3, 1, 2).float() / 255).double()[None]
    # the input pipelines: OmniMVS's 8-bit grey; the float mean differs where R, G, B do (up to
    # two thirds of a grey level: sunny_single; itbt_sample's frames hold one grey in all three)
    omni_in = standardize_images(images, masks, grey="omnimvs")[0]
    torch.testing.assert_close(omni_in, torch.cat(imgs), rtol=1e-12, atol=1e-12)
    if bool((u8.amax(-1) != u8.amin(-1)).any()):
        assert (standardize_images(images, masks, grey="mean")[0] - omni_in).abs().max() > 1e-3

    def converted(**kw):
        net = OmniMVSNet(rig, **omnimvs_config(sd), num_indices=Dn, size=(H, W), **kw).double()
        missing, unexpected = net.load_state_dict(convert_omnimvs(sd), strict=False)
        assert missing == GEOMETRY and unexpected == []
        return net

    def close(a, b, what):
        scale = float(b.abs().max())
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * scale, msg=lambda m: f"{name} {what}: {m}")

    for train in (False, True):
        state = {k: v.clone() for k, v in sd.items()}
        costs, index = official_forward(state, imgs, grids, train)
        logp = costs.log_softmax(1)
        expectation = (costs * logp.exp()).sum(1)
        for ops in ("reference", "fused"):
            net = converted(ops=ops).train(train)
            assert net.feature_pixels == "omnimvs" and net.per_camera_bn and net.grey == "omnimvs"
            out = net(images, masks)
            close(out.index, index, f"index ({ops}, train={train})")
            close(out.expectation, expectation, f"expectation ({ops}, train={train})")
            close(out.entropy, -(logp.exp() * logp).sum(1), f"entropy ({ops}, train={train})")
            close(out.confidence, torch.sigmoid(0.5 * expectation), f"confidence ({ops}, train={train})")
            ours = net.state_dict()
            for k, v in convert_omnimvs(state).items():  # the official BatchNorms' state after the forward
                if not ("running_" in k or k.endswith("num_batches_tracked")):
                    continue
                if v.is_floating_point():
                    close(ours[k], v, f"{k} (train={train})")
                else:
                    assert torch.equal(ours[k], v), k
            # the 2D BatchNorms count one update per camera in training, the 3D ones one
            assert int(ours["features.stem.1.num_batches_tracked"]) == 7 + 4 * train
            assert int(ours["hourglass.fusion.bn.num_batches_tracked"]) == 7 + train
        # pixel centres are another network's samples: the random weights' eval-mode index is
        # nearly flat (±0.2 around 15.4), so there the shift moves it by 1e-4, in training by 0.8
        centre = converted(feature_pixels="centre").train(train)(images, masks).index
        assert (centre - index).abs().max() > (1e-5 if not train else 0.1), "pixel centres sample OmniMVS's points?"
        if train:
            pooled = converted(per_camera_bn=False).train()
            assert (pooled(images, masks).index - index).abs().max() > 0.1, "pooled BatchNorm is OmniMVS's?"
            stem = "features.stem.1.running_mean"
            assert (pooled.state_dict()[stem] - convert_omnimvs(state)[stem]).abs().max() > 1e-6


# ---- the network --------------------------------------------------------------------------


def test_outputs_shapes_ranges_and_modes(frame):
    rig, images, masks, _ = frame
    net = make_net(rig)
    assert net.config["arch"] == network_module.ARCH_VERSION and net.config["variant"] == "paper"
    assert net.in_channels == 1 and net.wrap_x and net.transfer is not None
    x = batch(images)
    out = net(x, masks)
    assert isinstance(out, OmniMVSOutput)
    for name in ("index", "expectation", "confidence", "entropy", "prob_at_index"):
        t = getattr(out, name)
        assert t.shape == (2, *SIZE) and t.dtype == torch.float32 and torch.isfinite(t).all(), name
    assert out.index.min() >= 0 and out.index.max() <= D - 1
    assert out.confidence.min() > 0 and out.confidence.max() < 1
    assert out.entropy.min() >= -1e-6 and out.entropy.max() <= math.log(D) + 1e-5
    assert out.prob_at_index.min() >= 0 and out.prob_at_index.max() <= 1
    assert out.normals.shape == (2, 3, *SIZE) and out.normals.dtype == torch.float32
    assert torch.allclose(out.normals.norm(dim=1), torch.ones(2, *SIZE), atol=1e-5)
    net.eval()
    ref = net(x, masks)
    # the valid masks decide the standardisation: none changes the result
    assert not torch.allclose(net(x).index, ref.index)
    # (B, K, h, w) masks equal broadcast (K, h, w) ones
    assert torch.equal(net(x, masks.expand(2, *masks.shape)).index, ref.index)
    # grey input: colour images are averaged to grey; a grey image is the same input; any scale
    assert torch.allclose(net(x.mean(2, keepdim=True), masks).index, ref.index, atol=1e-5)
    assert torch.allclose(net(255 * x.double(), masks).index, ref.index, atol=1e-4)
    # eval: no normals unless asked; asked, they come
    assert ref.normals is None
    assert net(x, masks, normals=True).normals.shape == (2, 3, *SIZE)
    assert net.train()(x, masks, normals=False).normals is None


def test_colour_input_and_direct_half_resolution_sweep(frame):
    """in_channels=3 reads colour (grey is not the same input any more); transfer=False sweeps
    straight at (H/2, W/2): no transfer weights, a quarter of the sweep's samples, same shapes."""
    rig, images, masks, _ = frame
    colour = make_net(rig, in_channels=3, normals=False)  # training mode: batch statistics, outputs far apart
    assert colour.features.stem[0].weight.shape[1] == 3
    out = colour(images, masks)
    assert out.index.shape == (1, *SIZE)
    assert not torch.allclose(colour(images.mean(2, keepdim=True), masks).index, out.index, rtol=0, atol=1e-2)
    direct = make_net(rig, transfer=False, normals=False)
    assert direct.transfer is None and direct.sweep.size == (SIZE[0] // 2, SIZE[1] // 2)
    full = make_net(rig, normals=False)
    assert full.sweep.size == SIZE
    n_transfer = sum(p.numel() for p in full.transfer.parameters())
    assert sum(p.numel() for p in direct.parameters()) + n_transfer == sum(p.numel() for p in full.parameters())
    assert direct.eval()(images, masks).index.shape == (1, *SIZE)
    rebuilt = OmniMVSNet(rig, **direct.config)
    assert rebuilt.transfer is None and rebuilt.config == direct.config


def test_direct_half_resolution_sweep_samples_the_transfer_paths_latitudes(frame):
    """Issue 24.3: transfer=False swept the (H/2, W/2) grid's own rays, whose rows span the full
    ±φ_max, while the hourglass, the head and the transfer path take half-resolution row y to be
    output row 2y (rows drifted from 0 at the top to one output row at the bottom). Both paths
    now sample the output's pixels (2y, 2x): the same latitudes, longitudes and feature pixels."""
    rig = frame[0]
    direct, full = make_net(rig, transfer=False, normals=False), make_net(rig, normals=False)
    assert direct.sweep.size == (SIZE[0] // 2, SIZE[1] // 2) and full.sweep.size == SIZE
    rows, full_rows = direct.sweep.rays[:, 0], full.sweep.rays[::2, 0]  # (H/2, 3): one ray per row
    # latitude = asin(ray_y) (y down): half-resolution row y looks where output row 2y does
    torch.testing.assert_close(torch.asin(rows[:, 1]), torch.asin(full_rows[:, 1]), rtol=0, atol=1e-15)
    assert torch.equal(direct.sweep.rays, full.sweep.rays[::2, ::2])
    a, b = direct.sweep.grid(), full.sweep.grid()[:, :, ::2, ::2]
    assert torch.equal(a.isnan(), b.isnan()) and a.isfinite().any()
    ulp = torch.finfo(torch.float32).eps * b.abs().nan_to_num()  # one float32 unit: the same float64 points
    assert bool(((a - b).abs().nan_to_num() <= ulp).all())


def test_omnimvs_variant_defaults(frame):
    """variant="omnimvs" is OmniMVS: ReLU and 3×3×3 blocks, zero padding, no normal head, grey
    input; it runs through the same ops."""
    rig, images, masks, _ = frame
    net = make_net(rig, variant="omnimvs")
    assert net.config["wrap_x"] is False and net.normals is False and net.in_channels == 1
    # issue 26: OmniMVS's sampling, per-camera 2D BatchNorm and 8-bit grey; the paper's network
    # keeps SPEC §1's pixel centres, pooled BatchNorm and the float mean
    assert (net.feature_pixels, net.per_camera_bn, net.grey) == ("omnimvs", True, "omnimvs")
    assert net.sweep.feature_pixels == "omnimvs" and net.config["feature_pixels"] == "omnimvs"
    paper = make_net(rig)
    assert (paper.feature_pixels, paper.per_camera_bn, paper.grey) == ("centre", False, "mean")
    assert OmniMVSNet(rig, **net.config).config == net.config
    assert net.hourglass.fusion.conv.weight.shape == (2 * C, 4 * C, 3, 3, 3) and not net.transfer.wrap_x
    out = net.eval()(images, masks)
    assert out.normals is None and out.index.shape == (1, *SIZE) and torch.isfinite(out.index).all()
    with pytest.raises(ValueError, match="normals"):
        net(images, masks, normals=True)


def test_bad_inputs(frame):
    rig, images, masks, _ = frame
    net = make_net(rig, normals=False)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, 4, 1 or 3, 48, 50\)"):
        net(images[:, :3])
    with pytest.raises(ValueError, match="images"):
        net(images[..., :49])
    with pytest.raises(ValueError, match="images"):
        net(images[:, :, :2])
    with pytest.raises(TypeError, match="images"):
        net((images * 255).to(torch.uint8))
    with pytest.raises(TypeError, match="masks"):
        net(images, masks.float())
    with pytest.raises(ValueError, match="masks"):
        net(images, masks[:3])
    with pytest.raises(ValueError, match="normals"):
        net(images, normals=True)
    with pytest.raises(ValueError, match="num_indices: expected a positive multiple of 32"):
        make_net(rig, num_indices=48)
    with pytest.raises(ValueError, match="size: expected"):
        make_net(rig, size=(32, 48))
    with pytest.raises(ValueError, match="ops"):
        make_net(rig, ops="triton")
    with pytest.raises(ValueError, match="variant"):
        make_net(rig, variant="omnimvs+")
    with pytest.raises(ValueError, match="in_channels"):
        make_net(rig, in_channels=2)
    with pytest.raises(ValueError, match="arch: this fastsweep builds network layout 2"):
        make_net(rig, arch=1)
    with pytest.raises(ValueError, match="min_depth"):
        make_net(fs.Rig(rig.cameras, rig.poses))


def test_per_camera_batchnorm(frame):
    """per_camera_bn (OmniMVS's default, an option of the paper's network): in training the 2D
    network runs once per camera, so each BatchNorm2d normalises with that camera's batch
    statistics and updates its running statistics once per camera, in camera order; in eval mode
    nothing changes (running statistics either way)."""
    rig, images, masks, _ = frame
    x = batch(images)  # B = 2
    per = make_net(rig, per_camera_bn=True, normals=False)
    pooled = make_net(rig, seed=1, per_camera_bn=False, normals=False)
    pooled.load_state_dict(per.state_dict())
    bn = per.features.stem[1]
    stem_in = standardize_images(x, masks)  # (B, K, 1, h, w)
    conv = per.features.stem[0]
    mean = bn.running_mean.clone()
    for k in range(len(rig)):  # what the per-camera updates leave: r <- 0.9 r + 0.1 (camera k's batch mean)
        mean = 0.9 * mean + 0.1 * conv(stem_in[:, k]).mean((0, 2, 3)).detach()
    out_per, out_pooled = per(x, masks), pooled(x, masks)
    torch.testing.assert_close(bn.running_mean, mean, rtol=1e-5, atol=1e-6)
    assert int(bn.num_batches_tracked) == len(rig) and int(pooled.features.stem[1].num_batches_tracked) == 1
    assert not torch.allclose(out_per.index, out_pooled.index, atol=1e-3)  # each camera its own statistics
    pooled.load_state_dict(per.state_dict())
    per.eval(), pooled.eval()
    for a, b in zip(per(x, masks)[:5], pooled(x, masks)[:5]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"^per_camera_bn: expected True, False or None"):
        make_net(rig, per_camera_bn="yes")
    with pytest.raises(ValueError, match=r"^grey: expected 'mean' .* or 'omnimvs'"):
        make_net(rig, grey="luma")
    with pytest.raises(ValueError, match=r"^feature_pixels: expected 'centre'"):
        make_net(rig, feature_pixels="center")


def test_omnimvs_grey_truncates_to_8_bits_as_its_rgb2gray():
    """grey="omnimvs" is OmniMVS's rgb2gray (the channel mean of the uint8 image, cast back to
    uint8) on fastsweep's [0, 1] images (8-bit / 255, float32 as its readers give them, or
    float64): the same grey levels, channel sums divisible by 3 included."""
    g = torch.Generator().manual_seed(0)
    u8 = torch.randint(0, 256, (2, 3, 3, 40, 50), generator=g, dtype=torch.uint8)
    u8[0, 0, :, 0, :3] = torch.tensor([[0, 255, 85], [0, 255, 85], [0, 255, 86]], dtype=torch.uint8)
    want = torch.from_numpy(u8.numpy().astype(np.float64).mean(2).astype(np.uint8))  # rgb2gray
    for dtype in (torch.float32, torch.float64):
        x = u8.to(dtype) / 255
        got = fs.nn.inputs.grey_of(x, "omnimvs")[:, :, 0] * 255
        assert torch.equal(got.round().to(torch.uint8), want) and (got - got.round()).abs().max() < 1e-4
        assert not torch.equal((fs.nn.inputs.grey_of(x, "mean")[:, :, 0] * 255).round().to(torch.uint8), want)
    with pytest.raises(ValueError, match=r"^grey: expected"):
        standardize_images(u8.float(), grey="rounded")


def test_non_finite_lambda_v_and_non_integer_sizes_are_refused_by_name(frame):
    """Issue 24's edges: lambda_v=nan was accepted (every ĉ NaN), a float size or num_indices was
    truncated (32.5 -> 32, a network of another shape than asked). Integral values of any number
    type stay accepted."""
    rig = frame[0]
    for bad in (math.nan, math.inf, -math.inf, "0.5", None):
        with pytest.raises(ValueError, match=r"^lambda_v: expected a finite number"):
            make_net(rig, lambda_v=bad)
        with pytest.raises(ValueError, match=r"^lambda_v: expected a finite number"):
            fs.nn.SoftArgmaxConfidence(bad)
    with pytest.raises(ValueError, match=r"^num_indices: expected a positive multiple of 32, got 32.5"):
        make_net(rig, num_indices=32.5)
    for size in ((32.5, 64), (32, 64.25), (32, math.nan), (32,), 32, (True, 64)):
        with pytest.raises(ValueError, match=r"^size: expected \(H, W\), two integers"):
            make_net(rig, size=size)
    with pytest.raises(ValueError, match=r"^base_channels: expected a positive integer, got 2.5"):
        make_net(rig, base_channels=2.5)
    net = make_net(rig, size=(np.int64(32), 64.0), num_indices=torch.tensor(32), base_channels=2.0, lambda_v=1)
    assert net.size == (32, 64) and net.num_indices == 32 and net.base_channels == 2 and net.lambda_v == 1.0
    assert net.config["size"] == [32, 64] and all(type(v) is int for v in net.config["size"])


def test_fused_and_reference_agree(frame):
    """Same weights through the public ops (registered ops, their own backward ops) and through
    fastsweep.reference (plain autograd): outputs and every parameter's gradient within the
    tolerance rule against the float64 reference network. (The Triton kernels under the
    interpreter take minutes at network sizes; they are tested op by op, and the whole network
    with them in bench/bench_network.py on the GPU.)"""
    rig, images, masks, gt = frame
    x = images
    fused = make_net(rig)
    ref = make_net(rig, seed=1, ops="reference")
    ref.load_state_dict(fused.state_dict())
    ref64 = make_net(rig, seed=2, ops="reference").double()
    ref64.load_state_dict(fused.state_dict())

    def run(net):
        out = net(x.to(net.features.out.weight.dtype), masks)
        return out, torch.autograd.grad(paper_loss(out, gt), list(net.parameters()))

    out_r, g_r = run(ref)
    outputs = []
    g_64, terms = parameter_gradient_scales(ref64, lambda net: paper_loss(outputs.append(net(x.double(), masks))
                                                                          or outputs[-1], gt))
    out_64 = outputs[0]
    out_f, g_f = run(fused)
    for name, a, r, r64 in zip(OmniMVSOutput._fields, out_f, out_r, out_64):
        assert 0 < outputs_check(name, a, r, r64) < 1e-3  # float32 rounding, not a broken reference
    # Parameter gradients. In float64 the fused ops (their explicit backward formulas) and
    # autograd through the references are one computation: equal to float64 rounding, tensor by
    # tensor (the wiring and the formulas, exactly). In float32 a parameter's gradient is a sum
    # over every pixel carried back through thirty layers, whose terms cancel at BatchNorm weights
    # and the biases before them: relative to the result, one path's error at such a tensor moved
    # 30-fold between inputs 1e-3 apart and the two paths' worst tensors were 2.2x apart on one
    # CPU and not on another (issue 25). Relative to Σ|terms| of each tensor's gradient (the
    # tolerance rule's scale; fastsweep.testing.parameter_gradient_scales) the errors are the
    # arithmetic's own: over eight inputs the fused path's worst tensor was 0.98-1.02x the
    # reference path's worst, while a 1e-4 relative error injected into the gradient entering
    # fs.resample's or fs.softargmax_confidence's backward lands 2.6x and 24x over the bound below.
    # So each tensor's float32 error, relative to its terms, is held to twice the reference path's
    # worst such error in this run.
    fused64 = make_net(rig, seed=3).double()
    fused64.load_state_dict(fused.state_dict())
    out_f64, g_f64 = run(fused64)
    for name, a, r64 in zip(OmniMVSOutput._fields, out_f64, out_64):
        torch.testing.assert_close(a, r64, rtol=1e-10, atol=1e-12, msg=f"float64 {name}")
    names = [n for n, _ in fused.named_parameters()]
    for name, a64, r64, t in zip(names, g_f64, g_64, terms):
        assert (a64 - r64).norm() <= 1e-10 * t.norm(), f"float64 gradient of {name}"
    ref_worst = gradients_check(names, g_f, g_r, g_64, terms)
    assert 0 < ref_worst < 1e-4  # float32 rounding, not a broken reference
    assert not torch.equal(out_f.index, out_64.index.float())  # the float64 run is really another one


def test_fused_transfer_path_is_one_sweep_conv(frame, monkeypatch):
    """With the Triton kernels (CUDA; here FASTSWEEP_BACKEND=triton) the full-resolution sweep and
    the transfer convolution are one fs.sweep_conv on the packed rig, with the transfer weights:
    no (B, K·C, D/2, H, W) volume. The op itself is tested against the two steps in
    tests/test_sweep_conv.py; here the network hands it the right tensors (a stand-in computes the
    two-step reference from them, so no interpreter run at network size is needed)."""
    import fastsweep.nn.network as network_module
    from fastsweep.reference.sweep_conv import sweep_conv as ref_sweep_conv

    rig, images, masks, gt = frame
    net = make_net(rig)
    calls = []

    def stand_in(features, weight, bias, cameras, inverse_depths, rays, wrap_x=True, out_dtype=None):
        calls.append((weight, bias, cameras, inverse_depths, rays, wrap_x))
        from fastsweep.reference.sweep import grid_from_packed

        return ref_sweep_conv(features, weight, bias, grid=grid_from_packed(cameras, inverse_depths, rays),
                              wrap_x=wrap_x)

    monkeypatch.setattr(network_module, "sweep_conv_packed", stand_in)
    f = torch.randn(1, len(rig), net.base_channels, (rig.cameras[0].image_size[0] + 1) // 2,
                    (rig.cameras[0].image_size[1] + 1) // 2)
    two_step = net.transfer_sweep(f)  # the CPU path: the sweep, then TransferConv
    assert not calls
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    fused = net.transfer_sweep(f)
    (w, b, cams, q, rays, wrap), = calls
    assert w is net.transfer.weight and b is net.transfer.bias and wrap is True
    assert cams is net.sweep.cameras and q is net.sweep.inverse_depths and rays is net.sweep.rays
    assert rays.shape[:2] == net.size  # the full resolution is swept
    assert fused.shape == two_step.shape == (1, len(rig) * net.base_channels, net.num_indices // 2,
                                             net.size[0] // 2, net.size[1] // 2)
    torch.testing.assert_close(fused, two_step, rtol=1e-5, atol=1e-5)
    no_transfer = make_net(rig, transfer=False)
    monkeypatch.setattr(no_transfer.sweep, "forward", lambda features: torch.zeros(1))
    assert no_transfer.transfer_sweep(f).shape == (1,) and len(calls) == 1  # transfer=False: the plain sweep


def test_gradients_reach_every_parameter(frame):
    rig, images, masks, gt = frame
    net = make_net(rig)
    paper_loss(net(batch(images), masks), gt).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().max() > 0, name


def test_normal_head_reads_five_levels_in_one_call_and_no_normals_runs_none(frame, monkeypatch):
    rig, images, masks, gt = frame
    calls = []

    def counting(fn):
        def wrapped(volumes, *a, **k):
            calls.append([tuple(v.shape) for v in volumes])
            return fn(volumes, *a, **k)
        return wrapped

    monkeypatch.setattr(resample_module, "resample", counting(resample_module.resample))
    monkeypatch.setattr(network_module, "_ref_resample", counting(network_module._ref_resample))
    for ops in ("fused", "reference"):
        headless = make_net(rig, normals=False, ops=ops)
        assert headless.normal_head is None and headless.resampler is None
        assert not any(n.startswith(("normal_head", "resampler")) for n, _ in headless.named_parameters())
        out = headless(images, masks)
        assert out.normals is None and len(calls) == 0
        paper_loss(out, gt).backward()
        full = make_net(rig, ops=ops)
        assert full.normal_head.in_channels == 22 * C
        full.eval()(images, masks)  # eval without normals asked: no resampling either
        assert len(calls) == 0
        full.train()(images, masks)  # the counter does count: one call with all five levels
        assert calls == [[(1, c * C, D // r, SIZE[0] // r, SIZE[1] // r)
                          for c, r in zip((2, 4, 4, 4, 8), (2, 4, 8, 16, 32))]]
        calls.clear()
        # a checkpoint trained with the head deploys without it
        missing, unexpected = headless.load_state_dict(full.state_dict(), strict=False)
        assert missing == [] and unexpected and all(k.startswith("normal_head.") for k in unexpected)
        n_head = sum(p.numel() for p in full.normal_head.parameters())
        assert sum(p.numel() for p in headless.parameters()) + n_head == sum(p.numel() for p in full.parameters())


def test_state_dict_round_trip(frame):
    rig, images, masks, _ = frame
    net = make_net(rig)
    x = batch(images)
    net(x, masks)  # moves the BatchNorm running statistics off their initial values
    buf = io.BytesIO()
    torch.save({"config": net.config, "state_dict": net.state_dict()}, buf)
    buf.seek(0)
    saved = torch.load(buf, weights_only=True)
    torch.manual_seed(5)
    other = OmniMVSNet(rig, **saved["config"])
    assert other.config == net.config
    other.load_state_dict(saved["state_dict"])
    net.eval(), other.eval()
    for a, b in zip(net(x, masks, normals=True), other(x, masks, normals=True)):
        assert torch.equal(a, b)
    assert not torch.equal(make_net(rig, seed=5).eval()(x, masks).index, net(x, masks).index)


def test_checkpoint_of_another_layout_is_refused_by_name(frame, tmp_path):
    """A checkpoint without the layout version (fastsweep <= 0.1.0's three-level network) or of
    another one is refused in one line naming the file, before any weight is loaded."""
    rig = frame[0]
    path = save_checkpoint(tmp_path / "new.pt", make_net(rig, normals=False), step=3)
    net, ckpt = load_model(path)
    assert ckpt["model"]["arch"] == network_module.ARCH_VERSION and not net.training
    old = torch.load(path, weights_only=True)
    del old["model"]["arch"]
    torch.save(old, tmp_path / "old.pt")
    for fn in (load_model, load_checkpoint):
        with pytest.raises(ValueError, match=r"old\.pt: a checkpoint of network layout 1 .*retrain it"):
            fn(tmp_path / "old.pt")


def test_checkpoints_written_before_the_conventions_load_as_they_were_trained(frame, tmp_path):
    """A checkpoint whose config predates feature_pixels / per_camera_bn / grey (issue 26) ran
    pixel centres, pooled BatchNorm and the float grey mean in both variants: it loads so, not with
    the omnimvs variant's new defaults; an old transfer=False one loads with a warning (its
    half-resolution rows were misaligned when it was trained, issue 24.3)."""
    rig = frame[0]
    for kw, warns in (({"variant": "omnimvs"}, False), ({"transfer": False}, True)):
        path = save_checkpoint(tmp_path / "new.pt", make_net(rig, normals=False, **kw), step=3)
        old = torch.load(path, weights_only=True)
        for key in ("feature_pixels", "per_camera_bn", "grey"):
            del old["model"][key]
        torch.save(old, tmp_path / "old.pt")
        if warns:
            with pytest.warns(UserWarning, match=r"old\.pt: a transfer=False network written before"):
                net, _ = load_model(tmp_path / "old.pt")
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                net, _ = load_model(tmp_path / "old.pt")
        assert (net.feature_pixels, net.per_camera_bn, net.grey) == ("centre", False, "mean"), kw
        new, _ = load_model(path)  # a checkpoint that records them keeps its own
        assert new.config["feature_pixels"] == ("omnimvs" if kw.get("variant") == "omnimvs" else "centre")


def test_sgd_steps_lower_the_loss(frame):
    """The paper's recipe (SGD, lr 0.003, L_conf + λ_n·L_normal) on one synthetic frame."""
    rig, images, masks, gt = frame
    net = make_net(rig)
    opt = torch.optim.SGD(net.parameters(), lr=0.003)
    losses = []
    for _ in range(6):
        loss = paper_loss(net(images, masks), gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    # lr 0.003 moves a fresh network slowly: every step must lower the loss, 1 % over five
    assert all(b < a for a, b in zip(losses, losses[1:])), losses
    assert losses[-1] < 0.99 * losses[0], losses


def test_checkpoint_gives_the_same_gradients(frame):
    rig, images, masks, gt = frame
    plain = make_net(rig)
    ckpt = make_net(rig, seed=3, checkpoint=True)
    ckpt.load_state_dict(plain.state_dict())
    results = []
    for net in (plain, ckpt):
        out = net(images, masks)
        grads = torch.autograd.grad(paper_loss(out, gt), list(net.parameters()))
        results.append((out, grads))
    for a, b in zip(results[0][0], results[1][0]):
        assert torch.equal(a, b)
    for (name, _), a, b in zip(plain.named_parameters(), results[0][1], results[1][1]):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-7), name


def test_compile_fullgraph(frame, monkeypatch):
    """The whole network, forward and backward, in one graph (the ops' fake kernels and
    registered backwards, the standardisation); aot_eager keeps the CPU compile short (inductor
    is timed on the GPU). A compiled graph runs the blocks in NCDHW (``_use_d_major``), so the
    eager runs do too: what is compared is the graph against the same operations run eagerly."""
    import fastsweep.nn.layers as layers
    monkeypatch.setattr(layers, "CPU_D_MAJOR", False)
    rig, images, masks, gt = frame
    net = make_net(rig)
    eager = make_net(rig, seed=4)
    eager.load_state_dict(net.state_dict())
    eager64 = make_net(rig, seed=5).double()
    eager64.load_state_dict(net.state_dict())
    compiled = torch.compile(net, fullgraph=True, backend="aot_eager")
    out_c = compiled(images, masks)
    g_c = torch.autograd.grad(paper_loss(out_c, gt), list(net.parameters()))
    out_e = eager(images, masks)
    g_e = torch.autograd.grad(paper_loss(out_e, gt), list(eager.parameters()))
    outputs = []
    g_64, terms = parameter_gradient_scales(eager64, lambda m: paper_loss(outputs.append(m(images.double(), masks))
                                                                          or outputs[-1], gt))
    # the compiled graph may order sums otherwise: held to the outputs' rule against float64
    for name, a, b, b64 in zip(OmniMVSOutput._fields, out_c, out_e, outputs[0]):
        outputs_check(name, a, b, b64)
    gradients_check([n for n, _ in net.named_parameters()], g_c, g_e, g_64, terms)


def test_autocast_bfloat16(frame):
    rig, images, masks, gt = frame
    net = make_net(rig)
    x = batch(images)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(x, masks)
        loss = paper_loss(out, gt)
    loss.backward()
    assert out.index.dtype == torch.float32 and out.normals.dtype == torch.float32
    assert out.index.min() >= 0 and out.index.max() <= D - 1
    assert out.confidence.min() > 0 and out.confidence.max() < 1
    assert torch.allclose(out.normals.norm(dim=1), torch.ones(2, *SIZE), atol=1e-5)
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())
    with torch.no_grad():
        full = net(x, masks)
    assert (out.index - full.index).abs().mean() < 0.1 * (D - 1)  # the same network, at bfloat16 precision


# ---- issue 16 -------------------------------------------------------------------------------


def test_casting_the_network_keeps_its_sampling_geometry(frame):
    """Issue 16, item 2: after .bfloat16() the reference network sampled a bfloat16-rounded grid
    (up to half a feature pixel off) while the fused one kept float64 geometry. Geometry stays
    float64 (the grid float32) under casts, so both sweep the same volume and agree."""
    rig, images, masks, _ = frame
    fused = make_net(rig, normals=False)
    ref = make_net(rig, seed=1, normals=False, ops="reference")
    ref.load_state_dict(fused.state_dict())
    grid32 = fused.sweep.grid().clone()
    for net in (fused, ref):
        net.bfloat16().eval()
        assert net.sweep.cameras.dtype == torch.float64 and net.sweep.inverse_depths.dtype == torch.float64
        assert net.sweep.grid().dtype == torch.float32
        assert torch.equal(net.sweep.grid().nan_to_num(), grid32.nan_to_num())
    x = images.bfloat16()
    a, b = fused(x, masks), ref(x, masks)
    for name, u, v in zip(OmniMVSOutput._fields[:5], a, b):
        assert torch.equal(u, v), name


def test_inference_mode_after_loading(frame, tmp_path, monkeypatch):
    """Issue 16, item 12: a loaded network run under torch.inference_mode() (its CPU sweep grid
    then cached as an inference tensor), and one loaded under inference_mode (buffers without
    version counters), both run; the first then still trains (its grid is an ordinary tensor).
    The second cannot keep its CPU sweep's bags (fastsweep.nn.bags), so it sweeps as the
    reference does: bit for bit what the network gives with the bags switched off."""
    rig, images, masks, gt = frame
    path = save_checkpoint(tmp_path / "m.pt", make_net(rig), step=1)
    net, _ = load_model(path)
    with torch.no_grad():
        want = net(images, masks).index
        monkeypatch.setattr(network_module, "CPU_BAGS", False)
        want_reference_sweep = net(images, masks).index
        monkeypatch.undo()
    net, _ = load_model(path)
    with torch.inference_mode():
        got = net(images, masks).index
    assert torch.equal(got, want)
    net.train()
    paper_loss(net(images, masks, normals=True), gt).backward()
    assert all(p.grad is not None for p in net.parameters())
    with torch.inference_mode():
        loaded, _ = load_model(path)
        assert loaded.sweep.cameras.is_inference()
        assert torch.equal(loaded(images, masks).index, want_reference_sweep)
        assert torch.equal(loaded(images, masks).index, want_reference_sweep)
    torch.testing.assert_close(want_reference_sweep, want, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("wrap_x", [True, False])
def test_d_major_blocks_equal_the_ncdhw_blocks(wrap_x, wrap_path, monkeypatch):
    """On the CPU the paper's blocks run on D-major volumes (2D convolutions over (B·D, C, H, W),
    BatchNorm over (B·D, C, 1, H, W), the 1×1×17 kernels as a matrix product; issue 29): the same
    sums as the NCDHW blocks they replace, in float64 — output, the input and skip gradients,
    every parameter's gradient and the running statistics; training and evaluation mode, both
    strides, with and without the skip, the last (bias, no BatchNorm) up-sampling layer, odd
    widths, D = 1, both ways of wrapping the columns, and inputs of either layout (the block's output
    is D-major under its shape)."""
    import fastsweep.nn.layers as layers
    from fastsweep.nn.layers import SepConvTranspose3d

    torch.manual_seed(0)
    cases = [(SepConv3d(3, 4, stride=1, wrap_x=wrap_x), (2, 3, 5, 4, 7), False),
             (SepConv3d(3, 4, stride=2, wrap_x=wrap_x), (2, 3, 6, 6, 9), True),
             (SepConv3d(2, 3, stride=1, wrap_x=wrap_x), (1, 2, 1, 3, 5), True),
             (SepConvTranspose3d(4, 3, wrap_x=wrap_x), (2, 4, 3, 2, 5), True),
             (SepConvTranspose3d(3, 1, wrap_x=wrap_x, norm_act=False), (2, 3, 4, 3, 6), False)]
    for m, shape, skip in cases:
        m = m.double()
        for p in m.parameters():  # BatchNorm's affine parameters away from 1 and 0
            p.data.normal_()
        for training in (True, False):
            x0 = torch.randn(shape, dtype=torch.float64)
            with torch.no_grad():
                y_shape = copy.deepcopy(m).eval()(x0).shape
            results = []
            for d_major, layout in ((False, "ncdhw"), (True, "ncdhw"), (True, "d-major")):
                monkeypatch.setattr(layers, "CPU_D_MAJOR", d_major)
                mi = copy.deepcopy(m).train(training)
                x = x0.clone() if layout == "ncdhw" else x0.transpose(1, 2).contiguous().transpose(1, 2)
                x.requires_grad_()
                r = (torch.randn(y_shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
                     .requires_grad_() if skip and mi.bn2 is not None else None)
                y = mi(x, r)
                g = torch.linspace(-1, 1, y.numel(), dtype=torch.float64).reshape(y.shape)
                wrt = [x, *mi.parameters()] + ([r] if r is not None else [])
                results.append([y, *torch.autograd.grad(y, wrt, g), *[b.clone() for b in mi.buffers()]])
            ref = results[0]
            for got in results[1:]:
                assert len(got) == len(ref)
                for a, b in zip(got, ref):
                    torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12,
                                               msg=f"{type(m).__name__} {shape} training={training}")


@pytest.mark.parametrize("transposed", [False, True])
def test_depth_convolutions_equal_the_convolutions(transposed):
    """The paper's 1×1×17 kernels run on the CPU as one band-matrix product (issue 29: PyTorch's
    slow path took 8-10x longer): forward, input, weight and bias gradients equal nn.Conv3d /
    nn.ConvTranspose3d in float64 at every depth the hourglass meets (1 ... 48, kernel shorter
    and longer than D), both strides, with and without bias; float32 within the tolerance rule."""
    from fastsweep.nn.layers import DepthConv3d, DepthConvTranspose3d

    torch.manual_seed(0)
    for D, stride, bias in [(1, 1, False), (2, 2, True), (5, 1, True), (16, 1, False), (16, 2, False), (48, 1, True)]:
        if transposed:
            if stride == 1:
                continue
            kw = dict(stride=(2, 1, 1), padding=(8, 0, 0), output_padding=(1, 0, 0), bias=bias)
            ours, theirs = DepthConvTranspose3d(3, 2, (17, 1, 1), **kw), torch.nn.ConvTranspose3d(3, 2, (17, 1, 1), **kw)
        else:
            kw = dict(stride=(stride, 1, 1), padding=(8, 0, 0), bias=bias)
            ours, theirs = DepthConv3d(3, 2, (17, 1, 1), **kw), torch.nn.Conv3d(3, 2, (17, 1, 1), **kw)
        theirs.load_state_dict(ours.state_dict())
        x = torch.randn(2, 3, D, 3, 5, dtype=torch.float64)

        def run(m, t, absolute=False):
            m = copy.deepcopy(m).to(t)
            if absolute:  # Σ|terms| of every sum: the same op on |x|, |w|, |b|, |g|
                for p in m.parameters():
                    p.data.abs_()
            xi = (x.abs() if absolute else x).to(t).requires_grad_()
            y = m(xi)
            g = torch.linspace(-1, 1, y.numel(), dtype=t).reshape(y.shape)
            return (y, *torch.autograd.grad(y, [xi, *m.parameters()], g.abs() if absolute else g))

        ref64, terms = run(theirs, torch.float64), run(theirs, torch.float64, absolute=True)
        for name, a, r64 in zip(["out", "dx", "dw", "db"], run(ours, torch.float64), ref64):
            torch.testing.assert_close(a, r64, rtol=1e-12, atol=1e-12, msg=f"{name} D={D}")
        for name, a, r, r64, sc in zip(["out", "dx", "dw", "db"], run(ours, torch.float32), run(theirs, torch.float32),
                                       ref64, terms):
            tolerance_check(f"{name} D={D}", a, r, r64, scale=sc)


def _transfer_sweep_run(net, f, g, bags: bool, monkeypatch):
    monkeypatch.setattr(network_module, "CPU_BAGS", bags)
    for p in net.transfer.parameters():
        p.grad = None
    x = f.clone().requires_grad_()
    out = net.transfer_sweep(x)
    out.backward(g)
    return [out.detach(), x.grad, net.transfer.weight.grad.clone(), net.transfer.bias.grad.clone()]


@pytest.mark.parametrize("wrap_x", [True, False])
def test_cpu_bag_sweep_equals_the_sweep_then_the_transfer_conv(frame, wrap_x, monkeypatch):
    """On the CPU, ops="fused" sweeps for the transfer convolution with the grid's taps kept as
    bags (fastsweep.nn.bags, issue 29) straight into the grouped convolution's layout, wrapped
    columns included: the same sums as the reference sweep then TransferConv. float64: equal to
    rounding (outputs, the features', weight's and bias's gradients); float32: within the
    tolerance rule of the float64 two steps (gradients judged against Σ|terms|); batch 1 and 3,
    both column paddings."""
    from fastsweep.reference.sweep_conv import sweep_conv_backward, sweep_conv_forward

    rig, *_ = frame
    net = make_net(rig)
    net.transfer.wrap_x = wrap_x
    h, w = (rig.cameras[0].image_size[0] + 1) // 2, (rig.cameras[0].image_size[1] + 1) // 2
    for B in (1, 3):
        gen = torch.Generator().manual_seed(B)
        f = torch.randn((B, len(rig), net.base_channels, h, w), generator=gen, dtype=torch.float64)
        n64 = copy.deepcopy(net).double()
        out_shape = (B, len(rig) * net.base_channels, net.num_indices // 2, net.size[0] // 2, net.size[1] // 2)
        g = torch.randn(out_shape, generator=gen, dtype=torch.float64)
        ref64 = _transfer_sweep_run(n64, f, g, False, monkeypatch)
        got64 = _transfer_sweep_run(n64, f, g, True, monkeypatch)
        assert n64.sweep._bags is not None and n64.sweep._bags[1] is not None  # the bags ran
        for name, a, r in zip(("out", "dF", "dW", "dB"), got64, ref64):
            torch.testing.assert_close(a, r, rtol=1e-12, atol=1e-12, msg=f"float64 {name}, B={B}, wrap_x={wrap_x}")
        # float32 against the float64 two steps; the scale of each gradient is its Σ|terms| (the
        # same backward on |g|, |F|, |W|), as the op tests judge sweep_conv's
        grid64 = n64.sweep.grid(torch.float64)[None]
        W64, b64 = n64.transfer.weight.detach(), n64.transfer.bias.detach()
        scales = sweep_conv_backward(g.abs(), f.abs(), grid64, W64.abs(), b64, wrap_x)
        n32 = copy.deepcopy(net)
        ref32 = _transfer_sweep_run(n32, f.float(), g.float(), False, monkeypatch)
        got32 = _transfer_sweep_run(n32, f.float(), g.float(), True, monkeypatch)
        assert n32.sweep._bags is not None and n32.sweep._bags[1] is not None  # the float32 bags ran
        out_scale = sweep_conv_forward(f.abs(), grid64, W64.abs(), b64.abs(), wrap_x)
        for name, a, r, r64, s in zip(("out", "dF", "dW", "dB"), got32, ref32, ref64,
                                      (out_scale, *scales)):
            tolerance_check(f"{name} B={B}", a, r, r64, scale=s)


def test_cpu_bag_sweep_edges(frame, monkeypatch):
    """The bags' edges: non-finite features give what the reference gives (NaN and inf where it
    has them); the bags follow an in-place change of the geometry; past MAX_ENTRIES, or under
    inference-tensor buffers, the reference runs instead; the backward is differentiable again
    (float64 gradcheck and gradgradcheck of bag_sweep on a small grid)."""
    import fastsweep.nn.bags as bags_module
    from fastsweep.nn.bags import SweepBags, bag_sweep
    from fastsweep.reference.sweep import sweep_forward

    rig, *_ = frame
    net = make_net(rig).double()
    h, w = (rig.cameras[0].image_size[0] + 1) // 2, (rig.cameras[0].image_size[1] + 1) // 2
    f = torch.randn((2, len(rig), net.base_channels, h, w), dtype=torch.float64,
                    generator=torch.Generator().manual_seed(0))
    f[0, 1, 0, h // 2, w // 2] = float("inf")
    f[1, 2, 1, 3, 4] = float("nan")
    monkeypatch.setattr(network_module, "CPU_BAGS", False)
    ref = net.transfer_sweep(f)
    monkeypatch.setattr(network_module, "CPU_BAGS", True)
    got = net.transfer_sweep(f)
    assert ref.isnan().any() and (ref.isnan() == got.isnan()).all()
    assert (ref.isinf() == got.isinf()).all()
    fin = ref.isfinite()
    torch.testing.assert_close(got[fin], ref[fin], rtol=1e-12, atol=1e-12)

    f = f.nan_to_num(0.0, 0.0, 0.0)
    first = net.sweep._bags[1]
    for _ in range(2):  # a replaced buffer (its successor may reuse the freed id) is another geometry
        net.sweep.inverse_depths = net.sweep.inverse_depths * 0.5
        got = net.transfer_sweep(f)
        assert net.sweep._bags[1] is not first
        first = net.sweep._bags[1]
        monkeypatch.setattr(network_module, "CPU_BAGS", False)
        torch.testing.assert_close(got, net.transfer_sweep(f), rtol=1e-12, atol=1e-12)
        monkeypatch.setattr(network_module, "CPU_BAGS", True)
    with torch.no_grad():
        net.sweep.inverse_depths.mul_(0.5)  # an in-place change of the geometry
    got = net.transfer_sweep(f)
    assert net.sweep._bags[1] is not first
    monkeypatch.setattr(network_module, "CPU_BAGS", False)
    torch.testing.assert_close(got, net.transfer_sweep(f), rtol=1e-12, atol=1e-12)

    monkeypatch.setattr(network_module, "CPU_BAGS", True)
    monkeypatch.setattr(bags_module, "MAX_ENTRIES", 1000)
    net.sweep._bags = None
    assert net.sweep.bags(h, w, 1, torch.float64) is None  # too large: the reference runs
    monkeypatch.setattr(network_module, "CPU_BAGS", False)
    ref = net.transfer_sweep(f)
    monkeypatch.setattr(network_module, "CPU_BAGS", True)
    torch.testing.assert_close(net.transfer_sweep(f), ref, rtol=0, atol=0)
    monkeypatch.undo()

    with torch.inference_mode():
        inf_net = make_net(rig).double()  # buffers made under inference_mode: nothing can be kept
        assert inf_net.sweep.bags(h, w, 1, torch.float64) is None
        assert inf_net.transfer_sweep(f).shape == ref.shape

    # on and past the border, NaN: the reference's taps; gradcheck of both directions
    grid = torch.tensor([[[[[0.0, 0.0], [2.0, 1.0], [2.5, 1.5], [3.0, 2.0], [-0.5, 0.3], [3.2, 1.0], [-1.0, -1.0],
                            [float("nan"), 1.0], [1.25, 0.75]]]]], dtype=torch.float64)  # (K=1, N=1, H=1, W=9, 2)
    for pad in (0, 1):
        bags = SweepBags(grid, 3, 4, pad)
        x = torch.randn(2, 1, 2, 3, 4, dtype=torch.float64, requires_grad=True)
        padded = torch.cat([grid[..., -pad:, :], grid, grid[..., :pad, :]], -2) if pad else grid
        want = sweep_forward(x.detach(), padded[None])  # (B, C, 1, 1, W + 2 pad)
        got = bag_sweep(x, bags)  # (K·..., B·C, 1, 1, W + 2 pad)
        torch.testing.assert_close(got.reshape(2, 2, -1), want.reshape(2, 2, -1), rtol=0, atol=1e-15)
        assert torch.autograd.gradcheck(lambda t: bag_sweep(t, bags), (x,))
        assert torch.autograd.gradgradcheck(lambda t: bag_sweep(t, bags), (x,))


def test_normal_head_channels_last_equals_nchw(monkeypatch):
    """On the CPU the normal head runs channels-last (oneDNN's few-channel 3×3 convolutions, issue
    29): the same sums as NCHW in float64 — the normals and every gradient, training mode."""
    import fastsweep.nn.heads as heads

    torch.manual_seed(0)
    head = NormalHead(9, hidden=(6, 5), num_indices=8, size=(6, 16)).double()
    x0 = torch.randn(2, 9, 6, 16, dtype=torch.float64)
    index = torch.rand(2, 6, 16, dtype=torch.float64) * 7
    g = torch.randn(2, 3, 6, 16, dtype=torch.float64)
    results = []
    for cl in (False, True):
        monkeypatch.setattr(heads, "HEAD_CHANNELS_LAST", cl)
        h = copy.deepcopy(head)
        x = x0.clone().requires_grad_()
        n = h(x, index)
        results.append([n, *torch.autograd.grad(n, [x, *h.parameters()], g)])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)


def test_band_convolutions_are_bitwise_reproducible_on_two_threads():
    """The CPU's band-matrix depth convolutions (issue 29) give the same bits every time at a
    fixed thread count: the kernel's taps are placed by a one-hot product, whose backward is a
    plain sum; indexing the kernel by tap had a backward (index_put_ with accumulation) that adds
    with atomics on several threads, and at two threads five of six calls on these inputs (the
    shipped recipe's stride-2 block at level 1, D-major) gave another weight gradient."""
    from fastsweep.nn.layers import DepthConv3d

    torch.manual_seed(0)
    m = DepthConv3d(16, 16, (17, 1, 1), stride=(2, 1, 1), padding=(8, 0, 0), bias=False)
    x = torch.randn(4, 16, 16, 16, 64).transpose(1, 2).contiguous().transpose(1, 2)  # D-major
    g = torch.randn(4, 8, 16, 16, 64).transpose(1, 2)  # the D-major output's gradient
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = [torch.autograd.grad(m(x), m.weight, g)[0] for _ in range(6)]
    finally:
        torch.set_num_threads(n)
    assert all(torch.equal(grads[0], q) for q in grads[1:])
    # and the same sum as the convolution, in float64
    m64, x64, g64 = copy.deepcopy(m).double(), x.double(), g.double()
    torch.testing.assert_close(torch.autograd.grad(m64(x64), m64.weight, g64)[0],
                               torch.autograd.grad(F.conv3d(x64, m64.weight, None, (2, 1, 1), (8, 0, 0)),
                                                   m64.weight, g64)[0], rtol=1e-12, atol=1e-10)
