"""Tile candidates of the sweep kernels (kernels/sweep.py, and with ``--compile`` the fused sweep +
transfer convolution's, kernels/sweep_conv.py): compile them all, or time them all.

    python bench/tune_sweep.py --compile     # no GPU needed: every candidate x variant for sm_90
    python bench/tune_sweep.py               # on the GPU: every candidate's time (CUDA graphs)

ONLY=fwd,conv_dw (kernel names) and MATCH=<part of the variant's description> pick a subset.

``--compile`` builds each kernel for an H100 (sm_90, Triton's bundled ptxas) with the integer
specialisations the benchmark shapes get (strides of 16, unit strides), both modes, contiguous
and channels-last features, and reports registers, stack (spills) and shared memory from the
cubin. A candidate that does not compile for some variant would stop the tuner (it skips only
out-of-resources failures): this is the check to run after changing a kernel or a tile list.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# ---- compile-only check ------------------------------------------------------------------------


def _resources(ck) -> tuple:
    import triton

    tool = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "cuobjdump")
    with tempfile.NamedTemporaryFile("wb", suffix=".cubin", delete=False) as f:
        f.write(ck.asm["cubin"])
    out = subprocess.run([tool, "-res-usage", f.name], capture_output=True, text=True).stdout
    os.unlink(f.name)
    get = (lambda k: int(m.group(1)) if (m := re.search(rf"{k}:(\d+)", out)) else -1)
    return get("REG"), get("STACK"), ck.metadata.shared


def _compile(kernel, types: dict, ints: dict, cfg: dict):
    """types: pointer args -> '*fp32' ...; ints: int args -> value (1 becomes a constant and
    multiples of 16 get the divisibility hint, as Triton's launcher specialises them)."""
    import triton
    from triton.backends.compiler import GPUTarget

    cfg = dict(cfg)
    nw = cfg.pop("num_warps", 4)
    consts = {n: v for n, v in cfg.items()}
    sig, attrs = {}, {}
    for idx, n in enumerate(kernel.arg_names):
        if n in consts:
            sig[n] = "constexpr"
        elif n in types:
            sig[n] = types[n]
            attrs[(idx,)] = [["tt.divisibility", 16]]
        else:
            v = ints[n]
            if isinstance(v, bool) or v == 1:
                sig[n], consts[n] = "constexpr", v
            else:
                sig[n] = "i64" if abs(v) >= 2**31 else "i32"
                if v % 16 == 0:
                    attrs[(idx,)] = [["tt.divisibility", 16]]
    src = triton.compiler.ASTSource(kernel, sig, consts, attrs)
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": nw})


def compile_check() -> int:
    from fastsweep.kernels import sweep as k

    B, K, C, h, w, N, H, W = 1, 4, 32, 384, 400, 48, 80, 320
    HW = H * W
    bad = 0

    def strides(cl):
        if cl:
            return dict(s_b=K * h * w * C, s_k=h * w * C, s_c=1, s_h=w * C, s_w=C)
        return dict(s_b=K * C * h * w, s_k=C * h * w, s_c=h * w, s_h=w, s_w=1)

    variants = []
    for rig in (False, True):
        geo = {"GRID": "*fp32", "CAMS": "*fp64", "Q": "*fp64", "RAYS": "*fp64"}
        flags = {"RIG": rig, "COORD64": False, "NCOEF": 18 if rig else 1}
        for fdt, odt, cl in (("fp32", "fp32", False), ("fp32", "bf16", False), ("fp32", "fp32", True),
                             ("bf16", "bf16", True), ("fp16", "fp32", False)):
            fs_ = strides(cl)
            variants.append(("fwd", k._sweep_fwd_kernel, k._FWD_TILES, {"F": "*" + fdt, "OUT": "*" + odt, **geo},
                             dict(K=K, C=C, N=N, HW=HW, h=h, w=w, BPG=1, NPARAM=45, **fs_), flags,
                             f"rig={rig} {fdt}->{odt} cl={cl}"))
        for cl in (False, True):
            a = strides(cl)
            variants.append(("atomic", k._sweep_bwd_atomic_kernel, k._BWD_ATOMIC_TILES, {"GRAD": "*fp32", "ACC": "*fp32",
                                                                                        **geo},
                             dict(B=B, K=K, C=C, N=N, HW=HW, W=W, h=h, w=w, BPG=1, NPARAM=45, g_b=K * C * N * HW,
                                  g_c=N * HW, g_n=HW, g_h=W, g_w=1, a_b=a["s_b"], a_k=a["s_k"], a_c=a["s_c"],
                                  a_h=a["s_h"], a_w=a["s_w"]), flags, f"rig={rig} acc cl={cl}"))
            variants.append(("gather", k._sweep_bwd_gather_kernel, k._BWD_GATHER_TILES,
                             {"DF": "*fp32" if not cl else "*bf16", "GRAD": "*fp32" if not cl else "*bf16",
                              "ROWPTR": "*i64", "ENT": "*i32", "OK": "*i32", **geo},
                             dict(K=K, C=C, N=N, HW=HW, W=W, h=h, w=w, BPG=1, NPARAM=45, g_b=K * C * N * HW,
                                  g_c=N * HW, g_n=HW, g_h=W, g_w=1, t_b=a["s_b"], t_k=a["s_k"], t_c=a["s_c"],
                                  t_h=a["s_h"], t_w=a["s_w"]), flags, f"rig={rig} cl={cl}"))
        variants.append(("keys", k._sweep_keys_kernel, k._POINT_TILES, {"KEYS": "*i32", **geo},
                         dict(K=K, N=N, HW=HW, h=h, w=w, NPARAM=45, SENTINEL=K * h * w), flags, f"rig={rig}"))
    # rarer specialisations: float64 / float16 grids, float64 volumes, C = 1, K = 1, per-batch grids
    g64 = {"GRID": "*fp64", "CAMS": "*fp64", "Q": "*fp64", "RAYS": "*fp64"}
    g16 = {"GRID": "*fp16", "CAMS": "*fp64", "Q": "*fp64", "RAYS": "*fp64"}
    a_flags = {"RIG": False, "NCOEF": 1}
    one = dict(K=1, C=1, N=7, HW=15, h=5, w=6, BPG=1, NPARAM=0, s_b=30, s_k=30, s_c=30, s_h=6, s_w=1)
    variants += [
        ("fwd", k._sweep_fwd_kernel, k._FWD_TILES, {"F": "*fp32", "OUT": "*fp64", **g64},
         dict(K=K, C=C, N=N, HW=HW, h=h, w=w, BPG=B, NPARAM=0, **strides(False)), {**a_flags, "COORD64": True},
         "grid f64 -> volume f64"),
        ("fwd", k._sweep_fwd_kernel, k._FWD_TILES, {"F": "*fp16", "OUT": "*fp16", **g16}, one,
         {**a_flags, "COORD64": False}, "grid f16, K = C = 1"),
        ("atomic", k._sweep_bwd_atomic_kernel, k._BWD_ATOMIC_TILES, {"GRAD": "*bf16", "ACC": "*fp32", **g64},
         dict(B=3, K=K, C=7, N=N, HW=HW, W=W, h=h, w=w, BPG=1, NPARAM=0, g_b=K * 7 * N * HW, g_c=N * HW, g_n=HW,
              g_h=W, g_w=1, a_b=K * 7 * h * w, a_k=7 * h * w, a_c=h * w, a_h=w, a_w=1),
         {**a_flags, "COORD64": True}, "grid f64, grad bf16, C = 7"),
        ("gather", k._sweep_bwd_gather_kernel, k._BWD_GATHER_TILES,
         {"DF": "*fp16", "GRAD": "*fp16", "ROWPTR": "*i64", "ENT": "*i64", "OK": "*i32", **g16},
         dict(K=1, C=1, N=7, HW=15, W=5, h=5, w=6, BPG=1, NPARAM=0, g_b=105, g_c=105, g_n=15, g_h=5, g_w=1,
              t_b=30, t_k=30, t_c=30, t_h=6, t_w=1), {**a_flags, "COORD64": False}, "grid f16, K = C = 1"),
        ("keys", k._sweep_keys_kernel, k._POINT_TILES, {"KEYS": "*i64", **g64},
         dict(K=K, N=N, HW=HW, h=h, w=w, NPARAM=0, SENTINEL=2**33), {**a_flags, "COORD64": True}, "int64 keys"),
    ]
    variants.append(("proj", k._project_kernel, k._POINT_TILES, {"OUT": "*fp32", "CAMS": "*fp64", "Q": "*fp64",
                                                                 "RAYS": "*fp64"},
                     dict(N=N, HW=HW, NPARAM=45), {"NCOEF": 18}, ""))
    # the inverse map's content fingerprint (one tile: it is a plain read of the geometry)
    variants.append(("fingerprint", k._fingerprint_kernel, [{"BLOCK": k._FP_BLOCK, "num_warps": 4}],
                     {"X": "*i32", "PART": "*i64"}, dict(n=2 * K * N * HW), {}, ""))
    variants.append(("fingerprint", k._fingerprint_sum_kernel, [{"BLOCK": k._FP_PROGRAMS, "num_warps": 4}],
                     {"PART": "*i64", "OUT": "*i64"}, dict(nparts=k._FP_PROGRAMS - 3), {}, "sum"))
    variants += sweep_conv_variants()
    only, match = os.environ.get("ONLY"), os.environ.get("MATCH")
    for name, kernel, tiles, types, ints, flags, desc in variants:
        if (only and name not in only.split(",")) or (match and match not in desc):
            continue
        for cfg in tiles:
            t = time.time()
            try:
                ck = _compile(kernel, types, ints, {**flags, **cfg})
                regs, stack, shared = _resources(ck)
                warn = "  <- spills" if stack > 0 else ""
                print(f"{name:6s} {desc:28s} {cfg}: regs {regs} stack {stack} shared {shared} "
                      f"({time.time() - t:.1f} s){warn}", flush=True)
            except Exception as e:  # noqa: BLE001 - report every failure, then fail
                bad += 1
                msg = str(e).strip().splitlines()
                print(f"{name:6s} {desc:28s} {cfg}: FAILED {type(e).__name__}: {msg[0] if msg else ''}", flush=True)
    print(f"{bad} failures")
    return bad


def sweep_conv_variants() -> list:
    """The fused sweep + transfer convolution's kernels (kernels/sweep_conv.py) at the benchmark
    size (B = 4, K = 4, 384x400 features, 48 spheres, 160x640 full resolution): both modes, the
    dot (C = 16, float32 and bfloat16) and FMA (C = 4, 8) paths, channels-last features."""
    from fastsweep.kernels import sweep_conv as sc

    B, K, h, w, N, H, W = 4, 4, 384, 400, 48, 160, 640
    H2, W2 = H // 2, W // 2
    out = []
    for rig in (False, True):
        geo = {"GRID": "*fp32", "CAMS": "*fp64", "Q": "*fp64", "RAYS": "*fp64"}
        base = {"RIG": rig, "COORD64": False, "NCOEF": 18 if rig else 1, "WRAP": True}
        for C, fdt, cl in ((16, "fp32", False), (16, "bf16", True), (8, "fp32", True), (4, "bf16", False)):
            dot = C >= 16
            half = fdt != "fp32"
            fs_ = (dict(s_b=K * h * w * C, s_k=h * w * C, s_c=1, s_h=w * C, s_w=C) if cl
                   else dict(s_b=K * C * h * w, s_k=C * h * w, s_c=h * w, s_h=w, s_w=1))
            gs = dict(g_b=K * C * N * H2 * W2, g_c=N * H2 * W2, g_n=H2 * W2, g_h=W2, g_w=1)
            sizes = dict(K=K, C=C, CO=C, N=N, H=H, W=W, H2=H2, W2=W2, h=h, w=w, BPG=B, NPARAM=45)
            bo = sc._block_o(C, dot)
            flags = {**base, "DOT": dot, "HALF": half, "BLOCK_O": bo}
            desc = f"rig={rig} C={C} {fdt} cl={cl}"
            out.append(("conv_fwd", sc._sweep_conv_fwd_kernel, sc._FWD_TILES,
                        {"F": "*" + fdt, "OUT": "*" + fdt, "WT": "*fp32", "BIAS": "*fp32", **geo},
                        {**sizes, **fs_}, {**flags, "HAS_BIAS": True}, desc))
            out.append(("conv_dw", sc._sweep_conv_bwd_dw_kernel, sc._DW_TILES,
                        {"GRAD": "*" + fdt, "F": "*" + fdt, "PART": "*fp32", **geo},
                        {**sizes, **fs_, **gs}, {**flags, "BLOCK_C": sc._block_o(C, dot)}, desc))
            acc = {f"a_{n}": v for n, v in zip("bkchw", fs_.values())}
            out.append(("conv_atomic", sc._sweep_conv_bwd_atomic_kernel, sc._BWD_ATOMIC_TILES,
                        {"GRAD": "*" + fdt, "ACC": "*fp32", "WB": "*fp32", **geo},
                        {"B": B, **sizes, **gs, **acc}, flags, desc))
            out.append(("conv_gather", sc._sweep_conv_bwd_gather_kernel, sc._BWD_GATHER_TILES,
                        {"DF": "*" + fdt, "GRAD": "*" + fdt, "WB": "*fp32", "ROWPTR": "*i64", "ENT": "*i32",
                         "OK": "*i32", **geo},
                        {**sizes, **gs, **{f"t_{n}": v for n, v in zip("bkchw", fs_.values())}},
                        {**base, "BLOCK_O": sc._block_o(C, False, 32)}, desc))
    return out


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
