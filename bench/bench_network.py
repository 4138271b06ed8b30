"""Benchmark of :class:`fastsweep.nn.OmniMVSNet` on CUDA: what the fused ops buy in a training
step, and the deployment latency (bench/gpu_check.py section ``network``).

The network is OmniMVS's layout (issue 18): the sweep at the output's full 640×160 on D/2 = 48
spheres, then the 3×3 stride-2 transfer convolution (``transfer=True``, the default; its
full-resolution volume is B·K·C·48·160·640 = 1.26 G elements at B = 4, C = 16: 5 GB in float32,
kept for the backward), a five-level hourglass, the normal head on all five levels (one resample
launch). ``transfer=False`` rows sweep straight at 320×80 (a quarter of the samples, no
full-resolution volume): what the transfer costs, and what a fused ``sweep_conv`` could save.

1. Correctness: a small network (C = 4, D = 32, 64×256 output) with the fused ops (Triton) against
   the same weights through ``fastsweep.reference``, float32 and bfloat16 autocast, against the
   float64 reference network: every output and the parameter gradients.
2. One training step at the paper's recipe — forward, ``L_conf + λ_n·L_normal``, backward, SGD
   (lr 0.003) — at C = 16, batch 4, 640×160, D = 96 on the default rig (4 × 800×768 fisheyes;
   random images and targets, it is a timing): ``ops="fused"`` vs ``ops="reference"``, float32
   and bfloat16 autocast, eager and ``torch.compile`` (and ``checkpoint=True`` once), the fused
   bfloat16 step also with ``transfer=False``. GPU time (the whole step, SGD update included,
   replayed from a CUDA graph), wall time (back-to-back steps), peak memory, and a profile of one
   step split by kernel into the three ops, the transfer convolution, the other convolutions,
   BatchNorm + activations, the optimiser and the rest.
3. Deployment latency: batch 1, ``normals=False``, ``eval()``, C = 4/8/16 (and C = 16 with
   ``transfer=False``); eager, CUDA graph, ``torch.compile``, compile + CUDA graph; float32 and
   bfloat16 autocast; ms per frame (each call synchronised: what one frame waits) and frames per
   second.

Every configuration runs in its own ``try`` (an OOM or a compile failure is a row, not the end),
rows print as they land, and the optional ones (most ``torch.compile`` runs) are skipped once the
time budget (``BUDGET_S``, less with ``ctx.quick``) would be exceeded. cuDNN autotuning
(``cudnn.benchmark``) is on, as in a fixed-size training loop; float32 convolutions use TF32
(PyTorch's default for cuDNN).
"""

from __future__ import annotations

import gc
import math
import os
import statistics
import time
import traceback
from collections import defaultdict

import torch

import fastsweep as fs
from bench import harness
from fastsweep.nn import OmniMVSNet, OmniMVSOutput
from fastsweep.synthetic import default_rig
from fastsweep.testing import tolerance_report

BUDGET_S = 240.0
QUICK_BUDGET_S = 150.0
TRAIN = {"base_channels": 16, "num_indices": 96, "size": (160, 640)}
BATCH = 4
LR = 0.003
LAMBDA_N = 1.0
DEPLOY_CHANNELS = (16, 4, 8)
DTYPES = {"float32": None, "bfloat16": torch.bfloat16}
OPS_CATEGORIES = ("sweep", "softargmax_confidence", "resample")
SCOPE_CATEGORIES = OPS_CATEGORIES + ("transfer_conv",)  # OmniMVSNet's record_function scopes
CHECK = {"base_channels": 4, "num_indices": 32, "size": (64, 256)}  # the correctness network
CHECK_RIG_SCALE = 0.25
RIG_SCALE = 1.0  # the default rig: 4 × 800×768
DEVICE = "cuda"  # the module constants above let a CPU smoke run shrink everything


# ---- small helpers -------------------------------------------------------------------------


def _fmt(row: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}


def _cleanup():
    torch._dynamo.reset()
    gc.collect()
    torch.cuda.synchronize()
    torch.cuda.empty_cache()


def _autocast(dtype_name: str):
    dt = DTYPES[dtype_name]
    return torch.autocast(DEVICE, dtype=dt) if dt is not None else torch.autocast(DEVICE, enabled=False)


def _error(e: BaseException) -> str:
    kind = "OOM" if isinstance(e, torch.cuda.OutOfMemoryError) else type(e).__name__
    return f"{kind}: {str(e).strip().splitlines()[0][:300] if str(e).strip() else ''}"


def _timed_calls(fn, n: int, sync_each: bool):
    """(wall ms per call, median CUDA-event ms per call) over n calls after warm-up elsewhere.
    ``sync_each``: wait for each call (latency); else back-to-back (throughput)."""
    starts = [torch.cuda.Event(enable_timing=True) for _ in range(n)]
    ends = [torch.cuda.Event(enable_timing=True) for _ in range(n)]
    walls = []
    torch.cuda.synchronize()
    t_all = time.perf_counter()
    for s, e in zip(starts, ends):
        t = time.perf_counter()
        s.record()
        fn()
        e.record()
        if sync_each:
            torch.cuda.synchronize()
            walls.append((time.perf_counter() - t) * 1e3)
    torch.cuda.synchronize()
    wall = statistics.median(walls) if sync_each else (time.perf_counter() - t_all) * 1e3 / n
    return wall, statistics.median(s.elapsed_time(e) for s, e in zip(starts, ends))


def _graph_replay(fn, n: int = 3):
    """Capture ``fn`` once into a CUDA graph (warmed on a side stream, PyTorch's recipe) and
    replay it n times: (median GPU ms, median wall ms per replay incl. sync, error or None)."""
    g = None
    try:
        torch.cuda.synchronize()
        torch.cuda.empty_cache()  # the eager runs' cached blocks would sit beside the graph's pool
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            fn()
        torch.cuda.current_stream().wait_stream(side)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            fn()
        torch.cuda.synchronize()
        gpu, wall = [], []
        for _ in range(n):
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            t = time.perf_counter()
            s.record()
            g.replay()
            e.record()
            torch.cuda.synchronize()
            wall.append((time.perf_counter() - t) * 1e3)
            gpu.append(s.elapsed_time(e))
        return statistics.median(gpu), statistics.median(wall), None
    except Exception as e:  # noqa: BLE001 - a failed capture is reported, not fatal
        return None, None, _error(e)
    finally:
        del g
        gc.collect()
        torch.cuda.synchronize()
        torch.cuda.empty_cache()


# ---- where a step's time goes ---------------------------------------------------------------

_SCOPES = {f"fastsweep.{name}": name for name in SCOPE_CATEGORIES}  # record_function labels in OmniMVSNet
_OP_PREFIXES = {f"fastsweep::{name}": name for name in OPS_CATEGORIES}  # the registered ops (+ _backward)


def _op_of_name(name: str):
    if name in _SCOPES:
        return _SCOPES[name]
    for prefix, cat in _OP_PREFIXES.items():
        if name.startswith(prefix):
            return cat
    return None


def _ancestors(ev):
    while ev is not None:
        yield ev
        ev = ev.cpu_parent


def breakdown(events, time_of=None) -> dict:
    """Split a profile's device time into the three ops, the transfer convolution, the other
    convolutions, optimizer, BatchNorm and activations (ELU/ReLU, forward and backward), and the
    rest.

    A kernel belongs to an op when it was launched inside the op's ``record_function`` scope
    (OmniMVSNet names its three calls) or a registered ``fastsweep::`` op (compiled graphs, the
    backward ops), or inside the backward node of a forward op launched in that scope (autograd's
    sequence numbers: the reference ops' plain-autograd backward). Convolutions: any ancestor op
    whose name says convolution (forward, backward, cuDNN's layout transforms under them).
    ``time_of(event)``: microseconds an event accounts for (default: its kernels' device time).

    Returns ``{category: ms}`` plus ``total``.
    """
    if time_of is None:
        def time_of(ev):
            return sum(k.duration for k in ev.kernels)
    # the sequence numbers autograd gave the forward ops inside each op's scope: a contiguous range
    # (numbers are handed out in order), which also covers nodes made without an event of their own
    # (CopySlices of the reference's in-place accumulations)
    seq_ranges = defaultdict(lambda: [math.inf, -math.inf])
    for ev in events:
        if ev.sequence_nr is not None and ev.sequence_nr >= 0:
            for a in _ancestors(ev):
                if a.name in _SCOPES:
                    r = seq_ranges[_SCOPES[a.name]]
                    r[0], r[1] = min(r[0], ev.sequence_nr), max(r[1], ev.sequence_nr)
                    break

    def op_of_seq(seq):
        for cat, (lo, hi) in seq_ranges.items():
            if seq is not None and lo <= seq <= hi:
                return cat
        return None

    totals = defaultdict(float)
    for ev in events:
        t = time_of(ev)
        if not t:
            continue
        cat = None
        chain = list(_ancestors(ev))
        for a in chain:
            cat = _op_of_name(a.name)
            if cat:
                break
            if a.name.startswith("autograd::engine::evaluate_function"):
                cat = op_of_seq(a.sequence_nr)
                if cat:
                    break
        if cat is None:
            names = [a.name.lower() for a in chain] + [k.name.lower() for k in getattr(ev, "kernels", [])]
            if any("conv" in n for n in names):
                cat = "convolutions"
            elif any(n.startswith("optimizer.") for n in names):
                cat = "optimizer"
            elif any("batch_norm" in n or "elu" in n for n in names):
                cat = "batchnorm+act"
            else:
                cat = "rest"
        totals[cat] += t / 1e3
    totals["total"] = sum(totals.values())
    return dict(totals)


def profile_step(step, out_path: str) -> dict:
    """Profile one call of ``step`` (already warm): the breakdown, and the top kernels in a file."""
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        step()
        torch.cuda.synchronize()
    b = breakdown(prof.events())
    averages = prof.key_averages()
    try:
        text = averages.table(sort_by="device_time_total", row_limit=40)
    except Exception:  # noqa: BLE001 - older spelling
        text = averages.table(sort_by="cuda_time_total", row_limit=40)
    with open(out_path, "w") as fh:
        fh.write(text)
    return b


# ---- 1. correctness ---------------------------------------------------------------------------


def _paper_loss(out: OmniMVSOutput, gt_index, gt_normals, valid):
    loss = fs.losses.confidence_loss(out.index, out.confidence, gt_index, valid)
    if out.normals is not None:
        loss = loss + LAMBDA_N * fs.losses.normal_loss(out.normals, gt_normals, valid)
    return loss


def _random_targets(B, H, W, D, device, generator):
    gt_index = torch.rand(B, H, W, device=device, generator=generator) * (D - 1)
    n = torch.randn(B, 3, H, W, device=device, generator=generator)
    n = n / n.norm(dim=1, keepdim=True)
    valid = torch.rand(B, H, W, device=device, generator=generator) > 0.1
    return gt_index, n, valid


def check_correctness(seed=None) -> list[dict]:
    """Fused (Triton) vs reference network vs the float64 reference network, same weights."""
    g = torch.Generator(device=DEVICE)
    g.seed() if seed is None else g.manual_seed(seed)
    rig = default_rig(scale=CHECK_RIG_SCALE)  # 4 × 200×192
    kw = CHECK
    torch.manual_seed(int(torch.randint(0, 2**31, (1,), generator=g, device=DEVICE)))
    fused = OmniMVSNet(rig, ops="fused", **kw).to(DEVICE)
    ref = OmniMVSNet(rig, ops="reference", **kw).to(DEVICE)
    ref.load_state_dict(fused.state_dict())
    ref64 = OmniMVSNet(rig, ops="reference", **kw).to(DEVICE).double()
    ref64.load_state_dict(fused.state_dict())
    h, w = rig.cameras[0].image_size
    images = torch.rand(2, 4, 3, h, w, device=DEVICE, generator=g)
    masks = ~rig.valid_masks().to(DEVICE)
    targets = _random_targets(2, *kw["size"], kw["num_indices"], DEVICE, g)

    def run(net, dtype_name):
        with _autocast(dtype_name):
            out = net(images, masks)
            loss = _paper_loss(out, *targets)
        grads = torch.autograd.grad(loss, list(net.parameters()))
        return out, torch.cat([x.flatten().float() if x.dtype != torch.float64 else x.flatten() for x in grads])

    out64, g64 = run(ref64, "float32")
    rows = []
    for dtype_name in DTYPES:
        out_f, g_f = run(fused, dtype_name)
        out_r, g_r = run(ref, dtype_name)
        row = {"dtype": dtype_name, "ok": True}
        pairs = list(zip(OmniMVSOutput._fields, out_f, out_r, out64)) + [("param_grads", g_f, g_r, g64)]
        for name, a, r, r64 in pairs:
            rep = tolerance_report(a, r, r64)
            # a whole network propagates rounding chaotically: the per-element rule compares two
            # differently rounded runs element by element; the RMS rule compares them as a whole
            a, r, r64 = a.detach(), r.detach(), r64.detach()
            rms_f = float((a.double() - r64).square().mean().sqrt())
            rms_r = float((r.double() - r64).square().mean().sqrt())
            rms_ok = rms_f <= 2 * rms_r + 16 * 2.0**-23 * max(1.0, float(r64.abs().max()))
            row[name] = {"max_err": rep["max_err"], "ref_max_err": float((r.double() - r64).abs().max()),
                         "elementwise_ok": bool(rep["ok"] and rep["nan_ok"]), "rms_err": rms_f, "ref_rms_err": rms_r,
                         "rms_ok": rms_ok}
            row["ok"] = row["ok"] and rms_ok and bool(rep["nan_ok"])
        rows.append(row)
        print("correctness", {"dtype": dtype_name, "ok": row["ok"],
                              **{k: (round(v["rms_err"], 6), round(v["ref_rms_err"], 6), v["elementwise_ok"])
                                 for k, v in row.items() if isinstance(v, dict)}}, flush=True)
    del fused, ref, ref64
    _cleanup()
    return rows


# ---- 2. the training step -------------------------------------------------------------------


class _TrainCase:
    def __init__(self, rig, ops, dtype_name, mode, data, transfer=True):
        self.ops, self.dtype_name, self.mode = ops, dtype_name, mode
        self.net = OmniMVSNet(rig, ops=ops, checkpoint=mode.endswith("checkpoint"), transfer=transfer,
                              **TRAIN).to(DEVICE).train()
        self.fwd = torch.compile(self.net) if mode.startswith("compile") else self.net
        self.opt = torch.optim.SGD(self.net.parameters(), lr=LR)
        self.images, self.targets = data

    def step(self):
        self.opt.zero_grad(set_to_none=False)
        with _autocast(self.dtype_name):
            out = self.fwd(self.images)
            loss = _paper_loss(out, *self.targets)
        loss.backward()
        self.opt.step()


def train_row(rig, ops, dtype_name, mode, data, out_dir, transfer=True) -> dict:
    row = {"ops": ops, "dtype": dtype_name, "mode": mode, "transfer": transfer}
    case = None
    try:
        t = time.perf_counter()
        case = _TrainCase(rig, ops, dtype_name, mode, data, transfer)
        case.step()  # compile, autotune, first allocation
        torch.cuda.synchronize()
        row["first_step_s"] = time.perf_counter() - t
        case.step()
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        case.step()
        torch.cuda.synchronize()
        row["peak_GB"] = torch.cuda.max_memory_allocated() / 1e9
        row["peak_extra_GB"] = (torch.cuda.max_memory_allocated() - base) / 1e9
        row["wall_ms"], row["event_ms"] = _timed_calls(case.step, 3, sync_each=False)
        row["graph_ms"], _, err = _graph_replay(case.step)
        if err:
            row["graph_error"] = err
        row["gpu_ms"] = row["graph_ms"] if row["graph_ms"] is not None else row["event_ms"]
        name = f"profile_network_train_{ops}_{dtype_name}_{mode}{'' if transfer else '_direct'}.txt"
        row["profile_ms"] = profile_step(case.step, os.path.join(out_dir, name))
    except Exception as e:  # noqa: BLE001 - OOM / compile failure: a row, not the end
        row["error"] = _error(e)
        traceback.print_exc()
    finally:
        del case
        _cleanup()
    print("train", _fmt({k: v for k, v in row.items() if k != "profile_ms"}), flush=True)
    if "profile_ms" in row:
        print("   profile ms:", _fmt(row["profile_ms"]), flush=True)
    return row


def train_data(rig, seed: int = 0):
    g = torch.Generator(device=DEVICE).manual_seed(seed)
    h, w = rig.cameras[0].image_size
    images = torch.rand(BATCH, len(rig), 3, h, w, device=DEVICE, generator=g)
    targets = _random_targets(BATCH, *TRAIN["size"], TRAIN["num_indices"], DEVICE, g)
    return images, targets


# ---- 3. deployment latency ---------------------------------------------------------------------


def deploy_rows(rig, C, dtype_name, modes, images, ops="fused", transfer=True) -> list[dict]:
    """Batch-1 inference without the normal head: each mode's latency per frame."""
    rows = []
    net = None
    try:
        net = OmniMVSNet(rig, base_channels=C, num_indices=TRAIN["num_indices"], size=TRAIN["size"],
                         normals=False, ops=ops, transfer=transfer).to(DEVICE).eval()
    except Exception as e:  # noqa: BLE001
        rows.append({"C": C, "ops": ops, "transfer": transfer, "dtype": dtype_name, "mode": "build",
                     "error": _error(e)})
        print("deploy", rows[-1], flush=True)
        return rows
    compiled = None
    for mode in modes:
        row = {"C": C, "ops": ops, "transfer": transfer, "dtype": dtype_name, "mode": mode}
        try:
            if mode.startswith("compile") and compiled is None:
                compiled = torch.compile(net)
            model = compiled if mode.startswith("compile") else net

            def fwd(model=model):
                with torch.no_grad(), _autocast(dtype_name):
                    return model(images)

            t = time.perf_counter()
            fwd()
            torch.cuda.synchronize()
            row["first_call_s"] = time.perf_counter() - t
            fwd()
            if mode.endswith("graph"):
                row["gpu_ms"], row["latency_ms"], err = _graph_replay(fwd, n=10)
                if err:
                    row["error"] = err
            else:
                row["latency_ms"], row["event_ms"] = _timed_calls(fwd, 10, sync_each=True)
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            fwd()
            torch.cuda.synchronize()
            row["peak_extra_MB"] = (torch.cuda.max_memory_allocated() - base) / 1e6
            if row.get("latency_ms"):
                row["fps"] = 1e3 / row["latency_ms"]
        except Exception as e:  # noqa: BLE001
            row["error"] = _error(e)
            traceback.print_exc()
        rows.append(row)
        print("deploy", _fmt(row), flush=True)
    del net, compiled
    _cleanup()
    return rows


# ---- the section -------------------------------------------------------------------------------


def first_check(ctx) -> dict:
    """The GPU check's first phase: the fused network against the reference network (small)."""
    try:
        return {"correctness": check_correctness()}
    except Exception as e:  # noqa: BLE001
        traceback.print_exc()
        _cleanup()
        return {"correctness": [{"ok": False, "error": _error(e)}]}


def first_timing(ctx) -> dict:
    """The GPU check's second phase: one timing row, the paper's training step with the fused
    ops (C = 16, B = 4, 640×160, D = 96, float32, eager)."""
    prev_bench = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = True
    try:
        rig = default_rig(scale=RIG_SCALE)
        return {"first_train": [train_row(rig, "fused", "float32", "eager", train_data(rig), ctx.out_dir)]}
    finally:
        torch.backends.cudnn.benchmark = prev_bench
        _cleanup()


def gpu_section(ctx) -> dict:
    """The GPU check's network section (bench/gpu_check.py); correctness unless ``ctx.done``
    says :func:`first_check` ran."""
    t0 = time.perf_counter()
    budget = getattr(ctx, "network_budget_s", None) or (QUICK_BUDGET_S if ctx.quick else BUDGET_S)

    def left():
        return budget - (time.perf_counter() - t0)

    prev_bench = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = True
    rig = default_rig(scale=RIG_SCALE)
    result = {"budget_s": budget, "cudnn_benchmark": True, "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
              "train_shape": {"batch": BATCH, **TRAIN, "images": [len(rig), *rig.cameras[0].image_size]},
              "skipped": []}
    result["parameters"] = parameter_counts(rig)
    print("parameters", result["parameters"], flush=True)
    try:
        if "correctness" not in getattr(ctx, "done", ()):
            result.update(first_check(ctx))

        data = train_data(rig)
        train = result["train"] = []
        for dtype_name in DTYPES:
            for ops in ("fused", "reference"):
                train.append(train_row(rig, ops, dtype_name, "eager", data, ctx.out_dir))
        # torch.utils.checkpoint on the hourglass's blocks: the memory it saves, the time it costs
        train.append(train_row(rig, "fused", "bfloat16", "eager+checkpoint", data, ctx.out_dir))
        # the direct half-resolution sweep: what the full-resolution sweep + transfer conv cost
        train.append(train_row(rig, "fused", "bfloat16", "eager", data, ctx.out_dir, transfer=False))
        train.append(train_row(rig, "fused", "float32", "eager", data, ctx.out_dir, transfer=False))

        h, w = rig.cameras[0].image_size
        img1 = torch.rand(1, len(rig), 3, h, w, device=DEVICE, generator=torch.Generator(device=DEVICE).manual_seed(1))
        deploy = result["deploy"] = []
        for C in DEPLOY_CHANNELS:
            for dtype_name in DTYPES:
                deploy += deploy_rows(rig, C, dtype_name, ("eager", "eager+graph"), img1)
        for dtype_name in DTYPES:  # what the fused sweep and soft-argmax buy at batch 1
            deploy += deploy_rows(rig, DEPLOY_CHANNELS[0], dtype_name, ("eager", "eager+graph"), img1, ops="reference")
        for dtype_name in DTYPES:  # what the full-resolution sweep + transfer conv cost at batch 1
            deploy += deploy_rows(rig, DEPLOY_CHANNELS[0], dtype_name, ("eager", "eager+graph"), img1, transfer=False)

        # torch.compile: first the runs that must be there, then the others while the budget lasts
        first, *others = DEPLOY_CHANNELS
        compile_jobs = [("train", "fused", "bfloat16"), ("deploy", first, "bfloat16"), ("train", "reference", "bfloat16"),
                        *[("deploy", C, "bfloat16") for C in others], ("train", "fused", "float32"),
                        ("train", "reference", "float32"), ("deploy", first, "float32")]
        cost = {"train": 90.0, "deploy": 45.0}
        for i, (kind, a, dtype_name) in enumerate(compile_jobs):
            if i >= 2 and left() < cost[kind]:
                result["skipped"].append(f"{kind} compile {a} {dtype_name} (time budget: {left():.0f} s left)")
                print("skipped:", result["skipped"][-1], flush=True)
                continue
            t = time.perf_counter()
            if kind == "train":
                train.append(train_row(rig, a, dtype_name, "compile", data, ctx.out_dir))
            else:
                deploy += deploy_rows(rig, a, dtype_name, ("compile", "compile+graph"), img1)
            cost[kind] = max(cost[kind] * 0.5, time.perf_counter() - t)  # the measured cost of this kind
        del data, img1
    finally:
        torch.backends.cudnn.benchmark = prev_bench
        _cleanup()
    result["seconds"] = time.perf_counter() - t0
    result["speedups"] = speedups(result.get("train", []))
    return result


def parameter_counts(rig) -> dict:
    """Parameters per C: the paper's network (total, its normal head, its transfer conv), and
    OmniMVS's (``variant="omnimvs"``: 3×3×3 blocks, no head)."""
    out = {}
    for C in (4, 8, 16):
        net = OmniMVSNet(rig, base_channels=C, num_indices=TRAIN["num_indices"], size=TRAIN["size"])
        omni = OmniMVSNet(rig, base_channels=C, num_indices=TRAIN["num_indices"], size=TRAIN["size"],
                          variant="omnimvs")
        out[C] = {"total": sum(p.numel() for p in net.parameters()),
                  "normal_head": sum(p.numel() for p in net.normal_head.parameters()),
                  "transfer": sum(p.numel() for p in net.transfer.parameters()),
                  "omnimvs": sum(p.numel() for p in omni.parameters())}
    return out


def speedups(train_rows) -> list[dict]:
    """Reference over fused, per precision, mode and transfer: GPU time, wall time, peak memory."""
    by = {(r["ops"], r["dtype"], r["mode"], r.get("transfer", True)): r for r in train_rows if "error" not in r}
    out = []
    for (ops, dt, mode, transfer), f in by.items():
        r = by.get(("reference", dt, mode, transfer))
        if ops != "fused" or r is None:
            continue
        row = {"dtype": dt, "mode": mode, "transfer": transfer}
        for key in ("gpu_ms", "wall_ms", "peak_GB"):
            if f.get(key) and r.get(key):
                row[f"reference/fused {key}"] = r[key] / f[key]
        for cat in OPS_CATEGORIES:
            fp, rp = f.get("profile_ms", {}), r.get("profile_ms", {})
            if cat in rp:
                row[f"{cat} ms ref -> fused"] = f"{rp[cat]:.1f} -> {fp.get(cat, 0.0):.1f}"
        out.append(row)
    return out


TRAIN_COLUMNS = ["ops", "transfer", "dtype", "mode", "gpu_ms", "graph_ms", "event_ms", "wall_ms", "peak_GB", "peak_extra_GB",
                 "first_step_s", "error"]
PROFILE_COLUMNS = ["ops", "transfer", "dtype", "mode", "total", "sweep", "transfer_conv", "softargmax_confidence",
                   "resample", "convolutions", "optimizer", "rest"]
DEPLOY_COLUMNS = ["C", "ops", "transfer", "dtype", "mode", "latency_ms", "fps", "gpu_ms", "event_ms", "peak_extra_MB", "first_call_s",
                  "error"]


def summary(result: dict) -> str:
    lines = [f"parameters: {result.get('parameters')}"]
    checks = result.get("correctness", [])
    ok = all(r.get("ok") for r in checks)
    lines.append("network correctness (fused vs reference vs float64 reference, RMS rule): " +
                 ("all ok" if ok and checks else str([{k: v for k, v in r.items()} for r in checks if not r.get("ok")])))
    for r in checks:
        if "dtype" in r:
            lines.append(f"  {r['dtype']}: " + ", ".join(
                f"{k} {v['rms_err']:.2e}/{v['ref_rms_err']:.2e}{'' if v['elementwise_ok'] else ' (elementwise rule: no)'}"
                for k, v in r.items() if isinstance(v, dict)))
    lines.append(f"training step: C={TRAIN['base_channels']}, B={BATCH}, {TRAIN['size'][1]}x{TRAIN['size'][0]}, "
                 f"D={TRAIN['num_indices']}, default rig; gpu_ms = CUDA-graph replay of the whole step (event_ms "
                 "where capture failed), wall_ms = back-to-back steps")
    lines.append(harness.table(result.get("train", []), TRAIN_COLUMNS))
    prof_rows = [{"ops": r["ops"], "transfer": r.get("transfer", True), "dtype": r["dtype"], "mode": r["mode"],
                  **r["profile_ms"]}
                 for r in result.get("train", []) if "profile_ms" in r]
    lines.append("profile of one step, device ms by category (compiled reference ops fuse into inductor kernels: 'rest')")
    lines.append(harness.table(prof_rows, PROFILE_COLUMNS))
    if result.get("speedups"):
        lines.append("reference / fused")
        cols = sorted({k for r in result["speedups"] for k in r}, key=lambda k: (k not in ("dtype", "mode", "transfer"), k))
        lines.append(harness.table(result["speedups"], cols))
    lines.append("deployment: batch 1, normals=False, eval; latency_ms = one synchronised frame (graph: replay)")
    lines.append(harness.table(result.get("deploy", []), DEPLOY_COLUMNS))
    if result.get("skipped"):
        lines.append("skipped: " + "; ".join(result["skipped"]))
    return "\n".join(lines)


SANITIZE_SNIPPET = """
import torch, fastsweep as fs
from fastsweep.nn import OmniMVSNet
from fastsweep.synthetic import default_rig
rig = default_rig(scale=1 / 8)
net = OmniMVSNet(rig, base_channels=2, num_indices=32, size=(32, 64)).cuda()
x = torch.rand(2, 4, 3, *rig.cameras[0].image_size, device="cuda")
for enabled in (False, True):
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=enabled):
        out = net(x, ~rig.valid_masks().cuda())
        loss = out.index.mean() + out.confidence.mean() + out.normals.sum()
    loss.backward()
torch.cuda.synchronize()
print("sanitize run done")
"""


def _cpu_smoke(budget_s: float = 30.0) -> dict:
    """Every code path of :func:`gpu_section` on the CPU at tiny sizes, with stand-ins for the
    CUDA timing calls (events time the host, graphs replay nothing, memory reads 0) and
    ``aot_eager`` for torch.compile: catches a broken section before it costs GPU time. The
    numbers mean nothing."""
    import contextlib
    import functools
    import sys
    import tempfile
    from types import SimpleNamespace

    class Event:
        def __init__(self, enable_timing=True):
            self.t = None

        def record(self, stream=None):
            self.t = time.perf_counter()

        def elapsed_time(self, other):
            return (other.t - self.t) * 1e3

    class Stream:
        def __init__(self, *a, **k):
            pass

        def wait_stream(self, other):
            pass

    global DEVICE, TRAIN, BATCH, DEPLOY_CHANNELS, CHECK, CHECK_RIG_SCALE, RIG_SCALE
    c = torch.cuda
    saved = {n: getattr(c, n) for n in ("Event", "CUDAGraph", "graph", "Stream", "stream", "current_stream",
                                        "synchronize", "empty_cache", "reset_peak_memory_stats", "memory_allocated",
                                        "max_memory_allocated")}
    consts = (DEVICE, TRAIN, BATCH, DEPLOY_CHANNELS, CHECK, CHECK_RIG_SCALE, RIG_SCALE)
    compile_ = torch.compile
    c.Event, c.Stream, c.current_stream = Event, Stream, Stream
    c.CUDAGraph = lambda: SimpleNamespace(replay=lambda: None)
    c.graph = lambda g, **k: contextlib.nullcontext()
    c.stream = lambda s: contextlib.nullcontext()
    c.synchronize = c.empty_cache = c.reset_peak_memory_stats = lambda *a: None
    c.memory_allocated = c.max_memory_allocated = lambda *a: 0
    torch.compile = functools.partial(compile_, backend="aot_eager")
    DEVICE, BATCH, DEPLOY_CHANNELS, CHECK_RIG_SCALE, RIG_SCALE = "cpu", 2, (2, 3), 1 / 16, 1 / 16
    TRAIN = CHECK = {"base_channels": 2, "num_indices": 32, "size": (32, 64)}
    try:
        from bench.gpu_check import run_section

        res = run_section(sys.modules[__name__], SimpleNamespace(copy_gbs=None, out_dir=tempfile.mkdtemp(),
                                                                 quick=False, network_budget_s=budget_s))
        print(summary(res))
        return res
    finally:
        for n, v in saved.items():
            setattr(c, n, v)
        torch.compile = compile_
        DEVICE, TRAIN, BATCH, DEPLOY_CHANNELS, CHECK, CHECK_RIG_SCALE, RIG_SCALE = consts


if __name__ == "__main__":
    import argparse
    import sys
    from types import SimpleNamespace

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-smoke", action="store_true", help="run every code path on the CPU at tiny sizes")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.cpu_smoke:
        res = _cpu_smoke()
        sys.exit(0 if res and not res.get("phase_errors") else 1)
    res = gpu_section(SimpleNamespace(copy_gbs=None, out_dir=os.environ.get("OUT", "."), quick=args.quick))
    print(summary(res))
