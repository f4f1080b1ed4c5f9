"""The one progress protocol of long computations (``fit``, ``tune``, the demo).

Each accepts ``progress=`` a callable that receives a :class:`Progress` after every unit of
work; it must not raise (an exception stops the computation with it) and its return value
is ignored.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple


class Progress(NamedTuple):
    """One report: ``task`` (``"fit"``, ``"tune"``, ``"demo"``), ``stage`` within it
    (``"adam"``/``"lm"`` for a fit, ``"target"`` for a tune, ``"1/5"`` … for the demo),
    the ``iteration`` of that stage (from 1), the current ``loss`` (None where there is
    none), ``detail`` (task-specific numbers, e.g. the LM ``damping``) and ``message``, a
    line a person can read."""

    task: str
    stage: str
    iteration: int
    loss: float | None = None
    detail: Mapping[str, Any] = {}
    message: str = ""


ProgressCallback = Callable[[Progress], None]
"""The type of a ``progress=`` argument."""
