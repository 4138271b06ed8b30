"""Benchmark of ``fastsweep.sweep_conv`` (issue 19) on CUDA: the fused full-resolution sweep +
3×3 stride-2 transfer convolution against the two-step path it replaces.

    python bench/bench_sweep_conv.py [--quick]       # on the GPU (also a section of bench/gpu_check.py)
    python bench/bench_sweep_conv.py --cpu-dry-run   # every code path on the CPU, interpreted, tiny sizes

Problem (the paper's, SPEC §4): the default rig (four 220° 800×768 OCam cameras), features at
stride 2 (400×384), every other one of D = 96 spheres (48), the full output resolution 640×160
swept and convolved to 80×320; B = 1 and 4, C = C_out = 4, 8, 16; float32 and bfloat16 features.

Contenders, each timed from CUDA-graph replays (GPU time) and by ``do_bench`` (wall time), forward
and forward + backward (gradients to the features, the weight and the bias), with the peak memory
of forward + backward:

* ``fused``: ``fs.sweep_conv`` in mode (b) (the rig projected in the kernel), columns wrapping;
  ``fused_zero``: columns zero-padded (OmniMVS); ``fused_det``: deterministic mode;
  ``fused_grid``: mode (a) on a full-resolution grid;
* ``two_step``: what OmniMVS does, ``fs.sweep`` at full resolution then cuDNN's convolution
  (``conv3d`` with a 1×3×3 kernel over the camera-major volume: no transpose), zero padding;
  ``two_step_wrap``: the same with one wrapped column padded on each side first.

Byte floor (what any implementation must move): forward = the features read once + the output
written once; forward + backward adds the incoming gradient read once, the feature gradient written
once and the features read again (for the weight gradient). % of copy = floor / time against the
copy bandwidth measured in the same run.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time

if __name__ == "__main__" and "--cpu-dry-run" in sys.argv:
    os.environ.setdefault("TRITON_INTERPRET", "1")  # before triton is imported
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
import torch.nn.functional as Fn  # noqa: E402

import fastsweep as fs  # noqa: E402
import fastsweep.ops.sweep  # noqa: E402,F401
import fastsweep.ops.sweep_conv  # noqa: E402,F401
import fastsweep.reference.sweep_conv  # noqa: E402,F401
from bench import harness  # noqa: E402
from bench.bench_sweep import Deterministic, part, random_grid  # noqa: E402
from fastsweep import synthetic  # noqa: E402
from fastsweep.testing import tolerance_check  # noqa: E402

sweep_ops = sys.modules["fastsweep.ops.sweep"]
conv_ops = sys.modules["fastsweep.ops.sweep_conv"]
ref_mod = sys.modules["fastsweep.reference.sweep_conv"]

# the benchmark's sizes (a CPU dry run shrinks them: see _cpu_dry_run)
BATCHES, CHANNELS, DTYPES = (1, 4), (4, 8, 16), (torch.float32, torch.bfloat16)
N_SPHERES, SIZE, STRIDE = 48, (160, 640), 2  # SIZE: the full resolution swept; the output is half of it
DEVICE, RIG_SCALE = "cuda", 1.0
CHECK = {"B": 2, "C": (4, 16), "stride": 4, "every": 12, "size": (40, 160), "random": (3, 9, 17)}
TILE_CHECK = {"B": 3, "N": 4, "grid": (5, 13, 21)}  # every candidate tile: per-batch random grid (N, H, W)
CHOSEN = (1, 16)  # (B, C) checked against the reference with the tuned tiles at the full size
INT64 = (14, 32)  # B, C: an output past 2^31 elements (bfloat16)


class Problem:
    """The benchmark geometry at batch B, C = C_out channels, features in ``dtype``."""

    def __init__(self, B: int, C: int, dtype=torch.float32, size=None, n_spheres=None, stride=None, seed=0):
        self.B, self.C, self.dtype = B, C, dtype
        self.size, self.N, self.stride = size or SIZE, n_spheres or N_SPHERES, stride or STRIDE
        self.rig = synthetic.default_rig(RIG_SCALE)
        self.K = len(self.rig)
        self.q = fs.inverse_depths(2 * self.N, self.rig.min_depth)[::2].contiguous()
        self.H, self.W = self.size
        self.H2, self.W2 = (self.H + 1) // 2, (self.W + 1) // 2
        ih, iw = self.rig.cameras[0].image_size
        self.h, self.w = ih // self.stride, iw // self.stride
        self.rig_tensors = sweep_ops.rig_tensors(self.rig, self.q, self.size, self.stride, 45.0, DEVICE)
        g = torch.Generator(device=DEVICE).manual_seed(seed)
        self.weight = (torch.randn(C, C, 3, 3, device=DEVICE, generator=g) / math.sqrt(9 * C))
        self.bias = torch.randn(C, device=DEVICE, generator=g)
        self._grid = None

    @property
    def grid(self):
        if self._grid is None:  # 8 bytes a full-resolution point: built only for the grid contender
            self._grid = fs.sweep_grid(self.rig, self.q, self.H, self.W, stride=self.stride, device=DEVICE)
        return self._grid

    def features(self, seed=0):
        g = torch.Generator(device=DEVICE).manual_seed(seed)
        f = torch.randn(self.B * self.K, self.C, self.h, self.w, device=DEVICE, generator=g)
        return f.view(self.B, self.K, self.C, self.h, self.w).to(self.dtype)

    def out_shape(self):
        return self.B, self.K * self.C, self.N, self.H2, self.W2

    def floor_bytes(self, fb=False):
        e = torch.empty(0, dtype=self.dtype).element_size()
        feats = self.B * self.K * self.C * self.h * self.w * e
        out = self.B * self.K * self.C * self.N * self.H2 * self.W2 * e
        return feats + out + (2 * feats + out if fb else 0)

    def full_volume_bytes(self):
        e = torch.empty(0, dtype=self.dtype).element_size()
        return self.B * self.K * self.C * self.N * self.H * self.W * e


def two_step(pb: Problem, F, weight, bias, wrap_x: bool):
    """OmniMVS's way: the full-resolution volume, then cuDNN's 3×3 stride-2 convolution per sphere
    (conv3d with a 1×3×3 kernel over (B·K, C, N, H, W): the camera-major volume as it is)."""
    S = sweep_ops.sweep_packed(F, *pb.rig_tensors)
    x = S.view(pb.B * pb.K, pb.C, pb.N, pb.H, pb.W)
    w3 = weight.to(F.dtype)[:, :, None]
    b = bias.to(F.dtype)
    if wrap_x:
        x = Fn.pad(x, (1, 1, 0, 0, 0, 0), mode="circular")
        T = Fn.conv3d(x, w3, b, stride=(1, 2, 2), padding=(0, 1, 0))
    else:
        T = Fn.conv3d(x, w3, b, stride=(1, 2, 2), padding=(0, 1, 1))
    return T.reshape(pb.out_shape())


def fused(pb: Problem, F, weight, bias, wrap_x: bool, mode: str = "rig"):
    if mode == "grid":
        return fs.sweep_conv(F, weight, bias, grid=pb.grid, wrap_x=wrap_x)
    return conv_ops.sweep_conv_packed(F, weight, bias, *pb.rig_tensors, wrap_x=wrap_x)


# ---- correctness -------------------------------------------------------------------------------


class _FirstTiles:
    """Every sweep_conv kernel (and the inverse map's) on its first candidate: the correctness
    cases are many keys of awkward sizes, and tuning each would cost minutes."""

    def __enter__(self):
        from fastsweep.kernels import sweep as sk
        from fastsweep.kernels import sweep_conv as k

        self.stack = contextlib.ExitStack()
        for t in (k._fwd, k._bwd_dw, k._bwd_atomic, k._bwd_gather, sk._keys):
            self.stack.enter_context(t.forcing(t.configs[0]))
        return self

    def __exit__(self, *exc):
        self.stack.close()


def _d(t):
    return None if t is None else t.double()


def _abs(t):
    return None if t is None else t.double().abs()


def _check(row, T, grads, F, grid6, weight, bias, wrap_x, g, out_dtype=None):
    """T and (dF, dW, dB) against the reference (same dtype and float64) by the tolerance rule."""
    row["T"] = tolerance_check("T", T, ref_mod.sweep_conv_forward(F, grid6, weight, bias, wrap_x, out_dtype),
                               ref_mod.sweep_conv_forward(_d(F), _d(grid6), _d(weight), _d(bias), wrap_x),
                               scale=ref_mod.sweep_conv_forward(_abs(F), _d(grid6), _abs(weight), _abs(bias), wrap_x))
    if g is None:
        return
    same = ref_mod.sweep_conv_backward(g, F, grid6, weight, bias, wrap_x)
    r64 = ref_mod.sweep_conv_backward(_d(g), _d(F), _d(grid6), _d(weight), _d(bias), wrap_x)
    scale = ref_mod.sweep_conv_backward(_abs(g), _abs(F), _d(grid6), _abs(weight), _abs(bias), wrap_x)
    for name, a, r, r6, sc in zip(("dF", "dW", "dB"), grads, same, r64, scale):
        if a is not None:
            row[name] = tolerance_check(name, a, r, r6, scale=sc)


def check_correctness(seed=None) -> list[dict]:
    """Kernels vs the reference on fresh random data: float32/bfloat16/float16 features, both
    modes and per-batch random grids (border, NaN, inf coordinates), wrap on and off, the FMA
    (C = 4) and dot (C = 16) paths, both feature-gradient paths, with and without a bias."""
    from fastsweep.kernels import sweep_conv as k

    g = torch.Generator(device=DEVICE)
    g.seed() if seed is None else g.manual_seed(seed)
    rows = []
    with _FirstTiles():
        for C in CHECK["C"]:
            pb = Problem(CHECK["B"], C, size=CHECK["size"], n_spheres=96 // CHECK["every"] // 2,
                         stride=CHECK["stride"])
            real = fs.sweep_grid(pb.rig, pb.q, pb.H, pb.W, stride=pb.stride, device=DEVICE)[None]
            for dtype, out_dtype, wrap_x, has_bias in ((torch.float32, None, True, True),
                                                       (torch.bfloat16, None, False, True),
                                                       (torch.float16, torch.float32, True, False),
                                                       (torch.bfloat16, torch.float32, True, True)):
                for mode in ("grid", "rig", "random_per_batch_grid"):
                    F = torch.randn(pb.B, pb.K, C, pb.h, pb.w, device=DEVICE, generator=g).to(dtype)
                    grid = (random_grid(pb.K, *CHECK["random"], pb.h, pb.w, pb.B, g)
                            if mode == "random_per_batch_grid" else real)
                    bias = pb.bias if has_bias else None
                    row = {"C": C, "dtype": str(dtype)[6:], "out": str(out_dtype or dtype)[6:], "wrap": wrap_x,
                           "bias": has_bias, "mode": mode}
                    try:
                        if mode == "rig":
                            T = k.sweep_conv_rig_forward(F, *pb.rig_tensors, pb.weight, bias, wrap_x, out_dtype)
                            row["equals_grid_mode"] = bool(torch.equal(
                                T, k.sweep_conv_forward(F, grid, pb.weight, bias, wrap_x, out_dtype)))
                        else:
                            T = k.sweep_conv_forward(F, grid, pb.weight, bias, wrap_x, out_dtype)
                        gr = torch.randn(T.shape, device=DEVICE, generator=g).to(T.dtype)
                        geom = pb.rig_tensors if mode == "rig" else (grid,)
                        bwd = k.sweep_conv_rig_backward if mode == "rig" else k.sweep_conv_backward
                        for path in ("atomic", "gather"):
                            grads = bwd(gr, F, *geom, pb.weight, bias, wrap_x, path=path)
                            sub = {}
                            _check(sub, T, grads, F, grid, pb.weight, bias, wrap_x, gr, out_dtype)
                            row.update({f"{n}_{path}" if n != "T" else n: v for n, v in sub.items()})
                        row["ok"] = row.get("equals_grid_mode", True)
                    except AssertionError as e:
                        row["ok"] = False
                        row["error"] = str(e)
                    rows.append(row)
                    print("correctness", row, flush=True)
            del pb
    return rows


def check_every_tile(seed=None) -> list[dict]:
    """Every candidate of each kernel forced, on a per-batch random grid (border, NaN, inf)."""
    from fastsweep.kernels import sweep_conv as k

    g = torch.Generator(device=DEVICE)
    g.seed() if seed is None else g.manual_seed(seed)
    rows = []
    for C in CHECK["C"]:
        pb = Problem(TILE_CHECK["B"], C, size=CHECK["size"], n_spheres=TILE_CHECK["N"], stride=CHECK["stride"])
        F = torch.randn(pb.B, pb.K, C, pb.h, pb.w, device=DEVICE, generator=g)
        grid = random_grid(pb.K, *TILE_CHECK["grid"], pb.h, pb.w, pb.B, g)
        T0 = k.sweep_conv_forward(F, grid, pb.weight, pb.bias, True)
        gr = torch.randn(T0.shape, device=DEVICE, generator=g)
        runs = ((k._fwd, lambda: (k.sweep_conv_forward(F, grid, pb.weight, pb.bias, True), None)),
                (k._bwd_dw, lambda: (T0, k.sweep_conv_backward(gr, F, grid, pb.weight, pb.bias, True,
                                                               (False, True, True)))),
                (k._bwd_atomic, lambda: (T0, k.sweep_conv_backward(gr, F, grid, pb.weight, pb.bias, True,
                                                                   (True, False, False), path="atomic"))),
                (k._bwd_gather, lambda: (T0, k.sweep_conv_backward(gr, F, grid, pb.weight, pb.bias, True,
                                                                   (True, False, False), path="gather"))))
        for tuned, fn in runs:
            for cfg in tuned.configs:
                row = {"C": C, "kernel": tuned.kernel.__name__, "tile": str(cfg)}
                try:
                    with tuned.forcing(cfg):
                        T, grads = fn()
                    _check(row, T, grads or (None, None, None), F, grid, pb.weight, pb.bias, True,
                           gr if grads else None)
                    row["ok"] = True
                except AssertionError as e:
                    row["ok"] = False
                    row["error"] = str(e)
                rows.append(row)
                print("tile", row, flush=True)
    return rows


def check_determinism(pb: Problem) -> dict:
    """Identical bits in deterministic mode: dF, dW and dB twice, after rebuilding the inverse
    map, and with other tiles forced around the call (deterministic mode pins its own: the
    tuner's timing-based choice must not change the bits)."""
    from fastsweep.kernels import sweep as sk
    from fastsweep.kernels import sweep_conv as k

    F = pb.features()
    g = torch.randn(pb.out_shape(), device=DEVICE)
    args = (g, F, *pb.rig_tensors, pb.weight, pb.bias, True)
    with Deterministic():
        a = k.sweep_conv_rig_backward(*args)
        b = k.sweep_conv_rig_backward(*args)
        sk.clear_inverse_maps()
        c = k.sweep_conv_rig_backward(*args)
        with k._bwd_gather.forcing(k._BWD_GATHER_TILES[-1]), k._bwd_dw.forcing(k._DW_TILES[-1]):
            d = k.sweep_conv_rig_backward(*args)
    fast = k.sweep_conv_rig_backward(*args, path="atomic")
    res = {"repeat_equal": all(torch.equal(x, y) for x, y in zip(a, b)),
           "rebuilt_map_equal": all(torch.equal(x, y) for x, y in zip(a, c)),
           "tiles_pinned_equal": all(torch.equal(x, y) for x, y in zip(a, d)),
           "atomic_vs_gather_dF_max_abs": float((fast[0] - a[0]).abs().max())}
    res["ok"] = res["repeat_equal"] and res["rebuilt_map_equal"] and res["tiles_pinned_equal"]
    print("determinism", res, flush=True)
    return res


def check_chosen() -> list[dict]:
    """The tuned tiles at the benchmark size against the reference there (fresh data, rig mode)."""
    from fastsweep.kernels import sweep_conv as k

    rows = []
    B, C = CHOSEN
    for dtype in DTYPES:
        pb = Problem(B, C, dtype, seed=int(time.time()))
        F = pb.features(seed=int(time.time()) + 1)
        grid6 = ref_mod.packed_grid(pb.rig_tensors)
        row = {"B": B, "C": C, "dtype": str(dtype)[6:]}
        try:
            T = k.sweep_conv_rig_forward(F, *pb.rig_tensors, pb.weight, pb.bias, True)
            gr = torch.randn(T.shape, device=DEVICE).to(T.dtype)
            for path in ("atomic", "gather"):
                grads = k.sweep_conv_rig_backward(gr, F, *pb.rig_tensors, pb.weight, pb.bias, True, path=path)
                sub = {}
                _check(sub, T, grads, F, grid6, pb.weight, pb.bias, True, gr)
                row.update({f"{n}_{path}": v for n, v in sub.items()})
                del grads
            row["ok"] = True
        except AssertionError as e:
            row["ok"] = False
            row["error"] = str(e)
        rows.append(row)
        print("chosen tiles", row, flush=True)
        del pb, F, grid6
        torch.cuda.empty_cache()
    return rows


def check_int64() -> dict:
    """An output past 2^31 elements (bfloat16): the last batch's output and its deterministic
    feature gradient equal a B = 1 run on that batch bit for bit."""
    from fastsweep.kernels import sweep_conv as k

    B, C = INT64
    pb = Problem(B, C, torch.bfloat16)
    F = pb.features()
    res = {"elements": math.prod(pb.out_shape())}
    with _FirstTiles():
        geom = pb.rig_tensors
        T = k.sweep_conv_rig_forward(F, *geom, pb.weight, pb.bias, True)
        last = k.sweep_conv_rig_forward(F[-1:].contiguous(), *geom, pb.weight, pb.bias, True)
        res["forward_last_batch_equal"] = bool(torch.equal(T[-1:], last))
        dF = k.sweep_conv_rig_backward(T, F, *geom, pb.weight, pb.bias, True, (True, False, False), path="gather")[0]
        d1 = k.sweep_conv_rig_backward(T[-1:].contiguous(), F[-1:].contiguous(), *geom, pb.weight, pb.bias, True,
                                       (True, False, False), path="gather")[0]
        res["backward_last_batch_equal"] = bool(torch.equal(dF[-1:], d1))
        del T, last, dF, d1
    res["ok"] = res["forward_last_batch_equal"] and res["backward_last_batch_equal"]
    print("int64", res, flush=True)
    del F, pb
    torch.cuda.empty_cache()
    return res


# ---- timing ------------------------------------------------------------------------------------


def _time(row, name, fn):
    fn()  # tunes / builds the inverse map outside the timing
    torch.cuda.synchronize()
    row[f"{name}_ms"] = harness.bench(fn)
    row[f"{name}_graph_ms"] = harness.graph_ms(fn)


CONTENDERS = (
    # name, forward (pb, F, weight, bias), deterministic
    ("fused", lambda pb, F, w, b: fused(pb, F, w, b, True), False),
    ("fused_zero", lambda pb, F, w, b: fused(pb, F, w, b, False), False),
    ("fused_det", lambda pb, F, w, b: fused(pb, F, w, b, True), True),
    ("fused_grid", lambda pb, F, w, b: fused(pb, F, w, b, True, "grid"), False),
    ("two_step", lambda pb, F, w, b: two_step(pb, F, w, b, False), False),
    ("two_step_wrap", lambda pb, F, w, b: two_step(pb, F, w, b, True), False),
)


def run_size(B: int, C: int, dtype, copy_gbs, names=None) -> list[dict]:
    """Timing rows at batch B, C = C_out channels, features in ``dtype``: every contender of
    :data:`CONTENDERS` (``names``: only those; the two-step path is the ratios' base)."""
    pb = Problem(B, C, dtype)
    feats = [pb.features(seed=s) for s in range(2)]
    g = torch.randn(pb.out_shape(), device=DEVICE).to(dtype)
    rows = []
    for name, fwd, det in CONTENDERS:
        if names is not None and name not in names:
            continue
        row = {"B": B, "C": C, "dtype": str(dtype)[6:], "contender": name,
               "floor_fwd_MB": pb.floor_bytes() / 1e6, "floor_fb_MB": pb.floor_bytes(True) / 1e6,
               "full_volume_MB": pb.full_volume_bytes() / 1e6}
        try:
            if not det:
                with torch.no_grad():
                    nxt = harness.rotating(feats)
                    _time(row, "fwd", lambda: fwd(pb, nxt(), pb.weight, pb.bias))
            leaves = [(f.detach().requires_grad_(), pb.weight.detach().requires_grad_(),
                       pb.bias.detach().requires_grad_()) for f in feats]
            nxt_l = harness.rotating(leaves)

            def fb():
                x = nxt_l()
                return torch.autograd.grad(fwd(pb, *x), x, g)

            with (Deterministic() if det else contextlib.nullcontext()):
                _time(row, "fb", fb)
                row["fb_peak_extra_MB"] = harness.peak_extra_bytes(fb) / 1e6
            del leaves
        except Exception as e:  # noqa: BLE001 - one contender (out of memory, say) must not lose the others
            row["error"] = f"{type(e).__name__}: {e}"
        for t in ("fwd", "fb"):
            nbytes = pb.floor_bytes(t == "fb")
            for how in ("", "_graph"):
                ms = row.get(f"{t}{how}_ms")
                if ms and copy_gbs:
                    row[f"{t}{how}_pct_copy"] = 100 * nbytes / ms / 1e6 / copy_gbs
        rows.append(row)
        print("row", {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
        torch.cuda.empty_cache()
    two = {r["contender"]: r for r in rows}.get("two_step", {})
    for r in rows:
        for t in ("fwd", "fb"):
            a, b = r.get(f"{t}_graph_ms"), two.get(f"{t}_graph_ms")
            if a and b:
                r[f"{t}_graph_x_two_step"] = b / a
        a, b = r.get("fb_peak_extra_MB"), two.get("fb_peak_extra_MB")
        if a is not None and b is not None:
            r["fb_peak_saved_MB"] = b - a
    del feats, g, pb
    torch.cuda.empty_cache()
    return rows


def first_check(ctx) -> dict:
    """The GPU check's first phase: the kernels against the reference on fresh random data."""
    result = {}
    part(result, "correctness", check_correctness)
    return result


def first_timing(ctx) -> dict:
    """The GPU check's second phase: one timing row, the fused op at the paper's size (B = 4,
    C = 16, float32) beside the two-step path it replaces."""
    result = {}
    part(result, "first_rows", lambda: run_size(max(BATCHES), max(CHANNELS), torch.float32, ctx.copy_gbs,
                                                names=("fused", "two_step")))
    return result


def gpu_section(ctx) -> dict:
    """The GPU check's sweep_conv section (bench/gpu_check.py): correctness first (unless
    ``ctx.done`` says :func:`first_check` ran), then timings."""
    from fastsweep.kernels import sweep_conv as k

    result = {}
    if "correctness" not in getattr(ctx, "done", ()):
        part(result, "correctness", check_correctness)
    part(result, "every_tile", check_every_tile)
    part(result, "determinism", lambda: check_determinism(Problem(1, 16)))
    rows = result["rows"] = []
    sizes = [(B, C, dt) for B in BATCHES for C in CHANNELS for dt in DTYPES]
    if ctx.quick:
        sizes = [s for s in sizes if s[1] == max(CHANNELS)]
    for B, C, dt in sizes:
        part(result, f"size_{B}_{C}_{str(dt)[6:]}", lambda: rows.extend(run_size(B, C, dt, ctx.copy_gbs)))
    part(result, "chosen", check_chosen)
    if not ctx.quick:
        part(result, "int64", check_int64)
    result["chosen_configs"] = {name: {str(kk): str(v) for kk, v in t.cache.items()}
                                for name, t in (("fwd", k._fwd), ("dw", k._bwd_dw), ("atomic", k._bwd_atomic),
                                                ("gather", k._bwd_gather))}
    return result


COLUMNS = ["B", "C", "dtype", "contender", "fwd_graph_ms", "fwd_graph_pct_copy", "fwd_graph_x_two_step", "fb_graph_ms",
           "fb_graph_pct_copy", "fb_graph_x_two_step", "fb_peak_extra_MB", "fb_peak_saved_MB", "floor_fwd_MB",
           "full_volume_MB"]
WALL_COLUMNS = ["B", "C", "dtype", "contender", "fwd_ms", "fwd_pct_copy", "fb_ms", "fb_pct_copy"]


def summary(result: dict) -> str:
    lines = []
    for key in ("correctness", "every_tile", "chosen"):
        r = result.get(key)
        if isinstance(r, list):
            bad = [x for x in r if not x["ok"]]
            lines.append(f"{key}: " + ("all ok" if not bad else str(bad)[-2000:]))
        else:
            lines.append(f"{key}: {str(r)[-400:]}")
    det = result.get("determinism", {})
    lines.append("determinism: " + ("ok" if det.get("ok") else str(det)[-400:]))
    i64 = result.get("int64")
    if i64 is not None:
        lines.append(f"int64 ({i64.get('elements')} elements): " + ("ok" if i64.get("ok") else str(i64)[-400:]))
    for name, cfgs in result.get("chosen_configs", {}).items():
        lines += [f"  {name} {kk}: {v}" for kk, v in cfgs.items()]
    rows = result.get("rows", [])
    lines.append(f"sweep_conv (K=4, {N_SPHERES} spheres, {SIZE[0]}x{SIZE[1]} swept -> {SIZE[0] // 2}x{SIZE[1] // 2}, "
                 "400x384 features): GPU time from CUDA-graph replays; % of copy bandwidth on the byte floor; "
                 "x = speed-up over the two-step path (sweep + cuDNN conv, zero columns)")
    lines.append(harness.table(rows, COLUMNS))
    lines.append("the same, do_bench wall time with the host")
    lines.append(harness.table(rows, WALL_COLUMNS))
    errors = [f"{r['contender']} B={r['B']} C={r['C']} {r['dtype']}: {r['error']}" for r in rows if "error" in r]
    lines += ["errors: " + "; ".join(errors)] if errors else []
    for r in rows:
        if r["contender"] == "fused" and r.get("fb_peak_saved_MB") is not None:
            lines.append(f"B={r['B']} C={r['C']} {r['dtype']}: fused fwd+bwd peak {r['fb_peak_extra_MB']:.0f} MB, "
                         f"{r['fb_peak_saved_MB']:.0f} MB below the two-step path (the full-resolution volume is "
                         f"{r['full_volume_MB']:.0f} MB); fwd+bwd {r.get('fb_graph_x_two_step', float('nan')):.2f}x "
                         "the two-step speed")
    return "\n".join(lines)


SANITIZE_SNIPPET = """
import contextlib, sys, torch, fastsweep as fs, fastsweep.ops.sweep
from fastsweep import synthetic
from fastsweep.kernels import sweep as sk, sweep_conv as k
ops = sys.modules["fastsweep.ops.sweep"]
rig = synthetic.default_rig(scale=0.1)                     # 77x80 images: features 38x40 at stride 2
q = fs.inverse_depths(5, rig.min_depth)
B, K, h, w, H, W = 2, 4, 38, 40, 9, 19                     # odd full resolution
cams, q64, rays = ops.rig_tensors(rig, q, (H, W), 2, 45.0, "cuda")
grid = fs.sweep_grid(rig, q, H, W, stride=2, device="cuda")
for C in (3, 16):
    wt, b = torch.randn(C, C, 3, 3, device="cuda"), torch.randn(C, device="cuda")
    f = torch.randn(B * K, C, h, w, device="cuda").to(memory_format=torch.channels_last).view(B, K, C, h, w)
    pbg = torch.rand(B, K, 5, H, W, 2, device="cuda") * 44 - 2    # per-batch grid, past the border
    pbg[0, 0, 0, 0, :3] = float("nan")
    for tile in (0, -1):  # the first and the last candidate of every kernel (no tuning under memcheck)
        with contextlib.ExitStack() as stack:
            for t in (k._fwd, k._bwd_dw, k._bwd_atomic, k._bwd_gather, sk._keys):
                stack.enter_context(t.forcing(t.configs[tile]))
            for F in (torch.randn(B, K, C, h, w, device="cuda"), f.bfloat16()):
                for wrap in (True, False):
                    for args, fwd, bwd in (((grid,), k.sweep_conv_forward, k.sweep_conv_backward),
                                           ((pbg,), k.sweep_conv_forward, k.sweep_conv_backward),
                                           ((cams, q64, rays), k.sweep_conv_rig_forward, k.sweep_conv_rig_backward)):
                        T = fwd(F, *args, wt, b, wrap)
                        g = torch.randn_like(T)
                        for path in ("atomic", "gather"):
                            bwd(g, F, *args, wt, b, wrap, path=path)
torch.cuda.synchronize()
print("sanitize run done")
"""


# ---- the CPU dry run ---------------------------------------------------------------------------


def _cpu_dry_run() -> dict:
    """Every part of the section on the CPU (the kernels interpreted), at tiny sizes, with the
    CUDA-only timing and memory calls replaced by wall-clock stand-ins: this module's own logic is
    what it checks, not any number."""
    global DEVICE, RIG_SCALE, BATCHES, CHANNELS, N_SPHERES, SIZE, CHECK, TILE_CHECK, CHOSEN, INT64
    saved = (DEVICE, RIG_SCALE, BATCHES, CHANNELS, N_SPHERES, SIZE, CHECK, TILE_CHECK, CHOSEN, INT64)
    c = torch.cuda
    cuda_saved = {n: getattr(c, n) for n in ("synchronize", "empty_cache")}
    h_saved = {n: getattr(harness, n) for n in ("bench", "graph_ms", "peak_extra_bytes")}

    def wall(fn, **_):
        t = time.perf_counter()
        fn()
        return 1e3 * (time.perf_counter() - t)

    c.synchronize = c.empty_cache = lambda *a: None
    harness.bench, harness.graph_ms = wall, wall
    harness.peak_extra_bytes = lambda fn: (fn(), 0)[1]
    DEVICE, RIG_SCALE = "cpu", 1 / 16  # 48x50 cameras: features 24x25 at stride 2
    BATCHES, CHANNELS, N_SPHERES, SIZE = (1,), (2,), 1, (3, 4)
    CHECK = {"B": 1, "C": (2, 16), "stride": 2, "every": 48, "size": (3, 4), "random": (1, 2, 3)}
    TILE_CHECK, CHOSEN, INT64 = {"B": 2, "N": 1, "grid": (1, 3, 4)}, (1, 2), (1, 2)
    try:
        from types import SimpleNamespace

        from bench.gpu_check import run_section

        res = run_section(sys.modules[__name__], SimpleNamespace(copy_gbs=None, out_dir=".", quick=False))
        print(summary(res))
        return res
    finally:
        DEVICE, RIG_SCALE, BATCHES, CHANNELS, N_SPHERES, SIZE, CHECK, TILE_CHECK, CHOSEN, INT64 = saved
        for n, v in cuda_saved.items():
            setattr(c, n, v)
        for n, v in h_saved.items():
            setattr(harness, n, v)


if __name__ == "__main__":
    from types import SimpleNamespace

    if "--cpu-dry-run" in sys.argv:
        res = _cpu_dry_run()
        failed = [k_ for k_, v in res.items() if isinstance(v, dict) and "error" in v]
        failed += list(res.get("phase_errors", {}))
        bad_rows = [r for r in res.get("rows", []) if "error" in r]
        print("dry run:", "FAILED " + str(failed + bad_rows) if failed or bad_rows else "every part ran")
        sys.exit(1 if failed or bad_rows else 0)
    bw = harness.copy_bandwidth()
    print(f"copy bandwidth {bw:.0f} GB/s")
    res = gpu_section(SimpleNamespace(copy_gbs=bw, out_dir=os.environ.get("OUT", "."), quick="--quick" in sys.argv))
    print(summary(res))
