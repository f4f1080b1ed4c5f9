"""The README's Python snippets run as written: every ```python block of README.md, in the
order it appears, statement by statement, in one shared namespace (a block may use the names
an earlier block defined, as a reader running them in turn would), from a temporary working
folder that holds a copy of the shipped logs under ``data/`` (``sysid.data.shipped_log``)
and, beside it, ``../shared`` where the real data is present.

A block that names ``../shared`` is skipped when that folder is absent; every failure is
reported by its README line, its statement and the error.
"""

from __future__ import annotations

import ast
import os
import shutil
import traceback
from pathlib import Path

import pytest

from sysid import data

README = Path(__file__).resolve().parents[1] / "README.md"
SHARED = Path(__file__).resolve().parents[2] / "shared"


def python_blocks(text: str) -> list[tuple[int, str]]:
    """Every ```python fenced block of ``text``, in order, as (the README line number of its
    first code line, its source). An unterminated fence raises ValueError."""
    lines = text.splitlines(keepends=True)
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].strip() == "```python":
            end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == "```"), None)
            if end is None:
                raise ValueError(f"README.md:{i + 1}: ```python block is never closed")
            blocks.append((i + 2, "".join(lines[i + 1:end])))
            i = end
        i += 1
    return blocks


def statements(first_line: int, source: str) -> list[tuple[int, str, object]]:
    """The top-level statements of one block as (README line, source text, code object);
    the code carries README line numbers, so a traceback points into the README."""
    tree = ast.parse(source, filename=str(README))
    texts = [ast.get_source_segment(source, node) for node in tree.body]
    ast.increment_lineno(tree, first_line - 1)
    return [(node.lineno, text,
             compile(ast.Module(body=[node], type_ignores=[]), str(README), "exec"))
            for node, text in zip(tree.body, texts, strict=True)]


def test_python_blocks_reads_fences_in_order_with_their_lines():
    text = "intro\n```python\na = 1\nb = a + 1\n```\nprose\n```\nnot python\n```\n" \
           "```python\nc = b\n```\n"
    assert python_blocks(text) == [(3, "a = 1\nb = a + 1\n"), (11, "c = b\n")]
    with pytest.raises(ValueError, match="README.md:1:"):
        python_blocks("```python\nx = 1\n")
    lines = [(line, src) for line, src, _ in statements(3, "a = 1\nb = (a +\n     1)\n")]
    assert lines == [(3, "a = 1"), (4, "b = (a +\n     1)")]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A working folder with ``data/`` holding the shipped logs and their sidecars and, where
    the real data exists, ``../shared`` beside it."""
    work = tmp_path / "sysid"
    (work / "data").mkdir(parents=True)
    for name in data.SHIPPED_LOGS:
        path = data.shipped_log(name)
        shutil.copy(path, work / "data" / name)
        if data.sidecar_path(path).is_file():
            shutil.copy(data.sidecar_path(path), work / "data" / data.sidecar_path(path).name)
    if SHARED.is_dir():
        os.symlink(SHARED, tmp_path / "shared")
    monkeypatch.chdir(work)
    return work


@pytest.mark.slow
def test_every_readme_python_block_runs_top_to_bottom(workdir):
    blocks = python_blocks(README.read_text(encoding="utf-8"))
    assert blocks, "README.md has no ```python block"
    namespace: dict[str, object] = {"__name__": "__readme__"}
    failures, skipped, executed = [], [], 0
    for first_line, source in blocks:
        if "../shared" in source and not (workdir.parent / "shared").is_dir():
            skipped.append(first_line)
            continue
        for line, text, code in statements(first_line, source):
            executed += 1
            try:
                exec(code, namespace)
            except Exception as error:  # every failure is reported below
                where = traceback.extract_tb(error.__traceback__)[-1]
                failures.append(f"README.md:{line}: {text.splitlines()[0]}\n"
                                f"    {type(error).__name__}: {error} "
                                f"(raised at {where.filename}:{where.lineno})")
    assert not failures, (f"{len(failures)} of {executed} README statements failed:\n"
                          + "\n".join(failures))
    if skipped:
        pytest.skip(f"{executed} statements ran; the blocks at README.md lines "
                    f"{skipped} need ../shared, which is absent")
