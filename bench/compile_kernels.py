"""Every Triton kernel of fastsweep built for Hopper (sm_90) with Triton's bundled compiler and
ptxas, on a machine without a GPU (issue 27).

    python bench/compile_kernels.py                  # the plan tests/test_compile.py runs
    python bench/compile_kernels.py --every --table  # every candidate x every variant, and the
                                                     # registers / spills / shared table of bench/RESULTS.md
    ONLY=_sweep_fwd_kernel,_resample_bwd_kernel python bench/compile_kernels.py --every

*Variants* come from the launchers: :data:`SCENARIOS` call the public launchers of
``fastsweep.kernels`` on small CPU tensors (every mode, dtype, layout, deterministic or not,
wrapping or not, bias or not, 1 to 8 levels, ...) with ``JITFunction.run`` replaced by a
recorder, so no kernel runs and every launch the launchers make is caught with its real
arguments and constexpr flags. Triton's own binder (what ``kernel[grid](...)`` runs on a GPU) turns
each launch into the specialisation a GPU launch compiles: argument types, integers equal to 1 as
constants, 16-divisible integers and pointers. The sizes keep the benchmark shapes' divisibility
(multiples of 16 where those are), so the binaries are the benchmark's, plus awkward sizes.
*Candidates* come from each kernel's :class:`fastsweep.kernels.tuning.Tuned` list: a new tile is
built without any change here.

The plan (the default) covers every candidate, every value of every launcher flag, every
argument type and every pair of a boolean flag with a boolean tile constexpr (the dot or the FMA
loop with half-precision operands, the loop order) with a few builds each; ``--every`` builds
the whole product of variants and candidates. Builds go through Triton's
on-disk cache (an unchanged kernel is not rebuilt). A build fails on a compile error, on more
shared memory than an sm_90 block may have, and on more spills than the kernel's comment
promises (:data:`PROMISES`); :func:`coverage` fails on a kernel, a candidate or a boolean
flag value no build reached.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import io
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from unittest import mock

if __name__ == "__main__":
    # the kernels must be real JIT functions, not the interpreter's (tests/conftest.py sets it)
    os.environ.pop("TRITON_INTERPRET", None)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
import triton  # noqa: E402
import triton.language as tl  # noqa: E402

#: a Hopper block's shared memory limit (227 KB, opt-in): a tile above it cannot launch
SM90_SHARED_BYTES = 232448

#: what the kernels' comments promise about spills, checked at every build of the kernel:
#: ``{kernel: [(bound, where)]}``, bound ``{"spill_stores" | "stack": bytes per thread}``, where
#: ``{flag: value}`` the launcher flags it is promised for (``{}``: every variant)
PROMISES = {
    # kernels/sweep.py, the tile lists: "up to 48 B of stack" (it said 8 B, true at the benchmark's
    # variants, until every variant was built: Kannala–Brandt rigs, float64 grids, channels-last
    # features in mode b)
    **{k: [({"stack": 48}, {})] for k in ("_sweep_fwd_kernel", "_sweep_bwd_atomic_kernel", "_sweep_bwd_gather_kernel",
                                          "_sweep_keys_kernel", "_project_kernel")},
    # kernels/resample.py, _FWD_TILES: "no spills with 32-bit offsets"; _BWD_TILES: "at most 40 B
    # of spill stores" (both said "no spills" until these builds measured them)
    "_resample_fwd_kernel": [({"spill_stores": 0}, {"OFF_T": "int32"})],
    "_resample_bwd_kernel": [({"spill_stores": 40}, {})],
}


def broken_promises(name: str, flags: dict, res: dict, promises=None) -> list[str]:
    """What a build's resources ``res`` break of the kernel's :data:`PROMISES` (flags as strings)."""
    out = []
    for bound, where in (PROMISES if promises is None else promises).get(name, []):
        if all(flags.get(k) == v for k, v in where.items()):
            out += [f"{res[k]} B of {k.replace('_', ' ')}, the kernel's comment promises <= {b}"
                    + (f" where {where}" if where else "") for k, b in bound.items() if res[k] > b]
    return out


#: modules whose INTERPRET switch changes what the launchers pass (sweep_conv's half-precision
#: dot operands, HALF): left off while recording, so the GPU's flags are recorded
GPU_FLAGS_MODULES = ("fastsweep.kernels.sweep_conv",)


# ---- recording the launches ------------------------------------------------------------------


@dataclasses.dataclass
class Launch:
    """One launch a launcher made: the kernel, its positional arguments and keyword constexprs
    (the launcher's flags and the tile it was given), and the scenario that made it."""

    kernel: object
    args: tuple
    kwargs: dict
    scenario: str


def kernel_modules() -> list:
    import importlib
    import pkgutil

    import fastsweep.kernels as pkg

    return [importlib.import_module(f"{pkg.__name__}.{m.name}") for m in pkgutil.iter_modules(pkg.__path__)]


def package_kernels() -> dict:
    """name -> JIT function of every kernel (a ``@triton.jit`` named ``*_kernel``) in fastsweep.kernels."""
    from triton.runtime.jit import JITFunction

    out = {}
    for mod in kernel_modules():
        for v in vars(mod).values():
            if isinstance(v, JITFunction) and v.__name__.endswith("_kernel") and v.module == mod.__name__:
                out[v.__name__] = v
    return out


def tuned_of_kernels() -> dict:
    """kernel name -> its Tuned (candidate tiles), for every Tuned in fastsweep.kernels."""
    from fastsweep.kernels.tuning import Tuned

    return {v.kernel.__name__: v for mod in kernel_modules() for v in vars(mod).values() if isinstance(v, Tuned)}


def tile_names(tuned) -> set:
    names = {"num_warps", "num_stages"}
    if tuned is not None:
        for cfg in (*tuned.configs, tuned.interpret_config):
            names |= set(cfg)
    return names


def record(scenarios=None) -> list[Launch]:
    """Run the scenarios with every kernel launch recorded instead of run."""
    import triton.runtime.jit as jit

    from fastsweep.kernels import sweep, tuning

    if tuning.INTERPRET:
        raise RuntimeError("compile_kernels: TRITON_INTERPRET=1 was set before triton was imported: the kernels "
                           "are the interpreter's; run this in a process without it")
    launches, current = [], [""]

    def run(self, *args, grid, warmup, **kwargs):
        launches.append(Launch(self, args, kwargs, current[0]))

    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch.object(jit.JITFunction, "run", run))
        # the launchers' CPU-tensor checks and the tuner's fixed tile (nothing is timed) follow
        # INTERPRET; every other line of the launchers runs as on the GPU
        for mod in kernel_modules():
            if hasattr(mod, "INTERPRET") and mod.__name__ not in GPU_FLAGS_MODULES:
                stack.enter_context(mock.patch.object(mod, "INTERPRET", True))
        for name, fn in (scenarios or SCENARIOS):
            current[0] = name
            fn()
        sweep.clear_inverse_maps()  # maps of never-written keys
    launches += wide_index_launches(launches)
    return launches


# ---- the scenarios: the launchers' inputs ----------------------------------------------------
# Sizes: the benchmark shapes' divisibility (multiples of 16 where those are: 400x384 features,
# 48 spheres, 320x80 / 640x160 outputs, D = 96), small enough to allocate; plus awkward sizes
# (odd, 1, strided). The launchers' outputs are never written, so contents do not matter.

F32, F16, BF16, F64 = torch.float32, torch.float16, torch.bfloat16, torch.float64


def _features(B, K, C, h, w, dtype=F32, channels_last=False):
    from fastsweep.kernels.sweep import new_features

    return new_features(B, K, C, h, w, dtype, channels_last, "cpu").zero_()


@functools.lru_cache(maxsize=None)
def _rig(kind: str):
    import fastsweep as fs
    from fastsweep import synthetic

    if kind == "ocam":
        return synthetic.default_rig(scale=0.05)
    K = [[20.0, 0.0, 20.0], [0.0, 20.0, 19.0], [0.0, 0.0, 1.0]]
    poses = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.3], [0.0, 3.14159, 0.0, 0.0, 0.0, -0.3],
             [0.0, 1.5708, 0.0, 0.3, 0.0, 0.0], [0.0, -1.5708, 0.0, -0.3, 0.0, 0.0]]
    return fs.Rig.from_opencv([K] * 4, [[0.08, -0.02, 0.004, -0.0005]] * 4, poses, [(40, 42)] * 4, max_fov=190.0,
                              min_depth=0.5)


def _geometry(mode: str, K: int, N: int, H: int, W: int, stride: int = 2, grid_dtype=F32, batch: int = 0):
    """Mode (a) (``mode`` "grid"): ``(grid,)``; mode (b) on the OCam ("ocam") or Kannala–Brandt
    ("kb") rig: ``(cameras, inverse_depths, rays)``."""
    import fastsweep as fs
    import fastsweep.ops.sweep  # noqa: F401

    if mode == "grid":
        shape = (batch, K, N, H, W, 2) if batch else (K, N, H, W, 2)
        return (torch.zeros(shape, dtype=grid_dtype),)
    rig = _rig(mode)
    q = fs.inverse_depths(max(N, 2), rig.min_depth)[:N]
    return sys.modules["fastsweep.ops.sweep"].rig_tensors(rig, q, (H, W), stride, 45.0, "cpu")


def _sweep(B, C, h, w, N, H, W, mode="grid", dtype=F32, out_dtype=None, channels_last=False, grad_dtype=None,
           grid_dtype=F32, per_batch=False, K=4, paths=("atomic", "gather")):
    from fastsweep.kernels import sweep as k

    geom = _geometry(mode, K, N, H, W, grid_dtype=grid_dtype, batch=B if per_batch else 0)
    F = _features(B, K, C, h, w, dtype, channels_last)
    fwd, bwd = (k.sweep_forward, k.sweep_backward) if mode == "grid" else (k.sweep_rig_forward, k.sweep_rig_backward)
    S = fwd(F, *geom, out_dtype)
    g = torch.zeros(S.shape, dtype=grad_dtype or S.dtype)
    for path in paths:
        bwd(g, *geom, h, w, dtype, channels_last, path=path)
    if mode != "grid":
        k.project_rig(*geom)


def _sweep_conv(B, C, h, w, N, H, W, mode="grid", dtype=F32, out_dtype=None, channels_last=False, wrap=True,
                bias=True, grad_dtype=None, paths=("atomic",), K=4, CO=None, grid_dtype=F32):
    from fastsweep.kernels import sweep_conv as k

    geom = _geometry(mode, K, N, H, W, grid_dtype=grid_dtype)
    F = _features(B, K, C, h, w, dtype, channels_last)
    CO = CO or C
    wt = torch.zeros(CO, C, 3, 3)
    b = torch.zeros(CO) if bias else None
    fwd, bwd = ((k.sweep_conv_forward, k.sweep_conv_backward) if mode == "grid"
                else (k.sweep_conv_rig_forward, k.sweep_conv_rig_backward))
    T = fwd(F, *geom, wt, b, wrap, out_dtype)
    g = torch.zeros(T.shape, dtype=grad_dtype or T.dtype)
    for path in paths:  # the gather as deterministic mode runs it (its pinned tiles)
        bwd(g, F, *geom, wt, b, wrap, deterministic=path == "gather", path=path)


def _confidence(shape, dtype=F32, layout="contiguous", grads="all"):
    from fastsweep.kernels import confidence as k

    B, D, H, W = shape
    if layout == "contiguous":
        V = torch.zeros(shape, dtype=dtype)
    elif layout == "d_inner":  # channels-last responses: each pixel's hypotheses contiguous
        V = torch.zeros(B, H, W, D, dtype=dtype).permute(0, 3, 1, 2)
    elif layout == "h_inner":  # rows not contiguous in pixels (FLAT off), dV the same layout
        V = torch.zeros(B, D, W, H, dtype=dtype).transpose(2, 3)
    else:  # a column crop: V and its strided view, dV contiguous
        V = torch.zeros(B, D, H, W + 3, dtype=dtype)[..., :W]
    outs = k.softargmax_confidence_forward(V, 0.5)
    gmap = torch.zeros(B, H, W)
    given = {"all": "dvch", "index": "d", "confidence": "c", "value_entropy": "vh"}[grads]
    g = [gmap if c in given else None for c in "dvch"]
    k.softargmax_confidence_backward(V, outs[0], outs[3], outs[2], outs[5], outs[6], *g, 0.5)


def _resample(levels, B=2, H=64, W=128, D=64, dtype=F32, index_dtype=F32, wrap=True, mode="separate",
              channels_last=False, some_grads=False, int64=False):
    from fastsweep.kernels import resample as k

    # torch.empty: the benchmark's sizes cost address space only (no launch reads or writes them)
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    vols = [torch.empty(B, c, max(D // r, 1), max(H // r, 1), max(W // r, 1), dtype=dtype, memory_format=fmt)
            for c, r in levels]
    idx = torch.zeros(B, H, W, dtype=index_dtype)
    rs = [r for _, r in levels]
    with mock.patch.object(k, "_INT32_OFFSETS_BELOW", 0) if int64 else contextlib.nullcontext():
        out = k.resample_forward(vols, idx, rs, wrap)
        need = [i % 2 == 0 for i in range(len(vols))] if some_grads else None
        k.resample_backward(torch.empty_like(out), vols, idx, rs, wrap, volume_grads=need, index_grad_mode=mode)


# the network's five reductions, 16 channels a level: the binaries of its 32/64/64/64/128 at C = 16
# (a channel count and the strides it makes are 16-divisible either way), at the benchmark's
# B, H, W, D = 4, 160, 640, 96 (level sizes such as 24x40 at r = 4 are not 16-divisible)
NET_LEVELS = ((16, 2), (16, 4), (16, 8), (16, 16), (16, 32))
NET = dict(B=4, H=160, W=640, D=96)

SCENARIOS = [
    # softargmax_confidence: three dtypes, four layouts, subsets of the incoming gradients
    ("confidence f32", lambda: _confidence((2, 96, 16, 32))),
    ("confidence f16 d-inner", lambda: _confidence((2, 96, 16, 32), F16, "d_inner")),
    ("confidence bf16 h-inner", lambda: _confidence((4, 96, 16, 32), BF16, "h_inner")),
    ("confidence f32 cropped, g_index", lambda: _confidence((1, 37, 13, 29), F32, "cropped", "index")),
    ("confidence f32 g_confidence", lambda: _confidence((1, 48, 16, 32), F32, "contiguous", "confidence")),
    ("confidence bf16 g_value+g_entropy", lambda: _confidence((2, 192, 16, 32), BF16, "contiguous", "value_entropy")),
    # sweep (B, C, h, w, N, H, W): as tune_sweep's benchmark (1, 32, 400x384, 48, 320x80), both modes
    ("sweep grid f32", lambda: _sweep(1, 32, 16, 32, 16, 16, 32)),
    ("sweep grid f32 -> bf16, grad bf16", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, out_dtype=BF16)),
    ("sweep grid f32 channels-last", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, channels_last=True)),
    ("sweep grid bf16 channels-last", lambda: _sweep(4, 16, 16, 32, 16, 16, 32, dtype=BF16, channels_last=True)),
    ("sweep grid f16 -> f32", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, dtype=F16, out_dtype=F32)),
    ("sweep rig f32", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, "ocam")),
    ("sweep rig f32 -> bf16", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, "ocam", out_dtype=BF16)),
    ("sweep rig f32 channels-last", lambda: _sweep(4, 16, 16, 32, 16, 16, 32, "ocam", channels_last=True)),
    ("sweep rig bf16 channels-last", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, "ocam", BF16, channels_last=True)),
    ("sweep rig f16 -> f32", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, "ocam", F16, F32)),
    ("sweep Kannala-Brandt rig", lambda: _sweep(2, 8, 16, 32, 16, 16, 32, "kb")),
    ("sweep grid f64 -> f64", lambda: _sweep(1, 32, 16, 32, 16, 16, 32, grid_dtype=F64, out_dtype=F64,
                                             grad_dtype=F32)),
    ("sweep grid f16, K = C = 1, odd", lambda: _sweep(1, 1, 5, 6, 7, 3, 5, dtype=F16, grid_dtype=F16, K=1)),
    ("sweep per-batch grid f64, C = 7, grad bf16", lambda: _sweep(3, 7, 16, 32, 16, 16, 32, grid_dtype=F64,
                                                                  per_batch=True, grad_dtype=BF16)),
    # sweep_conv (B, C, h, w, N, H, W): the benchmark's (4, 16, 400x384, 48, 640x160); dot (C = 16)
    # and FMA (C < 16) paths, both modes, wrap on and off, deterministic, dtypes
    ("sweep_conv grid C16 f32", lambda: _sweep_conv(4, 16, 16, 32, 16, 32, 64, paths=("atomic", "gather"))),
    ("sweep_conv grid C16 bf16 channels-last", lambda: _sweep_conv(4, 16, 16, 32, 16, 32, 64, dtype=BF16,
                                                                   channels_last=True)),
    ("sweep_conv grid C8 f32 channels-last, zero columns, deterministic", lambda: _sweep_conv(
        4, 8, 16, 32, 16, 32, 64, channels_last=True, wrap=False, paths=("gather",))),
    ("sweep_conv grid C4 bf16, deterministic", lambda: _sweep_conv(4, 4, 16, 32, 16, 32, 64, dtype=BF16,
                                                                   paths=("gather",))),
    ("sweep_conv rig C16 f32", lambda: _sweep_conv(4, 16, 16, 32, 16, 32, 64, "ocam", paths=("atomic", "gather"))),
    ("sweep_conv rig C16 bf16 channels-last, deterministic", lambda: _sweep_conv(
        4, 16, 16, 32, 16, 32, 64, "ocam", BF16, channels_last=True, paths=("gather",))),
    ("sweep_conv rig C8 f32, no bias", lambda: _sweep_conv(1, 8, 16, 32, 16, 32, 64, "ocam", bias=False)),
    ("sweep_conv rig C4 bf16 -> f32, grad f32", lambda: _sweep_conv(4, 4, 16, 32, 16, 32, 64, "ocam", BF16,
                                                                    out_dtype=F32)),
    ("sweep_conv rig C16 f16, zero columns", lambda: _sweep_conv(2, 16, 16, 32, 16, 32, 64, "ocam", F16, wrap=False)),
    ("sweep_conv Kannala-Brandt C16 f32, deterministic", lambda: _sweep_conv(1, 16, 16, 32, 16, 32, 64, "kb",
                                                                             paths=("gather",))),
    ("sweep_conv grid f64 C16 f32, zero columns", lambda: _sweep_conv(1, 16, 16, 32, 16, 32, 64, grid_dtype=F64,
                                                                      wrap=False, paths=("atomic", "gather"))),
    ("sweep_conv grid C3 -> C5 f32, odd", lambda: _sweep_conv(3, 3, 7, 9, 5, 9, 19, CO=5, paths=("gather",))),
    # resample: the network's five levels at the benchmark's size, 1 to 8 levels per launch, more
    # than 8 (two launches, accumulating), dtypes, wrap, index-gradient modes, 64-bit offsets
    ("resample 5 levels f32", lambda: _resample(NET_LEVELS, **NET)),
    ("resample 5 levels f32, fused index gradient", lambda: _resample(NET_LEVELS, mode="fused", **NET)),
    ("resample 5 levels bf16 channels-last", lambda: _resample(NET_LEVELS, dtype=BF16, channels_last=True, **NET)),
    ("resample 1 level f16, index f16", lambda: _resample(((16, 2),), dtype=F16, index_dtype=F16)),
    ("resample 2 levels, zero columns", lambda: _resample(((16, 1), (32, 3)), H=48, W=96, wrap=False)),
    ("resample 3 levels, index bf16", lambda: _resample(((8, 2), (16, 4), (16, 8)), index_dtype=BF16)),
    ("resample 4 levels channels-last", lambda: _resample(((8, 2), (8, 4), (8, 8), (8, 16)), channels_last=True)),
    ("resample 4 levels, fused, some grads", lambda: _resample(((8, 2), (8, 4), (8, 8), (8, 16)), mode="fused",
                                                               some_grads=True)),
    ("resample 6 levels, int64 offsets", lambda: _resample(((4, 1), (4, 2), (4, 4), (4, 8), (4, 16), (4, 32)),
                                                           int64=True)),
    ("resample 7 levels", lambda: _resample(tuple((4, r) for r in (1, 2, 3, 4, 5, 6, 8)), H=120, W=240, D=48)),
    ("resample 8 levels", lambda: _resample(tuple((4, r) for r in (1, 2, 4, 8, 16, 32, 2, 4)))),
    ("resample 9 levels (two launches)", lambda: _resample(tuple((4, r) for r in (1, 2, 4, 8, 16, 32, 2, 4, 8)),
                                                           B=1, wrap=False)),
]


#: the benchmark-shaped scenarios: the table builds every candidate of every kernel they reach
BENCH_SCENARIOS = ("confidence f32", "sweep grid f32", "sweep rig f32", "sweep_conv grid C16 f32",
                   "sweep_conv rig C16 f32", "resample 5 levels f32")


def wide_index_launches(launches) -> list[Launch]:
    """What the launchers pick past 2^31 taps or feature pixels, out of a small recording's reach:
    int64 inverse-map entries (the sweep's and sweep_conv's gathers) and keys (the keys pass)."""
    wide = {"_sweep_keys_kernel": "KEYS", "_sweep_bwd_gather_kernel": "ENT", "_sweep_conv_bwd_gather_kernel": "ENT"}
    out, done = [], set()
    for ln in launches:
        name = ln.kernel.__name__
        if name in wide and name not in done:
            done.add(name)
            i = ln.kernel.arg_names.index(wide[name])
            args = list(ln.args)
            args[i] = args[i].to(torch.int64)
            out.append(Launch(ln.kernel, tuple(args), ln.kwargs, ln.scenario + f", int64 {wide[name]}"))
    return out


# ---- variants, candidates, the plan ----------------------------------------------------------


@dataclasses.dataclass
class Variant:
    """A distinct specialisation of a kernel apart from its tile: a launch as the binder sees it."""

    name: str  # the kernel's
    launch: Launch
    flags: dict  # the launcher's constexpr keyword flags
    key: str


@dataclasses.dataclass
class Build:
    variant: Variant
    tile: dict


_BACKEND = {}


def target():
    from triton.backends.compiler import GPUTarget

    return GPUTarget("cuda", 90, 32)


def backend():
    from triton.compiler import make_backend

    if "b" not in _BACKEND:
        _BACKEND["b"] = make_backend(target())
    return _BACKEND["b"]


def specialise(kernel, args, kwargs):
    """What a GPU launch of ``kernel[grid](*args, **kwargs)`` compiles: (signature, constexprs,
    attrs, options), by Triton's own binder and argument packing (triton/runtime/jit.py)."""
    from triton.runtime.jit import create_function_from_signature

    be = backend()
    binder = create_function_from_signature(kernel.signature, kernel.params, be)
    bound, spec, opts = binder(*args, **kwargs)
    return kernel._pack_args(be, kwargs, bound, spec, opts)  # triton's, as JITFunction.run calls it


def variants(launches) -> list[Variant]:
    tuned = tuned_of_kernels()
    out, seen = [], set()
    for ln in launches:
        name = ln.kernel.__name__
        tiles = tile_names(tuned.get(name))
        flags = {k: v for k, v in ln.kwargs.items() if k not in tiles}
        _, signature, constexprs, attrs = specialise(ln.kernel, ln.args, ln.kwargs)
        tile_idx = {i for i, n in enumerate(ln.kernel.arg_names) if n in tiles}
        key = repr((name, [(n, t) for n, t in signature.items() if n not in tiles],
                    sorted((k, repr(v)) for k, v in constexprs.items() if k[0] not in tile_idx), sorted(attrs.items())))
        if key not in seen:
            seen.add(key)
            out.append(Variant(name, ln, flags, key))
    return out


def candidates(name: str, launches) -> list[dict]:
    """The tiles a kernel can run: its Tuned list, or the one tile its launcher passes."""
    t = tuned_of_kernels().get(name)
    if t is not None:
        return [dict(c) for c in t.configs]
    kw = next(ln.kwargs for ln in launches if ln.kernel.__name__ == name)
    return [{k: v for k, v in kw.items() if k.startswith("BLOCK") or k == "num_warps"}]


def features(v: Variant, tile: dict, signature: dict) -> set:
    """What a build exercises: each launcher flag's value (each element of a tuple flag), each
    argument's type (a pointer's dtype, an integer equal to 1 made a constant), the tile, and
    each pair of a boolean flag's value with a boolean tile constexpr's (the dot path with
    half-precision operands, say)."""
    out = {("tile", json.dumps(tile, sort_keys=True))}
    for k, x in v.flags.items():
        for e in (x if isinstance(x, tuple) else (x,)):
            out.add((k, repr(e)))
    for k, t in signature.items():
        if k not in v.flags and k not in tile:
            out.add((k, t))
    for k, x in v.flags.items():
        for tk, tx in tile.items():
            if isinstance(x, bool) and isinstance(tx, bool):
                out.add((k, repr(x), tk, repr(tx)))
    return out


def plan(launches, every: bool = False, only=None, bench: bool = False) -> list[Build]:
    """The builds: every candidate with every variant (``every``), or a cover of them: builds
    chosen greedily until every :func:`features` value of every (variant, candidate) pair is
    built once: each candidate, each flag value, each argument type, each boolean flag and tile
    pair, without the whole product. ``bench`` adds every candidate at the variants of
    :data:`BENCH_SCENARIOS` (the table's)."""
    builds = []
    by_kernel: dict = {}
    for v in variants(launches):
        by_kernel.setdefault(v.name, []).append(v)
    for name, vs in by_kernel.items():
        if only and name not in only:
            continue
        tiles = candidates(name, launches)
        pairs = [Build(v, t) for v in vs for t in tiles]
        if every:
            builds += pairs
            continue
        sigs = {id(v): specialise(v.launch.kernel, v.launch.args, v.launch.kwargs)[1] for v in vs}
        feats = [features(b.variant, b.tile, sigs[id(b.variant)]) for b in pairs]
        todo = set().union(*feats)
        chosen = []
        while todo:
            best = max(range(len(pairs)), key=lambda i: len(feats[i] & todo))  # first of the best: benchmark-like
            chosen.append(best)
            todo -= feats[best]
        if bench:
            chosen += [i for i, b in enumerate(pairs)
                       if b.variant.launch.scenario in BENCH_SCENARIOS and i not in chosen]
        builds += [pairs[i] for i in chosen]
    return builds


# ---- building ---------------------------------------------------------------------------------


def _ptxas_report(log: str, name: str) -> dict:
    props = re.search(rf"Function properties for {re.escape(name)}\s*\n\s*(\d+) bytes stack frame, (\d+) bytes spill "
                      r"stores, (\d+) bytes spill loads", log)
    regs = re.search(rf"Compiling entry function '{re.escape(name)}'.*?Used (\d+) registers", log, re.S)
    if not props or not regs:
        raise RuntimeError(f"{name}: no ptxas resource report in:\n{log[-2000:]}")
    return {"regs": int(regs.group(1)), "stack": int(props.group(1)), "spill_stores": int(props.group(2)),
            "spill_loads": int(props.group(3))}


def _ptxas_verbose(ptx: str, name: str) -> dict:
    # a build Triton's cache answered ran no ptxas: its PTX through the same ptxas, verbose
    from triton.backends.nvidia.compiler import get_ptxas, sm_arch_from_capability

    with tempfile.TemporaryDirectory() as d:
        src = os.path.join(d, "k.ptx")
        with open(src, "w") as fh:
            fh.write(ptx)
        p = subprocess.run([get_ptxas(90).path, "-v", f"--gpu-name={sm_arch_from_capability(90)}", src, "-o",
                            src + ".o"], capture_output=True, text=True)
    return _ptxas_report(p.stdout + p.stderr, name)


def _resources(ck, log: str) -> dict:
    """Registers, spill stores / loads, stack frame of a compiled kernel: from ptxas's report in
    ``log`` (a fresh build), else from the report kept beside Triton's cache entry, else from
    running ptxas again on its PTX (a build Triton's cache answered)."""
    from triton import knobs

    path = os.path.join(knobs.cache.dir, "fastsweep-ptxas", f"{ck.metadata.hash}.json")
    if "ptxas info" in log:
        res = _ptxas_report(log, ck.metadata.name)
    elif os.path.isfile(path):
        with open(path) as fh:
            return json.load(fh)
    else:
        res = _ptxas_verbose(ck.asm["ptx"], ck.metadata.name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(f"{path}.{os.getpid()}", "w") as fh:
        json.dump(res, fh)
    os.replace(f"{path}.{os.getpid()}", path)
    return res


def build(b: Build, promises=None) -> dict:
    """Compile one build for sm_90; a row: kernel, tile, scenario, flags, resources, seconds, error.
    ``promises``: as :data:`PROMISES` (the default)."""
    from triton import knobs
    from triton.compiler import ASTSource

    v = b.variant
    row = {"kernel": v.name, "tile": b.tile, "scenario": v.launch.scenario,
           "flags": {k: str(x) for k, x in v.flags.items()}, "variant": v.key}
    t0 = time.time()
    try:
        kwargs = {**v.flags, **b.tile}
        options, signature, constexprs, attrs = specialise(v.launch.kernel, v.launch.args, kwargs)
        log = io.StringIO()
        knobs.nvidia.dump_ptxas_log = True  # ptxas's own report of this build, printed by Triton
        with contextlib.redirect_stdout(log):
            ck = triton.compile(ASTSource(v.launch.kernel, signature, constexprs, attrs), target=target(),
                                options=options.__dict__)
        text = log.getvalue()
        res = _resources(ck, text)
        row.update(res, shared=ck.metadata.shared, cached="ptxas info" not in text)
        problems = []
        if ck.metadata.shared > SM90_SHARED_BYTES:
            problems.append(f"shared memory {ck.metadata.shared} B > {SM90_SHARED_BYTES} B of an sm_90 block")
        problems += broken_promises(v.name, row["flags"], res, promises)
        if problems:
            row["error"] = "; ".join(problems)
    except Exception as e:  # noqa: BLE001 - every failure is a row
        msg = str(e).strip().splitlines()
        row["error"] = f"{type(e).__name__}: {msg[0] if msg else ''}"
        row["error_detail"] = str(e)[-4000:]
    row["seconds"] = round(time.time() - t0, 2)
    return row


_PLAN: list = []


def _build_index(i: int) -> dict:
    return build(_PLAN[i])


def build_all(builds: list[Build], jobs: int = 1, echo=print) -> list[dict]:
    """Every build's row, in the builds' order, ``jobs`` at a time (forked workers share the
    recorded launches); each row is echoed as it lands."""
    if jobs <= 1:
        rows = []
        for b in builds:
            rows.append(build(b))
            echo(format_row(rows[-1]))
        return rows
    import concurrent.futures as cf
    import multiprocessing

    _PLAN[:] = builds
    with cf.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork")) as ex:
        futures = {ex.submit(_build_index, i): i for i in range(len(builds))}
        rows = [None] * len(builds)
        for fut in cf.as_completed(futures):
            rows[futures[fut]] = fut.result()
            echo(format_row(rows[futures[fut]]))
    return rows


def format_row(r: dict) -> str:
    tile = " ".join(f"{k}={v}" for k, v in r["tile"].items())
    what = (f"FAILED {r['error']}" if "error" in r and "regs" not in r else
            f"regs {r['regs']} spills {r['spill_stores']} stack {r['stack']} shared {r['shared']}"
            + (f"  <- {r['error']}" if "error" in r else ""))
    return f"{r['kernel']:34s} {tile:60s} {r['scenario']:45s} {what} ({r['seconds']} s)"


# ---- the checks catch what they are for ---------------------------------------------------------


@triton.jit
def _planted_bad_dot_kernel(A, B, C, BLOCK: tl.constexpr):
    # an 8x8 tl.dot: the interpreter runs it, the compiler needs every dot dimension >= 16
    r = tl.arange(0, BLOCK)
    a = tl.load(A + r[:, None] * BLOCK + r[None, :])
    b = tl.load(B + r[:, None] * BLOCK + r[None, :])
    tl.store(C + r[:, None] * BLOCK + r[None, :], tl.dot(a, b))


@triton.jit
def _planted_spill_kernel(X, Y, BLOCK: tl.constexpr):
    # 16384 values live at once in one warp (the max is needed before any is written): spills
    r = tl.arange(0, BLOCK)
    x = tl.load(X + r)
    tl.store(Y + r, x - tl.max(x, 0))


def self_check() -> list[dict]:
    """Two planted kernels through :func:`build`: a compile error and spills over a bound of 0.
    Each row must carry an error (``expect``: what it must say)."""
    t = torch.zeros(64)
    rows = []
    for kernel, args, block, expect in ((_planted_bad_dot_kernel, (t, t, t), 8, "CompilationError"),
                                        (_planted_spill_kernel, (t, t), 16384, "spill stores")):
        launch = Launch(kernel, args, {"BLOCK": block}, "planted")
        row = build(Build(Variant(kernel.__name__, launch, {}, kernel.__name__), {"BLOCK": block, "num_warps": 1}),
                    promises={kernel.__name__: [({"spill_stores": 0}, {})]})
        row["expect"] = expect
        row["caught"] = expect in row.get("error", "")
        rows.append(row)
    return rows


# ---- what the builds must cover -----------------------------------------------------------------


def coverage(launches, rows, every: bool = False) -> list[str]:
    """What no build reached: a kernel of the package, one of the two values of a launcher's
    boolean flag (no scenario made it), and a :func:`features` value of the plan (``every``: a
    variant and candidate pair). Empty when everything was built."""
    problems = []
    built = {r["kernel"] for r in rows}
    for name in package_kernels():
        if name not in built:
            problems.append(f"{name}: no launch recorded or built (add a scenario that reaches it)")
    vs = variants(launches)
    sigs = {v.key: specialise(v.launch.kernel, v.launch.args, v.launch.kwargs)[1] for v in vs}
    by_key = {v.key: v for v in vs}
    done = {(r["variant"], json.dumps(r["tile"], sort_keys=True)) for r in rows}
    for name in sorted(built):
        mine = [v for v in vs if v.name == name]
        tiles = candidates(name, launches)
        want = {(v.key, json.dumps(t, sort_keys=True)) for v in mine for t in tiles}
        if every:
            problems += [f"{name}: {t} with variant {k[:160]} not built" for k, t in sorted(want - done)]
        else:
            need = set().union(*(features(by_key[k], json.loads(t), sigs[k]) for k, t in want))
            got = set().union(set(), *(features(by_key[k], json.loads(t), sigs[k]) for k, t in done & want))
            problems += [f"{name}: {f} not built" for f in sorted(need - got, key=repr)]
        flags: dict = {}
        for v in mine:
            for k, x in v.flags.items():
                if isinstance(x, bool):
                    flags.setdefault(k, set()).add(x)
        for k, vals in flags.items():
            if len(vals) < 2:
                problems.append(f"{name}: flag {k} launched only as {vals.pop()} (add a scenario with the other)")
    return problems


# ---- the table ----------------------------------------------------------------------------------


def table(rows) -> str:
    """Markdown: per kernel, benchmark-shaped variant (:data:`BENCH_SCENARIOS`) and candidate
    tile, the registers, spill stores, stack frame and shared memory of the build; beside them
    the most registers and spill stores over every variant of that tile that was built."""
    worst: dict = {}
    for r in rows:
        if "regs" in r:
            w = worst.setdefault((r["kernel"], json.dumps(r["tile"])), [0, 0, 0])
            w[0], w[1], w[2] = max(w[0], r["regs"]), max(w[1], r["spill_stores"]), w[2] + 1
    lines = ["| kernel | variant | tile | registers | spill stores B | stack B | shared B | all variants built: "
             "most registers / spill stores (variants) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    order = {name: i for i, name in enumerate(dict.fromkeys(r["kernel"] for r in rows))}
    tuned = tuned_of_kernels()

    def place(r):  # kernel, then benchmark variant, then the candidate's place in its list
        tiles = tuned[r["kernel"]].configs if r["kernel"] in tuned else []
        return (order[r["kernel"]], BENCH_SCENARIOS.index(r["scenario"]) if r["scenario"] in BENCH_SCENARIOS else -1,
                tiles.index(r["tile"]) if r["tile"] in tiles else -1)

    seen = set()
    for r in sorted(rows, key=place):
        key = (r["kernel"], r["scenario"], json.dumps(r["tile"]))
        if "regs" not in r or r["scenario"] not in BENCH_SCENARIOS or key in seen:
            continue
        seen.add(key)
        tile = " ".join(f"{k.replace('BLOCK_', '')}={int(v) if isinstance(v, bool) else v}"
                        for k, v in r["tile"].items())
        w = worst[(r["kernel"], json.dumps(r["tile"]))]
        lines.append(f"| `{r['kernel']}` | {r['scenario']} | {tile} | {r['regs']} | {r['spill_stores']} | "
                     f"{r['stack']} | {r['shared']} | {w[0]} / {w[1]} ({w[2]}) |")
    return "\n".join(lines)


def run(every: bool = False, only=None, jobs: int = 1, echo=print, bench: bool = False) -> dict:
    """Record, plan, build; the report (rows, coverage problems, seconds)."""
    t0 = time.time()
    launches = record()
    builds = plan(launches, every, only, bench)
    echo(f"{len(launches)} launches recorded, {len(variants(launches))} variants, {len(builds)} builds "
         f"({'every candidate x variant' if every else 'plan'}), {jobs} at a time")
    rows = build_all(builds, jobs, echo)
    problems = [] if only else coverage(launches, rows, every)
    planted = self_check()
    for r in planted:
        echo(f"planted {r['kernel']}: {'caught' if r['caught'] else 'NOT CAUGHT'} ({r.get('error', 'no error')})")
    problems += [f"{r['kernel']}: the check did not catch it ({r.get('error', 'no error')})" for r in planted
                 if not r["caught"]]
    failed = [r for r in rows if "error" in r]
    # CPU seconds of this process and its builders (ptxas, forked workers): the time on an idle
    # machine with one core, whatever else the machine was running
    cpu = sum(getattr(resource.getrusage(w), f) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
              for f in ("ru_utime", "ru_stime"))
    return {"rows": rows, "self_check": planted, "promises": {k: [[b, w] for b, w in v] for k, v in PROMISES.items()},
            "coverage_problems": problems,
            "failed": len(failed), "builds": len(rows),
            "seconds": round(time.time() - t0, 1), "cpu_seconds": round(cpu, 1), "jobs": jobs,
            "cached": sum(bool(r.get("cached")) for r in rows), "triton": __import__("triton").__version__}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", action="store_true", help="every candidate with every variant (the RESULTS table)")
    ap.add_argument("--table", action="store_true", help="also every candidate at the benchmark-shaped variants, "
                    "and the markdown table of registers, spills, shared memory")
    ap.add_argument("--json", help="write the report here")
    ap.add_argument("-j", "--jobs", type=int, default=min(4, os.cpu_count() or 1), help="builds at a time")
    args = ap.parse_args()
    if args.jobs < 1:
        raise SystemExit(f"--jobs: expected a positive number, got {args.jobs}")
    only = set(os.environ["ONLY"].split(",")) if os.environ.get("ONLY") else None
    rep = run(args.every, only, args.jobs, echo=lambda s: print(s, flush=True), bench=args.table)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rep, fh, indent=1, default=str)
    for p in rep["coverage_problems"]:
        print("NOT COVERED:", p)
    for r in rep["rows"]:
        if "error" in r:
            print("FAILED:", format_row(r))
    if args.table:
        print(table(rep["rows"]))
    print(f"{rep['builds']} builds ({rep['cached']} from Triton's cache), {rep['failed']} failed, "
          f"{len(rep['coverage_problems'])} coverage problems; {rep['seconds']} s, {rep['cpu_seconds']} CPU s, "
          f"{rep['jobs']} at a time")
    raise SystemExit(1 if rep["failed"] or rep["coverage_problems"] else 0)


if __name__ == "__main__":
    main()
