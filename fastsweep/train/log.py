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
    the last validation), so its log equals an uninterrupted run's.
    """

    def __init__(self, path: str, resume_step: Optional[int], write: bool):
        self.path, self.write_enabled = path, write
        self.rows = []
        if resume_step is not None and os.path.exists(path):
            with open(path) as fh:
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

    def row(self, step: int, lr: float, t_start: float) -> dict:
        """The log row of this window (the loop's only device sync, once per row); raises
        ``FloatingPointError`` naming the step on a non-finite loss."""
        sums = {k: float(v) for k, v in self.sum.items()}
        dt = max(time.time() - self.t, 1e-9)
        row = {"kind": "train", "step": step, **{k: v / self.n for k, v in sums.items()},
               "scenes_per_s": self.scenes / dt,
               # host time spent rendering/loading: the share of the step when the host is the limit
               "data_cpu_share": self.data_s / dt, "lr": lr, "time_s": time.time() - t_start}
        if not math.isfinite(row["loss"]):
            raise FloatingPointError(f"loss: {row['loss']} in the steps up to {step} (the weights are no longer "
                                     "finite; the last checkpoint is kept)")
        return row


class Progress:
    """tqdm when installed, else a one-line bar on stderr."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.enabled, self.bar = enabled, None
        self.total, self.n = total, initial
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)
            except ImportError:
                self.bar = None

    def update(self, n: int, postfix: dict):
        self.n += n
        if not self.enabled:
            return
        text = " ".join(f"{k}={v}" for k, v in postfix.items())
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)
            self.bar.update(n)
        else:
            k = int(24 * self.n / max(self.total, 1))
            sys.stderr.write(f"\r[{'#' * k}{'.' * (24 - k)}] {self.n}/{self.total} {text}   ")
            sys.stderr.flush()

    def close(self):
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            sys.stderr.write("\n")
