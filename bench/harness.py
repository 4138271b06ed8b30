"""One benchmark harness for every op: median times by triton.testing.do_bench, effective GB/s
against the device-to-device copy bandwidth measured in the same run, peak memory, and rows that
carry the card and the versions so results can be compared over time."""

from __future__ import annotations

import itertools
import json
import os
import platform

import torch


def environment() -> dict:
    import triton

    env = {"torch": torch.__version__, "triton": triton.__version__, "python": platform.python_version()}
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        env.update(card=p.name, sms=p.multi_processor_count, memory_gib=round(p.total_memory / 2**30, 1),
                   cuda=torch.version.cuda)
    else:
        env.update(card="cpu")
    return env


def bench(fn, warmup_ms: float = 25, rep_ms: float = 100) -> float:
    """Median milliseconds of ``fn()`` (CUDA events, after warm-up)."""
    import triton.testing

    return float(triton.testing.do_bench(fn, warmup=warmup_ms, rep=rep_ms, return_mode="median"))


def graph_ms(fn, rep_ms: float = 100):
    """Median milliseconds of ``fn()`` replayed from a CUDA graph: the GPU's time alone, with
    the host's launch overhead (Python, dispatch) taken out. None where capture fails."""
    import triton.testing

    try:
        return float(triton.testing.do_bench_cudagraph(fn, rep=rep_ms, return_mode="median"))
    except Exception as e:  # noqa: BLE001 - report, do not abort the run
        print(f"graph capture failed: {type(e).__name__}: {e}")
        return None


def rotating(inputs):
    """Cycle through several input sets so that repeated calls do not time the L2 cache."""
    it = itertools.cycle(inputs)
    return lambda: next(it)


def copy_bandwidth(n_bytes: int = 2 * 2**30) -> float:
    """Device-to-device copy in GB/s, counting bytes read plus bytes written."""
    n = n_bytes // 4
    src = torch.randn(n, device="cuda")
    dst = torch.empty_like(src)
    ms = bench(lambda: dst.copy_(src))
    return 2 * n * 4 / ms / 1e6


def l2_cache_bytes() -> int:
    """The current card's L2 size (50 MB on the H100): a working set below it is L2-assisted."""
    p = torch.cuda.get_device_properties(torch.cuda.current_device())
    return int(getattr(p, "L2_cache_size", 50 * 2**20))


def peak_extra_bytes(fn) -> int:
    """Peak allocated bytes during ``fn()`` above what was allocated before it."""
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() - base


def table(rows: list[dict], cols: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    widths = [max(len(c), *(len(fmt(r.get(c, ""))) for r in rows)) for c in cols]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(fmt(r.get(c, "")).rjust(w) for c, w in zip(cols, widths)) for r in rows]
    return "\n".join(lines)


def dump(path: str, payload) -> None:
    """JSON to ``path``, replaced in one step: a run killed mid-write leaves the previous file."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(payload, fh, indent=1, default=str)
    os.replace(tmp, path)
