"""Every Triton kernel of the package compiles for Hopper (sm_90), no GPU needed (issue 27).

The interpreter the other tests run accepts programs the compiler rejects (dot shapes, layouts,
dtypes). ``bench/compile_kernels.py`` records the launches the launchers make on every kind of
input and builds them with Triton's bundled compiler and ptxas for sm_90: every candidate tile
of every kernel, every value of every launcher flag, every argument dtype. It runs in a
subprocess without ``TRITON_INTERPRET`` (set by conftest), so the kernels are the real JIT
functions. Builds go through Triton's on-disk cache: unchanged kernels are not rebuilt.
"""

import ast
import json
import os
import pathlib
import subprocess
import sys

import pytest

pytest.importorskip("triton")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _jit_kernels() -> set:
    """Names of the ``@triton.jit`` functions named ``*_kernel`` in kernels/, read from the source."""
    names = set()
    for path in (ROOT / "kernels").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name.endswith("_kernel"):
                for d in node.decorator_list:
                    d = d.func if isinstance(d, ast.Call) else d
                    if isinstance(d, ast.Attribute) and d.attr == "jit":
                        names.add(node.name)
    return names


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("compile") / "report.json"
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "compile_kernels.py"), "--json", str(out)],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.exists(), f"no report (exit {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    rep = json.loads(out.read_text())
    rep["returncode"], rep["log"] = p.returncode, p.stdout[-3000:] + p.stderr[-3000:]
    return rep


def test_every_build_compiles(report):
    bad = [(r["kernel"], r["tile"], r["scenario"], r["error"]) for r in report["rows"] if "error" in r]
    assert not bad, f"{len(bad)} builds failed, e.g. {bad[:5]}"
    assert report["returncode"] == 0, report["log"]


def test_every_kernel_and_candidate_is_built(report):
    from fastsweep.kernels import confidence, resample, sweep, sweep_conv
    from fastsweep.kernels.tuning import Tuned

    built = {r["kernel"] for r in report["rows"]}
    assert _jit_kernels() <= built, f"never built: {sorted(_jit_kernels() - built)}"
    tuned = [v for m in (confidence, sweep, sweep_conv, resample) for v in vars(m).values() if isinstance(v, Tuned)]
    assert len(tuned) >= 13
    for t in tuned:
        tiles = [r["tile"] for r in report["rows"] if r["kernel"] == t.kernel.__name__]
        for cfg in t.configs:
            assert cfg in tiles, f"{t.kernel.__name__}: candidate {cfg} not built"
    assert report["coverage_problems"] == []


def test_every_flag_value_is_built(report):
    # each boolean constexpr a launcher passes is built both ways; the multi-level kernels at
    # every level count a launch can carry
    flags = {}
    for r in report["rows"]:
        for k, v in r["flags"].items():
            flags.setdefault((r["kernel"], k), set()).add(v)
    for (kernel, k), vals in flags.items():
        if vals & {"True", "False"}:
            assert vals == {"True", "False"}, (kernel, k, vals)
    from fastsweep.kernels.resample import MAX_LEVELS

    for kernel in ("_resample_fwd_kernel", "_resample_bwd_kernel", "_resample_index_grad_kernel"):
        assert flags[kernel, "NUM_LEVELS"] == {str(n) for n in range(1, MAX_LEVELS + 1)}, kernel
    # the half-precision dot of sweep_conv (tensor cores) is among the builds
    assert any(r["kernel"] == "_sweep_conv_fwd_kernel" and r["flags"].get("HALF") == "True"
               and r["flags"].get("DOT") == "True" and r["tile"].get("MMA") for r in report["rows"])


def test_spills_where_the_comments_promise_bounds(report):
    promises = report["promises"]
    # kernels/sweep.py's tile lists (stack) and kernels/resample.py's forward and backward tiles
    assert {"_sweep_fwd_kernel", "_sweep_bwd_atomic_kernel", "_resample_fwd_kernel",
            "_resample_bwd_kernel"} <= set(promises)
    checked = 0
    for r in report["rows"]:
        for bound, where in promises.get(r["kernel"], []):
            if all(r["flags"].get(k) == v for k, v in where.items()):
                checked += 1
                for k, b in bound.items():
                    assert r[k] <= b, (r["kernel"], r["tile"], r["scenario"], k, r[k], b)
    assert checked >= 40
    assert all(r["shared"] <= 232448 for r in report["rows"])


def test_the_checks_catch_a_compile_error_and_spills(report):
    planted = {r["kernel"]: r for r in report["self_check"]}
    assert "CompilationError" in planted["_planted_bad_dot_kernel"]["error"]
    assert "spill stores" in planted["_planted_spill_kernel"]["error"]
    assert planted["_planted_spill_kernel"]["spill_stores"] > 0
