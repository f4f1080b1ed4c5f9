"""Start independence: does a fit's answer hang on where it started?

:func:`sysid.fit` (and so :func:`sysid.select`) fits, before its own descent, ``starts``
problems at once with :func:`sysid.fit_batch` (one vmapped Levenberg–Marquardt loop): the
given start, a start whose joint stiffness (or arm inertia) comes from the data's own mode
frequency (:func:`mode_frequency_start`), and seeded starts spread log-uniformly within a
factor :data:`START_FACTOR` around the given one, clipped into the physical ranges and the
bounds. The full fit then continues from the best of them (the given start unless another
reached a loss lower by more than :data:`SIMILAR_LOSS`), and the result is suspect when two
starts reach optima whose estimates differ beyond their 95 % intervals while their losses
differ by less than :data:`SIMILAR_LOSS`: the data do not choose between them.

What is not spread: signed parameters (the bias u0, gauge weights c_i: their start 0 is no
guess), the higher link modes' parameters (their frequency is searched first, and a start
beyond about ±6 % of it loses the mode; :data:`sysid.identify.MODE_SEARCH_SCALES`), and
fits the batch cannot reproduce (ties, segments, the prediction-error criterion): those
record why in :attr:`StartSpread.skipped`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from .errors import ParamsError
from .fit_result import Z95
from .params import PARAM_RANGES, Params
from .plants import Plant

DEFAULT_STARTS = 4
"""Starts :func:`sysid.fit` runs by default: the given one, the data's mode-frequency start
and two seeded ones (``starts=1`` turns the screening off)."""

START_FACTOR = 2.0
"""The seeded starts lie log-uniformly within ×1/2 … ×2 of the given start (the mode's
frequency within ×0.71 … ×1.41): wide enough to leave a wrong basin, narrow enough to
stay on the rig the start describes."""

SIMILAR_LOSS = 0.01
"""Two starts' losses (½‖r‖², normalised residuals) count as similar when they differ by
less than this fraction. The FIT of a channel is 100 (1 − ‖r_c‖/‖y_c − ȳ_c‖), so a 1 %
difference of the loss moves 100 − FIT by 0.5 % of itself (98.00 → 97.99 %): below every
digit the commands print, and a fiftieth of ``select``'s 0.5-point FIT margin. Optima that
close are ones the user cannot tell apart by their fit."""

MIN_COHERENCE = 0.5
""":func:`mode_frequency` trusts a peak where the voltage → α coherence reaches this."""

AGREEMENT = 1e-3
"""Estimates of two starts closer than this fraction agree even without intervals (a
parameter at a bound or unidentified has none)."""


class StartSpread(NamedTuple):
    """What the starts found, start k in entry k of each tuple.

    ``free`` names the columns; ``origins`` says where each start came from (``"given"``,
    ``"data: …"``, ``"seeded"``); ``starts``, ``estimates`` and ``std`` (None where the
    batch gives no interval) are per free parameter (SI); ``losses`` ½‖r‖² on the screened
    record (``record``, 0-based); ``converged`` per start; ``best`` the lowest loss;
    ``continued_from`` the start the full fit went on from; ``distinct`` the starts at a
    different optimum with a similar loss (:data:`SIMILAR_LOSS`); ``skipped`` why no
    screening ran (then the tuples are empty); ``seed`` the generator's seed."""

    free: tuple[str, ...]
    origins: tuple[str, ...]
    starts: tuple[tuple[float, ...], ...]
    estimates: tuple[tuple[float, ...], ...]
    std: tuple[tuple[float | None, ...], ...]
    losses: tuple[float, ...]
    converged: tuple[bool, ...]
    best: int
    continued_from: int
    distinct: tuple[int, ...]
    record: int = 0
    seed: int = 0
    skipped: str = ""

    def relative_loss(self, k: int) -> float:
        """(loss_k − best loss) / best loss."""
        best = self.losses[self.best]
        return (self.losses[k] - best) / best if best > 0 else math.inf

    def spread(self) -> dict[str, float]:
        """Per free parameter, (max − min)/|best| of the estimates of the starts whose loss
        is similar to the best one (0 when they agree exactly)."""
        close = [k for k in range(len(self.losses)) if self.relative_loss(k) < SIMILAR_LOSS]
        out = {}
        for i, name in enumerate(self.free):
            values = [self.estimates[k][i] for k in close]
            scale = abs(self.estimates[self.best][i])
            out[name] = (max(values) - min(values)) / scale if scale > 0 else math.nan
        return out

    def reasons(self) -> list[str]:
        """The suspect reason (one line, or none): the starts at a different optimum with a
        similar loss, and the range of each parameter that differs among them."""
        if not self.distinct:
            return []
        group = (self.best, *self.distinct)
        names = [name for i, name in enumerate(self.free)
                 if any(_differ(self, k, self.best, i) for k in self.distinct)]
        ranges = []
        for name in names:
            i = self.free.index(name)
            values = [self.estimates[k][i] for k in group]
            ranges.append(f"{name} {min(values):.4g} … {max(values):.4g} (best "
                          f"{self.estimates[self.best][i]:.4g})")
        worst = max(self.relative_loss(k) for k in self.distinct)
        starts = ", ".join(str(k + 1) for k in self.distinct)
        return [f"{len(self.distinct)} of {len(self.losses)} starts ({starts}) reach other "
                f"optima with losses within {100 * worst:.2g} % of the best (start "
                f"{self.best + 1}): {'; '.join(ranges)}, beyond their 95 % intervals; the "
                f"answer hangs on the start (fix or bound one of {', '.join(names)})"]

    def summary(self) -> str:
        """One line for the command's output."""
        if self.skipped:
            return f"starts: 1 ({self.skipped})"
        spread = ", ".join(f"{name} {100 * v:.2g} %" for name, v in self.spread().items())
        worse = sum(self.relative_loss(k) >= SIMILAR_LOSS for k in range(len(self.losses)))
        verdict = (f"{len(self.distinct)} at another optimum with a similar loss: SUSPECT"
                   if self.distinct else "the others agree")
        return (f"starts: {len(self.losses)} (seed {self.seed}), best start "
                f"{self.best + 1} ({self.origins[self.best]}), loss {self.losses[self.best]:.6g}, "
                f"the fit went on from start {self.continued_from + 1}; "
                f"{worse} ended at a loss {100 * SIMILAR_LOSS:g} % or more above it; {verdict}; "
                "spread of the "
                f"estimates within {100 * SIMILAR_LOSS:g} % of the best loss: {spread}")

    def to_dict(self) -> dict[str, Any]:
        def number(x):
            return None if x is None or not math.isfinite(x) else float(x)

        return {"free": list(self.free), "seed": self.seed, "record": self.record,
                "skipped": self.skipped or None, "best": self.best,
                "continued_from": self.continued_from, "distinct": list(self.distinct),
                "similar_loss": SIMILAR_LOSS, "factor": START_FACTOR,
                "starts": [{"origin": self.origins[k],
                            "start": dict(zip(self.free, self.starts[k], strict=True)),
                            "estimate": {n: number(v) for n, v in
                                         zip(self.free, self.estimates[k], strict=True)},
                            "std": {n: number(v) for n, v in
                                    zip(self.free, self.std[k], strict=True)},
                            "loss": number(self.losses[k]),
                            "relative_loss": number(self.relative_loss(k)),
                            "converged": self.converged[k]}
                           for k in range(len(self.losses))]}


def skipped(free: Sequence[str], why: str, seed: int = 0) -> StartSpread:
    """A :class:`StartSpread` that records why no screening ran."""
    return StartSpread(tuple(free), (), (), (), (), (), (), 0, 0, (), seed=seed, skipped=why)


def _differ(spread: StartSpread, a: int, b: int, i: int) -> bool:
    va, vb = spread.estimates[a][i], spread.estimates[b][i]
    sa, sb = spread.std[a][i], spread.std[b][i]
    gap = abs(va - vb)
    if gap <= AGREEMENT * max(abs(va), abs(vb)):
        return False
    if sa is None or sb is None:
        return True  # no interval: a parameter the data do not fix moved
    return gap > Z95 * math.hypot(sa, sb)


def spread_names(free: Sequence[str], plant: Plant) -> tuple[str, ...]:
    """The free parameters the seeded starts move (module docstring)."""
    signed = {f.name for f in dataclasses.fields(Params) if f.metadata["law"] == "real"}
    higher = {name for group in plant.higher_mode_parameters for name in group}
    return tuple(n for n in free if n not in signed and n not in higher)


def mode_frequency(record: Any, low_hz: float, high_hz: float) -> float | None:
    """The peak [Hz] of |H(f)|, H = P_uα/P_uθ the empirical frequency response from the hub
    angle θ to the deflection α, through their cross spectra with the voltage u (Welch: Hann
    windows of a quarter of the record, half overlapping, zero-padded 8×; the noise of θ
    and α, uncorrelated with u, averages out of both), within ``low_hz`` … ``high_hz``;
    None where it is not a clear peak (at the band's edge, under 3× the band's median, or
    where the voltage → α coherence is below :data:`MIN_COHERENCE`).
    Held at the hub, α/θ = −s²/(s² + 2ζω s + ω²): its peak is the hub-held mode frequency
    ω/2π, whatever the motor model. On the shipped PRBS log 4.10 Hz (truth 4.08 Hz)."""
    u = np.asarray(record.u, float)
    theta = np.asarray(record.theta, float)
    alpha = np.asarray(record.alpha, float)
    dt = float(record.dt)
    n = theta.size
    size = max(64, n // 4)
    if n < 2 * size:
        return None
    window = np.hanning(size)
    padded = 8 * size  # zero padding: the peak between the bins of a window's resolution

    def spectrum(x, begin):
        piece = x[begin:begin + size]
        return np.fft.rfft(window * (piece - piece.mean()), padded)

    to_theta = np.zeros(padded // 2 + 1, complex)
    to_alpha = np.zeros(padded // 2 + 1, complex)
    input_power = np.zeros(padded // 2 + 1)
    alpha_power = np.zeros(padded // 2 + 1)
    for begin in range(0, n - size + 1, size // 2):
        v, a = spectrum(u, begin), spectrum(alpha, begin)
        to_theta += np.conj(v) * spectrum(theta, begin)
        to_alpha += np.conj(v) * a
        input_power += np.abs(v) ** 2
        alpha_power += np.abs(a) ** 2
    f = np.fft.rfftfreq(padded, dt)
    band = (f >= low_hz) & (f <= min(high_hz, 0.4 / dt)) & (np.abs(to_theta) > 0)
    if band.sum() < 5:
        return None
    gain = np.abs(to_alpha[band]) / np.abs(to_theta[band])
    k = int(np.argmax(gain))
    if k == 0 or k == gain.size - 1 or gain[k] < 3 * np.median(gain):
        return None
    # u → θ has a zero at the hub-held frequency, so the ratio peaks there even when α is
    # noise: the peak counts only where α answers the voltage (coherence)
    where = np.flatnonzero(band)[k]
    coherence = np.abs(to_alpha[where]) ** 2 / (input_power[where] * alpha_power[where])
    if not coherence >= MIN_COHERENCE:
        return None
    # a parabola through the log gains of the peak and its neighbours
    y0, y1, y2 = np.log(gain[k - 1:k + 2])
    denominator = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / denominator if denominator < 0 else 0.0
    step = f[1] - f[0]
    return float(f[band][k] + np.clip(shift, -0.5, 0.5) * step)


def mode_frequency_start(record: Any, init: Params, free: Sequence[str], plant: Plant
                         ) -> tuple[dict[str, float], str] | None:
    """A start for Ks (Jl held) or, with Ks fixed, for Jl, from :func:`mode_frequency`
    searched within ×1/3 … ×3 of the start's hub-held frequency: ω² = (Ks + m g h)/Jl.
    None when neither is free, the plant has no hub-held mode 1 (Ks, Jl and the measured
    θ, α), or no clear peak."""
    if ("Ks" not in free and "Jl" not in free) or not {"Ks", "Jl"} <= set(plant.param_names) \
            or not {"theta", "alpha"} <= set(plant.measured):
        return None
    gravity = float(init.m) * float(init.g) * float(init.h)
    stiffness = float(init.Ks) + gravity
    if not (stiffness > 0 and float(init.Jl) > 0):
        return None
    start_hz = math.sqrt(stiffness / float(init.Jl)) / (2 * math.pi)
    hz = mode_frequency(record, start_hz / 3, start_hz * 3)
    if hz is None:
        return None
    omega2 = (2 * math.pi * hz) ** 2
    if "Ks" in free:
        value = float(init.Jl) * omega2 - gravity
        change = {"Ks": value} if value > 0 else None
    else:
        change = {"Jl": stiffness / omega2}
    if change is None:
        return None
    (name, value), = change.items()
    return change, f"data: {name} {value:.4g} from the {hz:.3g} Hz hub-held mode"


def seeded_starts(init: Params, free: Sequence[str], *, count: int, seed: int, plant: Plant,
                  bounds, record: Any) -> tuple[list[Params], list[str]]:
    """``count`` starts: ``init``, its mode-frequency start (when one is found and differs
    from ``init`` by more than 1 %), then seeded ones (module docstring)."""
    bounds = dict(bounds or {})
    names = spread_names(free, plant)
    starts, origins = [init], ["given"]
    found = mode_frequency_start(record, init, free, plant) if count > 1 else None
    if found is not None:
        change, origin = found
        name, value = next(iter(change.items()))
        if abs(value / float(getattr(init, name)) - 1) > 0.01 and _inside(name, value, bounds):
            starts.append(init.replace(**change))
            origins.append(origin)
    rng = np.random.default_rng(seed)
    while len(starts) < count:
        factors = np.exp(rng.uniform(-math.log(START_FACTOR), math.log(START_FACTOR),
                                     len(names)))
        change = {}
        for name, factor in zip(names, factors, strict=True):
            change[name] = _clip(name, float(getattr(init, name)) * float(factor), bounds)
        starts.append(init.replace(**change))
        origins.append("seeded")
    return starts, origins


def _inside(name: str, value: float, bounds) -> bool:
    low, high = bounds.get(name, (None, None))
    return (low is None or value > low) and (high is None or value < high)


def _clip(name: str, value: float, bounds) -> float:
    """``value`` inside the physical range and strictly inside the bounds."""
    low, high = PARAM_RANGES[name]
    value = min(max(value, low), high)
    if name.startswith("eta"):
        value = min(value, 0.999)
    lower, upper = bounds.get(name, (None, None))
    if lower is not None and value <= lower:
        value = lower + 1e-3 * (abs(lower) or 1e-12)
    if upper is not None and value >= upper:
        value = upper - 1e-3 * (abs(upper) or 1e-12)
    return value


def screen(record: Any, starts: list[Params], origins: list[str], *, free: tuple[str, ...],
           seed: int, record_index: int, **batch: Any) -> tuple[StartSpread, Any]:
    """Fit every start on ``record`` with :func:`sysid.fit_batch` and judge the optima: the
    :class:`StartSpread` and the :class:`~sysid.batch.BatchFitResult`."""
    from .batch import fit_batch

    result = fit_batch(record, starts, free=free, **batch)
    losses = tuple(float(v) if ok else math.inf for v, ok in zip(result.loss, result.ok,
                                                                 strict=True))
    best = int(np.argmin(losses))
    estimates = tuple(tuple(float(v) for v in row) for row in result.values)
    std = tuple(tuple(float(v) if math.isfinite(v) else None for v in row)
                for row in result.std)
    first = StartSpread(free, tuple(origins),
                        tuple(tuple(float(getattr(s, n)) for n in free) for s in starts),
                        estimates, std, losses, tuple(bool(c) for c in result.converged),
                        best, 0, (), record=record_index, seed=seed)
    distinct = tuple(k for k in range(len(losses)) if k != best and math.isfinite(losses[k])
                     and first.relative_loss(k) < SIMILAR_LOSS
                     and any(_differ(first, k, best, i) for i in range(len(free))))
    continued = best if first.relative_loss(0) >= SIMILAR_LOSS else 0
    return first._replace(distinct=distinct, continued_from=continued), result


def screen_starts(records, init: Params, free: tuple[str, ...], *, count: int, seed: int,
                  plant: Plant, method: str, bounds, ties, segment_duration, criterion: str,
                  estimate_x0: bool, coulomb_smoothing: float, max_iterations: int,
                  tolerance: float, max_samples: float) -> tuple[StartSpread, Params]:
    """:func:`sysid.fit`'s screening of ``count`` starts around ``init`` on the longest
    record, and the start the full fit goes on from (the best start's estimate where it
    beat ``init``'s by more than :data:`~sysid.starts.SIMILAR_LOSS`, else ``init``)."""
    why = ("no free parameter to spread" if not spread_names(free, plant) else
           "ties are not screened" if ties else
           "segments are not screened" if segment_duration is not None else
           "the prediction-error criterion is not screened" if criterion != "oe" else "")
    if why:
        return skipped(free, why, seed), init
    index = int(np.argmax([np.asarray(r.u).shape[0] for r in records]))
    record = records[index]
    entries = (len(plant.measured) * np.asarray(record.u).shape[0]
               * (len(free) + (plant.n_states if estimate_x0 else 0)))
    count = min(count, int(max_samples // max(entries, 1)))
    if count < 2:
        return skipped(free, "the Jacobians of two starts pass --max-samples", seed), init
    try:
        candidates, origins = seeded_starts(init, free, count=count, seed=seed, plant=plant,
                                            bounds=bounds, record=record)
    except ParamsError as err:  # a start built around the laws (jax.tree_at): fit says why
        return skipped(free, f"the start breaks a physical law ({err})", seed), init
    spread, batch = screen(record, candidates, origins, free=free, seed=seed,
                           record_index=index, plant=plant, method=method, bounds=bounds,
                           estimate_x0=estimate_x0, coulomb_smoothing=coulomb_smoothing,
                           max_iterations=max_iterations, tolerance=tolerance,
                           max_samples=max_samples)
    if spread.continued_from != 0:
        init = batch.params(spread.continued_from)
    return spread, init
