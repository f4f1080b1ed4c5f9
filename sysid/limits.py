"""Ceilings on requested work, checked before anything is allocated.

A typo such as ``--duration 1e9`` or ``--dt 1e-12`` asks for terabytes; sysid refuses it with
one message naming the argument instead of trying. The unit of work is the *state sample*:
one stored float64 state vector entry, so a simulation of N samples of a B-batch of an
n-state plant costs N·B·n. The default ceiling, :data:`MAX_STATE_SAMPLES` = 10⁸, is 0.8 GB of
float64 — well inside the 24 GB of a small workstation even with the gradients a fit or a
tune keeps — and every command takes ``--max-samples`` to raise it deliberately.
"""

from __future__ import annotations

import math
import os

from .errors import WorkLimitError

MAX_STATE_SAMPLES: int = 10**8
"""Default ceiling on state samples (time samples × batch × state size) of one request."""

MIN_STATES: int = 4
"""The fewest states a plant has (the flexible joint's θ, α and their rates): every sample of
a log costs at least this many state samples in any command that uses it."""

MAX_GRID_PLANTS: int = 10**4
"""Default ceiling on the number of plants of a robust-design parameter grid (3ⁿ for n
parameters: up to n = 8)."""


def check_work(count: float, *, what: str, argument: str, limit: float = MAX_STATE_SAMPLES,
               unit: str = "state samples") -> None:
    """Raise :class:`~sysid.WorkLimitError` when ``count`` exceeds ``limit``, or when its
    float64 values (8 bytes each) would not fit in this machine's memory
    (:func:`physical_memory`) — a ceiling raised past memory still gets one message, not an
    allocation failure.

    ``count`` may be a float (e.g. ``duration / dt`` before rounding, which may be 1e300);
    ``what`` says what was asked (``"a 1e+09 s record at 0.001 s"``) and ``argument`` names
    the option or keyword that sets it. A non-finite count is refused too.
    """
    if not (math.isfinite(count) and count <= limit):
        shown = f"{count:.3g}" if math.isfinite(count) else str(count)
        raise WorkLimitError(
            f"{what} needs {shown} {unit}, past the ceiling of {limit:.3g} (change "
            f"{argument}, or raise the ceiling with --max-samples / max_samples=)",
            argument=argument, requested=float(count), limit=float(limit))
    memory = physical_memory()
    if memory is not None and 8.0 * count > memory:
        raise WorkLimitError(
            f"{what} needs {count:.3g} {unit}, {8.0 * count / 2**30:.3g} GiB of float64, more "
            f"than this machine's {memory / 2**30:.3g} GiB of memory (change {argument})",
            argument=argument, requested=float(count), limit=memory / 8.0)


def physical_memory() -> float | None:
    """This machine's physical memory in bytes (None where the system does not say)."""
    try:
        return float(os.sysconf("SC_PHYS_PAGES")) * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


MAX_FILE_BYTES: int = 1 << 24
"""Largest parameter, design or other JSON file sysid reads (16 MiB: such files are a few kB;
a device such as /dev/zero is refused after this much)."""


def read_bounded(path: str | os.PathLike, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of the file ``path``, read without ever holding more than ``limit`` + 1 of
    them; a longer file (or an endless device) raises :class:`~sysid.WorkLimitError`. A file
    that cannot be opened raises the ``OSError`` of ``open``."""
    with open(path, "rb") as stream:
        raw = stream.read(limit + 1)
    if len(raw) > limit:
        raise WorkLimitError(f"{os.fspath(path)}: larger than {limit} bytes ({limit / 2**20:g} "
                             "MiB), far more than such a file holds", argument="path",
                             requested=float(len(raw)), limit=float(limit))
    return raw
