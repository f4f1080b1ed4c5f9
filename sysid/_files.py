"""Writing a whole output folder at once, so that a failure leaves nothing half-written."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def write_folder(out: Path, fill: Callable[[Path], T]) -> T:
    """Call ``fill(staging)`` on a fresh folder beside ``out``, then put it in ``out``'s place
    (replacing an existing ``out``, which the caller has checked it may). If ``fill`` raises,
    the staging folder is removed and ``out`` is untouched. Returns what ``fill`` returns."""
    out = Path(out)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        result = fill(staging)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(staging, out)
            shutil.rmtree(old)
        else:
            os.replace(staging, out)
        return result
    finally:
        if staging.exists():
            shutil.rmtree(staging)
