"""``fastsweep train`` at tiny sizes on the CPU: the loss falls, resume continues the same run,
checkpoints rebuild the network, the CLI, and two-process DDP (gloo) equals one process on the
combined batch."""

import copy
import json
import math
import os
import re
import sys
import traceback
import socket

import pytest
import torch
import torch.multiprocessing as mp

import fastsweep
import fastsweep.data as fsdata
from fastsweep import synthetic
from fastsweep.checkpoint import load_checkpoint, load_model
from fastsweep.commands.train import main
from fastsweep.testing import gradients_check, parameter_gradient_scales
from fastsweep.train import Dist, SyntheticSource, TrainConfig, build_network, compute_loss, train

# a network of a few thousand weights on 38×40 images: a step takes ~0.05 s on one core
TINY = dict(base_channels=2, num_indices=32, size=(32, 64), image_scale=0.05, progress=False)


def losses_of(result):
    return [(r["step"], r["loss"]) for r in result["history"] if r["kind"] == "train"]


def test_loss_falls_on_a_repeated_scene(tmp_path):
    # one scene repeated (scene_pool=1): the network must fit it; the paper's SGD recipe
    # (lr 0.1: the five-level network fits one scene slowly at the recipe's 0.003, and 0.01 is not
    # enough in 15 steps: 11.4 -> 10.3)
    r = train(TrainConfig(out=str(tmp_path), steps=15, batch_size=1, lr=0.1, loss="conf+normal", scene_pool=1,
                          val_scenes=0, ckpt_every=0, log_every=1, **TINY))
    ls = [v for _, v in losses_of(r)]
    assert len(ls) == 15 and all(map(torch.isfinite, torch.tensor(ls)))
    first, last = sum(ls[:3]) / 3, sum(ls[-3:]) / 3
    assert last < 0.75 * first, f"loss did not fall: {ls}"
    assert os.path.isfile(tmp_path / "model.pt") and os.path.isfile(tmp_path / "loss.png")


def _same_state(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def _same_optimizer(a: dict, b: dict):
    assert a["param_groups"] == b["param_groups"]
    assert a["state"].keys() == b["state"].keys() and len(a["state"]) > 0
    for i in a["state"]:
        for k, v in a["state"][i].items():
            assert torch.equal(v, b["state"][i][k]) if isinstance(v, torch.Tensor) else v == b["state"][i][k]


def test_resume_continues_the_same_run(tmp_path):
    common = dict(batch_size=1, loss="conf", val_scenes=2, val_every=2, ckpt_every=2, log_every=1, **TINY)
    full = train(TrainConfig(out=str(tmp_path / "full"), steps=4, keep_checkpoints=True, **common))
    part = train(TrainConfig(out=str(tmp_path / "part"), steps=2, **common))
    mid = load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    ref = load_checkpoint(tmp_path / "full" / "checkpoint-0000002.pt")
    assert mid["step"] == ref["step"] == 2
    _same_state(mid["state_dict"], ref["state_dict"])
    _same_optimizer(mid["optimizer"], ref["optimizer"])
    assert losses_of(part) == losses_of(full)[:2]
    # the interrupted run goes on (an extra, later log line must not survive the resume)
    with open(tmp_path / "part" / "metrics.jsonl", "a") as fh:
        fh.write(json.dumps({"kind": "train", "step": 3, "loss": -1.0}) + "\n")
    resumed = train(TrainConfig(out=str(tmp_path / "part"), steps=4, resume="auto", **common))
    assert resumed["step"] == 4
    assert losses_of(resumed) == losses_of(full)  # steps 3 and 4 equal the uninterrupted run's, bit for bit
    end_a, end_b = load_checkpoint(tmp_path / "full" / "checkpoint.pt"), load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert end_a["step"] == end_b["step"] == 4
    _same_state(end_a["state_dict"], end_b["state_dict"])
    _same_optimizer(end_a["optimizer"], end_b["optimizer"])
    assert resumed["last_val"] == full["last_val"]
    # the losses of the four steps are not all the same (fresh scenes every step)
    assert len({v for _, v in losses_of(full)}) == 4


def test_checkpoint_rebuilds_the_network(tmp_path):
    r = train(TrainConfig(out=str(tmp_path), steps=2, batch_size=2, loss="conf+normal", val_scenes=2, val_every=0,
                          ckpt_every=0, log_every=1, **TINY))
    ckpt = torch.load(tmp_path / "model.pt", weights_only=True)  # plain containers only
    assert ckpt["format"] == "fastsweep-checkpoint/1" and ckpt["optimizer"] is None and ckpt["step"] == 2
    assert ckpt["extra"]["train_config"]["loss"] == "conf+normal" and ckpt["model"]["normals"] is True
    assert load_checkpoint(tmp_path / "checkpoint.pt")["optimizer"] is not None
    net, ck = load_model(tmp_path / "model.pt")
    assert not net.training and net.config == ckpt["model"]
    assert net.rig.to_dict() == synthetic.default_rig(0.05).to_dict()
    # the rebuilt network reproduces the run's final validation exactly
    from fastsweep.train import validate

    batch = fsdata.synthetic_batch(net.rig, fsdata.validation_seeds(2), (32, 64), 32)
    again = validate(net, [batch])
    assert again == r["last_val"] and set(again) >= {"mae", "rms", "over1", "over3", "over5", "auc_conf", "normal_deg"}
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_model(tmp_path / "nothing.pt")


def test_cli_trains_on_an_omnimvs_dataset(tmp_path, capsys):
    from test_data import write_omnimvs_folder

    rig = synthetic.default_rig(0.05, min_depth=1.0)
    root = tmp_path / "set"
    write_omnimvs_folder(root, rig, seeds=[1, 2, 3], gt_size=(32, 64), num_indices=32,
                         split_lists={"train": [1, 2], "test": [3]})
    out = tmp_path / "run"
    rc = main(["--data", str(root), "--out", str(out), "--steps", "2", "--batch-size", "2", "--loss", "ent",
               "--base-channels", "2", "--num-indices", "32", "--size", "64x32", "--val-every", "1",
               "--log-every", "1", "--no-progress"])
    assert rc == 0
    rows = [json.loads(x) for x in open(out / "metrics.jsonl")]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2]
    assert {r["step"] for r in rows if r["kind"] == "val"} == {0, 1, 2}
    cfg = json.load(open(out / "config.json"))
    assert cfg["validation"].endswith("test split") and cfg["train_config"]["loss"] == "ent"
    assert os.path.isfile(out / "val.png")
    capsys.readouterr()
    assert main(["--data", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "missing: dataset folder not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0


def test_trains_for_a_user_rig_in_bf16(tmp_path):
    from conftest import sample_config

    config = sample_config("sunny_single")
    r = train(TrainConfig(out=str(tmp_path), rig=str(config), steps=2, batch_size=1, amp="bf16", loss="ent",
                          val_scenes=1, ckpt_every=0, log_every=1, **TINY))
    assert r["step"] == 2 and all(math.isfinite(v) for _, v in losses_of(r))
    net, ckpt = load_model(r["model"])
    expect = fastsweep.Rig.from_omnimvs_config(config).scaled(0.05)
    assert net.rig.to_dict() == expect.to_dict() and net.min_depth == 1.65
    assert net.rig.cameras[0].image_size == (38, 40) and ckpt["extra"]["train_config"]["amp"] == "bf16"


# ---- DDP on gloo: two processes, one scene each, against one process on both scenes --------------

def _freeze_bn(net):
    # Train-mode BatchNorm normalises by each rank's own batch (SyncBatchNorm, which the trainer
    # uses on CUDA, has no CPU path): with frozen statistics the per-sample computation is the
    # same in both set-ups, and what is tested is the rest — per-rank scenes, the loss weighting
    # by the global valid-pixel count, the gradient all-reduce.
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


def _uneven_valid(batch, first_global_index):
    # scene 0 of the combined batch loses half its valid pixels, so the ranks' counts differ
    if first_global_index == 0:
        batch["valid"][0, :, : batch["valid"].shape[-1] // 2] = False
    return batch


def _ddp_worker(rank, world, port, out_dir, cfg_kwargs):
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank)})
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    code = 1
    try:
        cfg = TrainConfig(out=out_dir, **cfg_kwargs)
        dist = Dist(rank=rank, world=world, local_rank=rank)
        rig = synthetic.default_rig(cfg.image_scale, min_depth=1.0)
        torch.manual_seed(cfg.seed)
        net = build_network(cfg, rig)
        _freeze_bn(net)
        ddp = torch.nn.parallel.DistributedDataParallel(net)
        batch = _uneven_valid(SyntheticSource(cfg, rig, "cpu", dist).batch(0, 1), rank)
        out = ddp(batch["images"], batch["masks"], normals=True)
        loss, parts = compute_loss(out, batch, cfg, dist)
        loss.backward()
        if rank == 0:
            torch.save({"grads": {n: p.grad for n, p in net.named_parameters()},
                        "parts": {k: v for k, v in parts.items()}, "names": batch["names"]},
                       os.path.join(out_dir, "ddp_grads.pt"))
        # and the trainer itself under the torchrun environment: rank 0 writes, world size 2
        train(dataclasses_replace(cfg, steps=2, log_every=1, val_scenes=1, ckpt_every=0))
        torch.distributed.barrier()
        code = 0
    except BaseException:
        traceback.print_exc()
    finally:
        # Leave without the interpreter's teardown: freeing DDP's Reducer after the process group
        # can deadlock in ProcessGroupGloo's destructor (it joins a gloo worker thread that waits
        # for the GIL the dealloc holds; seen once in CI as a hang). The results are on disk, and
        # mp.spawn reads the exit code: 0 done, 1 failed (the traceback is printed above).
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def dataclasses_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes_equal_one_process_on_the_combined_batch(tmp_path):
    kw = dict(batch_size=2, loss="conf+normal", **TINY)
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path), kw), nprocs=2, join=True)
    ddp = torch.load(tmp_path / "ddp_grads.pt", weights_only=True)

    cfg = TrainConfig(out=str(tmp_path / "single"), **kw)
    rig = synthetic.default_rig(cfg.image_scale, min_depth=1.0)
    torch.manual_seed(cfg.seed)
    net = build_network(cfg, rig)
    _freeze_bn(net)
    batch = _uneven_valid(SyntheticSource(cfg, rig, "cpu", Dist()).batch(0, 2), 0)
    assert batch["names"][0] == ddp["names"][0]  # rank 0 rendered scene 0 of the combined batch
    out = net(batch["images"], batch["masks"], normals=True)
    loss, parts = compute_loss(out, batch, cfg)
    loss.backward()
    for k in ("conf", "normal", "loss"):
        torch.testing.assert_close(ddp["parts"][k], parts[k], rtol=1e-5, atol=1e-6)
    grads = dict(net.named_parameters())
    assert ddp["grads"].keys() == grads.keys()
    # two ranks' sums all-reduced add in another order than one process's sum: both float32 runs
    # are judged against the float64 one, relative to each gradient's terms (the tolerance rule)
    net64 = copy.deepcopy(net).double()
    batch64 = {k: (v.double() if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in batch.items()}
    g64, terms = parameter_gradient_scales(
        net64, lambda m: compute_loss(m(batch64["images"], batch64["masks"], normals=True), batch64, cfg)[0])
    names = [n for n, _ in net.named_parameters()]
    gradients_check(names, [ddp["grads"][n] for n in names], [grads[n].grad for n in names], g64, terms)
    assert sum(float(g.abs().sum()) for g in ddp["grads"].values()) > 0
    # without the global-count weighting the means would differ: the test can tell
    per_rank = [compute_loss(net(batch["images"][i:i + 1], batch["masks"][i:i + 1], normals=True),
                             {k: (v[i:i + 1] if isinstance(v, torch.Tensor) else v) for k, v in batch.items()},
                             cfg)[1]["conf"] for i in range(2)]
    assert abs(float(sum(per_rank) / 2 - parts["conf"])) > 1e-4
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert ckpt["step"] == 2 and ckpt["extra"]["world_size"] == 2


# ---- runs are never lost or silently changed (issue 16) -----------------------------------------

def test_resumed_log_equals_the_uninterrupted_one_with_partial_windows(tmp_path):
    # log_every 3, stopped at step 4 (inside a window) and resumed to 7: the log rows (and their
    # averages) must be those of one run of 7 steps — no extra row at 4, no window of one step
    common = dict(batch_size=1, loss="conf", val_scenes=1, val_every=3, ckpt_every=0, log_every=3, **TINY)
    full = train(TrainConfig(out=str(tmp_path / "full"), steps=7, **common))
    train(TrainConfig(out=str(tmp_path / "part"), steps=4, **common))
    resumed = train(TrainConfig(out=str(tmp_path / "part"), steps=7, resume="auto", **common))

    def rows(path):
        keep = ("kind", "step", "loss", "conf", "mae", "rms", "auc_conf")
        return [{k: r[k] for k in keep if k in r} for r in map(json.loads, open(path / "metrics.jsonl"))]

    assert rows(tmp_path / "part") == rows(tmp_path / "full")
    steps = [(r["kind"], r["step"]) for r in rows(tmp_path / "full")]
    assert steps == [("val", 0), ("train", 3), ("val", 3), ("train", 6), ("val", 6), ("train", 7), ("val", 7)]
    assert resumed["last_val"] == full["last_val"]


def test_resume_refuses_a_model_file_and_a_fresh_run_refuses_an_old_folder(tmp_path):
    common = dict(batch_size=1, loss="conf", val_scenes=0, ckpt_every=0, log_every=1, **TINY)
    train(TrainConfig(out=str(tmp_path), steps=1, **common))
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    with pytest.raises(ValueError, match="model.pt: no optimiser state"):
        train(TrainConfig(out=str(tmp_path), steps=2, resume=str(tmp_path / "model.pt"), **common))
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train(TrainConfig(out=str(tmp_path), steps=2, **common))
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == before  # nothing rewritten


def test_a_failing_final_validation_loses_no_weights(tmp_path, monkeypatch):
    import fastsweep.train.loop as loop

    def broken(*a, **k):
        raise RuntimeError("validation broke")

    monkeypatch.setattr(loop, "validate", broken)
    with pytest.raises(RuntimeError, match="validation broke"):
        train(TrainConfig(out=str(tmp_path), steps=2, batch_size=1, loss="conf", val_scenes=1, val_every=0,
                          ckpt_every=0, log_every=1, **TINY))
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 2
    assert load_checkpoint(tmp_path / "model.pt")["step"] == 2


def test_a_non_finite_loss_stops_naming_the_step_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    import fastsweep.train.loop as loop

    real = loop.train_step

    def poisoned(net, optimizer, batch, cfg, dist=None):
        parts = real(net, optimizer, batch, cfg, dist)
        if optimizer.state and len(optimizer.state) and getattr(poisoned, "n", 0) >= 2:
            parts = {k: v * float("nan") for k, v in parts.items()}
        poisoned.n = getattr(poisoned, "n", 0) + 1
        return parts

    monkeypatch.setattr(loop, "train_step", poisoned)
    with pytest.raises(FloatingPointError, match="up to 3"):
        train(TrainConfig(out=str(tmp_path), steps=4, batch_size=1, loss="conf", val_scenes=0, ckpt_every=2,
                          log_every=1, **TINY))
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 2  # the last good one, not overwritten


# ---- no checkpoint keeps a non-finite run (issue 24.4) ------------------------------------------

def _poison_at(monkeypatch, call, what):
    """Replace the loop's step so that its ``call``-th call (0-based) goes wrong after the real
    step: ``what="loss"`` reports a NaN loss, ``"weights"`` leaves a NaN weight behind a finite
    loss (the update itself went wrong, which only the next step's loss would show)."""
    import fastsweep.train.loop as loop

    real, calls = loop.train_step, []

    def step(net, optimizer, batch, cfg, dist=None):
        parts = real(net, optimizer, batch, cfg, dist)
        if len(calls) == call:
            if what == "loss":
                parts = {k: v * float("nan") for k, v in parts.items()}
            else:
                with torch.no_grad():
                    next(net.parameters()).view(-1)[0] = float("nan")
        calls.append(1)
        return parts

    monkeypatch.setattr(loop, "train_step", step)


def _all_finite(ckpt):
    return all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())


@pytest.mark.parametrize("what, log_every, says", [
    # a log row every 10 steps, a checkpoint every step: step 3's NaN loss must stop the run at
    # step 3's checkpoint, not be written into it (and the next) unchecked
    ("loss", 10, r"loss: nan in the steps up to 3 .*the last checkpoint, step 2, is kept"),
    # step 3's loss is finite, its update leaves a NaN weight: checkpoint 3 must not be written
    ("weights", 1, r"weights: .* is not finite after step 3.*the last checkpoint, step 2, is kept"),
])
def test_no_checkpoint_keeps_a_non_finite_step(what, log_every, says, tmp_path, monkeypatch):
    _poison_at(monkeypatch, 2, what)
    with pytest.raises(FloatingPointError, match=says):
        train(TrainConfig(out=str(tmp_path), steps=4, batch_size=1, loss="conf", val_scenes=0, ckpt_every=1,
                          log_every=log_every, **TINY))
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert ckpt["step"] == 2 and _all_finite(ckpt)
    assert not (tmp_path / "model.pt").exists()
    rows = [json.loads(x) for x in open(tmp_path / "metrics.jsonl")]
    assert all(math.isfinite(r["loss"]) for r in rows) and len(rows) == (3 if log_every == 1 else 0)


def test_the_end_of_a_run_keeps_no_non_finite_weights(tmp_path, monkeypatch):
    # no checkpoint during the run: the last step's update goes wrong, the end must not save it
    _poison_at(monkeypatch, 1, "weights")
    with pytest.raises(FloatingPointError, match=r"after step 2.*no checkpoint of this run was written"):
        train(TrainConfig(out=str(tmp_path), steps=2, batch_size=1, loss="conf", val_scenes=0, ckpt_every=0,
                          log_every=1, **TINY))
    assert not (tmp_path / "checkpoint.pt").exists() and not (tmp_path / "model.pt").exists()


def test_an_out_that_is_a_file_is_refused_before_any_work(tmp_path, monkeypatch):
    import fastsweep.train.loop as loop

    def trip(*a, **k):
        raise AssertionError("work started before --out was checked")

    monkeypatch.setattr(loop, "Run", trip)
    text = tmp_path / "notes.txt"
    text.write_text("a file\n")
    for out in (text, text / "run"):
        with pytest.raises(NotADirectoryError, match=f"out: {text} is a file, not a folder"):
            train(TrainConfig(out=str(out), **TINY))


# ---- resume lands where it belongs and keeps the run as it was (issues 24.5, 24.6) ---------------

def _mtimes(folder):
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}


def test_resume_refuses_another_runs_folder_and_carries_the_history_into_an_empty_one(tmp_path):
    common = dict(batch_size=1, loss="conf", val_scenes=0, ckpt_every=0, log_every=1, **TINY)
    b, a, c = tmp_path / "b", tmp_path / "a", tmp_path / "c"
    train(TrainConfig(out=str(b), steps=2, **common))
    train(TrainConfig(out=str(a), steps=1, seed=1, **common))
    before_a, before_b = _mtimes(a), _mtimes(b)
    with pytest.raises(FileExistsError) as e:
        train(TrainConfig(out=str(a), steps=3, resume=str(b / "checkpoint.pt"), **common))
    assert str(a) in str(e.value) and str(b) in str(e.value) and "another training run" in str(e.value)
    assert _mtimes(a) == before_a  # run A untouched
    moved = train(TrainConfig(out=str(c), steps=3, resume=str(b / "checkpoint.pt"), **common))
    assert _mtimes(b) == before_b  # resuming elsewhere leaves the source run as it was
    rows = [json.loads(x) for x in open(c / "metrics.jsonl")]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3]
    assert load_checkpoint(c / "checkpoint.pt")["step"] == 3
    # the same as resuming B in place
    here = train(TrainConfig(out=str(b), steps=3, resume="auto", **common))
    assert losses_of(moved) == losses_of(here)
    _same_state(load_checkpoint(c / "checkpoint.pt")["state_dict"], load_checkpoint(b / "checkpoint.pt")["state_dict"])


def _older_checkpoint(path, *dropped):
    """The checkpoint as a fastsweep without the ``dropped`` run fields would have written it."""
    ckpt = torch.load(path, weights_only=True)
    for name in dropped:
        del ckpt["extra"]["train_config"][name]
    torch.save(ckpt, path)


def test_resume_keeps_the_run_fields_and_refuses_a_flag_that_conflicts(tmp_path, capsys):
    out = tmp_path / "run"
    train(TrainConfig(out=str(out), steps=1, batch_size=1, loss="conf", val_scenes=0, ckpt_every=0, log_every=1,
                      **TINY))
    _older_checkpoint(out / "checkpoint.pt", "in_channels", "transfer")
    before = _mtimes(out)
    for flags, says in ((["--in-channels", "3"], "--in-channels: the run being resumed has 1, the command gives 3"),
                        (["--no-transfer"], "--no-transfer: the run being resumed has transfer=True, the command "
                                            "gives transfer=False"),
                        (["--base-channels", "2", "--seed", "5"], "--seed: the run being resumed has 0, the command "
                                                                   "gives 5")):
        capsys.readouterr()
        assert main(["--out", str(out), "--resume", "--steps", "2", "--no-progress"] + flags) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
        assert "--base-channels" not in err[0]  # given, but the run's own value: no conflict
    assert _mtimes(out) == before
    # from Python, a value other than the default counts as given
    with pytest.raises(ValueError, match="--base-channels: the run being resumed has 2, the command gives 3"):
        train(TrainConfig(out=str(out), steps=2, resume="auto", **{**TINY, "base_channels": 3}))
    # without them the run goes on with the defaults its fields had when it was written
    r = train(TrainConfig(out=str(out), steps=2, resume="auto", progress=False))
    assert r["step"] == 2
    cfg = load_checkpoint(out / "checkpoint.pt")["extra"]["train_config"]
    assert cfg["in_channels"] == 1 and cfg["transfer"] is True and cfg["base_channels"] == 2


# ---- a run shows what it is doing (issue 25.3) --------------------------------------------------

def test_a_run_shows_each_phase_and_moves_the_bar_every_step(tmp_path, capsys):
    # a log row only every 10 steps: the bar must still move (with the loss) at every one of the 3
    train(TrainConfig(out=str(tmp_path), steps=3, batch_size=1, loss="conf", val_scenes=1, val_every=3,
                      ckpt_every=0, log_every=10, **{**TINY, "progress": True}))
    err = capsys.readouterr().err
    lines = [x for x in err.replace("\r", "\n").splitlines() if x.strip()]

    def first(text):
        return next(i for i, x in enumerate(lines) if text in x)

    assert "fastsweep train: paper network C=2, D=32, output 64x32" in lines[0]
    assert first("rendering 1 held-out synthetic scenes") < first("validating at step 0") \
        < first("validation at step 0: MAE") < first("1/3") < first("2/3") < first("3/3") \
        < first("validation at step 3: MAE")
    for n in (1, 2, 3):
        assert re.search(rf"{n}/3 .*loss=\d", err), f"no loss on the bar at step {n}"


def test_the_command_ends_with_a_summary_and_keeps_the_json_in_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["--out", str(out), "--steps", "2", "--batch-size", "1", "--loss", "conf", "--base-channels", "2",
                 "--num-indices", "32", "--size", "64x32", "--image-scale", "0.05", "--val-scenes", "1",
                 "--log-every", "1", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert not text.lstrip().startswith("{") and len(text.strip().splitlines()) <= 6
    assert re.match(r"fastsweep train: steps 1-2 in [\d.]+ s, [\d.]+ scenes/s; loss [\d.]+ at step 2", text)
    assert "validation (1 held-out synthetic scenes, step 2): MAE" in text and "model.pt" in text
    summary = json.load(open(out / "summary.json"))
    assert summary["step"] == 2 and summary["model"] == str(out / "model.pt") and "mae" in summary["last_val"]


# ---- fine-tuning from weights: train --init (issue 26.2) ----------------------------------------

def _start_of(monkeypatch):
    """Record the network's state and the optimiser's at the run's first step."""
    import fastsweep.train.loop as loop

    real, seen = loop.train_step, {}

    def step(net, optimizer, batch, cfg, dist=None):
        if not seen:
            seen.update(state={k: v.clone() for k, v in net.state_dict().items()},
                        optimizer=len(optimizer.state), net=net)
        return real(net, optimizer, batch, cfg, dist)

    monkeypatch.setattr(loop, "train_step", step)
    return seen


def _learnt_equal(state, weights, keys):
    for k in keys:
        assert torch.equal(state[k], weights[k]), k


def test_init_from_a_checkpoint_or_model_starts_a_new_run_with_its_network(tmp_path, monkeypatch):
    from fastsweep.checkpoint import learnt_keys

    src = tmp_path / "src"
    train(TrainConfig(out=str(src), steps=2, batch_size=1, loss="conf", val_scenes=0, ckpt_every=0, log_every=1,
                      **TINY))
    source = load_checkpoint(src / "checkpoint.pt")
    for name in ("checkpoint.pt", "model.pt"):
        seen = _start_of(monkeypatch)
        out = tmp_path / f"from_{name}"
        # no network flags: C=2, D=32, 64x32 come from the weights
        r = train(TrainConfig(out=str(out), init=str(src / name), steps=1, batch_size=1, loss="conf",
                              image_scale=0.05, val_scenes=0, log_every=1, progress=False))
        net = seen["net"]
        assert (net.base_channels, net.num_indices, net.size) == (2, 32, (32, 64))
        _learnt_equal(seen["state"], source["state_dict"], learnt_keys(net))
        assert seen["optimizer"] == 0  # a fresh optimiser, no momentum carried
        assert r["step"] == 1 and [s for s, _ in losses_of(r)] == [1]  # step 0, a log of its own
        ckpt = load_checkpoint(out / "checkpoint.pt")
        assert ckpt["step"] == 1 and ckpt["extra"]["init"]["kind"] == "fastsweep checkpoint"
        assert json.load(open(out / "config.json"))["init"]["path"] == str(src / name)


def test_init_for_another_rig_rebuilds_the_sweep(tmp_path, monkeypatch):
    from conftest import sample_config
    from fastsweep.checkpoint import learnt_keys

    config = sample_config("sunny_single")
    src = tmp_path / "src"
    train(TrainConfig(out=str(src), steps=1, batch_size=1, loss="conf", val_scenes=0, ckpt_every=0, log_every=1,
                      **TINY))
    seen = _start_of(monkeypatch)
    train(TrainConfig(out=str(tmp_path / "ft"), init=str(src / "model.pt"), rig=str(config), steps=1, batch_size=1,
                      loss="conf", image_scale=0.05, val_scenes=0, log_every=1, progress=False))
    source = load_checkpoint(src / "model.pt")["state_dict"]
    _learnt_equal(seen["state"], source, learnt_keys(seen["net"]))
    assert seen["net"].min_depth == 1.65 and not torch.equal(seen["state"]["sweep.cameras"], source["sweep.cameras"])
    assert seen["net"].rig.to_dict() == fastsweep.Rig.from_omnimvs_config(config).scaled(0.05).to_dict()


def test_init_from_a_shipped_model_by_name(tmp_path, monkeypatch):
    from fastsweep.checkpoint import learnt_keys
    from fastsweep.models import weights_path

    seen = _start_of(monkeypatch)
    # the output size may differ from the weights' (256x64): the sweep is rebuilt for it
    r = train(TrainConfig(out=str(tmp_path), init="omnimvs_c4_synthetic", size=(32, 64), steps=1, batch_size=1,
                          image_scale=0.05, val_scenes=0, log_every=1, progress=False))
    net = seen["net"]
    assert (net.base_channels, net.num_indices, net.size, net.normals) == (4, 32, (32, 64), True)
    _learnt_equal(seen["state"], load_checkpoint(weights_path())["state_dict"], learnt_keys(net))
    assert r["init"]["kind"] == "shipped model" and r["step"] == 1


def _omnimvs_snapshot(path, C=2, **kw):
    from test_nn import official_state_dict

    sd = official_state_dict(C, **kw)
    torch.save({"CH": C, "net_state_dict": {f"module.{k}": v for k, v in sd.items()}}, path)  # DataParallel's
    return sd


def test_init_from_omnimvs_weights(tmp_path, monkeypatch):
    from fastsweep.checkpoint import learnt_keys
    from fastsweep.models import convert_omnimvs

    snap = tmp_path / "omnimvs_tiny.pt"
    sd = _omnimvs_snapshot(snap)
    seen = _start_of(monkeypatch)
    # D is not in OmniMVS's weights (192 by default): the command may choose it
    r = train(TrainConfig(out=str(tmp_path / "ft"), init=str(snap), loss="ent", num_indices=32, size=(32, 64),
                          steps=1, batch_size=1, image_scale=0.05, val_scenes=0, log_every=1, progress=False))
    net = seen["net"]
    assert (net.variant, net.base_channels, net.in_channels, net.normals) == ("omnimvs", 2, 1, False)
    _learnt_equal(seen["state"], convert_omnimvs(sd), learnt_keys(net))
    assert r["init"]["kind"] == "OmniMVS snapshot" and r["step"] == 1
    # OmniMVS has no normal head for the default loss to train
    with pytest.raises(ValueError, match=r"--init .*omnimvs_tiny.pt \(OmniMVS snapshot, variant omnimvs\): loss: "
                                         r"'conf\+normal' needs the normal head"):
        train(TrainConfig(out=str(tmp_path / "x"), init=str(snap), num_indices=32, size=(32, 64), progress=False))


def test_init_refuses_another_network_naming_both(tmp_path, capsys):
    src = tmp_path / "src"
    train(TrainConfig(out=str(src), steps=1, batch_size=1, loss="conf", val_scenes=0, ckpt_every=0, log_every=1,
                      **TINY))
    snap = tmp_path / "omnimvs_tiny.pt"
    _omnimvs_snapshot(snap)
    cases = ((["--init", str(src / "model.pt"), "--base-channels", "4"],
              "--base-channels: the --init weights (" + str(src / "model.pt") + ", fastsweep checkpoint) have 2, "
              "the command gives 4"),
             # given with the default's value: still a conflict
             (["--init", str(src / "model.pt"), "--num-indices", "96"], "have 32, the command gives 96"),
             (["--init", str(src / "model.pt"), "--variant", "omnimvs", "--loss", "conf"],
              "--variant: the --init weights"),
             (["--init", str(src / "model.pt"), "--in-channels", "3"], "--in-channels: the --init weights"),
             (["--init", str(src / "model.pt"), "--no-transfer"], "have transfer=True, the command gives transfer=False"),
             (["--init", str(snap), "--loss", "ent", "--base-channels", "8"],
              "(" + str(snap) + ", OmniMVS snapshot) have 2, the command gives 8"),
             (["--init", str(src / "model.pt"), "--resume"], "not allowed with argument"))
    for flags, says in cases:
        capsys.readouterr()
        try:
            rc = main(["--out", str(tmp_path / "new"), "--steps", "1", "--no-progress"] + flags)
        except SystemExit as e:
            rc = e.code
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and says in err[0], (flags, err)
        assert not (tmp_path / "new").exists()
    # weights of a 3-camera network for the 4 cameras of the run's rig
    from fastsweep.checkpoint import save_checkpoint
    from fastsweep.nn import OmniMVSNet

    rig = synthetic.default_rig(0.05)
    three = fastsweep.Rig(rig.cameras[:3], rig.poses[:3], min_depth=1.0)
    path = save_checkpoint(tmp_path / "three.pt", OmniMVSNet(three, base_channels=2, num_indices=32, size=(32, 64)))
    with pytest.raises(ValueError, match=r"--init: .*three.pt was trained for 3 cameras, the run's rig has 4"):
        train(TrainConfig(out=str(tmp_path / "new"), init=str(path), loss="conf", image_scale=0.05, progress=False))


def test_dataset_batches_skip_the_ground_truth_as_read(tmp_path):
    """Training stacks the maps fitted to the output grid; the GT files as read may differ in
    shape between frames (collate refuses to stack those), and training never reads them."""
    from fastsweep.train.sources import DatasetSource

    h, w, H, W = 6, 8, 4, 16

    def item(i, gt_rows):
        return {"images": torch.rand(4, 3, h, w), "masks": torch.zeros(4, h, w, dtype=torch.bool),
                "gt_index": torch.rand(H, W), "valid": torch.ones(H, W, dtype=torch.bool),
                "gt_normals": torch.rand(3, H, W), "gt_inverse_depth": torch.rand(gt_rows, W), "name": str(i)}

    src = DatasetSource.__new__(DatasetSource)
    src.cfg, src.dist, src.device, src._perms = TrainConfig(out=str(tmp_path)), Dist(), torch.device("cpu"), {}
    src.ds = [item(0, 4), item(1, 8)]
    b = src.batch(0, 2)
    assert tuple(b["gt_index"].shape) == (2, H, W) and b["gt_inverse_depth"] is None
