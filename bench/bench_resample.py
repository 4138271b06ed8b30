"""Benchmark of ``fastsweep.resample`` (SPEC §2.3) on CUDA.

Problem: B = 4 and B = 1, the network's five encoder levels at C = 16 (issue 18: 2C, 4C, 4C, 4C,
8C at r = 2, 4, 8, 16, 32: 32, 64, 64, 64, 128 channels) of a D = 96 sweep at 640×160 (depths 48,
24, 12, 6, 3), float32, one launch per kernel, a smooth index map (low-frequency noise over
[0, 95], as a network predicts; random indices defeat the caches).

Contenders, each timed from CUDA-graph replays (GPU time) and by do_bench (wall, eager launches):

* ``triton``: ``fs.resample`` (its thin eager path; the index gradient as the library's default);
* ``triton_fused`` / ``triton_det``: the other index-gradient path (atomics in the volume-gradient
  kernel) and the deterministic mode (``torch.use_deterministic_algorithms(True)``);
* ``op``: the same kernels through the registered ``torch.ops.fastsweep.resample`` (wall only:
  what torch.compile users' eager calls cost in host time);
* ``baseline``: what a user writes today, 5-D ``F.grid_sample`` per level + ``torch.cat``, the
  wrap by padding each volume with its first column (tests/test_resample.py's peer);
* ``compile``: ``torch.compile`` of the reference.

Byte floors (what any implementation must move, counted from the data):

* forward = the output written once + the index read once + every voxel it must read once: the
  distinct voxels that carry a nonzero trilinear weight for some output pixel (counted exactly
  from the index map), times the level's channels;
* forward + backward = that + the incoming gradient read once + every volume gradient written
  once (dense, zeros included) + the index gradient written once.

% copy = floor bytes / time against ``ctx.copy_gbs`` (the 2 GiB device copy of the same run).
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F

import fastsweep as fs
from bench import harness
from fastsweep import checks
from fastsweep.testing import tolerance_check

H, W, D = 160, 640, 96
LEVELS = ((32, 2), (64, 4), (64, 8), (64, 16), (128, 32))  # (channels, reduction): OmniMVSNet's levels at C = 16
BATCHES = (4, 1)
DEVICE = "cuda"  # a dry run of this module's logic sets "cpu" (the kernels then run interpreted)


def _reductions(levels=None):
    return [r for _, r in (levels or LEVELS)]


# ---- inputs -------------------------------------------------------------------------------


def smooth_index(B: int, seed: int, h=None, w=None, d=None) -> torch.Tensor:
    """(B, h, w) float32 over [0, d − 1]: uniform noise on a coarse grid (6 rows, a cell every
    32 columns), bicubic up-sampled, periodic across the panorama's seam like a real prediction,
    stretched to the full range per image."""
    h, w, d = h or H, w or W, d or D
    g = torch.Generator(device=DEVICE).manual_seed(seed)
    cells = max(w // 32, 4)
    coarse = torch.rand(B, 1, 6, cells, generator=g, device=DEVICE)
    pad = 2  # cells of wrap on each side, so the bicubic kernel sees across the seam
    coarse = torch.cat([coarse[..., -pad:], coarse, coarse[..., :pad]], -1)
    cell = w / cells
    wide = F.interpolate(coarse, size=(h, round(cell * (cells + 2 * pad))), mode="bicubic", align_corners=False)
    x0 = round(cell * pad)
    idx = wide[:, 0, :, x0:x0 + w]
    lo = idx.amin(dim=(1, 2), keepdim=True)
    hi = idx.amax(dim=(1, 2), keepdim=True)
    return ((idx - lo) / (hi - lo) * (d - 1)).contiguous()


def make_volumes(B: int, seed: int, levels=None, h=None, w=None, d=None, dtype=torch.float32, channels_last=False):
    levels, h, w, d = levels or LEVELS, h or H, w or W, d or D
    g = torch.Generator(device=DEVICE).manual_seed(seed)
    vols = [torch.randn(B, c, d // r, h // r, w // r, generator=g, device=DEVICE).to(dtype) for c, r in levels]
    if channels_last:
        vols = [v.contiguous(memory_format=torch.channels_last_3d) for v in vols]
    return vols


def band_stats(index: torch.Tensor, r: int, Di: int) -> dict:
    """Depth band of each voxel column (max z1 − min z0 + 1 over the pixels with a nonzero weight
    on it): the depths the backward accumulates (BLOCK_D at a time) before writing zeros."""
    z = (index / r).clamp(0, Di - 1)
    z0 = z.floor()
    z1 = (z0 + 1).clamp(max=Di - 1)
    k = 2 * r - 1  # window: pixels r·i − r + 1 … r·i + r − 1 on each axis (columns wrap)

    def pool(t, sign):  # max (sign 1) or min (sign −1) over each column's window
        t = F.pad(t[:, None] * sign, (r - 1, 0, 0, 0), mode="circular")
        t = F.pad(t, (0, 0, r - 1, 0), value=-math.inf)
        return F.max_pool2d(t, (k, k), stride=r)[:, 0] * sign

    band = pool(z1, 1.0) - pool(z0, -1.0) + 1
    p95 = band.flatten().kthvalue(max(1, math.ceil(0.95 * band.numel()))).values  # (a 1/32 level may be one column)
    return {"mean": float(band.mean()), "p95": float(p95),
            "max": float(band.max()), "le4": float((band <= 4).float().mean())}


def touched_voxels(shape, index: torch.Tensor, r: int, wrap_x: bool = True) -> int:
    """Distinct voxels (per channel) that some output pixel reads with a nonzero weight."""
    from fastsweep.reference.resample import level_taps

    B = index.shape[0]
    _, _, Di, Hi, Wi = shape
    hit = torch.zeros(B, Di * Hi * Wi, dtype=torch.bool, device=index.device)
    rows = torch.arange(B, device=index.device)[:, None]
    for flat, wgt, _ in level_taps(shape, index, r, wrap_x):
        m = wgt != 0
        hit[rows.expand_as(flat)[m], flat[m]] = True
    return int(hit.sum())


def floors(vols, index) -> dict:
    B = index.shape[0]
    elem = vols[0].element_size()
    C = sum(v.shape[1] for v in vols)
    out = B * C * H * W * elem
    voxels = sum(touched_voxels(v.shape, index, r) * v.shape[1] * elem for v, r in zip(vols, _reductions()))
    fwd = out + index.numel() * 4 + voxels
    fb = fwd + out + sum(v.numel() * elem for v in vols) + index.numel() * 4
    return {"fwd_bytes": fwd, "fb_bytes": fb, "voxel_bytes": voxels, "out_bytes": out}


# ---- contenders ---------------------------------------------------------------------------


def baseline(volumes, index, reductions=None, wrap_x: bool = True):
    """5-D grid_sample per level (border padding, align_corners=True) + torch.cat; the wrap by
    padding each volume with its own first column."""
    B, h, w = index.shape
    outs = []
    for vol, r in zip(volumes, reductions or _reductions()):
        Di, Hi, Wi = vol.shape[2:]
        if wrap_x:
            vol = torch.cat([vol, vol[..., :1]], -1)
        Wp = vol.shape[-1]
        x = torch.arange(w, device=index.device, dtype=torch.float32) / r
        y = torch.arange(h, device=index.device, dtype=torch.float32) / r
        gx = (2 * x / (Wp - 1) - 1).view(1, 1, w).expand(B, h, w)
        gy = (2 * y / (Hi - 1) - 1).view(1, h, 1).expand(B, h, w)
        gz = 2 * (index / r) / (Di - 1) - 1
        grid = torch.stack([gx, gy, gz], -1)[:, None]
        outs.append(F.grid_sample(vol, grid, mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0])
    return torch.cat(outs, 1)


def _registered(volumes, index):
    return torch.ops.fastsweep.resample(volumes, index, _reductions(), True)


@contextlib.contextmanager
def index_grad_mode(mode: str):
    from fastsweep.kernels import resample as K

    prev, K.DEFAULT_INDEX_GRAD = K.DEFAULT_INDEX_GRAD, mode
    try:
        yield
    finally:
        K.DEFAULT_INDEX_GRAD = prev


@contextlib.contextmanager
def deterministic():
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev)


# ---- correctness --------------------------------------------------------------------------


@contextlib.contextmanager
def _first_tiles():
    from fastsweep.kernels import resample as K

    with K._fwd.forcing(K._FWD_TILES[0]), K._bwd.forcing(K._BWD_TILES[0]), K._ig.forcing(K._IG_TILES[0]):
        yield


def _grads(fn, vols, idx, g):
    leaves = [v.detach().requires_grad_() for v in vols] + [idx.detach().requires_grad_()]
    out = fn(leaves[:-1], leaves[-1])
    return out.detach(), torch.autograd.grad(out, leaves, g)


def _compare(name, vols, idx, g, result, row):
    """result = (out, grads) of the kernels; the reference in the same dtype and in float64."""
    out, grads = result
    rs = checks.resample_args(vols, idx)[2]
    ref = fs.reference.resample(vols, idx)
    ref64 = fs.reference.resample([v.double() for v in vols], idx.double())
    rv, ri = fs.reference.resample_backward(g, vols, idx, rs)
    dv, di = fs.reference.resample_backward(g.double(), [v.double() for v in vols], idx.double(), rs)
    row[f"{name}out"] = tolerance_check("out", out, ref, ref64)
    for i, (a, r, r64) in enumerate(zip(grads[:-1], rv, dv)):
        row[f"{name}g_vol{i}"] = tolerance_check(f"g_vol{i}", a, r, r64)
    row[f"{name}g_index"] = tolerance_check("g_index", grads[-1], ri, di)


def check_correctness(seed=None, h=64, w=256, d=96, levels=((8, 2), (16, 4), (16, 8), (16, 16), (24, 32))) -> list[dict]:
    """Kernels vs reference on fresh random data: every dtype, contiguous and channels-last
    volumes, a smooth index with depth edges, exact 0 / D − 1 and indices past both ends; both
    index-gradient paths; the deterministic mode twice (bitwise)."""
    gen = torch.Generator(device=DEVICE)
    seed = gen.seed() if seed is None else seed
    rows = []
    for n, (dtype, cl) in enumerate(((torch.float32, False), (torch.float32, True), (torch.float16, True),
                                     (torch.bfloat16, False))):
        row = {"dtype": str(dtype).replace("torch.", ""), "channels_last": cl, "seed": seed + n}
        try:
            vols = make_volumes(2, seed + n, levels, h, w, d, dtype, cl)
            idx = smooth_index(2, seed + n + 100, h, w, d)
            idx[:, :, w // 2:] = (idx[:, :, w // 2:] + d / 2) % d  # a depth edge
            idx[0, 0, :6] = torch.tensor([0.0, d - 1.0, -2.0, d + 3.0, 17.0, 1e30], device=DEVICE)
            g = torch.randn(2, sum(c for c, _ in levels), h, w, device=DEVICE, generator=gen).to(dtype)
            with _first_tiles():  # one compile per kernel and case, no tuning (check_every_tile does the rest)
                with index_grad_mode("separate"):
                    _compare("", vols, idx, g, _grads(fs.resample, vols, idx, g), row)
                if dtype == torch.float32:
                    with index_grad_mode("fused"):
                        _compare("fused_", vols, idx, g, _grads(fs.resample, vols, idx, g), row)
                with deterministic():
                    a = _grads(fs.resample, vols, idx, g)
                    b = _grads(fs.resample, vols, idx, g)
            row["det_bitwise"] = all(torch.equal(x, y) for x, y in zip((a[0], *a[1]), (b[0], *b[1])))
            _compare("det_", vols, idx, g, a, row)
            row["ok"] = row["det_bitwise"]
            if not row["ok"]:
                row["error"] = "deterministic mode: two runs differ"
        except Exception as e:  # noqa: BLE001 - a failed case is a finding; the timings still run
            row["ok"] = False
            row["error"] = f"{type(e).__name__}: {e}"[:600]
        rows.append(row)
        print("correctness", row, flush=True)
    return rows


def check_every_tile(seed=None) -> list[dict]:
    """Every candidate tile of every kernel, forced, at the batch-1 benchmark size (float32)."""
    from fastsweep.kernels import resample as K

    seed = torch.Generator(device=DEVICE).seed() if seed is None else seed
    vols = make_volumes(1, seed)
    idx = smooth_index(1, seed + 1)
    g = torch.randn(1, sum(c for c, _ in LEVELS), H, W, device=DEVICE)
    ref = fs.reference.resample(vols, idx)
    ref64 = fs.reference.resample([v.double() for v in vols], idx.double())
    rv, ri = fs.reference.resample_backward(g, vols, idx, _reductions())
    dv, di = fs.reference.resample_backward(g.double(), [v.double() for v in vols], idx.double(), _reductions())
    rows = []
    plans = ([("fwd", K._fwd, cfg, None) for cfg in K._FWD_TILES]
             + [("bwd", K._bwd, cfg, "separate") for cfg in K._BWD_TILES]
             + [("bwd_fused", K._bwd, cfg, "fused") for cfg in K._BWD_TILES]
             + [("ig", K._ig, cfg, "separate") for cfg in K._IG_TILES])
    for kind, tuned, cfg, mode in plans:
        row = {"kernel": kind, "tile": str(cfg)}
        try:
            with tuned.forcing(cfg):
                if kind == "fwd":
                    row["err"] = tolerance_check("out", K.resample_forward(vols, idx, _reductions()), ref, ref64)
                else:
                    gv, gi = K.resample_backward(g, vols, idx, _reductions(), index_grad_mode=mode)
                    row["err"] = max(tolerance_check(f"g_vol{i}", a, r, r64) for i, (a, r, r64)
                                     in enumerate(zip(gv, rv, dv)))
                    row["err_index"] = tolerance_check("g_index", gi, ri, di)
            row["ok"] = True
        except Exception as e:  # noqa: BLE001 - a tile that fails to compile or compute is a finding
            row["ok"] = False
            row["error"] = f"{type(e).__name__}: {e}"[:400]
        rows.append(row)
        print("tile", row, flush=True)
    return rows


# ---- timings ------------------------------------------------------------------------------


def run(copy_gbs: float, batches=BATCHES, n_sets=None, contenders=None) -> list[dict]:
    """Timing rows per batch: the Triton op and its peers forward and forward + backward
    (``contenders``: only those names)."""
    compiled = torch.compile(fs.reference.resample, dynamic=False)
    rows = []
    for B in batches:
        sets = n_sets or (2 if B >= 4 else 3)  # rotated: the voxels a forward reads do not stay in L2
        volsets = [make_volumes(B, 10 * s) for s in range(sets)]
        idxs = [smooth_index(B, 10 * s + 1) for s in range(sets)]
        g = torch.randn(B, sum(c for c, _ in LEVELS), H, W, device=DEVICE)
        fl = floors(volsets[0], idxs[0])
        row = {"B": B, **{k: v / 1e6 for k, v in fl.items()}}
        with torch.no_grad():  # the baseline computes the same thing (up to float32 grid arithmetic)
            diff = baseline(volsets[0], idxs[0]) - fs.resample(volsets[0], idxs[0])
            row["baseline_max_err"] = float(diff.abs().max())
            del diff
        for i, (c, r) in enumerate(LEVELS):
            st = band_stats(idxs[0], r, D // r)
            row[f"band_r{r}_mean"] = st["mean"]
            row[f"band_r{r}_le4"] = st["le4"]
        # the copy ceiling at the output's size
        dst = torch.empty_like(g)
        src = torch.randn_like(g)
        t_copy = harness.graph_ms(lambda: dst.copy_(src))
        if t_copy:
            row["copy_out_size_GBs"] = 2 * g.numel() * 4 / t_copy / 1e6
        del dst, src

        fwd = {"triton": fs.resample, "op": _registered, "baseline": baseline, "compile": compiled}
        for name, fn in fwd.items():
            if contenders is not None and name not in contenders:
                continue
            nxt = harness.rotating(list(zip(volsets, idxs)))

            def f(fn=fn, nxt=nxt):
                v, i = nxt()
                return fn(v, i)

            with torch.no_grad():
                f()  # compile / tune outside the timing
                row[f"{name}_fwd_ms"] = harness.bench(f)
                if name != "op":
                    row[f"{name}_fwd_graph_ms"] = harness.graph_ms(f)
            print("row", B, name, "fwd", row.get(f"{name}_fwd_ms"), row.get(f"{name}_fwd_graph_ms"), flush=True)

        leafsets = [([v.detach().requires_grad_() for v in vs], i.detach().requires_grad_())
                    for vs, i in zip(volsets, idxs)]
        plain = contextlib.nullcontext
        fb = {"triton": (fs.resample, plain), "triton_fused": (fs.resample, lambda: index_grad_mode("fused")),
              "triton_det": (fs.resample, deterministic), "op": (_registered, plain), "baseline": (baseline, plain),
              "compile": (compiled, plain)}
        for name, (fn, ctx) in fb.items():
            if contenders is not None and name not in contenders:
                continue
            nxt = harness.rotating(leafsets)

            def fb_step(fn=fn, nxt=nxt):
                vs, i = nxt()
                return torch.autograd.grad(fn(vs, i), [*vs, i], g)

            with ctx():
                fb_step()
                row[f"{name}_fb_ms"] = harness.bench(fb_step)
                if name != "op":
                    row[f"{name}_fb_graph_ms"] = harness.graph_ms(fb_step)
                if name in ("triton", "baseline"):
                    row[f"{name}_fb_peak_extra_MB"] = harness.peak_extra_bytes(fb_step) / 1e6
            print("row", B, name, "fb", row.get(f"{name}_fb_ms"), row.get(f"{name}_fb_graph_ms"), flush=True)

        for mode, nbytes in (("fwd", fl["fwd_bytes"]), ("fb", fl["fb_bytes"])):
            for kind, suffix in (("graph", "_graph_ms"), ("wall", "_ms")):
                t = row.get(f"triton_{mode}{suffix}")
                base = row.get(f"baseline_{mode}{suffix}")
                comp = row.get(f"compile_{mode}{suffix}")
                if t:
                    row[f"triton_{mode}_{kind}_pct_copy"] = 100 * nbytes / t / 1e6 / copy_gbs
                    if base:
                        row[f"{mode}_{kind}_x_baseline"] = base / t
                    if comp:
                        row[f"{mode}_{kind}_x_compile"] = comp / t
        for variant in ("triton_fused", "triton_det"):
            t, tf = row.get("triton_fb_graph_ms"), row.get(f"{variant}_fb_graph_ms")
            if t and tf:
                row[f"{variant}_fb_graph_vs_triton"] = tf / t
        rows.append(row)
        print("row", {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
        del volsets, idxs, leafsets, g
        torch.cuda.empty_cache()
    return rows


def tile_table(B: int, copy_gbs: float) -> list[dict]:
    """GPU time of every candidate tile of each kernel alone at batch B (forced): the data for the
    candidate lists in kernels/resample.py."""
    from fastsweep.kernels import resample as K

    vols = make_volumes(B, 7)
    idx = smooth_index(B, 8)
    g = torch.randn(B, sum(c for c, _ in LEVELS), H, W, device=DEVICE)
    fl = floors(vols, idx)
    vol_bytes = sum(v.numel() * v.element_size() for v in vols)
    plans = ([("fwd", K._fwd, cfg, lambda: K.resample_forward(vols, idx, _reductions()), fl["fwd_bytes"])
              for cfg in K._FWD_TILES]
             + [("vol_grads", K._bwd, cfg, lambda: K.resample_backward(g, vols, idx, _reductions(), index_grad=False),
                 fl["out_bytes"] + vol_bytes) for cfg in K._BWD_TILES]
             + [("vol_grads+fused_index", K._bwd, cfg,
                 lambda: K.resample_backward(g, vols, idx, _reductions(), index_grad_mode="fused"),
                 fl["out_bytes"] + vol_bytes + fl["voxel_bytes"]) for cfg in K._BWD_TILES]
             + [("index_grad", K._ig, cfg,
                 lambda: K.resample_backward(g, vols, idx, _reductions(), volume_grads=[False] * len(vols),
                                             index_grad_mode="separate"),
                 fl["out_bytes"] + fl["voxel_bytes"]) for cfg in K._IG_TILES])
    rows = []
    for kind, tuned, cfg, fn, nbytes in plans:
        row = {"B": B, "kernel": kind, **{k: v for k, v in cfg.items()}}
        try:
            with tuned.forcing(cfg):
                fn()
                t = harness.graph_ms(fn, rep_ms=40)
            row["ms"] = t
            if t:
                row["pct_copy"] = 100 * nbytes / t / 1e6 / copy_gbs
        except Exception as e:  # noqa: BLE001
            row["error"] = f"{type(e).__name__}: {e}"[:200]
        rows.append(row)
        print("tile_time", row, flush=True)
    return rows


SANITIZE_SNIPPET = """
import torch, fastsweep as fs
from fastsweep.kernels import resample as K
torch.manual_seed(0)
# awkward shapes: odd channel counts, reductions 2, 3 (not a power of two) and 1, a batch of 3,
# a sliced and a channels-last volume, float16/bfloat16, indices past both ends and a NaN; the
# first and the last candidate tile of each kernel, both index-gradient paths, wrap and clamp
# (few combinations: each is a compile)
idx = torch.rand(3, 12, 48, device="cuda") * 22 - 2
idx[0, 0, 0] = float("nan")
vols = [torch.randn(3, 10, 9, 6, 48, device="cuda")[:, ::2, :, :, ::2],
        torch.randn(3, 3, 4, 4, 16, device="cuda"),
        torch.randn(3, 7, 18, 12, 48, device="cuda").contiguous(memory_format=torch.channels_last_3d)]
for n, dtype, wrap in ((0, torch.float32, True), (0, torch.float16, False), (-1, torch.bfloat16, True)):
    with K._fwd.forcing(K._FWD_TILES[n]), K._bwd.forcing(K._BWD_TILES[n]), K._ig.forcing(K._IG_TILES[n]):
        vs = [v.to(dtype).requires_grad_() for v in vols]
        i = idx.clone().requires_grad_()
        out = fs.resample(vs, i, wrap_x=wrap)
        g = torch.randn_like(out)
        torch.autograd.grad(out, vs + [i], g)
        K.resample_backward(g, [v.detach() for v in vs], i.detach(), None, wrap, index_grad_mode="fused")
torch.cuda.synchronize()
print("sanitize run done")
"""


def first_check(ctx) -> dict:
    """The GPU check's first phase: the kernels against the reference on fresh random data."""
    return {"correctness": check_correctness()}


def first_timing(ctx) -> dict:
    """The GPU check's second phase: one timing row, the Triton op at batch 4 beside the
    grid_sample baseline."""
    return {"first_rows": run(ctx.copy_gbs, batches=(4,), contenders=("triton", "baseline"))}


def gpu_section(ctx) -> dict:
    """The GPU check's resample section (bench/gpu_check.py); correctness unless ``ctx.done``
    says :func:`first_check` ran."""
    from fastsweep.kernels import resample as K

    result = {}
    if "correctness" not in getattr(ctx, "done", ()):
        result["correctness"] = check_correctness()
    result["tiles_correct"] = check_every_tile()
    result["rows"] = run(ctx.copy_gbs, batches=(4,) if ctx.quick else BATCHES)
    if not ctx.quick:
        result["tile_table"] = tile_table(4, ctx.copy_gbs)
    result["chosen_tiles"] = {name: {str(k): str(v) for k, v in t.cache.items()}
                              for name, t in (("fwd", K._fwd), ("bwd", K._bwd), ("ig", K._ig))}
    result["default_index_grad"] = K.DEFAULT_INDEX_GRAD
    return result


COLUMNS = ["B", "triton_fwd_ms", "op_fwd_ms", "baseline_fwd_ms", "compile_fwd_ms", "fwd_wall_x_baseline",
           "triton_fb_ms", "triton_fused_fb_ms", "triton_det_fb_ms", "op_fb_ms", "baseline_fb_ms", "compile_fb_ms",
           "fb_wall_x_baseline", "triton_fb_peak_extra_MB", "baseline_fb_peak_extra_MB"]
GRAPH_COLUMNS = ["B", "fwd_bytes", "fb_bytes", "copy_out_size_GBs", "triton_fwd_graph_ms", "baseline_fwd_graph_ms",
                 "compile_fwd_graph_ms", "triton_fwd_graph_pct_copy", "fwd_graph_x_baseline", "fwd_graph_x_compile",
                 "triton_fb_graph_ms", "triton_fused_fb_graph_ms", "triton_det_fb_graph_ms", "baseline_fb_graph_ms",
                 "compile_fb_graph_ms", "triton_fb_graph_pct_copy", "fb_graph_x_baseline", "fb_graph_x_compile",
                 "triton_det_fb_graph_vs_triton"]
def band_columns():
    return ["B", "voxel_bytes", "out_bytes", "baseline_max_err"] + [f"band_r{r}_{k}" for _, r in LEVELS
                                                                    for k in ("mean", "le4")]


def summary(result: dict) -> str:
    rows = result["correctness"]
    tiles = result.get("tiles_correct", [])
    lines = ["correctness: " + ("all ok" if all(r["ok"] for r in rows) else str([r for r in rows if not r["ok"]])),
             "every tile: " + ("all ok" if all(r["ok"] for r in tiles) else str([r for r in tiles if not r["ok"]])),
             f"default index-gradient path: {result.get('default_index_grad')}"]
    for name, cfgs in result.get("chosen_tiles", {}).items():
        lines += [f"  {name} {k}: {v}" for k, v in cfgs.items()]
    lines.append(f"resample, {len(LEVELS)} levels ({'/'.join(str(c) for c, _ in LEVELS)} ch at r = "
                 f"{'/'.join(str(r) for _, r in LEVELS)}, D = {D}), {H}×{W}, float32, smooth index; "
                 "ms are do_bench medians (eager launches); x = speed-up")
    lines.append(harness.table(result["rows"], COLUMNS))
    lines.append("the same from CUDA graphs (GPU time); floors in MB; % of copy bandwidth on the floor")
    lines.append(harness.table(result["rows"], GRAPH_COLUMNS))
    lines.append("floor parts (MB) and the depth band per voxel column (mean depths; share <= 4 = one chunk)")
    lines.append(harness.table(result["rows"], band_columns()))
    if result.get("tile_table"):
        lines.append("every candidate tile alone, batch 4, GPU time")
        keys = ["kernel", "BLOCK_P", "BLOCK_PIX", "BLOCK_C", "BLOCK_D", "BLOCK_Z", "num_warps", "ms", "pct_copy",
                "error"]
        lines.append(harness.table(result["tile_table"], keys))
    return "\n".join(lines)


def _cpu_dry_run() -> dict:
    """Every code path of :func:`gpu_section` on the CPU, the kernels under the Triton
    interpreter, at a tiny size that keeps five levels to r = 32 (32×32, D = 32), with stand-ins
    for the CUDA timings (one host-timed call), ``aot_eager`` for torch.compile and the first
    candidate tile of each kernel only (tests/test_resample.py runs every tile): catches a broken
    section before it costs GPU time. The numbers mean nothing. Run with ``TRITON_INTERPRET=1``
    (about ten minutes on one core)."""
    import functools
    import time

    from fastsweep.kernels import resample as K
    from fastsweep.kernels.tuning import INTERPRET

    if not INTERPRET:
        raise SystemExit("the dry run needs TRITON_INTERPRET=1 (set before triton is imported)")
    global DEVICE, H, W, D, LEVELS, BATCHES

    def once(fn, *a, **k):
        t = time.perf_counter()
        fn()
        return (time.perf_counter() - t) * 1e3

    saved = (DEVICE, H, W, D, LEVELS, BATCHES, harness.bench, harness.graph_ms, harness.peak_extra_bytes,
             torch.compile, torch.cuda.empty_cache, K._FWD_TILES, K._BWD_TILES, K._IG_TILES)
    K._FWD_TILES, K._BWD_TILES, K._IG_TILES = K._FWD_TILES[:1], K._BWD_TILES[:1], K._IG_TILES[:1]
    DEVICE, H, W, D, BATCHES = "cpu", 32, 32, 32, (1,)
    LEVELS = ((2, 2), (3, 4), (2, 8), (3, 16), (4, 32))
    harness.bench = harness.graph_ms = once
    harness.peak_extra_bytes = lambda fn: (fn(), 0)[1]
    torch.compile = functools.partial(torch.compile, backend="aot_eager")
    torch.cuda.empty_cache = lambda: None
    try:
        res = {"correctness": check_correctness(seed=0, h=32, w=32, d=32, levels=LEVELS),
               "tiles_correct": check_every_tile(seed=0), "rows": run(100.0, batches=BATCHES, n_sets=1),
               "tile_table": tile_table(1, 100.0)}
        print(summary(res))
        return res
    finally:
        (DEVICE, H, W, D, LEVELS, BATCHES, harness.bench, harness.graph_ms, harness.peak_extra_bytes,
         torch.compile, torch.cuda.empty_cache, K._FWD_TILES, K._BWD_TILES, K._IG_TILES) = saved


if __name__ == "__main__":
    import argparse
    import sys
    from types import SimpleNamespace

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-dry-run", action="store_true", help="every code path on the CPU (TRITON_INTERPRET=1)")
    args = ap.parse_args()
    if args.cpu_dry_run:
        res = _cpu_dry_run()
        sys.exit(0 if all(r["ok"] for r in res["correctness"] + res["tiles_correct"]) else 1)
    bw = harness.copy_bandwidth()
    print(f"copy bandwidth {bw:.0f} GB/s")
    res = gpu_section(SimpleNamespace(copy_gbs=bw, out_dir="out", quick=False))
    print(summary(res))
