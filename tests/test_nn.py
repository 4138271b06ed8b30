"""fastsweep.nn: the wrap-around convolutions, the normal head and OmniMVSNet, at tiny sizes
(C = 2, D = 8, 32×64 output, 4 cameras of 48×50)."""

import io
import math

import pytest
import torch
import torch.nn.functional as F

import fastsweep as fs
import fastsweep.nn.network as network_module
import fastsweep.nn.resample as resample_module
from conftest import tolerance_check
from fastsweep import synthetic
from fastsweep.nn import NormalHead, OmniMVSNet, OmniMVSOutput
from fastsweep.nn.heads import ray_frames
from fastsweep.nn.layers import WrapConv2d, WrapConv3d, WrapConvTranspose3d

SIZE = (32, 64)
D = 8
C = 2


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


# ---- building blocks ----------------------------------------------------------------------


@pytest.mark.parametrize("W", [5, 8, 9, 13])
def test_wrap_convolutions_equal_circular_padding(W):
    """The zero-padded convolution with its seam columns recomputed equals the convolution of the
    circularly padded input (and so does the narrow-input fallback), forward and gradient."""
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


def test_wrap_convolutions_under_bfloat16_autocast():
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


def test_hourglass_commutes_with_panorama_rotation():
    """Columns wrap at every level: rotating the swept volume by 8 columns (a whole column of the
    deepest level) rotates the responses by 16 and every level by its share — no seam."""
    torch.manual_seed(0)
    hg = network_module.Hourglass3d(8, C).double().eval()
    S = torch.randn(1, 8, D // 2, SIZE[0] // 2, SIZE[1] // 2, dtype=torch.float64)
    V, levels = hg(S)
    V2, levels2 = hg(torch.roll(S, 8, dims=-1))
    assert V.shape == (1, D, *SIZE)
    assert torch.allclose(V2, torch.roll(V, 16, dims=-1), atol=1e-10)
    for r, a, b in zip((2, 4, 8), levels, levels2):
        assert a.shape[2:] == (D // r, SIZE[0] // r, SIZE[1] // r)
        assert torch.allclose(b, torch.roll(a, 16 // r, dims=-1), atol=1e-10)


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


# ---- the network --------------------------------------------------------------------------


def test_outputs_shapes_ranges_and_modes(frame):
    rig, images, masks, _ = frame
    net = make_net(rig)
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
    # the rig's valid masks vs none: invalid pixels change the features
    assert not torch.allclose(net(x).index, out.index)
    # (B, K, h, w) masks equal broadcast (K, h, w) ones
    assert torch.equal(net.eval()(x, masks.expand(2, *masks.shape)).index, net(x, masks).index)
    # eval: no normals unless asked; asked, they come
    assert net(x, masks).normals is None
    assert net(x, masks, normals=True).normals.shape == (2, 3, *SIZE)
    assert net.train()(x, masks, normals=False).normals is None
    # any float dtype of images; the net normalises inside
    net.eval()
    assert torch.allclose(net(x.double()).index, net(x).index, atol=1e-6)


def test_bad_inputs(frame):
    rig, images, masks, _ = frame
    net = make_net(rig, normals=False)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, 4, 3, 48, 50\)"):
        net(images[:, :3])
    with pytest.raises(ValueError, match="images"):
        net(images[..., :49])
    with pytest.raises(TypeError, match="images"):
        net((images * 255).to(torch.uint8))
    with pytest.raises(TypeError, match="masks"):
        net(images, masks.float())
    with pytest.raises(ValueError, match="masks"):
        net(images, masks[:3])
    with pytest.raises(ValueError, match="normals"):
        net(images, normals=True)
    with pytest.raises(ValueError, match="num_indices"):
        make_net(rig, num_indices=12)
    with pytest.raises(ValueError, match="size"):
        make_net(rig, size=(30, 64))
    with pytest.raises(ValueError, match="ops"):
        make_net(rig, ops="triton")
    with pytest.raises(ValueError, match="min_depth"):
        make_net(fs.Rig(rig.cameras, rig.poses))


def test_fused_and_reference_agree(frame):
    """Same weights through the public ops (registered ops, their own backward ops) and through
    fastsweep.reference (plain autograd): outputs and every parameter's gradient within the
    tolerance rule against the float64 reference network. (The Triton kernels under the
    interpreter take minutes at network sizes; they are tested op by op, and the whole network
    with them in bench/bench_network.py on the GPU.)"""
    rig, images, masks, gt = frame
    x = batch(images)
    fused = make_net(rig)
    ref = make_net(rig, seed=1, ops="reference")
    ref.load_state_dict(fused.state_dict())
    ref64 = make_net(rig, seed=2, ops="reference").double()
    ref64.load_state_dict(fused.state_dict())

    def run(net):
        out = net(x, masks)
        grads = torch.autograd.grad(paper_loss(out, gt), list(net.parameters()))
        return out, torch.cat([g.flatten() for g in grads])

    out_r, g_r = run(ref)
    out_64, g_64 = run(ref64)
    out_f, g_f = run(fused)
    for name, a, r, r64 in zip(OmniMVSOutput._fields, out_f, out_r, out_64):
        tolerance_check(name, a, r, r64)
    tolerance_check("parameter gradients", g_f, g_r, g_64)
    assert not torch.equal(out_f.index, out_64.index.float())  # the float64 run is really another one


def test_gradients_reach_every_parameter(frame):
    rig, images, masks, gt = frame
    net = make_net(rig)
    paper_loss(net(batch(images), masks), gt).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().max() > 0, name


def test_no_normals_builds_no_head_and_runs_no_resampling(frame, monkeypatch):
    rig, images, masks, gt = frame
    calls = []

    def counting(fn):
        def wrapped(*a, **k):
            calls.append(fn)
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(resample_module, "resample", counting(resample_module.resample))
    monkeypatch.setattr(network_module, "_ref_resample", counting(network_module._ref_resample))
    x = batch(images)
    for ops in ("fused", "reference"):
        headless = make_net(rig, normals=False, ops=ops)
        assert headless.normal_head is None and headless.resampler is None
        assert not any(n.startswith(("normal_head", "resampler")) for n, _ in headless.named_parameters())
        out = headless(x, masks)
        assert out.normals is None and len(calls) == 0
        paper_loss(out, gt).backward()
        full = make_net(rig, ops=ops)
        full.eval()(x, masks)  # eval without normals asked: no resampling either
        assert len(calls) == 0
        full.train()(x, masks)  # the counter does count
        assert len(calls) == 1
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


def test_sgd_steps_lower_the_loss(frame):
    """The paper's recipe (SGD, lr 0.003, L_conf + λ_n·L_normal) on one synthetic frame."""
    rig, images, masks, gt = frame
    net = make_net(rig)
    opt = torch.optim.SGD(net.parameters(), lr=0.003)
    losses = []
    for _ in range(8):
        loss = paper_loss(net(images, masks), gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.95 * losses[0], losses
    assert sum(b < a for a, b in zip(losses, losses[1:])) >= 5, losses


def test_checkpoint_gives_the_same_gradients(frame):
    rig, images, masks, gt = frame
    x = batch(images)
    plain = make_net(rig)
    ckpt = make_net(rig, seed=3, checkpoint=True)
    ckpt.load_state_dict(plain.state_dict())
    results = []
    for net in (plain, ckpt):
        out = net(x, masks)
        grads = torch.autograd.grad(paper_loss(out, gt), list(net.parameters()))
        results.append((out, grads))
    for a, b in zip(results[0][0], results[1][0]):
        assert torch.equal(a, b)
    for (name, _), a, b in zip(plain.named_parameters(), results[0][1], results[1][1]):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-7), name


def test_compile_fullgraph(frame):
    """The whole network, forward and backward, in one graph (the ops' fake kernels and
    registered backwards); aot_eager keeps the CPU compile short (inductor is timed on the GPU)."""
    rig, images, masks, gt = frame
    x = batch(images)
    net = make_net(rig)
    eager = make_net(rig, seed=4)
    eager.load_state_dict(net.state_dict())
    compiled = torch.compile(net, fullgraph=True, backend="aot_eager")
    out_c = compiled(x, masks)
    g_c = torch.autograd.grad(paper_loss(out_c, gt), list(net.parameters()))
    out_e = eager(x, masks)
    g_e = torch.autograd.grad(paper_loss(out_e, gt), list(eager.parameters()))
    for name, a, b in zip(OmniMVSOutput._fields, out_c, out_e):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), name
    for a, b in zip(g_c, g_e):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_autocast_bfloat16(frame):
    rig, images, masks, gt = frame
    net = make_net(rig)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(batch(images), masks)
        loss = paper_loss(out, gt)
    loss.backward()
    assert out.index.dtype == torch.float32 and out.normals.dtype == torch.float32
    assert out.index.min() >= 0 and out.index.max() <= D - 1
    assert out.confidence.min() > 0 and out.confidence.max() < 1
    assert torch.allclose(out.normals.norm(dim=1), torch.ones(2, *SIZE), atol=1e-5)
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())
    with torch.no_grad():
        full = net(batch(images), masks)
    assert (out.index - full.index).abs().mean() < 0.1 * (D - 1)  # the same network, at bfloat16 precision
