"""The ``fastsweep`` command line: ``fastsweep demo [...]`` (also ``python -m fastsweep demo``)."""

from __future__ import annotations

import sys


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: fastsweep demo [--data DIR] [--size WxH] [--num-indices D] [--device DEV] [--out DIR]\n\n"
              "commands:\n  demo    classical omnidirectional plane sweep on the embedded synthetic scene\n"
              "          (or an OmniMVS capture with --data); `fastsweep demo --help` for options\n"
              "  train   train OmniMVSNet on fresh synthetic scenes or an OmniMVS dataset; `fastsweep train --help`")
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "demo":
        from .demo import main as demo_main

        return demo_main(rest)
    if cmd == "train":
        from .train import main as train_main

        return train_main(rest)
    print(f"fastsweep: unknown command {cmd!r} (expected 'demo' or 'train')", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
