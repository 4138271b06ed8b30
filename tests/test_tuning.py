"""The tile chooser behind every Triton launch (kernels/tuning.py), with a stand-in kernel and
stand-in timings: the real timings need a GPU, the choosing logic does not."""

import pytest

pytest.importorskip("triton")

import triton.testing  # noqa: E402
from triton.runtime.errors import OutOfResources  # noqa: E402

from fastsweep.kernels import tuning  # noqa: E402


class FakeKernel:
    """Records launches (grid, args, constexprs); tiles in ``too_big`` fail like a real
    compile that runs out of shared memory."""

    __name__ = "fake_kernel"

    def __init__(self, too_big=()):
        self.launches = []
        self.too_big = set(too_big)

    def __getitem__(self, grid):
        def launch(*args, **kw):
            if kw["BLOCK_P"] in self.too_big:
                raise OutOfResources(99999, 1000, "shared memory")
            self.launches.append((grid, args, kw))
        return launch


TILES = [{"BLOCK_P": 64, "num_warps": 4}, {"BLOCK_P": 32, "num_warps": 2}, {"BLOCK_P": 128, "num_warps": 4}]
TIMES = {64: 0.30, 32: 0.10, 128: 0.05}


@pytest.fixture
def make(monkeypatch):
    """A factory of (Tuned, FakeKernel, timed tiles) with stand-in graph timings from TIMES."""
    monkeypatch.setattr(tuning, "INTERPRET", False)
    timed, kernels = [], []

    def fake_bench(fn, rep=20, return_mode="median"):
        fn()
        block = kernels[-1].launches[-1][2]["BLOCK_P"]
        timed.append(block)
        return TIMES[block]

    monkeypatch.setattr(triton.testing, "do_bench_cudagraph", fake_bench)

    def factory(too_big=()):
        kernels.append(FakeKernel(too_big))
        return tuning.Tuned(kernels[-1], TILES, {"BLOCK_P": 16, "num_warps": 1}), kernels[-1], timed

    return factory


def grid(cfg):
    return (1000 // cfg["BLOCK_P"], 3)


def test_chooses_the_fastest_once_per_key(make):
    t, k, timed = make()
    t(("key", 1), grid, (1, 2), {"FLAT": True})
    assert t.cache[(-1, ("key", 1))] == TILES[2]  # no tensor among the arguments: device −1
    assert k.launches[-1] == ((1000 // 128, 3), (1, 2), {"FLAT": True, **TILES[2]})  # the real launch
    n = len(k.launches)
    t(("key", 1), grid, (5, 6), {"FLAT": True})
    assert len(k.launches) == n + 1 and len(timed) == 3  # no re-timing for a known key
    t(("key", 2), grid, (1, 2), {"FLAT": False})
    assert len(timed) == 6  # a new key is timed afresh


def test_skips_tiles_that_do_not_fit(make):
    t, k, _ = make(too_big={128})
    t("k", grid, (), {})
    assert t.cache[(-1, "k")] == TILES[1]
    t2, _, _ = make(too_big={32, 64, 128})
    with pytest.raises(RuntimeError, match="fake_kernel: no candidate tile fits"):
        t2("k", grid, (), {})


def test_no_timing_inside_a_graph_capture(make, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_current_stream_capturing", lambda: True)
    t, k, timed = make()
    t("k", grid, (), {})
    assert timed == [] and t.cache == {} and k.launches[-1][2] == TILES[0]


def test_interpreter_launches_its_fixed_tile(make, monkeypatch):
    t, k, _ = make()
    monkeypatch.setattr(tuning, "INTERPRET", True)
    t("k", grid, (7,), {"A": 1})
    assert k.launches == [((1000 // 16, 3), (7,), {"A": 1, "BLOCK_P": 16, "num_warps": 1})] and t.cache == {}


def test_the_device_is_part_of_the_key(make, monkeypatch):
    """Two cards in one process each get their own choice: the key gains the device of the first
    tensor argument, inside Tuned, for every kernel that uses it."""
    import torch

    t, k, timed = make()
    a = torch.zeros(1)
    t("k", grid, (a, 3), {})
    assert list(t.cache) == [(-1, "k")] and len(timed) == 3
    monkeypatch.setattr(torch.Tensor, "get_device", lambda self: 1)  # as if on cuda:1
    t("k", grid, (a, 3), {})
    assert set(t.cache) == {(-1, "k"), (1, "k")} and len(timed) == 6
    t("k", grid, (a, 3), {})
    assert len(timed) == 6


def test_forcing_launches_the_given_tile_anywhere(make, monkeypatch):
    t, k, timed = make()
    with t.forcing(TILES[0]):
        t("k", grid, (), {"A": 1})
        assert k.launches[-1] == ((1000 // 64, 3), (), {"A": 1, **TILES[0]})
    assert timed == [] and t.cache == {}  # nothing timed or remembered while forced
    monkeypatch.setattr(tuning, "INTERPRET", True)
    with t.forcing({"BLOCK_P": 8, "num_warps": 1}):
        t("k", grid, (), {})
    assert k.launches[-1][2]["BLOCK_P"] == 8
    t("k", grid, (), {})
    assert k.launches[-1][2]["BLOCK_P"] == 16  # back to the interpreter's tile
