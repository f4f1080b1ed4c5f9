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

from .errors import WorkLimitError

MAX_STATE_SAMPLES: int = 10**8
"""Default ceiling on state samples (time samples × batch × state size) of one request."""

MAX_GRID_PLANTS: int = 10**4
"""Default ceiling on the number of plants of a robust-design parameter grid (3ⁿ for n
parameters: up to n = 8)."""


def check_work(count: float, *, what: str, argument: str, limit: float = MAX_STATE_SAMPLES,
               unit: str = "state samples") -> None:
    """Raise :class:`~sysid.WorkLimitError` when ``count`` exceeds ``limit``.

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
