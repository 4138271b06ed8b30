"""The CPU training step of the shipped model's recipe, timed and profiled (issue 29).

    OMP_NUM_THREADS=1 python bench/bench_train_cpu.py [--threads 1,2] [--steps 6] [--profile]

The recipe of ``omnimvs_c4_synthetic`` (C = 4, D = 32, 256×64 output, batch 4, image scale
0.25, L_conf + L_normal, SGD): the same network, batch and optimiser step as ``fastsweep train``
(``fastsweep.train.train_step``), on a fixed batch rendered once, so what is timed is the step
and nothing else. Prints seconds per step (median of ``--steps`` after one warm-up; wall and process CPU time)
per thread count and, with ``--profile``, the operators by self CPU time. ``--json PATH`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from fastsweep.train import Dist, SyntheticSource, TrainConfig, build_network, train_step  # noqa: E402
from fastsweep.train.sources import training_rig  # noqa: E402

RECIPE = dict(loss="conf+normal", base_channels=4, num_indices=32, size=(64, 256), image_scale=0.25,
              batch_size=4, lr=0.003, momentum=0.9, device="cpu", scene_pool=8, seed=0)


def setup(**overrides):
    cfg = TrainConfig(out="/tmp/bench_train_cpu", **{**RECIPE, **overrides})
    rig = training_rig(cfg)
    torch.manual_seed(cfg.seed)
    net = build_network(cfg, rig)
    opt = torch.optim.SGD(net.parameters(), lr=cfg.lr, momentum=cfg.momentum)
    batch = SyntheticSource(cfg, rig, "cpu", Dist()).batch(0, cfg.batch_size)
    return cfg, net, opt, batch


def time_steps(cfg, net, opt, batch, steps: int) -> list:
    train_step(net, opt, batch, cfg)  # warm-up: allocator, oneDNN primitives
    out = []
    for _ in range(steps):
        t, c = time.perf_counter(), time.process_time()
        train_step(net, opt, batch, cfg)
        out.append((time.perf_counter() - t, time.process_time() - c))
    return out


def profile(cfg, net, opt, batch, rows: int = 25) -> str:
    from torch.profiler import ProfilerActivity, profile as prof
    train_step(net, opt, batch, cfg)
    with prof(activities=[ProfilerActivity.CPU]) as p:
        train_step(net, opt, batch, cfg)
    return p.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    load = os.getloadavg()
    for n in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(n)
        cfg, net, opt, batch = setup()
        ts = time_steps(cfg, net, opt, batch, args.steps)
        wall, cpu = [t for t, _ in ts], [c for _, c in ts]
        row = {"threads": n, "median_s": statistics.median(wall), "min_s": min(wall),
               "cpu_median_s": statistics.median(cpu), "steps": len(ts)}
        rows.append(row)
        # CPU time (all threads of the process) is what a busy machine cannot hide: at one thread
        # it is the step's time on an idle core, give or take the caches the neighbours share
        print(f"threads {n}: {row['median_s']:.3f} s/step median wall, {row['min_s']:.3f} min; "
              f"{row['cpu_median_s']:.3f} s CPU; {len(ts)} steps", flush=True)
        if args.profile:
            print(profile(cfg, net, opt, batch), flush=True)
    meta = {"torch": torch.__version__, "cpus": os.cpu_count(), "loadavg_before": load,
            "loadavg_after": os.getloadavg()}
    print(meta)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
