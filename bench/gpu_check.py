"""The one GPU script: builds, checks correctness on fresh random data, times every variant.

    python bench/gpu_check.py [--quick] [--sanitize] [--first-only] [--only confidence,sweep,...]

Every op's benchmark module (``bench/bench_<op>.py``) is one *section* here. A section module
provides

* ``first_check(ctx) -> dict``: its kernels against the reference on fresh random data;
* ``first_timing(ctx) -> dict``: one timing row (the op at its target size, beside what it is
  measured against);
* ``gpu_section(ctx) -> dict``: everything else (adversarial inputs, every tile, the full tables,
  profiles), leaving out the parts named in ``ctx.done`` (what the first phases returned);
* ``summary(result) -> str``: the short table printed at the end;
* optionally ``SANITIZE_SNIPPET``: a small Python program run under
  ``compute-sanitizer --tool memcheck`` (forward and backward on awkward shapes).

So that a short lease still returns the most important result, the phases run across all
sections in this order: every section's correctness, then every section's timing row, then
compute-sanitizer on the awkward shapes (``--sanitize``), then the full sections
(``--first-only`` stops before them). Every part runs in its own ``try`` (one failing part does
not lose the others), sections print each row as it lands, and the JSON under $OUT is rewritten
after every part; a digest of the first phases is printed before the full sections start.

``ctx`` carries ``copy_gbs`` (the copy bandwidth measured in this run), ``out_dir``, ``quick``
and ``done``.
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


def section_module(name: str):
    """bench/bench_<name>.py, or None where there is none."""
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


FIRST_PHASES = ("first_check", "first_timing")


def _part(results: dict, name: str, phase: str, fn) -> None:
    """One section's phase into ``results[name]``; a failure is recorded, not raised."""
    t = time.time()
    print(f"\n===== [{name}] {phase} =====", flush=True)
    try:
        results[name].update(fn())
    except Exception:  # noqa: BLE001 - one broken part must not lose the others
        tb = traceback.format_exc()
        print(tb, flush=True)
        results[name].setdefault("phase_errors", {})[phase] = tb
    results[name].setdefault("phase_seconds", {})[phase] = round(time.time() - t, 1)
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def digest(results: dict, names) -> str:
    """The first phases in a few lines: per section, how many correctness rows passed, and its
    timing row's milliseconds, % of copy and speed-ups."""
    keep = ("B", "C", "D", "dtype", "contender", "ops", "mode")
    lines = []
    for name in names:
        r = results.get(name, {})
        checks = [row for key in ("projection", "correctness") if isinstance(r.get(key), list) for row in r[key]]
        ok = sum(bool(row.get("ok")) for row in checks)
        lines.append(f"[{name}] correctness " + (f"{ok}/{len(checks)} ok" if checks else "not measured")
                     + (" FAILED" if ok < len(checks) else "")
                     + (f"; errors in {sorted(r['phase_errors'])}" if r.get("phase_errors") else ""))
        for key in ("first_rows", "first_train"):
            for row in r.get(key) or []:
                if isinstance(row, dict):
                    shown = {k: v for k, v in row.items() if k in keep or k.endswith(("_ms", "_pct_copy", "error"))
                             or "_x_" in k}
                    lines.append("   " + str({k: round(v, 4) if isinstance(v, float) else v for k, v in shown.items()}))
    return "\n".join(lines)


def run_phases(modules: dict, ctx, results: dict, save, sanitize_fn=None, first_only: bool = False) -> None:
    """The phases in their order (module docstring): every section's ``first_check``, every
    section's ``first_timing``, then ``sanitize_fn(name, snippet)`` per section with a
    SANITIZE_SNIPPET (when given), then every ``gpu_section`` unless ``first_only``; ``save()``
    after every part."""
    t0 = time.time()
    for name in modules:
        results.setdefault(name, {})
    for phase in FIRST_PHASES:
        for name, mod in modules.items():
            _part(results, name, phase, lambda: getattr(mod, phase)(ctx))
            save()
    print(f"\n----- first phases done ({time.time() - t0:.0f} s) -----\n" + digest(results, modules), flush=True)
    if sanitize_fn is not None:
        results.setdefault("sanitize", {})
        for name, mod in modules.items():
            snippet = getattr(mod, "SANITIZE_SNIPPET", None)
            if snippet:
                try:
                    r = sanitize_fn(name, snippet)
                except Exception as e:  # noqa: BLE001 - no compute-sanitizer on the machine, say
                    r = {"summary": f"not run: {type(e).__name__}: {e}"}
                results["sanitize"][name] = r
                print(f"[{name}] sanitize", r, flush=True)
                save()
        print(f"----- sanitize done ({time.time() - t0:.0f} s) -----", flush=True)
    if first_only:
        return
    for name, mod in modules.items():
        ctx.done = set(results[name])
        _part(results, name, "full", lambda: mod.gpu_section(ctx))
        save()


def run_section(mod, ctx) -> dict:
    """One section alone in the GPU check's order (``first_check``, ``first_timing``,
    ``gpu_section``): what the sections' CPU dry runs exercise."""
    results: dict = {}
    run_phases({mod.__name__: mod}, ctx, results, lambda: None)
    return results[mod.__name__]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="the target sizes only")
    ap.add_argument("--sanitize", action="store_true", help="also run compute-sanitizer memcheck")
    ap.add_argument("--first-only", action="store_true", help="correctness, one timing row per op (and --sanitize)"
                    " only")
    ap.add_argument("--only", default=",".join(SECTIONS), help="comma-separated sections to run")
    args = ap.parse_args()
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    for name in names:
        if name not in SECTIONS:
            raise SystemExit(f"--only: unknown section {name!r} (expected some of {SECTIONS})")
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
    ctx = SimpleNamespace(copy_gbs=bw, out_dir=out_dir, quick=args.quick, done=set())

    modules = {}
    for name in names:
        mod = section_module(name)
        if mod is None:
            print(f"[{name}] no bench/bench_{name}.py: skipped", flush=True)
            continue
        modules[name] = mod

    run_phases(modules, ctx, results, lambda: harness.dump(json_path, results),
               (lambda name, snippet: sanitize(out_dir, name, snippet)) if args.sanitize else None, args.first_only)

    print()
    print(f"{env.get('card')}  torch {env['torch']}  triton {env['triton']}  copy {bw:.0f} GB/s")
    print("launch floor:", {k: round(v, 4) for k, v in results["launch_floor_ms"].items()})
    for name, r in results.get("sanitize", {}).items():
        print(f"memcheck [{name}]:", r.get("summary"))
    if args.first_only:
        print(digest(results, modules))
        return
    for name, mod in modules.items():
        r = results.get(name, {})
        print(f"\n----- [{name}] ({r.get('phase_seconds')} s) -----")
        for phase, tb in r.get("phase_errors", {}).items():
            print(f"FAILED ({phase}):", tb.strip().splitlines()[-1])
        try:
            print(mod.summary(r))
        except Exception:  # noqa: BLE001
            print(traceback.format_exc())


if __name__ == "__main__":
    main()
