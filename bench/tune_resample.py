"""Tile sweep of the resample kernels at the issue's sizes: every candidate tile of each kernel
forced, GPU time from CUDA-graph replays, % of the copy bandwidth on the kernel's own bytes. The
candidate lists in kernels/resample.py come from this table (the GPU check prints it for batch 4).

    python bench/tune_resample.py [--batches 4,1]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from bench import bench_resample, harness  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="4,1", help="comma-separated batch sizes")
    args = ap.parse_args()
    bw = harness.copy_bandwidth()
    print(harness.environment(), f"copy {bw:.0f} GB/s", flush=True)
    rows = []
    for B in map(int, args.batches.split(",")):
        rows += bench_resample.tile_table(B, bw)
        torch.cuda.empty_cache()
    keys = ["B", "kernel", "BLOCK_P", "BLOCK_PIX", "BLOCK_C", "BLOCK_D", "BLOCK_Z", "num_warps", "ms", "pct_copy",
            "error"]
    print(harness.table(rows, keys))
    out_dir = os.environ.get("OUT", "out")
    os.makedirs(out_dir, exist_ok=True)
    harness.dump(os.path.join(out_dir, "tune_resample.json"), {"env": harness.environment(), "copy_GBs": bw,
                                                               "rows": rows})


if __name__ == "__main__":
    main()
