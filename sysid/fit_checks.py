"""What to check of a fit before it starts and after it ends.

Before: :func:`check_records` refuses records too short for the unknowns, and a Jacobian past
the work ceiling. After: :func:`suspect_reasons` lists why a converged fit should not be
trusted; :func:`~sysid.fit` turns a non-empty list into ``verdict="suspect"``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import ArgumentError
from .limits import MAX_STATE_SAMPLES, check_work
from .model import modes
from .params import Params, out_of_range
from .plants import Plant, get_plant

if TYPE_CHECKING:
    from .identify import FitResult

SUSPECT_FIT_PERCENT = 50.0
"""Default ``min_fit_percent``: a channel fitted worse than this (FIT %, 100 = perfect, 0 =
no better than the record's mean) makes the result suspect."""

SUSPECT_FACTOR = 1000.0
"""A free parameter that ends more than this factor (three orders of magnitude) away from its
start makes the result suspect."""

SAMPLES_PER_UNKNOWN = 10
"""A record set must have at least this many samples per unknown (free parameters plus the
estimated states)."""

MIN_PERIODS = 2.0
"""A record spanning fewer periods of the fitted model's arm mode makes the result suspect."""


def check_records(experiments: Any, init: Params, *, free: Sequence[str],
                  segment_duration: float | None = None, estimate_x0: bool = True,
                  max_samples: float = MAX_STATE_SAMPLES,
                  plant: str | Plant | None = None) -> None:
    """Refuse, before any work, records too short to determine the unknowns.

    The unknowns are the free parameters and, per record, the plant's n states for each
    segment (``segment_duration``, or one segment) when ``estimate_x0``. The records
    together must have :data:`SAMPLES_PER_UNKNOWN` samples per unknown, and the Jacobian
    (measured channels × samples × unknowns) must stay within ``max_samples``. Raises
    :class:`~sysid.ArgumentError`. (Whether each record spans enough of the arm's
    oscillation is judged on the fitted model: see :func:`suspect_reasons`.)
    """
    plant = get_plant(plant)
    size, channels = plant.n_states, len(plant.measured)
    records = _as_list(experiments)
    lengths = [int(np.asarray(r.u).shape[0]) for r in records]
    unknowns = len(tuple(free))
    for r, n in zip(records, lengths, strict=True):
        segments = 1 if segment_duration is None else max(
            1, math.ceil(n / max(2, int(round(segment_duration / float(r.dt))))))
        unknowns += size * segments if estimate_x0 else size * (segments - 1)
    total = sum(lengths)
    check_work(float(channels) * total * unknowns,
               what=f"the Jacobian of {total} samples × {unknowns} unknowns",
               argument="the records or --segment", limit=max_samples, unit="entries")
    if total < SAMPLES_PER_UNKNOWN * unknowns:
        raise ArgumentError(
            f"the records have {total} samples for {unknowns} unknowns ({len(tuple(free))} "
            f"free parameters and the estimated states); at least {SAMPLES_PER_UNKNOWN} "
            f"samples per unknown ({SAMPLES_PER_UNKNOWN * unknowns}) are needed", argument="data")


def suspect_reasons(result: FitResult, init: Params, experiments: Any, *,
                    min_fit_percent: float = SUSPECT_FIT_PERCENT,
                    plant: str | Plant | None = None) -> tuple[str, ...]:
    """Why ``result`` should not be trusted (empty when nothing is wrong): see
    :class:`FitResult`. The periods counted are those of the plant's slowest oscillatory
    pole pair (the arm mode)."""
    reasons = []
    for i, fits in enumerate(result.fit_percent):
        for channel, value in fits.items():
            if not value >= min_fit_percent:
                where = f" on record {i + 1}" if len(result.fit_percent) > 1 else ""
                reasons.append(f"FIT of {channel} is {value:.1f} %{where}, below "
                               f"{min_fit_percent:g} %")
    pairs = modes(result.params, plant=plant).pair_hz
    frequency = float(pairs[0]) if pairs.size else math.nan
    for i, record in enumerate(_as_list(experiments)):
        periods = np.asarray(record.u).shape[0] * float(record.dt) * frequency
        if math.isfinite(periods) and periods < MIN_PERIODS:
            reasons.append(f"record {i + 1} spans {periods:.2g} periods of the fitted "
                           f"{frequency:.3g} Hz arm mode, fewer than {MIN_PERIODS:g}: it cannot "
                           "separate stiffness from inertia")
    ranges = out_of_range(result.params)
    for name in result.free:
        if name in ranges:
            reasons.append(f"{name}: {ranges[name]}")
        start, end = float(getattr(init, name)), float(getattr(result.params, name))
        if start > 0 and end > 0 and max(end / start, start / end) > SUSPECT_FACTOR:
            reasons.append(f"{name} moved {max(end / start, start / end):.3g}x from its start "
                           f"({start:.4g} -> {end:.4g})")
    return tuple(reasons)


def _as_list(experiments: Any) -> list:
    if hasattr(experiments, "u") or not isinstance(experiments, Sequence):
        return [experiments]
    return list(experiments)
