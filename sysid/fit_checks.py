"""What to check of a fit before it starts and after it ends.

Before: :func:`check_records` refuses records too short for the unknowns, and a Jacobian past
the work ceiling; :func:`deflection_sign` tells whether a record's deflection has the plant's
sign convention. After: :func:`suspect_reasons` lists why a converged fit should not be
trusted; :func:`~sysid.fit` turns a non-empty list into ``verdict="suspect"``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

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


REVERSED_CORRELATION = -0.5
""":func:`deflection_sign`'s correlation at or below which a deflection is called reversed."""


class DeflectionSign(NamedTuple):
    """:func:`deflection_sign`'s finding: the correlation of the measured α with the α the
    hub's measured motion predicts, at the trial frequency ``frequency_hz`` where it is
    strongest, and whether that makes the record ``reversed``."""

    correlation: float
    frequency_hz: float
    reversed: bool


HUB_HELD_BLOCK = 1 << 15
"""Samples :func:`_hub_held_blocks` filters at a time (its memory: 13 filters × this)."""


def _hub_held_blocks(theta: np.ndarray, omegas: np.ndarray, dt: float):
    """−s²/(s² + 0.2ω s + ω²) applied to ``theta`` (N,) sampled every ``dt`` [s], for each ω
    of ``omegas`` (K,) [rad/s], by the bilinear (Tustin) transform from rest: yields the
    response in (K, ≤ :data:`HUB_HELD_BLOCK`) blocks, in order, so that a long record costs
    K blocks of memory, not K records. The recursion runs once over the samples for all K
    filters (numpy; scipy.signal, which would do the same, costs a second to import). A loop
    over time, but over all K at each step: 8.5 ms for 5000 samples × 13 filters, and 1.7 s
    for 10⁶ samples, as long as scipy.linalg's banded solve, one filter at a time, takes
    (measured 2026-12-16)."""
    k2 = (2.0 / dt) ** 2
    c = 0.2 * omegas * 2.0 / dt
    d0 = k2 + c + omegas**2
    d1, d2 = (2 * omegas**2 - 2 * k2) / d0, (k2 - c + omegas**2) / d0
    previous, before = np.zeros(omegas.size), np.zeros(omegas.size)
    history = np.zeros(2)  # θ before the block (from rest)
    for begin in range(0, theta.size, HUB_HELD_BLOCK):
        piece = np.concatenate([history, theta[begin:begin + HUB_HELD_BLOCK]])
        history = piece[-2:]
        # -k2 θ_k + 2 k2 θ_{k-1} - k2 θ_{k-2}: np.convolve(θ, [-k2, 2k2, -k2]) block by block
        driven = (-k2 * piece[2:] + 2 * k2 * piece[1:-1] - k2 * piece[:-2])[None, :] \
            / d0[:, None]
        out = np.empty_like(driven)
        for k in range(driven.shape[1]):
            current = driven[:, k] - d1 * previous - d2 * before
            out[:, k] = current
            previous, before = current, previous
        yield out


def deflection_sign(record: Any, params: Params) -> DeflectionSign:
    """Whether ``record``'s deflection α has the plant's sign, from the hub angle alone.

    Held at the hub, the link obeys α̈ + 2ζω α̇ + ω² α ≈ −θ̈ (MODEL.md §2), so the measured
    θ predicts α up to its scale as −s²/(s² + 2ζωs + ω²) θ, a second-order high-pass, with
    no use of the motor model. The correlation of the measured α with that prediction is
    taken at the trial frequencies ×0.5 … ×2 of the hub-held mode of ``params`` (ζ = 0.1)
    and the strongest is kept: at or below :data:`REVERSED_CORRELATION` the record's α is
    reversed (a gauge or tip sensor wired the other way: read it with a negative scale).
    Measured on the real logs: +0.93 for the SRV02 link, +0.79 and −0.89 for the two ASEN
    stations (whose α signs differ), +0.82 … +0.93 on the shipped synthetic logs."""
    theta = np.asarray(record.theta, float)
    alpha = np.asarray(record.alpha, float)
    dt = float(record.dt)
    stiffness = float(params.Ks) + float(params.m) * float(params.g) * float(params.h)
    hub_held = math.sqrt(max(stiffness, 1e-12) / float(params.Jl))
    nyquist = math.pi / dt
    best = (0.0, hub_held / (2 * math.pi))
    centred = alpha - alpha.mean()
    omegas = hub_held * np.geomspace(0.5, 2.0, 13)
    omegas = omegas[omegas < 0.5 * nyquist]
    # each filter's response, streamed: its sum, sum of squares and product with α
    sums, squares, products = (np.zeros(omegas.size) for _ in range(3))
    begin = 0
    for block in _hub_held_blocks(theta - theta[0], omegas, dt):
        part = centred[begin:begin + block.shape[1]]
        begin += block.shape[1]
        sums += block.sum(axis=1)
        squares += np.einsum("kn,kn->k", block, block)
        products += block @ part
    n = theta.size
    for omega, total, square, product in zip(omegas, sums, squares, products, strict=True):
        mean = total / n
        spread = math.sqrt(max(square / n - mean**2, 0.0)) * float(np.std(centred))
        if spread <= 0:
            continue
        correlation = float(product / n / spread)  # Σ α̃ (p − p̄) = Σ α̃ p: α̃ is centred
        if abs(correlation) > abs(best[0]):
            best = (correlation, omega / (2 * math.pi))
    return DeflectionSign(best[0], best[1], best[0] <= REVERSED_CORRELATION)


START_OFFSET_FRACTION = 0.1
""":func:`start_offsets` names a channel whose estimated start differs from the first measured
sample by more than this fraction of the channel's range over the record."""


def start_offsets(result: FitResult, experiments: Any, *, plant: str | Plant | None = None
                  ) -> list[str]:
    """One line per record and measured channel where the fit's estimated initial state
    puts the output (θ, α) more than :data:`START_OFFSET_FRACTION` of the channel's range
    away from the first measured sample: a start the data did not support (a wrong sign or
    scale, or a record that starts mid-motion with too little of it to pin the state)."""
    plant = get_plant(plant)
    rows = [plant.output_names.index(name) for name in plant.measured]
    lines = []
    for i, (record, x0) in enumerate(zip(_as_list(experiments), result.x0, strict=True)):
        start = np.asarray(plant.outputs(result.params, np.asarray(x0)[None]))[0, rows]
        for channel, value in zip(plant.measured, start, strict=True):
            measured = np.asarray(getattr(record, channel), float)
            span = float(np.ptp(measured))
            offset = float(value - measured[0])
            if span > 0 and abs(offset) > START_OFFSET_FRACTION * span:
                lines.append(f"record {i + 1}: the estimated start of {channel} is "
                             f"{offset:+.3g} rad from its first sample ({abs(offset) / span:.0%} "
                             "of its range)")
    return lines


def suspect_reasons(result: FitResult, init: Params, experiments: Any, *,
                    min_fit_percent: float = SUSPECT_FIT_PERCENT,
                    plant: str | Plant | None = None) -> tuple[str, ...]:
    """Why ``result`` should not be trusted (empty when nothing is wrong): see
    :class:`FitResult`. The periods counted are those of the plant's slowest oscillatory
    pole pair (the arm mode)."""
    reasons = []
    what = "one-step prediction FIT" if result.criterion == "pem" else "FIT"
    for i, fits in enumerate(result.criterion_fit_percent):
        for channel, value in fits.items():
            if not value >= min_fit_percent:
                where = f" on record {i + 1}" if len(result.fit_percent) > 1 else ""
                reasons.append(f"{what} of {channel} is {value:.1f} %{where}, below "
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
