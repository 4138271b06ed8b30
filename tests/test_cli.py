"""Bad input to the four commands: one line on stderr naming the argument or file, a non-zero
exit, and no work done first (the entry points of the work are replaced by tripwires)."""

import json
import pathlib

import pytest
import torch

from fastsweep.cli import main

SAMPLES = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "omnimvs_samples"


@pytest.fixture
def tripwires(monkeypatch):
    """Any of these running means the command started working before it checked its input."""
    import fastsweep.classical
    import fastsweep.evaluate
    import fastsweep.inference
    import fastsweep.synthetic
    import fastsweep.train.loop

    def trip(*a, **k):
        raise AssertionError("work started before the input was checked")

    for mod, name in ((fastsweep.classical, "classical_sweep"), (fastsweep.evaluate, "evaluate"),
                      (fastsweep.inference, "predict_frame"), (fastsweep.synthetic, "make_frame"),
                      (fastsweep.synthetic, "render"), (fastsweep.train.loop, "Run")):
        monkeypatch.setattr(mod, name, trip)


def _files(tmp_path):
    folder = tmp_path / "capture_without_config"
    folder.mkdir()
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint\n")
    run = tmp_path / "old_run"
    run.mkdir()
    (run / "metrics.jsonl").write_text(json.dumps({"kind": "train", "step": 1, "loss": 1.0}) + "\n")
    return {"DIR": str(folder), "TEXT": str(text), "UNDER_TEXT": str(text / "run"), "RUN": str(run), "MISSING": str(tmp_path / "missing"),
            "SUNNY": str(SAMPLES / "sunny_single"), "OUT": str(tmp_path / "out")}


NO_CUDA = not torch.cuda.is_available()

# (argv, what the one line must say); placeholders from _files
CASES = [
    (["demo", "--data", "MISSING"], "missing: no such file or folder"),
    (["demo", "--data", "DIR"], "has no config.yaml"),
    (["demo", "--size", "0x0"], "--size: expected a positive width and height"),
    (["demo", "--size", "320"], "--size: expected WxH"),
    (["demo", "--num-indices", "0"], "--num-indices: expected a positive integer"),
    (["demo", "--num-indices", "1"], "--num-indices: expected at least 2"),
    (["demo", "--scale", "0"], "--scale: expected a positive number"),
    (["demo", "--scale", "-1"], "--scale: expected a positive number"),
    (["demo", "--model", "no_such_model"], "no shipped model 'no_such_model'"),
    (["demo", "--model", "TEXT"], "notes.txt: not a fastsweep checkpoint"),
    (["demo", "--out", "TEXT"], "--out: "),
    (["predict"], "the following arguments are required: --data"),
    (["predict", "--data", "MISSING"], "--data: "),
    (["predict", "--data", "DIR"], "has no config.yaml"),
    (["predict", "TEXT", "--data", "SUNNY"], "notes.txt: not a fastsweep checkpoint"),
    (["predict", "--data", "SUNNY", "--max-depth", "0"], "--max-depth: expected a positive number"),
    (["predict", "--data", "SUNNY", "--min-confidence", "2"], "--min-confidence: expected a number in [0, 1]"),
    (["predict", "--data", "SUNNY", "--frames", "x"], "--frames: expected frame numbers"),
    (["predict", "--data", "SUNNY", "--image-scale", "0"], "--image-scale: expected a positive number"),
    (["predict", "--data", "SUNNY", "--min-depth", "-1"], "--min-depth: expected a positive number"),
    (["predict", "--data", "SUNNY", "--out", "TEXT"], "--out: "),
    (["eval", "--synthetic", "0"], "--synthetic: expected a positive integer"),
    (["eval", "--batch-size", "0"], "--batch-size: expected a positive integer"),
    (["eval", "--frames", "0"], "--frames: expected a positive integer"),
    (["eval", "--data", "MISSING"], "--data: "),
    (["eval", "--data", "SUNNY"], "ground-truth folder not found"),
    (["eval", "--out", "DIR"], "--out: "),
    (["eval", "TEXT"], "notes.txt: not a fastsweep checkpoint"),
    (["eval", "--synthetic", "2", "--data", "SUNNY"], "not allowed with argument"),
    (["train", "--lr", "nan"], "--lr: expected a positive number"),
    (["train", "--lr", "0"], "--lr: expected a positive number"),
    (["train", "--log-every", "0"], "--log-every: expected a positive integer"),
    (["train", "--scene-pool", "0"], "--scene-pool: expected a positive integer"),
    (["train", "--image-scale", "0"], "--image-scale: expected a positive number"),
    (["train", "--momentum", "1", "--out", "OUT"], "momentum: expected a number in [0, 1)"),
    (["train", "--size", "10"], "--size: expected WxH"),
    (["train", "--out", "RUN"], "already holds a training run"),
    (["train", "--out", "OUT", "--resume", "MISSING"], "missing: checkpoint to resume from not found"),
    (["train", "--out", "OUT", "--resume", "TEXT"], "notes.txt: not a fastsweep checkpoint"),
    (["train", "--out", "OUT", "--data", "MISSING"], "missing: dataset folder not found"),
    (["train", "--out", "OUT", "--rig", "MISSING"], "missing: rig config not found"),
    (["train", "--out", "OUT", "--data", "SUNNY", "--image-scale", "0.5"], "image_scale: not supported with data"),
    (["train", "--out", "TEXT"], "--out: "),
    (["train", "--out", "UNDER_TEXT"], "--out: "),
    (["train", "--out", "RUN", "--resume", "TEXT"], "holds another training run"),
    (["train", "--out", "OUT", "--steps", "0"], "--steps: expected a positive integer"),
    (["train", "--out", "OUT", "--init", "MISSING"], "missing: checkpoint not found"),
    (["train", "--out", "OUT", "--init", "TEXT"], "notes.txt: not a fastsweep checkpoint"),
    (["train", "--out", "OUT", "--init", "no_such_model"], "no shipped model 'no_such_model'"),
    (["train", "--out", "OUT", "--init", "TEXT", "--resume"], "not allowed with argument"),
    (["bogus"], "unknown command 'bogus'"),
]
if NO_CUDA:
    CASES += [([cmd, "--device", "cuda"] + extra, "--device: 'cuda': this PyTorch build has no CUDA device")
              for cmd, extra in (("demo", []), ("predict", ["--data", "SUNNY"]), ("eval", []), ("train", []))]


@pytest.mark.parametrize("argv, says", CASES, ids=[" ".join(c[0])[:60] for c in CASES])
def test_bad_input_is_one_line_and_a_nonzero_exit_before_any_work(argv, says, tmp_path, capsys, tripwires):
    files = _files(tmp_path)
    if any(a == "SUNNY" for a in argv) and not SAMPLES.exists():
        pytest.skip("real sample sunny_single not available (../shared absent)")
    argv = [files.get(a, a) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own exit for usage errors
        rc = e.code
    assert rc not in (0, None), f"{argv} exited 0"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, f"{argv}: expected one line, got {err}"
    assert says in err[0], f"{argv}: {err[0]!r} does not say {says!r}"
    assert "Traceback" not in err[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir()), "wrote output"


def test_unexpected_errors_are_one_line_too(monkeypatch, capsys):
    import fastsweep.commands.eval as ev

    def broken(args):
        raise RuntimeError("something deep\nwith a second line")

    monkeypatch.setattr(ev, "evaluate_command", broken)
    assert main(["eval"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fastsweep eval: RuntimeError: something deep (set FASTSWEEP_TRACEBACK=1 for the traceback)"]


def test_every_option_has_help_and_no_doubled_default():
    import argparse
    import importlib

    from fastsweep.cli import COMMANDS

    for name, (module, _) in COMMANDS.items():
        parser = importlib.import_module(module).build_parser()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"{name} {action.option_strings or action.dest}: no help text"
            h = (parser._get_formatter()._get_help_string(action) or "").replace("%(default)s", "X")
            assert h.count("default") <= 1, f"{name} {action.option_strings}: {h!r}"
    # --size shows its default as the user types it (W x H)
    from fastsweep.commands import train

    assert "(default: 640x160)" in " ".join(train.build_parser().format_help().split())


def test_train_refuses_a_file_as_out_before_torch_loads(tmp_path):
    """``train --out FILE`` is the likeliest mistake: answered at once, naming --out (not after
    the set-up, as ``[Errno 17] File exists``)."""
    import subprocess
    import sys

    text = tmp_path / "notes.txt"
    text.write_text("not a folder\n")
    code = ("import sys\nfrom fastsweep.cli import main\nrc = main(sys.argv[1:])\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\nsys.exit(rc)\n")
    for out in (text, text / "run"):
        r = subprocess.run([sys.executable, "-c", code, "train", "--out", str(out)], capture_output=True, text=True,
                           cwd=pathlib.Path(__file__).resolve().parents[1], timeout=120)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines() == [f"fastsweep train: --out: {out} exists and is not a folder"
                                                 if out == text else
                                                 f"fastsweep train: --out: {text} is a file, so {out} cannot be a folder"]
    assert text.read_text() == "not a folder\n"


def test_train_help_shows_the_shipped_models_cpu_recipe():
    """``train --help`` ends with a CPU-sized example: the shipped model's recipe (its
    metadata's train_config), which the README shows too."""
    import shlex

    from fastsweep.commands import train
    from fastsweep.models import model_info

    text = train.build_parser().format_help()
    assert "\nexamples:\n" in text
    line = next(x for x in text.replace("\\\n", " ").splitlines() if "--device cpu" in x)
    argv = shlex.split(line)
    assert argv[:3] == ["OMP_NUM_THREADS=1", "fastsweep", "train"]
    args = train.build_parser().parse_args(argv[3:])
    recipe = model_info().recipe["train_config"]
    for name in ("base_channels", "num_indices", "image_scale", "scene_pool", "loss", "device", "val_every",
                 "ckpt_every", "variant", "in_channels", "batch_size", "lr", "momentum"):
        assert getattr(args, name) == recipe[name], name
    assert list(args.size) == recipe["size"] and args.steps == model_info().meta["step"]
    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert " ".join(argv) in " ".join(readme.replace("\\\n", " ").split())
