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
    (["demo", "--model", "no_such_model"], "demo: no shipped model 'no_such_model' (shipped models: "),
    (["demo", "--model", "TEXT"], "notes.txt: not a fastsweep checkpoint"),
    (["demo", "--out", "TEXT"], "--out: "),
    (["demo", "--out", "UNDER_TEXT"], "--out: "),
    (["demo", "--out", ""], "--out: expected a folder name"),
    (["demo", "--seed", "-1"], "--seed: expected an integer in [0, 2**29 - 1], got '-1'"),
    (["demo", "--seed", str(2 ** 29)], "--seed: expected an integer in [0, 2**29 - 1]"),
    (["demo", "--threads", "0"], "--threads: expected a positive integer"),
    (["demo", "--frame", "1"], "--frame: picks a frame of a capture; give the capture with --data"),
    (["demo", "--data", "SUNNY", "--frame", "99"], "--frame: frame 99 is not in the capture (it has frame 1)"),
    (["demo", "--data", "SUNNY", "--model", "--frame", "99"], "--frame: frame 99 is not in the capture"),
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
    (["predict", "--data", "SUNNY", "--out", "UNDER_TEXT"], "notes.txt is a file, so "),
    (["predict", "--data", "SUNNY", "--frames", "5", "7-8"], "--frames: frames 5, 7, 8 are not in the capture "
                                                             "(it has frame 1)"),
    (["predict", "no_such_model", "--data", "SUNNY"], "predict: no shipped model 'no_such_model' (shipped models: "),
    (["predict", "--data", "SUNNY", "--threads", "0"], "--threads: expected a positive integer"),
    (["eval", "--synthetic", "0"], "--synthetic: expected a positive integer"),
    (["eval", "--batch-size", "0"], "--batch-size: expected a positive integer"),
    (["eval", "--frames", "0"], "--frames: expected a positive integer"),
    (["eval", "--data", "MISSING"], "--data: "),
    (["eval", "--data", "SUNNY"], "ground-truth folder not found"),
    (["eval", "--out", "DIR"], "--out: "),
    (["eval", "TEXT"], "notes.txt: not a fastsweep checkpoint"),
    (["eval", "--synthetic", "2", "--data", "SUNNY"], "not allowed with argument"),
    (["eval", "--threads", "x"], "--threads: expected a positive integer"),
    (["train", "--lr", "nan"], "--lr: expected a positive number"),
    (["train", "--lr", "0"], "--lr: expected a positive number"),
    (["train", "--log-every", "0"], "--log-every: expected a positive integer"),
    (["train", "--scene-pool", "0"], "--scene-pool: expected a positive integer"),
    (["train", "--image-scale", "0"], "--image-scale: expected a positive number"),
    (["train", "--momentum", "1", "--out", "OUT"], "momentum: expected a number in [0, 1)"),
    (["train", "--size", "10"], "--size: expected WxH"),
    (["train", "--seed", "-1"], "--seed: expected an integer in [0, 2**29 - 1], got '-1'"),
    (["train", "--threads", "0"], "--threads: expected a positive integer"),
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
def test_bad_input_is_one_line_and_a_nonzero_exit_before_any_work(argv, says, tmp_path, capfd, tripwires):
    files = _files(tmp_path)
    if any(a == "SUNNY" for a in argv) and not SAMPLES.exists():
        pytest.skip("real sample sunny_single not available (../shared absent)")
    argv = [files.get(a, a) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own exit for usage errors
        rc = e.code
    assert rc not in (0, None), f"{argv} exited 0"
    # capfd, not capsys: a library's C++ warning (OpenCV's [ WARN ...]) writes to fd 2 directly
    err = capfd.readouterr().err.strip().splitlines()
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


# -- what a newcomer meets besides errors (issue 25) --------------------------------------------
def _python(code: str, env_drop=(), **env):
    """Run ``code`` in a fresh interpreter (this checkout first on the path): ``(rc, stdout,
    stderr)``. ``env_drop``: variables removed from the environment, ``env``: ones set."""
    import os
    import subprocess
    import sys

    root = str(pathlib.Path(__file__).resolve().parents[1])
    e = {k: v for k, v in os.environ.items() if k not in env_drop}
    e.update(env, PYTHONPATH=os.pathsep.join([root] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, cwd=root, timeout=600)
    return p.returncode, p.stdout, p.stderr


# argument mistakes that need no torch: answered before torch is imported (a 3-5 s wait otherwise)
NO_TORCH = [
    ["--version"], ["--help"], ["demo", "--help"], ["demo", "--size", "320"], ["demo", "--num-indices", "1"],
    ["demo", "--seed", "-1"], ["demo", "--threads", "0"], ["demo", "--data", "MISSING"], ["demo", "--data", "DIR"],
    ["demo", "--model", "no_such_model"], ["demo", "--out", "TEXT"], ["demo", "--out", "UNDER_TEXT"],
    ["demo", "--frame", "1"], ["predict"], ["predict", "--data", "MISSING"], ["predict", "--data", "DIR"],
    ["predict", "--data", "DIR", "--frames", "x"], ["predict", "no_such_model", "--data", "DIR"],
    ["eval", "--synthetic", "0"], ["eval", "--out", "DIR"], ["eval", "--data", "MISSING"], ["eval", "no_such_model"],
    ["eval", "--paper-frames"], ["train", "--lr", "nan"], ["train", "--seed", "-1"], ["train", "--size", "10"],
]


def test_argument_mistakes_answer_before_torch_is_imported(tmp_path):
    files = _files(tmp_path)
    cases = [[files.get(a, a) for a in argv] for argv in NO_TORCH]
    code = f"""
import contextlib, io, json, sys
from fastsweep.cli import main
out = []
for argv in {cases!r}:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    out.append([argv, rc, "torch" in sys.modules, err.getvalue()])
print(json.dumps(out))
"""
    rc, stdout, stderr = _python(code)
    assert rc == 0, stderr
    for argv, code_, torch_loaded, err in json.loads(stdout):
        ok = argv[-1] in ("--version", "--help")
        assert (code_ in (0, None)) if ok else code_ == 2, f"{argv}: exit {code_}: {err}"
        assert not torch_loaded, f"{argv}: torch was imported before the answer ({err.strip()})"


def test_version_reads_the_metadata_without_torch(capsys):
    from importlib import metadata

    import fastsweep

    assert main(["--version"]) == 0
    line = capsys.readouterr().out.strip()
    try:
        want = metadata.version("fastsweep-omni")
    except metadata.PackageNotFoundError:  # a checkout that is not installed: the package's own
        want = fastsweep.__version__
    assert line.startswith(f"fastsweep {want} ")


def test_help_is_plain_text_with_every_default_shown():
    import argparse
    import importlib

    from fastsweep.cli import COMMANDS

    for name, (module, _) in COMMANDS.items():
        parser = importlib.import_module(module).build_parser()
        text = parser.format_help()
        for markup in (":mod:", ":func:", ":class:", "``", ":data:"):
            assert markup not in text, f"{name} --help shows Sphinx markup {markup!r}"
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.nargs == 0:
                continue
            if action.default is None or action.default is False:
                continue
            # a default of 0 (--seed) counts: it equals False, and was once left out for that
            assert "default" in formatter._get_help_string(action), \
                f"{name} {action.option_strings}: default {action.default!r} not shown"


def test_seed_range_is_the_training_seeds_range():
    """Every command's --seed is one type, whose range is what the training scenes accept."""
    import argparse

    from fastsweep.commands import args, demo, train
    from fastsweep.data import training_seeds

    for mod in (demo, train):
        (action,) = [a for a in mod.build_parser()._actions if "--seed" in a.option_strings]
        assert action.type is args.seed
    top = args.SEED_LIMIT - 1
    assert args.seed(str(top)) == top and training_seeds(top, 0)
    with pytest.raises(ValueError):
        training_seeds(args.SEED_LIMIT, 0)
    for bad in ("-1", str(args.SEED_LIMIT), "1.5", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            args.seed(bad)


@pytest.mark.parametrize("command, function", [("demo", "demo_command"), ("eval", "evaluate_command"),
                                               ("predict", "predict_command"), ("train", "train_command")])
def test_threads_reach_torch_in_the_command(command, function, monkeypatch, tmp_path):
    import importlib

    from fastsweep.cli import COMMANDS

    module = importlib.import_module(COMMANDS[command][0])
    seen = []
    monkeypatch.setattr(module, function, lambda *a: seen.append(torch.get_num_threads()) or 0)
    before = torch.get_num_threads()
    extra = ["--data", str(tmp_path)] if command == "predict" else []
    try:
        for n in (1, 3):
            assert main([command, "--threads", str(n)] + extra) == 0
    finally:
        torch.set_num_threads(before)
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    assert seen == [1, 3]


def test_threads_is_not_a_training_field():
    """--threads is every command's (run() applies it): train's record of the flags given, which
    resume and --init compare with the run's, leaves it out."""
    from fastsweep.commands import train

    argv = ["--threads", "1", "--out", "x", "--seed", "3"]
    cfg = train.config_from_args(train.build_parser().parse_args(argv), argv)
    assert "threads" not in cfg.given and "seed" in cfg.given


def _torch_import_env(code_after: str) -> str:
    """Python that records the OpenMP variables at the moment torch is first imported, then runs
    ``code_after`` and prints the record as JSON."""
    return f"""
import importlib.abc, json, os, sys
seen = {{}}
class Spy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and not seen:
            seen.update({{k: os.environ.get(k) for k in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}})
        return None
sys.meta_path.insert(0, Spy())
{code_after}
print(json.dumps(seen))
"""


def test_the_command_line_sets_a_passive_wait_before_torch_loads(tmp_path):
    """The collapse on a loaded machine is libgomp spinning at the end of every parallel region:
    the entry point asks for passive waits (and --threads for the count) in the environment
    before torch (and its libgomp) loads; libgomp's own report (OMP_DISPLAY_ENV) confirms it
    took them."""
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint\n")
    code = _torch_import_env("from fastsweep.cli import main\n"
                             f"main(['demo', '--threads', '1', '--model', {str(text)!r}])")
    rc, stdout, stderr = _python(code, env_drop=("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS"),
                                 OMP_DISPLAY_ENV="VERBOSE")
    assert rc == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1]) == {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    assert "not a fastsweep checkpoint" in stderr
    if "OPENMP DISPLAY ENVIRONMENT" in stderr:  # libgomp (torch's CPU build on Linux) reports what it read
        assert "GOMP_SPINCOUNT = '0'" in stderr and "OMP_NUM_THREADS = '1'" in stderr, stderr
    # a user's own choice is kept
    rc, stdout, _ = _python(_torch_import_env("import fastsweep.cli\nimport torch"), OMP_WAIT_POLICY="ACTIVE")
    assert json.loads(stdout.strip().splitlines()[-1])["OMP_WAIT_POLICY"] == "ACTIVE"


def test_the_test_suite_sets_a_passive_wait_before_torch_loads():
    """tests/conftest.py asks for passive waits before its torch import, as the command line
    does: libgomp, started by that import, reports a spin count of 0."""
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    env = {k: v for k, v in __import__("os").environ.items() if k != "OMP_WAIT_POLICY"}
    env["OMP_DISPLAY_ENV"] = "VERBOSE"
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                        "tests/test_readme.py::test_the_readme_has_python_blocks"],
                       capture_output=True, text=True, env=env, cwd=root, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    report = p.stdout + p.stderr
    if "OPENMP DISPLAY ENVIRONMENT" not in report:
        pytest.skip("torch's OpenMP is not libgomp: no report of the wait policy to read")
    assert "GOMP_SPINCOUNT = '0'" in report, report


def test_sizes_read_width_by_height(monkeypatch, capsys):
    """Every size a person reads is W x H, the order --size takes."""
    import fastsweep.pictures
    from fastsweep import synthetic
    from fastsweep.nn import OmniMVSNet

    monkeypatch.setattr(fastsweep.pictures, "write_pictures", lambda *a, **k: [])
    assert main(["demo", "--quiet", "--scale", "0.1", "--size", "64x16", "--num-indices", "8"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    rig = synthetic.default_rig(scale=0.1)
    h, w = rig.cameras[0].image_size
    assert f"4 fisheye images of {w}x{h}" in first and "output 64x16" in first, first
    with pytest.raises(ValueError, match=r"got 250x60 \(W x H, as --size takes it"):
        OmniMVSNet(rig, base_channels=1, num_indices=32, size=(60, 250))
    with pytest.raises(ValueError, match=f"shrinks the {w}x{h} \\(W x H\\) images"):
        rig.scaled(1e-3)


def test_help_and_model_texts_give_image_sizes_w_by_h():
    """The embedded rig's image sizes, wherever --help or a shipped model's description names
    them, read W x H (800x768 at scale 1), never H x W (768x800)."""
    import importlib

    from fastsweep import synthetic
    from fastsweep.cli import COMMANDS
    from fastsweep.models import list_models, model_info

    texts = [importlib.import_module(m).build_parser().format_help() for m, _ in COMMANDS.values()]
    texts += [str(model_info(name)) for name in list_models()]
    for scale in (0.1, 0.25, 0.5, 1.0):
        h, w = synthetic.default_rig(scale=scale).cameras[0].image_size
        for text in texts:
            assert f"{h}x{w}" not in text.replace(" ", ""), f"{h}x{w} (H x W) in: {text[:200]}"


def test_train_size_error_names_the_flag_in_its_order(tmp_path, capsys, monkeypatch):
    import fastsweep.train.loop

    monkeypatch.setattr(fastsweep.train.loop.Run, "loop", lambda self: pytest.fail("training started"))
    rc = main(["train", "--size", "250x60", "--out", str(tmp_path / "run"), "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "got 250x60 (W x H, as --size takes it" in err[0], err[0]


def test_a_missing_capture_frame_names_the_camera_folder_without_opencv_noise(capfd):
    from fastsweep.cameras import Rig, load_omnimvs_images

    cfg = SAMPLES / "sunny_single" / "config.yaml"
    if not cfg.exists():
        pytest.skip("real sample sunny_single not available (../shared absent)")
    with pytest.raises(FileNotFoundError, match=r"cam1/0099\.png: image of camera 1, frame 99 not found"):
        load_omnimvs_images(Rig.from_omnimvs_config(str(cfg)), 99)
    assert capfd.readouterr().err == ""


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
