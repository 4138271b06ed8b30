"""Benchmark of ``fastsweep.sweep`` (SPEC §2.1, issue 8) on CUDA.

Real geometry: :func:`fastsweep.synthetic.default_rig` (four 220° 800×768 OCam cameras, the
``sunny_single`` rig), features at stride 2 (400×384), every other one of 96 spheres from the
rig's minimum depth (48), output 80×320. Sizes B = 1, C = 32 and B = 4, C = 16 (K = 4).

Contenders, each timed from CUDA-graph replays (GPU time, the targets) and by ``do_bench``
(wall time with the host): the Triton op in mode (a) (grid) and mode (b) (the rig projected in
the kernel, through ``fastsweep.nn.SphericalSweep``), float32 and bfloat16 volumes, contiguous and
channels-last features, the atomic and the deterministic backward; the baseline users run today
(a precomputed normalised grid, ``F.grid_sample`` per camera + ``torch.cat``); ``torch.compile``
of the reference.

Byte floors (what the launchers say they move): forward = the volume written once + the features
read once (+ the float32 grid read once in mode a); forward + backward adds the incoming gradient
read once and the feature gradient written once.
"""

from __future__ import annotations

import math
import os
import sys
import time

import torch
import torch.nn.functional as Fn

import fastsweep as fs
import fastsweep.nn  # noqa: F401
import fastsweep.ops.sweep  # noqa: F401
import fastsweep.reference.sweep  # noqa: F401
from bench import harness
from fastsweep import synthetic
from fastsweep.testing import tolerance_check

ops_mod = sys.modules["fastsweep.ops.sweep"]
ref_mod = sys.modules["fastsweep.reference.sweep"]
SIZES = [(1, 32), (4, 16)]
N_SPHERES, SIZE, STRIDE = 48, (80, 320), 2
# where and how large (a CPU dry run under the interpreter shrinks these: tests/ does not, the
# lead may, before a GPU run)
DEVICE, RIG_SCALE = "cuda", 1.0
CHECK = {"B": 2, "C": 5, "stride": 4, "every": 12, "size": (40, 160), "random": (3, 7, 33)}
INT64_BATCH = 16


class Problem:
    """The benchmark geometry at batch B and C channels per camera."""

    def __init__(self, B: int, C: int, device=None):
        self.B, self.C = B, C
        device = device or DEVICE
        self.rig = synthetic.default_rig(RIG_SCALE)
        self.K = len(self.rig)
        self.q = fs.inverse_depths(2 * N_SPHERES, self.rig.min_depth)[::2].contiguous()
        self.H, self.W = SIZE
        ih, iw = self.rig.cameras[0].image_size
        self.h, self.w = ih // STRIDE, iw // STRIDE
        self.grid = fs.sweep_grid(self.rig, self.q, self.H, self.W, stride=STRIDE, device=device)
        self.module = fs.nn.SphericalSweep(self.rig, self.q, SIZE, stride=STRIDE).to(device)
        self.rig_tensors = (self.module.cameras, self.module.inverse_depths, self.module.rays)

    def features(self, dtype=torch.float32, channels_last=False, seed=0):
        g = torch.Generator(device=DEVICE).manual_seed(seed)
        f = torch.randn(self.B * self.K, self.C, self.h, self.w, device=DEVICE, generator=g)
        if channels_last:
            f = f.to(memory_format=torch.channels_last)
        return f.view(self.B, self.K, self.C, self.h, self.w).to(dtype)

    def geom(self, mode):
        return (self.grid,) if mode == "grid" else self.rig_tensors

    def baseline_grid(self):
        """OmniMVS-style lookup table: normalised (x, y) per camera, invalid points far outside."""
        g = self.grid
        gn = torch.stack([2 * g[..., 0] / (self.w - 1) - 1, 2 * g[..., 1] / (self.h - 1) - 1], -1)
        gn = torch.where(torch.isfinite(gn), gn, torch.full_like(gn, -2.0))
        return [gn[k].reshape(1, N_SPHERES * self.H, self.W, 2).expand(self.B, -1, -1, -1) for k in range(self.K)]

    def floor_bytes(self, f_dtype, o_dtype, mode, fb=False):
        fe = torch.empty(0, dtype=f_dtype).element_size()
        oe = torch.empty(0, dtype=o_dtype).element_size()
        vol = self.B * self.K * self.C * N_SPHERES * self.H * self.W
        feats = self.B * self.K * self.C * self.h * self.w
        n = vol * oe + feats * fe + (self.K * N_SPHERES * self.H * self.W * 8 if mode == "grid" else 0)
        if fb:
            n += vol * oe + feats * fe
        return n


def baseline_sweep(F, gridn):
    """What users run today: grid_sample per camera on a precomputed grid, then cat."""
    B, K, C = F.shape[:3]
    outs = [Fn.grid_sample(F[:, k], gridn[k], mode="bilinear", padding_mode="zeros", align_corners=True)
            for k in range(K)]
    return torch.cat(outs, 1).view(B, K * C, N_SPHERES, *SIZE)


# ---- correctness -------------------------------------------------------------------------------


def _kb_rig():
    s = RIG_SCALE
    K = [[195.0 * s, 0.0, 399.5 * s], [0.0, 194.0 * s, 383.5 * s], [0.0, 0.0, 1.0]]
    D = [0.08, -0.02, 0.004, -0.0005]
    kb = [fs.KannalaBrandtModel.from_opencv(K, D, (round(768 * s), round(800 * s)), max_fov=190.0)
          for _ in range(3)]
    poses = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.3], [0.0, math.pi, 0.0, 0.0, 0.0, -0.3],
             [0.0, math.pi / 2, 0.0, 0.3, 0.0, 0.0]]
    return fs.Rig(kb[:2] + [synthetic.default_rig(RIG_SCALE).cameras[0]], poses, min_depth=0.5)


def check_projection() -> list[dict]:
    """Mode (b)'s coordinates (written out by project_rig) against fs.sweep_grid's float32 grid,
    at the benchmark size, on the OCam rig and on a Kannala–Brandt + OCam rig."""
    from fastsweep.kernels import sweep as k

    rows = []
    for name, rig in (("default_rig", synthetic.default_rig(RIG_SCALE)), ("kannala_brandt_mixed", _kb_rig())):
        q = fs.inverse_depths(2 * N_SPHERES, rig.min_depth)[::2].contiguous()
        cams, q64, rays = ops_mod.rig_tensors(rig, q, SIZE, STRIDE, 45.0, DEVICE)
        got = k.project_rig(cams, q64, rays)
        ref = fs.sweep_grid(rig, q, *SIZE, stride=STRIDE, device=DEVICE)
        nan_same = bool(torch.equal(torch.isnan(got), torch.isnan(ref)))
        d = (got - ref).abs().nan_to_num()
        ulp = torch.finfo(torch.float32).eps * ref.abs().nan_to_num().clamp_min(1e-30)
        row = {"rig": name, "points": ref.numel() // 2, "nan_pattern_equal": nan_same,
               "differing_coords": int((d > 0).sum()), "max_diff_px": float(d.max()),
               "max_diff_ulps": float((d / ulp).max()), "ok": nan_same and bool((d <= ulp).all())}
        rows.append(row)
        print("projection", row, flush=True)
    return rows


def random_grid(K, N, H, W, h, w, batch, g):
    """(batch, K, N, H, W, 2) float32 feature-pixel coordinates on the generator's device: uniform
    on and past the border of an (h, w) map, with NaN, ±inf, 1e30 and exact border values."""
    u = torch.rand((batch, K, N, H, W), device=g.device, generator=g, dtype=torch.float64) * (w + 3) - 2
    v = torch.rand((batch, K, N, H, W), device=g.device, generator=g, dtype=torch.float64) * (h + 3) - 2
    grid = torch.stack([u, v], -1)
    flat = grid.view(-1, 2)
    flat[::7] = math.nan
    flat[1::11, 0] = 0.0
    flat[2::13, 1] = h - 1.0
    flat[3::17, 0] = w - 1.0
    flat[4::19, 1] = -math.inf
    flat[5::23, 0] = 1e30
    return grid.float()


class _FirstTiles:
    """Every sweep kernel on its first candidate tile: the correctness cases below are 15 keys of
    awkward sizes, and tuning each (every candidate compiled and timed) would cost minutes. The
    tiles the tuner picks at the benchmark sizes are checked by :func:`check_chosen`."""

    def __enter__(self):
        from fastsweep.kernels import sweep as k

        self.ctx = [t.forcing(t.configs[0]) for t in (k._fwd, k._bwd_atomic, k._bwd_gather, k._keys)]
        for c in self.ctx:
            c.__enter__()

    def __exit__(self, *exc):
        for c in reversed(self.ctx):
            c.__exit__(*exc)


def check_correctness(seed=None) -> list[dict]:
    """Kernels vs the reference on fresh random data: every dtype, both modes, per-batch random
    grids with border/NaN/inf coordinates, channels-last features, both backward paths."""
    with _FirstTiles():
        return _check_correctness(seed)


def _check_correctness(seed) -> list[dict]:
    from fastsweep.kernels import sweep as k

    g = torch.Generator(device=DEVICE)
    g.seed() if seed is None else g.manual_seed(seed)
    rig = synthetic.default_rig(RIG_SCALE)
    stride = CHECK["stride"]
    h, w = (n // stride for n in rig.cameras[0].image_size)
    q = fs.inverse_depths(96, rig.min_depth)[::CHECK["every"]].contiguous()  # 8 spheres
    H, W = CHECK["size"]
    B, K, C = CHECK["B"], len(rig), CHECK["C"]
    real = fs.sweep_grid(rig, q, H, W, stride=stride, device=DEVICE)[None]
    cams, q64, rays = ops_mod.rig_tensors(rig, q, (H, W), stride, 45.0, DEVICE)
    rows = []
    cases = [(torch.float32, None, False), (torch.float32, torch.bfloat16, True), (torch.float16, None, False),
             (torch.bfloat16, None, True), (torch.bfloat16, torch.float32, False)]
    for dtype, out_dtype, cl in cases:
        for mode in ("grid", "rig", "random_per_batch_grid"):
            f = torch.randn(B * K, C, h, w, device=DEVICE, generator=g)
            if cl:
                f = f.to(memory_format=torch.channels_last)
            F = f.view(B, K, C, h, w).to(dtype)
            grid = random_grid(K, *CHECK["random"], h, w, B, g) if mode == "random_per_batch_grid" else real
            odt = out_dtype or dtype
            row = {"dtype": str(dtype).replace("torch.", ""), "out": str(odt).replace("torch.", ""), "cl": cl,
                   "mode": mode}
            try:
                if mode == "rig":
                    out = k.sweep_rig_forward(F, cams, q64, rays, odt)
                    row["equals_grid_mode"] = bool(torch.equal(out, k.sweep_forward(F, grid, odt)))
                else:
                    out = k.sweep_forward(F, grid, odt)
                row["S"] = tolerance_check("S", out, ref_mod.sweep_forward(F, grid, odt),
                                           ref_mod.sweep_forward(F.double(), grid.double()))
                gr = torch.randn(out.shape, device=DEVICE, generator=g).to(odt)
                _check_backward(row, gr, grid, (cams, q64, rays) if mode == "rig" else (grid,), h, w, dtype, cl)
                row["ok"] = row.get("equals_grid_mode", True)
            except AssertionError as e:
                row["ok"] = False
                row["error"] = str(e)
            rows.append(row)
            print("correctness", row, flush=True)
    return rows


def _check_backward(row, gr, grid, geom, h, w, dtype, cl):
    """Both backward paths against the reference (geom: (grid,) or the packed rig)."""
    from fastsweep.kernels import sweep as k

    ref = ref_mod.sweep_backward(gr, grid, h, w, dtype)
    ref64 = ref_mod.sweep_backward(gr.double(), grid.double(), h, w)
    scale = ref_mod.sweep_backward(gr.double().abs(), grid.double(), h, w)  # Σ|terms|: the sum's condition
    bwd = k.sweep_backward if len(geom) == 1 else k.sweep_rig_backward
    for path in ("atomic", "gather"):
        dF = bwd(gr, *geom, h, w, dtype, cl, path=path)
        assert dF.dtype == dtype and (dF.stride(2) == 1) == cl, "gradient dtype/layout"
        row[f"dF_{path}"] = tolerance_check(f"dF ({path})", dF, ref, ref64, scale=scale)


def check_determinism(pb: Problem) -> dict:
    """The deterministic backward on the GPU: the same bits twice, after rebuilding the inverse
    map, and under two different tiles (each element sums its taps in the map's fixed order)."""
    from fastsweep.kernels import sweep as k

    res = {}
    F = pb.features()
    for mode in ("grid", "rig"):
        geom = pb.geom(mode)
        bwd = k.sweep_backward if mode == "grid" else k.sweep_rig_backward
        g = torch.randn(pb.B, pb.K * pb.C, N_SPHERES, *SIZE, device=DEVICE)
        a = bwd(g, *geom, pb.h, pb.w, torch.float32, path="gather")
        b = bwd(g, *geom, pb.h, pb.w, torch.float32, path="gather")
        k.clear_inverse_maps()
        c = bwd(g, *geom, pb.h, pb.w, torch.float32, path="gather")
        with k._bwd_gather.forcing(k._BWD_GATHER_TILES[-1]):
            d = bwd(g, *geom, pb.h, pb.w, torch.float32, path="gather")
        fast = bwd(g, *geom, pb.h, pb.w, torch.float32, path="atomic")
        fast2 = bwd(g, *geom, pb.h, pb.w, torch.float32, path="atomic")
        res[mode] = {"repeat_equal": bool(torch.equal(a, b)), "rebuilt_map_equal": bool(torch.equal(a, c)),
                     "other_tile_equal": bool(torch.equal(a, d)),
                     "atomic_repeat_equal (not required)": bool(torch.equal(fast, fast2)),
                     "atomic_vs_gather_max_abs": float((fast - a).abs().max())}
        res[mode]["ok"] = res[mode]["repeat_equal"] and res[mode]["rebuilt_map_equal"] and res[mode]["other_tile_equal"]
        print("determinism", mode, res[mode], flush=True)
    return res


def check_chosen(pb: Problem) -> list[dict]:
    """The tiles the tuner chose at the benchmark size, against the reference there (fresh data)."""
    from fastsweep.kernels import sweep as k

    rows = []
    g = torch.Generator(device=DEVICE).manual_seed(int(time.time()))
    F = torch.randn(pb.B, pb.K, pb.C, pb.h, pb.w, device=DEVICE, generator=g)
    grid6 = pb.grid[None]
    S64 = ref_mod.sweep_forward(F.double(), grid6)
    for mode, odt in (("grid", torch.float32), ("rig", torch.float32), ("rig", torch.bfloat16)):
        row = {"mode": mode, "out": str(odt).replace("torch.", "")}
        try:
            out = k.sweep_forward(F, pb.grid, odt) if mode == "grid" else k.sweep_rig_forward(F, *pb.rig_tensors, odt)
            row["S"] = tolerance_check("S", out, ref_mod.sweep_forward(F, grid6, odt), S64)
            del out
            gr = torch.randn(S64.shape, device=DEVICE, generator=g).to(odt)
            _check_backward(row, gr, grid6, pb.geom(mode), pb.h, pb.w, torch.float32, False)
            row["ok"] = True
            del gr
        except AssertionError as e:
            row["ok"] = False
            row["error"] = str(e)
        rows.append(row)
        print("chosen tiles", row, flush=True)
    del S64
    torch.cuda.empty_cache()
    return rows


def check_int64() -> dict:
    """B = 16, C = 32, bfloat16 volume: 2.5e9 elements (past 2³¹). The last batch's volume and
    its deterministic feature gradient equal a B = 1 run on that batch bit for bit."""
    from fastsweep.kernels import sweep as k

    pb = Problem(INT64_BATCH, 32)
    F = pb.features(torch.bfloat16)
    res = {"elements": pb.B * pb.K * pb.C * N_SPHERES * pb.H * pb.W}
    with _FirstTiles():
        geom = pb.geom("rig")
        out = k.sweep_rig_forward(F, *geom, torch.bfloat16)
        last = k.sweep_rig_forward(F[-1:].contiguous(), *geom, torch.bfloat16)
        res["forward_last_batch_equal"] = bool(torch.equal(out[-1:], last))
        g = out  # any gradient of the volume's shape
        dF = k.sweep_rig_backward(g, *geom, pb.h, pb.w, torch.bfloat16, path="gather")
        d1 = k.sweep_rig_backward(g[-1:].contiguous(), *geom, pb.h, pb.w, torch.bfloat16, path="gather")
        res["backward_last_batch_equal"] = bool(torch.equal(dF[-1:], d1))
        del out, last, g, dF, d1
    res["ok"] = res["forward_last_batch_equal"] and res["backward_last_batch_equal"]
    print("int64", res, flush=True)
    del F, pb
    torch.cuda.empty_cache()
    return res


# ---- timing ------------------------------------------------------------------------------------


class Deterministic:
    """torch.use_deterministic_algorithms(True) without its NaN fill of every torch.empty (which
    would add a pass over the 0.6 GB volume to the timed region)."""

    def __enter__(self):
        import torch.utils.deterministic as det

        self.prev = (torch.are_deterministic_algorithms_enabled(), det.fill_uninitialized_memory)
        torch.use_deterministic_algorithms(True)
        det.fill_uninitialized_memory = False

    def __exit__(self, *exc):
        import torch.utils.deterministic as det

        torch.use_deterministic_algorithms(self.prev[0])
        det.fill_uninitialized_memory = self.prev[1]


class _Setting:
    def __init__(self, **kw):
        self.kw = kw

    def __enter__(self):
        from fastsweep.kernels import sweep as k

        self.prev = {n: getattr(k, n) for n in self.kw}
        for n, v in self.kw.items():
            setattr(k, n, v)

    def __exit__(self, *exc):
        from fastsweep.kernels import sweep as k

        for n, v in self.prev.items():
            setattr(k, n, v)


def _time(row, name, fn, graph=True):
    fn()  # tunes / compiles / builds the inverse map outside the timing
    torch.cuda.synchronize()
    row[f"{name}_ms"] = harness.bench(fn)
    if graph:
        row[f"{name}_graph_ms"] = harness.graph_ms(fn)


def run_size(B: int, C: int, copy_gbs: float, compile_ref: bool = True, names=None) -> list[dict]:
    """Timing rows at batch B, C channels: every contender below (``names``: only those)."""
    pb = Problem(B, C)
    rows = []
    feats = {(cl, dt): [pb.features(dt, cl, seed=s) for s in range(2)]
             for cl, dt in ((False, torch.float32), (True, torch.float32), (True, torch.bfloat16))}
    gridn = pb.baseline_grid()
    grid6 = pb.grid[None]
    vol_shape = (B, pb.K * C, N_SPHERES, *SIZE)
    gs = {dt: torch.randn(vol_shape, device=DEVICE).to(dt) for dt in (torch.float32, torch.bfloat16)}

    def fb_fn(fwd, g, leaves):
        nxt = harness.rotating(leaves)

        def fb():
            x = nxt()
            return torch.autograd.grad(fwd(x), x, g)

        return fb

    f32, bf16 = torch.float32, torch.bfloat16
    contenders = [
        # name, kind, features channels-last, features dtype, volume dtype, backward (None / "det" / ACC_LAYOUT)
        ("triton_a", "grid", False, f32, f32, None),
        ("triton_a_det", "grid", False, f32, f32, "det"),
        ("triton_a_accCL", "grid", False, f32, f32, "channels_last"),  # atomics into a channels-last acc
        ("triton_b", "rig", False, f32, f32, None),
        ("triton_b_det", "rig", False, f32, f32, "det"),
        ("triton_a_bf16", "grid", False, f32, bf16, None),
        ("triton_b_bf16", "rig", False, f32, bf16, None),
        ("triton_a_cl", "grid", True, f32, f32, None),
        ("triton_b_cl", "rig", True, f32, f32, None),
        ("triton_b_cl_det", "rig", True, f32, f32, "det"),
        # bfloat16 features too: the gather's 4 taps per output element halve as well
        ("triton_a_bf16io", "grid", True, bf16, bf16, None),
        ("triton_b_bf16io", "rig", True, bf16, bf16, None),
        ("baseline", "baseline", False, f32, f32, None),
    ]
    for name, kind, cl, fdt, odt, bwd in contenders:
        if names is not None and name not in names:
            continue
        row = {"B": B, "C": C, "contender": name, "features": f"{str(fdt)[6:]}{' cl' if cl else ''}",
               "out": str(odt).replace("torch.", "")}
        mode = "rig" if kind == "rig" else "grid"
        fwd_bytes = pb.floor_bytes(fdt, odt, mode)
        fb_bytes = pb.floor_bytes(fdt, odt, mode, fb=True)
        row["floor_fwd_MB"], row["floor_fb_MB"] = fwd_bytes / 1e6, fb_bytes / 1e6
        if kind == "grid":
            def fwd(x, odt=odt):
                return fs.sweep(x, pb.grid, out_dtype=odt)
        elif kind == "rig":
            def fwd(x, odt=odt):
                return ops_mod.sweep_packed(x, *pb.rig_tensors, odt)
        else:
            def fwd(x):
                return baseline_sweep(x, gridn)
        try:
            if bwd is None:  # the _det / _accCL variants differ from their parent in the backward only
                with torch.no_grad():
                    nxt = harness.rotating(feats[cl, fdt])
                    _time(row, "fwd", lambda: fwd(nxt()))
            leaves = [f.detach().requires_grad_() for f in feats[cl, fdt]]
            ctx = Deterministic() if bwd == "det" else _Setting(ACC_LAYOUT=bwd or "features")
            with ctx:
                _time(row, "fb", fb_fn(fwd, gs[odt], leaves))
                if name in ("triton_a", "triton_b", "triton_b_det", "baseline"):
                    row["fb_peak_extra_MB"] = harness.peak_extra_bytes(fb_fn(fwd, gs[odt], leaves)) / 1e6
            del leaves
        except Exception as e:  # noqa: BLE001 - one contender must not lose the others
            row["error"] = f"{type(e).__name__}: {e}"
        for t in ("fwd", "fb"):
            nbytes = fwd_bytes if t == "fwd" else fb_bytes
            for how in ("", "_graph"):
                ms = row.get(f"{t}{how}_ms")
                if ms:
                    row[f"{t}{how}_pct_copy"] = 100 * nbytes / ms / 1e6 / copy_gbs
        rows.append(row)
        print("row", {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
    if compile_ref:
        row = {"B": B, "C": C, "contender": "compile_ref", "features": "float32", "out": "float32"}
        try:
            t0 = time.time()
            comp = torch.compile(lambda x: ref_mod.sweep_forward(x, grid6))
            with torch.no_grad():
                _time(row, "fwd", (lambda n=harness.rotating(feats[False, torch.float32]): comp(n())))
            leaves = [f.detach().requires_grad_() for f in feats[False, torch.float32]]
            _time(row, "fb", fb_fn(comp, gs[torch.float32], leaves))
            row["compile_s"] = time.time() - t0
        except Exception as e:  # noqa: BLE001
            row["error"] = f"{type(e).__name__}: {e}"
        rows.append(row)
        print("row", {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
    base = next((r for r in rows if r["contender"] == "baseline"), {})
    for r in rows:
        for t in ("fwd", "fb"):
            for how in ("", "_graph"):
                a, b = r.get(f"{t}{how}_ms"), base.get(f"{t}{how}_ms")
                if a and b:
                    r[f"{t}{how}_x_baseline"] = b / a
    del feats, gs, gridn
    torch.cuda.empty_cache()
    return rows


def inverse_map_cost(pb: Problem) -> dict:
    """Build time and bytes of the deterministic path's inverse map (once per grid / rig)."""
    from fastsweep.kernels import sweep as k

    res = {}
    for mode in ("grid", "rig"):
        s = (k.grid_sampling(pb.grid, pb.B, pb.K) if mode == "grid"
             else k.rig_sampling(*pb.rig_tensors, pb.grid.device))
        k.clear_inverse_maps()
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        t = time.perf_counter()
        rowptr, ent, _ = k.inverse_map(s, pb.h, pb.w)
        torch.cuda.synchronize()
        res[mode] = {"build_ms": 1e3 * (time.perf_counter() - t),
                     "map_MB": (rowptr.numel() * rowptr.element_size() + ent.numel() * ent.element_size()) / 1e6,
                     "build_peak_extra_MB": (torch.cuda.max_memory_allocated() - base) / 1e6,
                     "taps_inside": ent.numel()}
        print("inverse map", mode, res[mode], flush=True)
    return res


def part(result, name, fn):
    t = time.time()
    try:
        result[name] = fn()
    except Exception:  # noqa: BLE001 - keep what the other parts measured
        import traceback

        result[name] = {"error": traceback.format_exc()}
        print(result[name]["error"], flush=True)
    result[name + "_s"] = round(time.time() - t, 1)
    torch.cuda.empty_cache()


def first_check(ctx) -> dict:
    """The GPU check's first phase: mode (b)'s projection against sweep_grid, and the kernels
    against the reference on fresh random data."""
    result = {}
    part(result, "projection", check_projection)
    part(result, "correctness", check_correctness)
    return result


def first_timing(ctx) -> dict:
    """The GPU check's second phase: one timing row, the network's path (mode b, float32) at
    B = 1, C = 32, beside the grid_sample baseline it is measured against."""
    result = {}
    part(result, "first_rows", lambda: run_size(*SIZES[0], ctx.copy_gbs, compile_ref=False,
                                                names=("triton_b", "baseline")))
    return result


def gpu_section(ctx) -> dict:
    """The GPU check's sweep section (bench/gpu_check.py); the parts of :func:`first_check`
    unless ``ctx.done`` says they ran."""
    from fastsweep.kernels import sweep as k

    result = {}
    done = getattr(ctx, "done", ())
    for name, fn in (("projection", check_projection), ("correctness", check_correctness)):
        if name not in done:
            part(result, name, fn)
    pb = Problem(1, 32)
    part(result, "determinism", lambda: check_determinism(pb))
    part(result, "inverse_map", lambda: inverse_map_cost(pb))
    del pb
    rows = result["rows"] = []
    for B, C in SIZES:
        part(result, f"size_{B}_{C}", lambda: rows.extend(run_size(B, C, ctx.copy_gbs,
                                                                      compile_ref=(B == 1 and not ctx.quick))))
        if B == 1:
            part(result, "chosen", lambda: check_chosen(Problem(1, 32)))
    part(result, "int64", check_int64)
    result["chosen_configs"] = {name: {str(kk): str(v) for kk, v in t.cache.items()}
                                for name, t in (("fwd", k._fwd), ("bwd_atomic", k._bwd_atomic),
                                                ("bwd_gather", k._bwd_gather), ("keys", k._keys))}
    return result


COLUMNS = ["B", "C", "contender", "features", "out", "fwd_graph_ms", "fwd_graph_pct_copy", "fwd_graph_x_baseline", "fb_graph_ms",
           "fb_graph_pct_copy", "fb_graph_x_baseline", "floor_fwd_MB", "floor_fb_MB"]
WALL_COLUMNS = ["B", "C", "contender", "features", "out", "fwd_ms", "fwd_pct_copy", "fwd_x_baseline", "fb_ms", "fb_pct_copy",
                "fb_x_baseline", "fb_peak_extra_MB"]


def _targets(rows) -> list[str]:
    out = []
    for B, C in SIZES:
        r = {x["contender"]: x for x in rows if x["B"] == B and x["C"] == C}

        def get(name, key):
            return r.get(name, {}).get(key)

        for name in ("triton_a", "triton_b"):
            p = get(name, "fwd_graph_pct_copy")
            if p is not None:
                out.append(f"B={B} C={C} {name} forward {p:.0f}% of copy on its floor (target 85%): "
                           f"{'MET' if p >= 85 else 'missed'}")
            p = get(name, "fb_graph_pct_copy")
            if p is not None:
                out.append(f"B={B} C={C} {name} fwd+bwd {p:.0f}% of copy (target 70%): {'MET' if p >= 70 else 'missed'}")
            fast, det = get(name, "fb_graph_ms"), get(name + "_det", "fb_graph_ms")
            if fast and det:
                out.append(f"B={B} C={C} {name} deterministic fwd+bwd {det / fast:.2f}x the fast one (target <= 2): "
                           f"{'MET' if det <= 2 * fast else 'missed'}")
            for variant in ("_bf16", "_bf16io"):
                f32, bf = get(name, "fwd_graph_ms"), get(name + variant, "fwd_graph_ms")
                if f32 and bf:
                    out.append(f"B={B} C={C} {name}{variant} volume {f32 / bf:.2f}x faster than fp32 (target 1.7): "
                               f"{'MET' if f32 / bf >= 1.7 else 'missed'}")
    return out


def summary(result: dict) -> str:
    lines = []
    for key in ("projection", "correctness", "chosen"):
        r = result.get(key)
        if isinstance(r, list):
            bad = [x for x in r if not x["ok"]]
            lines.append(f"{key}: " + ("all ok" if not bad else str(bad)))
        else:
            lines.append(f"{key}: {str(r)[-400:]}")
    det = result.get("determinism", {})
    lines.append("determinism: " + ("all ok" if det and all(isinstance(v, dict) and v.get("ok") for v in det.values())
                                    else str(det)[-400:]))
    i64 = result.get("int64", {})
    lines.append(f"int64 (B={INT64_BATCH}, {i64.get('elements')} elements): " + ("ok" if i64.get("ok") else str(i64)[-400:]))
    lines.append(f"inverse map: {result.get('inverse_map')}")
    for name, cfgs in result.get("chosen_configs", {}).items():
        lines += [f"  {name} {kk}: {v}" for kk, v in cfgs.items()]
    rows = result.get("rows", [])
    lines.append("sweep (K=4, 48 spheres, 320x80, stride-2 400x384 features): GPU time from CUDA-graph replays; "
                 "% of copy bandwidth on the byte floor; x = speed-up over grid_sample+cat")
    lines.append(harness.table(rows, COLUMNS))
    lines.append("the same, do_bench wall time with the host")
    lines.append(harness.table(rows, WALL_COLUMNS))
    errors = [f"{r['contender']} B={r['B']}: {r['error']}" for r in rows if "error" in r]
    lines += ["errors: " + "; ".join(errors)] if errors else []
    lines += _targets(rows)
    return "\n".join(lines)


SANITIZE_SNIPPET = """
import contextlib, sys, torch, fastsweep as fs, fastsweep.nn, fastsweep.ops.sweep
from fastsweep import synthetic
from fastsweep.kernels import sweep as k
ops = sys.modules["fastsweep.ops.sweep"]
rig = synthetic.default_rig(scale=0.1)                     # 77x80 images: features 38x40 at stride 2
q = fs.inverse_depths(5, rig.min_depth)
B, K, C, h, w = 2, 4, 5, 38, 40
tuned = (k._fwd, k._bwd_atomic, k._bwd_gather, k._keys)
f = torch.randn(B * K, C, h, w, device="cuda").to(memory_format=torch.channels_last).view(B, K, C, h, w)
for tile in (0, -1):  # the first and the last candidate of every kernel (no tuning under memcheck)
    with contextlib.ExitStack() as stack:
        for t in tuned:
            stack.enter_context(t.forcing(t.configs[tile]))
        for F in (torch.randn(B, K, C, h, w, device="cuda"), f.bfloat16()):
            grid = fs.sweep_grid(rig, q, 5, 19, stride=2, device="cuda")
            pbg = torch.rand(B, K, 5, 5, 19, 2, device="cuda") * 44 - 2   # per-batch grid, past the border
            pbg[0, 0, 0, 0, :3] = float("nan")
            cams, q64, rays = ops.rig_tensors(rig, q, (5, 19), 2, 45.0, "cuda")
            cl = F.stride(2) == 1
            for out_dtype in (torch.float32, torch.bfloat16):
                for args, fwd, bwd in (((grid,), k.sweep_forward, k.sweep_backward),
                                       ((pbg,), k.sweep_forward, k.sweep_backward),
                                       ((cams, q64, rays), k.sweep_rig_forward, k.sweep_rig_backward)):
                    S = fwd(F, *args, out_dtype)
                    g = torch.randn_like(S)
                    for path in ("atomic", "gather"):
                        bwd(g, *args, h, w, F.dtype, cl, path=path)
            Fr = F.detach().requires_grad_()
            fs.sweep(Fr, rig=rig, inverse_depths=q, size=(5, 19), stride=2).sum().backward()
            k.project_rig(cams, q64, rays)
torch.cuda.synchronize()
print("sanitize run done")
"""


if __name__ == "__main__":
    from types import SimpleNamespace

    bw = harness.copy_bandwidth()
    print(f"copy bandwidth {bw:.0f} GB/s")
    res = gpu_section(SimpleNamespace(copy_gbs=bw, out_dir=os.environ.get("OUT", "."), quick="--quick" in sys.argv))
    print(summary(res))
