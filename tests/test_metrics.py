import math

import pytest
import torch

import fastsweep as fs


def test_index_errors_by_hand():
    gt = torch.zeros(1, 2, 2)
    idx = torch.tensor([[[0.0, 0.48], [2.4, 9.6]]], dtype=torch.float64)  # ε = 0, 0.5, 2.5, 10 % with D = 96
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    e = fs.metrics.index_errors(idx, gt, valid, 96)
    assert e["mae"] == pytest.approx(13 / 4)
    assert e["rms"] == pytest.approx(math.sqrt((0 + 0.25 + 6.25 + 100) / 4))
    assert e["over1"] == pytest.approx(50.0)
    assert e["over3"] == pytest.approx(25.0) and e["over5"] == pytest.approx(25.0)
    valid[0, 1, 1] = False
    assert fs.metrics.index_errors(idx, gt, valid, 96)["mae"] == pytest.approx(1.0)


@pytest.mark.parametrize("eps", [0.05, 0.2, 0.5])
def test_auc_perfect_ranking_reaches_opt_auc(eps):
    n = 200_000
    err = torch.zeros(n)
    err[: int(eps * n)] = 10.0  # outliers
    conf = -err + torch.rand(n) * 0.1  # every outlier ranked last
    a = fs.metrics.auc(conf, err)
    assert a == pytest.approx(fs.metrics.opt_auc(eps), abs=2e-3)
    # the reverse ranking is the worst
    assert fs.metrics.auc(-conf, err) > 100 * eps


def test_auc_random_ranking_is_about_100_eps():
    g = torch.Generator().manual_seed(0)
    n, eps = 200_000, 0.3
    err = (torch.rand(n, generator=g) < eps).float() * 5
    conf = torch.rand(n, generator=g)
    a = fs.metrics.auc(conf, err)
    assert a == pytest.approx(100 * float((err > 1).float().mean()), abs=0.5)
    assert a > fs.metrics.opt_auc(eps) + 10


def test_auc_ties_enter_together():
    err = torch.tensor([0.0, 5.0, 0.0, 5.0])
    # all tied: the curve is the overall outlier share at every ρ
    assert fs.metrics.auc(torch.ones(4), err) == pytest.approx(50.0)
    # two groups: {0, 5} first (share 1/2), then all (1/2)
    assert fs.metrics.auc(torch.tensor([1.0, 1.0, 0.0, 0.0]), err) == pytest.approx(50.0)
    # perfect ranking of 4: shares 0, 0, 1/3, 1/2 -> mean
    assert fs.metrics.auc(torch.tensor([3.0, 0.0, 2.0, 1.0]), err) == pytest.approx(100 * (1 / 3 + 1 / 2) / 4)
    valid = torch.tensor([True, True, False, False])
    assert fs.metrics.auc(torch.tensor([2.0, 1.0, 0.0, 0.0]), err, valid) == pytest.approx(25.0)


def test_opt_auc_formula_and_combined_confidence():
    assert fs.metrics.opt_auc(0.0) == 0.0 and fs.metrics.opt_auc(1.0) == 100.0
    e = 0.1
    assert fs.metrics.opt_auc(e) == pytest.approx(100 * (e + (1 - e) * math.log(1 - e)))
    with pytest.raises(ValueError, match="outlier_ratio"):
        fs.metrics.opt_auc(1.5)
    c, p = torch.tensor([0.5, 0.9]), torch.tensor([0.1, 0.2])
    assert torch.allclose(fs.metrics.combined_confidence(c, p, 1.0, 1e-3), c * p ** 1e-3)


def test_normal_errors_by_hand():
    # five valid pixels at 0, 10, 20, 40, 90 degrees from the ground truth (+z); one pixel with an
    # undefined (NaN) prediction, one invalid, one with NaN ground truth
    angles = [0.0, 10.0, 20.0, 40.0, 90.0, 5.0, 5.0, 5.0]
    n = torch.stack([torch.tensor([math.sin(math.radians(a)), 0.0, math.cos(math.radians(a))]) for a in angles], -1)
    n = n.reshape(1, 3, 2, 4).double() * 3.0  # length does not matter
    gt = torch.zeros_like(n)
    gt[:, 2] = 1.0
    n[0, :, 1, 1] = math.nan  # pixel 5: the prediction is undefined
    valid = torch.ones(1, 2, 4, dtype=torch.bool)
    valid[0, 1, 2] = False  # pixel 6
    gt[0, :, 1, 3] = math.nan  # pixel 7
    e = fs.metrics.normal_errors(n, gt, valid)
    a = torch.tensor([0.0, 10.0, 20.0, 40.0, 90.0], dtype=torch.float64)
    assert e["mean"] == pytest.approx(32.0)
    assert e["median"] == pytest.approx(20.0)
    assert e["rmse"] == pytest.approx(float(torch.sqrt((a * a).mean())))
    assert e["under11.25"] == pytest.approx(40.0) and e["under22.5"] == pytest.approx(60.0)
    assert e["under30"] == pytest.approx(60.0)
    assert e["coverage"] == pytest.approx(100 * 5 / 6)  # 6 valid pixels with ground truth, 5 defined
    # even count: the median is the mean of the middle two
    valid[0, 1, 0] = False  # drop the 90 degree pixel
    assert fs.metrics.normal_errors(n, gt, valid)["median"] == pytest.approx(15.0)
    # opposite normals are 180 degrees off (atan2 keeps the full range)
    assert fs.metrics.normal_errors(-gt[:, :, :1, :1], gt[:, :, :1, :1])["mean"] == pytest.approx(180.0)
    with pytest.raises(ValueError, match="gt_normals"):
        fs.metrics.normal_errors(n, gt[:, :, :1])
    nothing = fs.metrics.normal_errors(n, gt, torch.zeros(1, 2, 4, dtype=torch.bool))
    assert math.isnan(nothing["mean"]) and math.isnan(nothing["coverage"])


# ---- non-finite predictions (issue 16, item 1) ----------------------------------------------------

def test_nonfinite_predictions_are_dropped_not_scored_as_perfect():
    """OmniMVS (``evalError``) drops NaN predictions from the valid pixels; so does fastsweep,
    and ±inf with them, and reports how many it dropped."""
    gt = torch.zeros(1, 2, 4)
    # ε = 0, 0.5, 2.5, 10 % on four finite pixels; NaN, +inf, −inf on three; one pixel invalid
    idx = torch.tensor([[[0.0, 0.48, 2.4, 9.6], [math.nan, math.inf, -math.inf, math.nan]]])
    valid = torch.ones(1, 2, 4, dtype=torch.bool)
    valid[0, 1, 3] = False
    e = fs.metrics.index_errors(idx, gt, valid, 96)
    assert e["mae"] == pytest.approx(13 / 4)
    assert e["mse"] == pytest.approx((0 + 0.25 + 6.25 + 100) / 4)
    assert e["rms"] == pytest.approx(math.sqrt(e["mse"]))
    assert e["over1"] == pytest.approx(50.0) and e["over5"] == pytest.approx(25.0)  # 2 and 1 of 4, not of 7
    assert e["valid_pixels"] == 4 and e["nonfinite_pixels"] == 3
    err = fs.metrics.percent_error(idx, gt, 96)
    assert fs.metrics.outlier_ratio(err, valid) == pytest.approx(0.5)  # not 2/7: NaN is no inlier
    conf = torch.tensor([[[4.0, 3.0, 2.0, 1.0], [9.0, 9.0, 9.0, 9.0]]])  # the NaN pixels ranked first
    finite = valid & torch.isfinite(idx)
    assert fs.metrics.auc(conf, err, valid) == pytest.approx(fs.metrics.auc(conf, err, finite))
    assert fs.metrics.auc(conf, err, valid) == pytest.approx(100 * (0 + 0 + 1 / 3 + 2 / 4) / 4)
    # a frame of nothing but non-finite predictions: NaN measures, not 0 (= perfect)
    none = fs.metrics.index_errors(torch.full_like(gt, math.nan), gt, valid, 96)
    assert all(math.isnan(none[k]) for k in ("mae", "mse", "rms", "over1", "over3", "over5"))
    assert none["valid_pixels"] == 0 and none["nonfinite_pixels"] == 7
    nan_err = torch.full_like(gt, math.nan)
    assert math.isnan(fs.metrics.auc(conf, nan_err, valid)) and math.isnan(fs.metrics.outlier_ratio(nan_err, valid))
