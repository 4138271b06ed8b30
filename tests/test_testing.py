"""The tolerance rule (fastsweep.testing) must be able to fail: an error far below the old
whole-tensor bound, at one ordinary pixel, is caught; at every magnitude, an error just above the
allowance fails and a result within rounding passes."""

import math

import pytest
import torch

import fastsweep as fs
from conftest import requires_triton
from fastsweep.testing import (REL_FLOOR, confidence_dV_scale, confidence_scales, max_err, tolerance_check,
                               tolerance_report)

NAMES = ("index", "expectation", "confidence", "entropy", "prob_at_index")
SHAPE = (2, 24, 9, 13)
PIXEL = (0, 2, 6)  # an ordinary pixel (no masked or extreme logit), every output above 0.15 in size
U = 2.0 ** -23  # one float32 unit


def float32_peer(V):
    """softargmax_confidence in float32 through torch.softmax: an independent float32 computation
    with its own rounding, standing in for a kernel."""
    X = V.float()
    P = torch.softmax(X, dim=1)
    D = X.shape[1]
    d = torch.arange(D, dtype=X.dtype).view(1, D, 1, 1)
    index = (d * P).sum(1)
    lse = torch.logsumexp(X, 1)
    live = P > 0  # masked (−inf) hypotheses add nothing, not −inf·0
    expectation = torch.where(live, X * P, 0.0).sum(1)
    entropy = -torch.where(live, P * torch.log_softmax(X, 1), 0.0).sum(1)
    prob = fs.reference.confidence.prob_at(P, index)
    return index, expectation, torch.sigmoid(0.5 * expectation), entropy, prob


def realistic_V():
    V = torch.randn(SHAPE, generator=torch.Generator().manual_seed(3)) * 3
    V[0, :, 0, 0] = 1e4  # a flat extreme pixel: it must not widen the bound elsewhere
    V[0, :5, 1, 1] = -math.inf
    return V


def realistic(kind):
    """(outputs, float32 reference, float64 reference, scales) of realistic_V."""
    V = realistic_V()
    ref = fs.reference.softargmax_confidence(V, 0.5)
    ref64 = fs.reference.softargmax_confidence(V.double(), 0.5)
    if kind == "kernel":
        from fastsweep.kernels import confidence as K

        out = K.softargmax_confidence_forward(V, 0.5)
    else:
        out = float32_peer(V)
    sc = confidence_scales(V, 0.5)
    return out, ref, ref64, [sc[n] for n in NAMES]


@pytest.mark.parametrize("kind", ["float32 peer", pytest.param("kernel", marks=requires_triton)])
@pytest.mark.parametrize("which", range(len(NAMES)))
def test_one_pixel_error_of_1e4_relative_fails(kind, which):
    out, ref, ref64, scales = realistic(kind)
    name, a, r, r64, s = NAMES[which], out[which], ref[which], ref64[which], scales[which]
    tolerance_check(name, a, r, r64, scale=s)  # passes as computed
    bad = a.clone()
    bad[PIXEL] += 1e-4 * r64[PIXEL].abs()
    # (the old whole-tensor bound, twice the reference's largest error plus a floor at the largest
    # value, accepted this for the expectation: the flat 1e4 pixel's rounding excused it)
    with pytest.raises(AssertionError, match=rf"{name}: error .* at \(0, 2, 6\)"):
        tolerance_check(name, bad, r, r64, scale=s)


def test_one_bad_reference_pixel_excuses_no_other():
    """The issue's case: the float32 reference off by 1.0 at one (extreme) pixel let an entropy
    error of 1.0 pass at an ordinary one. Per element, each pixel has its own allowance."""
    out, ref, ref64, scales = realistic("float32 peer")
    r = ref[3].clone()
    r[0, 0, 0] += 1.0  # the reference's own error at another pixel
    tolerance_check("entropy", out[3], r, ref64[3], scale=scales[3])
    bad = out[3].clone()
    bad[PIXEL] += 1e-4 * ref64[3][PIXEL]
    with pytest.raises(AssertionError, match=r"entropy: error .* at \(0, 2, 6\)"):
        tolerance_check("entropy", bad, r, ref64[3], scale=scales[3])
    worse = out[3].clone()
    worse[0, 0, 0] += 1.9  # within twice the reference's error there
    tolerance_check("entropy", worse, r, ref64[3], scale=scales[3])


@pytest.mark.parametrize("size", [3e-5, 3e-3, 0.3, 30.0, 3e6])
def test_relative_at_every_magnitude(size):
    """Issue 16 item 8: below magnitude 1 the allowance was absolute (32·2⁻²³): a 10 % error at
    3e-5 and 1e-3 relative at 3e-3 passed. Now at every size: a result rounded as the reference
    is passes, 16 float32 units pass, 64 units (just above 2·e_ref + eps + 32 units) fail."""
    g = torch.Generator().manual_seed(0)
    r64 = size * (1 + torch.rand(200, dtype=torch.float64, generator=g))
    r64[::2] *= -1
    r32 = r64.float()
    tolerance_check("x", r32.clone(), r32, r64)
    tolerance_check("x", (r64 * (1 + 16 * U)).float(), r32, r64)
    for rel in (64 * U, 1e-3, 0.1):
        bad = r32.clone()
        bad[7] = float(r64[7] * (1 + rel))
        with pytest.raises(AssertionError, match=r"x: error .* at \(7,\)"):
            tolerance_check("x", bad, r32, r64)


def test_zero_is_exact_and_judged_by_its_scale():
    """Issue 16 items 8 and 10: ``floor=0`` (documented "purely relative") rejected an exact 0
    (0/0 = NaN), while the default floor of 1 let 1e-6 pass at a value that is 0. Now the rule is
    relative everywhere without a floor: an exact 0 passes (ratio 0), the dtype's subnormal
    spacing is the one absolute allowance, and an error at a 0 is judged by what the value is
    made from (``scale=``, e.g. the two terms of a cancelling difference)."""
    r64 = torch.tensor([0.0, 0.0, 2.0**-100, -(2.0**-128), 2.0**-149, 1.0], dtype=torch.float64)
    exact = r64.float()  # every value a float32: exact
    rep = tolerance_report(exact, exact, r64)
    assert rep["ok"] and rep["worst_ratio"] == 0.0
    near = exact.clone()
    near[0] = 2.0**-149  # one subnormal spacing: two roundings may land on neighbours
    near[3] = -(2.0**-128) + 2.0**-149
    tolerance_check("x", near, exact, r64)
    for i, wrong in ((0, 1e-30), (1, -1e-7), (2, 2.0**-100 * (1 + 2.0**-16))):
        bad = exact.clone()
        bad[i] = wrong
        with pytest.raises(AssertionError, match=rf"x: error .* at \({i},\)"):
            tolerance_check("x", bad, exact, r64)
    # a difference of two numbers of size 1 that float64 computes as 0: a float32 result of a
    # few units of 1 is exact to its rounding; the scale (|a| + |b| = 2) says so
    a = torch.tensor([1 / 3, 0.1, 0.7], dtype=torch.float64)
    b = a + torch.tensor([0.0, 1e-17, 0.0], dtype=torch.float64)
    diff32 = a.float() * 3 - b.float() * 3  # 0 or a unit of 1 in float32
    ref64 = a * 3 - b * 3
    tolerance_check("a - b", diff32, diff32, ref64, scale=(a.abs() + b.abs()) * 3)
    with pytest.raises(AssertionError, match=r"a - b: error"):
        tolerance_check("a - b", diff32 + 1e-5, diff32, ref64, scale=(a.abs() + b.abs()) * 3)


def test_dims_share_the_scale_never_the_reference_error():
    """Issue 16 item 9: with dims=(1,), one element's large reference error widened the bound
    of all D elements of its pixel. Now the reference's error is per element whatever dims say;
    dims share only the scale, for outputs whose every element is made from the whole group:
    the components of a rotated unit vector are rounded to the vector's size, 1."""
    g = torch.Generator().manual_seed(1)
    r64 = torch.rand(1, 6, 1, 2, dtype=torch.float64, generator=g) + 0.5
    r32 = r64.float()
    ref = r32.clone()
    ref[0, 0, 0, 0] += 1.0  # the same-dtype reference far off at one element
    bad = r32.clone()
    bad[0, 3, 0, 0] = float(r64[0, 3, 0, 0] * (1 + 1e-3))
    tolerance_check("v", r32.clone(), ref, r64, dims=(1,))
    with pytest.raises(AssertionError, match=r"v: error .* at \(0, 3, 0, 0\)"):
        tolerance_check("v", bad, ref, r64, dims=(1,))
    # the legitimate use: unit vectors rotated in float32 onto the y axis, x and z cancelling
    # to a few units of 1 (float64: ~1e-17): relative to the vector's size they are exact
    R = torch.linalg.qr(torch.randn(4, 3, 3, dtype=torch.float64, generator=g))[0]
    v64 = R.transpose(1, 2) @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    w64 = (R @ v64[..., None])[..., 0]  # (4, 3)
    w32 = (R.float() @ v64.float()[..., None])[..., 0]
    assert w64[:, 0].abs().max() < 1e-15 and w32[:, 0].abs().max() > 1e-9
    peer = w32 + 4 * U * torch.tensor([1.0, 0.0, -1.0])  # a kernel 4 units of 1 away from the reference
    assert not tolerance_report(peer, w32, w64)["ok"]  # per component: far off
    tolerance_check("w", peer, w32, w64, dims=1)
    with pytest.raises(AssertionError, match=r"w: error .* at \(2, 0\)"):
        tolerance_check("w", peer + torch.tensor([[0.0] * 3, [0.0] * 3, [1e-5, 0, 0], [0.0] * 3]), w32, w64, dims=1)


def test_dims_int_and_sequence_agree():
    """Issue 16 item 11: dims=0 was silently ignored and dims=1 raised. Ints, negative ints and
    sequences mean the same dimensions; anything else is a one-line error naming dims."""
    r64 = torch.tensor([[1e-6, 1.0], [2e-6, 3.0]], dtype=torch.float64)
    out = (r64 + torch.tensor([[1e-9, 0.0], [0.0, 0.0]], dtype=torch.float64)).float()  # 1e-3 relative
    r32 = r64.float()
    assert not tolerance_report(out, r32, r64)["ok"]
    # the column's scale (dim 0) does not cover element (0, 0); the row's (dim 1) does
    for dims in (0, (0,), [0], -2, (-2,)):
        assert not tolerance_report(out, r32, r64, dims=dims)["ok"], dims
    reps = [tolerance_report(out, r32, r64, dims=d) for d in (1, (1,), [1], -1, (1, -1), (0, 1))]
    assert all(r["ok"] for r in reps)
    assert len({r["worst_ratio"] for r in reps[:5]}) == 1
    for dims, err, match in ((2, ValueError, r"dims: dimension 2 is out of range for a 2-D tensor"),
                             ((0, -3), ValueError, r"dims: dimension -3 is out of range"),
                             ("1", TypeError, r"dims: expected an int or a sequence of ints, got '1'"),
                             (1.0, TypeError, r"dims: expected an int"), (True, TypeError, r"dims: expected an int"),
                             ((0, 1.5), TypeError, r"dims: expected an int")):
        with pytest.raises(err, match=match):
            tolerance_check("x", out, r32, r64, dims=dims)


def spec_dV_setup(seed=5):
    V = torch.randn(SHAPE, generator=torch.Generator().manual_seed(seed)) * 3
    V[0, :, 0, 0] = 1e4
    gs = [torch.randn(SHAPE[0], *SHAPE[2:], generator=torch.Generator().manual_seed(seed + i)) for i in range(4)]
    o = fs.reference.confidence.softargmax_confidence_forward(V.double(), 0.5)
    lse = o[5].float()
    saved = [o[0].float(), o[3].float(), o[2].float(), lse, (o[5] - lse.double()).float()]

    def spec_dV(X):  # SPEC §2.2's backward formula, as the reference writes it
        return fs.reference.softargmax_confidence_backward(X, *[t.to(X.dtype) for t in saved],
                                                           *[g.to(X.dtype) for g in gs], 0.5)

    # a float32 peer with its own rounding: the bracket regrouped, P from the saved pair
    index, ent, c, lse, lo = (t[:, None] for t in saved)
    gd, gv, gc, gh = (g[:, None] for g in gs)
    gv = gv + 0.5 * c * (1 - c) * gc
    k = torch.arange(SHAPE[1], dtype=torch.float32).view(1, -1, 1, 1)
    log_p = (V - lse) - lo
    peer = torch.exp(log_p) * (gd * (k - index) + gv + (gv - gh) * (log_p + ent))
    return V, gs, spec_dV(V.double()), spec_dV(V), peer


def test_dV_rule_is_per_element():
    """Issue 16 item 9 for dV (B, D, H, W): with dims=(1,) a pixel's D gradients shared its
    largest scale, so a 1e-3 error at a hypothesis of small P_k passed. Now every element is
    judged at its own P_k-weighted scale (confidence_dV_scale): the backward is given the saved
    float32 maps (the forward's error is the forward checks' business)."""
    V, gs, d64, d32, peer = spec_dV_setup()
    scale = confidence_dV_scale(V, gs, 0.5, given_maps=True)
    tolerance_check("dV", peer, d32, d64, scale=scale)
    pix = d64[1, :, 4, 7]
    for k in (int(pix.abs().argmax()), int(torch.where(pix.abs() > 1e-6, pix.abs(), math.inf).argmin())):
        assert d64[1, k, 4, 7].abs() < 0.1 * pix.abs().max() or k == int(pix.abs().argmax())
        bad = peer.clone()
        bad[1, k, 4, 7] += 1e-3 * d64[1, k, 4, 7].abs()
        with pytest.raises(AssertionError, match=rf"dV: error .* at \(1, {k}, 4, 7\)"):
            tolerance_check("dV", bad, d32, d64, scale=scale)
    # the per-element scale is the element's own, not its pixel's: the small element's is
    # far below the pixel's largest
    s = scale[1, :, 4, 7]
    assert s.min() < 1e-3 * s.max()


def test_nan_and_inf_patterns():
    r64 = torch.tensor([1.0, math.nan, math.inf, -math.inf], dtype=torch.float64)
    same = torch.tensor([1.0, math.nan, math.inf, -math.inf])
    assert tolerance_check("x", same.clone(), same, r64) == 0.0  # equal ±inf is no error
    with pytest.raises(AssertionError, match="x: NaN pattern differs"):
        tolerance_check("x", torch.tensor([1.0, 0.0, math.inf, -math.inf]), same, r64)
    with pytest.raises(AssertionError, match="x: NaN pattern differs"):
        tolerance_check("x", torch.tensor([math.nan, math.nan, math.inf, -math.inf]), same, r64)
    with pytest.raises(AssertionError, match="x: error inf"):
        tolerance_check("x", torch.tensor([1.0, math.nan, 3e38, -math.inf]), same, r64)
    # a same-dtype reference that is itself off by inf excuses nothing
    with pytest.raises(AssertionError, match="x: error"):
        tolerance_check("x", torch.tensor([2.0, math.nan, math.inf, -math.inf]),
                        torch.tensor([math.inf, math.nan, math.inf, -math.inf]), r64)
    assert max_err(torch.tensor([1.0, math.inf]), torch.tensor([1.5, math.inf])) == 0.5


def test_report_names_the_worst_element():
    r64 = torch.linspace(1, 2, 10, dtype=torch.float64)
    out = r64.float().clone()
    out[6] += 1e-3
    rep = tolerance_report(out, r64.float(), r64)
    assert not rep["ok"] and rep["worst_index"] == (6,) and rep["worst_ratio"] > 10
    assert tolerance_report(r64.float(), r64.float(), r64)["ok"]
    assert REL_FLOOR == 32 * U


def test_parameter_gradient_scales_are_sums_of_absolute_terms():
    """Σ|terms| of each parameter's gradient, checked against the sums written out: a 1x1
    convolution's weight Σ|g_o||x_i| over pixels, its bias Σ|g_o|; a training-mode BatchNorm's
    weight Σ|g||x̂|, its bias Σ|g|; and a module called twice adds both calls' terms."""
    from fastsweep.testing import parameter_gradient_scales

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 4, 1).double()
    bn = torch.nn.BatchNorm2d(4).double()
    x = torch.randn(2, 3, 5, 6, dtype=torch.float64)
    grads, scales = parameter_gradient_scales(torch.nn.Sequential(conv, bn),
                                              lambda m: (m(x) ** 3).sum() + 0.5 * conv(x).sum())
    y = conv(x).detach().requires_grad_()
    z = bn(y)
    mean, var = y.mean((0, 2, 3), keepdim=True), y.var((0, 2, 3), unbiased=False, keepdim=True)
    x_hat = (y - mean) / torch.sqrt(var + bn.eps)
    g_bn = 3 * z.detach() ** 2  # the gradient reaching bn's output
    g_conv = torch.autograd.grad((z ** 3).sum(), y)[0]  # ... and conv's, on the first call
    torch.testing.assert_close(scales[2], (g_bn * x_hat.abs()).sum((0, 2, 3)).detach())
    torch.testing.assert_close(scales[3], g_bn.sum((0, 2, 3)))
    # the second call's output gradient is 0.5 everywhere
    w_terms = torch.einsum("nohw,nihw->oi", g_conv.abs(), x.abs()) + 0.5 * x.abs().sum((0, 2, 3))
    torch.testing.assert_close(scales[0], w_terms.view_as(conv.weight))
    torch.testing.assert_close(scales[1], g_conv.abs().sum((0, 2, 3)) + 0.5 * 2 * 5 * 6)
    assert all((s >= g.abs() - 1e-12).all() for s, g in zip(scales, grads))  # |Σ t| <= Σ |t|
    assert (scales[1] > 10 * grads[1].abs()).all()  # a bias before BatchNorm: terms that cancel


def test_outputs_rule_judges_worst_against_worst():
    """fastsweep.testing.outputs_check, the whole network's outputs computed two ways: an element
    where the same-dtype reference is accidentally exact excuses nothing and condemns nothing
    (the worst errors are compared); an error past twice the reference's worst fails, one within
    it passes; a NaN where the float64 run has none fails."""
    from fastsweep.testing import outputs_check

    g = torch.Generator().manual_seed(0)
    r64 = torch.rand(4, 64, 256, generator=g, dtype=torch.float64) * 31
    ref = r64 + torch.randn(r64.shape, generator=g, dtype=torch.float64) * 1e-6  # the reference's rounding
    out = r64 + torch.randn(r64.shape, generator=g, dtype=torch.float64) * 1e-6  # another path's
    ref[0, 0, 0] = r64[0, 0, 0]  # exact there by luck: the other path's ordinary error there is fine
    worst = outputs_check("index", out.float(), ref.float(), r64)
    assert worst > 0
    bad = out.clone()
    bad[1, 2, 3] += 3 * worst
    with pytest.raises(AssertionError, match=r"index: worst error .* > 2 x"):
        outputs_check("index", bad.float(), ref.float(), r64)
    nan = out.clone()
    nan[0, 1, 1] = float("nan")
    with pytest.raises(AssertionError, match="NaN pattern of the output"):
        outputs_check("index", nan.float(), ref.float(), r64)
