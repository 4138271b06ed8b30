"""What the four commands share: argument types that check ranges while parsing, a parser whose
errors are one line, and :func:`run`, which turns the errors a user can cause into one line on
stderr and a non-zero exit (never a traceback).

Nothing here imports torch at module level, so ``fastsweep <command> --help`` answers at once.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import traceback

__all__ = ["CommandError", "ArgumentParser", "run", "positive_int", "nonnegative_int", "positive_float",
           "nonnegative_float", "probability", "size_wh", "seed", "use_threads", "device", "existing_dir",
           "existing_path", "capture_folder", "output_folder", "given_options", "frames_text", "pick_frames",
           "resolve_device", "DEBUG_ENV", "SEED_LIMIT"]

# set to 1 for the full traceback of an unexpected error
DEBUG_ENV = "FASTSWEEP_TRACEBACK"
# seeds are 0 <= seed < 2**29: the range fastsweep.data.training_seeds numbers a run's scenes in
# (kept here as a number: parsing a seed must not import torch)
SEED_LIMIT = 1 << 29


class CommandError(Exception):
    """A user's mistake that a command reports in one line (exit status 2)."""


class _Formatter(argparse.HelpFormatter):
    """Adds ``(default: X)`` where the help text does not already say its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        # identity, not ==: a default of 0 (--seed) equals False and must still be shown
        if ("default" in text or action.default is None or action.default is False
                or action.default is argparse.SUPPRESS or action.nargs == 0):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: argument --x: ...``, exit 2), the defaults in the
    help and, unless ``threads_option=False``, the ``--threads`` every command takes (:func:`run`
    applies it); ``examples``, a block of command lines, ends the help as written (not
    re-wrapped)."""

    def __init__(self, *args, examples: str | None = None, threads_option: bool = True, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)
        self.examples = examples
        if threads_option:
            self.add_argument("--threads", type=positive_int, default=None, metavar="N",
                              help="CPU threads for torch (default: OMP_NUM_THREADS, else one per core)")

    def format_help(self):
        text = super().format_help()
        return text + ("\nexamples:\n" + self.examples.rstrip("\n") + "\n" if self.examples else "")

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _number(kind, text: str, what: str):
    try:
        v = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if isinstance(v, float) and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    v = _number(int, text, "a positive integer")
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def nonnegative_int(text: str) -> int:
    v = _number(int, text, "an integer >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def positive_float(text: str) -> float:
    v = _number(float, text, "a positive number")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def nonnegative_float(text: str) -> float:
    v = _number(float, text, "a finite number >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def probability(text: str) -> float:
    v = _number(float, text, "a number in [0, 1]")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return v


def size_wh(text: str):
    """``WxH`` (e.g. ``640x160``) -> ``(H, W)``, both positive."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH such as 640x160, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"expected a positive width and height, got {text!r}")
    return (h, w)


def seed(text: str) -> int:
    """A random seed: an integer in ``[0, SEED_LIMIT)``, the same range for every command."""
    v = _number(int, text, "an integer in [0, 2**29 - 1]")
    if not 0 <= v < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2**29 - 1], got {text!r}")
    return v


def use_threads(n) -> None:
    """Run torch's CPU ops on ``n`` threads (None: leave the count alone). Before torch is
    imported the count goes in ``OMP_NUM_THREADS``, which OpenMP and torch read once when they
    load (so no torch import is paid for it); after, ``torch.set_num_threads``."""
    if n is None:
        return
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(int(n))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(n))


def device(text: str) -> str:
    """``auto``, ``cpu``, ``cuda`` or ``cuda:N``; a CUDA device must exist in this build."""
    name = str(text).strip().lower()
    if name in ("auto", "cpu"):
        return name
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        import torch

        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"{text!r}: this PyTorch build has no CUDA device (use cpu)")
        if ":" in name and int(name[5:]) >= torch.cuda.device_count():
            raise argparse.ArgumentTypeError(f"{text!r}: there are {torch.cuda.device_count()} CUDA devices")
        return name
    raise argparse.ArgumentTypeError(f"expected auto, cpu, cuda or cuda:N, got {text!r}")


def existing_dir(text: str) -> str:
    if not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text}: no such folder")
    return text


def existing_path(text: str) -> str:
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(f"{text}: no such file or folder")
    return text


def capture_folder(flag: str, path: str) -> str:
    """The folder of an OmniMVS-format capture given as the folder or its ``config.yaml``;
    ``CommandError`` naming ``flag`` when it does not exist or holds no ``config.yaml``."""
    if not os.path.exists(path):
        raise CommandError(f"{flag}: {path}: no such file or folder")
    root = os.path.dirname(os.path.abspath(path)) if os.path.isfile(path) else path
    if not os.path.isfile(os.path.join(root, "config.yaml")):
        raise CommandError(f"{flag}: {root} has no config.yaml (an OmniMVS-format capture needs one)")
    return root


def output_folder(path: str, flag: str = "--out") -> str:
    """``path`` if a folder can be made there (it is one, or nothing is there and the nearest
    existing folder above is a folder) and written in: checked before any work, with no torch
    import; ``CommandError`` naming ``flag`` otherwise. Creates nothing."""
    if not str(path).strip():
        raise CommandError(f"{flag}: expected a folder name, got {path!r}")
    if os.path.exists(path) and not os.path.isdir(path):
        raise CommandError(f"{flag}: {path} exists and is not a folder")
    above = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    while not os.path.exists(above):
        above = os.path.dirname(above)
    if not os.path.isdir(above):
        raise CommandError(f"{flag}: {above} is a file, so {path} cannot be a folder")
    if not os.access(above, os.W_OK | os.X_OK):
        raise CommandError(f"{flag}: no permission to write in {above}")
    return path


def given_options(parser: argparse.ArgumentParser, argv) -> set:
    """The destinations that ``argv`` sets on ``parser`` (an option given with its default value
    counts; not for ``append`` options), less ``threads``: every command's ``--threads``, which
    :func:`run` applies and no command's own configuration holds. A namespace whose every
    destination holds a marker is parsed into: argparse fills in defaults only where nothing is
    set, so a marker left is an option not given."""
    unset = object()
    dests = vars(parser.parse_args(argv))
    parsed = parser.parse_args(argv, namespace=argparse.Namespace(**{d: unset for d in dests}))
    return {d for d, v in vars(parsed).items() if v is not unset} - {"threads"}


def frames_text(frames) -> str:
    """``[1, 2, 3, 7]`` -> ``"1-3, 7"``; long lists keep their first and last runs."""
    runs = []
    for f in frames:
        if runs and f == runs[-1][1] + 1:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs]
    if len(parts) > 8:
        parts = parts[:4] + [f"... ({len(frames)} frames in all)"] + parts[-2:]
    return ", ".join(parts)


def pick_frames(flag: str, have, wanted) -> list:
    """Positions in ``have`` (a capture's frame numbers) of the frames ``wanted`` (None: every
    frame); ``CommandError`` naming ``flag``, the frames that are missing and the frames the
    capture has otherwise."""
    have = list(have)
    if wanted is None:
        return list(range(len(have)))
    where = {f: i for i, f in enumerate(have)}
    absent = [f for f in wanted if f not in where]
    if absent:
        missing = (f"frame {absent[0]} is" if len(absent) == 1 else
                   f"frames {', '.join(str(f) for f in absent)} are")
        raise CommandError(f"{flag}: {missing} not in the capture (it has frame{'s' if len(have) != 1 else ''} "
                           f"{frames_text(have)})")
    return [where[f] for f in wanted]


def resolve_device(name: str):
    """``auto`` -> cuda when available, else cpu, as a ``torch.device``."""
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def run(prog: str, fn, *args) -> int:
    """``fn(*args)`` with the errors a user can cause as one line on stderr: exit status 2 for
    bad input (a :class:`CommandError`, a missing file, a bad value), 1 for anything else (the
    line names the exception; ``FASTSWEEP_TRACEBACK=1`` prints the traceback). A parsed
    namespace first in ``args`` has its ``--threads`` applied (:func:`use_threads`) before ``fn``."""
    if args and isinstance(args[0], argparse.Namespace):
        use_threads(getattr(args[0], "threads", None))
    try:
        rc = fn(*args)
        return 0 if rc is None else int(rc)
    except (CommandError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            PermissionError, ValueError, FloatingPointError) as e:
        if os.environ.get(DEBUG_ENV):
            traceback.print_exc()
        print(f"{prog}: {' '.join(str(e).split()) or type(e).__name__}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - a command never ends in a traceback
        if os.environ.get(DEBUG_ENV):
            traceback.print_exc()
        first = (str(e).strip().splitlines() or [""])[0]
        print(f"{prog}: {type(e).__name__}: {first} (set {DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        return 1


def add_network_options(ap: argparse.ArgumentParser) -> None:
    """``--device``, ``--ops``, ``--amp``: how a trained network runs (eval and predict alike)."""
    ap.add_argument("--device", type=device, default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    ap.add_argument("--ops", choices=("fused", "reference"), default=None,
                    help="override the checkpoint's op choice (default: the checkpoint's)")
    ap.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none", help="autocast the network")
