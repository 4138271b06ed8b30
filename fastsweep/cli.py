"""The ``fastsweep`` command line (also ``python -m fastsweep``): one entry point, four commands.

Each command's options live with its module in :mod:`fastsweep.commands` (``fastsweep <command>
--help``); this file only dispatches, importing the command's module when it runs, so ``fastsweep
demo`` never imports the training code and ``fastsweep --help`` and ``--version`` import no torch.

Before any torch import it sets ``OMP_WAIT_POLICY=PASSIVE`` (unless the environment already says
otherwise): libgomp, torch's OpenMP, otherwise spins a waiting thread at every parallel region's
end, and on a machine whose cores other processes share the spinning thread takes the core its
partner needs: measured on a loaded 2-core machine, the demo, eval and training ran 4-7x slower on
two threads than on one, and with passive waits as fast as on one (README, *Threads*).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# read once, when torch loads libgomp: it must be in the environment before that
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

DISTRIBUTION = "fastsweep-omni"  # the PyPI name "fastsweep" belongs to an unrelated project
# command -> (module, one-line help)
COMMANDS = {
    "demo": ("fastsweep.commands.demo", "classical omnidirectional plane sweep (or a trained network with --model) on "
                               "the embedded synthetic scene or an OmniMVS capture (--data)"),
    "train": ("fastsweep.commands.train", "train OmniMVSNet with the paper's recipe on synthetic scenes or an "
                                 "OmniMVS-format dataset"),
    "eval": ("fastsweep.commands.eval", "the paper's measures of a checkpoint on a test set, beside the classical sweep"),
    "predict": ("fastsweep.commands.predict", "inverse depth, confidence, normals and a point cloud for every frame of a "
                                     "capture"),
}


def build_parser() -> argparse.ArgumentParser:
    from .commands.args import ArgumentParser

    ap = ArgumentParser(
        prog="fastsweep", threads_option=False,
        description="Fast spherical-sweep ops for wide-baseline omnidirectional stereo, and the paper's network.",
        epilog="`fastsweep <command> --help` lists a command's options.")
    ap.add_argument("--version", action="version", version=version_text())
    sub = ap.add_subparsers(dest="command", metavar="{" + ",".join(COMMANDS) + "}", title="commands")
    for name, (_, text) in COMMANDS.items():
        # the command's own parser reads everything after its name, --help included
        p = sub.add_parser(name, help=text, add_help=False, threads_option=False)
        p.add_argument("args", nargs=argparse.REMAINDER)
    return ap


def version_text() -> str:
    """``fastsweep <version> (<distribution>)``: the installed distribution's version from its
    metadata (no torch import); run from a checkout that is not installed, the package's own."""
    from importlib import metadata

    try:
        return f"fastsweep {metadata.version(DISTRIBUTION)} ({DISTRIBUTION})"
    except metadata.PackageNotFoundError:
        from . import __version__

        return f"fastsweep {__version__} (source checkout, not installed)"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser()
    if not argv:
        ap.print_help()
        return 2
    if argv[0] in COMMANDS:  # forward untouched: argparse would eat a leading '--help' otherwise
        module = importlib.import_module(COMMANDS[argv[0]][0])
        rc = module.main(argv[1:])
        return 0 if rc is None else int(rc)
    if argv[0] in ("-h", "--help"):
        ap.print_help()
        return 0
    if argv[0] == "--version":
        print(version_text())
        return 0
    ap.error(f"unknown command {argv[0]!r} (choose from {', '.join(COMMANDS)})")


if __name__ == "__main__":
    raise SystemExit(main())
