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
           "nonnegative_float", "probability", "size_wh", "device", "existing_dir", "existing_path", "resolve_device",
           "output_folder", "given_options", "DEBUG_ENV"]

# set to 1 for the full traceback of an unexpected error
DEBUG_ENV = "FASTSWEEP_TRACEBACK"


class CommandError(Exception):
    """A user's mistake that a command reports in one line (exit status 2)."""


class _Formatter(argparse.HelpFormatter):
    """Adds ``(default: X)`` where the help text does not already say its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or action.nargs == 0:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: argument --x: ...``, exit 2) and the defaults in
    the help; ``examples``, a block of command lines, ends the help as written (not re-wrapped)."""

    def __init__(self, *args, examples: str | None = None, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)
        self.examples = examples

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


def output_folder(path: str, flag: str = "--out") -> str:
    """``path`` if a folder can be made there (it is one, or nothing is there and the nearest
    existing folder above is a folder): checked before any work, with no torch import."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise CommandError(f"{flag}: {path} exists and is not a folder")
    above = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(above):
        above = os.path.dirname(above)
    if not os.path.isdir(above):
        raise CommandError(f"{flag}: {above} is a file, so {path} cannot be a folder")
    return path


def given_options(parser: argparse.ArgumentParser, argv) -> set:
    """The destinations that ``argv`` sets on ``parser`` (an option given with its default value
    counts; not for ``append`` options). A namespace whose every destination holds a marker is
    parsed into: argparse fills in defaults only where nothing is set, so a marker left is an
    option not given."""
    unset = object()
    dests = vars(parser.parse_args(argv))
    parsed = parser.parse_args(argv, namespace=argparse.Namespace(**{d: unset for d in dests}))
    return {d for d, v in vars(parsed).items() if v is not unset}


def resolve_device(name: str):
    """``auto`` -> cuda when available, else cpu, as a ``torch.device``."""
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def run(prog: str, fn, *args) -> int:
    """``fn(*args)`` with the errors a user can cause as one line on stderr: exit status 2 for
    bad input (a :class:`CommandError`, a missing file, a bad value), 1 for anything else (the
    line names the exception; ``FASTSWEEP_TRACEBACK=1`` prints the traceback)."""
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
