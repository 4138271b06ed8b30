"""The paper's experiment at a scale that fits one device call: train OmniMVSNet with each of
L_ent, L_conf and L_conf + L_normal for the same budget on fresh synthetic scenes, evaluate all
three and the classical sweep on the same held-out scenes.

    python bench/train_experiment.py                 # on the GPU machine, ~8 minutes
    python bench/train_experiment.py --smoke         # a CPU dry run of the whole script (~2 min)
    python bench/train_experiment.py --steps 3000    # longer than one call: run it again with
        --resume-from DIR (a folder holding the previous call's <name>.ckpt.pt files, carried to the
        GPU machine) until every run has its steps; each call continues where the last was cut off

Budget: the L_conf + L_normal run (the slowest per step: it also runs the normal head) trains
for ``--budget`` seconds; the other two then train for the same number of steps (so the same
scenes, in the same order: seeds depend only on the step), each capped so that the whole call
ends inside ``--deadline`` seconds. A warm-up before the timed runs compiles the Triton kernels
and lets the tile tuner choose, so no run pays for them.

With ``--steps N`` every run trains for N steps instead, each cut off by the deadline if need be:
the trainer writes checkpoint.pt every ``--ckpt-every-s`` seconds (``TrainConfig.ckpt_every_s``)
and this script copies it to ``$OUT/<name>.ckpt.pt`` at once, so a call that ends (or is killed)
mid-run loses at most that much training; ``--resume-from`` continues each run exactly
(``TrainConfig.resume``: same weights, optimiser, RNG and scenes as an uninterrupted run). The
evaluation runs once every run has its N steps.

Scale (default): the paper's — C = 8, D = 96, output 640×160 (±45°), the default rig at image
scale 0.5 (four 220° cameras of 400×384), batch 4, SGD lr 0.003 momentum 0.9, λ_v = 0.5, λ_c = 1,
λ_n = 1, λ_h = 1, k = 10; the network is the paper's (OmniMVS's layout, the transfer path).

Writes under $OUT (at most 8 files): ``train_experiment.json`` (the configs, steps, throughput in
scenes/s, peak GPU memory, the training and validation curves, every measure of the four
methods), ``table.txt`` (the measures as text), ``loss.png`` and ``val_mae.png`` (the three runs'
curves), ``conf_normal.ckpt.pt``, ``conf.ckpt.pt``, ``ent.ckpt.pt`` (each run's last checkpoint:
what ``--resume-from`` continues, and what eval, predict and ``fastsweep.models package`` take).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import fastsweep  # noqa: E402
from fastsweep import data as fsdata  # noqa: E402
from fastsweep import synthetic  # noqa: E402
from fastsweep.checkpoint import load_model  # noqa: E402
from fastsweep.evaluate import evaluate_classical, evaluate_network, format_table  # noqa: E402
from fastsweep.pictures import plot_curves  # noqa: E402
from fastsweep.train import TrainConfig, train  # noqa: E402

T0 = time.time()


def log(*a):
    print(f"[{time.time() - T0:6.1f}s]", *a, flush=True)


def dump(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=str)
    os.replace(tmp, path)


def environment(device) -> dict:
    env = {"torch": torch.__version__, "fastsweep": fastsweep.__version__, "python": sys.version.split()[0]}
    try:
        import triton

        env["triton"] = triton.__version__
    except ImportError:
        env["triton"] = None
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        env.update(card=p.name, memory_gib=round(p.total_memory / 2 ** 30, 1), sms=p.multi_processor_count)
    return env


def evaluate_all(nets: dict, batches: list, rig, size, D: int, device) -> tuple:
    """Every network (and the classical sweep) on the same batches, through fastsweep.evaluate."""
    res = {}
    for name, net in nets.items():
        t = time.time()
        res[name] = evaluate_network(net, batches)
        res[name].pop("frames", None)
        log(f"evaluated {name} in {time.time() - t:.1f}s: MAE {res[name]['measures']['mae']:.3f}")
    t = time.time()
    try:
        res["classical sweep"] = evaluate_classical(rig, batches, size, D, device=device)
        res["classical sweep"].pop("frames", None)
        log(f"evaluated the classical sweep in {time.time() - t:.1f}s: MAE {res['classical sweep']['measures']['mae']:.3f}")
    except Exception:  # noqa: BLE001 - the networks' measures must survive a baseline failure
        log("classical sweep failed:\n" + traceback.format_exc())
    return res, format_table(res)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=125.0, help="seconds of training of the conf+normal run")
    ap.add_argument("--deadline", type=float, default=None,
                    help="the whole script ends within this (seconds; default 510, 150 with --smoke)")
    ap.add_argument("--steps", type=int, default=None,
                    help="train every run for this many steps (cut off by the deadline; --resume-from continues)")
    ap.add_argument("--resume-from", default=None, metavar="DIR",
                    help="a folder with the <name>.ckpt.pt files of an earlier call: continue those runs")
    ap.add_argument("--ckpt-every-s", type=float, default=60.0, help="seconds between checkpoints copied to $OUT")
    ap.add_argument("--base-channels", type=int, default=8)
    ap.add_argument("--num-indices", type=int, default=96)
    ap.add_argument("--size", default="640x160", help="WxH of the output (multiples of 32)")
    ap.add_argument("--image-scale", type=float, default=0.5)
    ap.add_argument("--eval-scenes", type=int, default=32)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes on the CPU, to check the script itself")
    args = ap.parse_args()
    out_dir = os.environ.get("OUT", "out")
    os.makedirs(out_dir, exist_ok=True)
    work = tempfile.mkdtemp(prefix="train_experiment_")
    device = torch.device("cuda" if torch.cuda.is_available() and not args.smoke else "cpu")
    W, H = (int(v) for v in args.size.lower().split("x"))
    common = dict(base_channels=args.base_channels, num_indices=args.num_indices, size=(H, W),
                  image_scale=args.image_scale, batch_size=4, lr=0.003, momentum=0.9, seed=0, val_scenes=8,
                  val_every=200, ckpt_every=0, log_every=25, progress=False, device=str(device))
    budget, deadline = args.budget, 510.0 if args.deadline is None else args.deadline
    if args.smoke:
        common.update(base_channels=2, num_indices=32, size=(32, 64), image_scale=0.05, batch_size=2, val_scenes=2,
                      val_every=5, log_every=2)
        budget, deadline, args.eval_scenes = 8.0, 150.0 if args.deadline is None else args.deadline, 4
    H, W = common["size"]
    D = common["num_indices"]
    results = {"env": environment(device), "common": {k: (list(v) if isinstance(v, tuple) else v)
                                                        for k, v in common.items()},
               "budget_s": budget, "runs": {}}
    json_path = os.path.join(out_dir, "train_experiment.json")
    log(results["env"])

    # warm-up: compile every kernel of the forward and backward (and the eval path at batch 4), tune tiles
    t = time.time()
    try:
        train(TrainConfig(out=os.path.join(work, "warmup"), loss="conf+normal", steps=3,
                          **{**common, "val_scenes": 4, "log_every": 1}))
        train(TrainConfig(out=os.path.join(work, "warmup_ent"), loss="ent", steps=2,
                          **{**common, "val_scenes": 4, "log_every": 1}))
    except Exception:  # noqa: BLE001
        results["warmup_error"] = traceback.format_exc()
        log("warm-up failed:\n" + results["warmup_error"])
        dump(json_path, results)
        raise
    results["warmup_s"] = round(time.time() - t, 1)
    log(f"warm-up done in {results['warmup_s']}s")

    # the held-out scenes every method is measured on (seeds disjoint from all training seeds)
    rig = synthetic.default_rig(common["image_scale"], min_depth=1.0)
    scenes = fsdata.SyntheticScenes(rig, (H, W), D, device=device)
    seeds = fsdata.validation_seeds(args.eval_scenes, start=1000)  # not the 8 scenes of the training curves
    t = time.time()
    eval_batches = [scenes(seeds[s:s + 4]) for s in range(0, len(seeds), 4)]
    if device.type == "cuda":
        torch.cuda.synchronize()
    render_s = time.time() - t
    results["render_scenes_per_s"] = len(seeds) / render_s
    log(f"rendered {len(seeds)} held-out scenes: {results['render_scenes_per_s']:.1f} scenes/s (data alone)")

    order = [("conf_normal", "conf+normal"), ("conf", "conf"), ("ent", "ent")]
    steps = args.steps
    nets = {}
    finished = True
    for i, (name, loss) in enumerate(order):
        left = deadline - (time.time() - T0) - 45.0 * (len(order) - i)  # keep time for the evaluation
        cap = budget if steps is None else min(1.5 * budget, left) if args.steps is None else left
        if cap <= 5:
            log(f"{name}: skipped, no time left")
            results["runs"][name] = {"skipped": "no time left"}
            finished = False
            continue
        run_dir = os.path.join(work, name)
        carried = os.path.join(args.resume_from, f"{name}.ckpt.pt") if args.resume_from else None
        resume = None
        if carried and os.path.isfile(carried):
            os.makedirs(run_dir, exist_ok=True)
            shutil.copy(carried, os.path.join(run_dir, "checkpoint.pt"))
            resume = "auto"
        keep = os.path.join(out_dir, f"{name}.ckpt.pt")
        cfg = TrainConfig(out=run_dir, loss=loss, steps=steps or 10 ** 9, time_budget_s=cap, resume=resume,
                          ckpt_every_s=args.ckpt_every_s, **common)
        log(f"training {name} (loss {loss}): {'up to %d s' % cap if steps is None else '%d steps, cap %d s' % (steps, cap)}"
            + (f", resumed from {carried}" if resume else ""))
        try:
            r = train(cfg, on_checkpoint=lambda path, step, keep=keep: shutil.copy(path, keep))
        except Exception:  # noqa: BLE001 - one failed run must not lose the others
            results["runs"][name] = {"error": traceback.format_exc()}
            log(f"{name} failed:\n" + results["runs"][name]["error"])
            dump(json_path, results)
            finished = False
            continue
        shutil.copy(r["checkpoint"], keep)
        if args.steps is not None and r["step"] < args.steps:
            log(f"{name}: cut off at step {r['step']} of {args.steps}; {keep} continues it (--resume-from)")
            finished = False
        if steps is None:
            steps = r["step"]
        hist = r["history"]
        results["runs"][name] = {
            "loss": loss, "steps": r["step"], "train_time_s": round(r["train_time_s"], 1),
            "scenes": r["step"] * common["batch_size"], "scenes_per_s": r.get("scenes_per_s"),
            "data_cpu_share": next((h.get("data_cpu_share") for h in reversed(hist) if h["kind"] == "train"), None),
            "peak_memory_mb": r.get("peak_memory_mb"), "last_val": r["last_val"],
            "train_curve": [[h["step"], h["loss"]] for h in hist if h["kind"] == "train"],
            "val_curve": [[h["step"], h.get("mae"), h.get("auc_conf")] for h in hist if h["kind"] == "val"],
            "config": cfg.to_dict(),
        }
        net, _ = load_model(r["model"], map_location=device)
        nets[name] = net
        log(f"{name}: {r['step']} steps in {r['train_time_s']:.0f}s, {r.get('scenes_per_s', 0):.1f} scenes/s, "
            f"peak {r.get('peak_memory_mb') or 0:.0f} MB, val MAE {r['last_val'].get('mae', float('nan')):.3f}")
        dump(json_path, results)

    try:
        runs = {n: v for n, v in results["runs"].items() if "train_curve" in v}
        plot_curves(os.path.join(out_dir, "loss.png"),
                    {n: tuple(zip(*v["train_curve"])) for n, v in runs.items()}, "training loss (per step)")
        plot_curves(os.path.join(out_dir, "val_mae.png"),
                    {n: ([s for s, _, _ in v["val_curve"]], [m for _, m, _ in v["val_curve"]])
                     for n, v in runs.items()}, "validation MAE (% of D), 8 held-out scenes")
    except Exception:  # noqa: BLE001 - no OpenCV there: the JSON has the curves
        log("plots failed: " + traceback.format_exc().strip().splitlines()[-1])

    if nets and finished:
        t = time.time()
        measures, table = evaluate_all(nets, eval_batches, rig, (H, W), D, device)
        results["eval"] = {"scenes": len(seeds), "seeds": [seeds[0], seeds[-1]], "results": measures,
                           "seconds": round(time.time() - t, 1)}
        results["table"] = table
        with open(os.path.join(out_dir, "table.txt"), "w") as fh:
            fh.write(table + "\n")
        print(table, flush=True)
    elif not finished:
        log("not every run has its steps yet: no evaluation in this call (run again with --resume-from)")
    results["finished"] = finished
    results["total_s"] = round(time.time() - T0, 1)
    dump(json_path, results)
    for name, v in results["runs"].items():
        if "steps" in v:
            log(f"{name:12s} steps {v['steps']:6d}  {v['scenes_per_s'] or 0:7.1f} scenes/s  "
                f"peak {v['peak_memory_mb'] or 0:8.0f} MB  host data share {v['data_cpu_share'] or 0:.2f}")
    log(f"done in {results['total_s']}s; files in {out_dir}: {sorted(os.listdir(out_dir))}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
