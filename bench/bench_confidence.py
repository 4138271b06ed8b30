"""Benchmark of ``fastsweep.softargmax_confidence`` (SPEC §2.2) on CUDA.

Times the Triton op, the eager reference and ``torch.compile`` of the reference, forward and
forward+backward, over B 1–8 and D 48–192 at the paper's 640×160 output; reports effective GB/s
against the copy bandwidth measured in the same run and the peak memory of forward+backward.

Bytes the op must move (the floor, from the launchers): forward reads V once and writes seven
float32 maps (the six outputs and ℓ_lo, ℓ's rounding error: 28 B per pixel); backward reads V
once more, writes dV, and reads nine float32 maps (d̂, ĥ, ĉ, ℓ, ℓ_lo and four incoming
gradients: 36 B per pixel). Until issue 16 the forward wrote six maps (24 B) and the backward
read eight (d̂, v̂, ĉ, ℓ + gradients, 32 B): the timings of bench/RESULTS.md runs 5–6 are for
those. Where V fits in L2 (``V_in_L2``) the backward's second read of V may come from L2: that
row's "% of copy" is L2-assisted.

The GPU section (``gpu_section``) first checks correctness per element (fastsweep.testing's
rule) on fresh random data in three dtypes — ordinary and extreme pixels, and logits with a
common offset of 1e2–1e6 (issue 16: the backward must not lose precision to the offset) — then
runs issue 12's adversarial cases with every candidate tile of both kernels forced, then times.
"""

from __future__ import annotations

import math
import os

import torch

import fastsweep as fs
from bench import harness
from fastsweep import testing
from fastsweep.types import SoftArgmaxOutput

SIZES = [(1, 96), (2, 96), (4, 96), (8, 96), (4, 48), (4, 192), (1, 48), (1, 192)]
H, W = 160, 640
NAMES = ("index", "expectation", "confidence", "entropy", "prob_at_index", "logsumexp")


def _registered_op(V, lambda_v=0.5):
    return SoftArgmaxOutput(*torch.ops.fastsweep.softargmax_confidence(V, lambda_v))


def _grads(out):
    return [out.index, out.expectation, out.confidence, out.entropy]


# common offsets of the logits per dtype: float16 stops at 65504, bfloat16's 8 bits leave little
# of randn·4 beside 1e4
OFFSETS = {torch.float32: (1e2, 1e4, 1e6), torch.float16: (1e2, 1e4), torch.bfloat16: (1e2,)}


def _fresh_V(shape, dtype, g, kind, device="cuda"):
    """Fresh random responses: "ordinary" (the network's scale, −inf hypotheses), "extreme"
    (pixels of their own: flat 1e4 maxima, a 1e4 spike, a 1e4 offset, all-masked pixels), so that
    the per-element rule stays sharp at the ordinary ones, or "offset <c>" (ordinary + c)."""
    V = torch.randn(shape, device=device, generator=g) * 4
    V[:, ::7, ::5] = -math.inf
    if kind.startswith("offset"):
        V = V.double() + float(kind.split()[1])
    if kind == "extreme":
        V[0, :, 0, :3] = 1e4
        V[0, shape[1] // 2, 1, :3] = 1e4
        V[-1, :, 2, :5] += 1e4
        V[-1, :, 3, :2] = -math.inf
    return V.to(dtype)


def _autograd_dV(V, gs, lambda_v=0.5):
    """dV by autograd through the pure-PyTorch reference in V's dtype (a peer of the op's own
    backward formula)."""
    x = V.detach().clone().requires_grad_()
    return torch.autograd.grad(_grads(fs.reference.softargmax_confidence(x, lambda_v)), x, gs)[0]


def check_correctness(shape=(2, 96, 40, 160), seed=None, device="cuda") -> list[dict]:
    """The public op (tuned tiles) against the references on fresh random data, per element, in
    three dtypes: the six outputs, dV end to end (autograd through the op against autograd
    through the float32 and float64 references, judged per element at the magnitudes dV and its
    float32 saved maps are made from: fastsweep.testing.confidence_dV_scale) and dV given the
    float64 maps (strict). Kinds: ordinary, extreme pixels, and common offsets (OFFSETS)."""
    g = torch.Generator(device=device)
    seed = _fresh_seed() if seed is None else seed
    g.manual_seed(seed)
    rows = []
    B, D, h, w = shape
    for dtype in (torch.float32, torch.float16, torch.bfloat16):
        for kind in ("ordinary", "extreme", *(f"offset {c:g}" for c in OFFSETS[dtype])):
            V = _fresh_V(shape, dtype, g, kind, device)
            Vr = V.detach().requires_grad_()
            out = fs.softargmax_confidence(Vr, 0.5)
            gs = [torch.randn(B, h, w, device=device, generator=g) for _ in range(4)]
            (dV,) = torch.autograd.grad(_grads(out), Vr, gs)
            reps = testing.confidence_forward_reports(out, V, 0.5)
            reps["dV"] = testing.tolerance_report(dV, _autograd_dV(V, gs), _autograd_dV(V.double(), gs),
                                                  scale=testing.confidence_dV_scale(V, gs, 0.5))
            reps["dV_given_maps"] = testing.confidence_check(V, 0.5, seed=seed)["dV"]
            rows.append(_report_row({"dtype": str(dtype).replace("torch.", ""), "kind": kind, "shape": str(shape),
                                     "seed": seed}, reps))
            print("correctness", rows[-1], flush=True)
    return rows


def _fresh_seed() -> int:
    # from the OS: the global RNG may have been seeded by whatever ran before
    return int.from_bytes(os.urandom(4), "little") >> 1


def _report_row(row: dict, reps: dict) -> dict:
    """One table row from tolerance reports: worst err/bound per output (ok: all <= 1, NaN
    patterns equal), and what failed, where."""
    for name, r in reps.items():
        row[name] = round(r["worst_ratio"], 3) if r["nan_ok"] else "NaN pattern"
    row["ok"] = all(r["ok"] for r in reps.values())
    bad = {n: {k: r.get(k) for k in ("nan_out", "nan_ref", "worst_index", "worst_err", "worst_bound", "worst_out",
                                      "worst_value")} for n, r in reps.items() if not r["ok"]}
    if bad:
        row["failed"] = bad
    return row


def check_adversarial(D: int = 272, seed=None, device="cuda") -> list[dict]:
    """Issue 12's adversarial cases (fastsweep.testing.confidence_cases: masked prefixes on both
    sides of every chunk boundary, ±big jumps between chunks, +inf/NaN responses, |V| up to 1e8)
    with EVERY candidate tile of each kernel forced, in three dtypes: one row per (dtype, kernel,
    tile). D = 272 puts chunk boundaries of all candidate BLOCK_D (16–128) inside the depth axis."""
    from fastsweep.kernels import confidence as K

    seed = _fresh_seed() if seed is None else seed
    blocks = sorted({t["BLOCK_D"] for t in K._FWD_TILES + K._BWD_TILES})
    rows = []
    for dtype in (torch.float32, torch.float16, torch.bfloat16):
        cases = testing.confidence_cases(D, blocks, dtype, device=device, seed=seed)
        for kernel, tiles, other, names in (("fwd", K._FWD_TILES, K._BWD_TILES[0], testing.CONFIDENCE_NAMES),
                                            ("bwd", K._BWD_TILES, K._FWD_TILES[0], ("dV",))):
            for tile in tiles:
                fwd_tile, bwd_tile = (tile, other) if kernel == "fwd" else (other, tile)
                row = {"dtype": str(dtype).replace("torch.", ""), "kernel": kernel,
                       "tile": f"{tile['BLOCK_P']}x{tile['BLOCK_D']}/{tile['num_warps']}w", "seed": seed}
                reps = {}
                try:
                    with K._fwd.forcing(fwd_tile), K._bwd.forcing(bwd_tile):
                        for case, V in cases.items():
                            r = testing.confidence_check(V, 0.5, seed=seed)
                            reps.update({f"{case}.{n}": r[n] for n in names})
                    row = _report_row(row, reps)
                    row = {k: v for k, v in row.items() if k in ("dtype", "kernel", "tile", "seed", "ok", "failed")}
                    row["worst_ratio"] = round(max(r["worst_ratio"] for r in reps.values()), 3)
                except Exception as e:  # noqa: BLE001 - a tile that does not compile is a finding, not a crash
                    row.update(ok=False, error=f"{type(e).__name__}: {e}")
                rows.append(row)
                print("adversarial", row, flush=True)
    return rows


CONTENDERS = ("triton", "op", "eager", "compile")


def run(copy_gbs: float, sizes=SIZES, n_rot: int = 3, contenders=CONTENDERS) -> list[dict]:
    """Timing rows per (B, D): the ``contenders`` (of :data:`CONTENDERS`) forward and
    forward + backward, and the Triton op's % of copy bandwidth."""
    rows = []
    ref_fn = fs.reference.softargmax_confidence
    compiled = torch.compile(ref_fn)
    for B, D in sizes:
        Vs = [torch.randn(B, D, H, W, device="cuda") * 3 for _ in range(n_rot)]
        gs = [torch.randn(B, H, W, device="cuda") for _ in range(4)]
        elem = Vs[0].element_size()
        pixels = B * H * W
        fwd_bytes = pixels * (D * elem + 7 * 4)  # the six outputs and ℓ_lo
        bwd_bytes = pixels * (2 * D * elem + 9 * 4)  # d̂, ĥ, ĉ, ℓ, ℓ_lo and four gradients
        # "triton" is the public function (eager calls take its thin autograd.Function path);
        # "op" is the same kernels through the registered torch.library op, as torch.compile sees it
        variants = {"triton": fs.softargmax_confidence, "op": _registered_op,
                    "eager": ref_fn, "compile": compiled}
        variants = {n: f for n, f in variants.items() if n in contenders}
        row = {"B": B, "D": D}
        for name, fn in variants.items():
            nxt = harness.rotating(Vs)
            with torch.no_grad():
                fn(Vs[0])  # compile / autotune outside the timing
                row[f"{name}_fwd_ms"] = harness.bench(lambda: fn(nxt()))
                if name not in ("eager", "op"):
                    row[f"{name}_fwd_graph_ms"] = harness.graph_ms(lambda: fn(nxt()))
            leaves = [v.detach().requires_grad_() for v in Vs]
            nxt_leaf = harness.rotating(leaves)

            def fwd_bwd():
                v = nxt_leaf()
                return torch.autograd.grad(_grads(fn(v)), v, gs)

            fwd_bwd()
            row[f"{name}_fb_ms"] = harness.bench(fwd_bwd)
            if name not in ("eager", "op"):
                row[f"{name}_fb_graph_ms"] = harness.graph_ms(fwd_bwd)
            if name in ("triton", "compile"):
                row[f"{name}_fb_peak_extra_MB"] = harness.peak_extra_bytes(fwd_bwd) / 1e6
        row["V_MB"] = Vs[0].numel() * elem / 1e6
        row["V_in_L2"] = Vs[0].numel() * elem <= harness.l2_cache_bytes()
        # the copy ceiling at this size (a 40 MB copy does not reach the 2 GiB copy's rate),
        # rotated over n_rot source/destination pairs like the op's inputs: one 20 MB pair copied
        # again and again stays in L2 (3709 GB/s, above HBM's peak)
        dsts = [torch.empty_like(v) for v in Vs]
        nxt_pair = harness.rotating(list(zip(Vs, dsts)))

        def copy():
            src, dst = nxt_pair()
            dst.copy_(src)

        t_copy = harness.graph_ms(copy)
        if t_copy:
            row["copy_same_size_GBs"] = 2 * Vs[0].numel() * elem / t_copy / 1e6
        row["triton_fwd_GBs"] = fwd_bytes / row["triton_fwd_ms"] / 1e6
        row["triton_fwd_pct_copy"] = 100 * row["triton_fwd_GBs"] / copy_gbs
        row["triton_fb_GBs"] = (fwd_bytes + bwd_bytes) / row["triton_fb_ms"] / 1e6
        row["triton_fb_pct_copy"] = 100 * row["triton_fb_GBs"] / copy_gbs
        if "compile" in variants:
            row["fwd_x_compile"] = row["compile_fwd_ms"] / row["triton_fwd_ms"]
            row["fb_x_compile"] = row["compile_fb_ms"] / row["triton_fb_ms"]
        for mode, nbytes in (("fwd", fwd_bytes), ("fb", fwd_bytes + bwd_bytes)):
            t, c = row.get(f"triton_{mode}_graph_ms"), row.get(f"compile_{mode}_graph_ms")
            if t:  # the first phase's row has no compile beside it, but its % of copy
                row[f"triton_{mode}_graph_pct_copy"] = 100 * nbytes / t / 1e6 / copy_gbs
            if t and c:
                row[f"{mode}_graph_x_compile"] = c / t
        if "eager" in variants:
            row["fwd_x_eager"] = row["eager_fwd_ms"] / row["triton_fwd_ms"]
        rows.append(row)
        print("row", {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
        del Vs, leaves, dsts
        torch.cuda.empty_cache()
    return rows


COLUMNS = ["B", "D", "triton_fwd_ms", "op_fwd_ms", "compile_fwd_ms", "eager_fwd_ms", "fwd_x_compile", "triton_fb_ms",
           "op_fb_ms", "compile_fb_ms", "eager_fb_ms", "fb_x_compile", "triton_fb_peak_extra_MB", "V_MB"]
GRAPH_COLUMNS = ["B", "D", "V_in_L2", "copy_same_size_GBs", "triton_fwd_graph_ms", "compile_fwd_graph_ms", "triton_fwd_graph_pct_copy",
                 "fwd_graph_x_compile", "triton_fb_graph_ms", "compile_fb_graph_ms", "triton_fb_graph_pct_copy",
                 "fb_graph_x_compile"]


SANITIZE_SNIPPET = """
import math, torch, fastsweep as fs
V = torch.randn(2, 37, 13, 29, device="cuda", requires_grad=True)
o = fs.softargmax_confidence(V[:, :, :, 1:], 0.5)
(o.index.sum() + o.confidence.sum() + o.entropy.sum()).backward()
Vh = torch.randn(1, 96, 8, 40, device="cuda", dtype=torch.bfloat16, requires_grad=True)
o = fs.softargmax_confidence(Vh.permute(0, 1, 3, 2), 0.5)
(o.index.sum() + o.expectation.sum()).backward()
# issue 12's paths: masked prefix, +inf/NaN, ±3e38 jumps (bfloat16), channels-last float16 (the
# d_inner key), a batch of tiny images (folded grid), only g_entropy given
X = torch.randn(3, 150, 5, 7, device="cuda") - 120
X[:, :70] = -math.inf
X[0, 100, 0, 0] = math.inf
X[1, 3, 1, 1] = math.nan
Xb = X.to(torch.bfloat16)
Xb[2, :64, 2, 2], Xb[2, 64:, 2, 2] = -3e38, 3e38
for T in (X, Xb, X.half().permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)):
    T = T.detach().requires_grad_()
    o = fs.softargmax_confidence(T, 0.5)
    torch.autograd.grad([o.index, o.confidence], T, [torch.ones_like(o.index)] * 2)
    torch.autograd.grad(fs.softargmax_confidence(T, 0.5).entropy.sum(), T)
T = torch.randn(700, 11, 1, 3, device="cuda", requires_grad=True)
fs.softargmax_confidence(T, 0.5).index.sum().backward()
torch.cuda.synchronize()
print("sanitize run done")
"""

# bench/RESULTS.md runs 5–6 on the H100 (GPU time from CUDA-graph replays, ms): the timings a
# change to the kernels must not make worse (issue 16 added 4 B per pixel to each pass, ~1 % of
# the forward's bytes at D = 96, and one addition per element to the backward loop)
BASELINE_GRAPH_MS = {(1, 96): {"fwd": 0.0186, "fb": 0.0480}, (4, 96): {"fwd": 0.0630, "fb": 0.1753}}


def profile_fwd_bwd(out_dir: str, B: int = 1) -> str:
    """Where host time goes in forward+backward at batch 1 (torch.profiler, CPU time)."""
    V = torch.randn(B, 96, H, W, device="cuda", requires_grad=True)
    gs = [torch.randn(B, H, W, device="cuda") for _ in range(4)]

    def fb():
        o = fs.softargmax_confidence(V)
        return torch.autograd.grad(_grads(o), V, gs)

    for _ in range(5):
        fb()
    torch.cuda.synchronize()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU,
                                            torch.profiler.ProfilerActivity.CUDA]) as prof:
        for _ in range(20):
            fb()
        torch.cuda.synchronize()
    text = prof.key_averages().table(sort_by="cpu_time_total", row_limit=25)
    with open(os.path.join(out_dir, "profile_confidence_fb_b1.txt"), "w") as fh:
        fh.write(text)
    return text


def first_check(ctx) -> dict:
    """The GPU check's first phase: correctness per element on fresh random data (three dtypes,
    ordinary and extreme pixels apart, common offsets)."""
    return {"correctness": check_correctness()}


def first_timing(ctx) -> dict:
    """The GPU check's second phase: one timing row, the Triton op at B = 4, D = 96."""
    return {"first_rows": run(ctx.copy_gbs, [(4, 96)], contenders=("triton",))}


def gpu_section(ctx) -> dict:
    """The GPU check's confidence section (bench/gpu_check.py): correctness per element on fresh
    random data (unless ``ctx.done`` says :func:`first_check` ran), the adversarial cases with
    every candidate tile of both kernels forced, then the timings (all sizes, or batch 1 and 4
    at D = 96 with ``ctx.quick``), compared with runs 5–6."""
    from fastsweep.kernels import confidence as _k

    result = {"card": harness.environment().get("card")}
    if "correctness" not in getattr(ctx, "done", ()):
        result["correctness"] = check_correctness()
    result["adversarial"] = check_adversarial()
    sizes = [(1, 96), (4, 96)] if ctx.quick else SIZES
    result["rows"] = run(ctx.copy_gbs, sizes)
    for row in result["rows"]:
        base = BASELINE_GRAPH_MS.get((row["B"], row["D"]))
        for mode in ("fwd", "fb"):
            t = row.get(f"triton_{mode}_graph_ms")
            if base and t:
                row[f"{mode}_graph_vs_run6"] = t / base[mode]
    result["profile_fb_b1"] = profile_fwd_bwd(ctx.out_dir)
    result["chosen_configs"] = {name: {str(k): str(v) for k, v in t.cache.items()}
                                for name, t in (("fwd", _k._fwd), ("bwd", _k._bwd))}
    return result


ADVERSARIAL_COLUMNS = ["dtype", "kernel", "tile", "ok", "worst_ratio"]
CORRECTNESS_COLUMNS = ["dtype", "kind", "ok", *testing.CONFIDENCE_NAMES, "dV", "dV_given_maps"]
VS_BASELINE_COLUMNS = ["B", "D", "triton_fwd_graph_ms", "fwd_graph_vs_run6", "triton_fb_graph_ms", "fb_graph_vs_run6"]


def summary(result: dict) -> str:
    checks, adv = result["correctness"], result["adversarial"]
    lines = ["correctness per element on fresh random data (worst err/bound per output; ok: all <= 1): "
             + ("all ok" if all(r["ok"] for r in checks) else "FAILED " + str([r for r in checks if not r["ok"]]))]
    lines.append(harness.table(checks, CORRECTNESS_COLUMNS))
    lines.append("adversarial cases (masked prefixes, ±big jumps, +inf/NaN, |V| to 1e8), every candidate tile forced: "
                 + ("all ok" if all(r["ok"] for r in adv) else "FAILED " + str([r for r in adv if not r["ok"]])))
    lines.append(harness.table(adv, ADVERSARIAL_COLUMNS))
    lines += result["profile_fb_b1"].splitlines()[:16]
    for name, cfgs in result["chosen_configs"].items():
        lines += [f"  {name} {k}: {v}" for k, v in cfgs.items()]
    lines.append("softargmax_confidence (float32, W×H = 640×160; ms are do_bench medians, eager launches;"
                 " x = speed-up over torch.compile)")
    lines.append(harness.table(result["rows"], COLUMNS))
    lines.append("the same, replayed from CUDA graphs (GPU time, launch overhead removed); % of copy bandwidth;"
                 " V_in_L2: V fits in L2, the backward's re-read of V may hit it (L2-assisted %)")
    lines.append(harness.table(result["rows"], GRAPH_COLUMNS))
    lines.append(f"GPU time against bench/RESULTS.md runs 5–6 (H100; this run: {result.get('card')}; > 1 = slower)")
    lines.append(harness.table(result["rows"], VS_BASELINE_COLUMNS))
    return "\n".join(lines)


if __name__ == "__main__":
    bw = harness.copy_bandwidth()
    print(f"copy bandwidth {bw:.0f} GB/s")
    check_correctness()
    check_adversarial()
    print(harness.table(run(bw), COLUMNS))
