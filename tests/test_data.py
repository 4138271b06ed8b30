"""Rig serialisation, the data module (synthetic batches, the OmniMVS-format dataset) and its
clear errors."""

import json
import math

import cv2
import numpy as np
import pytest
import torch
import yaml

import fastsweep as fs
from conftest import sample_config
from fastsweep import synthetic


def kannala_brandt_rig():
    K1 = [[210.5, 0.25, 401.3], [0.0, 209.75, 383.9], [0.0, 0.0, 1.0]]
    K2 = [[198.125, 0.0, 399.0], [0.0, 198.5, 384.25], [0.0, 0.0, 1.0]]
    D1 = [0.013, -0.0071, 0.0012, -0.00031]
    D2 = [-0.021, 0.0045, -0.00077, 0.0001]
    poses = [[0.01, 0.02, -0.03, 0.1, 0.0, 0.2], [0.0, math.pi, 0.0, -0.1, 0.003, -0.2]]
    return fs.Rig.from_opencv([K1, K2], [D1, D2], poses, [(768, 800), (768, 800)], max_fov=200.0,
                              min_depth=0.75)


def make_rig(name):
    if name in ("sunny_single", "itbt_sample"):
        return fs.Rig.from_omnimvs_config(sample_config(name))
    return {"default": lambda: synthetic.default_rig(0.25, min_depth=1.25),
            "kannala_brandt": kannala_brandt_rig}[name]()


def assert_same_rig(a: fs.Rig, b: fs.Rig):
    assert a.min_depth == b.min_depth
    assert len(a) == len(b)
    assert torch.equal(a.poses, b.poses)
    assert torch.equal(a.rotations, b.rotations) and torch.equal(a.translations, b.translations)
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(500, 3, generator=g, dtype=torch.float64)
    for k, (ca, cb) in enumerate(zip(a.cameras, b.cameras)):
        assert type(ca) is type(cb)
        assert ca.image_size == cb.image_size and ca.max_fov == cb.max_fov
        # bitwise-equal projections and unprojections through the rebuilt models
        uv = ca.project(pts)
        assert torch.equal(uv.nan_to_num(-1.0), cb.project(pts).nan_to_num(-1.0))
        ok = torch.isfinite(uv).all(-1)
        assert ok.sum() > 50
        assert torch.equal(ca.unproject(uv[ok]).nan_to_num(7.0), cb.unproject(uv[ok]).nan_to_num(7.0))
        assert torch.equal(a.rig_to_camera(k, pts), b.rig_to_camera(k, pts))


@pytest.mark.parametrize("name", ["default", "kannala_brandt", "sunny_single", "itbt_sample"])
def test_rig_dict_roundtrip_exact(name):
    rig = make_rig(name)
    d = rig.to_dict()
    assert d["format"] == "fastsweep-rig/1"
    assert all("pose" in c and "model" in c for c in d["cameras"])
    back = fs.Rig.from_dict(d)
    assert_same_rig(rig, back)
    assert back.to_dict() == d
    # through JSON and YAML text: still exact (floats are written with repr)
    for text, load in ((json.dumps(d), json.loads), (yaml.safe_dump(d), yaml.safe_load)):
        again = fs.Rig.from_dict(load(text))
        assert again.to_dict() == d
        assert_same_rig(rig, again)


def test_rig_dict_real_config_values():
    rig = fs.Rig.from_omnimvs_config(sample_config("sunny_single"))
    d = rig.to_dict()
    assert d["min_depth"] == 1.65
    c = d["cameras"][1]
    assert c["model"] == "ocam" and c["image_size"] == [768, 800] and c["max_fov"] == 220.0
    assert c["pose"] == [0.0, 1.570796326794897, 0.0, 0.6, 0.0, 0.0]
    assert c["poly"] == [-1.952845e+02, 0.0, 3.144000e-03, -1.200000e-05, 2.486384e-08]
    assert len(c["inv_poly"]) == 18


def test_rig_from_dict_clear_errors():
    d = synthetic.default_rig(0.25).to_dict()
    with pytest.raises(ValueError, match="format"):
        fs.Rig.from_dict({**d, "format": "something-else"})
    with pytest.raises(ValueError, match="cameras"):
        fs.Rig.from_dict({**d, "cameras": []})
    bad = json.loads(json.dumps(d))
    bad["cameras"][0]["model"] = "pinhole"
    with pytest.raises(ValueError, match="pinhole"):
        fs.Rig.from_dict(bad)
    bad = json.loads(json.dumps(d))
    del bad["cameras"][2]["pose"]
    with pytest.raises(ValueError, match="camera 2"):
        fs.Rig.from_dict(bad)
