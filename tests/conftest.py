"""Shared test set-up.

* ``OMP_WAIT_POLICY=PASSIVE`` (unless set): torch's OpenMP threads sleep instead of spinning
  while they wait, which on a loaded machine keeps two threads from running slower than one (as
  the command line does, fastsweep/cli.py). libgomp reads it once when torch loads it, so it is
  set before torch's import.
* Without a GPU, Triton kernels run under the interpreter: ``TRITON_INTERPRET=1`` must be set
  before triton is imported, so it is set here, first.
* torch.compile gets a fresh cache directory (see below).
* ``nan_scratch`` fills every ``torch.empty``/``empty_like`` the library allocates with NaN, so
  a kernel that forgets to write an element fails loudly.
* ``tolerance_check`` (from ``fastsweep.testing``) is the flash-attention rule: the kernel's
  error against the float64 reference is at most twice the same-dtype reference's own error.
"""

import atexit
import math
import os
import pathlib
import shutil
import tempfile

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
# A fresh inductor cache per run: its keys do not cover a custom op's schema, so code compiled
# against an earlier signature of a fastsweep op would be replayed (seen once, while changing
# the backward op's arguments).
if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="fastsweep-inductor-")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import pytest  # noqa: E402

from fastsweep.testing import max_err, tolerance_check  # noqa: E402,F401

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"
SAMPLES = SHARED / "data" / "omnimvs_samples"


def sample_config(name: str) -> pathlib.Path:
    path = SAMPLES / name / "config.yaml"
    if not path.exists():
        pytest.skip(f"real sample {name} not available (../shared absent)")
    return path


def triton_available() -> bool:
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available() or os.environ.get("TRITON_INTERPRET") == "1"


requires_triton = pytest.mark.skipif(not triton_available(), reason="triton not installed")


@pytest.fixture
def nan_scratch(monkeypatch):
    real_empty, real_empty_like = torch.empty, torch.empty_like

    def poison(t):
        if t.is_floating_point():
            t.fill_(math.nan)
        return t

    monkeypatch.setattr(torch, "empty", lambda *a, **k: poison(real_empty(*a, **k)))
    monkeypatch.setattr(torch, "empty_like", lambda *a, **k: poison(real_empty_like(*a, **k)))
    yield
