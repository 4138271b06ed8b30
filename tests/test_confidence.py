import math
import zlib

import pytest
import torch

import fastsweep as fs
from conftest import max_err, requires_triton, tolerance_check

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


def awkward_V(shape, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    V = torch.randn(shape, generator=g, dtype=torch.float64) * 3
    B, D, H, W = shape
    if D > 2:
        V[0, 1, 0, :] = -math.inf  # masked hypotheses
        V[:, ::3, -1, -1] = -math.inf
        V[-1, :, 0, -1] = 1e4  # huge logits: a flat maximum
        V[-1, D // 2, 0, 0] = 1e4
        V[-1, :, -1, 0] = -1e4
    return V.to(dtype)


@pytest.mark.parametrize("shape", [(2, 7, 3, 5), (1, 1, 2, 3), (3, 20, 1, 4)])
def test_reference_equals_definitions(shape):
    V = awkward_V(shape)
    out = fs.reference.softargmax_confidence(V, 0.5)
    # ĥ = ℓ − v̂ cancels two numbers of the logits' size (1e4): float64 rounding at that scale
    atol = 1e-12 * float(V[V.isfinite()].abs().max())
    for name, a, b in zip(NAMES, out, long_way(V, 0.5)):
        assert torch.isfinite(a).all(), name
        assert torch.allclose(a, b, rtol=1e-10, atol=max(atol, 1e-12)), name


def test_all_masked_pixel_is_nan():
    V = torch.randn(1, 4, 2, 2)
    V[0, :, 1, 1] = -math.inf
    for o in fs.reference.softargmax_confidence(V):
        assert torch.isnan(o[0, 1, 1]) or torch.isinf(o[0, 1, 1])
        assert torch.isfinite(o[0, 0, 0])


def test_reference_gradcheck_and_spec_backward():
    V = awkward_V((2, 6, 3, 4), seed=1).clamp(-30, 30).requires_grad_()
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
    out = fs.reference.softargmax_confidence(V.detach(), 0.7)
    spec = fs.reference.softargmax_confidence_backward(V.detach(), out.index, out.expectation, out.confidence,
                                                       out.logsumexp, *gs, 0.7)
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


@pytest.mark.parametrize("backend", ["reference", pytest.param("triton", marks=requires_triton)])
def test_eager_path_equals_registered_op(backend, monkeypatch):
    """Plain eager calls skip torch.library's dispatch (host time); they must compute exactly
    what the registered op computes, forward and backward, absent gradients included."""
    monkeypatch.setenv("FASTSWEEP_BACKEND", backend)
    V = awkward_V((2, 13, 3, 5), torch.float32).to(device())
    gs = [torch.randn(2, 3, 5, device=device()) for _ in range(4)]
    results = []
    for call in (lambda x: fs.softargmax_confidence(x, 0.5), lambda x: torch.ops.fastsweep.softargmax_confidence(x, 0.5)):
        x = V.clone().requires_grad_()
        o = call(x)
        (d_all,) = torch.autograd.grad(list(o[:4]), x, gs, retain_graph=True)
        (d_ent,) = torch.autograd.grad(o[3], x, gs[3])
        results.append((*o, d_all, d_ent))
    for name, a, b in zip(NAMES + ("dV", "dV from entropy alone"), *results):
        assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)), name


def test_eager_path_refuses_double_backward():
    x = torch.randn(1, 4, 2, 3, dtype=torch.float64, requires_grad=True)
    o = fs.softargmax_confidence(x, 0.5)
    (g,) = torch.autograd.grad(o.index.sum(), x, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(g.sum(), x)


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


@requires_triton
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "sliced"])
def test_triton_forward_backward_match_reference(dtype, shape, layout, nan_scratch):
    from fastsweep.kernels import confidence as K

    V = make_layout(awkward_V(shape, dtype, seed=zlib.crc32(repr((shape, layout)).encode())).to(device()), layout)
    B, D, H, W = shape
    assert layout == "contiguous" or not V.is_contiguous() or D == 1 or H * W == 1 or W == 1
    lam = 0.5
    out = K.softargmax_confidence_forward(V, lam)
    ref_same = fs.reference.softargmax_confidence(V, lam)
    ref64 = fs.reference.softargmax_confidence(V.double(), lam)
    for name, a, r, r64 in zip(NAMES, out, ref_same, ref64):
        assert a.dtype == torch.float32 and a.shape == r64.shape
        assert not torch.isnan(a).any() or torch.isnan(r64).any(), f"{name}: unwritten (NaN) element"
        tolerance_check(name, a, r, r64)
    g = [torch.randn(shape[0], shape[2], shape[3], device=V.device) for _ in range(4)]
    dV = K.softargmax_confidence_backward(V, out[0], out[1], out[2], out[5], *g, lam)
    assert dV.dtype == dtype and dV.shape == V.shape and not torch.isnan(dV).any()
    dref = fs.reference.softargmax_confidence_backward(V, ref_same.index, ref_same.expectation, ref_same.confidence,
                                                      ref_same.logsumexp, *g, lam)
    d64 = fs.reference.softargmax_confidence_backward(V.double(), ref64.index, ref64.expectation, ref64.confidence,
                                                     ref64.logsumexp, *[x.double() for x in g], lam)
    tolerance_check("dV", dV, dref, d64)


@requires_triton
@pytest.mark.parametrize("present", [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1), (1, 0, 1, 1)])
def test_triton_backward_skips_missing_gradients(present, nan_scratch):
    """A None gradient is not read (its output took no part in the loss) and counts as zero."""
    from fastsweep.kernels import confidence as K

    V = awkward_V((2, 13, 5, 7), torch.float32, seed=7).to(device())
    out = K.softargmax_confidence_forward(V, 0.5)
    g = [torch.randn(2, 5, 7, device=V.device) if p else None for p in present]
    dV = K.softargmax_confidence_backward(V, out[0], out[1], out[2], out[5], *g, 0.5)
    ref64 = fs.reference.softargmax_confidence(V.double(), 0.5)
    dense = [torch.zeros(2, 5, 7, dtype=torch.float64, device=V.device) if x is None else x.double() for x in g]
    d64 = fs.reference.softargmax_confidence_backward(V.double(), ref64.index, ref64.expectation, ref64.confidence,
                                                     ref64.logsumexp, *dense, 0.5)
    ref = fs.reference.softargmax_confidence(V, 0.5)
    dref = fs.reference.softargmax_confidence_backward(V, ref.index, ref.expectation, ref.confidence, ref.logsumexp,
                                                      *g, 0.5)
    tolerance_check("dV", dV, dref, d64)


@requires_triton
def test_triton_all_masked_pixel_gives_nan(nan_scratch):
    from fastsweep.kernels import confidence as K

    V = torch.randn(1, 5, 2, 3, device=device())
    V[0, :, 1, 2] = -math.inf
    out = K.softargmax_confidence_forward(V, 0.5)
    ref = fs.reference.softargmax_confidence(V, 0.5)
    for name, a, r in zip(NAMES, out, ref):
        assert max_err(a, r) < 1e-5, name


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


@pytest.mark.parametrize("which", ["index", "confidence", "entropy"])
def test_backward_with_unused_outputs(which):
    """Outputs that take no part in the loss send no gradient (None), not zeros."""
    V = torch.randn(2, 5, 3, 4, dtype=torch.float64, requires_grad=True)
    getattr(fs.softargmax_confidence(V, 0.5), which).sum().backward()
    V2 = V.detach().clone().requires_grad_()
    getattr(fs.reference.softargmax_confidence(V2, 0.5), which).sum().backward()
    assert torch.allclose(V.grad, V2.grad, atol=1e-12)
