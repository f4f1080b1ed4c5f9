"""Folds: refit on disjoint pieces of the data and test whether the pieces agree.

A model that is right gives estimates on disjoint pieces of data that differ only by their
noise, that is within their own intervals; a model that is wrong (a missing mode, friction,
a drifting rig) fits each piece with different parameters. :func:`fold_check` refits the
free parameters on each piece (K contiguous blocks of one record, or each record alone when
there are several), scores each fold's model on the rest of the data, and tests the
hypothesis of one parameter vector for all folds with the Wald statistic

    χ² = Σ_k (b_k − b̄)ᵀ V_k⁻¹ (b_k − b̄),   b̄ = (Σ_k V_k⁻¹)⁻¹ Σ_k V_k⁻¹ b_k,

χ²((K − 1)·p) under the hypothesis, from each fold's estimates b_k and covariance V_k (the
fit's ``ci`` option: HAC where the residuals are coloured, so that noise alone does not raise
the flag), in log for the parameters the fit moves in log.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import scipy.special

from .data import MIN_SAMPLES, crop
from .errors import ArgumentError

MODEL_ERROR_LEVEL = 0.01
"""The model-error flag is raised when the test of equal parameters across folds has a
p-value below this."""


class Folds(NamedTuple):
    """What :func:`fold_check` found. Per fold k: ``pieces[k]`` (record index, start s, stop
    s) it was fitted on, its ``estimates`` and ``ci95`` (None where it gives none), and
    ``held_out_fit_percent`` (FIT % per channel, the mean over the other pieces, each from
    its own estimated initial state). ``spread`` is each parameter's (min, max) over the
    folds; ``tested`` the parameters in the test (those every fold gives an interval for);
    ``statistic``, ``dof`` and ``p_value`` the Wald test; ``model_error`` whether
    ``p_value`` < :data:`MODEL_ERROR_LEVEL`."""

    pieces: list[tuple[int, float, float]]
    estimates: list[dict[str, float]]
    ci95: list[dict[str, tuple[float, float] | None]]
    held_out_fit_percent: list[dict[str, float]]
    spread: dict[str, tuple[float, float]]
    tested: tuple[str, ...]
    statistic: float
    dof: int
    p_value: float
    model_error: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values (what ``sysid fit --folds`` writes under ``"folds"``)."""
        return {
            "pieces": [{"record": i, "start_s": a, "stop_s": b} for i, a, b in self.pieces],
            "estimates": self.estimates,
            "ci95": [{k: (list(v) if v else None) for k, v in c.items()} for c in self.ci95],
            "held_out_fit_percent": self.held_out_fit_percent,
            "spread": {k: list(v) for k, v in self.spread.items()},
            "tested": list(self.tested), "statistic": self.statistic, "dof": self.dof,
            "p_value": self.p_value, "model_error": self.model_error,
            "level": MODEL_ERROR_LEVEL,
        }

    def summary(self) -> str:
        """One line: whether the folds agree, with the test and the widest spreads."""
        test = f"chi2 {self.statistic:.3g}, {self.dof} dof, p {self.p_value:.2g}"
        if not self.model_error:
            return f"folds: {len(self.pieces)} agree within their intervals ({test})"
        spread = ", ".join(f"{k} {lo:.4g}…{hi:.4g}" for k, (lo, hi) in self.spread.items()
                           if k in self.tested)
        return (f"MODEL ERROR: the {len(self.pieces)} folds disagree beyond their own "
                f"intervals ({test}): {spread}")


def check_folds(folds, records=None, *, name: str = "folds") -> None:
    """Raise :class:`~sysid.ArgumentError` (its message starting with ``name``, the keyword
    or flag) unless ``folds`` is a whole number ≥ 2 and, for a single record among
    ``records``, at most one fold per :data:`~sysid.data.MIN_SAMPLES` of its samples."""
    if not (isinstance(folds, int) and not isinstance(folds, bool) and folds >= 2):
        raise ArgumentError(f"{name} must be a whole number >= 2, got {folds!r}",
                            argument="folds")
    if records is not None and len(records) == 1:
        n = int(records[0].n)
        most = n // MIN_SAMPLES
        if folds > most:
            raise ArgumentError(f"{name} {folds}: a record of {n} samples makes at most "
                                f"{most} folds (of {MIN_SAMPLES} samples or more each)",
                                argument="folds")


def _pieces(records, folds: int) -> list[tuple[int, float, float]]:
    check_folds(folds, records)
    if len(records) > 1:
        return [(i, 0.0, float(r.t[-1] - r.t[0] + r.dt)) for i, r in enumerate(records)]
    record = records[0]
    span = float(record.t[-1] - record.t[0] + record.dt)
    edges = np.linspace(0.0, span, folds + 1)
    return [(0, float(a), float(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _piece(records, piece):
    index, start, stop = piece
    record = records[index]
    if len(records) > 1:
        return record
    return crop(record, start, stop)


def fold_pieces(records, folds: int) -> list:
    """The records of each fold: ``folds`` contiguous blocks of a single record, or each of
    several records."""
    return [_piece(records, piece) for piece in _pieces(records, folds)]


def _wald(estimates, covariances) -> tuple[float, int]:
    precisions = [np.linalg.pinv(v) for v in covariances]
    total = sum(precisions)
    mean = np.linalg.solve(total, sum(p @ b for p, b in zip(precisions, estimates,
                                                            strict=True)))
    statistic = float(sum((b - mean) @ p @ (b - mean)
                          for p, b in zip(precisions, estimates, strict=True)))
    return statistic, (len(estimates) - 1) * len(mean)


def fold_check(records, result, *, folds: int, refit: Callable, compare: Callable) -> Folds:
    """Refit ``result``'s free parameters on each fold (``refit(pieces, start)`` returns a
    :class:`~sysid.FitResult`; ``compare(pieces, params)`` a comparison with
    ``fit_percent``) and test that the folds agree. ``folds`` (≥ 2) contiguous blocks of a
    single record; with several records each record is a fold (``folds`` is checked but
    otherwise ignored)."""
    check_folds(folds)
    pieces = _pieces(records, folds)
    fits, held = [], []
    for k, piece in enumerate(pieces):
        fitted = refit(_piece(records, piece), result.params)
        others = [_piece(records, p) for j, p in enumerate(pieces) if j != k]
        scores = compare(others, fitted.params).fit_percent
        held.append({c: float(np.mean([s[c] for s in scores])) for c in scores[0]})
        fits.append(fitted)
    free = result.free
    estimates = [{name: float(getattr(f.params, name)) for name in free} for f in fits]
    tested = tuple(name for name in free if all(f.std.get(name) for f in fits))
    vectors, covariances = [], []
    for f in fits:
        rows = [free.index(name) for name in tested]
        std = np.array([f.std[name] for name in tested])
        correlation = np.nan_to_num(f.correlation[np.ix_(rows, rows)])
        np.fill_diagonal(correlation, 1.0)
        covariances.append(correlation * np.outer(std, std))
        vectors.append(np.array([float(getattr(f.params, name)) for name in tested]))
    statistic, dof = _wald(vectors, covariances) if tested else (0.0, 0)
    p_value = float(scipy.special.chdtrc(dof, statistic)) if dof else 1.0
    if not math.isfinite(statistic):
        p_value = 0.0
    return Folds(
        pieces=pieces, estimates=estimates, ci95=[{n: f.ci95[n] for n in free} for f in fits],
        held_out_fit_percent=held,
        spread={name: (min(e[name] for e in estimates), max(e[name] for e in estimates))
                for name in free},
        tested=tested, statistic=statistic, dof=dof, p_value=p_value,
        model_error=p_value < MODEL_ERROR_LEVEL,
    )
