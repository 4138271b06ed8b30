"""bench/gpu_check.py's order of work (issue 27, "make each GPU run count"): every section's
correctness first, then one timing row per op, then compute-sanitizer, then the full sections,
the JSON saved after every part, one failing part losing nothing else — with stand-in sections,
so no GPU is needed. And every real section provides the phases."""

import importlib
import json
import pathlib
import sys
from types import SimpleNamespace

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

gpu_check = importlib.import_module("bench.gpu_check")


class Section:
    """A stand-in section that logs each call into ``log`` (and fails where told)."""

    def __init__(self, name, log, fail=()):
        self.__name__, self.log, self.fail = name, log, set(fail)
        self.SANITIZE_SNIPPET = f"print('{name}')"

    def _call(self, phase, result):
        self.log.append((phase, self.__name__))
        if phase in self.fail:
            raise RuntimeError(f"{self.__name__} {phase} broke")
        return result

    def first_check(self, ctx):
        return self._call("first_check", {"correctness": [{"ok": True}]})

    def first_timing(self, ctx):
        return self._call("first_timing", {"first_rows": [{"B": 4, "fwd_graph_ms": 0.1}]})

    def gpu_section(self, ctx):
        self.log.append(("done", self.__name__, frozenset(ctx.done)))
        return self._call("full", {"rows": [1, 2, 3]})


def run(tmp_path, fail=None, sanitize=True, first_only=False):
    log, saved = [], []
    mods = {n: Section(n, log, (fail or {}).get(n, ())) for n in ("a", "b", "c")}
    results = {}
    path = tmp_path / "gpu_check.json"

    def save():
        gpu_check.harness.dump(str(path), results)
        saved.append(json.loads(path.read_text()))

    def sanitize_fn(name, snippet):
        log.append(("sanitize", name))
        return {"summary": "ERROR SUMMARY: 0 errors"}

    ctx = SimpleNamespace(copy_gbs=1.0, out_dir=str(tmp_path), quick=True, done=set())
    gpu_check.run_phases(mods, ctx, results, save, sanitize_fn if sanitize else None, first_only)
    return log, saved, results


def test_phases_run_across_sections_in_order(tmp_path):
    log, saved, results = run(tmp_path)
    phases = [e[0] for e in log if e[0] != "done"]
    assert phases == ["first_check"] * 3 + ["first_timing"] * 3 + ["sanitize"] * 3 + ["full"] * 3
    assert [e[1] for e in log if e[0] == "first_check"] == ["a", "b", "c"]
    # the full sections are told what the first phases already measured
    assert all("correctness" in e[2] and "first_rows" in e[2] for e in log if e[0] == "done")
    # the JSON is rewritten after every part: 3 checks, 3 timings, 3 sanitizer runs, 3 sections
    assert len(saved) == 12
    assert saved[2]["c"]["correctness"] == [{"ok": True}] and "first_rows" not in saved[2]["a"]
    assert saved[5]["a"]["first_rows"] and "sanitize" not in saved[5]
    assert saved[8]["sanitize"]["c"]["summary"].endswith("0 errors") and "rows" not in saved[8]["a"]
    assert saved[-1]["c"]["rows"] == [1, 2, 3]
    assert set(results["a"]["phase_seconds"]) == {"first_check", "first_timing", "full"}


def test_a_failing_part_loses_nothing_else(tmp_path):
    log, saved, results = run(tmp_path, fail={"a": ("first_check",), "b": ("full",)})
    assert "correctness" not in results["a"] and "first_check" in results["a"]["phase_errors"]
    assert results["a"]["first_rows"] and results["a"]["rows"] == [1, 2, 3]
    assert results["b"]["correctness"] and "full" in results["b"]["phase_errors"] and "rows" not in results["b"]
    assert results["c"]["rows"] == [1, 2, 3]
    # a section whose check failed gets no "correctness" in ctx.done: its full section runs it
    assert [e[2] for e in log if e[:2] == ("done", "a")][0].isdisjoint({"correctness"})
    assert "[a] correctness not measured; errors in ['first_check']" in gpu_check.digest(results, ["a"])


def test_first_only_and_no_sanitizer(tmp_path):
    log, saved, results = run(tmp_path, sanitize=False, first_only=True)
    assert [e[0] for e in log] == ["first_check"] * 3 + ["first_timing"] * 3
    assert "sanitize" not in results and len(saved) == 6
    text = gpu_check.digest(results, ["a", "b", "c"])
    assert "[a] correctness 1/1 ok" in text and "fwd_graph_ms" in text


@pytest.mark.parametrize("name", gpu_check.SECTIONS)
def test_every_section_provides_the_phases(name):
    mod = gpu_check.section_module(name)
    assert mod is not None, f"bench/bench_{name}.py missing"
    for fn in ("first_check", "first_timing", "gpu_section", "summary"):
        assert callable(getattr(mod, fn, None)), f"bench_{name}.{fn}"
    assert isinstance(getattr(mod, "SANITIZE_SNIPPET", None), str)


def test_a_write_cut_short_keeps_the_last_json(tmp_path, monkeypatch):
    # a lease that ends mid-write must not leave a truncated gpu_check.json behind
    path = tmp_path / "gpu_check.json"
    gpu_check.harness.dump(str(path), {"rows": [1]})

    def broken(obj, fh, **kw):
        fh.write('{"rows": [1, 2')
        raise KeyboardInterrupt

    monkeypatch.setattr(gpu_check.harness.json, "dump", broken)
    with pytest.raises(KeyboardInterrupt):
        gpu_check.harness.dump(str(path), {"rows": [1, 2]})
    assert json.loads(path.read_text()) == {"rows": [1]}
