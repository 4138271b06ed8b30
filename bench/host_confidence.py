"""Host time of softargmax_confidence's call paths on CUDA (µs per call, time.perf_counter over
many calls without a sync): how much of an eager forward+backward is Python, dispatch and
autograd rather than GPU work. At the paper's batch-1 size the GPU work (0.05 ms per
forward+backward) is far below the host time, so the loop measures the host.

    python bench/host_confidence.py
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import fastsweep as fs  # noqa: E402
from bench import bench_confidence, harness  # noqa: E402


def host_us(fn, n: int = 300) -> float:
    for _ in range(30):
        fn()
    torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    elapsed = time.perf_counter() - t
    torch.cuda.synchronize()
    return elapsed / n * 1e6


class _AllocOnly(torch.autograd.Function):
    """The eager path's autograd shape with no kernels: the floor any Python op pays."""

    @staticmethod
    def forward(ctx, V, lambda_v):
        B, _, H, W = V.shape
        outs = [torch.empty((B, H, W), device=V.device) for _ in range(7)]  # as the op: six and ℓ_lo
        ctx.save_for_backward(V, outs[0], outs[3], outs[2], outs[5], outs[6])
        ctx.mark_non_differentiable(outs[4], outs[5], outs[6])
        ctx.set_materialize_grads(False)
        return tuple(outs)

    @staticmethod
    def backward(ctx, *grads):
        return torch.empty_like(ctx.saved_tensors[0]), None


def measure(B: int = 1, D: int = 96, H: int = 160, W: int = 640) -> dict:
    V = torch.randn(B, D, H, W, device="cuda", requires_grad=True)
    gs = [torch.randn(B, H, W, device="cuda") for _ in range(4)]
    paths = {
        "public function": lambda v: fs.softargmax_confidence(v, 0.5),
        "registered op": bench_confidence._registered_op,
        "autograd.Function, allocation only": lambda v: _AllocOnly.apply(v, 0.5),
        "torch.compile(reference)": torch.compile(lambda v: fs.reference.softargmax_confidence(v, 0.5)),
    }
    res = {}
    for name, f in paths.items():
        def fwd_bwd(f=f):
            return torch.autograd.grad(list(f(V)[:4]), V, gs)

        res[name] = {"fwd_us": host_us(lambda f=f: f(V)), "fwd_bwd_us": host_us(fwd_bwd),
                     "fwd_bwd_do_bench_ms": harness.bench(fwd_bwd)}
    x = torch.randn(64, device="cuda", requires_grad=True)
    res["autograd.grad((x*2).sum(), x)"] = {"fwd_bwd_us": host_us(lambda: torch.autograd.grad((x * 2).sum(), x))}
    y = torch.randn(64, device="cuda")
    res["y * 2"] = {"fwd_us": host_us(lambda: y * 2)}
    return res


if __name__ == "__main__":
    print(harness.environment())
    for B in (1, 4):
        print(f"B={B}, D=96, 640x160")
        for name, r in measure(B).items():
            print(f"  {name:38s} " + "  ".join(f"{k} {v:.4g}" for k, v in r.items()))
