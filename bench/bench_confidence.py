"""Benchmark of ``fastsweep.softargmax_confidence`` (SPEC §2.2) on CUDA.

Times the Triton op, the eager reference and ``torch.compile`` of the reference, forward and
forward+backward, over B 1–8 and D 48–192 at the paper's 160×640 output; reports effective GB/s
against the copy bandwidth measured in the same run and the peak memory of forward+backward.

Bytes the op must move (the floor, from the launchers): forward reads V once and writes six
float32 maps; backward reads V once more, writes dV, and reads six float32 maps.
"""

from __future__ import annotations

import math

import torch

import fastsweep as fs
from bench import harness
from fastsweep.testing import tolerance_check
from fastsweep.types import SoftArgmaxOutput

SIZES = [(1, 96), (2, 96), (4, 96), (8, 96), (4, 48), (4, 192), (1, 48), (1, 192)]
H, W = 160, 640
NAMES = ("index", "expectation", "confidence", "entropy", "prob_at_index", "logsumexp")


def _registered_op(V, lambda_v=0.5):
    return SoftArgmaxOutput(*torch.ops.fastsweep.softargmax_confidence(V, lambda_v))


def _grads(out):
    return [out.index, out.expectation, out.confidence, out.entropy]


def check_correctness(shape=(2, 96, 40, 160), seed=None) -> list[dict]:
    """Triton vs reference on fresh random data, every output and dV, three dtypes."""
    g = torch.Generator(device="cuda")
    g.seed() if seed is None else g.manual_seed(seed)
    rows = []
    B, D, h, w = shape
    for dtype in (torch.float32, torch.float16, torch.bfloat16):
        V = (torch.randn(shape, device="cuda", generator=g) * 4).to(dtype)
        V[:, ::7, ::5] = -math.inf
        V[0, :, 0, :3] = 1e4
        Vr = V.detach().requires_grad_()
        out = fs.softargmax_confidence(Vr, 0.5)
        ref = fs.reference.softargmax_confidence(V, 0.5)
        ref64 = fs.reference.softargmax_confidence(V.double(), 0.5)
        gs = [torch.randn(B, h, w, device="cuda", generator=g) for _ in range(4)]
        (dV,) = torch.autograd.grad(_grads(out), Vr, gs)
        V64 = V.double().requires_grad_()
        (d64,) = torch.autograd.grad(_grads(fs.reference.softargmax_confidence(V64, 0.5)), V64,
                                     [x.double() for x in gs])
        Vs = V.detach().float().requires_grad_()  # the reference in float32, dV rounded to the dtype
        (dref,) = torch.autograd.grad(_grads(fs.reference.softargmax_confidence(Vs, 0.5)), Vs, gs)
        row = {"dtype": str(dtype).replace("torch.", ""), "shape": str(shape)}
        try:
            for name, a, r, r64 in zip(NAMES, out, ref, ref64):
                row[name] = tolerance_check(name, a, r, r64)
            row["dV"] = tolerance_check("dV", dV, dref.to(dtype), d64)
            row["ok"] = True
        except AssertionError as e:
            row["ok"] = False
            row["error"] = str(e)
        rows.append(row)
    return rows


def run(copy_gbs: float, sizes=SIZES, n_rot: int = 3) -> list[dict]:
    rows = []
    ref_fn = fs.reference.softargmax_confidence
    compiled = torch.compile(ref_fn)
    for B, D in sizes:
        Vs = [torch.randn(B, D, H, W, device="cuda") * 3 for _ in range(n_rot)]
        gs = [torch.randn(B, H, W, device="cuda") for _ in range(4)]
        elem = Vs[0].element_size()
        pixels = B * H * W
        fwd_bytes = pixels * (D * elem + 6 * 4)
        bwd_bytes = pixels * (2 * D * elem + 6 * 4)
        # "triton" is the public function (eager calls take its thin autograd.Function path);
        # "op" is the same kernels through the registered torch.library op, as torch.compile sees it
        variants = {"triton": fs.softargmax_confidence, "op": _registered_op,
                    "eager": ref_fn, "compile": compiled}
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
        # the copy ceiling at this size (a 40 MB copy does not reach the 2 GiB copy's rate)
        dst = torch.empty_like(Vs[0])
        t_copy = harness.graph_ms(lambda dst=dst, src=Vs[1]: dst.copy_(src))
        if t_copy:
            row["copy_same_size_GBs"] = 2 * Vs[0].numel() * elem / t_copy / 1e6
        row["triton_fwd_GBs"] = fwd_bytes / row["triton_fwd_ms"] / 1e6
        row["triton_fwd_pct_copy"] = 100 * row["triton_fwd_GBs"] / copy_gbs
        row["triton_fb_GBs"] = (fwd_bytes + bwd_bytes) / row["triton_fb_ms"] / 1e6
        row["triton_fb_pct_copy"] = 100 * row["triton_fb_GBs"] / copy_gbs
        row["fwd_x_compile"] = row["compile_fwd_ms"] / row["triton_fwd_ms"]
        row["fb_x_compile"] = row["compile_fb_ms"] / row["triton_fb_ms"]
        for mode, nbytes in (("fwd", fwd_bytes), ("fb", fwd_bytes + bwd_bytes)):
            t, c = row.get(f"triton_{mode}_graph_ms"), row.get(f"compile_{mode}_graph_ms")
            if t and c:
                row[f"{mode}_graph_x_compile"] = c / t
                row[f"triton_{mode}_graph_pct_copy"] = 100 * nbytes / t / 1e6 / copy_gbs
        row["fwd_x_eager"] = row["eager_fwd_ms"] / row["triton_fwd_ms"]
        rows.append(row)
        print("row", {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
        del Vs, leaves, dst
        torch.cuda.empty_cache()
    return rows


COLUMNS = ["B", "D", "triton_fwd_ms", "op_fwd_ms", "compile_fwd_ms", "eager_fwd_ms", "fwd_x_compile", "triton_fb_ms",
           "op_fb_ms", "compile_fb_ms", "eager_fb_ms", "fb_x_compile", "triton_fb_peak_extra_MB", "V_MB"]
GRAPH_COLUMNS = ["B", "D", "copy_same_size_GBs", "triton_fwd_graph_ms", "compile_fwd_graph_ms", "triton_fwd_graph_pct_copy",
                 "fwd_graph_x_compile", "triton_fb_graph_ms", "compile_fb_graph_ms", "triton_fb_graph_pct_copy",
                 "fb_graph_x_compile"]


SANITIZE_SNIPPET = """
import torch, fastsweep as fs
V = torch.randn(2, 37, 13, 29, device="cuda", requires_grad=True)
o = fs.softargmax_confidence(V[:, :, :, 1:], 0.5)
(o.index.sum() + o.confidence.sum() + o.entropy.sum()).backward()
Vh = torch.randn(1, 96, 8, 40, device="cuda", dtype=torch.bfloat16, requires_grad=True)
o = fs.softargmax_confidence(Vh.permute(0, 1, 3, 2), 0.5)
(o.index.sum() + o.expectation.sum()).backward()
torch.cuda.synchronize()
print("sanitize run done")
"""


def profile_fwd_bwd(out_dir: str, B: int = 1) -> str:
    """Where host time goes in forward+backward at batch 1 (torch.profiler, CPU time)."""
    import os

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


def gpu_section(ctx) -> dict:
    """The GPU check's confidence section (bench/gpu_check.py)."""
    from fastsweep.kernels import confidence as _k

    checks = check_correctness()
    for r in checks:
        print("correctness", r, flush=True)
    sizes = [(1, 96), (4, 96)] if ctx.quick else SIZES
    rows = run(ctx.copy_gbs, sizes)
    result = {"correctness": checks, "rows": rows, "profile_fb_b1": profile_fwd_bwd(ctx.out_dir)}
    result["chosen_configs"] = {name: {str(k): str(v) for k, v in t.cache.items()}
                                for name, t in (("fwd", _k._fwd), ("bwd", _k._bwd))}
    return result


def summary(result: dict) -> str:
    checks = result["correctness"]
    lines = ["correctness: " + ("all ok" if all(r["ok"] for r in checks) else str([r for r in checks if not r["ok"]]))]
    lines += result["profile_fb_b1"].splitlines()[:16]
    for name, cfgs in result["chosen_configs"].items():
        lines += [f"  {name} {k}: {v}" for k, v in cfgs.items()]
    lines.append("softargmax_confidence (float32, H×W = 160×640; ms are do_bench medians, eager launches;"
                 " x = speed-up over torch.compile)")
    lines.append(harness.table(result["rows"], COLUMNS))
    lines.append("the same, replayed from CUDA graphs (GPU time, launch overhead removed); % of copy bandwidth")
    lines.append(harness.table(result["rows"], GRAPH_COLUMNS))
    return "\n".join(lines)


if __name__ == "__main__":
    bw = harness.copy_bandwidth()
    print(f"copy bandwidth {bw:.0f} GB/s")
    for r in check_correctness():
        print(r)
    print(harness.table(run(bw), COLUMNS))
