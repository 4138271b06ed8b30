"""fs.resample (SPEC §2.3): the reference against 5-D grid_sample and gradcheck; the Triton
kernels (under the interpreter on CPU) against the reference on small awkward shapes; the
registered op, its eager path, compile, the backend switch, determinism and bad inputs."""

import math

import pytest
import torch
import torch.nn.functional as F

import fastsweep as fs
import fastsweep.nn as fnn
from fastsweep import checks
from conftest import requires_triton, tolerance_check


def grid_sample_peer(vol, index, r, wrap_x):
    """SPEC §2.3 through 5-D F.grid_sample (border, align_corners=True); wrap by padding the
    volume with its own first column, so column W_i is column 0 again."""
    B, C, Di, Hi, Wi = vol.shape
    _, H, W = index.shape
    if wrap_x:
        vol = torch.cat([vol, vol[..., :1]], -1)
    Wp = vol.shape[-1]
    x = torch.arange(W, dtype=torch.float64) / r
    if wrap_x:
        x = torch.remainder(x, Wi)
    y = torch.arange(H, dtype=torch.float64) / r
    z = index.double() / r
    gx = (2 * x / (Wp - 1) - 1).view(1, 1, W).expand(B, H, W)
    gy = (2 * y / (Hi - 1) - 1).view(1, H, 1).expand(B, H, W)
    gz = 2 * z / (Di - 1) - 1
    g = torch.stack([gx, gy, gz], -1)[:, None]  # (B, 1, H, W, 3)
    return F.grid_sample(vol.double(), g, mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0]


def random_index(B, H, W, D, seed=0):
    g = torch.Generator().manual_seed(seed)
    idx = torch.rand(B, H, W, generator=g, dtype=torch.float64) * (D + 2) - 1  # past both ends
    idx[0, 0, :2] = torch.tensor([0.0, D - 1.0])
    return idx


@pytest.mark.parametrize("wrap_x", [False, True])
@pytest.mark.parametrize("r", [1, 2, 4])
def test_reference_equals_grid_sample(wrap_x, r):
    B, C, D, H, W = 2, 3, 12, 8, 16
    vol = torch.randn(B, C, D // r, H // r, W // r, dtype=torch.float64)
    idx = random_index(B, H, W, D)
    out = fs.reference.resample([vol], idx, wrap_x=wrap_x)
    assert out.shape == (B, C, H, W)
    assert torch.allclose(out, grid_sample_peer(vol, idx, r, wrap_x), atol=1e-12)


def test_levels_concatenate_and_wrap_matters():
    B, D, H, W = 1, 16, 8, 32
    vols = [torch.randn(B, c, D // r, H // r, W // r, dtype=torch.float64) for c, r in ((2, 1), (3, 2), (4, 4))]
    idx = random_index(B, H, W, D, seed=2)
    out = fs.resample(vols, idx)
    assert out.shape == (B, 9, H, W)
    for (a, b), v, r in zip(((0, 2), (2, 5), (5, 9)), vols, (1, 2, 4)):
        assert torch.allclose(out[:, a:b], fs.reference.resample([v], idx, reductions=[r]))
    clamped = fs.resample(vols, idx, wrap_x=False)
    # only the last columns (past the last sample of the coarser levels) differ
    assert torch.allclose(out[..., :W - 4], clamped[..., :W - 4])
    assert not torch.allclose(out[:, 5:, :, -1], clamped[:, 5:, :, -1])


def test_gradcheck_and_explicit_backward():
    B, D, H, W = 1, 8, 4, 8
    vols = [torch.randn(B, 2, D // r, H // r, W // r, dtype=torch.float64, requires_grad=True) for r in (1, 2)]
    idx = (torch.rand(B, H, W, dtype=torch.float64) * (D - 1.2) + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b, i: fs.reference.resample([a, b], i), (*vols, idx))
    assert torch.autograd.gradcheck(lambda a, b, i: fs.resample([a, b], i), (*vols, idx))
    g = torch.randn(B, 4, H, W, dtype=torch.float64)
    auto = torch.autograd.grad(fs.reference.resample(vols, idx), (*vols, idx), g)
    g_vols, g_idx = fs.reference.resample_backward(g, [v.detach() for v in vols], idx.detach(), [1, 2])
    for a, b in zip(auto, (*g_vols, g_idx)):
        assert torch.allclose(a, b, atol=1e-12)


def test_registered_op_opcheck_and_compile():
    vols = [torch.randn(1, 2, 6, 4, 8, requires_grad=True), torch.randn(1, 3, 3, 2, 4, requires_grad=True)]
    idx = (torch.rand(1, 4, 8) * 5).requires_grad_()
    torch.library.opcheck(torch.ops.fastsweep.resample.default, (vols, idx, [1, 2], True))

    def f(a, b, i):
        return fs.resample([a, b], i).square().sum()

    compiled = torch.compile(f, fullgraph=True)
    l1 = compiled(*vols, idx)
    g1 = torch.autograd.grad(l1, (*vols, idx))
    g2 = torch.autograd.grad(f(*vols, idx), (*vols, idx))
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, atol=1e-5)


def test_bad_inputs():
    vol = torch.randn(1, 2, 6, 4, 8)
    with pytest.raises(ValueError, match=r"index: expected shape \(B, H, W\)"):
        fs.resample([vol], torch.rand(4, 8))
    with pytest.raises(ValueError, match=r"volumes\[0\]: expected spatial size"):
        fs.resample([vol], torch.rand(1, 5, 8))
    with pytest.raises(ValueError, match=r"volumes\[0\]: expected shape \(B=2"):
        fs.resample([vol], torch.rand(2, 4, 8))
    with pytest.raises(TypeError, match="index: expected a floating tensor"):
        fs.resample([vol], torch.zeros(1, 4, 8, dtype=torch.long))
    with pytest.raises(ValueError, match="different devices"):
        fs.resample([vol], torch.rand(1, 4, 8, device="meta"))
    with pytest.raises(ValueError, match="reductions"):
        fs.resample([vol], torch.rand(1, 8, 16), reductions=[1, 2])


def test_reference_nan_index_gives_nan_pixel():
    vol = torch.randn(1, 2, 6, 4, 8, dtype=torch.float64)
    idx = torch.rand(1, 4, 8, dtype=torch.float64) * 5
    idx[0, 1, 2] = math.nan
    out = fs.reference.resample([vol], idx)
    assert torch.isnan(out[0, :, 1, 2]).all() and torch.isnan(out).sum() == 2


def test_reference_one_column_level_with_wrap_gradcheck():
    """Issue 16, item 4 on the reference: with W_i = 1 and wrap_x the column's two taps are the
    same voxel; the gradient is each pixel's once (gradcheck, and the explicit backward), the
    weights of every pixel summing to one."""
    B, D, H, W, r = 1, 8, 4, 4, 4
    vol = torch.randn(B, 2, D // r, H // r, W // r, dtype=torch.float64, requires_grad=True)
    idx = (torch.rand(B, H, W, dtype=torch.float64) * (D - 1.2) + 0.1).requires_grad_()
    assert vol.shape[-1] == 1
    assert torch.autograd.gradcheck(lambda v, i: fs.reference.resample([v], i, wrap_x=True), (vol, idx))
    g = torch.randn(B, 2, H, W, dtype=torch.float64)
    g_vols, _ = fs.reference.resample_backward(g, [vol.detach()], idx.detach(), [r], True)
    assert torch.allclose(g_vols[0].sum((2, 3, 4)), g.sum((2, 3)), atol=1e-12)
    auto = torch.autograd.grad(fs.resample([vol], idx, wrap_x=True), vol, g)[0]
    assert torch.allclose(auto, g_vols[0], atol=1e-12)


@pytest.mark.parametrize("B,C,H", [(0, 2, 4), (1, 0, 4), (0, 0, 4), (1, 2, 0)])
def test_zero_size_inputs_give_empty_results(B, C, H):
    """Issue 16, item 13: B = 0, C = 0 (one level without channels) and H = 0 crashed the
    reference ("cannot reshape tensor of 0 elements"); both the reference and the op (its CPU
    path) return the empty result, and gradients of the inputs' shapes (zeros)."""
    vols = [torch.randn(B, C, 4, H // 2, 4, dtype=torch.float64, requires_grad=True),
            torch.randn(B, 1, 2, H // 4, 2, dtype=torch.float64, requires_grad=True)]
    idx = (torch.rand(B, H, 8, dtype=torch.float64) * 3).requires_grad_()
    for fn in (fs.reference.resample, fs.resample):
        out = fn(vols, idx, reductions=[2, 4])
        assert out.shape == (B, C + 1, H, 8)
        grads = torch.autograd.grad((out * 2).sum(), vols + [idx], allow_unused=False)
        for g, t in zip(grads, vols + [idx]):
            assert g.shape == t.shape
        if B and H:  # the channel-less level: the other level still reaches the index
            assert grads[1].abs().sum() > 0 and torch.equal(out[:, C:], fs.reference.resample([vols[1]], idx))
    g_vols, g_idx = fs.reference.resample_backward(torch.ones(B, C + 1, H, 8, dtype=torch.float64),
                                                   [v.detach() for v in vols], idx.detach(), [2, 4])
    assert [tuple(g.shape) for g in g_vols] == [tuple(v.shape) for v in vols] and g_idx.shape == idx.shape


@requires_triton
@pytest.mark.parametrize("B,C,H", [(0, 2, 4), (1, 0, 4), (1, 2, 0)])
def test_triton_zero_size_inputs_give_empty_results(B, C, H):
    from fastsweep.kernels import resample as K

    vols = [torch.randn(B, C, 4, H // 2, 4, device=device()), torch.randn(B, 1, 2, H // 4, 2, device=device())]
    idx = torch.rand(B, H, 8, device=device()) * 3
    out = K.resample_forward(vols, idx, [2, 4])
    assert out.shape == (B, C + 1, H, 8)
    assert torch.equal(out.cpu(), fs.reference.resample(vols, idx, reductions=[2, 4]).cpu())
    g_vols, g_idx = K.resample_backward(torch.ones_like(out), vols, idx, [2, 4])
    r_vols, r_idx = fs.reference.resample_backward(torch.ones_like(out), vols, idx, [2, 4])
    for a, b in zip(g_vols + [g_idx], r_vols + [r_idx]):
        assert a.shape == b.shape and torch.allclose(a.cpu(), b.cpu(), atol=1e-5)


# ---- the Triton kernels, under the interpreter on CPU (or on CUDA where there is one) ------------


def device():
    return "cuda" if torch.cuda.is_available() else "cpu"


def smooth_index(B, H, W, D, seed=0, steep=False):
    """A low-frequency index map over [−1.5, D + 0.5] (past both ends), as a network predicts;
    ``steep`` adds a jump across half the depth range (a depth edge: bands of several chunks)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(B, 1, 3, 4, generator=g, dtype=torch.float64)
    idx = F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=True)[:, 0]
    idx = idx * (D + 2) - 1.5
    if steep:
        idx[:, :, W // 2:] = (idx[:, :, W // 2:] + D / 2) % D
    return idx


def special_pixels(idx, D):
    """Exact 0, D − 1 and integer indices, past both ends, huge values, at known pixels."""
    idx = idx.clone()
    idx[0, 0, :8] = torch.tensor([0.0, D - 1.0, 1.0, -3.0, D + 4.0, 1e30, -1e30, D / 2.0])[: idx.shape[2]]
    return idx


def make_layout(v, layout):
    if layout == "contiguous":
        return v
    if layout == "channels_last_3d":
        return v.contiguous(memory_format=torch.channels_last_3d)
    if layout == "sliced":  # every other channel and column of a larger tensor
        B, C, D, H, W = v.shape
        big = torch.full((B, 2 * C, D, H, 2 * W), math.nan, dtype=v.dtype, device=v.device)
        big[:, ::2, :, :, ::2] = v
        return big[:, ::2, :, :, ::2]
    if layout == "permuted":  # (B, C, H, W, D) storage: depth strided
        return v.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    raise ValueError(layout)


LEVELS = ((3, 1), (5, 2), (4, 4))  # (channels, reduction)


def make_volumes(B, D, H, W, levels=LEVELS, dtype=torch.float32, layout="contiguous", seed=0):
    g = torch.Generator().manual_seed(seed)
    vols = [torch.randn(B, c, D // r, H // r, W // r, generator=g, dtype=torch.float64) for c, r in levels]
    return [make_layout(v.to(dtype).to(device()), layout) for v in vols]


def check_forward(vols, idx, wrap_x, reductions=None):
    from fastsweep.kernels import resample as K

    out = K.resample_forward(vols, idx, reductions, wrap_x)
    ref = fs.reference.resample(vols, idx, wrap_x=wrap_x, reductions=reductions)
    ref64 = fs.reference.resample([v.double() for v in vols], idx.double(), wrap_x=wrap_x, reductions=reductions)
    assert out.dtype == vols[0].dtype and out.shape == ref64.shape and out.is_contiguous()
    tolerance_check("out", out, ref, ref64)
    return out


def check_backward(vols, idx, wrap_x, mode, reductions=None, seed=1):
    """Kernel gradients for a random upstream gradient against the reference's, same dtype and
    float64; returns them."""
    from fastsweep.kernels import resample as K

    _, idx, rs = checks.resample_args(vols, idx, reductions)
    B, H, W = idx.shape
    g = torch.randn(B, sum(v.shape[1] for v in vols), H, W, generator=torch.Generator().manual_seed(seed))
    g = g.to(vols[0].dtype).to(idx.device)
    g_vols, g_idx = K.resample_backward(g, vols, idx, rs, wrap_x, index_grad_mode=mode)
    r_vols, r_idx = fs.reference.resample_backward(g, vols, idx, rs, wrap_x)
    d_vols, d_idx = fs.reference.resample_backward(g.double(), [v.double() for v in vols], idx.double(), rs, wrap_x)
    s_vols, s_idx = backward_scales(g, vols, idx, rs, wrap_x)
    for i, (a, r, r64, v, s) in enumerate(zip(g_vols, r_vols, d_vols, vols, s_vols)):
        assert a.dtype == v.dtype and a.shape == v.shape and a.stride() == torch.empty_like(v).stride()
        tolerance_check(f"g_vols[{i}]", a, r, r64, scale=s)
    assert g_idx.dtype == idx.dtype and g_idx.shape == idx.shape
    tolerance_check("g_index", g_idx, r_idx, d_idx, scale=s_idx)
    return g_vols, g_idx


def backward_scales(g, vols, idx, rs, wrap_x):
    """``Σ |terms|`` of each gradient element, in float64: the scale its rounding is judged
    against (testing.tolerance_check). A voxel of a level at reduction r gathers about r² pixels'
    gradients of both signs, and the index gradient sums ΣC_i channels' ``g·V·dw``: both cancel,
    and the kernel's tiles sum them in another order than the reference."""
    from fastsweep.reference.resample import level_taps

    g64, i64 = g.detach().double().abs(), idx.detach().double()
    a64 = [v.detach().double().abs() for v in vols]
    # the trilinear weights are >= 0: the reference's volume gradient of |g| is Σ |g·w|
    s_vols, _ = fs.reference.resample_backward(g64, a64, i64, rs, wrap_x)
    B, H, W = idx.shape
    s_idx, c0 = torch.zeros(B, H * W, dtype=torch.float64, device=g.device), 0
    for vol, r in zip(a64, rs):
        C = vol.shape[1]
        gc = g64[:, c0:c0 + C].reshape(B, C, H * W)
        c0 += C
        flat = vol.reshape(B, C, -1)
        for t, _, dwgt in level_taps(vol.shape, i64, r, wrap_x):
            s_idx += (gc * flat.gather(2, t[:, None].expand(B, C, -1))).sum(1) * dwgt.abs()
    return s_vols, s_idx.reshape(B, H, W)


@requires_triton
@pytest.mark.parametrize("wrap_x", [True, False])
def test_triton_three_levels_match_reference(wrap_x, nan_scratch):
    """Batch 2, reductions 1/2/4, a random index (past both ends, exact 0 and D − 1, huge):
    every band chunk and zero chunk, both index-gradient paths."""
    B, D, H, W = (2, 8, 8, 16) if wrap_x else (1, 8, 8, 16)
    vols = make_volumes(B, D, H, W, seed=3)
    idx = special_pixels(random_index(B, H, W, D, seed=4), D).float().to(device())
    check_forward(vols, idx, wrap_x)
    fused = check_backward(vols, idx, wrap_x, "fused")
    separate = check_backward(vols, idx, wrap_x, "separate")
    for a, b in zip(fused[0], separate[0]):
        assert torch.equal(a, b)  # the volume gradients do not depend on the index-gradient path


@requires_triton
@pytest.mark.parametrize("dtype,layout", [(torch.float16, "channels_last_3d"), (torch.bfloat16, "sliced"),
                                          (torch.float32, "permuted")])
def test_triton_dtypes_and_layouts_match_reference(dtype, layout, nan_scratch):
    B, D, H, W = 1, 8, 4, 16
    vols = make_volumes(B, D, H, W, levels=((3, 1), (2, 4)), dtype=dtype, layout=layout, seed=5)
    assert layout == "contiguous" or not vols[0].is_contiguous()
    idx = smooth_index(B, H, W, D, seed=6, steep=True)
    idx = idx.to(torch.float16 if dtype == torch.float16 else torch.float32).to(device())
    check_forward(vols, idx, True)
    check_backward(vols, idx, True, "fused")


@requires_triton
@pytest.mark.parametrize("wrap_x", [True, False])
def test_triton_reduction_one_and_eight_smooth_index(wrap_x, nan_scratch):
    """One level at r = 1 (taps on the pixel grid) beside r = 8 (a 15 × 16 window per column);
    a smooth index with a depth edge."""
    B, D, H, W = 1, 16, 8, 16
    vols = make_volumes(B, D, H, W, levels=((2, 1), (3, 8)), seed=7)
    idx = smooth_index(B, H, W, D, seed=8, steep=True).float().to(device())
    check_forward(vols, idx, wrap_x)
    check_backward(vols, idx, wrap_x, "separate")


@requires_triton
def test_triton_reduction_three_and_int64_offsets(monkeypatch, nan_scratch):
    """A reduction that is not a power of two (r = 3: padded window lanes, divisions instead of
    multiplications), then the int64 offset path, forced on these small tensors."""
    from fastsweep.kernels import resample as K

    B, D, H, W = 1, 9, 6, 12
    vols = make_volumes(B, D, H, W, levels=((2, 3), (3, 1)), seed=23)
    idx = smooth_index(B, H, W, D, seed=24, steep=True).float().to(device())
    check_forward(vols, idx, True)
    check_backward(vols, idx, True, "fused")
    monkeypatch.setattr(K, "_INT32_OFFSETS_BELOW", 0)
    assert K._offset_type(idx) == K.tl.int64
    check_forward(vols, idx, False)
    check_backward(vols, idx, False, "separate")


@requires_triton
def test_triton_wrap_columns_use_the_first_column():
    """With wrap_x the last r − 1 pixel columns interpolate towards voxel column 0; clamped, they
    stay on the last column. A volume that is zero except at column 0 shows the difference."""
    from fastsweep.kernels import resample as K

    B, D, H, W, r = 1, 4, 4, 16, 4
    vol = torch.zeros(B, 1, D // r, H // r, W // r, device=device())
    vol[..., 0] = 1.0
    idx = torch.zeros(B, H, W, device=device())
    wrapped = K.resample_forward([vol], idx, None, True)[0, 0]
    clamped = K.resample_forward([vol], idx, None, False)[0, 0]
    x = torch.arange(W, dtype=torch.float32, device=device())
    expect = torch.where(x < r, 1 - x / r, torch.where(x > W - r, (x - (W - r)) / r, torch.zeros_like(x)))
    assert torch.allclose(wrapped, expect.expand(H, W), atol=1e-6)
    assert torch.allclose(clamped, torch.where(x < r, 1 - x / r, torch.zeros_like(x)).expand(H, W), atol=1e-6)


def count_launches(monkeypatch):
    """{kernel: launches} of the three tuned kernels, counted as they are called."""
    from fastsweep.kernels import resample as K

    counts = {"fwd": 0, "bwd": 0, "ig": 0}
    for name in counts:
        tuned = getattr(K, f"_{name}")

        def launch(*a, _name=name, _real=tuned._launch, **k):
            counts[_name] += 1
            return _real(*a, **k)

        monkeypatch.setattr(tuned, "_launch", launch)
    return counts


# Interpreter tiles for the one-launch tests: at the default small tiles a 32×32 panorama is
# hundreds of interpreted programs per level (minutes); these keep it to seconds.
_BIG_TILES = ({"BLOCK_P": 256, "BLOCK_C": 4}, {"BLOCK_PIX": 64, "BLOCK_C": 4, "BLOCK_D": 16, "BLOCK_Z": 32},
              {"BLOCK_P": 256, "BLOCK_C": 4})


@requires_triton
@pytest.mark.slow
@pytest.mark.parametrize("levels,size", [
    # the network's five encoder levels (2C, 4C, 4C, 4C, 8C at 1/2 ... 1/32), D = 32: the last is
    # one voxel column (W_i = 1) and one depth
    (((1, 2), (2, 4), (1, 8), (2, 16), (3, 32)), (32, 32, 32)),
    # eight: MAX_LEVELS, on a small panorama
    (((1, 1), (2, 2), (1, 4), (2, 1), (1, 2), (2, 4), (1, 1), (3, 2)), (8, 4, 8)),
], ids=["5 levels to r=32", "8 levels"])
def test_triton_five_and_eight_levels_in_one_launch(levels, size, monkeypatch, nan_scratch):
    """Up to MAX_LEVELS = 8 levels go in one launch of each kernel (forward, volume gradients,
    per-pixel index gradient) and match the reference; the five levels reach r = 32."""
    from fastsweep.kernels import resample as K

    assert len(levels) <= K.MAX_LEVELS == 8
    D, H, W = size
    vols = make_volumes(1, D, H, W, levels=levels, seed=25)
    idx = smooth_index(1, H, W, D, seed=26).float().to(device())
    counts = count_launches(monkeypatch)
    fwd, bwd, ig = _BIG_TILES
    with K._fwd.forcing(fwd), K._bwd.forcing(bwd), K._ig.forcing(ig):
        check_forward(vols, idx, True)
        assert counts == {"fwd": 1, "bwd": 0, "ig": 0}
        check_backward(vols, idx, True, "separate")
        assert counts == {"fwd": 1, "bwd": 1, "ig": 1}


@requires_triton
def test_triton_more_levels_than_one_launch_takes(monkeypatch, nan_scratch):
    """Nine levels: two launches of at most MAX_LEVELS, one output; gradients through both
    index-gradient paths (the second launch accumulates)."""
    from fastsweep.kernels import resample as K

    levels = ((1, 1), (2, 2), (1, 4), (2, 1), (1, 2), (2, 4), (1, 1), (2, 2), (1, 4))
    assert len(levels) > K.MAX_LEVELS
    B, D, H, W = 1, 8, 4, 8
    vols = make_volumes(B, D, H, W, levels=levels, seed=9)
    idx = random_index(B, H, W, D, seed=10).float().to(device())
    counts = count_launches(monkeypatch)
    check_forward(vols, idx, True)
    assert counts["fwd"] == 2
    check_backward(vols, idx, True, "fused")
    check_backward(vols, idx, True, "separate")


@requires_triton
@pytest.mark.parametrize("mode", ["fused", "separate"])
def test_triton_one_column_level_with_wrap(mode, nan_scratch):
    """Issue 16, item 4: a level one voxel column wide (W_i = 1) with wrap_x is its own left
    neighbour; the volume-gradient kernel counted each pixel twice there (every gradient 2×,
    and the fused index gradient with it). Beside it a level of two columns, and the clamped case."""
    from fastsweep.kernels import resample as K

    B, D, H, W = 1, 8, 8, 4
    vols = make_volumes(B, D, H, W, levels=((2, 4), (3, 2)), seed=27)
    assert vols[0].shape[-1] == 1 and vols[1].shape[-1] == 2
    idx = smooth_index(B, H, W, D, seed=28).float().to(device())
    for wrap_x in (True, False):
        check_forward(vols, idx, wrap_x)
        g_vols, _ = check_backward(vols, idx, wrap_x, mode)
        # every pixel's weights on a level sum to 1: the gradients of a level sum to the incoming one's
        g = torch.randn(B, 5, H, W, generator=torch.Generator().manual_seed(1)).to(device())
        assert torch.allclose(g_vols[0].sum((2, 3, 4)).cpu(), g[:, :2].sum((2, 3)).cpu(), atol=1e-4)


@requires_triton
def test_triton_every_candidate_tile(nan_scratch):
    """Each GPU candidate tile (forced through the tuner) on one small problem: the tile sizes
    change which masks, chunks and tails are exercised."""
    from fastsweep.kernels import resample as K

    B, D, H, W = 1, 8, 4, 16
    vols = make_volumes(B, D, H, W, levels=((3, 2), (2, 4)), seed=11)
    idx = random_index(B, H, W, D, seed=12).float().to(device())
    for cfg in K._FWD_TILES:
        with K._fwd.forcing(cfg):
            check_forward(vols, idx, True)
    for cfg in K._BWD_TILES:
        with K._bwd.forcing(cfg):
            check_backward(vols, idx, True, "fused")
    for cfg in K._IG_TILES:
        with K._ig.forcing(cfg):
            check_backward(vols, idx, True, "separate")


@requires_triton
def test_triton_nan_index(nan_scratch):
    """A NaN index gives NaN at that pixel (every channel) and nowhere else; its index gradient
    is 0 like the reference's, and the volume gradients agree wherever the reference is finite."""
    from fastsweep.kernels import resample as K

    B, D, H, W = 1, 8, 4, 8
    vols = make_volumes(B, D, H, W, levels=((2, 1), (2, 2)), seed=13)
    idx = random_index(B, H, W, D, seed=14).float().to(device())
    idx[0, 1, 3] = math.nan
    out = K.resample_forward(vols, idx, None, True)
    ref = fs.reference.resample(vols, idx)
    assert torch.equal(torch.isnan(out), torch.isnan(ref)) and torch.isnan(out[0, :, 1, 3]).all()
    assert torch.allclose(out.nan_to_num(), ref.nan_to_num(), atol=1e-6)
    g = torch.randn_like(out)
    for mode in ("fused", "separate"):
        g_vols, g_idx = K.resample_backward(g, vols, idx, None, True, index_grad_mode=mode)
        r_vols, r_idx = fs.reference.resample_backward(g, vols, idx, [1, 2], True)
        assert torch.allclose(g_idx, r_idx, atol=1e-5) and g_idx[0, 1, 3] == 0
        for a, r in zip(g_vols, r_vols):
            fin = torch.isfinite(r)
            assert torch.isnan(a).any() and torch.allclose(a[fin], r[fin], atol=1e-6)


@requires_triton
def test_triton_detached_index_and_levels_skip_their_work(monkeypatch, nan_scratch):
    """index_grad=False skips the index gradient (no index-gradient kernel, None); a level with
    volume_grads False gets None; the others are the same bits as with everything on."""
    from fastsweep.kernels import resample as K

    B, D, H, W = 1, 8, 4, 8
    vols = make_volumes(B, D, H, W, levels=((2, 1), (3, 2)), seed=15)
    idx = random_index(B, H, W, D, seed=16).float().to(device())
    g = torch.randn(B, 5, H, W, device=device())
    full_v, full_i = K.resample_backward(g, vols, idx, None, True, index_grad_mode="separate")
    calls = []
    real = K._launch_index_grad
    monkeypatch.setattr(K, "_launch_index_grad", lambda *a, **k: calls.append(a) or real(*a, **k))
    for mode in ("fused", "separate"):
        g_vols, g_idx = K.resample_backward(g, vols, idx, None, True, index_grad=False, index_grad_mode=mode)
        assert g_idx is None and not calls
        assert all(torch.equal(a, b) for a, b in zip(g_vols, full_v))
    g_vols, g_idx = K.resample_backward(g, vols, idx, None, True, volume_grads=[False, True], index_grad_mode="fused")
    assert g_vols[0] is None and torch.equal(g_vols[1], full_v[1])
    assert len(calls) == 1  # level 0's share of the index gradient came from the per-pixel kernel
    assert torch.allclose(g_idx, full_i, atol=1e-6)


@requires_triton
def test_triton_deterministic_mode_is_bitwise_reproducible(monkeypatch):
    """Under torch.use_deterministic_algorithms(True) the index gradient takes the per-pixel
    kernel (no atomics) and two runs give identical bits; torch.empty's NaN fill is skipped for
    buffers the kernels write in full, and the result is unchanged by it."""
    from fastsweep.kernels import resample as K

    B, D, H, W = 1, 8, 4, 8
    vols = make_volumes(B, D, H, W, levels=((2, 1), (3, 2)), seed=17)
    idx = random_index(B, H, W, D, seed=18).float().to(device())
    g = torch.randn(B, 5, H, W, device=device())
    modes = []
    real = K._launch_index_grad
    monkeypatch.setattr(K, "_launch_index_grad", lambda *a, **k: modes.append("separate") or real(*a, **k))
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        runs = [K.resample_backward(g, vols, idx, None, True) for _ in range(2)]
        out = [K.resample_forward(vols, idx, None, True) for _ in range(2)]
        import torch.utils.deterministic as det

        assert det.fill_uninitialized_memory  # restored after each allocation
    finally:
        torch.use_deterministic_algorithms(prev)
    assert modes == ["separate", "separate"]
    (v1, i1), (v2, i2) = runs
    assert all(torch.equal(a, b) for a, b in zip(v1, v2)) and torch.equal(i1, i2)
    assert torch.equal(out[0], out[1])
    ref_v, ref_i = K.resample_backward(g, vols, idx, None, True, index_grad_mode="separate")
    assert all(torch.equal(a, b) for a, b in zip(v1, ref_v)) and torch.equal(i1, ref_i)


@requires_triton
def test_backend_switch_and_eager_path_equal_the_registered_op(monkeypatch):
    """FASTSWEEP_BACKEND=triton sends CPU tensors through the kernels, forward and backward;
    the thin eager path and the registered op give the same bits, detached index included."""
    import fastsweep.kernels.resample as K

    calls = []
    fwd, bwd = K.resample_forward, K.resample_backward
    monkeypatch.setattr(K, "resample_forward", lambda *a, **k: calls.append("fwd") or fwd(*a, **k))
    monkeypatch.setattr(K, "resample_backward", lambda *a, **k: calls.append("bwd") or bwd(*a, **k))
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    B, D, H, W = 1, 8, 4, 8
    base = make_volumes(B, D, H, W, levels=((2, 1), (3, 2)), seed=19)
    idx0 = random_index(B, H, W, D, seed=20).float().to(device())
    g = torch.randn(B, 5, H, W, device=device())
    results = []
    for call in (lambda v, i: fs.resample(v, i), lambda v, i: torch.ops.fastsweep.resample(v, i, [1, 2], True)):
        for detach in (False, True):
            vols = [v.clone().requires_grad_() for v in base]
            idx = idx0.clone().requires_grad_(not detach)
            out = call(vols, idx)
            grads = torch.autograd.grad(out, vols + ([] if detach else [idx]), g)
            results.append((out, *grads))
    assert calls == ["fwd", "bwd"] * 4
    for a, b in zip(results[0], results[2]):
        assert torch.equal(a, b)
    for a, b in zip(results[1], results[3]):
        assert torch.equal(a, b)
    monkeypatch.setenv("FASTSWEEP_BACKEND", "reference")
    vols = [v.clone().requires_grad_() for v in base]
    idx = idx0.clone().requires_grad_()
    out = fs.resample(vols, idx)
    for a, b in zip((out, *torch.autograd.grad(out, vols + [idx], g)), results[0]):
        assert torch.allclose(a, b, atol=1e-5)
    assert calls == ["fwd", "bwd"] * 4


@requires_triton
def test_triton_opcheck_both_ops(monkeypatch):
    """The registered forward and backward ops on the Triton kernels: schema, fake kernels
    (shapes and strides of every output), autograd registration, AOT dispatch."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    vols = [torch.randn(1, 2, 6, 4, 8, device=device(), requires_grad=True),
            torch.randn(1, 3, 3, 2, 4, device=device()).contiguous(memory_format=torch.channels_last_3d)]
    vols[1].requires_grad_()
    idx = (torch.rand(1, 4, 8, device=device()) * 5).requires_grad_()
    torch.library.opcheck(torch.ops.fastsweep.resample.default, (vols, idx, [1, 2], True))
    g = torch.randn(1, 5, 4, 8, device=device())
    torch.library.opcheck(torch.ops.fastsweep.resample_backward.default,
                          (g, [v.detach() for v in vols], idx.detach(), [1, 2], False, [True, False], True))


@requires_triton
def test_triton_compile_fullgraph(monkeypatch):
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    B, D, H, W = 1, 8, 4, 8
    base = make_volumes(B, D, H, W, levels=((2, 1), (3, 2)), seed=21)
    idx0 = random_index(B, H, W, D, seed=22).float().to(device())

    def f(a, b, i):
        return fs.resample([a, b], i).square().sum()

    compiled = torch.compile(f, fullgraph=True)
    leaves = [t.clone().requires_grad_() for t in (*base, idx0)]
    l1 = compiled(*leaves)
    g1 = torch.autograd.grad(l1, leaves)
    leaves2 = [t.clone().requires_grad_() for t in (*base, idx0)]
    l2 = f(*leaves2)
    g2 = torch.autograd.grad(l2, leaves2)
    assert torch.allclose(l1, l2, rtol=1e-6)
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, atol=1e-5)


def test_double_backward_is_an_error_naming_the_op():
    vols = [torch.randn(1, 2, 4, 4, 8, dtype=torch.float64, requires_grad=True)]
    idx = (torch.rand(1, 4, 8, dtype=torch.float64) * 3).requires_grad_()
    for call in (lambda: fs.resample(vols, idx), lambda: torch.ops.fastsweep.resample(vols, idx, [1], True)):
        (g,) = torch.autograd.grad(call().square().sum(), vols[0], create_graph=True)
        with pytest.raises(RuntimeError, match="fastsweep::resample: double backward"):
            torch.autograd.grad(g.sum(), idx)


def test_tracing_sees_the_registered_op():
    from torch.fx.experimental.proxy_tensor import make_fx

    gm = make_fx(lambda v, i: fs.resample([v], i))(torch.randn(1, 2, 4, 2, 4), torch.rand(1, 4, 8))
    assert "fastsweep.resample" in gm.code


def test_module_is_the_function():
    vols = [torch.randn(1, 2, 4, 4, 8), torch.randn(1, 3, 2, 2, 4)]
    idx = torch.rand(1, 4, 8) * 7
    m = fnn.SweptFeatureResampler(wrap_x=False, reductions=[1, 2])
    assert torch.equal(m(vols, idx), fs.resample(vols, idx, wrap_x=False))
    assert "wrap_x=False" in repr(m)


def test_bad_inputs_kernel():
    idx = torch.rand(1, 8, 16)
    with pytest.raises(ValueError, match=r"volumes\[0\]: expected spatial size .* one integer r"):
        checks.resample_args([torch.randn(1, 1, 4, 4, 4)], idx)  # r = 2 in rows, 4 in columns
    with pytest.raises(ValueError, match=r"volumes\[0\]: expected spatial size .* one integer r"):
        checks.resample_args([torch.randn(1, 1, 4, 3, 5)], idx)  # 8/3: no integer r
    with pytest.raises(ValueError, match=r"volumes\[0\]: expected at least one depth"):
        checks.resample_args([torch.randn(1, 1, 0, 4, 8)], idx)
    with pytest.raises(ValueError, match=r"volumes\[1\]: expected dtype torch.float32"):
        checks.resample_args([torch.randn(1, 1, 4, 4, 8), torch.randn(1, 1, 4, 4, 8).half()], idx)
    with pytest.raises(TypeError, match=r"volumes\[0\]: expected a floating tensor"):
        checks.resample_args([torch.zeros(1, 1, 4, 4, 8, dtype=torch.int32)], idx)


@requires_triton
def test_bad_inputs_launchers():
    from fastsweep.kernels import resample as K

    vol = torch.randn(1, 1, 2, 1, 1, device=device())
    idx = torch.rand(1, 64, 64, device=device())
    with pytest.raises(ValueError, match=r"volumes\[0\]: the Triton kernel takes reductions up to 32"):
        K.resample_forward([vol], idx, None)
    vol = torch.randn(1, 2, 4, 4, 8, device=device())
    idx = torch.rand(1, 4, 8, device=device())
    with pytest.raises(ValueError, match=r"grad: expected shape \(1, 2, 4, 8\)"):
        K.resample_backward(torch.randn(1, 3, 4, 8, device=device()), [vol], idx, None)
    with pytest.raises(ValueError, match="index_grad_mode"):
        K.resample_backward(torch.randn(1, 2, 4, 8, device=device()), [vol], idx, None, index_grad_mode="fast")
    with pytest.raises(TypeError, match="the Triton kernel takes float16/bfloat16/float32"):
        K.resample_forward([vol.double()], idx.double(), None)
