"""The one GPU script: builds, checks correctness on fresh random data, times every variant.

    python bench/gpu_check.py [--quick] [--sanitize]

Prints a short table last; writes full results (JSON and the log) under $OUT (or ./out).
"""

from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


import torch  # noqa: E402

from bench import bench_confidence, harness  # noqa: E402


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


def sanitize(out_dir: str) -> dict:
    """compute-sanitizer memcheck over forward and backward (small, awkward shapes)."""
    env = dict(os.environ, TRITON_PRINT_AUTOTUNING="0")
    t = time.time()
    p = subprocess.run(["compute-sanitizer", "--tool", "memcheck", sys.executable, "-c", SANITIZE_SNIPPET],
                       capture_output=True, text=True, env=env)
    log = p.stdout + p.stderr
    with open(os.path.join(out_dir, "sanitize.log"), "w") as fh:
        fh.write(log)
    summary = [ln for ln in log.splitlines() if "ERROR SUMMARY" in ln]
    return {"returncode": p.returncode, "summary": summary[-1] if summary else "no summary",
            "seconds": round(time.time() - t, 1)}


def profile_fwd_bwd(out_dir: str, B: int = 1) -> str:
    """Where host time goes in forward+backward at batch 1 (torch.profiler, CPU time)."""
    import fastsweep as fs

    V = torch.randn(B, 96, 160, 640, device="cuda", requires_grad=True)
    gs = [torch.randn(B, 160, 640, device="cuda") for _ in range(4)]

    def fb():
        o = fs.softargmax_confidence(V)
        return torch.autograd.grad(bench_confidence._grads(o), V, gs)

    for _ in range(5):
        fb()
    torch.cuda.synchronize()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU,
                                            torch.profiler.ProfilerActivity.CUDA]) as prof:
        for _ in range(20):
            fb()
        torch.cuda.synchronize()
    table = prof.key_averages().table(sort_by="cpu_time_total", row_limit=25)
    with open(os.path.join(out_dir, "profile_fb_b1.txt"), "w") as fh:
        fh.write(table)
    return table


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="two sizes only")
    ap.add_argument("--sanitize", action="store_true", help="also run compute-sanitizer memcheck")
    args = ap.parse_args()
    out_dir = os.environ.get("OUT", "out")
    os.makedirs(out_dir, exist_ok=True)
    env = harness.environment()
    env["date"] = datetime.date.today().isoformat()
    print(env, flush=True)
    results = {"env": env}

    bw = harness.copy_bandwidth()
    results["copy_GBs"] = bw
    print(f"copy bandwidth: {bw:.0f} GB/s", flush=True)

    x = torch.randn(64, device="cuda", requires_grad=True)
    results["launch_floor_ms"] = {
        "add_": harness.bench(lambda: x.detach().add_(1)),
        "autograd.grad(x*2)": harness.bench(lambda: torch.autograd.grad((x * 2).sum(), x)),
    }
    print("launch floor (do_bench of tiny work)", results["launch_floor_ms"], flush=True)

    checks = bench_confidence.check_correctness()
    results["confidence_correctness"] = checks
    for r in checks:
        print("correctness", r, flush=True)

    if args.sanitize:
        results["sanitize"] = sanitize(out_dir)
        print("sanitize", results["sanitize"], flush=True)

    sizes = [(1, 96), (4, 96)] if args.quick else bench_confidence.SIZES
    rows = bench_confidence.run(bw, sizes)
    results["confidence"] = rows
    results["profile_fb_b1"] = profile_fwd_bwd(out_dir)
    from fastsweep.kernels import confidence as _k

    results["chosen_configs"] = {name: {str(k): str(v) for k, v in t.cache.items()}
                                 for name, t in (("fwd", _k._fwd), ("bwd", _k._bwd))}
    harness.dump(os.path.join(out_dir, "gpu_check.json"), results)

    print()
    print(f"{env.get('card')}  torch {env['torch']}  triton {env['triton']}  copy {bw:.0f} GB/s")
    print("correctness:", "all ok" if all(r["ok"] for r in checks) else [r for r in checks if not r["ok"]])
    if "sanitize" in results:
        print("memcheck:", results["sanitize"]["summary"])
    print("\n".join(results["profile_fb_b1"].splitlines()[:16]))
    print("launch floor:", {k: round(v, 4) for k, v in results["launch_floor_ms"].items()})
    for name, cfgs in results["chosen_configs"].items():
        for k, v in cfgs.items():
            print(f"  {name} {k}: {v}")
    print("softargmax_confidence (float32, H×W = 160×640; ms are do_bench medians, eager launches;"
          " x = speed-up over torch.compile)")
    print(harness.table(rows, bench_confidence.COLUMNS))
    print("the same, replayed from CUDA graphs (GPU time, launch overhead removed); % of copy bandwidth")
    print(harness.table(rows, bench_confidence.GRAPH_COLUMNS))


if __name__ == "__main__":
    main()
