"""Structure selection: fit candidate model structures and rank them on held-out records.

A :class:`Candidate` names a plant (``flexjoint``, ``flexlink:N``), its free parameters and
fixed settings, e.g. ``"flexlink:2 free=Ks,Jl,Km,Kt,Tc,u0,gs,Ks2,Jl2,c2 delay=0:2"``.
:func:`select` fits each (the nonlinear model whenever a nonlinear-only parameter such as
the Coulomb friction Tc is free), scores it open loop on the validation records, and ranks:

1. by held-out FIT, the mean over the validation records and the measured channels, from
   each record's estimated initial state (MATLAB ``compare``);
2. among the candidates within ``fit_margin`` percentage points of the best held-out FIT,
   the one with the lowest information criterion on the estimation records wins: a bigger
   structure must earn its parameters.

The criteria are MATLAB's (``aic``, ``fpe``) for a model with d free parameters fitted to N
samples of p channels, with Σ̂ = EᵀE/N the residual covariance (p, p):

    AIC = N log det Σ̂ + 2 d + N p (log 2π + 1)
    BIC = N log det Σ̂ + d log N + N p (log 2π + 1)
    FPE = det Σ̂ (1 + d/N) / (1 − d/N)

(d counts the free model parameters, as MATLAB's np; the estimated initial states, the same
per state in every candidate of one plant, are not counted.)

Each result also carries the residual whiteness, the fitted values outside the documented
physical ranges (:func:`sysid.params.out_of_range`) and, when ``cross_check`` is on, each
flexible mode's hub-held frequency fitted separately on the validation records: a mode whose
two estimates differ by more than their combined 95 % interval is named as not reproducible.
"""

from __future__ import annotations

import inspect
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .errors import ArgumentError
from .fit_problem import _measured, _records
from .fit_result import FitResult
from .identify import check_fit, fit
from .params import PARAM_NAMES, Params, out_of_range
from .plants import PLANT_SPECS, Plant, get_plant
from .progress import Progress
from .scoring import Comparison, compare

CRITERIA = ("aic", "bic", "fpe")
DEFAULT_FIT_MARGIN = 0.5
"""Held-out FIT (percentage points) within which candidates count as equally good."""
MAX_DELAY = 50
"""The largest input delay [samples] a candidate may name."""

_SETTING = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)=(.+)$")


@dataclass(frozen=True)
class Candidate:
    """One structure to try: ``plant`` spec, ``free`` parameters, ``settings`` applied to the
    starting parameters before the fit, the input ``delays`` [samples] to try (each fitted,
    the best on held-out FIT kept; empty: the starting parameters' delay) and ``method``
    (None: ``"ode"`` when a nonlinear-only parameter is free, else ``"zoh"``)."""

    plant: str = "flexjoint"
    free: tuple[str, ...] = ("Ks", "Jl", "Km", "Kt")
    settings: tuple[tuple[str, float], ...] = ()
    delays: tuple[int, ...] = ()
    method: str | None = None
    label: str = field(default="", compare=False)

    @classmethod
    def parse(cls, text: str) -> Candidate:
        """A candidate from ``"PLANT [free=A,B,…] [delay=D|LO:HI] [method=zoh|ode]
        [NAME=VALUE …]"``; raises :class:`~sysid.ArgumentError` naming the bad word."""
        words = text.split()
        if not words:
            raise ArgumentError("candidate: empty (expected e.g. 'flexjoint free=Ks,Jl')",
                                argument="candidates")
        plant = words[0]
        if plant not in PLANT_SPECS:
            raise ArgumentError(f"candidate {text!r}: unknown plant {plant!r} (expected one of "
                                f"{', '.join(PLANT_SPECS)})", argument="candidates")
        free: tuple[str, ...] | None = None
        delays: tuple[int, ...] = ()
        method = None
        settings: list[tuple[str, float]] = []
        for word in words[1:]:
            match = _SETTING.match(word)
            if not match:
                raise ArgumentError(f"candidate {text!r}: {word!r} is not NAME=VALUE",
                                    argument="candidates")
            key, value = match.groups()
            if key == "free":
                free = tuple(name for name in value.split(",") if name)
                bad = [name for name in free if name not in PARAM_NAMES or name == "delay"]
                if bad or not free:
                    raise ArgumentError(f"candidate {text!r}: free={value!r} names "
                                        f"{'no parameter' if not free else repr(bad[0])}",
                                        argument="candidates")
            elif key == "delay":
                delays = _delays(value, text)
            elif key == "method":
                if value not in ("zoh", "ode"):
                    raise ArgumentError(f"candidate {text!r}: method must be zoh or ode, got "
                                        f"{value!r}", argument="candidates")
                method = value
            elif key in PARAM_NAMES:
                try:
                    number = float(value)
                except ValueError:
                    number = math.nan
                if not math.isfinite(number):
                    raise ArgumentError(f"candidate {text!r}: {key}={value!r} is not a finite "
                                        "number", argument="candidates")
                settings.append((key, number))
            else:
                raise ArgumentError(f"candidate {text!r}: unknown setting {key!r} (free=, "
                                    "delay=, method= or a parameter name)", argument="candidates")
        return cls(plant=plant, free=free if free is not None else cls.free,
                   settings=tuple(settings), delays=delays, method=method,
                   label=" ".join(words))

    def method_for(self, plant: Plant) -> str:
        """The simulation method this candidate is fitted with."""
        if self.method is not None:
            return self.method
        return "ode" if any(n in plant.nonlinear_parameters for n in self.free) else "zoh"

    def describe(self) -> str:
        """The candidate as :meth:`parse` reads it."""
        if self.label:
            return self.label
        words = [self.plant, "free=" + ",".join(self.free)]
        words += [f"{k}={v:g}" for k, v in self.settings]
        if self.delays:
            words.append("delay=" + ",".join(str(d) for d in self.delays))
        if self.method:
            words.append(f"method={self.method}")
        return " ".join(words)


def _delays(value: str, text: str) -> tuple[int, ...]:
    low, colon, high = value.partition(":")
    try:
        first = int(low)
        last = int(high) if colon else first
    except ValueError:
        first = last = -1
    if not 0 <= first <= last <= MAX_DELAY:
        raise ArgumentError(f"candidate {text!r}: delay={value!r} must be a whole number of "
                            f"samples or a range LO:HI within 0 … {MAX_DELAY}",
                            argument="candidates")
    return tuple(range(first, last + 1))


class CandidateResult(NamedTuple):
    """One fitted candidate: the ``fit`` on the estimation records, its held-out scores
    (``validation`` from estimated initial states, ``from_rest`` from rest at the first
    samples), the mean held-out FIT per channel of both, the information ``criteria``, the
    minimum Ljung–Box p-value per channel over the validation residuals, the ``unphysical``
    findings (one sentence each), the ``modes_hz`` (hub-held, per flexible mode) and their
    ``cross_check_hz`` refit on the validation records (None without the cross-check), the
    fit's wall time [s], and its rank (0 = chosen)."""

    candidate: Candidate
    delay: int
    method: str
    fit: FitResult
    validation: Comparison
    from_rest: Comparison
    held_out: dict[str, float]
    held_out_from_rest: dict[str, float]
    criteria: dict[str, float]
    whiteness_p: dict[str, float]
    unphysical: tuple[str, ...]
    modes_hz: tuple[tuple[float, float], ...]
    cross_check_hz: tuple[tuple[float, float], ...] | None
    seconds: float

    @property
    def score(self) -> float:
        """Mean held-out FIT % over the channels."""
        return float(np.mean(list(self.held_out.values())))

    def to_dict(self) -> dict[str, Any]:
        fitted = self.fit
        return {
            "candidate": self.candidate.describe(), "plant": self.candidate.plant,
            "free": list(self.candidate.free), "delay": self.delay, "method": self.method,
            "params": {name: {"value": float(getattr(fitted.params, name)),
                              "ci95": (None if fitted.ci95.get(name) is None
                                       else [float(v) for v in fitted.ci95[name]])}
                       for name in self.candidate.free},
            "fit_percent": _mean_fit(fitted.fit_percent),
            "held_out_fit_percent": self.held_out,
            "held_out_fit_percent_from_rest": self.held_out_from_rest,
            "held_out_fit_percent_per_record": self.validation.fit_percent,
            "criteria": self.criteria, "whiteness_p_value": self.whiteness_p,
            "unphysical": list(self.unphysical),
            "modes_hz": [list(m) for m in self.modes_hz],
            "cross_check_modes_hz": (None if self.cross_check_hz is None
                                     else [list(m) for m in self.cross_check_hz]),
            "converged": fitted.converged, "verdict": fitted.verdict,
            "suspect_reasons": list(fitted.suspect_reasons),
            "starts": None if fitted.start_spread is None else fitted.start_spread.to_dict(),
            "schema_starts": dict(fitted.schema_starts) or None,
            "fit_seconds": self.seconds,
        }


class Selection(NamedTuple):
    """:func:`select`'s ranked candidates (``ranked[0]`` is chosen) and how."""

    ranked: tuple[CandidateResult, ...]
    criterion: str
    fit_margin: float

    @property
    def best(self) -> CandidateResult:
        return self.ranked[0]

    def to_dict(self) -> dict[str, Any]:
        return {"criterion": self.criterion, "fit_margin": self.fit_margin,
                "rule": ("highest mean held-out FIT; among those within fit_margin points of "
                         "it, the lowest criterion"),
                "ranked": [r.to_dict() for r in self.ranked]}


def information_criteria(residuals: Sequence[np.ndarray], n_parameters: int) -> dict[str, float]:
    """AIC, BIC and FPE (module docstring) from per-record residuals (p, N_r) in the units
    of the data, for ``n_parameters`` free parameters."""
    e = np.concatenate([np.asarray(r, float) for r in residuals], axis=1)
    p, n = e.shape
    sign, logdet = np.linalg.slogdet(e @ e.T / n)
    if sign <= 0:
        logdet = -math.inf
    d = n_parameters
    const = n * p * (math.log(2 * math.pi) + 1)
    fpe = math.exp(logdet) * (1 + d / n) / (1 - d / n) if d < n else math.inf
    return {"aic": n * logdet + 2 * d + const, "bic": n * logdet + d * math.log(n) + const,
            "fpe": fpe, "samples": n, "parameters": d}


def select(
    records: Any,
    candidates: Sequence[Candidate | str],
    *,
    init: Params,
    validate: Any,
    criterion: str = "aic",
    fit_margin: float = DEFAULT_FIT_MARGIN,
    cross_check: bool = True,
    progress: Callable[[Progress], None] | None = None,
    **fit_options: Any,
) -> Selection:
    """Fit every candidate structure to ``records`` from ``init`` and rank them on the
    ``validate`` records (module docstring). ``candidates`` are :class:`Candidate` or their
    text. ``fit_options`` go to :func:`sysid.fit` (e.g. ``segment_duration``,
    ``max_samples``). ``progress`` receives the fits' reports, ``detail`` naming the
    candidate. Before any fit, every candidate, delay and start passes every check of
    :func:`sysid.identify.check_fit` (free parameters, method, bounds, ties, the records'
    length, ``starts``): a bad one raises :class:`~sysid.ArgumentError` naming the candidate
    and the fix. Each fit screens ``starts`` starts (:mod:`sysid.starts`; default
    :data:`~sysid.starts.DEFAULT_STARTS`), and its verdict says when they disagree."""
    if criterion not in CRITERIA:
        raise ArgumentError(f"criterion must be one of {', '.join(CRITERIA)}, got "
                            f"{criterion!r}", argument="criterion")
    if not (math.isfinite(fit_margin) and fit_margin >= 0):
        raise ArgumentError(f"fit_margin must be a finite number >= 0, got {fit_margin!r}",
                            argument="fit_margin")
    parsed = [c if isinstance(c, Candidate) else Candidate.parse(c) for c in candidates]
    if not parsed:
        raise ArgumentError("select needs at least one candidate", argument="candidates")
    records, checks = _records(records), _records(validate)
    starts = check_candidates(parsed, records, init=init, **fit_options)
    results = []
    for candidate, (plant, start) in zip(parsed, starts, strict=True):
        tries = [_fit_candidate(candidate, plant, start.replace(delay=d) if candidate.delays
                                else start, records, checks, cross_check, progress,
                                fit_options)
                 for d in (candidate.delays or (int(start.delay),))]
        results.append(max(tries, key=lambda r: r.score))
    return Selection(_rank(results, criterion, fit_margin), criterion, float(fit_margin))


def check_candidates(candidates: Sequence[Candidate], records: Any, *, init: Params,
                     **fit_options: Any) -> list[tuple[Plant, Params]]:
    """Every check of every candidate, delay and start before any work (:func:`select`):
    the plant and start of each candidate, or :class:`~sysid.ArgumentError` naming the
    candidate and the fix."""
    records = _records(records)
    unknown = sorted(set(fit_options) - _FIT_OPTIONS)
    if unknown:
        raise ArgumentError(f"select: {unknown[0]!r} is not an option of sysid.fit (options: "
                            f"{', '.join(sorted(_FIT_OPTIONS))})", argument=unknown[0])
    starts = []
    for candidate in candidates:
        plant = get_plant(candidate.plant)
        where = f"candidate {candidate.describe()!r}"
        start = init.replace(**dict(candidate.settings)) if candidate.settings else init
        plant.check_params(start, source=where)
        if candidate.method == "zoh":
            nonlinear = [n for n in candidate.free if n in plant.nonlinear_parameters]
            if nonlinear:
                raise ArgumentError(f"{where}: {nonlinear[0]!r} acts only in the nonlinear "
                                    "model; drop method=zoh (or write method=ode) to fit it, "
                                    f"or leave {nonlinear[0]} out of free=",
                                    argument="candidates")
        for delay in candidate.delays or (int(start.delay),):
            try:
                check_fit(records, start.replace(delay=delay), free=candidate.free,
                          method=candidate.method_for(plant), plant=plant, **fit_options)
            except ArgumentError as err:
                raise ArgumentError(f"{where}: {err}", argument="candidates") from None
        starts.append((plant, start))
    return starts


_FIT_OPTIONS = frozenset(inspect.signature(fit).parameters) - {
    "experiments", "init", "free", "method", "plant", "progress"}
"""The keywords :func:`select` passes on to :func:`sysid.fit`."""


def _rank(results: list[CandidateResult], criterion: str,
          margin: float) -> tuple[CandidateResult, ...]:
    top = max(r.score for r in results)
    close = [r for r in results if r.score >= top - margin]
    chosen = min(close, key=lambda r: r.criteria[criterion])
    rest = sorted((r for r in results if r is not chosen), key=lambda r: -r.score)
    return (chosen, *rest)


def _mean_fit(per_record: Sequence[Mapping[str, float]]) -> dict[str, float]:
    return {c: float(np.mean([f[c] for f in per_record])) for c in per_record[0]}


def _fit_candidate(candidate, plant, start, records, checks, cross_check, progress,
                   fit_options) -> CandidateResult:
    method = candidate.method_for(plant)
    name = f"{candidate.describe()} (delay {int(start.delay)})"

    def report(p: Progress) -> None:
        progress(p._replace(detail={**p.detail, "candidate": name}))

    tick = time.perf_counter()
    result = fit(records, start, free=candidate.free, method=method, plant=plant,
                 progress=report if progress else None, **fit_options)
    seconds = time.perf_counter() - tick
    held = compare(checks, result.params, method=method, plant=plant)
    rest = compare(checks, result.params, method=method, plant=plant, estimate_x0=False)
    residuals = [_measured(r, plant) - _predicted(result.params, plant, x)
                 for r, x in zip(records, result.states, strict=True)]
    criteria = information_criteria(residuals, len(candidate.free))
    white = {c: float(min(w[c].p_value for w in held.whiteness)) for c in plant.measured}
    modes = _modes_hz(result, plant)
    recheck = None
    if cross_check and modes:
        interior = tuple(n for n in candidate.free if n not in result.at_bound)  # e.g. 0
        again = fit(checks, result.params, free=interior, method=method, plant=plant,
                    warm_start_steps=0, mode_search=None, starts=1,
                    **{k: v for k, v in fit_options.items()
                       if k not in ("mode_search", "starts")})
        recheck = _modes_hz(again, plant)
    return CandidateResult(candidate, int(start.delay), method, result, held, rest,
                           _mean_fit(held.fit_percent), _mean_fit(rest.fit_percent), criteria,
                           white, _unphysical(result, candidate, modes, recheck), modes,
                           recheck, seconds)


def _predicted(params: Params, plant: Plant, states: np.ndarray) -> np.ndarray:
    y = np.asarray(plant.outputs(params, states))
    return np.stack([y[:, plant.output_names.index(c)] for c in plant.measured])


def _modes_hz(result: FitResult, plant: Plant) -> tuple[tuple[float, float], ...]:
    """Per flexible mode its hub-held frequency √(Ks_i/Jl_i)/2π [Hz] and the half-width of
    its 95 % interval from the fit's covariance (first order in the log coordinates the
    fit moves stiffnesses and inertias on; nan when either of the mode's is held)."""
    out = []
    for i in range(1, plant.oscillatory_count + 1):
        ks, jl = ("Ks", "Jl") if i == 1 else (f"Ks{i}", f"Jl{i}")
        p = result.params
        if getattr(p, ks, None) is None or getattr(p, jl, None) is None:
            continue
        hz = math.sqrt(float(getattr(p, ks)) / float(getattr(p, jl))) / (2 * math.pi)
        half = math.nan
        if ks in result.free and jl in result.free:
            a, b = result.free.index(ks), result.free.index(jl)
            cov = np.asarray(result.covariance)
            var = (cov[a, a] + cov[b, b] - 2 * cov[a, b]) / 4  # log f = (log Ks − log Jl)/2
            half = 1.96 * hz * math.sqrt(var) if var >= 0 else math.nan
        out.append((hz, half))
    return tuple(out)


def _unphysical(result, candidate, modes, recheck) -> tuple[str, ...]:
    found = [f"{name}: {why}" for name, why in out_of_range(result.params).items()
             if name in candidate.free]
    found += [f"{name} at its bound" for name in result.at_bound]
    if recheck is not None:
        for i, ((f1, h1), (f2, h2)) in enumerate(zip(modes, recheck, strict=False), start=1):
            spread = math.hypot(h1, h2)
            if math.isfinite(spread) and abs(f1 - f2) > spread:
                found.append(f"mode {i}: {f1:.3g} Hz on the estimation records but {f2:.3g} Hz "
                             f"on the validation records (beyond their ±{spread:.2g} Hz)")
    return tuple(found)
