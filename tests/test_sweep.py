"""fs.sweep (SPEC §2.1): the reference against its peers, the Triton kernels (under the
interpreter) against the reference in both modes, the registered ops, the module.

Interpreter shapes are tiny on purpose (every program runs in Python): the kernel tiles are
forced small there (kernels/sweep.py) so that these shapes still cross pixel-tile, sphere-chunk,
batch-block and channel-block edges.
"""

import math
import sys

import cv2
import pytest
import torch
import torch.nn.functional as F

import fastsweep as fs
import fastsweep.nn  # noqa: F401
import fastsweep.ops.sweep  # noqa: F401
import fastsweep.reference.sweep  # noqa: F401
from conftest import requires_triton, sample_config, tolerance_check
from fastsweep import synthetic

# the modules (fastsweep.reference.sweep and fastsweep.ops.sweep are also the names of functions)
ref_mod = sys.modules["fastsweep.reference.sweep"]
ops_mod = sys.modules["fastsweep.ops.sweep"]


def grid_sample_peer(features, grid):
    """SPEC §2.1 through F.grid_sample on normalised coordinates (zeros, align_corners=True)."""
    B, K, C, h, w = features.shape
    grid = grid.expand(B, *grid.shape[1:]) if grid.ndim == 6 else grid.expand(B, *grid.shape)
    D, H, W = grid.shape[2:5]
    out = []
    for k in range(K):
        g = grid[:, k].reshape(B, D * H, W, 2)
        gn = torch.stack([2 * g[..., 0] / (w - 1) - 1, 2 * g[..., 1] / (h - 1) - 1], -1)
        # grid_sample has no answer for NaN/inf: any point far outside reads zero, as in SPEC
        gn = torch.where(torch.isfinite(gn).all(-1, keepdim=True) & (gn.abs() < 1e6).all(-1, keepdim=True),
                         gn, torch.full_like(gn, -10.0))
        s = F.grid_sample(features[:, k].double(), gn.double(), mode="bilinear", padding_mode="zeros",
                          align_corners=True)
        out.append(s.reshape(B, C, D, H, W))
    return torch.cat(out, 1)


def random_grid(K, D, H, W, h, w, batch=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    shape = (K, D, H, W) if batch is None else (batch, K, D, H, W)
    u = torch.rand(shape, generator=g, dtype=torch.float64) * (w + 3) - 2  # on and past the border
    v = torch.rand(shape, generator=g, dtype=torch.float64) * (h + 3) - 2
    grid = torch.stack([u, v], -1)
    flat = grid.view(-1, 2)
    flat[::7] = math.nan
    flat[1::11, 0] = 0.0  # exactly on the border
    flat[2::13, 1] = h - 1.0
    flat[3::17, 0] = 1e30
    flat[4::19, 1] = -math.inf
    return grid


def border_grid(h, w):
    """(1, 1, 12, 12, 2): every pairing of coordinates on, just inside and just past the
    border, at the centre, and non-finite."""
    def values(n):
        return [-1.5, -1.0, -1e-4, 0.0, 0.5, n - 1.5, n - 1 - 1e-4, n - 1.0, n - 1 + 1e-4, n - 0.5, math.nan,
                math.inf]
    u = torch.tensor(values(w), dtype=torch.float64)
    v = torch.tensor(values(h), dtype=torch.float64)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], -1)[None, None]


def nan_equal(a, b):
    return torch.equal(torch.isnan(a), torch.isnan(b)) and torch.equal(a.nan_to_num(), b.nan_to_num())


# ---- the reference -----------------------------------------------------------------------------


@pytest.mark.parametrize("batched_grid", [False, True])
def test_reference_equals_grid_sample(batched_grid):
    B, K, C, h, w = 2, 3, 5, 7, 9
    feats = torch.randn(B, K, C, h, w, dtype=torch.float64)
    grid = random_grid(K, 4, 3, 6, h, w, batch=B if batched_grid else None)
    out = fs.reference.sweep(feats, grid)
    assert out.shape == (B, K * C, 4, 3, 6)
    assert torch.allclose(out, grid_sample_peer(feats, grid), atol=1e-12)
    edge = border_grid(h, w)
    assert torch.allclose(fs.reference.sweep(feats[:, :1], edge), grid_sample_peer(feats[:, :1], edge), atol=1e-12)


def test_reference_list_features_and_dtypes():
    feats = [torch.randn(1, 2, 5, 6) for _ in range(4)]
    grid = random_grid(4, 3, 2, 5, 5, 6).float()
    a = fs.reference.sweep(feats, grid)
    b = fs.reference.sweep(torch.stack(feats, 1), grid)
    assert torch.equal(a, b) and a.dtype == torch.float32
    half = fs.reference.sweep([f.half() for f in feats], grid)
    assert half.dtype == torch.float16
    # float16 rounds each tap's input and the sum once: per element at most eps16·(Σ w·|f| + |S|)
    taps = fs.reference.sweep([f.abs() for f in feats], grid)
    assert bool(((half.float() - a).abs() <= 2.0 ** -10 * (taps + a.abs())).all())
    assert fs.reference.sweep(feats, grid, out_dtype=torch.bfloat16).dtype == torch.bfloat16


def test_reference_outside_taps_add_exact_zeros():
    # an inf beside the map's edge must not leak into samples whose taps there are outside
    feats = torch.zeros(1, 1, 1, 3, 4, dtype=torch.float64)
    feats[..., 1, 3] = math.inf  # the last column; u = 4 clamps onto it
    grid = torch.tensor([[[[[3.0, 1.0], [4.0, 1.0], [3.5, 1.0]]]]], dtype=torch.float64)
    out = fs.reference.sweep(feats, grid)[0, 0, 0, 0]
    assert out.tolist() == [math.inf, 0.0, math.inf]
    # and backward: an inf gradient at a sample whose taps all lie outside scatters nothing onto
    # the edge pixels its taps clamp to (finite maps skip the mask: weight 0 zeroes them exactly)
    from fastsweep.reference.sweep import sweep_backward
    grid = torch.tensor([[[[[4.5, 1.0], [3.0, 1.0]]]]], dtype=torch.float64)
    g = torch.tensor([math.inf, 2.0], dtype=torch.float64).view(1, 1, 1, 1, 2)
    dF = sweep_backward(g, grid, 3, 4)[0, 0, 0]
    assert dF[1, 3] == 2.0 and int(torch.isfinite(dF).sum()) == 12 and float(dF.abs().sum()) == 2.0


def test_size_one_maps():
    # w = 1: only u = 0 has a tap (grid_sample's normalisation divides by w − 1 = 0 here)
    feats = torch.randn(1, 1, 2, 4, 1, dtype=torch.float64)
    grid = torch.tensor([[[[[0.0, 1.5], [0.5, 1.0], [-0.5, 2.0]]]]], dtype=torch.float64)
    out = fs.reference.sweep(feats, grid)[0, :, 0, 0]
    f = feats[0, 0, :, :, 0]
    assert torch.allclose(out[:, 0], 0.5 * (f[:, 1] + f[:, 2]))
    assert torch.allclose(out[:, 1], 0.5 * f[:, 1])
    assert torch.allclose(out[:, 2], 0.5 * f[:, 2])


def test_gradcheck_explicit_backward_and_double_backward():
    B, K, C, h, w = 1, 2, 2, 4, 5
    feats = torch.randn(B, K, C, h, w, dtype=torch.float64, requires_grad=True)
    grid = random_grid(K, 2, 2, 3, h, w, seed=3)
    assert torch.autograd.gradcheck(lambda f: fs.reference.sweep(f, grid), (feats,))
    assert torch.autograd.gradcheck(lambda f: fs.sweep(f, grid), (feats,))
    # sweep is linear: the second derivative exists (the sweep again), through both call paths
    assert torch.autograd.gradgradcheck(lambda f: fs.sweep(f, grid), (feats,))
    assert torch.autograd.gradgradcheck(lambda f: torch.ops.fastsweep.sweep(f, grid[None], torch.float64),
                                        (feats,))
    g = torch.randn(B, K * C, 2, 2, 3, dtype=torch.float64)
    (auto,) = torch.autograd.grad(fs.reference.sweep(feats, grid), feats, g)
    explicit = fs.reference.sweep_backward(g, grid[None], h, w)
    assert torch.allclose(auto, explicit, atol=1e-12)


# ---- the Triton kernels against the reference (interpreter) ------------------------------------


def _features(B, K, C, h, w, dtype, channels_last=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(B * K, C, h, w, generator=g)
    if channels_last:  # what a channels_last CNN over B·K images gives, reshaped
        f = f.to(memory_format=torch.channels_last)
    return f.view(B, K, C, h, w).to(dtype)


def _check_forward_backward(feats, grid, out_dtype=None, seed=1):
    """Kernel forward and both backward paths against the reference (tolerance rule)."""
    from fastsweep.kernels import sweep as k

    grid6 = grid if grid.ndim == 6 else grid[None]
    h, w = feats.shape[-2:]
    out = k.sweep_forward(feats, grid, out_dtype)
    odt = out_dtype or feats.dtype
    assert out.dtype == odt and out.is_contiguous()
    tolerance_check("S", out, ref_mod.sweep_forward(feats, grid6, odt),
                    ref_mod.sweep_forward(feats.double(), grid6.double()))
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed)).to(odt)
    ref = ref_mod.sweep_backward(g, grid6, h, w, feats.dtype)
    ref64 = ref_mod.sweep_backward(g.double(), grid6.double(), h, w)
    scale = ref_mod.sweep_backward(g.double().abs(), grid6.double(), h, w)  # Σ|terms|: the sum's condition
    cl = feats.shape[2] > 1 and feats.stride(2) == 1
    for path in ("atomic", "gather"):
        dF = k.sweep_backward(g, grid, h, w, feats.dtype, channels_last=cl, path=path)
        assert dF.dtype == feats.dtype and dF.shape == feats.shape and (dF.stride(2) == 1) == cl
        tolerance_check(f"dF ({path})", dF, ref, ref64, scale=scale)


CASES = {
    # name: (B, K, C, h, w, N, H, W, features dtype, out_dtype, channels_last, per-batch grid, grid dtype)
    "base": (2, 2, 3, 6, 7, 3, 3, 5, torch.float32, None, False, False, torch.float32),
    "per_batch_grid_f64": (2, 2, 3, 6, 7, 3, 3, 5, torch.float32, None, False, True, torch.float64),
    "k1_c1": (1, 1, 1, 5, 6, 3, 3, 5, torch.float32, None, False, False, torch.float32),
    "channels_last_odd_c": (1, 2, 5, 6, 7, 2, 3, 5, torch.float32, None, True, False, torch.float32),
    "float16": (2, 1, 3, 6, 7, 3, 3, 5, torch.float16, None, False, False, torch.float32),
    "bfloat16_channels_last": (1, 2, 3, 6, 7, 2, 3, 5, torch.bfloat16, None, True, False, torch.float32),
    "bf16_volume_of_f32": (2, 1, 3, 6, 7, 3, 3, 5, torch.float32, torch.bfloat16, False, False, torch.float32),
    "f32_volume_of_f16": (1, 2, 3, 6, 7, 2, 3, 5, torch.float16, torch.float32, False, True, torch.float16),
}


@requires_triton
@pytest.mark.parametrize("case", list(CASES))
def test_kernels_match_reference(case, nan_scratch):
    B, K, C, h, w, N, H, W, dtype, out_dtype, cl, per_batch, gdtype = CASES[case]
    feats = _features(B, K, C, h, w, dtype, cl)
    grid = random_grid(K, N, H, W, h, w, batch=B if per_batch else None, seed=len(case)).to(gdtype)
    _check_forward_backward(feats, grid, out_dtype)


@requires_triton
def test_kernels_on_and_past_the_border(nan_scratch):
    h, w = 4, 5
    feats = _features(1, 1, 3, h, w, torch.float32)
    _check_forward_backward(feats, border_grid(h, w).float())


@requires_triton
def test_forward_loop_orders_agree():
    """Spheres outside or inside the (batch, channel) blocks (C_OUTER, a tuner choice): the same
    sums in the same order, so the same bits, in both modes."""
    from fastsweep.kernels import sweep as k

    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(2, rig.min_depth)
    cams, q64, rays = ops_mod.rig_tensors(rig, q, (2, 9), 2, 45.0, "cpu")
    feats = _features(2, 4, 3, 19, 20, torch.float32)
    tile = dict(k._fwd.interpret_config)
    outs = []
    for c_outer in (False, True):
        with k._fwd.forcing({**tile, "C_OUTER": c_outer}):
            outs.append((k.sweep_forward(feats, random_grid(4, 2, 2, 9, 19, 20, batch=2).float()),
                         k.sweep_rig_forward(feats, cams, q64, rays)))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])


@requires_triton
def test_grid_expanded_over_the_batch_is_read_once():
    from fastsweep.kernels import sweep as k

    feats = _features(3, 1, 2, 5, 6, torch.float32)
    grid = random_grid(1, 2, 2, 3, 5, 6).float()
    out = k.sweep_forward(feats, grid[None].expand(3, -1, -1, -1, -1, -1))
    assert torch.equal(out, k.sweep_forward(feats, grid))


# ---- determinism -------------------------------------------------------------------------------


@requires_triton
def test_deterministic_mode_takes_the_gather_and_repeats_bits(monkeypatch):
    from fastsweep.kernels import sweep as k

    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    calls, builds = [], []
    real, real_build = k._gather_backward, k._build_inverse_map
    monkeypatch.setattr(k, "_gather_backward", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(k, "_build_inverse_map", lambda *a: builds.append(1) or real_build(*a))
    feats = _features(2, 2, 3, 6, 7, torch.float32).requires_grad_()
    grid = random_grid(2, 3, 3, 5, 6, 7).float()
    g = torch.randn(2, 6, 3, 3, 5)

    def grad():
        (d,) = torch.autograd.grad(fs.sweep(feats, grid), feats, g)
        return d

    fast = grad()
    assert not calls  # outside deterministic mode: the atomic path
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        k.clear_inverse_maps()
        first = grad()  # builds the inverse map
        second = grad()  # reuses it
    finally:
        torch.use_deterministic_algorithms(prev)
    assert len(calls) == 2
    assert len(builds) == 1  # the op sees a fresh (1, K, ...) view of the grid each call: found again
    assert torch.equal(first, second)
    assert torch.allclose(first, fast, atol=1e-5)


@requires_triton
def test_inverse_map_is_cached_per_grid_and_rebuilt_after_in_place_change():
    from fastsweep.kernels import sweep as k

    k.clear_inverse_maps()
    h, w = 5, 6
    grid = random_grid(1, 2, 2, 3, h, w).float()
    s = k.grid_sampling(grid, 1, 1)
    a = k.inverse_map(s, h, w)
    assert k.inverse_map(s, h, w)[1] is a[1]
    assert k.inverse_map(k.grid_sampling(grid.clone(), 1, 1), h, w)[1] is a[1]  # keyed by content
    # every tap inside the map appears once, under the feature pixel it reads
    taps = ref_mod.bilinear_taps(grid.reshape(-1, 2), h, w)
    rowptr, ent, ok = a
    assert ok.tolist() == [1]
    assert int(rowptr[-1]) == sum(int(t[2].sum()) for t in taps) == ent.numel()
    for j in range(h * w):
        for e in ent[rowptr[j]:rowptr[j + 1]].tolist():
            idx, _, inside = taps[e % 4]
            assert bool(inside[e // 4]) and int(idx[e // 4]) == j
    grid.mul_(0.5)
    assert k.inverse_map(k.grid_sampling(grid, 1, 1), h, w)[1] is not a[1]
    k.clear_inverse_maps()
    rows = k.inverse_map(k.grid_sampling(grid, 1, 1), h, w)[0]
    del grid, s, a
    assert not k._MAPS  # the map goes with the last grid that used it
    assert rows.numel() == h * w + 1


@requires_triton
def test_fingerprint_sees_any_change():
    from fastsweep.kernels import sweep as k

    x = torch.randn(3, 1000, 2)
    base = k.fingerprint([x]).tolist()
    one = x.clone()
    one.view(-1)[1234] = torch.nextafter(one.view(-1)[1234], torch.tensor(math.inf))  # one ulp of one word
    swapped = x.clone()
    swapped.view(-1)[[0, 1]] = x.view(-1)[[1, 0]]  # two words exchanged
    for y in (one, swapped, x.flip(1)):
        assert k.fingerprint([y]).tolist() != base
    assert k.fingerprint([x.clone()]).tolist() == base
    assert k.fingerprint([x.double(), x.half()]).shape == (4,)
    q = torch.arange(4, dtype=torch.float64)
    for view in (q[1::2][:1], q[1::2], q[:0:2]):  # strided, one element, empty
        assert k.fingerprint([view]).tolist() == k.fingerprint([view.contiguous().clone()]).tolist()
    assert k.fingerprint([q[1::2][:1]]).tolist() != k.fingerprint([q[:1]]).tolist()


@requires_triton
def test_captured_backward_poisons_a_stale_map(monkeypatch):
    """Under CUDA-graph capture (simulated: no host sync allowed) the map last found for the same
    tensors is used, checked on the device: the same grid gives the same bits, a rewritten one NaN."""
    from fastsweep.kernels import sweep as k

    h, w = 6, 7
    grid = random_grid(2, 3, 3, 5, h, w).float()
    g = torch.randn(1, 6, 3, 3, 5)
    k.clear_inverse_maps()
    eager = k.sweep_backward(g, grid, h, w, torch.float32, path="gather")
    monkeypatch.setattr(k, "_capturing", lambda: True)
    assert torch.equal(k.sweep_backward(g, grid, h, w, torch.float32, path="gather"), eager)
    grid.data.copy_(random_grid(2, 3, 3, 5, h, w, seed=9))
    assert k.sweep_backward(g, grid, h, w, torch.float32, path="gather").isnan().all()
    with pytest.raises(RuntimeError, match="run it once before capturing"):
        k.sweep_backward(g, grid.clone(), h, w, torch.float32, path="gather")


@requires_triton
@pytest.mark.parametrize("how", ["data_copy", "from_numpy"])
def test_deterministic_backward_sees_a_grid_rewritten_without_a_version_bump(how, monkeypatch):
    """Issue 16.5: the grid's memory rewritten where its version counter does not see it
    (``grid.data.copy_``, a reused ``torch.from_numpy`` buffer): the map of the old grid must not
    be used (dF of the old grid would come back while the forward uses the new one)."""
    import numpy as np

    from fastsweep.kernels import sweep as k

    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    h, w = 6, 7
    feats = _features(1, 2, 3, h, w, torch.float32).requires_grad_()
    old, new = (random_grid(2, 3, 3, 5, h, w, seed=s).float() for s in (1, 2))
    if how == "from_numpy":
        buf = old.numpy().copy()
        grid = torch.from_numpy(buf)
    else:
        grid = old.clone()
    g = torch.randn(1, 6, 3, 3, 5, generator=torch.Generator().manual_seed(3))
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        k.clear_inverse_maps()
        torch.autograd.grad(fs.sweep(feats, grid), feats, g)  # builds and caches the old grid's map
        version = grid._version
        if how == "from_numpy":
            np.copyto(buf, new.numpy())
        else:
            grid.data.copy_(new)
        assert grid._version == version  # the rewrite is invisible to the version counter
        S = fs.sweep(feats, grid)
        (dF,) = torch.autograd.grad(S, feats, g)
    finally:
        torch.use_deterministic_algorithms(prev)
    assert torch.equal(S, fs.sweep(feats.detach(), new))  # the forward reads the new grid...
    ref = ref_mod.sweep_backward(g, new[None], h, w)  # ...and so must the backward
    tolerance_check("dF", dF, ref, ref_mod.sweep_backward(g.double(), new[None].double(), h, w),
                    scale=ref_mod.sweep_backward(g.double().abs(), new[None].double(), h, w))


@requires_triton
def test_deterministic_backward_sees_a_rig_rewritten_without_a_version_bump(monkeypatch):
    from fastsweep.kernels import sweep as k

    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(2, rig.min_depth)
    cams, q64, rays = (t.clone() for t in ops_mod.rig_tensors(rig, q, (2, 6), 2, 45.0, "cpu"))
    turned = fs.Rig(rig.cameras, torch.roll(rig.poses, 1, 0), rig.min_depth)  # each camera at another's pose
    feats = _features(1, 4, 2, 19, 20, torch.float32).requires_grad_()
    g = torch.randn(1, 8, 2, 2, 6, generator=torch.Generator().manual_seed(4))
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        k.clear_inverse_maps()
        torch.autograd.grad(ops_mod.sweep_packed(feats, cams, q64, rays), feats, g)
        cams.data.copy_(ref_mod.pack_rig(turned, 2))
        (dF,) = torch.autograd.grad(ops_mod.sweep_packed(feats, cams, q64, rays), feats, g)
    finally:
        torch.use_deterministic_algorithms(prev)
    grid = fs.sweep_grid(turned, q, 2, 6, stride=2)[None]
    tolerance_check("dF", dF, ref_mod.sweep_backward(g, grid, 19, 20),
                    ref_mod.sweep_backward(g.double(), grid.double(), 19, 20),
                    scale=ref_mod.sweep_backward(g.double().abs(), grid.double(), 19, 20))


# ---- zero-size inputs (issue 16.13) ------------------------------------------------------------

ZERO_AXES = {"B": 0, "C": 1, "h": 2, "w": 3, "D": 4, "H": 5, "W": 6}


@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
@pytest.mark.parametrize("mode", ["grid", "rig"])
@pytest.mark.parametrize("axis", list(ZERO_AXES))
def test_zero_size_inputs(axis, mode, backend, monkeypatch):
    """Any axis of size 0: the volume and the feature gradient of the right shapes (empty, or all
    zero where the other axes are not: a 0-pixel map samples nothing), on both paths."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    sizes = [1, 2, 19, 20, 2, 2, 5]  # B, C, h, w, D, H, W
    sizes[ZERO_AXES[axis]] = 0
    B, C, h, w, D, H, W = sizes
    rig = synthetic.default_rig(scale=0.05)
    feats = torch.randn(B, 4, C, h, w, requires_grad=True)
    if mode == "rig":
        if axis in ("H", "W"):  # an equirect grid without a row or a column has no rays: refused by name
            with pytest.raises(ValueError, match=r"^size: expected \(H, W\), two positive integers"):
                fs.sweep(feats, rig=rig, inverse_depths=fs.inverse_depths(D, rig.min_depth), size=(H, W), stride=2)
            return
        # no spheres (issue 24: refused until then, against the empty-input rule): an empty volume
        q = fs.inverse_depths(max(D, 2), rig.min_depth)[:D]
        S = fs.sweep(feats, rig=rig, inverse_depths=q, size=(H, W), stride=2)
    else:
        S = fs.sweep(feats, random_grid(4, D, H, W, max(h, 1), max(w, 1)).float())
    assert S.shape == (B, 4 * C, D, H, W) and not S.isnan().any()
    if h * w == 0:
        assert not S.any()
    g = torch.randn(S.shape)
    (dF,) = torch.autograd.grad(S, feats, g)
    assert dF.shape == feats.shape and dF.dtype == feats.dtype
    if D * H * W == 0:
        assert not dF.any()


def test_no_cameras_is_refused():
    with pytest.raises(ValueError, match=r"features: expected at least one camera"):
        fs.sweep(torch.zeros(1, 0, 2, 5, 6), torch.zeros(0, 2, 2, 3, 2))
    with pytest.raises(ValueError, match=r"features: expected at least one camera"):
        fs.reference.sweep(torch.zeros(1, 0, 2, 5, 6), torch.zeros(0, 2, 2, 3, 2))


# ---- mode (b): the rig projected inside the kernel ---------------------------------------------


def _kb_rig():
    """A Kannala–Brandt pair and an OCam camera in one rig (per-camera model branch)."""
    K = [[95.0, 0.0, 99.5], [0.0, 94.0, 95.5], [0.0, 0.0, 1.0]]
    D = [0.08, -0.02, 0.004, -0.0005]
    kb = fs.KannalaBrandtModel.from_opencv(K, D, (192, 200), max_fov=190.0)
    ocam = synthetic.default_rig(scale=0.25).cameras[0]
    poses = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.3], [0.0, math.pi, 0.0, 0.0, 0.0, -0.3], [0.0, math.pi / 2, 0.0, 0.3, 0.0, 0.0]]
    return fs.Rig([kb, fs.KannalaBrandtModel.from_opencv(K, D, (192, 200), max_fov=190.0), ocam], poses, min_depth=0.5)


def _rig(name):
    return _kb_rig() if name == "kannala_brandt" else fs.Rig.from_omnimvs_config(sample_config(name))


@requires_triton
@pytest.mark.parametrize("feature_pixels", ["centre", "omnimvs"])
@pytest.mark.parametrize("name", ["sunny_single", "itbt_sample", "kannala_brandt"])
def test_in_kernel_projection_equals_sweep_grid(name, feature_pixels):
    """The kernel's float64 projection and its feature-pixel convention (issue 26: OmniMVS's
    u·(w_f − 1)/(w − 1), a negative image coordinate reading zero) against sweep_grid's."""
    from fastsweep.kernels import sweep as k

    rig = _rig(name)
    q = fs.inverse_depths(3, rig.min_depth)
    H, W, stride, phi = 3, 16, 4, 60.0
    cams = ref_mod.pack_rig(rig, stride, feature_pixels)
    assert ref_mod.packed_feature_pixels(cams) == feature_pixels
    rays = fs.equirect_rays(H, W, phi)
    grid = fs.sweep_grid(rig, q, H, W, stride=stride, phi_max_deg=phi, feature_pixels=feature_pixels)
    assert nan_equal(ref_mod.grid_from_packed(cams, q, rays), grid)  # the packed rig is the rig
    got = k.project_rig(cams, q, rays)
    assert torch.equal(torch.isnan(got), torch.isnan(grid))
    assert 0.2 < float(torch.isfinite(grid[..., 0]).float().mean()) < 1.0  # both valid and invalid points
    image = fs.sweep_grid(rig, q, H, W, phi_max_deg=phi, dtype=torch.float64)  # image pixels
    if feature_pixels == "omnimvs":
        w = rig.cameras[0].image_size[1]
        negative = (image < 0).any(-1) & image.isfinite().all(-1)
        assert negative.any() == (name == "kannala_brandt")  # its field of view passes the image's edges
        assert grid[negative].isnan().all()
        far = image[..., 0] > w / 2 + 1  # far columns: OmniMVS's normalisation is off u/s there
        assert ((grid[..., 0] - image[..., 0] / stride).abs()[far].nan_to_num() > 1e-3).any()
    # float64 in the kernel, then rounded: the same float32 values (at most one unit apart where
    # a float64 last bit straddles a float32 rounding boundary)
    ulp = torch.finfo(torch.float32).eps * grid.abs().nan_to_num()
    assert bool(((got - grid).abs().nan_to_num() <= ulp).all())


def omnimvs_grid_sample(features, image_uv, image_sizes):
    """OmniMVS's sweep, restated from its code's formulas (dataset.py buildLookupTable,
    utils/image.py pixelToGrid, module/network.py SphericalSweep): image pixels ``p`` ``(K, N, H,
    W, 2)`` (NaN = outside the FoV, where its rayToPixel gives −1), ``p[p < 0] = −1e5``, normalised
    by the full image ``p/(size − 1)·2 − 1`` and read by ``grid_sample(align_corners=True)`` (zero
    padding) on each camera's stride-2 map ``features (B, K, C, h_f, w_f)``; ``image_sizes``: K
    ``(h, w)``."""
    B, K, C = features.shape[:3]
    N, H, W = image_uv.shape[1:4]
    out = []
    for k in range(K):
        p = image_uv[k].nan_to_num(nan=-1.0)
        p = torch.where(p < 0, torch.full_like(p, -1e5), p)
        size = torch.tensor([image_sizes[k][1], image_sizes[k][0]], dtype=p.dtype)  # (w, h)
        g = (p / (size - 1) * 2 - 1).reshape(1, N * H, W, 2).expand(B, -1, -1, -1)
        s = F.grid_sample(features[:, k], g, mode="bilinear", padding_mode="zeros", align_corners=True)
        out.append(s.reshape(B, C, N, H, W))
    return torch.cat(out, 1)


@pytest.mark.parametrize("name", ["sunny_single", "kannala_brandt"])
def test_omnimvs_feature_pixels_are_grid_sample_of_omnimvs_normalised_grid(name):
    """Issue 26: feature_pixels="omnimvs" samples what OmniMVS's sweep samples (its normalised
    grid read by grid_sample(align_corners=True) on the stride-2 map), the reference to float64
    rounding; "centre" (u/2) does not. The Kannala–Brandt rig's field of view passes the image's
    edges, so its negative image coordinates (OmniMVS: −1e5, zero) are exercised too."""
    rig = _rig(name)
    q = fs.inverse_depths(4, rig.min_depth)
    H, W = 4, 16
    h, w = rig.cameras[0].image_size
    feats = torch.randn(1, len(rig), 2, (h + 1) // 2, (w + 1) // 2, dtype=torch.float64,
                        generator=torch.Generator().manual_seed(0))
    image = fs.sweep_grid(rig, q, H, W, dtype=torch.float64)  # image pixels (stride 1), NaN outside the FoV
    want = omnimvs_grid_sample(feats, image, [c.image_size for c in rig.cameras])
    kw = dict(rig=rig, inverse_depths=q, size=(H, W), stride=2)
    got = fs.reference.sweep(feats, feature_pixels="omnimvs", **kw)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(fs.sweep(feats, feature_pixels="omnimvs", **kw), want, rtol=1e-12, atol=1e-12)
    grid = fs.sweep_grid(rig, q, H, W, stride=2, dtype=torch.float64, feature_pixels="omnimvs")
    torch.testing.assert_close(fs.reference.sweep(feats, grid), want, rtol=1e-12, atol=1e-12)
    centre = fs.reference.sweep(feats, **kw)
    assert (centre - want).abs().max() > 0.05  # up to half a feature pixel apart: not OmniMVS's samples
    assert ((image < 0).any(-1) & image.isfinite().all(-1)).any() == (name == "kannala_brandt")


@requires_triton
@pytest.mark.parametrize("feature_pixels", ["centre", "omnimvs"])
@pytest.mark.parametrize("name", ["sunny_single", "kannala_brandt"])
def test_rig_mode_equals_grid_mode(name, feature_pixels, monkeypatch, nan_scratch):
    """Replaces the old rig-path test (which compared sweep_grid + sweep with itself): the
    in-kernel projection, forward and both backward paths, against the grid mode, under both
    feature-pixel conventions (issue 26)."""
    from fastsweep.kernels import sweep as k

    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    rig = _rig(name)
    stride = 32 if name == "sunny_single" else 8  # 24×25 maps (the interpreter runs every program)
    h, w = (round(s / stride) for s in rig.cameras[0].image_size)
    q = fs.inverse_depths(3, rig.min_depth)
    H, W = 2, 8
    feats = _features(1, len(rig), 2, h, w, torch.float32, seed=5)
    grid = fs.sweep_grid(rig, q, H, W, stride=stride, feature_pixels=feature_pixels)
    a = k.sweep_forward(feats, grid)
    b = fs.sweep(feats, rig=rig, inverse_depths=q, size=(H, W), stride=stride, feature_pixels=feature_pixels)
    assert torch.equal(a, b)
    tolerance_check("S", b, fs.reference.sweep(feats, grid), fs.reference.sweep(feats.double(), grid.double()))
    cams, q64, rays = ops_mod.rig_tensors(rig, q, (H, W), stride, 45.0, feats.device, feature_pixels)
    g = torch.randn(a.shape, generator=torch.Generator().manual_seed(2))
    for path in ("atomic", "gather"):
        da = k.sweep_backward(g, grid, h, w, torch.float32, path=path)
        db = k.sweep_rig_backward(g, cams, q64, rays, h, w, torch.float32, path=path)
        assert torch.equal(da, db), path


@pytest.mark.parametrize("feature_pixels", ["centre", "omnimvs"])
def test_rig_mode_reference_equals_grid_mode(feature_pixels):
    """On the CPU the rig mode is the grid mode on sweep_grid's grid, in the features' coordinate
    dtype: float32, and float64 for float64 features (float64 throughout: issue 26 compares
    networks to float64 rounding), under either feature-pixel convention."""
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(4, rig.min_depth)
    kw = dict(rig=rig, inverse_depths=q, size=(4, 8), stride=2, feature_pixels=feature_pixels)
    for dtype in (torch.float32, torch.float64):
        feats = torch.randn(2, 4, 3, 19, 20, dtype=dtype)
        grid = fs.sweep_grid(rig, q, 4, 8, stride=2, dtype=dtype, feature_pixels=feature_pixels)
        out = fs.sweep(feats, **kw)  # CPU: the reference
        assert torch.equal(out, fs.reference.sweep(feats, grid))
        assert torch.equal(out, fs.reference.sweep(feats, **kw))
    assert not torch.equal(out, fs.reference.sweep(feats, grid.float()))  # the float64 points are not the float32 ones


@requires_triton
def test_rig_mode_deterministic_repeats_bits(monkeypatch):
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(2, rig.min_depth)
    feats = _features(1, 4, 2, 19, 20, torch.bfloat16).requires_grad_()
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        S = fs.sweep(feats, rig=rig, inverse_depths=q, size=(2, 8), stride=2, out_dtype=torch.float32)
        g = torch.randn(S.shape)
        d1, = torch.autograd.grad(S, feats, g, retain_graph=True)
        d2, = torch.autograd.grad(S, feats, g)
    finally:
        torch.use_deterministic_algorithms(prev)
    assert S.dtype == torch.float32 and d1.dtype == torch.bfloat16
    assert torch.equal(d1, d2)
    grid = fs.sweep_grid(rig, q, 2, 8, stride=2)
    ref = fs.reference.sweep_backward(g, grid[None], 19, 20, torch.bfloat16)
    tolerance_check("dF", d1, ref, fs.reference.sweep_backward(g.double(), grid[None].double(), 19, 20),
                    scale=fs.reference.sweep_backward(g.double().abs(), grid[None].double(), 19, 20))


# ---- the registered ops, the eager path, compile -----------------------------------------------


def _small_rig_inputs(dtype=torch.float32):
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(2, rig.min_depth)
    feats = torch.randn(1, 4, 2, 19, 20, dtype=dtype)
    return rig, q, feats, ops_mod.rig_tensors(rig, q, (2, 4), 2, 45.0, "cpu")


def test_registered_ops_opcheck():
    feats = torch.randn(2, 2, 3, 5, 6, requires_grad=True)
    grid = random_grid(2, 2, 3, 4, 5, 6).float()[None]
    ops = torch.ops.fastsweep
    torch.library.opcheck(ops.sweep.default, (feats, grid, torch.bfloat16))
    g = torch.randn(2, 6, 2, 3, 4, requires_grad=True)
    torch.library.opcheck(ops.sweep_backward.default, (g, grid, 5, 6, torch.float32, True))  # channels-last
    _, _, f, (cams, q, rays) = _small_rig_inputs()
    f.requires_grad_()
    torch.library.opcheck(ops.sweep_rig.default, (f, cams, q, rays, torch.float32))
    gr = torch.randn(1, 8, 2, 2, 4, requires_grad=True)
    torch.library.opcheck(ops.sweep_rig_backward.default, (gr, cams, q, rays, 19, 20, torch.float32, False))


def test_eager_path_equals_registered_op_and_tracing_sees_the_op():
    feats = torch.randn(1, 2, 3, 5, 6, requires_grad=True)
    grid = random_grid(2, 2, 3, 4, 5, 6).float()
    g = torch.randn(1, 6, 2, 3, 4)
    a = fs.sweep(feats, grid)
    b = torch.ops.fastsweep.sweep(feats, grid[None], torch.float32)
    assert torch.equal(a, b)
    assert torch.equal(*(torch.autograd.grad(x, feats, g)[0] for x in (a, b)))
    gm = torch.fx.experimental.proxy_tensor.make_fx(lambda f: fs.sweep(f, grid))(feats.detach())
    assert "fastsweep.sweep" in str(gm.graph)
    _, _, f, (cams, q, rays) = _small_rig_inputs()
    gm = torch.fx.experimental.proxy_tensor.make_fx(lambda x: ops_mod.sweep_packed(x, cams, q, rays))(f)
    assert "fastsweep.sweep_rig" in str(gm.graph)


@requires_triton
def test_compile_fullgraph_both_modes(monkeypatch):
    """Both ops, forward and backward, under inductor (each graph just the op: no C++ kernel to
    build), Triton under the interpreter; the functional mode (b), whose rig packing dynamo must
    not trace, under aot_eager."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    rig, q, feats, _ = _small_rig_inputs()
    grid = fs.sweep_grid(rig, q, 2, 4, stride=2)
    module = fs.nn.SphericalSweep(rig, q, (2, 4), stride=2)
    x = feats.requires_grad_()
    cases = ((lambda t: fs.sweep(t, grid, out_dtype=torch.bfloat16), "inductor"), (module, "inductor"),
             (lambda t: fs.sweep(t, rig=rig, inverse_depths=q, size=(2, 4), stride=2), "aot_eager"))
    for fn, backend in cases:
        out = torch.compile(fn, fullgraph=True, backend=backend)(x)
        g = torch.randn(out.shape, generator=torch.Generator().manual_seed(0)).to(out.dtype)
        (g1,) = torch.autograd.grad(out, x, g)
        ref = fn(x)
        (g2,) = torch.autograd.grad(ref, x, g)
        assert torch.equal(out, ref) and torch.equal(g1, g2), backend


@requires_triton
def test_double_backward_through_the_kernels(monkeypatch):
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    feats = torch.randn(1, 1, 2, 4, 5, requires_grad=True)
    grid = random_grid(1, 2, 2, 3, 4, 5).float()
    g = torch.randn(1, 2, 2, 2, 3, requires_grad=True)
    (dF,) = torch.autograd.grad(fs.sweep(feats, grid), feats, g, create_graph=True)
    v = torch.randn_like(dF)
    (gg,) = torch.autograd.grad(dF, g, v)  # ∂<dF, v>/∂g = sweep(v)
    assert torch.allclose(gg, fs.reference.sweep(v, grid), atol=1e-6)


# ---- the module --------------------------------------------------------------------------------


def test_spherical_sweep_module_buffers_and_reference_path():
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(3, rig.min_depth)
    m = fs.nn.SphericalSweep(rig, q, (3, 8), stride=2)
    assert set(m.state_dict()) == {"cameras", "inverse_depths"}
    assert {n for n, _ in m.named_buffers()} == {"cameras", "inverse_depths", "rays"}
    m.half()  # dtype casts leave the float64 geometry alone
    assert all(b.dtype == torch.float64 for b in m.buffers())
    feats = torch.randn(2, 4, 3, 19, 20)
    out = m(feats)
    assert torch.equal(out, fs.sweep(feats, fs.sweep_grid(rig, q, 3, 8, stride=2)))
    assert m._grid is not None  # the CPU reference keeps its grid...
    m2 = fs.nn.SphericalSweep(rig, q * 0.5, (3, 8), stride=2)
    m2.load_state_dict(m.state_dict())
    assert torch.equal(m2(feats), out)
    moved = m.to("meta")
    assert moved.cameras.device.type == "meta" and moved.cameras.dtype == torch.float64 and m._grid is None
    bf = fs.nn.SphericalSweep(rig, q, (3, 8), stride=2, out_dtype=torch.bfloat16)
    assert bf(feats).dtype == torch.bfloat16


@pytest.mark.parametrize("feature_pixels", ["centre", "omnimvs"])
def test_spherical_sweep_module_feature_pixels_and_its_saved_rig(feature_pixels):
    """The module's convention is packed into the rig the kernels read; its state_dict saves the
    rows without the convention's columns (the layout every checkpoint has, the shipped model's
    included: shapes stay what a loader checks), and loading puts the module's own back."""
    from fastsweep.packed_rig import INTRINSICS, SAVED_INTRINSICS

    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(3, rig.min_depth)
    m = fs.nn.SphericalSweep(rig, q, (3, 8), stride=2, feature_pixels=feature_pixels)
    assert ref_mod.packed_feature_pixels(m.cameras) == feature_pixels == m.feature_pixels
    feats = torch.randn(1, 4, 2, 19, 20, dtype=torch.float64)
    want = fs.reference.sweep(feats, rig=rig, inverse_depths=q, size=(3, 8), stride=2, feature_pixels=feature_pixels)
    assert torch.equal(m(feats), want)
    assert m.grid(torch.float64).dtype == torch.float64 and m.grid().dtype == torch.float32
    sd = m.state_dict()
    saved = torch.cat([m.cameras[:, :SAVED_INTRINSICS], m.cameras[:, INTRINSICS:]], 1)
    assert torch.equal(sd["cameras"], saved) and sd["cameras"].shape[1] == m.cameras.shape[1] - 3
    fresh = fs.nn.SphericalSweep(rig, q * 0.5, (3, 8), stride=2, feature_pixels=feature_pixels)
    assert fresh.state_dict()["cameras"].shape == saved.shape  # what a shape-checking loader compares
    fresh.load_state_dict(sd)
    assert torch.equal(fresh.cameras, m.cameras) and torch.equal(fresh(feats), want)
    other = "centre" if feature_pixels == "omnimvs" else "omnimvs"  # the convention is the module's
    loaded = fs.nn.SphericalSweep(rig, q, (3, 8), stride=2, feature_pixels=other)
    loaded.load_state_dict(sd)
    assert ref_mod.packed_feature_pixels(loaded.cameras) == other


@requires_triton
def test_spherical_sweep_module_uses_the_in_kernel_projection(monkeypatch):
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(3, rig.min_depth)
    m = fs.nn.SphericalSweep(rig, q, (3, 8), stride=2)
    feats = torch.randn(1, 4, 2, 19, 20)
    out = m(feats)
    assert m._grid is None  # ...the kernel path never builds one
    assert torch.equal(out, fs.sweep(feats, fs.sweep_grid(rig, q, 3, 8, stride=2)))


# ---- errors ------------------------------------------------------------------------------------


def test_bad_inputs():
    feats = torch.randn(1, 4, 2, 8, 9)
    grid = torch.zeros(4, 3, 2, 5, 2)
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(3, 1.0)
    with pytest.raises(ValueError, match=r"features: expected shape \(B, K, C, h, w\)"):
        fs.sweep(feats[0], grid)
    with pytest.raises(ValueError, match=r"grid: expected K=4"):
        fs.sweep(feats, grid[:3])
    with pytest.raises(ValueError, match=r"grid: expected shape \(K, D, H, W, 2\)"):
        fs.sweep(feats, grid[..., :1])
    with pytest.raises(ValueError, match=r"grid: expected batch 1 or B=1"):
        fs.sweep(feats, grid.expand(2, -1, -1, -1, -1, -1))
    with pytest.raises(TypeError, match="features: expected a floating tensor"):
        fs.sweep(feats.long(), grid)
    with pytest.raises(TypeError, match="grid: expected a floating tensor"):
        fs.sweep(feats, grid.int())
    with pytest.raises(ValueError, match="different devices"):
        fs.sweep(feats, grid.to("meta"))
    with pytest.raises(ValueError, match=r"features\[1\]"):
        fs.sweep([feats[:, 0], feats[:, 1, :1]], grid[:2])
    with pytest.raises(ValueError, match="rig="):
        fs.sweep(feats)
    with pytest.raises(TypeError, match="out_dtype: expected one of"):
        fs.sweep(feats, grid, out_dtype=torch.int32)
    with pytest.raises(ValueError, match="not both"):
        fs.sweep(feats, grid, rig=rig, inverse_depths=q, size=(2, 4))
    with pytest.raises(TypeError, match="rig: expected a fastsweep.Rig"):
        fs.sweep(feats, rig=[1, 2], inverse_depths=q, size=(2, 4))
    with pytest.raises(ValueError, match=r"rig: expected K=2 cameras"):
        fs.sweep(feats[:, :2], rig=rig, inverse_depths=q, size=(2, 4))
    with pytest.raises(ValueError, match=r"inverse_depths: expected a \(D,\) tensor"):
        fs.sweep(feats, rig=rig, inverse_depths=q[None], size=(2, 4))
    with pytest.raises(ValueError, match="inverse_depths: expected finite"):
        fs.sweep(feats, rig=rig, inverse_depths=q / 0, size=(2, 4))
    with pytest.raises(ValueError, match=r"size: expected \(H, W\)"):
        fs.sweep(feats, rig=rig, inverse_depths=q, size=(2, 0))
    with pytest.raises(ValueError, match="stride: expected a positive integer"):
        fs.sweep(feats, rig=rig, inverse_depths=q, size=(2, 4), stride=0)
    with pytest.raises(ValueError, match=r"phi_max_deg: expected a half-height in \(0, 90\]"):
        fs.sweep(feats, rig=rig, inverse_depths=q, size=(2, 4), phi_max_deg=120)

    class Custom(fs.OCamModel):
        pass

    odd = fs.Rig([Custom(**{k: getattr(rig.cameras[0], k) for k in ("inv_poly", "poly", "center", "affine",
                                                                     "image_size", "max_fov")})] * 4, rig.poses)
    with pytest.raises(TypeError, match=r"rig.cameras\[0\]: the in-kernel projection supports"):
        fs.sweep(feats, rig=odd, inverse_depths=q, size=(2, 4))
    with pytest.raises(TypeError, match=r"rig.cameras\[0\]"):
        fs.nn.SphericalSweep(odd, q, (2, 4))
    # the feature-pixel convention (issue 26): named; a grid holds feature pixels already
    for call in (lambda: fs.sweep(feats, rig=rig, inverse_depths=q, size=(2, 4), feature_pixels="center"),
                 lambda: fs.reference.sweep(feats, rig=rig, inverse_depths=q, size=(2, 4), feature_pixels=None),
                 lambda: fs.sweep_grid(rig, q, 2, 4, feature_pixels="OmniMVS"),
                 lambda: fs.nn.SphericalSweep(rig, q, (2, 4), feature_pixels="pixel")):
        with pytest.raises(ValueError, match=r"^feature_pixels: expected 'centre' .* or 'omnimvs'"):
            call()
    for call in (lambda: fs.sweep(feats, grid, feature_pixels="omnimvs"),
                 lambda: fs.reference.sweep(feats, grid, feature_pixels="omnimvs")):
        with pytest.raises(ValueError, match=r"^feature_pixels: 'omnimvs' applies to the rig mode"):
            call()
    with pytest.raises(ValueError, match=r"^output_stride: expected a positive integer"):
        fs.nn.SphericalSweep(rig, q, (2, 4), output_stride=0)


@requires_triton
def test_kernel_launchers_refuse_bad_inputs():
    from fastsweep.kernels import sweep as k

    feats = torch.randn(1, 2, 3, 5, 6)
    grid = torch.zeros(2, 1, 2, 3, 2)
    with pytest.raises(TypeError, match="features: the Triton kernel takes float16/bfloat16/float32"):
        k.sweep_forward(feats.double(), grid)
    with pytest.raises(ValueError, match=r"grid: expected shape \(K=2"):
        k.sweep_forward(feats, grid[:1])
    with pytest.raises(ValueError, match=r"grad: expected shape \(B, K·C, 1, 2, 3\)"):
        k.sweep_backward(torch.zeros(1, 6, 1, 2, 4), grid, 5, 6, torch.float32)
    with pytest.raises(ValueError, match="cameras: expected the packed rig"):
        k.sweep_rig_forward(feats, torch.zeros(2, 5), torch.zeros(2, dtype=torch.float64),
                            torch.zeros(2, 3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="path: expected 'atomic' or 'gather'"):
        k.sweep_backward(torch.zeros(1, 6, 1, 2, 3), grid, 5, 6, torch.float32, path="scatter")


# ---- a real frame ------------------------------------------------------------------------------


def _best_sphere_variance(rig, feats, h, w, H=64, W=256, D=24):
    """Mean over overlapping pixels of the cross-camera variance at each pixel's best sphere."""
    q = fs.inverse_depths(D, rig.min_depth)
    grid = fs.sweep_grid(rig, q, H, W)
    S = fs.sweep(feats, grid)[0]  # (K, D, H, W): one grey channel per camera
    u, v = grid[..., 0], grid[..., 1]
    inside = torch.isfinite(u) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    n = inside.sum(0)
    mean = (S * inside).sum(0) / n.clamp_min(1)
    var = (((S - mean) ** 2) * inside).sum(0) / n.clamp_min(1)
    var = torch.where(n >= 2, var, torch.full_like(var, math.inf))
    best = var.min(0).values
    overlap = torch.isfinite(best)
    return float(best[overlap].mean()), float(overlap.float().mean())


def test_real_sunny_panorama_is_seamless():
    """The real Sunny frame, grey at stride 1: cameras agree where they overlap.

    The street's buildings stand 5–20 m from the rig, so one far sphere is dominated by parallax;
    each pixel takes its best of 24 spheres instead. Turning camera 2 by 5° about its optical
    axis (which no depth can undo) must raise the disagreement well above the true rig's.
    """
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))
    images = fs.load_omnimvs_images(rig, grey=True)
    h, w = images[0].shape
    feats = torch.stack([torch.from_numpy(im).float() / 255.0 for im in images])[None, :, None]
    var, overlap = _best_sphere_variance(rig, feats, h, w)
    assert overlap > 0.9  # four 220° cameras: nearly every direction is seen twice
    roll = fs.rodrigues(torch.tensor([0.0, 0.0, math.radians(5)], dtype=torch.float64))
    R = rig.rotations.clone()
    R[1] = R[1] @ roll
    poses = rig.poses.clone()
    poses[1, :3] = torch.from_numpy(cv2.Rodrigues(R[1].numpy())[0].ravel())
    var_bad, _ = _best_sphere_variance(fs.Rig(rig.cameras, poses, rig.min_depth), feats, h, w)
    assert var * 2.5 < var_bad, f"true rig {var:.2e} vs rotated camera {var_bad:.2e}"
