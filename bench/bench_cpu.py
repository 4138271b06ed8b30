"""The references at the paper's sizes on the CPU (the acceptance bar: seconds, not minutes).

    python bench/bench_cpu.py

Sizes (SPEC §4): sweep of K = 4 cameras' C = 16 features at stride 2 (400×384) onto D = 48
spheres of 80×320 (half the output resolution); softargmax_confidence of (B, 96, 160, 640);
resample of three encoder levels (C = 32, 64, 128 at r = 2, 4, 8) at 640×160.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import fastsweep as fs  # noqa: E402
from fastsweep import synthetic  # noqa: E402
from bench import harness  # noqa: E402


def timed(fn, reps=2):
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def main():
    torch.manual_seed(0)
    rows = []
    rig = synthetic.default_rig()
    q = fs.inverse_depths(48, rig.min_depth)
    grid = fs.sweep_grid(rig, q, 80, 320, stride=2)
    feats = torch.randn(1, 4, 16, 384, 400)
    rows.append({"op": "sweep fwd", "shape": "F (1,4,16,384,400) -> (1,64,48,80,320)",
                 "s": timed(lambda: fs.reference.sweep(feats, grid))})
    f = feats.clone().requires_grad_()
    rows.append({"op": "sweep fwd+bwd", "shape": "same", "s": timed(lambda: fs.sweep(f, grid).sum().backward())})
    for B in (1, 4):
        V = torch.randn(B, 96, 160, 640)
        rows.append({"op": "softargmax_confidence fwd", "shape": f"V ({B},96,160,640)",
                     "s": timed(lambda: fs.reference.softargmax_confidence(V))})
        Vg = V.clone().requires_grad_()

        def fb():
            o = fs.softargmax_confidence(Vg)
            (o.index.sum() + o.confidence.sum() + o.entropy.sum()).backward()

        rows.append({"op": "softargmax_confidence fwd+bwd", "shape": f"V ({B},96,160,640)", "s": timed(fb)})
    vols = [torch.randn(1, c, 96 // r, 160 // r, 640 // r) for c, r in ((32, 2), (64, 4), (128, 8))]
    idx = torch.rand(1, 160, 640) * 95
    rows.append({"op": "resample fwd", "shape": "3 levels, C=224 -> (1,224,160,640)",
                 "s": timed(lambda: fs.reference.resample(vols, idx))})
    vg = [v.clone().requires_grad_() for v in vols]
    ig = idx.clone().requires_grad_()
    rows.append({"op": "resample fwd+bwd", "shape": "same", "s": timed(lambda: fs.resample(vg, ig).sum().backward())})
    print(f"CPU: {os.cpu_count()} cores, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(harness.table(rows, ["op", "shape", "s"]))


if __name__ == "__main__":
    main()
