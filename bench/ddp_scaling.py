"""Multi-GPU training on one host (issue 28): the paper's training step under torchrun — NCCL
equivalence with one process, throughput, where a step's time goes — one command per GPU count.

    torchrun --standalone --nproc-per-node N bench/ddp_scaling.py [--steps 20] [--skip-equivalence]
    python bench/ddp_scaling.py --table $OUT/ddp_scaling_w*.json        # efficiency against 1 GPU
    torchrun --standalone --nproc-per-node 2 bench/ddp_scaling.py --cpu-dry-run   # gloo, tiny, no GPU

Each rank trains with the trainer's own pieces (:class:`fastsweep.train.loop.Run`: SyncBatchNorm
and DDP on CUDA, this rank's share of fresh synthetic scenes rendered on its GPU, the loss
weighted by the global valid-pixel count, :func:`fastsweep.train.step.train_step`):

1. Equivalence (N >= 2): a few SGD steps of a small network over N ranks against one process
   on the combined batch (rank 0, plain BatchNorm, no DDP) and the same process in float64
   (``ops="reference"``): the per-step global losses by the tolerance rule
   (:func:`fastsweep.testing.tolerance_report`), the weight updates by the rule's RMS form (a
   network propagates rounding chaotically element by element: the distributed run's RMS error
   against float64 at most twice the one-process run's, plus 16 float32 units of the largest
   update), float32 and bfloat16 autocast.
2. Throughput: the paper's network (C = 16, D = 96, 640×160, the normal head, L_conf +
   L_normal) at B = 4 per GPU, float32 and bfloat16: steps/s and scenes/s (the slowest rank's
   wall time per step over the timed steps, renderer included), peak memory per rank.
3. Rendering alone (the same scenes, no training) against the step: whether the renderer keeps
   up at this many ranks (``render_share``: its part of a step's wall time).
4. A profile of one step: device milliseconds in the renderer, the sweep (+ transfer
   convolution), the soft-argmax, the resampling, convolutions + BatchNorm + activations (the 3D
   hourglass, most of it; also the 2D features and the normal head), the optimiser, the rest, and
   the NCCL all-reduce (overlapped with the backward: device time, not wall time).

Rank 0 prints every row as it lands and rewrites ``$OUT/ddp_scaling_w<N>.json`` after every
part; ``--table`` reads those of several runs (1, 2, 4, 8 GPUs) and prints the scaling with
the efficiency against perfect scaling from the one-GPU run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import glob
import json
import os
import sys
import tempfile
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

#: the paper's training step (issue 28): C = 16, D = 96, 640×160, the default rig at full size
PAPER = dict(base_channels=16, num_indices=96, size=(160, 640), image_scale=1.0, loss="conf+normal")
PER_GPU = 4
#: the equivalence check's network: small enough that one GPU runs the combined batch in float64
EQUIV = dict(base_channels=4, num_indices=32, size=(64, 256), image_scale=0.25, loss="conf+normal")
EQUIV_PER_RANK, EQUIV_STEPS = 2, 3
#: the CPU dry run's sizes (gloo): the code paths, not the numbers
TINY = dict(base_channels=2, num_indices=32, size=(32, 64), image_scale=0.05, loss="conf+normal")


def _print(dist, *a):
    if dist.rank == 0:
        print(*a, flush=True)


def _round(row: dict) -> dict:
    return {k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in row.items()}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _config(out: str, sizes: dict, per_rank: int, world: int, amp: str, ops: str = "fused", steps: int = 1):
    from fastsweep.train import TrainConfig

    return TrainConfig(out=out, steps=steps, batch_size=per_rank * world, amp=amp, ops=ops, val_scenes=0,
                       val_every=0, ckpt_every=0, progress=False, **sizes)


def _run(cfg, dist, device, freeze_bn: bool):
    from fastsweep.train.loop import Run

    run = Run(cfg, None, dist, device)
    if freeze_bn:
        # gloo on the CPU: no SyncBatchNorm, so each rank's batch statistics would differ from
        # the combined batch's; frozen statistics leave the rest to compare (tests/test_train.py)
        for m in run.net.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()
    return run


def _flat(net) -> torch.Tensor:
    return torch.cat([p.detach().double().flatten() for p in net.parameters()])


def _train(run, steps: int, dist, dtype=None) -> tuple[list, torch.Tensor]:
    """``steps`` optimiser steps from the run's weights: (global loss per step, weight update)."""
    from fastsweep.train.step import train_step

    w0 = _flat(run.net)
    losses = []
    for s in range(steps):
        batch = run.source.batch(s, run.per_rank)
        if dtype is not None:
            batch = {k: (v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() and k == "images" else v)
                     for k, v in batch.items()}
        losses.append(float(train_step(run.model, run.optimizer, batch, run.cfg, dist)["loss"]))
    return losses, _flat(run.net) - w0


def rms_rule(a: torch.Tensor, r: torch.Tensor, r64: torch.Tensor) -> dict:
    """The tolerance rule's RMS form: ``rms(a − r64) <= 2·rms(r − r64) + 16·2⁻²³·max|r64|``."""
    err = float((a.double() - r64).square().mean().sqrt())
    ref = float((r.double() - r64).square().mean().sqrt())
    bound = 2 * ref + 16 * 2.0**-23 * float(r64.abs().max())
    return {"rms_err": err, "ref_rms_err": ref, "bound": bound, "ok": err <= bound}


def equivalence(dist, device, amp: str, sizes: dict, per_rank: int, steps: int, freeze_bn: bool) -> dict:
    """N ranks against one process on the combined batch (rank 0), and against float64."""
    from fastsweep import testing
    from fastsweep.train import Dist

    row = {"check": "equivalence", "amp": amp, "world": dist.world, "per_rank": per_rank, "steps": steps}
    with tempfile.TemporaryDirectory() as tmp:
        ddp_losses, ddp_dw = _train(_run(_config(os.path.join(tmp, "ddp"), sizes, per_rank, dist.world, amp),
                                         dist, device, freeze_bn), steps, dist)
        if dist.rank == 0:
            one = Dist()
            single = _run(_config(os.path.join(tmp, "one"), sizes, per_rank * dist.world, 1, amp), one, device,
                          freeze_bn)
            one_losses, one_dw = _train(single, steps, one)
            del single
            ref = _run(_config(os.path.join(tmp, "ref64"), sizes, per_rank * dist.world, 1, "none", "reference"), one,
                       device, freeze_bn)
            ref.net.double()
            ref64_losses, ref64_dw = _train(ref, steps, one, torch.float64)
            del ref
            rep = testing.tolerance_report(torch.tensor(ddp_losses), torch.tensor(one_losses),
                                           torch.tensor(ref64_losses, dtype=torch.float64))
            rule = rms_rule(ddp_dw, one_dw, ref64_dw)
            row.update(losses_ddp=ddp_losses, losses_one=one_losses, losses_ref64=ref64_losses,
                       loss_worst_ratio=rep["worst_ratio"], loss_ok=bool(rep["ok"] and rep["nan_ok"]),
                       update_rms_err=rule["rms_err"], update_ref_rms_err=rule["ref_rms_err"],
                       update_bound=rule["bound"], update_ok=rule["ok"],
                       update_max_abs_diff=float((ddp_dw - one_dw).abs().max()),
                       update_rms=float(ref64_dw.square().mean().sqrt()))
            row["ok"] = row["loss_ok"] and row["update_ok"]
    if dist.active:
        torch.distributed.barrier()
    return row


@contextlib.contextmanager
def _scope(name: str):
    with torch.profiler.record_function(name):
        yield


def throughput(dist, device, amp: str, sizes: dict, per_rank: int, warmup: int, steps: int, out_dir: str,
               profile: bool = True) -> dict:
    """Steps/s and scenes/s over ``steps`` timed steps (after ``warmup``), rendering alone, and a
    profile of one step."""
    from fastsweep.train.step import train_step

    row = {"check": "throughput", "amp": amp, "world": dist.world, "per_rank": per_rank,
           "config": {k: list(v) if isinstance(v, tuple) else v for k, v in sizes.items()}}
    with tempfile.TemporaryDirectory() as tmp:
        run = _run(_config(tmp, sizes, per_rank, dist.world, amp), dist, device, freeze_bn=device.type != "cuda")

        def step(s):
            with _scope("bench.renderer"):
                batch = run.source.batch(s, per_rank)
            return train_step(run.model, run.optimizer, batch, run.cfg, dist)

        t = time.perf_counter()
        for s in range(warmup):  # Triton compiles, the tile tuner, cuDNN autotuning
            step(s)
        _sync(device)
        row["warmup_s"] = time.perf_counter() - t
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        if dist.active:
            torch.distributed.barrier()
        t = time.perf_counter()
        for s in range(warmup, warmup + steps):
            step(s)
        _sync(device)
        wall = (time.perf_counter() - t) / steps
        row["step_s"] = _slowest(dist, wall, device)
        row["steps_per_s"] = 1.0 / row["step_s"]
        row["scenes_per_s"] = row["steps_per_s"] * per_rank * dist.world
        if device.type == "cuda":
            row["peak_GB"] = _slowest(dist, torch.cuda.max_memory_allocated(device) / 1e9, device)
        # the renderer alone on the next scenes: does it keep up with the step at this many ranks?
        t = time.perf_counter()
        for s in range(warmup + steps, warmup + 2 * steps):
            run.source.batch(s, per_rank)
        _sync(device)
        row["render_s"] = _slowest(dist, (time.perf_counter() - t) / steps, device)
        row["render_share"] = row["render_s"] / row["step_s"]
        _print(dist, "row", _round({k: v for k, v in row.items() if k != "config"}))
        if profile:
            row["profile_ms"] = profile_step(lambda: step(warmup + 2 * steps), device,
                                             os.path.join(out_dir, f"profile_ddp_w{dist.world}_{amp}_rank{dist.rank}.txt"))
            _print(dist, "   profile ms (rank 0):", _round(row["profile_ms"]))
        del run
    return row


def _slowest(dist, x: float, device) -> float:
    """The largest value over the ranks (a step takes as long as its slowest rank)."""
    if not dist.active:
        return x
    t = torch.tensor([x], dtype=torch.float64, device=device)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return float(t)


def profile_step(step, device, out_path: str) -> dict:
    """One step profiled: bench_network's breakdown of the device time (ms), with the renderer's
    kernels and NCCL's all-reduce kernels counted apart (CPU time where there is no device)."""
    from torch.profiler import ProfilerActivity, profile

    from bench.bench_network import breakdown

    cuda = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    _sync(device)
    with profile(activities=activities) as prof:
        step()
        _sync(device)
    events = prof.events()

    def in_renderer(ev):
        while ev is not None:
            if ev.name == "bench.renderer":
                return True
            ev = ev.cpu_parent
        return False

    def own(ev):
        # what an event accounts for: its device kernels (its own CPU time without a device)
        if not cuda:
            return ev.self_cpu_time_total
        return sum(k.duration for k in ev.kernels)

    def is_allreduce(ev):
        names = [ev.name] + [k.name for k in getattr(ev, "kernels", [])]
        return any("nccl" in n.lower() or "allreduce" in n.lower().replace("_", "") for n in names)

    apart = {"renderer": 0.0, "all_reduce": 0.0}
    for ev in events:
        if is_allreduce(ev):
            apart["all_reduce"] += own(ev) / 1e3
        elif in_renderer(ev):
            apart["renderer"] += own(ev) / 1e3
    b = breakdown(events, time_of=lambda ev: 0 if is_allreduce(ev) or in_renderer(ev) else own(ev))
    b.update(apart)
    b["sweep+transfer"] = b.pop("sweep", 0.0) + b.pop("transfer_conv", 0.0)
    b["conv+bn+act (hourglass, features, head)"] = b.pop("convolutions", 0.0) + b.pop("batchnorm+act", 0.0)
    b["total"] = sum(v for k, v in b.items() if k != "total")
    with open(out_path, "w") as fh:
        sort = "device_time_total" if cuda else "self_cpu_time_total"
        fh.write(prof.key_averages().table(sort_by=sort, row_limit=40))
    return b


def table(paths) -> str:
    """The scaling table of several runs' JSON: steps/s, scenes/s, efficiency against perfect
    scaling from the one-GPU run of the same amp, render share, all-reduce ms, equivalence."""
    runs = [json.load(open(p)) for p in paths]
    rows = [r for run in runs for r in run.get("rows", []) if r.get("check") == "throughput" and "step_s" in r]
    base = {r["amp"]: r["scenes_per_s"] for r in rows if r["world"] == 1}
    lines = ["| GPUs | amp | steps/s | scenes/s | efficiency | render share | all-reduce ms | step ms |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in sorted(rows, key=lambda r: (r["amp"], r["world"])):
        eff = r["scenes_per_s"] / (r["world"] * base[r["amp"]]) if r["amp"] in base else None
        lines.append(f"| {r['world']} | {r['amp']} | {r['steps_per_s']:.3f} | {r['scenes_per_s']:.2f} | "
                     f"{'' if eff is None else f'{100 * eff:.0f} %'} | {r['render_share']:.2f} | "
                     f"{r.get('profile_ms', {}).get('all_reduce', float('nan')):.1f} | {1e3 * r['step_s']:.0f} |")
    eq = [r for run in runs for r in run.get("rows", []) if r.get("check") == "equivalence"]
    for r in eq:
        lines.append(f"equivalence, {r['world']} ranks vs 1 on the combined batch, {r['amp']}: "
                     f"{'ok' if r.get('ok') else 'FAILED'} (losses worst err/bound {r.get('loss_worst_ratio')}, "
                     f"updates RMS err {r.get('update_rms_err')} vs one process {r.get('update_ref_rms_err')})")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20, help="timed steps (default 20)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps first (default 3)")
    ap.add_argument("--amp", default="none,bf16", help="comma-separated: none, bf16 (default both)")
    ap.add_argument("--skip-equivalence", action="store_true")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--cpu-dry-run", action="store_true", help="gloo on the CPU at tiny sizes: the code paths")
    ap.add_argument("--table", nargs="+", metavar="JSON", help="print the scaling table of these runs and stop")
    args = ap.parse_args(argv)
    if args.table:
        missing = [p for p in args.table if not os.path.isfile(p)]
        if missing:
            raise SystemExit(f"--table: {missing[0]}: no such file")
        print(table(args.table))
        return 0
    if args.steps < 1 or args.warmup < 0:
        raise SystemExit(f"--steps: expected >= 1 (and --warmup >= 0), got {args.steps} ({args.warmup})")
    amps = [a.strip() for a in args.amp.split(",") if a.strip()]
    if not amps or any(a not in ("none", "bf16") for a in amps):
        raise SystemExit(f"--amp: expected some of none, bf16, got {args.amp!r}")
    if not args.cpu_dry_run and not torch.cuda.is_available():
        raise SystemExit("ddp_scaling: no CUDA device (use --cpu-dry-run for the code paths on the CPU)")

    from bench import harness
    from fastsweep.train.distributed import setup_distributed, training_device

    kind = "cpu" if args.cpu_dry_run else "cuda"
    if args.cpu_dry_run:
        torch.set_num_threads(1)
        amps = [a for a in amps if a == "none"] or ["none"]  # the CPU's autocast is not what is measured
    dist = setup_distributed(kind)
    device = training_device(kind, dist)
    sizes, per_gpu = (TINY, 1) if args.cpu_dry_run else (PAPER, PER_GPU)
    eq_sizes = TINY if args.cpu_dry_run else EQUIV
    out_dir = os.environ.get("OUT", "out")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"ddp_scaling_w{dist.world}.json")
    results = {"env": {**harness.environment(), "world": dist.world, "backend": "gloo" if kind == "cpu" else "nccl",
                       "date": time.strftime("%Y-%m-%d")}, "rows": []}
    _print(dist, results["env"])

    def save():
        if dist.rank == 0:
            harness.dump(path, results)

    parts = []
    if dist.world > 1 and not args.skip_equivalence:
        parts += [("equivalence", a, lambda a=a: equivalence(dist, device, a, eq_sizes, 1 if args.cpu_dry_run
                                                              else EQUIV_PER_RANK, 2 if args.cpu_dry_run
                                                              else EQUIV_STEPS, freeze_bn=kind == "cpu"))
                  for a in amps]
    parts += [("throughput", a, lambda a=a: throughput(dist, device, a, sizes, per_gpu, args.warmup, args.steps,
                                                       out_dir, profile=not args.no_profile)) for a in amps]
    failed = False
    for name, amp, fn in parts:
        try:
            row = fn()
        except Exception as e:  # noqa: BLE001 - an OOM in one part is a row, not the end
            traceback.print_exc()
            row = {"check": name, "amp": amp, "world": dist.world, "error": f"{type(e).__name__}: {e}"[:500]}
            failed = True
        if name == "equivalence":
            _print(dist, "row", _round({k: v for k, v in row.items() if not k.startswith("losses")}))
            failed = failed or (dist.rank == 0 and not row.get("ok"))
        results["rows"].append(row)
        save()
        if kind == "cuda":
            torch.cuda.empty_cache()
    _print(dist, table([path]) if dist.rank == 0 else "")
    if dist.active:
        torch.distributed.barrier()
        if dist.initialised_here:
            torch.distributed.destroy_process_group()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
