"""Every Python block of the README runs exactly as pasted, whatever the machine (a block picks
its own device), so the snippets a newcomer copies stay true."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_block_runs_as_pasted(i, tmp_path, monkeypatch):
    code = BLOCKS[i]
    if "/shared/data/" in code and not (ROOT.parent / "shared" / "data").exists():
        pytest.skip("the block reads the shared captures (../shared absent)")
    monkeypatch.chdir(ROOT)  # the README's relative paths are the checkout's
    monkeypatch.setenv("FASTSWEEP_README_TMP", str(tmp_path))
    exec(compile(code, f"README.md python block {i}", "exec"), {"__name__": "__readme__"})
