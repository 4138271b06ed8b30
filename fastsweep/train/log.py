"""The training log: ``metrics.jsonl`` (one JSON object per logged step and per validation), the
window of steps a log row averages, and the progress bar."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Optional

__all__ = ["MetricsLog", "Window", "Progress"]


class MetricsLog:
    """``metrics.jsonl`` of a run: rows in memory (``rows``) and on disk, rank 0 writing.

    A resumed run keeps the rows of the interrupted one up to the step it resumes from, less the
    rows that only the end of a run writes (``"final": true``: the flush of a partial window and
    the last validation), so its log equals an uninterrupted run's. They are read from ``source``
    (the run's own log in the folder it was resumed from) when given, else from ``path``.
    """

    def __init__(self, path: str, resume_step: Optional[int], write: bool, source: Optional[str] = None):
        self.path, self.write_enabled = path, write
        self.rows = []
        source = source or path
        if resume_step is not None and os.path.exists(source):
            with open(source) as fh:
                rows = [json.loads(line) for line in fh if line.strip()]
            self.rows = [r for r in rows if r.get("step", 0) <= resume_step
                         and not (r.get("final") and r.get("step") == resume_step)]
        if write:
            with open(path, "w") as fh:
                fh.writelines(json.dumps(r) + "\n" for r in self.rows)

    def write(self, row: dict) -> None:
        self.rows.append(row)
        if self.write_enabled:
            with open(self.path, "a") as fh:
                fh.write(json.dumps(row) + "\n")

    def last(self, kind: str) -> Optional[dict]:
        return next((r for r in reversed(self.rows) if r.get("kind") == kind), None)


class Window:
    """The steps since the last log row: loss sums (device tensors: no sync per step), count,
    scenes and host data time. ``state()`` / ``Window(state)`` carry a partial window through a
    checkpoint, so a resumed run's next row averages the same steps as an uninterrupted run's."""

    def __init__(self, state: Optional[dict] = None):
        state = state or {}
        self.sum = dict(state.get("sum", {}))
        self.n = int(state.get("n", 0))
        self.scenes = int(state.get("scenes", 0))
        self.data_s = 0.0
        self.t = time.time()

    def add(self, parts: dict, scenes: int) -> None:
        for k, v in parts.items():
            self.sum[k] = self.sum.get(k, 0.0) + v.detach()
        self.n += 1
        self.scenes += scenes

    def state(self) -> dict:
        return {"sum": {k: float(v) for k, v in self.sum.items()}, "n": self.n, "scenes": self.scenes}

    def check(self, step: int, kept: str = "the last checkpoint is kept") -> None:
        """``FloatingPointError`` naming the step when a loss of this window's steps was not
        finite (one device sync: NaN and ±inf survive the sum)."""
        loss = self.sum.get("loss")
        if loss is not None and not math.isfinite(float(loss)):
            raise FloatingPointError(f"loss: {float(loss) / max(self.n, 1)} in the steps up to {step} (the weights "
                                     f"are no longer finite; {kept})")

    def row(self, step: int, lr: float, t_start: float, kept: str = "the last checkpoint is kept") -> dict:
        """The log row of this window (the loop's only device sync, once per row); raises
        ``FloatingPointError`` naming the step on a non-finite loss."""
        self.check(step, kept)
        sums = {k: float(v) for k, v in self.sum.items()}
        dt = max(time.time() - self.t, 1e-9)
        return {"kind": "train", "step": step, **{k: v / self.n for k, v in sums.items()},
                "scenes_per_s": self.scenes / dt,
                # host time spent rendering/loading: the share of the step when the host is the limit
                "data_cpu_share": self.data_s / dt, "lr": lr, "time_s": time.time() - t_start}


class Progress:
    """What a person watching a run sees on stderr: a line per phase (:meth:`say`: set-up,
    rendering the validation scenes, each validation) and, from :meth:`start`, a bar that moves
    every step (:meth:`step`: tqdm when installed, else a one-line bar). Silent when disabled."""

    def __init__(self, enabled: bool):
        self.enabled, self.bar = enabled, None
        self.total = self.n = 0
        self.postfix = {}

    def say(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)  # above the bar, which redraws below it
            return
        if self.total:  # the fallback bar owns the line: end it first
            sys.stderr.write("\n")
        sys.stderr.write(text + "\n")
        sys.stderr.flush()
        if self.total:
            self.draw()

    def start(self, total: int, initial: int) -> None:
        self.total, self.n = total, initial
        if not self.enabled:
            return
        try:
            from tqdm import tqdm

            # mininterval 0: a step is the unit a person waits for (seconds on a CPU), draw each
            self.bar = tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True,
                            mininterval=0, file=sys.stderr)
        except ImportError:
            self.bar = None
            self.draw()

    def step(self, postfix: dict) -> None:
        """One step done; ``postfix`` (e.g. ``{"loss": 1.23}``) updates what the bar shows."""
        self.n += 1
        self.postfix.update(postfix)
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix_str(self.text(), refresh=False)
            self.bar.update(1)
        else:
            self.draw()

    def text(self) -> str:
        return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.postfix.items())

    def draw(self) -> None:
        k = int(24 * self.n / max(self.total, 1))
        sys.stderr.write(f"\rtrain [{'#' * k}{'.' * (24 - k)}] {self.n}/{self.total} {self.text()}   ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled and self.total:
            sys.stderr.write("\n")
        self.bar, self.total = None, 0
