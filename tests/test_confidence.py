import math
import zlib

import pytest
import torch

import fastsweep as fs
from conftest import max_err, requires_triton, tolerance_check
from fastsweep.testing import (confidence_cases, confidence_check, confidence_dV_scale, confidence_forward_reports,
                               confidence_saved_maps, masked_prefixes)
from fastsweep.types import SoftArgmaxOutput

NAMES = ("index", "expectation", "confidence", "entropy", "prob_at_index", "logsumexp")


def long_way(V, lam):
    """SPEC §2.2 straight from the definitions, float64, with an explicit softmax."""
    V = V.double()
    P = torch.softmax(V, dim=1)
    D = V.shape[1]
    d = torch.arange(D, dtype=torch.float64).view(1, D, 1, 1)
    index = (d * P).sum(1)
    vp = torch.where(P > 0, V * P, torch.zeros_like(P))
    expectation = vp.sum(1)
    plogp = torch.where(P > 0, P * torch.log(P), torch.zeros_like(P))
    entropy = -plogp.sum(1)
    confidence = 1 / (1 + torch.exp(-lam * expectation))
    lo = index.floor().long().clamp(0, D - 1)
    hi = index.ceil().long().clamp(0, D - 1)
    t = index - lo
    prob = (1 - t) * P.gather(1, lo[:, None])[:, 0] + t * P.gather(1, hi[:, None])[:, 0]
    lse = torch.log(torch.exp(V - V.amax(1, keepdim=True)).sum(1)) + V.amax(1)
    return index, expectation, confidence, entropy, prob, lse


def ordinary_V(shape, dtype=torch.float64, seed=0):
    """Responses of the size a network gives, with some masked (−inf) hypotheses."""
    g = torch.Generator().manual_seed(seed)
    V = torch.randn(shape, generator=g, dtype=torch.float64) * 3
    B, D, H, W = shape
    if D > 2:
        V[0, 1, 0, :] = -math.inf
        V[:, ::3, -1, -1] = -math.inf
    return V.to(dtype)


def extreme_V(shape, dtype=torch.float64, seed=0):
    """Pixels of their own (kept apart from the ordinary ones, so that the tolerance rule stays
    sharp there): flat ±1e4 maxima, a 1e4 spike, a 1e4 offset, an all-masked pixel."""
    g = torch.Generator().manual_seed(seed)
    V = torch.randn(shape, generator=g, dtype=torch.float64) * 3
    B, D, H, W = shape
    V[-1, :, 0, -1] = 1e4  # a flat maximum
    V[-1, D // 2, 0, 0] = 1e4  # one hypothesis far above the rest
    V[-1, :, -1, 0] = -1e4
    V[0, :, -1, -1] += 1e4
    if H * W > 4:
        V[0, :, 0, 1] = -math.inf  # no distribution: NaN, ℓ = −inf
    return V.to(dtype)


@pytest.mark.parametrize("shape", [(2, 7, 3, 5), (1, 1, 2, 3), (3, 20, 1, 4)])
@pytest.mark.parametrize("make", [ordinary_V, extreme_V])
def test_reference_equals_definitions(shape, make):
    V = make(shape)
    out = fs.reference.softargmax_confidence(V, 0.5)
    live = V.amax(1) > -math.inf
    for name, a, b in zip(NAMES, out, long_way(V, 0.5)):
        assert torch.isfinite(a[live]).all(), name
        # expectation and ℓ carry the logits' size (1e4): float64 rounding at that scale
        atol = 1e-12 * (1e4 if name in ("expectation", "logsumexp") and make is extreme_V else 1.0)
        assert torch.allclose(a[live], b[live], rtol=1e-10, atol=atol), name


def test_all_masked_pixel_is_nan():
    V = torch.randn(1, 4, 2, 2)
    V[0, :, 1, 1] = -math.inf
    out = fs.reference.softargmax_confidence(V)
    for name, o in zip(NAMES, out):
        assert (o[0, 1, 1] == -math.inf) if name == "logsumexp" else torch.isnan(o[0, 1, 1]), name
        assert torch.isfinite(o[0, 0, 0])


@pytest.mark.parametrize("offset", [100.0, 1e3, 1e4, 1e6])
def test_reference_is_shift_invariant(offset):
    """The float32 reference works with V − max: a common offset costs nothing but the rounding
    of the input itself (it cost the entropy 4.9 at 1e4 when it summed V·P directly)."""
    V = torch.randn(2, 17, 3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2
    X = (V + offset).float()  # the float32 input; both references see exactly it
    r32 = fs.reference.softargmax_confidence(X, 0.5)
    r64 = fs.reference.softargmax_confidence(X.double(), 0.5)
    r0 = fs.reference.softargmax_confidence(X.double() - offset, 0.5)  # the same logits, no offset
    ulp = 2.0 ** -23
    for name in ("index", "entropy", "prob_at_index"):
        a, b = getattr(r32, name).double(), getattr(r64, name)
        # p̂ moves with d̂ (slope up to 1): d̂'s scale, 17
        scale = 17 if name == "prob_at_index" else b.abs().clamp(min=1)
        assert ((a - b).abs() < 8 * ulp * scale).all(), name
        assert torch.allclose(b, getattr(r0, name), atol=1e-9), name  # invariant in float64
    P32, P64 = fs.reference.confidence.probabilities(X), fs.reference.confidence.probabilities(X.double())
    assert ((P32 - P64).abs() <= 8 * ulp * P64).all()  # every P_d to its own few ulps
    for name in ("expectation", "logsumexp"):  # these carry the offset: a few units of ulp(offset)
        a, b = getattr(r32, name).double(), getattr(r64, name)
        assert (a - b).abs().max() <= 2 * ulp * (offset + 20), name


@pytest.mark.parametrize("offset", [0.0, 1e2, 1e4, 1e6])
@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_backward_is_shift_invariant(offset, backend, monkeypatch):
    """Issue 16 item 3: logits V + c. The op's backward reused the saved float32 ℓ and v̂, each
    off by ulp(c): at c = 1e4 its dV error was 770 times the float32 autograd's (0.12 against
    3.8e-6 at 1e6). With ℓ_lo and ĥ saved it forms log P_k and V_k − v̂ without the offset, and
    is judged per element at the same shift-invariant scale at every c, on both paths."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    V = (ordinary_V((2, 24, 3, 5), seed=3) + offset).float().to(device())  # both references see exactly it
    g = torch.Generator().manual_seed(1)
    gs = [torch.randn(2, 3, 5, generator=g).to(V.device) for _ in range(4)]
    x = V.clone().requires_grad_()
    o = fs.softargmax_confidence(x, 0.5)
    (dV,) = torch.autograd.grad(list(o[:4]), x, gs)
    tolerance_check(f"dV at offset {offset:g}", dV, autograd_dV(V, gs), autograd_dV(V.double(), gs),
                    scale=confidence_dV_scale(V, gs))


@pytest.mark.parametrize("shape", [(0, 8, 4, 4), (1, 8, 0, 4), (1, 8, 4, 0), (0, 1, 0, 0)])
@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_zero_size_batch_and_image_axes(shape, backend, monkeypatch):
    """Size-0 batch, rows or columns: the six outputs are empty maps of shape (B, H, W) and dV
    has V's shape, on both paths; D = 0 (no distribution to read) is refused by name."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    V = torch.randn(shape, device=device()).requires_grad_()
    o = fs.softargmax_confidence(V, 0.5)
    B, _, H, W = shape
    assert all(t.shape == (B, H, W) and t.dtype == torch.float32 for t in o), [t.shape for t in o]
    (dV,) = torch.autograd.grad(o.index.sum() + o.confidence.sum() + o.entropy.sum() + o.expectation.sum(), V)
    assert dV.shape == V.shape
    with pytest.raises(ValueError, match=r"V: expected at least one hypothesis \(D >= 1\)"):
        fs.softargmax_confidence(torch.randn(1, 0, 4, 4, device=device()))


def test_reference_conventions_for_nonfinite_and_huge_logits():
    """+inf or NaN response: every output NaN (as torch.softmax gives NaN there); ±3e38 in one
    pixel: finite, and equal to the float64 answer."""
    V = torch.randn(1, 6, 1, 5, dtype=torch.float64)
    V[0, 2, 0, 0] = math.inf
    V[0, 0, 0, 1], V[0, 5, 0, 1] = -math.inf, math.inf
    V[0, 3, 0, 2] = math.nan
    V[0, :3, 0, 3], V[0, 3:, 0, 3] = -3e38, 3e38
    for dtype in (torch.float32, torch.bfloat16, torch.float64):
        out7 = fs.reference.confidence.softargmax_confidence_forward(V.to(dtype), 0.5)
        out = SoftArgmaxOutput(*out7[:6])
        for name, o in zip(NAMES, out):
            assert torch.isnan(o[0, 0, :3]).all(), name
            assert torch.isfinite(o[0, 0, 3:]).all(), name
        P = fs.reference.confidence.probabilities(V.to(dtype))
        assert torch.allclose(out.index[0, 0, 3], torch.tensor(4.0, dtype=out.index.dtype))  # 3:6, uniform
        assert torch.isnan(P[..., :3]).all() and torch.allclose(P[0, 3:, 0, 3].double(), torch.full((3,), 1 / 3.0,
                                                                                                   dtype=torch.float64))
        gs = [torch.ones(1, 1, 5, dtype=out.index.dtype)] * 4
        dV = fs.reference.softargmax_confidence_backward(V.to(dtype), *confidence_saved_maps(out7), *gs, 0.5)
        assert torch.isnan(dV[..., :3]).all() and torch.isfinite(dV[..., 3:]).all()


def test_reference_gradcheck_and_spec_backward():
    V = extreme_V((2, 6, 3, 4), seed=1).clamp(-30, 30).requires_grad_()
    V.data[0, 1, 0, :] = -math.inf

    def f(x):
        o = fs.reference.softargmax_confidence(x, 0.7)
        return o.index, o.expectation, o.confidence, o.entropy

    finite = V.detach().isfinite()

    def f_finite(x):  # gradcheck perturbs every entry: keep the masked ones masked
        return f(torch.where(finite, x, V.detach()))

    assert torch.autograd.gradcheck(f_finite, (V,))
    gs = [torch.randn(2, 3, 4, dtype=torch.float64) for _ in range(4)]
    auto = torch.autograd.grad(f(V), V, gs)[0]
    out = fs.reference.confidence.softargmax_confidence_forward(V.detach(), 0.7)
    spec = fs.reference.softargmax_confidence_backward(V.detach(), *confidence_saved_maps(out), *gs, 0.7)
    assert torch.isfinite(spec).all() and torch.all(spec[0, 1, 0] == 0)
    assert torch.allclose(auto, spec, atol=1e-12)


def test_registered_op_gradcheck_opcheck_compile():
    V = torch.randn(2, 5, 3, 4, dtype=torch.float64, requires_grad=True)

    def f(x):
        o = fs.softargmax_confidence(x, 0.5)
        return o.index, o.expectation, o.confidence, o.entropy

    assert torch.autograd.gradcheck(f, (V,))
    torch.library.opcheck(torch.ops.fastsweep.softargmax_confidence.default, (V.float().detach().requires_grad_(), 0.5))

    def loss(x):
        o = fs.softargmax_confidence(x, 0.5)
        return (o.index.square() + o.confidence + 0.3 * o.entropy - o.expectation).sum()

    x = torch.randn(2, 9, 4, 5, requires_grad=True)
    compiled = torch.compile(loss, fullgraph=True)
    l1 = compiled(x)
    (g1,) = torch.autograd.grad(l1, x)
    l2 = loss(x)
    (g2,) = torch.autograd.grad(l2, x)
    assert torch.allclose(l1, l2) and torch.allclose(g1, g2, atol=1e-5)


def test_compiled_backward_is_the_backward_op():
    """The differentiable fallback (create_graph=True) must not leak into ordinary training:
    AOTAutograd traces the backward without create_graph, so it records the backward op."""
    from functorch.compile import aot_function, make_boxed_func

    graphs = []

    def keep(gm, _):
        graphs.append(gm.code)
        return make_boxed_func(gm.forward)

    f = aot_function(lambda x: fs.softargmax_confidence(x, 0.5).entropy, fw_compiler=keep, bw_compiler=keep)
    f(torch.randn(1, 5, 2, 3, requires_grad=True)).sum().backward()
    assert "softargmax_confidence_backward" in graphs[-1] and "logsumexp" not in graphs[-1]


@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_eager_path_equals_registered_op(backend, monkeypatch):
    """Plain eager calls skip torch.library's dispatch (host time); they must compute exactly
    what the registered op computes, forward and backward, absent gradients included."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    V = extreme_V((2, 13, 3, 5), torch.float32).to(device())
    gs = [torch.randn(2, 3, 5, device=device()) for _ in range(4)]
    results = []
    for call in (lambda x: fs.softargmax_confidence(x, 0.5), lambda x: torch.ops.fastsweep.softargmax_confidence(x, 0.5)):
        x = V.clone().requires_grad_()
        o = call(x)
        (d_all,) = torch.autograd.grad(list(o[:4]), x, gs, retain_graph=True)
        (d_ent,) = torch.autograd.grad(o[3], x, gs[3])
        results.append((*o[:6], d_all, d_ent))
    for name, a, b in zip(NAMES + ("dV", "dV from entropy alone"), *results):
        assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)), name


def _penalty_grad(call, V, parameter=False):
    """The issue's case: a penalty on the gradient (create_graph=True), then its gradient."""
    x = torch.nn.Parameter(V.clone()) if parameter else V.clone().requires_grad_()
    o = call(x)
    (g,) = torch.autograd.grad(o.index.sum() + 0.5 * o.confidence.sum(), x, create_graph=True)
    return torch.autograd.grad(o.entropy.sum() + (g ** 2).sum(), x)[0]


PATHS = {
    "eager": lambda x: fs.softargmax_confidence(x, 0.5),
    "registered op": lambda x: SoftArgmaxOutput(*torch.ops.fastsweep.softargmax_confidence(x, 0.5)[:6]),
    # a Parameter is not a plain tensor: the public function hands it to the registered op
    "parameter": lambda x: fs.softargmax_confidence(x, 0.5),
}


@pytest.mark.parametrize("path", list(PATHS))
@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_double_backward_is_correct_on_every_path(path, backend, monkeypatch):
    """Under create_graph=True the backward is autograd through the reference, recomputed from
    V, on both paths: the gradient penalty's share is there (it vanished on the eager path, 0.088
    against 0.52, and the registered op raised)."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    dtype = torch.float64 if backend == "reference" else torch.float32
    V = torch.randn(1, 6, 2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).to(dtype)
    truth = _penalty_grad(lambda x: fs.reference.softargmax_confidence(x, 0.5), V.double())
    got = _penalty_grad(PATHS[path], V, parameter=path == "parameter")
    assert got.dtype == dtype
    X = V.double().clone().requires_grad_()
    (without_penalty,) = torch.autograd.grad(fs.reference.softargmax_confidence(X, 0.5).entropy.sum(), X)
    assert (truth - without_penalty).abs().max() > 0.1  # the penalty matters here
    assert torch.allclose(got.double(), truth, atol=1e-10 if dtype == torch.float64 else 2e-5)


def test_tracing_sees_the_registered_op():
    """make_fx (and so torch.export / AOTAutograd) records fastsweep::softargmax_confidence, not
    the kernels the eager path would run."""
    from torch.fx.experimental.proxy_tensor import make_fx

    gm = make_fx(lambda x: fs.softargmax_confidence(x, 0.5).index)(torch.randn(1, 4, 2, 3))
    assert "fastsweep.softargmax_confidence" in gm.code


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"V: expected shape \(B, D, H, W\)"):
        fs.softargmax_confidence(torch.randn(3, 4, 5))
    with pytest.raises(TypeError, match="V: expected a floating tensor"):
        fs.softargmax_confidence(torch.zeros(1, 3, 4, 5, dtype=torch.int32))
    with pytest.raises(ValueError, match="FASTSWEEP_BACKEND"):
        import os

        os.environ["FASTSWEEP_BACKEND"] = "cuda-please"
        try:
            fs.softargmax_confidence(torch.randn(1, 3, 4, 5))
        finally:
            del os.environ["FASTSWEEP_BACKEND"]


@requires_triton
def test_batch_is_folded_into_the_grid_x_axis():
    """B > 65535 (the y axis' limit) runs: the batch is folded into x; past x's 2^31 − 1 the
    launcher says so before any launch."""
    from fastsweep.kernels import confidence as K

    assert K._grid(1, 70000)({"BLOCK_P": 16}) == (70000,)
    assert K._grid(33, 3)({"BLOCK_P": 16}) == (9,)
    with pytest.raises(ValueError, match=r"V: batch 3000000 × 20000 pixels .* split the batch"):
        K._grid(20000, 3_000_000)({"BLOCK_P": 16})
    # the program → (batch, tile) split, where tiles per image do not divide the programs evenly
    V = ordinary_V((5, 3, 3, 7), torch.float32)
    with K._fwd.forcing({"BLOCK_P": 8, "BLOCK_D": 4}):
        out = K.softargmax_confidence_forward(V, 0.5)
    ref = fs.reference.softargmax_confidence(V, 0.5)
    assert torch.allclose(out[0], ref.index, atol=1e-5, equal_nan=True)


@requires_triton
def test_tile_key_tells_layouts_apart(monkeypatch):
    """Contiguous V and channels-last V (D innermost) are different problems for the tuner."""
    from fastsweep.kernels import confidence as K

    keys = []
    real = K._fwd.__call__

    monkeypatch.setattr(type(K._fwd), "__call__", lambda self, key, *a: keys.append(key) or real(key, *a))
    V = torch.randn(1, 6, 3, 4)
    K.softargmax_confidence_forward(V, 0.5)
    K.softargmax_confidence_forward(make_layout(V, "channels_last"), 0.5)
    assert keys[0] != keys[1] and "d_inner" in keys[1] and "w_inner" in keys[0]


# ---- the Triton kernel, under the interpreter on CPU (or on CUDA where there is one) ------------

DTYPES = [torch.float32, torch.float16, torch.bfloat16]
SHAPES = [(2, 13, 5, 7), (1, 1, 3, 3), (3, 20, 1, 9), (1, 48, 4, 6), (2, 8, 1, 1), (1, 3, 17, 2)]


def device():
    return "cuda" if torch.cuda.is_available() else "cpu"


def make_layout(V, layout):
    if layout == "contiguous":
        return V
    if layout == "channels_last":  # (B, H, W, D) storage: pixels not contiguous
        return V.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    if layout == "sliced":  # every other column of a wider tensor
        B, D, H, W = V.shape
        big = torch.full((B, D, H, 2 * W), math.nan, dtype=V.dtype, device=V.device)
        big[..., ::2] = V
        return big[..., ::2]
    raise ValueError(layout)


def autograd_dV(V, gs, lam=0.5):
    """dV by autograd through the pure-PyTorch reference in V's dtype (a peer of the op's
    backward formula): gradients ``gs`` of index, expectation, confidence, entropy (None: unused)."""
    x = V.detach().clone().requires_grad_()
    o = fs.reference.softargmax_confidence(x, lam)
    used = [(a, g.to(a.dtype)) for a, g in zip(o[:4], gs) if g is not None]
    return torch.autograd.grad([a for a, _ in used], x, [g for _, g in used])[0]


def check_kernels(V, lam=0.5, seed=0):
    """Forward outputs, then dV twice: end to end (each backward on its own forward's maps, judged
    at the magnitudes those float32 maps carry) and given one set of saved maps (strict)."""
    from fastsweep.kernels import confidence as K

    shape = V.shape
    out = K.softargmax_confidence_forward(V, lam)
    assert len(out) == 7
    for name, a in zip(NAMES + ("logsumexp_lo",), out):
        assert a.dtype == torch.float32 and a.shape == (shape[0], *shape[2:]), name
    for name, rep in confidence_forward_reports(out, V, lam).items():
        assert rep["ok"], (name, rep)
    g = torch.Generator().manual_seed(seed)
    gs = [torch.randn(shape[0], *shape[2:], generator=g).to(V.device) for _ in range(4)]
    dV = K.softargmax_confidence_backward(V, *confidence_saved_maps(out), *gs, lam)
    assert dV.dtype == V.dtype and dV.shape == V.shape
    tolerance_check("dV", dV, autograd_dV(V, gs, lam), autograd_dV(V.double(), gs, lam),
                    scale=confidence_dV_scale(V, gs, lam))
    if V.is_contiguous():  # the arithmetic does not depend on the layout, the addressing is checked above
        rep = confidence_check(V, lam, seed)["dV"]
        assert rep["ok"], rep
    return out, dV


@requires_triton
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "sliced"])
def test_triton_forward_backward_match_reference(dtype, shape, layout, nan_scratch):
    V = make_layout(ordinary_V(shape, dtype, seed=zlib.crc32(repr((shape, layout)).encode())).to(device()), layout)
    B, D, H, W = shape
    assert layout == "contiguous" or not V.is_contiguous() or D == 1 or H * W == 1 or W == 1
    out, dV = check_kernels(V)
    assert not any(torch.isnan(o).any() for o in out) and not torch.isnan(dV).any()  # nothing unwritten


@requires_triton
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(2, 13, 5, 7), (1, 48, 4, 6)])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_triton_extreme_pixels_match_reference(dtype, shape, layout, nan_scratch):
    V = make_layout(extreme_V(shape, dtype, seed=zlib.crc32(repr((shape, layout)).encode())).to(device()), layout)
    out, dV = check_kernels(V)
    live = V.amax(1) > -math.inf
    assert torch.isfinite(out[0][live]).all() and torch.isnan(out[0][~live]).all()


INTERPRET_TILES = [{"BLOCK_P": 8, "BLOCK_D": 4}, {"BLOCK_P": 16, "BLOCK_D": 8}, {"BLOCK_P": 4, "BLOCK_D": 16}]


@requires_triton
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", ["masked_prefix", "extreme_jumps", "nonfinite", "large"])
def test_triton_adversarial_cases_every_tile(case, dtype):
    """Issue 12's adversarial inputs (fastsweep.testing.confidence_cases), with each of several
    tiles forced, so that prefixes and jumps fall on both sides of every chunk boundary: a
    masked prefix leaves no trace (defect 1: NaN once BLOCK_D hypotheses were masked); ±big
    jumps between chunks stay finite and +inf/NaN responses give NaN as the reference does
    (defect 5); dV at |V| up to 1e8 is as exact as the reference's (defect 4)."""
    from fastsweep.kernels import confidence as K

    V = confidence_cases(37, [t["BLOCK_D"] for t in INTERPRET_TILES], dtype)[case].to(device())
    for tile in INTERPRET_TILES:
        with K._fwd.forcing(tile), K._bwd.forcing(tile):
            reps = confidence_check(V)
        bad = {k: r for k, r in reps.items() if not r["ok"]}
        assert not bad, (tile, bad)


@requires_triton
def test_triton_masked_prefix_is_finite_and_exact():
    """Defect 1 as the issue found it: 20 hypotheses at about −120, the first 8 masked."""
    from fastsweep.kernels import confidence as K

    V = torch.randn(1, 20, 1, 3, generator=torch.Generator().manual_seed(0)) - 120
    V[:, :8] = -math.inf
    out = K.softargmax_confidence_forward(V.to(device()), 0.5)
    ref64 = fs.reference.softargmax_confidence(V.double(), 0.5)
    assert torch.isfinite(out[0]).all()
    assert torch.allclose(out[0].cpu().double(), ref64.index, atol=1e-4)
    assert masked_prefixes(20, [8]) == [1, 7, 8, 9, 15, 16, 17, 19]


@requires_triton
def test_triton_backward_at_large_V_is_relative():
    """Defect 4: one logit at 1e4 (error 1.6e-3 before), 1e8 (15.7 on gradients of 1.3), given
    the same saved maps as the references; bfloat16 ±3e38 gives finite dV (NaN before)."""
    from fastsweep.kernels import confidence as K

    for big in (1e4, 1e8):
        V = torch.randn(1, 24, 3, 5, generator=torch.Generator().manual_seed(2))
        V[0, 5, 1, 2], V[0, 6, 1, 2] = big, big - 1.5
        rep = confidence_check(V.to(device()))["dV"]
        assert rep["ok"] and rep["max_err"] < 1e-5, rep
    V = torch.randn(1, 12, 2, 3).to(torch.bfloat16)
    V[0, :6, 0, 0], V[0, 6:, 0, 0] = -3e38, 3e38
    V[0, 3, 1, 1], V[0, 4, 1, 1] = 3e38, -3e38
    V = V.to(device())
    out = K.softargmax_confidence_forward(V, 0.5)
    gs = [torch.full((1, 2, 3), x, device=V.device) for x in (0.7, 2.0, 0.3, -1.0)]
    dV = K.softargmax_confidence_backward(V, *confidence_saved_maps(out), *gs, 0.5)
    assert torch.isfinite(dV).all()
    ref = fs.reference.confidence.softargmax_confidence_forward(V, 0.5)
    dref = fs.reference.softargmax_confidence_backward(V, *confidence_saved_maps(ref), *gs, 0.5)
    assert torch.allclose(dV.float(), dref.float(), rtol=2 ** -7, atol=1e-6)  # a bfloat16 unit


@requires_triton
def test_triton_plus_inf_gives_nan_like_the_reference(nan_scratch):
    """Defect 5: +inf gave NaN ℓ and NaN dV in the kernel, +inf and finite dV in the reference.
    Now both: the pixel's six outputs and dV NaN; the other pixels untouched."""
    from fastsweep.kernels import confidence as K

    V = torch.randn(1, 12, 2, 3, device=device())
    V[0, 3, 0, 0] = math.inf
    out = K.softargmax_confidence_forward(V, 0.5)
    ref = fs.reference.softargmax_confidence(V, 0.5)
    gs = [torch.randn(1, 2, 3, device=V.device) for _ in range(4)]
    dV = K.softargmax_confidence_backward(V, *confidence_saved_maps(out), *gs, 0.5)
    for name, a, r in zip(NAMES, out, ref):
        assert torch.isnan(a[0, 0, 0]) and torch.isnan(r[0, 0, 0]), name
        assert torch.isfinite(a.flatten()[1:]).all(), name
    assert torch.isnan(dV[0, :, 0, 0]).all() and torch.isfinite(dV.flatten(2)[..., 1:]).all()


@requires_triton
@pytest.mark.parametrize("present", [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1), (1, 0, 1, 1)])
def test_triton_backward_skips_missing_gradients(present, nan_scratch):
    """A None gradient is not read (its output took no part in the loss) and counts as zero."""
    from fastsweep.kernels import confidence as K

    V = ordinary_V((2, 13, 5, 7), torch.float32, seed=7).to(device())
    out = K.softargmax_confidence_forward(V, 0.5)
    g = [torch.randn(2, 5, 7, device=V.device) if p else None for p in present]
    dV = K.softargmax_confidence_backward(V, *confidence_saved_maps(out), *g, 0.5)
    tolerance_check("dV", dV, autograd_dV(V, g), autograd_dV(V.double(), g), scale=confidence_dV_scale(V, g))


@requires_triton
def test_triton_all_masked_pixel_gives_nan(nan_scratch):
    from fastsweep.kernels import confidence as K

    V = torch.randn(1, 5, 2, 3, device=device())
    V[0, :, 1, 2] = -math.inf
    out = K.softargmax_confidence_forward(V, 0.5)
    ref = fs.reference.softargmax_confidence(V, 0.5)
    for name, a, r in zip(NAMES, out, ref):
        assert max_err(a, r) < 1e-5, name
    assert out[5][0, 1, 2] == -math.inf and torch.isnan(out[0][0, 1, 2])


@requires_triton
def test_backend_switch_runs_triton_through_the_op(monkeypatch):
    """FASTSWEEP_BACKEND=triton sends CPU tensors through the kernel, forward and backward."""
    import fastsweep.kernels.confidence as K

    calls = []
    fwd, bwd = K.softargmax_confidence_forward, K.softargmax_confidence_backward
    monkeypatch.setattr(K, "softargmax_confidence_forward", lambda *a: calls.append("fwd") or fwd(*a))
    monkeypatch.setattr(K, "softargmax_confidence_backward", lambda *a: calls.append("bwd") or bwd(*a))
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    V = torch.randn(2, 11, 3, 5, device=device(), requires_grad=True)
    o = fs.softargmax_confidence(V, 0.5)
    (o.index.sum() + o.confidence.sum() + o.entropy.sum()).backward()
    assert calls == ["fwd", "bwd"]
    monkeypatch.setenv("FASTSWEEP_BACKEND", "reference")
    V2 = V.detach().clone().requires_grad_()
    o2 = fs.softargmax_confidence(V2, 0.5)
    (o2.index.sum() + o2.confidence.sum() + o2.entropy.sum()).backward()
    assert calls == ["fwd", "bwd"]
    assert torch.allclose(o.index, o2.index, atol=1e-5) and torch.allclose(V.grad, V2.grad, atol=1e-5)


@requires_triton
@pytest.mark.filterwarnings("ignore:Input #0 requires gradient and is not a double")  # float32 on purpose
def test_triton_gradcheck_float32(monkeypatch):
    """The float64 gradcheck's twin through the Triton backend: float32 finite differences of the
    kernel's own forward against its backward (float32 needs eps 1e-2 and a 1e-2 tolerance)."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", "triton")
    V = torch.randn(1, 5, 2, 3, generator=torch.Generator().manual_seed(4)).to(device()).requires_grad_()

    def f(x):
        o = fs.softargmax_confidence(x, 0.5)
        return o.index, o.expectation, o.confidence, o.entropy

    assert torch.autograd.gradcheck(f, (V,), eps=1e-2, atol=1e-2, rtol=1e-2)


@pytest.mark.parametrize("which", ["index", "confidence", "entropy"])
@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_backward_with_unused_outputs(which, backend, monkeypatch):
    """Outputs that take no part in the loss send no gradient (None), not zeros: in float64
    through the reference, in float32 through the kernels."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    dtype = torch.float64 if backend == "reference" else torch.float32
    V = torch.randn(2, 5, 3, 4, dtype=dtype, device=device(), requires_grad=True)
    getattr(fs.softargmax_confidence(V, 0.5), which).sum().backward()
    grads = {}
    for dt in (dtype, torch.float64):
        X = V.detach().to(dt).requires_grad_()
        getattr(fs.reference.softargmax_confidence(X, 0.5), which).sum().backward()
        grads[dt] = X.grad
    if dtype == torch.float64:
        assert torch.allclose(V.grad, grads[dtype], atol=1e-12)
    else:
        ones = torch.ones(2, 3, 4, device=V.device)
        g = [ones if n == which else None for n in ("index", "expectation", "confidence", "entropy")]
        tolerance_check("dV", V.grad, grads[dtype], grads[torch.float64], scale=confidence_dV_scale(V.detach(), g))
