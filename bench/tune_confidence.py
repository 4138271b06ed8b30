"""Tile sweep of the softargmax_confidence kernels at the paper's sizes: GPU time from CUDA-graph
replays (launch overhead out), % of the copy bandwidth measured in the same run. The candidate
lists in kernels/confidence.py come from this table.

    python bench/tune_confidence.py [--sizes 1x96,4x96,4x192]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from bench import harness  # noqa: E402
from fastsweep.kernels import confidence as K  # noqa: E402

H, W = 160, 640


def tiles():
    # every power-of-two tile with 8–128 elements per thread (fewer starve the loads, more spill)
    for bp in (16, 32, 64, 128, 256, 512):
        for bd in (16, 32, 64, 128, 256):
            for nw in (1, 2, 4, 8):
                if 8 <= bp * bd // (32 * nw) <= 128:
                    yield bp, bd, nw


def sweep(B: int, D: int, bw: float) -> list[dict]:
    HW = H * W
    Vs = [torch.randn(B, D, H, W, device="cuda") * 3 for _ in range(3)]  # rotated: no L2 reuse
    outs = [torch.empty(B, H, W, device="cuda") for _ in range(7)]  # six outputs and ℓ_lo
    per_pixel = [torch.rand(B, H, W, device="cuda") for _ in range(9)]  # d̂, ĥ, ĉ, ℓ, ℓ_lo, then 4 grads
    dV = torch.empty_like(Vs[0])
    fwd_bytes = B * HW * (D * 4 + 28)
    bwd_bytes = B * HW * (2 * D * 4 + 36)
    rows = []
    for bp, bd, nw in tiles():
        grid = K._grid(HW, B)(dict(BLOCK_P=bp))  # the batch folded into x, as the launchers do
        tile = dict(BLOCK_P=bp, BLOCK_D=bd, num_warps=nw)
        nxt = harness.rotating(Vs)

        def f():
            V = nxt()
            K._softargmax_fwd_kernel[grid](V, *outs, D, HW, W, *V.stride(), 0.5, FLAT=True, **tile)

        def b():
            V = nxt()
            K._softargmax_bwd_kernel[grid](V, dV, *per_pixel, D, HW, W, *V.stride(), *dV.stride(), 0.5, FLAT=True,
                                           FLAT_DV=True, HAS_GD=True, HAS_GV=True, HAS_GC=True, HAS_GH=True, **tile)

        try:
            f(), b()
        except Exception as e:  # noqa: BLE001 - out of registers/shared memory on this card
            print("skip", bp, bd, nw, type(e).__name__)
            continue
        tf, tb = harness.graph_ms(f, rep_ms=40), harness.graph_ms(b, rep_ms=40)
        rows.append(dict(B=B, D=D, BLOCK_P=bp, BLOCK_D=bd, warps=nw, fwd_ms=tf, fwd_pct=100 * fwd_bytes / tf / 1e6 / bw,
                         bwd_ms=tb, bwd_pct=100 * bwd_bytes / tb / 1e6 / bw))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1x96,4x96,4x192", help="BxD,BxD,...")
    args = ap.parse_args()
    bw = harness.copy_bandwidth()
    print(harness.environment(), f"copy {bw:.0f} GB/s")
    out_dir = os.environ.get("OUT", "out")
    os.makedirs(out_dir, exist_ok=True)
    rows = []
    for size in args.sizes.split(","):
        B, D = map(int, size.split("x"))
        rows += sweep(B, D, bw)
        torch.cuda.empty_cache()
    harness.dump(os.path.join(out_dir, "tune_confidence.json"), rows)
    cols = ["B", "D", "BLOCK_P", "BLOCK_D", "warps", "fwd_ms", "fwd_pct", "bwd_ms", "bwd_pct"]
    for size in args.sizes.split(","):
        B, D = map(int, size.split("x"))
        mine = [r for r in rows if (r["B"], r["D"]) == (B, D)]
        for k in ("fwd_ms", "bwd_ms"):
            print(f"B={B} D={D}, best by {k}")
            print(harness.table(sorted(mine, key=lambda r: r[k])[:6], cols))


if __name__ == "__main__":
    main()
