"""``fastsweep eval``: the one evaluation loop against hand-made predictions, the network and the
classical sweep through it, the command on tiny synthetic frames and on an OmniMVS-format
fixture, the command line's four commands."""

import json
import math

import numpy as np
import pytest
import torch

import fastsweep as fs
from fastsweep import data as fsdata
from fastsweep import evaluate as ev
from fastsweep import synthetic
from fastsweep.checkpoint import load_model, save_checkpoint
from fastsweep.cli import main
from fastsweep.nn import OmniMVSNet

# a network of a few thousand random weights on 38x40 images, 32 hypotheses, a 64x32 panorama (the
# smallest the five-level hourglass takes: D, H, W multiples of 32)
TINY = dict(base_channels=2, num_indices=32, size=(32, 64))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt")
    rig = synthetic.default_rig(0.05)
    torch.manual_seed(0)
    paths = {}
    for head in (True, False):
        net = OmniMVSNet(rig, normals=head, **TINY)
        paths[head] = str(save_checkpoint(folder / f"tiny_{int(head)}.pt", net, step=7))
    return paths


def _frame(H=6, W=10, D=8):
    gt = torch.linspace(1, D - 2, H * W).reshape(1, H, W)
    valid = torch.ones(1, H, W, dtype=torch.bool)
    return gt, valid


def test_evaluate_loop_by_hand():
    D = 8
    gt, valid = _frame(D=D)
    H, W = gt.shape[1:]
    err = torch.zeros(1, H, W)
    err[0, :, :4] = 0.5  # ε = 100/8·0.5 = 6.25 % on 24 of 60 pixels (outliers at τ = 1)
    err[0, 0, 5] = 0.04  # ε = 0.5 %: an inlier with an error
    index = gt + err
    good = (err < 0.08).float()
    jitter = torch.rand(gt.shape, generator=torch.Generator().manual_seed(0)) * 0.01  # no ties
    # ĉ ranks every inlier first; ĥ ranks them last (high entropy = low confidence); p̂ is flat
    pred = ev.Prediction(index, 0.2 + 0.6 * good + jitter, 1.0 + good, torch.full_like(gt, 0.3))
    gt_normals = torch.zeros(1, 3, H, W)
    gt_normals[:, 2] = 1.0
    batch = {"gt_index": gt, "valid": valid, "gt_normals": gt_normals, "names": ["a"]}
    r = ev.evaluate(lambda b: pred._replace(normals=gt_normals), [batch, dict(batch, names=["b"])], D)
    assert r["num_frames"] == 2 and [f["name"] for f in r["frames"]] == ["a", "b"]
    m = r["measures"]
    eps = 24 / 60
    assert m["mae"] == pytest.approx((24 * 6.25 + 0.5) / 60)
    assert m["rms"] == pytest.approx(math.sqrt((24 * 6.25 ** 2 + 0.25) / 60))
    assert m["over1"] == pytest.approx(40.0) and m["over5"] == pytest.approx(40.0)
    assert m["outlier_ratio"] == pytest.approx(40.0) and m["auc_random"] == pytest.approx(40.0)
    assert m["opt_auc"] == pytest.approx(fs.metrics.opt_auc(eps))
    # a perfect ranking: the k-th outlier enters after the 36 inliers (the discrete form of
    # OptAUC, which it approaches as pixels grow); γ = ĉ·p̂^β with a flat p̂ ranks as ĉ does
    assert m["auc_c"] == pytest.approx(100 / 60 * sum(k / (36 + k) for k in range(1, 25)))
    assert m["opt_auc"] < m["auc_c"] < m["opt_auc"] + 100 / 60
    assert m["auc_gamma_1e-6"] == pytest.approx(m["auc_c"])
    assert m["auc_gamma_1e-3"] == pytest.approx(m["auc_c"])
    assert m["auc_p"] == pytest.approx(100 * eps)  # all tied: the overall outlier share
    assert m["auc_h"] > 100 * eps  # ranked by −ĥ: the outliers first, worse than random
    assert m["head_normal_mean"] == pytest.approx(0.0) and m["head_normal_under11.25"] == pytest.approx(100.0)
    assert "plane_fit_normal_mean" not in m  # no geometry given: no plane fit
    # frames are averaged (the paper's tables): a perfect second frame halves the MAE
    perfect = ev.Prediction(gt, torch.ones_like(gt), torch.ones_like(gt), torch.ones_like(gt))
    preds = iter([pred, perfect])
    r2 = ev.evaluate(lambda b: next(preds), [batch, batch], D)
    assert r2["measures"]["mae"] == pytest.approx(m["mae"] / 2)
    assert r2["frames"][1]["mae"] == 0.0 and r2["frames"][1]["opt_auc"] == 0.0 and r2["frames"][1]["auc_c"] == 0.0
    with pytest.raises(ValueError, match="ground truth"):
        ev.evaluate(lambda b: pred, [{"gt_index": None, "valid": None, "names": ["x"]}], D)


def test_plane_fit_normals_of_a_perfect_index_match_the_ground_truth():
    # the index of a plane, predicted exactly: its plane-fit normals are the plane's
    H, W, D, md = 15, 40, 32, 1.0
    rays = fs.equirect_rays(H, W)
    t = 1.0 / rays[..., 1]
    depth = torch.where(t > 0, t, torch.full_like(t, math.inf))
    gt = fs.depth_to_index(depth, D, md)[None].float()
    valid = gt > 0
    gt_normals = torch.zeros(1, 3, H, W)
    gt_normals[:, 1] = -1.0
    one = torch.ones_like(gt)
    r = ev.evaluate(lambda b: ev.Prediction(gt, one, one, one), [{"gt_index": gt, "valid": valid,
                                                                   "gt_normals": gt_normals}], D, min_depth=md)
    m = r["measures"]
    assert m["plane_fit_normal_mean"] < 0.05 and m["plane_fit_normal_coverage"] == pytest.approx(100.0)
    assert "head_normal_mean" not in m


def test_evaluate_network_is_the_loop_over_the_networks_outputs(checkpoints):
    net, _ = load_model(checkpoints[True])
    net.train()
    batch = fsdata.synthetic_batch(net.rig, fsdata.validation_seeds(2), net.size, net.num_indices)
    r = ev.evaluate_network(net, [batch])
    assert net.training  # the mode is restored
    net.eval()
    with torch.no_grad():
        out = net(batch["images"], batch["masks"], normals=True)
    for b in range(2):
        want = ev.frame_measures(out.index[b], out.confidence[b], out.entropy[b], out.prob_at_index[b],
                                 batch["gt_index"][b], batch["valid"][b], net.num_indices, normals=out.normals[b],
                                 gt_normals=batch["gt_normals"][b], min_depth=net.min_depth)
        got = {k: v for k, v in r["frames"][b].items() if k != "name"}
        assert got.keys() == want.keys()
        for k in want:
            assert got[k] == pytest.approx(want[k], nan_ok=True), k
    # the same keys for the classical sweep, except the head's
    c = ev.evaluate_classical(net.rig, [batch], net.size, net.num_indices, min_depth=net.min_depth)
    assert set(c["measures"]) == {k for k in r["measures"] if not k.startswith("head_normal_")}


def _check_result(res, head: bool):
    m = res["measures"]
    for k in ev.INDEX_KEYS + ev.AUC_KEYS:
        assert isinstance(m[k], float) and math.isfinite(m[k]), k
    assert m["rms"] >= m["mae"] >= 0 and 100 >= m["over1"] >= m["over3"] >= m["over5"] >= 0
    for k in ("auc_gamma_1e-6", "auc_gamma_1e-3", "auc_c", "auc_p", "auc_h"):
        assert m["opt_auc"] - 1e-9 <= m[k] <= 100.0, k
    assert m["auc_random"] == pytest.approx(m["outlier_ratio"])
    assert ("head_normal_mean" in m) == head
    assert 0.0 <= m["plane_fit_normal_mean"] <= 180.0 and 0 < m["plane_fit_normal_coverage"] <= 100.0
    assert res["seconds_per_frame"] > 0


def test_eval_cli_on_synthetic_frames(checkpoints, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["eval", checkpoints[True], "--synthetic", "2", "--device", "cpu", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    for words in ("MAE", "RMS", ">5%", "g(1,1e-6)", "g(1,1e-3)", "c_hat", "p_hat", "h_hat", "OptAUC",
                  "classical sweep", "normal head", "11x11 plane fit"):
        assert words in text, words
    report = json.loads(out.read_text())  # strict JSON: NaN would not parse with parse_constant below
    json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert report["step"] == 7 and report["num_indices"] == 32 and report["size"] == [32, 64]
    net_name = [k for k in report["results"] if k != "classical sweep"]
    assert len(net_name) == 1 and "classical sweep" in report["results"]
    _check_result(report["results"][net_name[0]], head=True)
    _check_result(report["results"]["classical sweep"], head=False)
    names = [f["name"] for f in report["results"]["classical sweep"]["frames"]]
    assert names == [f["name"] for f in report["results"][net_name[0]]["frames"]] and len(names) == 2


def test_eval_cli_shows_each_phase_with_a_time_estimate(checkpoints, capsys, monkeypatch):
    """Issue 25 item 5: ``eval --synthetic N`` shows a bar with rate and time left for each
    phase — rendering the scenes (once, for both methods), the network, the classical sweep —
    and nothing with ``--quiet``."""
    import re

    rendered = []
    real = fsdata.synthetic_batch

    def counting(rig, seeds, *a, **k):
        rendered.extend(seeds)
        return real(rig, seeds, *a, **k)

    monkeypatch.setattr(fsdata, "synthetic_batch", counting)
    argv = ["eval", checkpoints[True], "--synthetic", "3", "--batch-size", "2", "--device", "cpu", "--no-plane-fit"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert rendered == fsdata.validation_seeds(3)  # each scene rendered once
    at = []
    for phase in ("rendering 3 held-out scenes", "network C=2 +normals", "classical sweep"):
        # tqdm's last state of the bar: n/N [elapsed<left, rate]
        m = re.search(re.escape(phase) + r": 100%\|[^|]*\| 3/3 \[\d+:\d\d<\d+:\d\d, ", err)
        assert m, (phase, err)
        at.append(m.start())
    assert at == sorted(at)  # in the order they run
    assert main(argv + ["--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_eval_cli_on_an_omnimvs_fixture(checkpoints, tmp_path, capsys):
    from test_data import write_omnimvs_folder

    # a dataset of another image size (77x80) and another rig object: the network is rebound to
    # its cameras and its images resized to the checkpoint's height
    rig = synthetic.default_rig(0.1, min_depth=1.0)
    root = tmp_path / "set"
    write_omnimvs_folder(root, rig, seeds=[21, 22, 23], gt_size=(32, 64), num_indices=32,
                         split_lists={"test": [2, 3]})
    out = tmp_path / "e.json"
    assert main(["eval", checkpoints[False], "--data", str(root), "--device", "cpu", "--out", str(out),
                 "--quiet"]) == 0
    report = json.loads(out.read_text())
    assert "test split, 2 frames" in report["source"]
    for name, res in report["results"].items():
        _check_result(res, head=False)
        assert [f["name"] for f in res["frames"]] == ["set/00002", "set/00003"]
    # without a test list: every frame
    (root / "test.txt").unlink()
    assert main(["eval", checkpoints[False], "--data", str(root), "--device", "cpu", "--out", str(out), "--quiet",
                 "--no-classical", "--frames", "2"]) == 0
    report = json.loads(out.read_text())
    assert "all frames" in report["source"] and list(report["results"]) == ["network C=2"]
    assert [f["name"] for f in report["results"]["network C=2"]["frames"]] == ["set/00001", "set/00002"]
    capsys.readouterr()
    # no ground truth: a clear one-line error naming the file, exit status 2, no traceback
    (root / "omnidepth_gt_64" / "00002.tiff").rename(root / "moved.tiff")
    assert main(["eval", checkpoints[False], "--data", str(root), "--device", "cpu", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "00002.tiff" in err[0] and "ground truth" in err[0], err


def test_format_table_layout():
    row = {"measures": {k: 1.0 for k in ev.INDEX_KEYS + ev.AUC_KEYS}, "num_frames": 3, "seconds_per_frame": 0.5}
    text = ev.format_table({"net": row, "classical sweep": dict(row, measures={**row["measures"], "mae": math.nan})})
    lines = text.splitlines()
    assert "mean over 3 frames" in lines[0] and "normal" not in text
    assert lines[2].split()[:2] == ["net", "1.00"] and lines[3].split()[2] == "-"  # NaN prints as '-'


def test_cli_lists_the_four_commands(capsys):
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for cmd in ("demo", "train", "eval", "predict"):
        assert f"    {cmd} " in text, cmd
    for cmd in ("demo", "eval", "predict"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        assert f"usage: fastsweep {cmd}" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["bogus"])
    assert "unknown command 'bogus'" in capsys.readouterr().err


# ---- the protocol: OmniMVS's formula on arrays where the rules differ ------------------------------

def _official(pred, q_tall, H, D, min_depth):
    """What the public OmniMVS evaluation gives (dataset.py: loadGTInvdepthIndex, loadSample,
    evalError), written from its formulas in numpy: crop, index, 5x5 closing with zeros past the
    border, the valid range [0, D], NaN predictions dropped. Returns per-frame
    (e1, e3, e5, mae, rms, n_valid, n_nan)."""
    from numpy.lib.stride_tricks import sliding_window_view as windows

    eps = np.finfo(np.float64).eps  # OmniMVS: EPS = sys.float_info.epsilon, max_depth = 1/EPS
    gh = q_tall.shape[0]
    sh = int(round((gh - H) / 2.0))
    q = q_tall[sh:sh + H].astype(np.float64)
    step = (1.0 / min_depth - eps) / (D - 1.0)
    idx = (q - eps) / step
    finite = q >= 1e-3
    # binary closing (dilation then erosion) by a 5x5 square, pixels past the border read as 0
    dil = windows(np.pad(finite, 2), (5, 5)).max(axis=(-1, -2))
    closed = windows(np.pad(dil, 2), (5, 5)).min(axis=(-1, -2))
    idx[~finite & closed] = -1
    valid = (idx >= 0) & (idx <= D)
    n_nan = int((valid & np.isnan(pred)).sum())
    valid &= ~np.isnan(pred)
    err = np.abs(pred[valid] - idx[valid]) / D * 100
    n = valid.sum()
    return (100 * (err > 1).sum() / n, 100 * (err > 3).sum() / n, 100 * (err > 5).sum() / n, err.mean(),
            np.sqrt((err ** 2).mean()), int(n), n_nan), valid, idx


def _rules_fixture(seed):
    """Two frames of GT inverse depth 13x32 (taller than the 8x32 output: rows 2..9 are kept)
    and predictions, with sky, an infinite hole inside finite depth, infinite pixels that are no
    hole, a GT index of exactly D and NaN predictions."""
    H, W, D, md = 8, 32, 8, 0.5
    g = np.random.default_rng(seed)
    eps = np.finfo(np.float64).eps
    step = (1.0 / md - eps) / (D - 1.0)
    q = g.uniform(0.05, 1.9, (2, 13, W))
    q[:, :2] = 7.0  # cropped away: index ~27, out of range if it were kept
    q[:, 2, :6] = 0.0  # sky along the first output row: index below 0
    q[:, 2:5, 20:32] = 4e-4  # infinite (beyond 1000 m) at the border: no hole, index 0.0014 counts
    q[0, 6, 12:14] = 0.0  # an infinite hole enclosed by finite depth: the closing fills it
    q[1, 7, 16] = 2e-4
    # a GT index of exactly D: the largest inverse depth whose index is <= D
    qd = (D * step) + eps
    while (qd - eps) / step > D:
        qd = np.nextafter(qd, 0)
    q[:, 9, 3] = qd
    assert (qd - eps) / step == D
    pred = g.uniform(0, D - 1, (2, H, W)).astype(np.float32).astype(np.float64)  # what a float32 map holds
    pred[0, 4, 5:9] = np.nan
    pred[1, 0, 4] = np.nan  # on the sky: not valid anyway, not counted as dropped
    pred[1, 7, 3] = np.nan  # on the GT index D
    return q, pred, H, W, D, md


def test_protocol_omnimvs_equals_the_official_formula_where_the_rules_differ():
    q, pred, H, W, D, md = _rules_fixture(0)
    want = [_official(pred[b], q[b], H, D, md) for b in range(2)]
    # the fixture exercises every rule: sky, the hole, index D, NaN predictions, the crop
    for b, (_, valid, idx) in enumerate(want):
        assert not valid[0, :6].any() and valid[7, 3] == (b == 0) and idx[7, 3] == D
    assert not want[0][1][4, 12:14].any() and want[0][1][0:3, 22:30].all()
    assert not want[1][1][5, 16]
    assert want[0][0][6] == 4 and want[1][0][6] == 1
    batch = {"gt_inverse_depth": torch.from_numpy(q), "names": ["f0", "f1"]}
    p = torch.from_numpy(pred).float()
    one = torch.ones_like(p)
    r = ev.evaluate(lambda b: ev.Prediction(p, one, one, one), [batch], D, min_depth=md, protocol="omnimvs")
    for b in range(2):
        (e1, e3, e5, mae, rms, n, n_nan), valid, idx = want[b]
        got = r["frames"][b]
        assert got["valid_pixels"] == n and got["nonfinite_pixels"] == n_nan
        assert got["mae"] == pytest.approx(mae, rel=1e-12) and got["rms"] == pytest.approx(rms, rel=1e-12)
        assert (got["over1"], got["over3"], got["over5"]) == pytest.approx((e1, e3, e5), rel=1e-12)
    # frames pooled as the paper: MAE the mean, RMS = sqrt(mean MSE), not the mean RMS
    m = r["measures"]
    maes, rmss = [w[0][3] for w in want], [w[0][4] for w in want]
    assert m["mae"] == pytest.approx(np.mean(maes), rel=1e-12)
    assert m["rms"] == pytest.approx(np.sqrt(np.mean(np.square(rmss))), rel=1e-12)
    assert abs(m["rms"] - np.mean(rmss)) > 1e-4
    assert r["nonfinite_pixels"] == 5 and r["num_frames_measured"] == 2
    # the earlier rule counts other pixels on the same arrays (sky as index 0, index <= D - 1,
    # the taller map resampled by latitude)
    e = ev.evaluate(lambda b: ev.Prediction(p, one, one, one), [batch], D, min_depth=md, protocol="fastsweep")
    assert [f["valid_pixels"] for f in e["frames"]] != [f["valid_pixels"] for f in r["frames"]]
    assert e["protocol"]["name"] == "fastsweep" and r["protocol"]["name"] == "omnimvs"
    with pytest.raises(ValueError, match="min_depth"):
        ev.evaluate(lambda b: ev.Prediction(p, one, one, one), [batch], D)


def test_protocol_closing_and_valid_by_hand():
    """The protocol's parts against their definitions: the closing with zeros past the border
    (OmniMVS's scipy.ndimage.binary_closing) and with wrapped columns (the earlier rule), on
    random masks; the index rule of GT given as an index (synthetic scenes)."""
    from numpy.lib.stride_tricks import sliding_window_view as windows

    from fastsweep.protocol import PROTOCOLS, paper_frames, resolve_protocol

    g = np.random.default_rng(1)
    for _ in range(20):
        h, w = g.integers(1, 12, 2)
        finite = g.random((h, w)) < g.random()
        q = np.where(finite, 0.5, 0.0)
        dil = windows(np.pad(finite, 2), (5, 5)).max(axis=(-1, -2))
        closed = windows(np.pad(dil, 2), (5, 5)).min(axis=(-1, -2))
        assert np.array_equal(PROTOCOLS["omnimvs"].infinite_holes(q), closed & ~finite)
        wrapped = np.pad(np.pad(finite, ((0, 0), (4, 4)), mode="wrap"), ((2, 2), (0, 0)))
        dil = windows(wrapped, (5, 5)).max(axis=(-1, -2))  # h rows; w + 4 columns, from column -2
        closed = windows(np.pad(dil, ((2, 2), (0, 0))), (5, 5)).min(axis=(-1, -2))
        assert np.array_equal(PROTOCOLS["fastsweep"].infinite_holes(q), closed & ~finite)
    gt = torch.tensor([0.0, 1e-9, 3.0, 6.99, 7.0, 8.0, 8.5, math.nan])
    ok = torch.ones_like(gt, dtype=torch.bool)
    assert PROTOCOLS["omnimvs"].index_rule(gt, ok, 8).tolist() == [False, True, True, True, True, True, False, False]
    assert PROTOCOLS["fastsweep"].index_rule(gt, ok, 8).tolist() == [True, True, True, True, True, False, False, False]
    assert paper_frames("Sunny")[-1] == 300 and paper_frames("omnihouse") == list(range(1, 501))
    with pytest.raises(ValueError, match="omnithings"):
        paper_frames("omnithings")
    with pytest.raises(ValueError, match="protocol"):
        resolve_protocol("paper")
    assert PROTOCOLS["omnimvs"].with_frames("paper").frames == "paper"
    with pytest.raises(ValueError, match="frames"):
        PROTOCOLS["omnimvs"].with_frames("first")


def test_nonfinite_predictions_in_the_loop_are_dropped_and_empty_frames_excluded():
    """Issue 16 item 1 through the loop: a frame's NaN/inf pixels are dropped and counted; a
    frame of nothing but NaN reports NaN (not 0 = perfect) and is left out of the means,
    named and counted."""
    D = 8
    gt, valid = _frame(D=D)
    index = gt + 0.5  # ε = 6.25 % everywhere: every pixel an outlier
    index[0, 0, :3] = torch.tensor([math.nan, math.inf, -math.inf])
    conf = torch.rand(gt.shape, generator=torch.Generator().manual_seed(0))
    a = ev.Prediction(index, conf, conf, conf)
    b = ev.Prediction(torch.full_like(gt, math.nan), conf, conf, conf)
    preds = iter([a, b])
    batches = [{"gt_index": gt, "valid": valid, "names": ["a"]}, {"gt_index": gt, "valid": valid, "names": ["b"]}]
    r = ev.evaluate(lambda _: next(preds), batches, D)
    fa, fb = r["frames"]
    n = gt.numel()
    assert fa["valid_pixels"] == n - 3 and fa["nonfinite_pixels"] == 3
    assert fa["mae"] == pytest.approx(6.25) and fa["over1"] == pytest.approx(100.0)
    assert fa["outlier_ratio"] == pytest.approx(100.0) and fa["auc_c"] == pytest.approx(100.0)
    for k in ev.INDEX_KEYS + ev.AUC_KEYS:
        assert math.isnan(fb[k]), k  # before: over1 0, auc 0, opt_auc 0 — a perfect frame
    assert fb["valid_pixels"] == 0 and fb["nonfinite_pixels"] == n
    assert r["excluded_frames"] == ["b"] and r["num_frames"] == 2 and r["num_frames_measured"] == 1
    assert r["nonfinite_pixels"] == 3 + n and r["measures"]["nonfinite_pixels"] == 3 + n
    for k in ev.INDEX_KEYS + ev.AUC_KEYS:
        assert r["measures"][k] == pytest.approx(fa[k]), k  # frame a's, not halved by b
    text = ev.format_table({"net": r})
    assert f"{3 + n} valid pixels with a NaN/inf prediction dropped" in text and "1 of 2 frames" in text
    # every frame empty: NaN measures, no crash (validate() must survive it)
    preds = iter([b])
    r = ev.evaluate(lambda _: next(preds), batches[:1], D)
    assert math.isnan(r["measures"]["mae"]) and math.isnan(r["measures"]["rms"]) and r["num_frames_measured"] == 0


# ---- the Overall column ------------------------------------------------------------------------------

def test_overall_of_the_papers_per_dataset_numbers_gives_its_overall_column():
    """Table II's Overall from its own per-dataset numbers (300/300/300/500 frames): MAE to the
    printed rounding in every row; RMS = sqrt(frame-weighted mean MSE) within the rounding of its
    inputs in every row but one (C4 L_conf, which no pooling reproduces: a misprint)."""
    t = ev.paper_tables()
    frames = t["setup"]["frames"]
    assert frames == {"sunny": 300, "cloudy": 300, "sunset": 300, "omnihouse": 500}
    misfits = []
    for row in t["table_ii"]["rows"]:
        per = {d: {"measures": {"mae": row[d]["mae"], "rms": row[d]["rms"]}, "num_frames": frames[d]}
               for d in t["datasets"]}
        o = ev.overall(per)
        assert o["num_frames"] == 1400 and o["datasets"] == t["datasets"]
        assert round(o["measures"]["mae"], 2) == row["overall"]["mae"], row["row"]
        # every input is the true value to ±0.005: the pooled RMS is monotone in each
        lo, hi = (ev.overall({d: {"measures": {"rms": row[d]["rms"] + s}, "num_frames": frames[d]}
                              for d in t["datasets"]})["measures"]["rms"] for s in (-0.005, 0.005))
        printed = row["overall"]["rms"]
        if not lo - 0.005 <= printed <= hi + 0.005:
            misfits.append(row["row"])
        # the mean of the datasets' RMS is not the paper's pooling (off by 0.1-1.6 in every row)
        mean_rms = ev.overall(per, protocol="fastsweep")["measures"]["rms"]
        assert abs(mean_rms - printed) > 0.1, row["row"]
    assert misfits == ["C4 L_conf"]
    c4 = next(r for r in t["table_ii"]["rows"] if r["row"] == "C4 L_conf")
    assert "C4 L_conf" in t["notes"][0] and c4["overall"]["rms"] == 15.50
    # the issue's example: C16 L_conf, 6.10 / 9.30 / 5.89 / 11.32 -> 8.93, MAE 2.23
    row = next(r for r in t["table_ii"]["rows"] if r["row"] == "C16 L_conf")
    o = ev.overall({d: {"measures": {"mae": row[d]["mae"], "rms": row[d]["rms"]}, "num_frames": frames[d]}
                    for d in t["datasets"]})["measures"]
    assert f"{o['mae']:.2f}" == "2.23" and f"{o['rms']:.2f}" == "8.93"
    # pooling datasets frame-weighted = pooling all their frames at once
    rows = [{"mae": float(v), "mse": float(v) ** 2 + 1.0} for v in range(1, 8)]
    res = {"a": {"measures": ev.PROTOCOLS["omnimvs"].pool((r, 1) for r in rows[:3]), "num_frames": 3},
           "b": {"measures": ev.PROTOCOLS["omnimvs"].pool((r, 1) for r in rows[3:]), "num_frames": 4}}
    allf = ev.PROTOCOLS["omnimvs"].pool((r, 1) for r in rows)
    assert ev.overall(res)["measures"]["rms"] == pytest.approx(allf["rms"])
    assert ev.overall(res)["measures"]["mae"] == pytest.approx(4.0)


def test_paper_tables_are_the_papers():
    """fastsweep/paper_tables.json against the numbers in the paper's LaTeX source."""
    import re

    from conftest import SHARED

    tex_path = SHARED / "seed" / "paper.tex"
    if not tex_path.exists():
        pytest.skip("the paper's source (../shared/seed/paper.tex) is not available")
    tex = tex_path.read_text()
    t = ev.paper_tables()
    t1 = tex[tex.index(r"\multirow{3}{*}{Sunny}"):tex.index(r"\label{tab:auc}")]
    printed = [float(x) for x in re.findall(r"\d+\.\d{3}", t1)]
    mine = [r[k] for d in t["datasets"] for c in (16, 8, 4) for ft in (False, True)
            for r in t["table_i"]["rows"] if (r["dataset"], r["C"], r["fine_tuned"]) == (d, c, ft)
            for k in t["table_i"]["keys"]]
    assert printed == mine and len(mine) == 4 * 3 * 2 * 6
    t2 = tex[tex.index(r"\multirow{3}{*}{\rotatebox[origin=c]{90}{$C_{16}$}}"):tex.index(r"\label{tab:depth_metric}")]
    printed = [float(x) for x in re.findall(r"\d+\.\d{2}\b", t2)]
    mine = [r[d][k] for r in t["table_ii"]["rows"] for d in t["datasets"] + ["overall"] for k in ("mae", "rms")]
    assert printed == mine and len(mine) == 9 * 10
    assert [(r["C"], r["loss"]) for r in t["table_ii"]["rows"]] == [
        (c, loss) for c in (16, 8, 4) for loss in ("ent", "conf", "conf+normal")]
    rows = ev.paper_rows(16, "conf")
    assert rows["table_ii"]["sunny"] == {"mae": 1.39, "rms": 6.10} and rows["table_i"]["sunny"]["auc_c"] == 0.680
    assert ev.paper_rows(16, "conf", fine_tuned=True)["table_i"]["omnihouse"]["auc_gamma_1e-3"] == 0.773
    assert ev.paper_rows(16, "conf", fine_tuned=True)["table_ii"] is None
    assert ev.paper_rows(2, "conf") == {"table_ii": None, "table_i": {}}


# ---- the command over several datasets, the paper's frames, --compare paper --------------------------

@pytest.fixture(scope="module")
def paper_sets(tmp_path_factory):
    """Folders named as two of the paper's datasets in the public format (3 frames each; sunny's
    GT ±45° as Sunny's 160x640, omnihouse's ±90° as OmniHouse's 320x640, frame 3 without GT) and
    a C=4 checkpoint trained "with L_conf"."""
    from test_data import write_omnimvs_folder

    folder = tmp_path_factory.mktemp("paper")
    rig = synthetic.default_rig(0.1, min_depth=1.0)
    write_omnimvs_folder(folder / "sunny", rig, seeds=[21, 22, 23], gt_size=(16, 64), num_indices=32)
    write_omnimvs_folder(folder / "omnihouse", rig, seeds=[24, 25, 26], gt_size=(32, 64), num_indices=32,
                         gt_frames=[1, 2])
    torch.manual_seed(1)
    net = OmniMVSNet(synthetic.default_rig(0.05), base_channels=4, normals=False, num_indices=32, size=(32, 64))
    ckpt = str(save_checkpoint(folder / "c4.pt", net, step=5, extra={"train_config": {"loss": "conf"}}))
    return folder, ckpt


def test_eval_cli_several_datasets_paper_frames_and_compare(paper_sets, tmp_path, capsys):
    folder, ckpt = paper_sets
    out = tmp_path / "e.json"
    argv = ["eval", ckpt, "--data", str(folder / "sunny"), "--data", str(folder / "omnihouse"), "--paper-frames",
            "--frames", "2", "--compare", "paper", "--no-classical", "--no-plane-fit", "--device", "cpu", "--quiet",
            "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    for words in ("Table II layout", "Table I layout", "Overall", "protocol omnimvs", "== sunny", "== omnihouse",
                  "paper (Table II, C4 L_conf)", "paper (Table I, Sunny C4)", "paper (Table I, OmniHouse C4)",
                  "C=4, loss conf, not fine-tuned"):
        assert words in text, words
    paper_line = next(ln for ln in text.splitlines() if "paper (Table II, C4 L_conf)" in ln)
    assert paper_line.split()[-6:] == ["1.98", "8.18", "8.67", "23.29", "-", "-"]  # no Overall of two datasets
    sunny_t1 = next(ln for ln in text.splitlines() if "paper (Table I, Sunny C4)" in ln)
    assert sunny_t1.split()[-6:] == ["1.037", "1.038", "1.046", "2.641", "3.052", "0.168"]
    report = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert report["protocol"]["name"] == "omnimvs" and report["protocol"]["frames"] == "paper"
    assert set(report["datasets"]) == {"sunny", "omnihouse"} and "results" not in report
    per = {}
    for name in ("sunny", "omnihouse"):
        res = report["datasets"][name]["results"]["network C=4"]
        assert "the paper's frames 1-" in report["datasets"][name]["source"]
        assert [f["name"] for f in res["frames"]] == [f"{name}/00001", f"{name}/00002"]  # every frame's row
        for f in res["frames"]:
            assert f["valid_pixels"] > 0 and f["nonfinite_pixels"] == 0 and f["mae"] >= 0 and f["mse"] >= 0
        per[name] = res["measures"]
    o = report["overall"]["network C=4"]
    assert o["num_frames"] == 4 and o["datasets"] == ["sunny", "omnihouse"]
    assert o["measures"]["mae"] == pytest.approx((per["sunny"]["mae"] + per["omnihouse"]["mae"]) / 2)
    assert o["measures"]["rms"] == pytest.approx(math.sqrt((per["sunny"]["mse"] + per["omnihouse"]["mse"]) / 2))
    assert report["paper"]["config"] == {"C": 4, "loss": "conf", "fine_tuned": False}
    assert report["paper"]["table_ii"]["row"] == "C4 L_conf"
    # omnihouse's ±90° GT is fitted once to the output's ±45° rows: the command counts the
    # pixels the protocol counts on the file as read, which are the training mask's
    from fastsweep.data import OmniMVSDataset, read_inverse_depth

    inv = read_inverse_depth(str(folder / "omnihouse" / "omnidepth_gt_64" / "00001.tiff"))
    _, valid = ev.PROTOCOLS["omnimvs"].ground_truth(inv, (32, 64), 32, 1.0)
    train_mask = OmniMVSDataset(folder / "omnihouse", size=(32, 64), num_indices=32, split=[1])[0]["valid"]
    assert torch.equal(valid, train_mask)
    assert report["datasets"]["omnihouse"]["results"]["network C=4"]["frames"][0]["valid_pixels"] == int(valid.sum())


def test_eval_cli_selection_errors_are_one_line(paper_sets, checkpoints, tmp_path, capsys):
    folder, ckpt = paper_sets
    (tmp_path / "set").mkdir()

    def fails(*argv, words):
        assert main(["eval", *argv, "--device", "cpu", "--quiet", "--no-classical", "--no-plane-fit"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("fastsweep eval: "), err
        for w in words:
            assert w in err[0], (w, err[0])

    # another dataset name than the paper's: refused by name, before any work
    fails(ckpt, "--data", str(tmp_path / "set"), "--paper-frames", words=("'set'", "sunny", "omnihouse"))
    # the paper's 300 frames of a 3-frame folder: the first missing image, named
    fails(ckpt, "--data", str(folder / "sunny"), "--paper-frames", words=("paper's frames 1-300", "cam1/0004.png"))
    # a frame of the selection without ground truth
    fails(ckpt, "--data", str(folder / "omnihouse"), "--paper-frames", "--frames", "3",
          words=("omnidepth_gt_64/00003.tiff", "ground truth", "paper's frames"))
    fails(ckpt, "--data", str(folder / "sunny"), "--paper-frames", "--split", "test", words=("--paper-frames",))
    fails(ckpt, "--synthetic", "1", "--compare", "paper", words=("--compare paper", "--data"))
    fails(ckpt, "--paper-frames", words=("--paper-frames", "--data"))
    # a checkpoint that records no training loss: say which flag gives it
    fails(checkpoints[False], "--data", str(folder / "sunny"), "--compare", "paper", words=("--compare-loss",))
    # a configuration the paper has no row for: measured, and said so
    assert main(["eval", checkpoints[False], "--data", str(folder / "sunny"), "--split", "all", "--frames", "1",
                 "--compare", "paper", "--compare-loss", "conf", "--device", "cpu", "--quiet", "--no-classical",
                 "--no-plane-fit"]) == 0
    text = capsys.readouterr().out
    assert "Table II has no row for this configuration" in text and "Table I has no rows" in text


def test_package_records_the_overall_of_a_several_dataset_eval(paper_sets, tmp_path, capsys):
    """Issue 24 item 7: ``models.package --eval`` of a several-dataset ``eval --out`` report
    records each method's Overall and per-dataset measures (not the whole report), and
    ``model_info()`` prints them; a file it cannot read is refused in one line naming it,
    before anything is written."""
    from fastsweep import models

    folder, ckpt = paper_sets
    out = tmp_path / "e.json"
    assert main(["eval", ckpt, "--data", str(folder / "sunny"), "--data", str(folder / "omnihouse"), "--split",
                 "all", "--frames", "2", "--no-plane-fit", "--device", "cpu", "--quiet", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    shelf = tmp_path / "models"
    info = models.package(ckpt, "c4", description="two datasets", command="fastsweep train ...",
                          eval_results=str(out), folder=str(shelf))
    assert set(info.measures) == {"network C=4", "classical sweep"}
    for method, rec in info.measures.items():
        assert rec["measures"] == report["overall"][method]["measures"] and rec["num_frames"] == 4
        assert set(rec["datasets"]) == {"sunny", "omnihouse"}
        for name, per in rec["datasets"].items():
            assert per["measures"] == report["datasets"][name]["results"][method]["measures"]
            assert per["source"] == report["datasets"][name]["source"] and "frames" not in per
    assert "sunny: " in info.meta["measured_on"] and "omnihouse: " in info.meta["measured_on"]
    mae = report["overall"]["network C=4"]["measures"]["mae"]
    assert f"  network C=4 (Overall of sunny, omnihouse): MAE {mae:.2f}," in repr(info).splitlines()[2]
    assert repr(models.model_info("c4", folder=str(shelf))) == repr(info)

    # refused in one line naming the file (and the flag on the command line), nothing written
    capsys.readouterr()
    (tmp_path / "text.json").write_text("MAE 2.5\n")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "other.json").write_text(json.dumps({"overall": {"x": 1}, "datasets": {}}))
    for name, words in (("text.json", "not JSON"), ("list.json", "got a JSON list"),
                        ("other.json", "'overall' / 'datasets'"), ("missing.json", "not found")):
        path = str(tmp_path / name)
        with pytest.raises((ValueError, FileNotFoundError), match=words):
            models.package(ckpt, "bad", description="d", command="c", eval_results=path, folder=str(shelf))
        assert models.main(["package", ckpt, "--name", "bad", "--description", "d", "--command", "c", "--eval", path,
                            "--folder", str(shelf)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"python -m fastsweep.models: --eval: {path}: ") \
            and words in err[0], err
        assert sorted(p.name for p in shelf.iterdir()) == ["c4.json", "c4.pt"]
