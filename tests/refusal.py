"""The one harness for bad input (the hostile-input catalogues): the plain refusal is exit
status 2, exactly one line on stderr (``sysid CMD: error: …``, fit progress lines aside), no
traceback, and nothing created, changed or deleted under the folder the case ran in."""

from __future__ import annotations

import hashlib
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path

from sysid.cli import main


def snapshot(folder: Path) -> dict[str, tuple]:
    """Every entry under ``folder`` (hidden ones too): kind and content hash."""
    entries: dict[str, tuple] = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = Path(root) / name
            rel = str(path.relative_to(folder))
            mode = os.lstat(path).st_mode
            if stat.S_ISLNK(mode):
                entries[rel] = ("link", os.readlink(path))
            elif stat.S_ISDIR(mode):
                entries[rel] = ("folder",)
            elif stat.S_ISREG(mode):
                entries[rel] = ("file", hashlib.sha256(path.read_bytes()).hexdigest())
            else:
                entries[rel] = ("other", stat.S_IFMT(mode))
    return entries


def assert_refused(setup: Callable[[Path], object], argv: Iterable[str],
                   fragments: Iterable[str], tmp_path: Path, capsys, monkeypatch) -> str:
    """Run ``sysid argv`` in a fresh folder made by ``setup`` and assert the plain refusal,
    its line holding every one of ``fragments``; the line."""
    folder = tmp_path / "case"
    folder.mkdir()
    setup(folder)
    monkeypatch.chdir(folder)
    before = snapshot(tmp_path)
    status = main(list(argv))
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if not line.startswith("  ")]  # fit progress
    assert status == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("sysid") and ": error: " in lines[0], lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert snapshot(tmp_path) == before
    return lines[0]
