"""Launching a Triton kernel with a tile chosen once per problem key.

``triton.autotune`` re-does its bookkeeping on every call (argument dicts, key, config kwargs):
about 13 µs of host time per launch on the H100 machine, against 19 µs of GPU time for the
batch-1 forward (bench/RESULTS.md, run 5). :class:`Tuned` times the candidates once per key from
CUDA-graph replays (host-bound eager timings pick at random at these sizes) and afterwards
launches the plain JIT kernel with the winner.

Under ``TRITON_INTERPRET=1`` it launches a fixed small tile, so the interpreter tests cross
several tiles and chunks. :meth:`Tuned.forcing` launches a given tile instead, anywhere: the tests
and the GPU check run every candidate through the same path.
"""

from __future__ import annotations

import contextlib
import os
from typing import Callable, Sequence

import torch
from triton.runtime.errors import OutOfResources, PTXASError

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"


class Tuned:
    """A ``@triton.jit`` kernel plus candidate tiles ``{"BLOCK_P": .., "BLOCK_D": .., "num_warps": ..}``.

    ``grid(cfg)`` maps a tile to the launch grid; ``key`` is anything hashable that decides the
    best tile (shapes, flags, dtype, layout). The device is added here, from the first tensor in
    ``args`` (two different cards in one process each get their own choice): ``cache`` maps
    ``(device index, key)`` to the chosen tile, for reports.
    """

    def __init__(self, kernel, configs: Sequence[dict], interpret_config: dict):
        self.kernel = kernel
        self.configs = [dict(c) for c in configs]
        self.interpret_config = dict(interpret_config)
        self.cache: dict = {}
        self._forced = None

    def __call__(self, key, grid: Callable[[dict], tuple], args: tuple, flags: dict) -> None:
        cfg = self._forced
        if cfg is None:
            if INTERPRET:
                cfg = self.interpret_config
            else:
                key = (_device_index(args), key)
                cfg = self.cache.get(key)
                if cfg is None:
                    cfg = self._choose(key, grid, args, flags)
        self._launch(cfg, grid, args, flags)

    @contextlib.contextmanager
    def forcing(self, cfg: dict):
        """Launch ``cfg`` (any tile, candidate or not) inside the ``with`` block, tuned or not."""
        prev, self._forced = self._forced, dict(cfg)
        try:
            yield
        finally:
            self._forced = prev

    def _launch(self, cfg, grid, args, flags):
        self.kernel[grid(cfg)](*args, **flags, **cfg)

    def _choose(self, key, grid, args, flags) -> dict:
        if len(self.configs) == 1 or (torch.cuda.is_available() and torch.cuda.is_current_stream_capturing()):
            # no timing inside someone else's graph capture: run the first tile, decide later
            return self.configs[0]
        from triton.testing import do_bench_cudagraph

        best, best_ms = None, float("inf")
        for cfg in self.configs:
            try:
                self._launch(cfg, grid, args, flags)  # compiles; too many registers raises here
                ms = do_bench_cudagraph(lambda: self._launch(cfg, grid, args, flags), rep=20,
                                        return_mode="median")
            except (OutOfResources, PTXASError):
                continue
            if ms < best_ms:
                best, best_ms = cfg, ms
        if best is None:
            raise RuntimeError(f"{self.kernel.__name__}: no candidate tile fits this GPU for key {key}")
        self.cache[key] = best
        return best


def _device_index(args) -> int:
    for a in args:
        if isinstance(a, torch.Tensor):
            return a.get_device()  # −1 on the CPU; a plain int, cheaper than a torch.device
    return -1
