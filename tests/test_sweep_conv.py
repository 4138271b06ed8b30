"""fs.sweep_conv (issue 19): the full-resolution sweep fused with the 3×3 stride-2 transfer
convolution. The reference against an independent formulation (grid_sample-built volume, the
convolution written out tap by tap with modular columns) and float64 gradcheck; the Triton kernels
(under the interpreter) against the reference in both modes, every tile forced, gradients to the
features, weight and bias, deterministic bits; the registered ops, the eager path, compile, errors.

Interpreter shapes are tiny on purpose: every program runs in Python, and a sweep_conv program
does nine samples' work per output point.
"""

import math
import sys

import pytest
import torch

import fastsweep as fs
import fastsweep.ops.sweep  # noqa: F401
import fastsweep.ops.sweep_conv  # noqa: F401
import fastsweep.reference.sweep_conv  # noqa: F401
from conftest import requires_triton, tolerance_check
from fastsweep import synthetic
from test_sweep import border_grid, grid_sample_peer, random_grid

ref_mod = sys.modules["fastsweep.reference.sweep_conv"]
ops_mod = sys.modules["fastsweep.ops.sweep_conv"]
sweep_ops = sys.modules["fastsweep.ops.sweep"]


def conv_peer(S, weight, bias, K, wrap_x):
    """The transfer convolution written out: T[o, y, x] = b[o] + Σ_{c,dy,dx} W[o,c,dy,dx]·S[c, 2y+dy−1,
    (2x+dx−1) mod W or zero], float64. S ``(B, K·C, N, H, W)``."""
    B, KC, N, H, W = S.shape
    C = KC // K
    s = S.double().reshape(B, K, C, N, H, W)
    H2, W2 = (H + 1) // 2, (W + 1) // 2
    out = torch.zeros(B, K, weight.shape[0], N, H2, W2, dtype=torch.float64)
    y2, x2 = torch.arange(H2) * 2, torch.arange(W2) * 2
    for dy in range(3):
        for dx in range(3):
            rows, cols = y2 + dy - 1, x2 + dx - 1
            rok = (rows >= 0) & (rows < H)
            cok = torch.ones_like(cols, dtype=torch.bool) if wrap_x else (cols >= 0) & (cols < W)
            cols = torch.remainder(cols, W) if wrap_x else cols.clamp(0, W - 1)
            taps = s[..., rows.clamp(0, H - 1), :][..., cols] * (rok[:, None] & cok[None, :])
            out += torch.einsum("oc,bkcnyx->bkonyx", weight[:, :, dy, dx].double(), taps)
    if bias is not None:
        out += bias.double()[:, None, None, None]
    return out.reshape(B, -1, N, H2, W2)


def _inputs(B, K, C, Co, h, w, N, H, W, dtype=torch.float32, channels_last=False, per_batch=False,
            grid_dtype=torch.float32, bias=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(B * K, C, h, w, generator=g)
    if channels_last:
        f = f.to(memory_format=torch.channels_last)
    feats = f.view(B, K, C, h, w).to(dtype)
    grid = random_grid(K, N, H, W, h, w, batch=B if per_batch else None, seed=seed + 1).to(grid_dtype)
    weight = torch.randn(Co, C, 3, 3, generator=g) / math.sqrt(9 * C)
    b = torch.randn(Co, generator=g) if bias else None
    return feats, grid, weight, b


def _grid6(grid):
    return grid if grid.ndim == 6 else grid[None]


def _abs(t):
    return None if t is None else t.double().abs()


def _d(t):
    return None if t is None else t.double()


def reference_check(out, grads, feats, grid, weight, bias, wrap_x, g, out_dtype=None):
    """A kernel's output and (dF, dW, dB) against the reference in the same dtype and in float64,
    by the tolerance rule, each element's scale being the sum of the magnitudes it is made of."""
    grid = _grid6(grid)
    odt = out_dtype or feats.dtype
    tolerance_check("T", out, ref_mod.sweep_conv_forward(feats, grid, weight, bias, wrap_x, odt),
                    ref_mod.sweep_conv_forward(_d(feats), _d(grid), _d(weight), _d(bias), wrap_x),
                    scale=ref_mod.sweep_conv_forward(_abs(feats), _d(grid), _abs(weight), _abs(bias), wrap_x))
    same = ref_mod.sweep_conv_backward(g, feats, grid, weight, bias, wrap_x)
    r64 = ref_mod.sweep_conv_backward(_d(g), _d(feats), _d(grid), _d(weight), _d(bias), wrap_x)
    scale = ref_mod.sweep_conv_backward(_abs(g), _abs(feats), _d(grid), _abs(weight), _abs(bias), wrap_x)
    for name, a, r, r6, sc in zip(("dF", "dW", "dB"), grads, same, r64, scale):
        if a is not None:
            assert a.dtype == r.dtype and a.shape == r.shape, name
            tolerance_check(name, a, r, r6, scale=sc)


# ---- the reference -----------------------------------------------------------------------------


@pytest.mark.parametrize("wrap_x", [True, False])
@pytest.mark.parametrize("H, W", [(5, 7), (6, 8), (1, 1), (3, 2)])
def test_reference_equals_grid_sample_and_written_out_conv(H, W, wrap_x):
    B, K, C, Co, h, w, N = 2, 2, 3, 4, 6, 7, 2
    feats, grid, weight, bias = (t.double() for t in _inputs(B, K, C, Co, h, w, N, H, W))
    out = fs.reference.sweep_conv(feats, weight, bias, grid=grid, wrap_x=wrap_x)
    assert out.shape == (B, K * Co, N, (H + 1) // 2, (W + 1) // 2)
    peer = conv_peer(grid_sample_peer(feats, grid), weight, bias, K, wrap_x)
    assert torch.allclose(out, peer, atol=1e-12)
    # and through the public op (the CPU path is the reference)
    assert torch.equal(fs.sweep_conv(feats, weight, bias, grid=grid, wrap_x=wrap_x), out)


def test_wrap_reads_across_the_seam():
    # one feature lit at the last full-resolution column: with wrap the first output column sees it
    feats = torch.zeros(1, 1, 1, 1, 8, dtype=torch.float64)
    feats[..., 7] = 1.0
    u = torch.arange(8, dtype=torch.float64)
    grid = torch.stack([u, torch.zeros(8, dtype=torch.float64)], -1).view(1, 1, 1, 8, 2)
    weight = torch.zeros(1, 1, 3, 3, dtype=torch.float64)
    weight[0, 0, 1, 0] = 1.0  # the left neighbour
    wrapped = fs.reference.sweep_conv(feats, weight, grid=grid, wrap_x=True)[0, 0, 0, 0]
    zeroed = fs.reference.sweep_conv(feats, weight, grid=grid, wrap_x=False)[0, 0, 0, 0]
    assert wrapped.tolist() == [1.0, 0.0, 0.0, 0.0] and zeroed.tolist() == [0.0] * 4


def test_reference_gradcheck_and_explicit_backward():
    feats, grid, weight, bias = (t.double() for t in _inputs(1, 1, 2, 2, 3, 4, 1, 3, 5))
    for wrap_x in (True, False):
        args = (feats.clone().requires_grad_(), weight.clone().requires_grad_(), bias.clone().requires_grad_())
        fn = (lambda f, wt, b: fs.reference.sweep_conv(f, wt, b, grid=grid, wrap_x=wrap_x))
        assert torch.autograd.gradcheck(fn, args, fast_mode=True)
        out = fn(*args)
        g = torch.randn(out.shape, dtype=torch.float64)
        auto = torch.autograd.grad(out, args, g)
        explicit = ref_mod.sweep_conv_backward(g, feats, grid[None], weight, bias, wrap_x)
        for a, e in zip(auto, explicit):
            assert torch.allclose(a, e, atol=1e-12)


@pytest.mark.parametrize("feature_pixels", ["centre", "omnimvs"])
def test_rig_mode_reference_equals_grid_mode(feature_pixels):
    """The CPU rig mode is the grid mode on sweep_grid's grid in the features' coordinate dtype
    (float64 for float64 features), under either feature-pixel convention (issue 26)."""
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(3, rig.min_depth)
    kw = dict(rig=rig, inverse_depths=q, size=(3, 8), stride=2, feature_pixels=feature_pixels)
    for dtype in (torch.float32, torch.float64):
        feats = torch.randn(1, 4, 2, 19, 20, dtype=dtype)
        weight, bias = torch.randn(3, 2, 3, 3, dtype=dtype), torch.randn(3, dtype=dtype)
        grid = fs.sweep_grid(rig, q, 3, 8, stride=2, dtype=dtype, feature_pixels=feature_pixels)
        out = fs.sweep_conv(feats, weight, bias, **kw)
        assert torch.equal(out, fs.reference.sweep_conv(feats, weight, bias, grid=grid))
        assert torch.equal(out, fs.reference.sweep_conv(feats, weight, bias, **kw))


# ---- the Triton kernels against the reference (interpreter) ------------------------------------

CASES = {
    # name: (B, K, C, Co, h, w, N, H, W, dtype, out_dtype, wrap, bias, channels_last, per-batch grid, grid dtype)
    "c1_k1_odd": (1, 1, 1, 1, 5, 6, 2, 5, 7, torch.float32, None, True, True, False, False, torch.float32),
    "c3_zero_columns_per_batch_f64_grid": (2, 1, 3, 4, 5, 6, 1, 4, 5, torch.float32, None, False, False, False, True,
                                           torch.float64),
    "c16_dot_channels_last": (1, 1, 16, 16, 4, 5, 2, 3, 6, torch.float32, None, True, True, True, False,
                              torch.float32),
    "bf16_channels_last_f32_out": (1, 2, 3, 2, 5, 6, 1, 5, 5, torch.bfloat16, torch.float32, True, True, True, False,
                                   torch.float32),
    "f16_dot_bf16_out_w1": (2, 1, 16, 16, 4, 5, 1, 3, 1, torch.float16, torch.bfloat16, True, True, False, False,
                            torch.float32),
}


def _run_kernels(feats, grid, weight, bias, wrap_x, out_dtype=None, seed=3):
    from fastsweep.kernels import sweep_conv as k

    out = k.sweep_conv_forward(feats, grid, weight, bias, wrap_x, out_dtype)
    assert out.dtype == (out_dtype or feats.dtype) and out.is_contiguous()
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed)).to(out.dtype)
    results = {}
    for path in ("atomic", "gather"):
        dF, dW, dB = k.sweep_conv_backward(g, feats, grid, weight, bias, wrap_x, path=path)
        assert dF.stride() == feats.stride() and dW.dtype == weight.dtype
        results[path] = (dF, dW, dB)
    return out, g, results


@requires_triton
@pytest.mark.parametrize("case", list(CASES))
def test_kernels_match_reference(case, nan_scratch):
    B, K, C, Co, h, w, N, H, W, dtype, out_dtype, wrap, has_bias, cl, per_batch, gdtype = CASES[case]
    feats, grid, weight, bias = _inputs(B, K, C, Co, h, w, N, H, W, dtype, cl, per_batch, gdtype, has_bias,
                                        seed=len(case))
    out, g, results = _run_kernels(feats, grid, weight, bias, wrap, out_dtype)
    for path, grads in results.items():
        reference_check(out, grads, feats, grid, weight, bias, wrap, g, out_dtype)
    # dW and dB do not depend on the dF path
    assert torch.equal(results["atomic"][1], results["gather"][1])


@requires_triton
def test_kernels_on_and_past_the_border(nan_scratch):
    """Coordinates on, just inside and past the border and non-finite, every pairing."""
    h, w = 4, 5
    grid = border_grid(h, w).float()  # (1, 1, 12, 12, 2): 12x12 at full resolution
    feats, _, weight, bias = _inputs(1, 1, 1, 2, h, w, 1, 1, 1)
    out, g, results = _run_kernels(feats, grid, weight, bias, True)
    for grads in results.values():
        reference_check(out, grads, feats, grid, weight, bias, True, g)


@requires_triton
def test_kernels_across_channel_blocks(monkeypatch, nan_scratch):
    """C = 17 and C_out = 20 with 16-channel blocks: the dot paths cross input- and
    output-channel blocks in every kernel."""
    from fastsweep.kernels import sweep_conv as k

    monkeypatch.setattr(k, "_block_o", lambda n, dot, cap=64: 16)
    feats, grid, weight, bias = _inputs(1, 1, 17, 20, 4, 5, 1, 3, 4, seed=7)
    out, g, results = _run_kernels(feats, grid, weight, bias, False)
    for grads in results.values():
        reference_check(out, grads, feats, grid, weight, bias, False, g)


@requires_triton
@pytest.mark.parametrize("C, Co", [(2, 3), (16, 16)])
def test_every_candidate_tile(C, Co):
    """Every candidate of each of the four kernels, forced, against the reference (the FMA and
    the dot paths); each kernel alone: the forward, dW + dB, dF atomic, dF gather."""
    from fastsweep.kernels import sweep_conv as k

    feats, grid, weight, bias = _inputs(2, 1, C, Co, 4, 5, 1, 3, 5, seed=C)
    out = k.sweep_conv_forward(feats, grid, weight, bias, True)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(0))
    grid6 = grid[None]
    ref = [ref_mod.sweep_conv_forward(feats, grid6, weight, bias, True),
           ref_mod.sweep_conv_forward(_d(feats), _d(grid6), _d(weight), _d(bias), True),
           ref_mod.sweep_conv_forward(_abs(feats), _d(grid6), _abs(weight), _abs(bias), True)]
    same = ref_mod.sweep_conv_backward(g, feats, grid6, weight, bias, True)
    r64 = ref_mod.sweep_conv_backward(_d(g), _d(feats), _d(grid6), _d(weight), _d(bias), True)
    scale = ref_mod.sweep_conv_backward(_abs(g), _abs(feats), _d(grid6), _abs(weight), _abs(bias), True)
    T = [tuple(ref)]
    DF = [(same[0], r64[0], scale[0])]
    DW = [(same[j], r64[j], scale[j]) for j in (1, 2)]
    runs = ((k._fwd, lambda: [k.sweep_conv_forward(feats, grid, weight, bias, True)], T),
            (k._bwd_dw, lambda: k.sweep_conv_backward(g, feats, grid, weight, bias, True, (False, True, True))[1:], DW),
            (k._bwd_atomic, lambda: k.sweep_conv_backward(g, feats, grid, weight, bias, True, (True, False, False),
                                                          path="atomic")[:1], DF),
            (k._bwd_gather, lambda: k.sweep_conv_backward(g, feats, grid, weight, bias, True, (True, False, False),
                                                          path="gather")[:1], DF))
    for tuned, fn, want in runs:
        # tiles that are the same program under the interpreter run once: num_warps never matters
        # there; on the FMA path (C < 16) neither the dot switch nor the forward's dot channel block
        drop = {"num_warps"} | (set() if C >= 16 else {"MMA"} | ({"BLOCK_C"} if tuned is k._fwd else set()))
        seen = set()
        for cfg in tuned.configs:
            program = tuple(sorted((n, v) for n, v in cfg.items() if n not in drop))
            if program in seen:
                continue
            seen.add(program)
            with tuned.forcing(cfg):
                got = fn()
            for a, (r, r64_, sc) in zip(got, want):
                tolerance_check(f"{tuned.kernel.__name__} {cfg}", a, r, r64_, scale=sc)


@requires_triton
@pytest.mark.parametrize("feature_pixels", ["centre", "omnimvs"])
def test_rig_mode_equals_grid_mode(feature_pixels, monkeypatch, nan_scratch):
    """The in-kernel projection (the sweep kernel's, shared) against the grid mode, bit for bit,
    forward and all three gradients on both dF paths, under both feature-pixel conventions."""
    from fastsweep.kernels import sweep_conv as k

    full = synthetic.default_rig(scale=0.05)
    rig = fs.Rig(full.cameras[1:2], full.poses[1:2], full.min_depth)  # one camera: the interpreter is slow
    q = fs.inverse_depths(2, rig.min_depth)[1:]
    H, W = 3, 6
    cams, q64, rays = sweep_ops.rig_tensors(rig, q, (H, W), 2, 45.0, "cpu", feature_pixels)
    grid = fs.sweep_grid(rig, q, H, W, stride=2, feature_pixels=feature_pixels)
    feats, _, weight, bias = _inputs(1, 1, 2, 3, 19, 20, 1, H, W, seed=5)
    a = k.sweep_conv_forward(feats, grid, weight, bias, True)
    b = k.sweep_conv_rig_forward(feats, cams, q64, rays, weight, bias, True)
    assert torch.equal(a, b) and a.abs().sum() > 0
    g = torch.randn(a.shape, generator=torch.Generator().manual_seed(2))
    for path, needs in (("atomic", (True, True, True)), ("gather", (True, False, False))):
        ga = k.sweep_conv_backward(g, feats, grid, weight, bias, True, needs, path=path)
        gb = k.sweep_conv_rig_backward(g, feats, cams, q64, rays, weight, bias, True, needs, path=path)
        assert all(x is None or torch.equal(x, y) for x, y in zip(ga, gb)), path
        grads = gb if path == "atomic" else (gb[0], None, None)
        reference_check(b, grads, feats, grid, weight, bias, True, g)
    # the public op takes the same path
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    assert torch.equal(fs.sweep_conv(feats, weight, bias, rig=rig, inverse_depths=q, size=(H, W), stride=2,
                                     feature_pixels=feature_pixels), b)


# ---- determinism -------------------------------------------------------------------------------


@requires_triton
def test_deterministic_mode_repeats_bits(monkeypatch):
    from fastsweep.kernels import sweep as sk
    from fastsweep.kernels import sweep_conv as k

    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    calls = []
    real = k._gather_backward
    monkeypatch.setattr(k, "_gather_backward", lambda *a: calls.append(1) or real(*a))
    feats, grid, weight, bias = _inputs(2, 1, 3, 2, 5, 6, 1, 7, 9)  # 4x5 outputs: several 16-point tiles
    leaves = [t.clone().requires_grad_() for t in (feats, weight, bias)]

    def grads():
        out = fs.sweep_conv(leaves[0], leaves[1], leaves[2], grid=grid)
        return torch.autograd.grad(out, leaves, torch.ones_like(out))

    fast = grads()
    assert not calls  # outside deterministic mode: the atomic path
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        sk.clear_inverse_maps()
        first, second = grads(), grads()
        # whatever tile the tuner would pick (forced here), deterministic mode runs its own
        with k._bwd_dw.forcing({"BLOCK_B": 1, "BLOCK_P": 64, "MMA": False, "num_warps": 4}), \
                k._bwd_gather.forcing({"BLOCK_C": 16, "BLOCK_J": 64, "num_warps": 4}):
            third = grads()
    finally:
        torch.use_deterministic_algorithms(prev)
    assert len(calls) == 3
    assert all(torch.equal(a, b) and torch.equal(a, c) for a, b, c in zip(first, second, third))
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(first, fast))


# ---- zero-size inputs --------------------------------------------------------------------------

DEFAULT_TEST_UTILS = ("test_schema", "test_autograd_registration", "test_faketensor", "test_aot_dispatch_dynamic")
ZERO_AXES = ("B", "C", "Co", "h", "w", "D", "H", "W")


@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
@pytest.mark.parametrize("axis", ZERO_AXES)
def test_zero_size_inputs(axis, backend, monkeypatch):
    """The output and the three gradients of the right shapes: empty, the bias alone where there
    is nothing to sample (C, h or w = 0), zero gradients where the output is empty."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    sizes = dict(B=1, C=2, Co=3, h=4, w=5, D=1, H=3, W=4)
    sizes[axis] = 0
    B, C, Co, h, w, D, H, W = sizes.values()
    feats = torch.randn(B, 1, C, h, w, requires_grad=True)
    weight = torch.randn(Co, C, 3, 3, requires_grad=True)
    bias = torch.randn(Co, requires_grad=True)
    grid = random_grid(1, D, H, W, max(h, 1), max(w, 1)).float()
    out = fs.sweep_conv(feats, weight, bias, grid=grid)
    assert out.shape == (B, Co, D, (H + 1) // 2, (W + 1) // 2) and not out.isnan().any()
    if C * h * w == 0:  # no samples: the bias alone
        assert torch.equal(out, bias.detach().view(1, Co, 1, 1, 1).expand(out.shape))
    dF, dW, dB = torch.autograd.grad(out, (feats, weight, bias), torch.ones_like(out))
    assert dF.shape == feats.shape and dW.shape == weight.shape and dB.shape == bias.shape
    assert float(dB.sum()) == out.numel()
    if out.numel() == 0:
        assert not dF.any() and not dW.any()


@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_rig_mode_takes_zero_spheres(backend, monkeypatch):
    """Issue 24's edge: the rig mode refused D = 0 although the grid mode (and the README's
    empty-input rule) take it: an empty output and zero gradients of the right shapes."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    rig = synthetic.default_rig(scale=0.05)
    feats = torch.randn(1, 4, 2, 19, 20, requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, requires_grad=True)
    bias = torch.randn(3, requires_grad=True)
    q = torch.zeros(0, dtype=torch.float64)
    out = fs.sweep_conv(feats, weight, bias, rig=rig, inverse_depths=q, size=(3, 4), stride=2)
    assert out.shape == (1, 4 * 3, 0, 2, 2)
    dF, dW, dB = torch.autograd.grad(out, (feats, weight, bias), torch.ones_like(out))
    assert dF.shape == feats.shape and dW.shape == weight.shape and dB.shape == bias.shape
    assert not dF.any() and not dW.any() and not dB.any()
    module = fs.nn.SphericalSweep(rig, q, (3, 4), stride=2)
    assert module(feats).shape == (1, 4 * 2, 0, 3, 4)


# ---- the registered ops, the eager path, compile -----------------------------------------------


def _opcheck_all(feats, grid, weight, bias, rig_inputs, test_utils=DEFAULT_TEST_UTILS):
    ops = torch.ops.fastsweep
    leaves = [t.clone().requires_grad_() for t in (feats, weight, bias)]
    torch.library.opcheck(ops.sweep_conv.default, (leaves[0], grid[None], leaves[1], leaves[2], True, torch.bfloat16),
                          test_utils=test_utils)
    if rig_inputs is not None:
        torch.library.opcheck(ops.sweep_conv.default, (leaves[0], grid[None], leaves[1], None, False, torch.float32))
    B, K, Co, N, H, W = feats.shape[0], feats.shape[1], weight.shape[0], *grid.shape[1:4]
    g = torch.randn(B, K * Co, N, (H + 1) // 2, (W + 1) // 2)
    torch.library.opcheck(ops.sweep_conv_backward.default, (g, feats, grid[None], weight, bias, True,
                                                            [True, True, True]), test_utils=test_utils)
    if rig_inputs is not None:
        f, cams, q, rays, wr = rig_inputs
        torch.library.opcheck(ops.sweep_conv_rig.default, (f.requires_grad_(), cams, q, rays, wr.requires_grad_(),
                                                           None, True, torch.float32))
        gr = torch.randn(1, 4 * wr.shape[0], q.shape[0], (rays.shape[0] + 1) // 2, (rays.shape[1] + 1) // 2)
        torch.library.opcheck(ops.sweep_conv_rig_backward.default, (gr, f.detach(), cams, q, rays, wr.detach(), None,
                                                                    True, [True, True, False]))


def test_registered_ops_opcheck():
    """Schema, fake kernels (every output's shape and strides), autograd registration, AOT
    dispatch of the four ops on the CPU (the reference); channels-last features."""
    feats, grid, weight, bias = _inputs(2, 2, 3, 2, 5, 6, 2, 3, 4, channels_last=True)
    rig = synthetic.default_rig(scale=0.05)
    cams, q, rays = sweep_ops.rig_tensors(rig, fs.inverse_depths(2, rig.min_depth), (3, 4), 2, 45.0, "cpu")
    _opcheck_all(feats, grid, weight, bias, (torch.randn(1, 4, 2, 19, 20), cams, q, rays, torch.randn(3, 2, 3, 3)))


@requires_triton
def test_triton_opcheck(monkeypatch):
    """The same on the Triton kernels (the fake kernels must give the launchers' strides; the AOT
    dispatch, which is the registration's alone, is checked above)."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    feats, grid, weight, bias = _inputs(1, 1, 2, 2, 4, 5, 1, 2, 3, channels_last=True)
    _opcheck_all(feats, grid, weight, bias, None, ("test_schema", "test_autograd_registration", "test_faketensor"))


def test_eager_path_equals_registered_op_and_tracing_sees_the_op():
    feats, grid, weight, bias = _inputs(1, 2, 3, 2, 5, 6, 2, 3, 4)
    leaves = [t.requires_grad_() for t in (feats, weight, bias)]
    a = fs.sweep_conv(feats, weight, bias, grid=grid)
    b = torch.ops.fastsweep.sweep_conv(feats, grid[None], weight, bias, True, torch.float32)
    assert torch.equal(a, b)
    g = torch.randn(a.shape)
    assert all(torch.equal(x, y) for x, y in zip(torch.autograd.grad(a, leaves, g), torch.autograd.grad(b, leaves, g)))
    gm = torch.fx.experimental.proxy_tensor.make_fx(lambda f: fs.sweep_conv(f, weight, bias, grid=grid))(feats.detach())
    assert "fastsweep.sweep_conv" in str(gm.graph)
    # a network's nn.Parameter weight takes the thin path too, with its gradient
    conv = torch.nn.Conv2d(3, 2, 3, stride=2, padding=1)
    out = fs.sweep_conv(feats, conv.weight, conv.bias, grid=grid)
    out.sum().backward()
    assert conv.weight.grad is not None and conv.bias.grad.shape == (2,)


def test_double_backward_is_refused_by_name():
    feats, grid, weight, bias = _inputs(1, 1, 2, 2, 4, 5, 1, 3, 3)
    f = feats.requires_grad_()
    out = fs.sweep_conv(f, weight, bias, grid=grid)
    (dF,) = torch.autograd.grad(out, f, torch.ones_like(out), create_graph=True)
    with pytest.raises(RuntimeError, match="sweep_conv: double backward"):
        dF.sum().backward()


@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_compile_fullgraph_both_modes(backend, monkeypatch):
    """Both ops, forward and backward, under torch.compile(fullgraph=True) (aot_eager: the graph
    is the op alone), and the same bits as eager; mode (b) through the public function, whose rig
    packing dynamo must not trace. Triton under the interpreter on tiny shapes."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(2, rig.min_depth)[1:]
    conv = torch.nn.Conv2d(2, 3, 3, stride=2, padding=1)
    feats = torch.randn(1, 4, 2, 19, 20, requires_grad=True)
    grid = fs.sweep_grid(rig, q, 3, 4, stride=2)
    if backend == "triton":  # one camera: the interpreter is slow
        feats, grid = torch.randn(1, 1, 2, 5, 6, requires_grad=True), random_grid(1, 1, 3, 4, 5, 6).float()
    cases = (lambda x: fs.sweep_conv(x, conv.weight, conv.bias, grid=grid, out_dtype=torch.bfloat16),
             lambda x: fs.sweep_conv(x, conv.weight, None, rig=rig, inverse_depths=q, size=(3, 4), stride=2,
                                     wrap_x=False))
    for fn in cases[:1] if backend == "triton" else cases:
        out = torch.compile(fn, fullgraph=True, backend="aot_eager")(feats)
        g = torch.randn(out.shape, generator=torch.Generator().manual_seed(0)).to(out.dtype)
        g1 = torch.autograd.grad(out, (feats, conv.weight), g)
        ref = fn(feats)
        g2 = torch.autograd.grad(ref, (feats, conv.weight), g)
        assert torch.equal(out, ref) and all(torch.equal(a, b) for a, b in zip(g1, g2))


# ---- errors ------------------------------------------------------------------------------------


def test_bad_inputs():
    feats = torch.randn(1, 4, 2, 8, 9)
    grid = torch.zeros(4, 3, 2, 5, 2)
    weight, bias = torch.randn(3, 2, 3, 3), torch.randn(3)
    rig = synthetic.default_rig(scale=0.05)
    q = fs.inverse_depths(3, 1.0)
    with pytest.raises(ValueError, match=r"weight: expected shape \(C_out, C=2, 3, 3\)"):
        fs.sweep_conv(feats, weight[:, :1], bias, grid=grid)
    with pytest.raises(ValueError, match=r"weight: expected shape \(C_out, C=2, 3, 3\)"):
        fs.sweep_conv(feats, weight[..., :2], bias, grid=grid)
    with pytest.raises(TypeError, match="weight: expected a floating tensor"):
        fs.sweep_conv(feats, weight.long(), bias, grid=grid)
    with pytest.raises(TypeError, match="weight: expected a tensor"):
        fs.sweep_conv(feats, None, bias, grid=grid)
    with pytest.raises(ValueError, match=r"bias: expected shape \(C_out=3,\)"):
        fs.sweep_conv(feats, weight, bias[:2], grid=grid)
    with pytest.raises(ValueError, match="different devices"):
        fs.sweep_conv(feats, weight.to("meta"), bias, grid=grid)
    with pytest.raises(ValueError, match=r"grid: expected K=4"):
        fs.sweep_conv(feats, weight, bias, grid=grid[:3])
    with pytest.raises(ValueError, match="rig="):
        fs.sweep_conv(feats, weight, bias)
    with pytest.raises(ValueError, match="not both"):
        fs.sweep_conv(feats, weight, bias, grid=grid, rig=rig, inverse_depths=q, size=(4, 8))
    with pytest.raises(ValueError, match=r"size: expected \(H, W\)"):
        fs.sweep_conv(feats, weight, bias, rig=rig, inverse_depths=q, size=(4, 0))
    with pytest.raises(TypeError, match="out_dtype: expected one of"):
        fs.sweep_conv(feats, weight, bias, grid=grid, out_dtype=torch.int8)
    with pytest.raises(ValueError, match="features: expected at least one camera"):
        fs.sweep_conv(feats[:, :0], weight, bias, grid=grid[:0])
    with pytest.raises(TypeError, match="weight: expected a floating tensor"):
        fs.reference.sweep_conv(feats, weight.int(), grid=grid)
    with pytest.raises(ValueError, match=r"^feature_pixels: expected 'centre'"):
        fs.sweep_conv(feats, weight, bias, rig=rig, inverse_depths=q, size=(4, 6), feature_pixels="centered")
    with pytest.raises(ValueError, match=r"^feature_pixels: 'omnimvs' applies to the rig mode"):
        fs.sweep_conv(feats, weight, bias, grid=grid, feature_pixels="omnimvs")


@requires_triton
def test_kernel_launchers_refuse_bad_inputs():
    from fastsweep.kernels import sweep_conv as k

    feats, grid, weight, bias = _inputs(1, 2, 3, 2, 5, 6, 1, 3, 4)
    with pytest.raises(TypeError, match="features: the Triton kernel takes"):
        k.sweep_conv_forward(feats.double(), grid, weight, bias)
    with pytest.raises(ValueError, match=r"grad: expected shape \(B=1, K·C_out=4, 1, 2, 2\)"):
        k.sweep_conv_backward(torch.zeros(1, 4, 1, 2, 3), feats, grid, weight, bias)
    with pytest.raises(ValueError, match="path: expected 'atomic' or 'gather'"):
        k.sweep_conv_backward(torch.zeros(1, 4, 1, 2, 2), feats, grid, weight, bias, path="scatter")
    with pytest.raises(ValueError, match=r"weight: expected shape"):
        k.sweep_conv_forward(feats, grid, weight[:, :2], bias)
