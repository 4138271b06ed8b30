"""The tolerance rule (fastsweep.testing) must be able to fail: an error far below the old
whole-tensor bound, at one ordinary pixel, is caught."""

import math

import pytest
import torch

import fastsweep as fs
from conftest import requires_triton
from fastsweep.testing import max_err, tolerance_check, tolerance_report

NAMES = ("index", "expectation", "confidence", "entropy", "prob_at_index")
SHAPE = (2, 24, 9, 13)
PIXEL = (0, 2, 6)  # an ordinary pixel (no masked or extreme logit), every output above 0.15 in size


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


def realistic(kind):
    V = torch.randn(SHAPE, generator=torch.Generator().manual_seed(3)) * 3
    V[0, :, 0, 0] = 1e4  # a flat extreme pixel: it must not widen the bound elsewhere
    V[0, :5, 1, 1] = -math.inf
    ref = fs.reference.softargmax_confidence(V, 0.5)
    ref64 = fs.reference.softargmax_confidence(V.double(), 0.5)
    if kind == "kernel":
        from fastsweep.kernels import confidence as K

        out = K.softargmax_confidence_forward(V, 0.5)
    else:
        out = float32_peer(V)
    return out, ref, ref64


@pytest.mark.parametrize("kind", ["float32 peer", pytest.param("kernel", marks=requires_triton)])
@pytest.mark.parametrize("which", range(len(NAMES)))
def test_one_pixel_error_of_1e4_relative_fails(kind, which):
    out, ref, ref64 = realistic(kind)
    name, a, r, r64 = NAMES[which], out[which], ref[which], ref64[which]
    tolerance_check(name, a, r, r64)  # passes as computed
    bad = a.clone()
    bad[PIXEL] += 1e-4 * r64[PIXEL].abs()
    # (the old whole-tensor bound, twice the reference's largest error plus a floor at the largest
    # value, accepted this for the expectation: the flat 1e4 pixel's rounding excused it)
    with pytest.raises(AssertionError, match=rf"{name}: error .* at \(0, 2, 6\)"):
        tolerance_check(name, bad, r, r64)


def test_one_bad_reference_pixel_excuses_no_other():
    """The issue's case: the float32 reference off by 1.0 at one (extreme) pixel let an entropy
    error of 1.0 pass at an ordinary one. Per element, each pixel has its own allowance."""
    out, ref, ref64 = realistic("float32 peer")
    r = ref[3].clone()
    r[0, 0, 0] += 1.0  # the reference's own error at another pixel
    tolerance_check("entropy", out[3], r, ref64[3])
    bad = out[3].clone()
    bad[PIXEL] += 1e-4 * ref64[3][PIXEL]
    with pytest.raises(AssertionError, match=r"entropy: error .* at \(0, 2, 6\)"):
        tolerance_check("entropy", bad, r, ref64[3])
    worse = out[3].clone()
    worse[0, 0, 0] += 1.9  # within twice the reference's error there
    tolerance_check("entropy", worse, r, ref64[3])


def test_per_pixel_rule_for_a_volume():
    """dV (B, D, H, W), dims=(1,): a pixel's D gradients share its error allowance and scale.
    The backward is judged given the saved float32 maps (the forward's own error is the forward
    checks' business), so all three computations start from the same d̂, v̂, ĉ, ℓ."""
    V = torch.randn(SHAPE, generator=torch.Generator().manual_seed(5)) * 3
    V[0, :, 0, 0] = 1e4
    gs = [torch.randn(SHAPE[0], *SHAPE[2:]) for _ in range(4)]
    o = fs.reference.confidence.softargmax_confidence_forward(V.double(), 0.5)
    lse = o[5].float()
    saved = [o[0].float(), o[3].float(), o[2].float(), lse, (o[5] - lse.double()).float()]

    def spec_dV(X):  # SPEC §2.2's backward formula, as the reference writes it
        return fs.reference.softargmax_confidence_backward(X, *[t.to(X.dtype) for t in saved],
                                                           *[g.to(X.dtype) for g in gs], 0.5)

    d64, d32 = spec_dV(V.double()), spec_dV(V)
    # a float32 peer with its own rounding: the bracket regrouped
    index, ent, c, lse, lo = (t[:, None] for t in saved)
    gd, gv, gc, gh = (g[:, None] for g in gs)
    gv = gv + 0.5 * c * (1 - c) * gc
    k = torch.arange(SHAPE[1], dtype=torch.float32).view(1, -1, 1, 1)
    log_p = (V - lse) - lo
    peer = torch.exp(log_p) * (gd * (k - index) + gv + (gv - gh) * (log_p + ent))
    tolerance_check("dV", peer, d32, d64, dims=(1,))
    bad = peer.clone()
    k = int(d64[1, :, 4, 7].abs().argmax())
    bad[1, k, 4, 7] += 1e-4 * d64[1, k, 4, 7].abs()
    with pytest.raises(AssertionError, match=r"dV: error .* at \(1, \d+, 4, 7\)"):
        tolerance_check("dV", bad, d32, d64, dims=(1,))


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
