"""The ``fastsweep`` command line (also ``python -m fastsweep``): one entry point, four commands.

Each command's options live with its module in :mod:`fastsweep.commands` (``fastsweep <command>
--help``); this file only dispatches, importing the command's module when it runs, so ``fastsweep
demo`` never imports the training code and ``fastsweep --help`` imports no torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
        prog="fastsweep",
        description="Fast spherical-sweep ops for wide-baseline omnidirectional stereo, and the paper's network.",
        epilog="`fastsweep <command> --help` lists a command's options.")
    sub = ap.add_subparsers(dest="command", metavar="{" + ",".join(COMMANDS) + "}", title="commands")
    for name, (_, text) in COMMANDS.items():
        # the command's own parser reads everything after its name, --help included
        p = sub.add_parser(name, help=text, add_help=False)
        p.add_argument("args", nargs=argparse.REMAINDER)
    return ap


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
    ap.error(f"unknown command {argv[0]!r} (choose from {', '.join(COMMANDS)})")


if __name__ == "__main__":
    raise SystemExit(main())
