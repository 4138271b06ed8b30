"""``fastsweep eval``: the one evaluation loop against hand-made predictions, the network and the
classical sweep through it, the command on tiny synthetic frames and on an OmniMVS-format
fixture, the command line's four commands."""

import json
import math

import pytest
import torch

import fastsweep as fs
from fastsweep import data as fsdata
from fastsweep import evaluate as ev
from fastsweep import synthetic
from fastsweep.checkpoint import load_model, save_checkpoint
from fastsweep.cli import main
from fastsweep.nn import OmniMVSNet

# a network of a few thousand random weights on 38x40 images, 8 hypotheses, a 32x8 panorama
TINY = dict(base_channels=2, num_indices=8, size=(8, 32))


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
    assert report["step"] == 7 and report["num_indices"] == 8 and report["size"] == [8, 32]
    net_name = [k for k in report["results"] if k != "classical sweep"]
    assert len(net_name) == 1 and "classical sweep" in report["results"]
    _check_result(report["results"][net_name[0]], head=True)
    _check_result(report["results"]["classical sweep"], head=False)
    names = [f["name"] for f in report["results"]["classical sweep"]["frames"]]
    assert names == [f["name"] for f in report["results"][net_name[0]]["frames"]] and len(names) == 2


def test_eval_cli_on_an_omnimvs_fixture(checkpoints, tmp_path, capsys):
    from test_data import write_omnimvs_folder

    # a dataset of another image size (77x80) and another rig object: the network is rebound to
    # its cameras and its images resized to the checkpoint's height
    rig = synthetic.default_rig(0.1, min_depth=1.0)
    root = tmp_path / "set"
    write_omnimvs_folder(root, rig, seeds=[21, 22, 23], gt_size=(8, 32), num_indices=8,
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
    (root / "omnidepth_gt_32" / "00002.tiff").rename(root / "moved.tiff")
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
