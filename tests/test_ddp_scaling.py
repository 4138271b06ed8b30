"""bench/ddp_scaling.py (issue 28) runs end to end under torchrun: two gloo ranks on the CPU at
tiny sizes — the equivalence with one process on the combined batch, the throughput rows, the
profile split — and writes its JSON; its RMS rule fails a planted error."""

import json
import os
import pathlib
import subprocess
import sys

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def test_two_gloo_ranks_dry_run(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path), OMP_NUM_THREADS="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                        str(ROOT / "bench" / "ddp_scaling.py"), "--cpu-dry-run", "--steps", "2", "--warmup", "1"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    res = json.loads((tmp_path / "ddp_scaling_w2.json").read_text())
    assert res["env"]["world"] == 2 and res["env"]["backend"] == "gloo"
    eq = [r for r in res["rows"] if r["check"] == "equivalence"]
    assert len(eq) == 1 and eq[0]["ok"], eq
    # two ranks trained: the global losses and the updates are those of one process on both scenes
    assert len(eq[0]["losses_ddp"]) == 2 and eq[0]["update_rms"] > 0
    assert eq[0]["update_rms_err"] <= eq[0]["update_bound"]
    (tp,) = [r for r in res["rows"] if r["check"] == "throughput"]
    assert tp["steps_per_s"] > 0 and tp["scenes_per_s"] == pytest.approx(2 * tp["steps_per_s"])
    prof = tp["profile_ms"]
    for cat in ("renderer", "all_reduce", "sweep+transfer", "conv+bn+act (hourglass, features, head)", "total"):
        assert cat in prof, cat
    assert prof["renderer"] > 0 and prof["sweep+transfer"] > 0
    assert "| 2 | none |" in p.stdout  # the scaling table printed at the end


def test_rms_rule_fails_a_planted_error():
    from bench.ddp_scaling import rms_rule

    g = torch.Generator().manual_seed(0)
    r64 = torch.randn(1000, generator=g, dtype=torch.float64)
    noise = torch.randn(1000, generator=g, dtype=torch.float64) * 1e-3
    r = r64 + noise
    assert rms_rule(r64 + 1.5 * noise.roll(1), r, r64)["ok"]
    assert not rms_rule(r64 + 2.5 * noise.roll(1), r, r64)["ok"]
