"""What a fit found: :class:`FitResult`, its covariance and intervals, and what the data
cannot identify.

The covariance is the Gauss–Newton inverse Hessian with each record's and channel's own
residual variance (a sandwich, since the channels are normalised by their spread, not their
noise), and the singular values of the scaled Jacobian tell which parameter combinations the
data cannot separate (MODEL.md §7).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

from .covariance import effective_samples, hac_meat, whitened_scores
from .metrics import WhitenessTest, _check_whiteness, _ljung_box, whiteness
from .params import PARAM_NAMES, Params
from .simulate import plant_output_matrix, simulate

Z95 = 1.959963984540054
"""The two-sided 95 % quantile of the standard normal."""


class Identifiability(NamedTuple):
    """Singular values of the log-scaled Jacobian, and the combinations the data cannot tell.

    ``unidentifiable`` lists, for each singular value below ``tolerance``·max, the direction
    in log-parameter space as ``{name: exponent}`` (largest exponent 1): the data do not
    determine the product Π name^exponent.
    """

    singular_values: np.ndarray
    condition_number: float
    tolerance: float
    unidentifiable: list[dict[str, float]]

    @property
    def ok(self) -> bool:
        return not self.unidentifiable


class FitResult(NamedTuple):
    """What :func:`fit` found.

    ``std`` and ``ci95`` (the log-normal 95 % interval) are None for fixed parameters, for
    free ones the data cannot identify and for those that ended at a bound (``at_bound``).
    ``x0`` (n,) and ``states`` (N, n) are each record's estimated initial state and the
    fitted model simulated freely from it over the whole record (n states of ``plant``, the
    spec of the structure fitted), which is also what ``fit_percent`` and ``whiteness`` (per
    measured channel, of the free-run residual) score, even when the fit used segments.
    ``covariance`` and ``correlation`` cover the free parameters
    in log, then the estimated states.

    ``verdict`` is ``"ok"`` or ``"suspect"``; ``suspect_reasons`` says why: a channel's FIT
    (:attr:`criterion_fit_percent`) below ``min_fit_percent`` on some record, a free
    parameter outside its documented physical range (:data:`~sysid.params.PARAM_RANGES`),
    one that moved more than :data:`~sysid.fit_checks.SUSPECT_FACTOR` times from its
    start, a record spanning fewer than :data:`~sysid.fit_checks.MIN_PERIODS` periods of
    the fitted arm mode, a physical relation the plant declares (:meth:`Plant.consistency`)
    broken, starts that reached other optima at similar losses, or Levenberg–Marquardt
    stopping before it converged. A suspect fit "converged" to something the data do not support; do
    not use its parameters without looking.

    ``ci_method`` is the covariance the intervals come from (``"white"`` or ``"hac"``:
    :mod:`sysid.covariance`), ``effective_samples`` each record's channels' effective
    sample size (N for white residuals, about N (1 − ρ)/(1 + ρ) for AR(1) ones),
    ``hac_bandwidth`` each record's Bartlett bandwidth [samples] where HAC was used, and
    ``folds`` the :class:`~sysid.folds.Folds` of ``fit(folds=K)`` (else None). With
    ``ci_method="bootstrap"`` the intervals are the resamples' percentiles
    (:mod:`sysid.bootstrap`): ``bootstrap_samples`` kept, each record's block length.

    ``criterion`` is what the fit minimised (``"oe"`` or ``"pem"``). A prediction-error fit
    also holds ``predictor_gain`` L (n × m: states by measured channels) and
    ``innovation_std``, each record's channels' rms one-step prediction error [rad], and
    ``prediction_fit_percent``, each record's channels' FIT of the one-step prediction; its
    ``whiteness`` (and the ``ci="auto"`` choice) then tests the innovations, which are white
    when the model and its noise model are right, while ``fit_percent`` stays the free-run
    simulation's. ``start_spread`` (a :class:`~sysid.starts.StartSpread`; None with
    ``starts=1``) holds each screened start's estimates and loss; starts that reach
    different optima with similar losses make the result suspect. ``schema_starts`` names
    the fields freed while 0 and the :data:`~sysid.params.FREE_STARTS` value each started
    from. The free run of a closed-loop record drifts with the disturbances the
    loop rejected, whatever the parameters, so a prediction-error fit is judged (its retry
    and the FIT check of the verdict) on the one-step FIT, as MATLAB's ``pem`` reports it.
    """

    params: Params
    free: tuple[str, ...]
    std: dict[str, float | None]
    ci95: dict[str, tuple[float, float] | None]
    at_bound: tuple[str, ...]
    covariance: np.ndarray
    correlation: np.ndarray
    x0: list[np.ndarray]
    states: list[np.ndarray]
    fit_percent: list[dict[str, float]]
    whiteness: list[dict[str, WhitenessTest]]
    loss: float
    iterations: int
    converged: bool
    segments: list[int]
    identifiability: Identifiability
    verdict: str = "ok"
    suspect_reasons: tuple[str, ...] = ()
    plant: str = "flexjoint"
    ci_method: str = "white"
    effective_samples: list[dict[str, float]] = []
    hac_bandwidth: list[float] = []
    folds: Any = None  # a sysid.folds.Folds when fit(folds=K) was asked
    bootstrap_block_length: list[int] = []
    bootstrap_samples: int = 0
    criterion: str = "oe"
    predictor_gain: Any = None  # pem: the innovations gain L (n, m)
    innovation_std: list[dict[str, float]] = []  # pem: each record's channels' rms [rad]
    prediction_fit_percent: list[dict[str, float]] = []  # pem: one-step FIT per record
    start_spread: Any = None  # a sysid.starts.StartSpread when fit(starts=N > 1) screened
    schema_starts: dict[str, float] = {}  # fields freed while 0, started at FREE_STARTS

    @property
    def criterion_fit_percent(self) -> list[dict[str, float]]:
        """The FIT of what the fit minimised, per record and channel: the free-run
        simulation's (``"oe"``) or the one-step prediction's (``"pem"``)."""
        return self.prediction_fit_percent if self.criterion == "pem" else self.fit_percent

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-ready values (what ``sysid fit`` writes to result.json): each
        parameter's value, whether free, std and 95 % interval; the FIT % (mean over records
        and per record), the initial states, the diagnostics, the correlation of the free
        parameters and the verdict. The states and the covariance are left out."""
        ident = self.identifiability
        n_free = len(self.free)
        return {
            "plant": self.plant,
            "params": {name: {"value": (int if name == "delay" else float)(
                                  getattr(self.params, name)),
                              "free": name in self.free, "std": self.std.get(name),
                              "ci95": list(self.ci95[name]) if self.ci95.get(name) else None}
                       for name in PARAM_NAMES if getattr(self.params, name) is not None},
            "fit_percent": {c: float(np.mean([f[c] for f in self.fit_percent]))
                            for c in self.fit_percent[0]},
            "fit_percent_per_record": self.fit_percent,
            "x0": [[float(v) for v in x0] for x0 in self.x0],
            "at_bound": list(self.at_bound), "segments": self.segments,
            "whiteness": [{c: {"p_value": test.p_value, "white": test.white,
                               "fraction_outside": test.fraction_outside}
                           for c, test in record.items()} for record in self.whiteness],
            "converged": self.converged, "iterations": self.iterations, "loss": self.loss,
            "identifiability": {"ok": ident.ok, "condition_number": ident.condition_number,
                                "singular_values": [float(v) for v in ident.singular_values],
                                "unidentifiable": ident.unidentifiable},
            "correlation": np.where(np.isfinite(self.correlation), self.correlation,
                                    0.0)[:n_free, :n_free].tolist(),
            "verdict": self.verdict, "suspect_reasons": list(self.suspect_reasons),
            "ci": self.ci_method,
            "effective_samples_per_record": self.effective_samples,
            "hac_bandwidth_per_record": self.hac_bandwidth or None,
            "folds": None if self.folds is None else self.folds.to_dict(),
            "bootstrap": ({"samples": self.bootstrap_samples,
                           "block_length_per_record": self.bootstrap_block_length}
                          if self.ci_method == "bootstrap" else None),
            "criterion": self.criterion,
            "predictor_gain": (None if self.predictor_gain is None else
                               np.asarray(self.predictor_gain, dtype=float).tolist()),
            "innovation_std_per_record": self.innovation_std or None,
            "prediction_fit_percent": ({c: float(np.mean([f[c] for f in
                                                          self.prediction_fit_percent]))
                                        for c in self.prediction_fit_percent[0]}
                                       if self.prediction_fit_percent else None),
            "prediction_fit_percent_per_record": self.prediction_fit_percent or None,
            "starts": None if self.start_spread is None else self.start_spread.to_dict(),
            "schema_starts": dict(self.schema_starts) or None,
        }


def _summarise(z, r, loss, jac_z, unpack, *, segs, free, coordinates,
               method, plant, coulomb_smoothing, iterations, converged,
               identifiability_tolerance, ci="white", criterion="oe") -> FitResult:
    n_free = len(free)
    p = jac_z.shape[1]
    zp = np.asarray(z)[:n_free]
    params, starts = unpack(z)
    values = [float(getattr(params, name)) for name in free]
    at_bound = tuple(name for name, c, v in zip(free, coordinates, zp, strict=True)
                     if v <= c.lower or v >= c.upper)
    # Jacobian columns and covariances in log-parameter (and state) units.
    scale = np.ones(p)
    scale[:n_free] = [c.dz_dlog(v) if v > 0 else 1.0
                      for c, v in zip(coordinates, values, strict=True)]
    jac = jac_z * scale
    interior = [i for i, name in enumerate(free) if name not in at_bound]
    keep_columns = interior + list(range(n_free, p))
    jac_kept = jac[:, keep_columns]

    # Each (record, channel) block of residuals has its own noise level in normalised
    # units, so the white covariance is the sandwich A⁺ (Σ_g σ_g² J_gᵀ J_g) A⁺ with A = JᵀJ
    # over all rows (continuity included) and the meat over the data rows only; the HAC one
    # replaces each record's meat by the long-run variance of its per-sample scores, taken
    # after each channel's residual is whitened by an AR model (sysid.covariance).
    rn = np.asarray(r)
    n_channels = len(plant.measured)
    sizes = [seg.samples for seg in segs for _ in range(n_channels)]
    edges = np.cumsum([0] + sizes)
    inflate = edges[-1] / max(edges[-1] - len(keep_columns), 1)
    scores = [free_run(params, seg.u_full, seg.y_full, seg.dt, x0[0], method,
                       coulomb_smoothing, plant) for seg, x0 in zip(segs, starts, strict=True)]
    states, fits, white = (list(column) for column in zip(*scores, strict=True))
    innovation_std, prediction_fits = [], []
    if criterion == "pem":  # the innovations are the residuals; test those for whiteness
        white, k = [], 0
        for seg in segs:
            record, spread, predicted = {}, {}, {}
            for i, c in enumerate(plant.measured):
                block = rn[edges[k]:edges[k + 1]]
                record[c] = whiteness(block, lags=min(25, block.size - 3))
                error = block * float(np.asarray(seg.scale)[i, 0])  # [rad]
                spread[c] = float(np.sqrt(np.mean(error ** 2)))
                measured = np.asarray(seg.y_full)[i]
                predicted[c] = _fit_percent(measured, measured + error)
                k += 1
            white.append(record)
            innovation_std.append(spread)
            prediction_fits.append(predicted)
    matrix = np.asarray(plant_output_matrix(plant, params))
    effective = [{c: effective_samples(np.asarray(seg.y_full)[i]
                                       - x @ matrix[plant.output_names.index(c)])
                  for i, c in enumerate(plant.measured)}
                 for seg, x in zip(segs, states, strict=True)]
    if ci == "bootstrap":  # the states' rows; the parameters' are replaced by the resamples
        ci = "hac"
    if ci == "auto":
        ci = "white" if all(test.white for record in white for test in record.values()) \
            else "hac"
    meat = np.zeros((len(keep_columns),) * 2)
    bandwidths = []
    parameter_columns = slice(0, len(interior))
    for k in range(len(segs)):
        rows = [slice(edges[k * n_channels + c], edges[k * n_channels + c + 1])
                for c in range(n_channels)]
        if ci == "hac":
            per_sample = whitened_scores([jac_kept[row] for row in rows],
                                         [rn[row] for row in rows])  # (N, p)
            long_run = hac_meat(per_sample, bandwidth_columns=parameter_columns)
            meat += inflate * long_run.omega
            bandwidths.append(long_run.bandwidth)
        else:
            for row in rows:
                block = jac_kept[row]
                meat += inflate * float(np.mean(rn[row] ** 2)) * (block.T @ block)
    ident = _identifiability(jac[:edges[-1], interior], tuple(free[i] for i in interior),
                             identifiability_tolerance)
    s, vt = _singular(jac_kept)
    keep = s > identifiability_tolerance * s[0] if s.size else s > 0
    inv = (vt[keep].T / s[keep] ** 2) @ vt[keep]
    kept_cov = inv @ meat @ inv
    covariance = np.zeros((p, p))
    covariance[np.ix_(keep_columns, keep_columns)] = kept_cov
    std_log = np.sqrt(np.clip(np.diag(covariance), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = covariance / np.outer(std_log, std_log)

    unidentified = {name for combo in ident.unidentifiable for name, e in combo.items()
                    if abs(e) > 0.1}
    std: dict[str, float | None] = {}
    ci95: dict[str, tuple[float, float] | None] = {}
    for name in PARAM_NAMES:
        if name in free and name not in unidentified and name not in at_bound:
            i = free.index(name)
            value, spread = values[i], float(std_log[i])
            if coordinates[i].signed:  # the column was in z units: spread is of p/unit
                unit = coordinates[i].unit
                std[name] = unit * spread
                ci95[name] = (max(value - Z95 * unit * spread, unit * coordinates[i].lower),
                              min(value + Z95 * unit * spread, unit * coordinates[i].upper))
                continue
            std[name] = value * spread
            if coordinates[i].log:
                ci95[name] = (value * math.exp(-Z95 * spread), value * math.exp(Z95 * spread))
            else:  # normal, cut at the bounds
                unit = coordinates[i].unit
                ci95[name] = (max(value * (1 - Z95 * spread), unit * coordinates[i].lower),
                              min(value * (1 + Z95 * spread), unit * coordinates[i].upper))
        else:
            std[name], ci95[name] = None, None
    return FitResult(
        params=jax.tree.map(lambda v: float(v), params), free=free, std=std, ci95=ci95,
        at_bound=at_bound, covariance=covariance, correlation=correlation,
        x0=[np.asarray(x[0]) for x in starts], states=states, fit_percent=fits,
        whiteness=white, loss=loss, iterations=iterations, converged=converged,
        segments=[int(seg.u.shape[0]) for seg in segs], identifiability=ident,
        plant=plant.spec, ci_method=ci, effective_samples=effective,
        hac_bandwidth=bandwidths, criterion=criterion, innovation_std=innovation_std,
        prediction_fit_percent=prediction_fits,
    )


def _singular(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The singular values and right singular vectors (rows) of a tall ``a`` (N, p), from
    its QR factor R (p, p): those of R are a's, at half the time of a's own SVD."""
    _, s, vt = np.linalg.svd(np.linalg.qr(a, mode="r"), full_matrices=False)
    return s, vt


def _identifiability(jac: np.ndarray, free: tuple[str, ...], tolerance: float) -> Identifiability:
    if not free:
        return Identifiability(np.zeros(0), 1.0, tolerance, [])
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0):
        zero = [free[i] for i in np.flatnonzero(norms == 0)]
        s = np.linalg.svd(jac, compute_uv=False)
        return Identifiability(s, math.inf, tolerance, [{name: 1.0} for name in zero])
    s, vt = _singular(jac)
    condition = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    combos = []
    for k in np.flatnonzero(s < tolerance * s[0]):
        v = vt[k] / vt[k][np.argmax(np.abs(vt[k]))]
        combos.append({name: round(float(e), 3) for name, e in zip(free, v, strict=True)
                       if abs(e) > 1e-3})
    return Identifiability(s, condition, tolerance, combos)


def _fit_percent(measured: np.ndarray, predicted: np.ndarray) -> float:
    """:func:`sysid.fit_percent` of one channel, in numpy."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(100.0 * (1.0 - np.linalg.norm(measured - predicted)
                              / np.linalg.norm(measured - measured.mean())))


FREE_RUN_CHUNK = 1 << 17
"""Samples per simulated chunk of a long record in :func:`free_run` (``"zoh"``): the record
is simulated chunk by chunk, each from the state the last one ended in, into one (N, n)
array, so that no more than a chunk of the simulation's intermediates is ever formed (and
every chunk has one length: one compile). ZOH chunking is exact up to rounding (~1e-15)."""


def _scores(measured: np.ndarray, states: np.ndarray, row: np.ndarray, chunk: int
            ) -> tuple[float, WhitenessTest]:
    """FIT % and residual whiteness (lags min(25, N − 3)) of the output ``row`` (n,) of
    ``states`` (N, n) against ``measured`` (N,), from the residual formed ``chunk`` samples at
    a time (two passes: its sums, then its lag products about its mean): no (N,) array."""
    samples = len(measured)
    lags = min(25, samples - 3)
    _check_whiteness(samples, lags, 0.01)
    spans = [(a, min(a + chunk, samples)) for a in range(0, samples, chunk)]

    def residual(a, b):
        return measured[a:b] - states[a:b] @ row

    mean = measured.mean()
    spread = np.float64(sum(float(np.sum((measured[a:b] - mean) ** 2)) for a, b in spans))
    error, total = np.float64(0.0), 0.0
    for a, b in spans:
        e = residual(a, b)
        error += e @ e
        total += float(np.sum(e))
    if not math.isfinite(error):
        raise ValueError("residual contains NaN or inf")
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = float(100.0 * (1.0 - np.sqrt(error) / np.sqrt(spread)))
    centre = total / samples
    products = np.zeros(lags + 1)
    for a, b in spans:  # each piece with the lags that reach past its end
        e = residual(a, min(b + lags, samples)) - centre
        for k in range(lags + 1):
            count = max(0, min(b - a, len(e) - k))
            products[k] += float(e[:count] @ e[k:k + count])
    return fit, _ljung_box(products, samples)


def free_run(params, u, y, dt, x0, method, coulomb_smoothing, plant):
    """Simulate one record from ``x0``; its states (N, n), FIT % and residual whiteness per
    measured channel. ``u`` (N,) [V]; ``y`` the measured channels, (m, N) or m arrays (N,).

    With ``"zoh"`` a record longer than :data:`FREE_RUN_CHUNK` is simulated in chunks of
    that many samples, each carrying the state on (the delay applied across the chunks); each
    channel is scored piece by piece (:func:`_scores`), so beyond the states (N, n) no array
    of the record's length is formed."""
    u = np.asarray(u, dtype=float)
    samples = u.shape[0]
    chunk = FREE_RUN_CHUNK if method == "zoh" and samples > FREE_RUN_CHUNK else samples
    delay = min(params.delay, samples)
    held = params.replace(delay=0) if delay else params  # the delay is applied here instead
    states = np.empty((samples, plant.n_states))
    state = x0
    for start in range(0, samples, chunk):
        # one sample past the chunk, whose state the next chunk starts from; the commanded
        # voltage delayed by d samples, 0 before the record and past its end
        first, last = start - delay, min(start - delay + chunk + (chunk < samples), samples)
        commanded = u[max(first, 0):max(last, 0)]
        length = chunk + (chunk < samples)
        commanded = np.pad(commanded, (max(-first, 0), length - max(-first, 0) - len(commanded)))
        traj = simulate(held, commanded, dt=dt, x0=state, method=method, plant=plant,
                        coulomb_smoothing=coulomb_smoothing)
        x = np.asarray(traj.x)
        stop = min(start + chunk, samples)
        states[start:stop] = x[:stop - start]
        state = x[-1]
    rows = np.asarray(plant_output_matrix(plant, params))
    fits, white = {}, {}
    for i, c in enumerate(plant.measured):
        fits[c], white[c] = _scores(np.asarray(y[i], dtype=float), states,
                                    rows[plant.output_names.index(c)], FREE_RUN_CHUNK)
    return states, fits, white
