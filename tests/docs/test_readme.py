"""Every ```python block of README.md, and of the documentation pages below, runs as written, each in
a fresh interpreter, with SB3's ``learn()`` cut to ``SB3_DAMSGRAD_README_STEPS`` environment steps
(300 by default)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
SHORT_LEARN = Path(__file__).with_name("short_learn.py")
STEPS = int(os.environ.get("SB3_DAMSGRAD_README_STEPS", "300"))


def python_blocks(text: str) -> list[str]:
    """The bodies of the fenced ```python blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```\s*$", text, flags=re.MULTILINE | re.DOTALL)


BLOCKS = python_blocks(README.read_text(encoding="utf-8"))
#: documentation pages whose snippets are run too (those the README holds already run once)
PAGES = ["index.md", "guide/sb3.md", "guide/replacement-rate.md", "experiments/rastrigin.md", "experiments/nonstationary.md"]
PAGE_BLOCKS = [
    pytest.param(block, id=f"{page}-{index + 1}")
    for page in PAGES
    for index, block in enumerate(python_blocks((ROOT / "docs" / page).read_text(encoding="utf-8")))
    if block not in BLOCKS
]


def run_block(source: str, directory: Path) -> subprocess.CompletedProcess[str]:
    script = directory / "snippet.py"
    script.write_text(source, encoding="utf-8")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, str(SHORT_LEARN), str(STEPS), str(script)],
        cwd=directory,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_readme_has_its_snippets() -> None:
    # the quick start, the plain torch loop and continuing an Adam agent
    assert len(BLOCKS) >= 3
    assert any("verbose=1" in block and "VmaxReplacementCallback" in block for block in BLOCKS)


def test_python_blocks_find_code_fences() -> None:
    text = "a\n```python\nprint(1)\n```\nb\n```bash\nls\n```\n```python\nx = 2\n```\n"
    assert python_blocks(text) == ["print(1)\n", "x = 2\n"]


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs(index: int, tmp_path: Path) -> None:
    block = BLOCKS[index]
    result = run_block(block, tmp_path)
    assert result.returncode == 0, f"block {index + 1} failed:\n{block}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    if "verbose=1" in block and "VmaxReplacementCallback" in block:
        # the quick start promises the rates in SB3's stdout table, which groups keys under "damsgrad/"
        assert "| damsgrad/" in result.stdout and "|    actor_replacement_rate" in result.stdout, result.stdout[-3000:]


def test_pages_have_their_snippets() -> None:
    assert len(PAGE_BLOCKS) >= len(PAGES)


@pytest.mark.parametrize("block", PAGE_BLOCKS)
def test_docs_python_block_runs(block: str, tmp_path: Path) -> None:
    result = run_block(block, tmp_path)
    assert result.returncode == 0, f"failed:\n{block}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
