"""The one loader of weights (``fastsweep.inference.read_weights`` / ``load_network``) that
``train --init``, ``eval`` and ``predict`` share: fastsweep checkpoints, shipped models and
OmniMVS's released weights, recognised and converted on load (issue 26.3). The OmniMVS weights
are random tensors under the official names (tests/test_nn.py's ``official_state_dict``), saved
as the official script's snapshot, as a ``nn.DataParallel`` state dict and as a plain one."""

import json

import pytest
import torch

from conftest import sample_config
from fastsweep import synthetic
from fastsweep.checkpoint import load_model, save_checkpoint
from fastsweep.cli import main
from fastsweep.inference import OMNIMVS_DEFAULTS, load_network, read_weights
from fastsweep.models import convert_omnimvs, weights_path
from fastsweep.nn import OmniMVSNet
from test_nn import official_state_dict

C = 2


def _save(path, sd, layout):
    if layout == "snapshot":  # run_test_omnimvs.py's {"CH", "net_state_dict"}
        torch.save({"CH": C, "net_state_dict": sd}, path)
    elif layout == "dataparallel":
        torch.save({f"module.{k}": v for k, v in sd.items()}, path)
    else:
        torch.save(sd, path)
    return str(path)


@pytest.mark.parametrize("layout", ["snapshot", "dataparallel", "plain"])
def test_omnimvs_weights_load_as_omnimvs_builds_its_network(tmp_path, layout):
    sd = official_state_dict(C, seed=1)
    path = _save(tmp_path / f"omnimvs_{layout}.pth", sd, layout)
    net, ckpt = load_network(path)
    assert ckpt["weights"] == {"path": str(path), "kind": "OmniMVS snapshot"}
    # what the weights fix, and OmniMVS's own settings for what they do not
    assert (net.variant, net.base_channels, net.in_channels, net.normals) == ("omnimvs", C, 1, False)
    assert (net.num_indices, net.size, net.phi_max_deg) == (192, (160, 640), 45.0) == \
        (OMNIMVS_DEFAULTS["num_indices"], OMNIMVS_DEFAULTS["size"], OMNIMVS_DEFAULTS["phi_max_deg"])
    assert net.image_size == (768, 800) and net.rig.to_dict() == synthetic.default_rig(1.0).to_dict()
    assert not net.training
    state = net.state_dict()
    for k, v in convert_omnimvs(sd).items():
        assert torch.equal(state[k], v), k


def test_the_loader_reads_fastsweep_checkpoints_and_shipped_models_as_before(tmp_path):
    torch.manual_seed(0)
    net = OmniMVSNet(synthetic.default_rig(0.05), base_channels=C, num_indices=32, size=(32, 64))
    path = save_checkpoint(tmp_path / "model.pt", net, step=3)
    got, ckpt = load_network(path)
    assert ckpt["weights"]["kind"] == "fastsweep checkpoint" and ckpt["step"] == 3
    ref, _ = load_model(path)
    for (k, a), b in zip(got.state_dict().items(), ref.state_dict().values()):
        assert torch.equal(a, b), k
    shipped = read_weights("omnimvs_c4_synthetic")
    assert shipped["weights"] == {"path": weights_path(), "kind": "shipped model"} and shipped["step"] == 670


def test_files_that_are_no_weights_are_refused_naming_them(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not weights\n")
    with pytest.raises(ValueError, match="notes.txt: not a fastsweep checkpoint"):
        read_weights(str(text))
    other = tmp_path / "other.pt"
    torch.save({"conv.weight": torch.zeros(1)}, other)
    with pytest.raises(ValueError, match="other.pt: not a fastsweep checkpoint"):
        read_weights(str(other))
    sd = official_state_dict(C)
    broken = _save(tmp_path / "broken.pt", {k: v for k, v in sd.items() if k != "cost_computes.deconv5.conv.bias"},
                   "snapshot")
    with pytest.raises(ValueError, match=r"broken.pt: OmniMVS's weights, but .*deconv5.conv.bias is missing"):
        read_weights(broken)


@pytest.fixture
def small_omnimvs(monkeypatch):
    """OmniMVS's settings at a size the CPU tests afford (the loader reads them at load time)."""
    monkeypatch.setitem(OMNIMVS_DEFAULTS, "num_indices", 32)
    monkeypatch.setitem(OMNIMVS_DEFAULTS, "size", (32, 64))
    monkeypatch.setitem(OMNIMVS_DEFAULTS, "image_scale", 0.05)


def test_eval_takes_omnimvs_weights_directly(tmp_path, small_omnimvs, capsys):
    sd = official_state_dict(C, seed=2)
    path = _save(tmp_path / "omnimvs_plus_ft.pt", sd, "snapshot")
    out = tmp_path / "eval.json"
    assert main(["eval", path, "--synthetic", "1", "--no-classical", "--no-plane-fit", "--device", "cpu", "--quiet",
                 "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["model"]["variant"] == "omnimvs" and report["model"]["base_channels"] == C
    assert report["checkpoint"] == str(path) and report["num_indices"] == 32
    assert "mae" in report["results"]["network C=2"]["measures"]


def test_predict_takes_omnimvs_weights_directly(tmp_path, small_omnimvs):
    cfg = sample_config("sunny_single")
    path = _save(tmp_path / "omnimvs_plus_ft.pt", official_state_dict(C, seed=3), "dataparallel")
    out = tmp_path / "pred"
    assert main(["predict", path, "--data", str(cfg.parent), "--out", str(out), "--device", "cpu", "--no-ply",
                 "--quiet"]) == 0
    listing = json.loads((out / "predict.json").read_text())
    assert listing["model"]["variant"] == "omnimvs" and listing["checkpoint"] == str(path)
    assert listing["frames"][0]["normals"] == "plane_fit"  # OmniMVS has no normal head
    assert (out / "00001" / "inverse_depth.npy").exists()
