"""Every ```python and ```bash block of README.md runs, and prints what the README says it prints.

The rules a block follows (new sections included):

* it is complete: its imports and every name it uses are defined in the block itself; a python block
  says on its first line which install it needs (``# needs: the base install``, ``# needs: pip
  install -e ".[viz,plots]"``);
* python blocks run one after the other in one interpreter, each in a fresh namespace and a fresh
  working directory (they share only the imported modules); a block that starts worker processes
  has its ``if __name__ == "__main__":`` guard and runs as a script of its own (``python block.py``),
  since its workers import the script again. A bash block runs with ``bash -e`` in a fresh directory,
  the interpreter's ``bin`` first on ``PATH`` (the ``batchik`` command);
* a block followed by a line ``prints`` and a fenced block must print exactly those lines (stdout),
  where ``...`` in a line stands for any text, a line that is only ``...`` for any number of lines,
  and numbers compare within a tolerance: ``|got - want| <= abs + rel |want|``, by default
  ``rel 0.01, abs 1e-6``, or what the comment on the ``prints`` line says
  (``prints <!-- README test: rel 0.005, abs 1e-6 -->``);
* a heavy block keeps its real sizes and says how the tests shrink them, in a comment:
  ``# (the README test runs this with 200_000 -> 2_000, "DIR" -> "d")``: each ``a -> b`` replaces
  the text ``a`` by ``b`` in the block before it runs (a pair whose ``a`` is not in the block fails);
  a shrunk block has no ``prints`` (its numbers would change);
* a block that cannot run here says so with ``# not run by the tests: <why>`` (it installs
  packages, needs a GPU...); no other block is skipped.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
SKIP = re.compile(r"#\s*not run by the tests:\s*(\S.*)")
SHRINK = re.compile(r"#\s*\(the README test runs this with (.+)\)[ \t]*$", re.M)
TOLERANCE = re.compile(r"<!--\s*README test:\s*rel\s+([^\s,]+),\s*abs\s+([^\s,]+)\s*-->")
NEEDS = re.compile(r"# needs: (the base install|pip install -e \"\.\[[a-z,]+\]\")$")
NUMBER = re.compile(r"[-+]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d*)?(?:[eE][-+]?\d+)?")
DEFAULT_REL, DEFAULT_ABS = 0.01, 1e-6
LANGUAGES = ("python", "bash")


@dataclass(frozen=True)
class Block:
    line: int  # README line where the code starts
    language: str
    code: str
    expected: str | None = None  # the "prints" block, if any
    rel: float = DEFAULT_REL
    abs: float = DEFAULT_ABS

    @property
    def own_process(self) -> bool:
        """Whether the block runs as a script of its own (bash, or python that starts workers)."""
        return self.language != "python" or 'if __name__ == "__main__":' in self.code


def _fence(lines: list[str], i: int) -> tuple[str, int]:
    """The body of the fenced block opening at ``lines[i]`` and the index of its closing fence."""
    j = i + 1
    while j < len(lines) and lines[j].strip() != "```":
        j += 1
    return "\n".join(lines[i + 1:j]) + "\n", j


def readme_blocks(text: str) -> list[Block]:
    """The ```python and ```bash blocks of ``text``, each with the ``prints`` block after it."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        opening = lines[i].strip()
        if opening.startswith("```") and len(opening) > 3:
            code, end = _fence(lines, i)
            language = opening[3:].strip()
            if language in LANGUAGES:
                expected, rel, abs_ = None, DEFAULT_REL, DEFAULT_ABS
                k = end + 1
                while k < len(lines) and not lines[k].strip():
                    k += 1
                if k < len(lines) and lines[k].startswith("prints"):
                    tol = TOLERANCE.search(lines[k])
                    if tol:
                        rel, abs_ = float(tol.group(1)), float(tol.group(2))
                    k += 1
                    while k < len(lines) and not lines[k].strip():
                        k += 1
                    assert k < len(lines) and lines[k].strip().startswith("```"), \
                        f"README.md:{k + 1}: 'prints' is not followed by a fenced block"
                    expected, end = _fence(lines, k)
                blocks.append(Block(i + 2, language, code, expected, rel, abs_))
            i = end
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


def _line_pattern(want: str) -> tuple[re.Pattern, list[float]]:
    """A regex matching a printed line like ``want`` (its numbers and ``...`` captured) and the
    numbers ``want`` holds."""
    parts, numbers, pos = [], [], 0
    for m in re.finditer(rf"\.\.\.|{NUMBER.pattern}", want):
        parts.append(re.escape(want[pos:m.start()]))
        if m.group(0) == "...":
            parts.append(".*?")
        else:
            parts.append(f"({NUMBER.pattern})")
            numbers.append(float(m.group(0).replace(",", "")))
        pos = m.end()
    parts.append(re.escape(want[pos:]))
    return re.compile("".join(parts)), numbers


def _line_matches(want: str, got: str, rel: float, abs_: float) -> bool:
    pattern, numbers = _line_pattern(want)
    m = pattern.fullmatch(got)
    if m is None:
        return False
    values = [float(g.replace(",", "")) for g in m.groups()]
    return all(math.isclose(v, w, rel_tol=0, abs_tol=abs_ + rel * abs(w)) for v, w in zip(values, numbers))


def output_matches(expected: str, actual: str, rel: float = DEFAULT_REL, abs_: float = DEFAULT_ABS) -> bool:
    """Whether ``actual`` prints the lines of ``expected`` (see the module docstring)."""
    want = [line.rstrip() for line in expected.rstrip("\n").splitlines()]
    got = [line.rstrip() for line in actual.rstrip("\n").splitlines()]

    @lru_cache(maxsize=None)
    def match(i: int, j: int) -> bool:
        if i == len(want):
            return j == len(got)
        if want[i] == "...":
            return any(match(i + 1, k) for k in range(j, len(got) + 1))
        return j < len(got) and _line_matches(want[i], got[j], rel, abs_) and match(i + 1, j + 1)

    return match(0, 0)


BLOCKS = readme_blocks(README.read_text())
ENV = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "2",
       "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}

# Runs python blocks one after the other in fresh namespaces, each in its own directory, and records
# what each printed (or the traceback that stopped it).
RUNNER = """
import contextlib, io, json, os, sys, traceback
blocks = json.load(open(sys.argv[1]))
results = {}
for b in blocks:
    os.makedirs(b["dir"]); os.chdir(b["dir"])
    out, error = io.StringIO(), None
    try:
        with contextlib.redirect_stdout(out):
            exec(compile(b["code"], "README.md:%d" % b["line"], "exec"), {"__name__": "__main__"})
    except BaseException:
        error = traceback.format_exc()
    results[str(b["line"])] = {"stdout": out.getvalue(), "error": error}
json.dump(results, open(sys.argv[2], "w"))
"""


def _run(block: Block, cwd: Path) -> tuple[str, str | None]:
    """Run ``block`` in a process of its own: (stdout, error or None)."""
    code = prepared(block.code)
    if block.language == "python":
        (cwd / "block.py").write_text(code)
        command = [sys.executable, "block.py"]
    else:
        command = ["bash", "-e", "-o", "pipefail", "-c", code]
    out = subprocess.run(command, capture_output=True, text=True, cwd=cwd, env=ENV, timeout=300)
    return out.stdout, (None if out.returncode == 0 else f"exit {out.returncode}:\n{out.stderr[-4000:]}")


@pytest.fixture(scope="module")
def shared_results(tmp_path_factory) -> dict[int, tuple[str, str | None]]:
    """What each python block that shares the interpreter printed, run once for the module."""
    root = tmp_path_factory.mktemp("readme")
    shared = [b for b in BLOCKS if b.language == "python" and not b.own_process and not SKIP.search(b.code)]
    spec = [{"line": b.line, "code": prepared(b.code), "dir": str(root / f"block{b.line}")} for b in shared]
    (root / "blocks.json").write_text(json.dumps(spec))
    (root / "runner.py").write_text(RUNNER)
    out = subprocess.run([sys.executable, "runner.py", str(root / "blocks.json"), str(root / "results.json")],
                         capture_output=True,
                         text=True, cwd=root, env=ENV, timeout=600)
    assert out.returncode == 0, f"the README runner failed:\n{out.stderr[-4000:]}"
    results = json.loads((root / "results.json").read_text())
    return {int(line): (r["stdout"], r["error"]) for line, r in results.items()}


def test_the_readme_has_blocks_and_the_rules_are_applied():
    assert sum(b.language == "python" for b in BLOCKS) >= 8 and sum(b.language == "bash" for b in BLOCKS) >= 2
    assert sum(b.expected is not None for b in BLOCKS) >= 8
    code = 'n = 200_000\nname = "DIR"  # (the README test runs this with 200_000 -> 2_000, "DIR" -> "d")\n'
    assert prepared(code) == 'n = 2_000\nname = "d"  \n'
    with pytest.raises(AssertionError, match="stale"):
        prepared("n = 5  # (the README test runs this with 200_000 -> 2_000)\n")
    for b in BLOCKS:
        if b.language == "python":
            assert NEEDS.fullmatch(b.code.splitlines()[0]), f"README.md:{b.line}: first line must say '# needs: ...'"
        assert not (SHRINK.search(b.code) and b.expected), f"README.md:{b.line}: a shrunk block cannot be compared"


def test_the_output_comparison_can_fail():
    want = "success    98.50%  of 1,000 targets\n  time ... s (... targets/s)\n"
    assert output_matches(want, "success    98.50%  of 1,000 targets\n  time 0.21 s (4,700 targets/s)\n")
    assert output_matches(want, "success    98.90%  of 1,000 targets\n  time 3 s (1 targets/s)\n")  # within 1%
    assert not output_matches(want, "success    1.50%  of 1,000 targets\n  time 0.2 s (1 targets/s)\n")  # inverted
    assert not output_matches(want, "success    98.50%  of 1,000 targets\n")                    # a line missing
    assert not output_matches(want, "success    98.50%  of 1,000 targets\n  time 1 s\n")       # text differs
    assert not output_matches(want, "success    98.50%  of 2,000 targets\n  time 1 s (1 targets/s)\n")
    assert not output_matches("clear 98.5%\n", "clear 98.5%\nextra\n")
    assert output_matches("a\n...\nz 1e-07\n", "a\nb\nc\nz 3e-07\n")       # errors below abs 1e-6
    assert not output_matches("max 1.56e-07\n", "max 1.42e-04\n")             # a real error is not noise
    assert output_matches("(64, 50, 7)\n", "(64, 50, 7)\n") and not output_matches("(64, 50, 7)\n", "(64, 50, 6)\n")
    assert not output_matches("panda_joint4\n", "panda_joint5\n")
    assert output_matches("d 0.0080\n", "d 0.0084\n", rel=0.01, abs_=1e-3)


@pytest.mark.parametrize("block", BLOCKS, ids=[f"README.md:{b.line}" for b in BLOCKS])
def test_readme_block_runs_and_prints_what_it_says(request, tmp_path, block):
    skip = SKIP.search(block.code)
    if skip:
        pytest.skip(f"README.md:{block.line}: {skip.group(1)}")
    if block.own_process:
        stdout, error = _run(block, tmp_path)
    else:
        stdout, error = request.getfixturevalue("shared_results")[block.line]
    assert error is None, f"README.md:{block.line} failed:\n{error}"
    if block.expected is not None:
        assert output_matches(block.expected, stdout, block.rel, block.abs), (
            f"README.md:{block.line} printed (rel {block.rel}, abs {block.abs}):\n{stdout}\n"
            f"the README says:\n{block.expected}")
