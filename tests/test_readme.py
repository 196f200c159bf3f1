"""Every ```python block of README.md runs as pasted into a fresh script.

The rules a block follows (new sections included):

* it is complete: its imports and every name it uses are defined in the block itself;
* it runs as a script (``python block.py`` in an empty directory), so a block that starts worker
  processes has its ``if __name__ == "__main__":`` guard;
* a heavy block keeps its real sizes and says how the tests shrink them, in a comment:
  ``# (the README test runs this with 200_000 -> 2_000, "DIR" -> "d")``: each ``a -> b`` replaces
  the text ``a`` by ``b`` in the block before it runs (a pair whose ``a`` is not in the block fails);
* a block that cannot run here says so with ``# not run by the tests: <why>`` (a GPU, a
  cluster...); no other block is skipped.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
SKIP = re.compile(r"#\s*not run by the tests:\s*(\S.*)")
SHRINK = re.compile(r"#\s*\(the README test runs this with (.+)\)[ \t]*$", re.M)


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every ```python fenced block of ``text`` (line: where the code starts)."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        if lines[i].strip() == "```python":
            start = i + 1
            j = start
            while j < len(lines) and lines[j].strip() != "```":
                j += 1
            blocks.append((start + 1, "\n".join(lines[start:j]) + "\n"))
            i = j
        i += 1
    return blocks


def prepared(code: str) -> str:
    """``code`` with the block's own ``a -> b`` replacements applied."""
    for m in SHRINK.finditer(code):
        for pair in m.group(1).split(", "):
            old, arrow, new = pair.partition(" -> ")
            assert arrow and old in code.replace(m.group(0), ""), f"stale README test marker {pair!r}"
            code = code.replace(m.group(0), "").replace(old, new)
    return code


BLOCKS = python_blocks(README.read_text())


def test_the_readme_has_python_blocks_and_the_rules_are_applied():
    assert len(BLOCKS) >= 4
    code = 'n = 200_000\nname = "DIR"  # (the README test runs this with 200_000 -> 2_000, "DIR" -> "d")\n'
    assert prepared(code) == 'n = 2_000\nname = "d"  \n'
    with pytest.raises(AssertionError, match="stale"):
        prepared("n = 5  # (the README test runs this with 200_000 -> 2_000)\n")


@pytest.mark.parametrize("line, code", BLOCKS, ids=[f"README.md:{line}" for line, _ in BLOCKS])
def test_readme_block_runs_as_a_fresh_script(tmp_path, line, code):
    skip = SKIP.search(code)
    if skip:
        pytest.skip(f"README.md:{line}: {skip.group(1)}")
    (tmp_path / "block.py").write_text(prepared(code))
    env = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "block.py"], capture_output=True, text=True, cwd=tmp_path, env=env,
                         timeout=240)
    assert out.returncode == 0, f"README.md:{line} failed:\n{out.stderr[-4000:]}"
