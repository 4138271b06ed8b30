"""Tile candidates of the sweep kernels (kernels/sweep.py, and with ``--compile`` the fused sweep +
transfer convolution's, kernels/sweep_conv.py): compile them all, or time them all.

    python bench/tune_sweep.py --compile     # no GPU needed: every candidate x variant for sm_90
    python bench/tune_sweep.py               # on the GPU: every candidate's time (CUDA graphs)

``--compile`` is :mod:`bench.compile_kernels` (the machinery tests/test_compile.py runs) for the
sweep and sweep_conv kernels, every candidate with every variant the launchers make (both modes,
dtypes, contiguous and channels-last features, deterministic or not, ...), built for an H100
(sm_90, Triton's bundled ptxas) with the specialisations a GPU launch gets; it reports registers,
spill stores, stack frame and shared memory. A candidate that does not compile for some variant
would stop the tuner (it skips only out-of-resources failures): this is the check to run after
changing a kernel or a tile list. ``ONLY=<kernel names>`` picks a subset.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# ---- compile-only check ------------------------------------------------------------------------


def compile_check() -> int:
    """Every candidate x variant of the sweep and sweep_conv kernels; the number of failures."""
    from bench import compile_kernels as ck
    from fastsweep.kernels import sweep, sweep_conv

    mine = {n for n, k in ck.package_kernels().items() if k.module in (sweep.__name__, sweep_conv.__name__)}
    only = set(os.environ["ONLY"].split(",")) & mine if os.environ.get("ONLY") else mine
    rep = ck.run(every=True, only=only, jobs=min(4, os.cpu_count() or 1), echo=lambda s: print(s, flush=True))
    print(f"{rep['failed']} failures of {rep['builds']} builds")
    return rep["failed"]


# ---- GPU: time every candidate -----------------------------------------------------------------


def time_tiles(quick: bool = False) -> list[dict]:
    """Every candidate of each kernel at the benchmark sizes, forced through Tuned.forcing and
    timed from CUDA-graph replays; returns rows {kernel, size, tile, ms}."""
    import torch

    from bench import harness
    from bench.bench_sweep import Problem
    from fastsweep.kernels import sweep as k

    rows = []
    for B, C in ((1, 32), (4, 16)):
        pb = Problem(B, C)
        for cl in (False, True):
            F = pb.features(torch.float32, channels_last=cl)
            for mode in ("grid", "rig"):
                geom = pb.geom(mode)
                fwd = (lambda: k.sweep_forward(F, *geom)) if mode == "grid" else (lambda: k.sweep_rig_forward(F, *geom))
                out = fwd()
                g = torch.randn_like(out)
                bwd_args = (g, *geom, pb.h, pb.w, torch.float32, cl)
                bwd = k.sweep_backward if mode == "grid" else k.sweep_rig_backward
                for name, tuned, fn in (
                        ("fwd", k._fwd, fwd),
                        ("atomic", k._bwd_atomic, lambda: bwd(*bwd_args, path="atomic")),
                        ("gather", k._bwd_gather, lambda: bwd(*bwd_args, path="gather"))):
                    for cfg in tuned.configs:
                        with tuned.forcing(cfg):
                            try:
                                fn()
                                ms = harness.graph_ms(fn)
                            except Exception as e:  # noqa: BLE001
                                ms = None
                                print(f"  {name} {cfg}: {type(e).__name__}: {e}", flush=True)
                        row = {"kernel": name, "B": B, "C": C, "cl": cl, "mode": mode, "tile": str(cfg), "ms": ms}
                        rows.append(row)
                        print("tile", row, flush=True)
                        if quick:
                            break
                del out, g
            del F
        torch.cuda.empty_cache()
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--compile", action="store_true", help="compile every candidate for sm_90 (no GPU needed)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.compile:
        raise SystemExit(1 if compile_check() else 0)
    time_tiles(args.quick)


if __name__ == "__main__":
    main()
