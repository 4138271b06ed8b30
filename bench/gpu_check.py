"""The one GPU script: builds, checks correctness on fresh random data, times every variant.

    python bench/gpu_check.py [--quick] [--sanitize] [--only confidence,sweep,resample,network]

Every op's benchmark module (``bench/bench_<op>.py``) is one *section* here. A section module
provides

* ``gpu_section(ctx) -> dict``: correctness on fresh random data, then the timings; it prints
  each row as it lands (a run cut short still reports) and returns what goes into the JSON;
* ``summary(result) -> str``: the short table printed at the end;
* optionally ``SANITIZE_SNIPPET``: a small Python program run under
  ``compute-sanitizer --tool memcheck`` (forward and backward on awkward shapes).

``ctx`` carries ``copy_gbs`` (the copy bandwidth measured in this run), ``out_dir`` and
``quick``. Sections run one after another, each in its own ``try`` so that one failing section
does not lose the others; the JSON under $OUT is rewritten after every section.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import os
import subprocess
import sys
import time
import traceback
from types import SimpleNamespace

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


import torch  # noqa: E402

from bench import harness  # noqa: E402

SECTIONS = ("confidence", "sweep", "sweep_conv", "resample", "network")


def _module(name: str):
    try:
        return importlib.import_module(f"bench.bench_{name}")
    except ModuleNotFoundError as e:
        if e.name == f"bench.bench_{name}":
            return None
        raise


def sanitize(out_dir: str, name: str, snippet: str) -> dict:
    """compute-sanitizer memcheck over one section's snippet."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, TRITON_PRINT_AUTOTUNING="0", PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t = time.time()
    p = subprocess.run(["compute-sanitizer", "--tool", "memcheck", sys.executable, "-c", snippet],
                       capture_output=True, text=True, env=env)
    log = p.stdout + p.stderr
    with open(os.path.join(out_dir, f"sanitize_{name}.log"), "w") as fh:
        fh.write(log)
    summary = [ln for ln in log.splitlines() if "ERROR SUMMARY" in ln]
    return {"returncode": p.returncode, "summary": summary[-1] if summary else "no summary",
            "seconds": round(time.time() - t, 1)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="the target sizes only")
    ap.add_argument("--sanitize", action="store_true", help="also run compute-sanitizer memcheck")
    ap.add_argument("--only", default=",".join(SECTIONS), help="comma-separated sections to run")
    args = ap.parse_args()
    out_dir = os.environ.get("OUT", "out")
    os.makedirs(out_dir, exist_ok=True)
    env = harness.environment()
    env["date"] = datetime.date.today().isoformat()
    print(env, flush=True)
    results = {"env": env}
    json_path = os.path.join(out_dir, "gpu_check.json")

    bw = harness.copy_bandwidth()
    results["copy_GBs"] = bw
    print(f"copy bandwidth: {bw:.0f} GB/s", flush=True)

    x = torch.randn(64, device="cuda", requires_grad=True)
    results["launch_floor_ms"] = {
        "add_": harness.bench(lambda: x.detach().add_(1)),
        "autograd.grad(x*2)": harness.bench(lambda: torch.autograd.grad((x * 2).sum(), x)),
    }
    print("launch floor (do_bench of tiny work)", results["launch_floor_ms"], flush=True)
    ctx = SimpleNamespace(copy_gbs=bw, out_dir=out_dir, quick=args.quick)

    names = [n.strip() for n in args.only.split(",") if n.strip()]
    modules = {}
    for name in names:
        if name not in SECTIONS:
            raise SystemExit(f"--only: unknown section {name!r} (expected some of {SECTIONS})")
        mod = _module(name)
        if mod is None:
            print(f"[{name}] no bench/bench_{name}.py: skipped", flush=True)
            continue
        modules[name] = mod

    if args.sanitize:
        results["sanitize"] = {}
        for name, mod in modules.items():
            snippet = getattr(mod, "SANITIZE_SNIPPET", None)
            if snippet:
                results["sanitize"][name] = r = sanitize(out_dir, name, snippet)
                print(f"[{name}] sanitize", r, flush=True)
        harness.dump(json_path, results)

    for name, mod in modules.items():
        print(f"\n===== [{name}] =====", flush=True)
        t = time.time()
        try:
            results[name] = mod.gpu_section(ctx)
        except Exception:  # noqa: BLE001 - one broken section must not lose the others
            tb = traceback.format_exc()
            print(tb, flush=True)
            results[name] = {"error": tb}
        results[name + "_seconds"] = round(time.time() - t, 1)
        harness.dump(json_path, results)
        torch.cuda.empty_cache()

    print()
    print(f"{env.get('card')}  torch {env['torch']}  triton {env['triton']}  copy {bw:.0f} GB/s")
    print("launch floor:", {k: round(v, 4) for k, v in results["launch_floor_ms"].items()})
    for name, r in results.get("sanitize", {}).items():
        print(f"memcheck [{name}]:", r["summary"])
    for name, mod in modules.items():
        print(f"\n----- [{name}] ({results.get(name + '_seconds')} s) -----")
        r = results.get(name, {})
        if "error" in r:
            print("FAILED:", r["error"].strip().splitlines()[-1])
            continue
        try:
            print(mod.summary(r))
        except Exception:  # noqa: BLE001
            print(traceback.format_exc())


if __name__ == "__main__":
    main()
