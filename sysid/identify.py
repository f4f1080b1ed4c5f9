"""Output-error grey-box fitting of the physical parameters, with uncertainty.

:func:`fit` estimates the free parameters (kept positive by a log reparameterisation, or on
a linear scale with a lower bound 0 for Beq, Bl and Tc, and inside optional bounds by
projection) and each record's initial state,
from one or several records sharing the parameters. It minimises the per-channel normalised
output error of θ and α: a short optax Adam warm start, then Levenberg–Marquardt on the exact
Jacobian (forward-mode autodiff through the simulator), stopping on convergence.

Long or drifting records can be cut into segments (multiple shooting): each segment starts
from its own estimated state, simulated as one batch, and a weighted continuity residual ties
each segment's end to the next one's start. A large weight gives the single-shooting optimum
with a better-conditioned path to it; a small one lets unmodelled drift restart at each
segment instead of spoiling the whole record.

The covariance is the Gauss–Newton inverse Hessian with each record's and channel's own
residual variance (a sandwich, since the channels are normalised by their spread, not their
noise), and the singular values of the scaled Jacobian tell which parameter combinations the
data cannot separate (MODEL.md §7).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .errors import FitError as FitError
from .errors import ParamsError
from .fit_checks import SUSPECT_FIT_PERCENT, check_records, suspect_reasons
from .limits import MAX_STATE_SAMPLES
from .metrics import WhitenessTest, fit_percent, whiteness
from .model import COULOMB_SMOOTHING
from .params import _FIELDS, PARAM_NAMES, PARAM_SCALES, Params
from .plants import Plant, get_plant
from .progress import Progress
from .simulate import simulate, simulate_with_status

DEFAULT_FREE = ("Ks", "Jl", "Km", "Kt")
"""Free by default. With Jh, Beq, Kg, Rm and the efficiencies fixed, voltage → (θ, α) data
determine Ks/Jh, Ks (1/Jh + 1/Jl), bV/Jh ∝ Kt and Beff/Jh = (Beq + bV Km Kg)/Jh: these four
are then separately identifiable (MODEL.md §7)."""

Z95 = 1.959963984540054

MODE_SEARCH_SCALES: tuple[float, ...] = tuple(float(v) for v in np.geomspace(0.6, 1.6, 21))
"""Frequency factors :func:`fit` tries for each higher link mode: ×0.6 … ×1.6 in steps of
5 %, so that one lies within 2.5 % of the truth. Measured on an 8 s log of a mode with
ζ ≈ 0.006: a full fit converges from within ±6 % of the frequency, and the loss after
:data:`MODE_SEARCH_ITERATIONS` iterations falls toward the truth only within that span (it
is flat, the mode lost, beyond)."""

MODE_SEARCH_ITERATIONS = 8
"""LM iterations of each short fit of the mode search."""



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
    below ``min_fit_percent`` on some record, a free parameter outside its documented
    physical range (:data:`~sysid.params.PARAM_RANGES`), one that moved more than
    :data:`~sysid.fit_checks.SUSPECT_FACTOR` times from its start, or a record spanning
    fewer than :data:`~sysid.fit_checks.MIN_PERIODS` periods of the fitted arm mode. A
    suspect fit "converged" to something the data do not support; do not use its parameters
    without looking.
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
        }


class _Segmented(NamedTuple):
    """One record cut into ``count`` segments of ``length`` samples (the last one padded);
    m measured channels, n states."""

    u: jnp.ndarray          # (count, length + 1) V; the extra sample reaches the next start
    y: jnp.ndarray          # (m, count, length) the measured channels
    scale: jnp.ndarray      # (m, 1) channel spread
    state_scale: jnp.ndarray  # (n,) for the continuity residual
    starts: np.ndarray      # (count, n) starting guesses of the segment states
    rest: np.ndarray        # (n,) the state at rest at the first measured values
    dt: float
    samples: int
    u_full: jnp.ndarray     # (N,) the record as given, for the free-run summary
    y_full: jnp.ndarray     # (m, N)


def _records(experiments) -> list:
    if hasattr(experiments, "u") or not isinstance(experiments, Sequence):
        experiments = [experiments]  # one record (a NamedTuple record is a Sequence too)
    if not experiments:
        raise ValueError("fit needs at least one experiment")
    return list(experiments)


def _measured(record, plant: Plant) -> np.ndarray:
    """The record's measured channels (m, N), named by ``plant.measured``."""
    try:
        return np.stack([np.asarray(getattr(record, name), dtype=float)
                         for name in plant.measured])
    except AttributeError as err:
        raise ValueError(f"plant {plant.spec} compares the channels {plant.measured}: the "
                         f"record has no {err.name!r}") from None


def _segment(record, segment_duration: float | None, plant: Plant, init: Params) -> _Segmented:
    u = np.asarray(record.u, dtype=float)
    y = _measured(record, plant)
    dt = float(record.dt)
    n = u.shape[0]
    length = n if segment_duration is None else max(2, int(round(segment_duration / dt)))
    count = max(1, math.ceil(n / length))
    length = math.ceil(n / count)  # equal segments, at most count - 1 padded samples
    index = np.minimum(np.arange(count)[:, None] * length + np.arange(length + 1), n - 1)
    # Rates by central differences over ±10 ms: a start for the segment states and a scale.
    half = max(1, int(round(0.01 / dt)))
    padded = np.pad(y, ((0, 0), (half, half)), mode="edge")
    rates = (padded[:, 2 * half:] - padded[:, :-2 * half]) / (2 * half * dt)
    guess = np.asarray(plant.state_guess(init, y.T, rates.T), dtype=float)  # (N, n)
    starts = guess[index[:, 0]]
    rest = np.asarray(plant.state_guess(init, y[:, 0], np.zeros(len(y))), dtype=float)
    angle_scale = y.std(axis=1)
    angle_scale = np.where(angle_scale > 0, angle_scale, 1.0)
    return _Segmented(
        u=jnp.asarray(u[index]), y=jnp.asarray(y[:, index[:, :length]]),
        scale=jnp.asarray(angle_scale[:, None]),
        state_scale=jnp.asarray(_state_scale(guess, plant.state_names)),
        starts=starts, rest=rest, dt=dt, samples=n, u_full=jnp.asarray(u),
        y_full=jnp.asarray(y),
    )


def _state_scale(guess: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """Spread (n,) of each guessed state over the record; a state the guess leaves at 0 (a
    mode no channel shows by itself) takes the smallest spread of its kind (angles, or
    rates: names ending in ``_dot``), else 1."""
    spread = guess.std(axis=0)
    out = spread.copy()
    is_rate = np.array([name.endswith("_dot") for name in names])
    for kind in (is_rate, ~is_rate):
        known = spread[kind & (spread > 0)]
        out[kind & ~(spread > 0)] = known.min() if known.size else 1.0
    return out


class _Coordinate(NamedTuple):
    """One free parameter's fitted coordinate z: log p (``log``), or p / ``unit`` (linear
    scale, :data:`~sysid.params.PARAM_SCALES`); ``lower``/``upper`` bound z (the fit
    projects onto them); ``signed``: a linear one whose law allows any sign (u0, c_i),
    whose uncertainty is reported on its own scale rather than in log units."""

    log: bool
    unit: float
    lower: float
    upper: float
    signed: bool = False

    def of(self, value: float) -> float:
        return math.log(value) if self.log else value / self.unit

    def dz_dlog(self, value: float) -> float:
        """dz / d(log p) at ``value``: rescales Jacobian columns to log-parameter units
        (1 for a signed one: its column stays in z units)."""
        if self.log or self.signed:
            return 1.0
        return value / self.unit


_LAWS = {f.name: f.metadata["law"] for f in _FIELDS}
_TYPICAL = {f.name: f.metadata["typical"] for f in _FIELDS}


def _coordinates(free, init, bounds) -> list[_Coordinate]:
    bounds = dict(bounds or {})
    unknown = sorted(set(bounds) - set(free))
    if unknown:
        raise ValueError(f"bounds: {unknown[0]!r} is not a free parameter")
    coordinates = []
    for name in free:
        scale, law = PARAM_SCALES[name], _LAWS[name]
        if scale == "fixed":
            raise ValueError(f"free: {name!r} is a whole number of samples and cannot be "
                             "fitted by gradient; compare fits at several values instead")
        if getattr(init, name) is None:
            raise ValueError(f"free: {name!r} is absent from the starting parameters (the "
                             "plant does not use it, or give a starting value)")
        value = float(getattr(init, name))
        signed = law == "real"
        if scale == "log" and not value > 0:
            raise ValueError(f"free parameter {name!r} must start positive")
        if scale == "linear" and not signed and not value > 0:
            raise ValueError(f"free parameter {name!r} must start positive")
        low, high = bounds.get(name, (None, None))
        low = (-math.inf if signed else 0.0) if low is None else float(low)
        # an efficiency cannot pass 1 (the physical law Params enforces)
        ceiling = 1.0 if law == "efficiency" else math.inf
        high = ceiling if high is None else min(float(high), ceiling)
        if not (low < high and (signed or low >= 0)) or math.isnan(high):
            floor = "lower < upper" if signed else "0 <= lower < upper"
            raise ValueError(f"bounds: {name!r} needs {floor}, got ({low}, {high})")
        if not (low < value < high or value == high == ceiling):
            raise ValueError(f"bounds: {name!r} starts at {value:g}, outside its bounds "
                             f"({low:g}, {high:g})")
        if scale == "linear":
            unit = abs(value) if value != 0 else float(_TYPICAL[name])
            coordinates.append(_Coordinate(False, unit, low / unit, high / unit, signed))
        else:
            coordinates.append(_Coordinate(True, 1.0, math.log(low) if low > 0 else -math.inf,
                                           math.log(high) if math.isfinite(high) else math.inf))
    return coordinates


class _Problem(NamedTuple):
    """The static structure of one fit (hashable, so the compiled residuals are reused by
    later fits of the same shape)."""

    free: tuple[str, ...]
    log: tuple[bool, ...]
    layout: tuple[tuple[int, int], ...]  # per record: offset of its states in z, count
    shapes: tuple[tuple[int, int, int], ...]  # per record: segments, length, samples
    first_fixed: bool
    method: str
    coulomb_smoothing: float
    plant: Plant


def _unpack(z, init, units, data, problem: _Problem):
    params = init.replace(**{name: jnp.exp(z[i]) if log else units[i] * z[i]
                             for i, (name, log) in enumerate(zip(problem.free, problem.log,
                                                                 strict=True))})
    size = problem.plant.n_states
    starts = []
    for (_, _, _, _, rest, _), (at, count) in zip(data, problem.layout, strict=True):
        states = z[at: at + size * count].reshape(count, size)
        starts.append(jnp.concatenate([rest[None], states]) if problem.first_fixed else states)
    return params, starts


@functools.partial(jax.jit, static_argnames="problem")
def _residuals(z, init, units, data, weight, problem: _Problem):
    """Normalised data residuals, then continuity residuals, and whether all went well."""
    params, starts = _unpack(z, init, units, data, problem)
    plant = problem.plant
    rows = [plant.output_names.index(name) for name in plant.measured]
    measure = plant.output_matrix(params)[..., rows, :]  # (m, n): the measured channels
    data_parts, link_parts, ok = [], [], True
    for (u, y, scale, state_scale, _, dt), x0, (count, length, samples) in zip(
            data, starts, problem.shapes, strict=True):
        _, x, status = simulate_with_status(
            params, u, x0=x0, dt=dt, method=problem.method, plant=plant, autodiff="forward",
            coulomb_smoothing=problem.coulomb_smoothing)
        ok = ok & jnp.all(status == 0)
        valid = np.flatnonzero(np.arange(count * length) < samples)
        for c in range(len(rows)):
            channel = jnp.einsum("n,skn->sk", measure[c], x[:, :-1])
            data_parts.append(((channel - y[c]) / scale[c]).ravel()[valid])
        if count > 1:
            link_parts.append(weight * ((x[:-1, -1, :] - x0[1:]) / state_scale).ravel())
    return jnp.concatenate(data_parts + link_parts), ok


@functools.partial(jax.jit, static_argnames="problem")
def _linearize(z, init, units, data, weight, problem: _Problem):
    """Jacobian of the residuals (forward mode: one tangent per unknown through the
    simulator gives it whole), with the residuals and the status as aux."""
    def with_aux(q):
        r, ok = _residuals(q, init, units, data, weight, problem)
        return r, (r, ok)

    return jax.jacfwd(with_aux, has_aux=True)(z)


def fit(
    experiments: Any,
    init: Params,
    *,
    free: Sequence[str] = DEFAULT_FREE,
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
    method: str = "zoh",
    estimate_x0: bool = True,
    segment_duration: float | None = None,
    continuity_weight: float = 100.0,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    warm_start_steps: int = 30,
    learning_rate: float = 0.01,
    max_iterations: int = 100,
    tolerance: float = 1e-10,
    identifiability_tolerance: float = 1e-5,
    min_fit_percent: float = SUSPECT_FIT_PERCENT,
    max_samples: float = MAX_STATE_SAMPLES,
    plant: str | Plant | None = None,
    mode_search: Sequence[float] | None = MODE_SEARCH_SCALES,
    progress: Callable[[Progress], None] | None = None,
) -> FitResult:
    """Fit the ``free`` parameters of ``init`` to one record or a list of records.

    ``plant`` is the model structure (default ``"flexjoint"``; ``"flexlink:2"`` or any
    :class:`~sysid.plants.Plant`). Each record has ``u`` (N,) V, ``dt`` s and an (N,) array
    per measured channel of the plant (``theta`` and ``alpha`` [rad] for the link plants;
    α as its gauge reads it). Residuals are (ŷ_c − y_c)/s_c with s_c the record's standard
    deviation of channel c.

    - ``free`` may be empty (only the initial states are estimated) and may name any
      parameter the plant reads except ``delay`` (a whole number: compare fits instead);
      each moves on its :data:`~sysid.params.PARAM_SCALES` scale (log, or linear for
      damping, friction, the bias u0 and the gauge weights c_i). ``bounds`` maps free names
      to ``(lower, upper)`` in SI units (None for no bound).
    - ``estimate_x0`` (default) adds each record's initial state (the plant's n states) to
      the unknowns; with ``False`` the record starts at rest at its first measured values,
      whose noise then biases the fit.
    - ``segment_duration`` (s) cuts each record into segments of about that length, each
      with its own estimated starting state (multiple shooting); a jump between one
      segment's end and the next start costs ``continuity_weight`` × the jump in units of the
      channel's spread (angles) or rate spread (rates).
    - ``mode_search``: an output-error fit of a lightly damped higher mode converges only
      from a start within about ±6 % of its frequency (else the mode's gauge weight
      collapses to 0 and the mode is lost). When a mode's stiffness in
      :attr:`~sysid.plants.Plant.higher_mode_parameters` (link modes 2 … N) is free, the
      fit first fits the other free parameters with the higher modes held, then tries each
      higher mode's frequency scaled by each of these factors (stiffness × factor²;
      :data:`MODE_SEARCH_SCALES` spans ×0.6 … ×1.6), each with
      :data:`MODE_SEARCH_ITERATIONS` LM iterations of all free parameters, mode by mode,
      and goes on from the lowest loss. None or () turns it off; a plant without higher
      modes (flexjoint) never searches.
    - ``progress`` is called with a :class:`~sysid.progress.Progress` (task ``"fit"``)
      every Adam step and LM iteration (stage ``"mode search"`` for the search's
      candidates, with ``detail`` naming the parameter and factor).
    - ``min_fit_percent`` sets when the result's ``verdict`` is ``"suspect"`` (see
      :class:`FitResult`); ``max_samples`` bounds the Jacobian (residuals × unknowns).

    Before any work, :func:`check_records` refuses records too short for the unknowns.

    Stops when the relative decrease of the loss and the step are below ``tolerance``.
    Raises :class:`FitError` if the start cannot be simulated or the fit diverges.
    """
    plant = get_plant(plant)
    plant.check_params(init, source="fit: init")
    records = _records(experiments)
    free = tuple(free)
    unknown = sorted(set(free) - set(PARAM_NAMES))
    if unknown:
        raise ValueError(f"free: unknown parameter {unknown[0]!r}")
    if len(set(free)) != len(free):
        raise ValueError("free: a parameter is named twice")
    unused = [name for name in free if name not in plant.param_names]
    if unused:
        raise ValueError(f"free: plant {plant.spec} does not use parameter {unused[0]!r} "
                         f"(it reads {', '.join(plant.param_names)})")
    if segment_duration is not None and not segment_duration > 0:
        raise ValueError(f"segment_duration must be positive, got {segment_duration}")
    if not continuity_weight >= 0:
        raise ValueError(f"continuity_weight must be >= 0, got {continuity_weight}")
    check_records(records, init, free=free, segment_duration=segment_duration,
                  estimate_x0=estimate_x0, max_samples=max_samples, plant=plant)
    origin = init
    groups = [group for group in plant.higher_mode_parameters if group[0] in free]
    if mode_search and groups:
        def staged_fit(candidate, names, iterations):
            return fit(records, candidate, free=names, bounds={k: v for k, v in (
                           bounds or {}).items() if k in names}, method=method,
                       estimate_x0=estimate_x0, segment_duration=segment_duration,
                       continuity_weight=continuity_weight,
                       coulomb_smoothing=coulomb_smoothing, warm_start_steps=0,
                       max_iterations=iterations, tolerance=tolerance,
                       max_samples=max_samples, plant=plant, mode_search=None)

        init = _search_mode_frequencies(staged_fit, init, free, groups, tuple(mode_search),
                                        max_iterations=max_iterations, bounds=bounds,
                                        progress=progress)
    coordinates = _coordinates(free, init, bounds)
    z_lower = np.array([c.lower for c in coordinates])
    z_upper = np.array([c.upper for c in coordinates])

    def project(z):
        """Clip the parameter coordinates of z into their bounds."""
        z = np.array(z, dtype=float)
        z[:n_free] = np.clip(z[:n_free], z_lower, z_upper)
        return jnp.asarray(z)
    if not free and not estimate_x0:
        raise ValueError("nothing to fit: no free parameter and estimate_x0=False")

    segs = [_segment(r, segment_duration, plant, init) for r in records]
    size = plant.n_states
    n_free = len(free)
    # Unknowns: the free parameters' z, then per record the states that start its segments
    # (the first one only when estimate_x0).
    first_fixed = not estimate_x0
    layout, offset = [], n_free
    for seg in segs:
        count = seg.u.shape[0] - (1 if first_fixed else 0)
        layout.append((offset, count))
        offset += size * count
    problem = _Problem(
        free=free, log=tuple(c.log for c in coordinates), layout=tuple(layout),
        shapes=tuple((seg.u.shape[0], seg.y.shape[2], seg.samples) for seg in segs),
        first_fixed=first_fixed, method=method, coulomb_smoothing=float(coulomb_smoothing),
        plant=plant)
    units = jnp.asarray([c.unit for c in coordinates], dtype=float)
    data = tuple((seg.u, seg.y, seg.scale, seg.state_scale, jnp.asarray(seg.rest),
                  jnp.asarray(seg.dt)) for seg in segs)
    weight = jnp.asarray(float(continuity_weight))

    def unpack(z):
        return _unpack(z, init, units, data, problem)

    def linearize_jit(z):
        return _linearize(z, init, units, data, weight, problem)

    def residuals_jit(z):
        return _residuals(z, init, units, data, weight, problem)

    def cost(z):
        r, ok = residuals_jit(z)
        value = 0.5 * float(r @ r)
        if not (bool(ok) and math.isfinite(value)):
            return math.inf, None
        return value, r

    z0 = [np.array([c.of(float(getattr(init, name)))
                    for c, name in zip(coordinates, free, strict=True)])]
    for seg in segs:
        z0.append((seg.starts[1:] if first_fixed else seg.starts).ravel())
    z = jnp.asarray(np.concatenate(z0))
    current, r = cost(z)
    if r is None:
        raise FitError("the starting parameters cannot be simulated (non-finite states)")

    # Warm start: Adam on z (gradient Jᵀr), keeping the best point seen.
    if warm_start_steps > 0:
        optimiser = optax.adam(learning_rate)
        state = optimiser.init(z)
        best_z, best = z, current
        trial = z
        for step_index in range(warm_start_steps):
            jac, (r_trial, ok) = linearize_jit(trial)
            value = 0.5 * float(r_trial @ r_trial)
            if not (bool(ok) and math.isfinite(value)):
                break
            if value < best:
                best_z, best = trial, value
            if progress is not None:
                progress(Progress("fit", "adam", step_index + 1, value))
            updates, state = optimiser.update(jac.T @ r_trial, state)
            trial = project(optax.apply_updates(trial, updates))
        z, (current, r) = best_z, cost(best_z)

    damping = 1e-3
    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007
        jac = np.asarray(linearize_jit(z)[0])
        rn = np.asarray(r)
        gradient = jac.T @ rn
        hessian = jac.T @ jac
        diag = np.diag(hessian).copy()
        diag[diag <= 0] = 1.0
        while True:
            try:
                step = np.linalg.solve(hessian + damping * np.diag(diag), -gradient)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            # A trust region of one log unit (a factor e) per iteration on the parameters:
            # a weakly seen parameter must not leap onto a plateau such as Tc → 0.
            largest = float(np.max(np.abs(step[:n_free]), initial=0.0))
            if largest > 1.0:
                step = step / largest
            trial = project(z + step)
            step = np.asarray(trial - z)
            value, r_trial = cost(trial)
            if value < current:
                decrease = (current - value) / max(current, 1e-300)
                z, current, r = trial, value, r_trial
                damping = max(damping / 3, 1e-12)
                break
            damping *= 4
            if damping > 1e12:
                decrease = 0.0
                step = np.zeros_like(step)
                break
        if progress is not None:
            progress(Progress("fit", "lm", iterations, current, {"damping": damping}))
        if decrease < tolerance or np.max(np.abs(step)) < math.sqrt(tolerance):
            converged = True
            break
    if not math.isfinite(current):
        raise FitError("the fit diverged (non-finite loss)")

    try:
        result = _summarise(z, r, current, np.asarray(linearize_jit(z)[0]), unpack,
                            segs=segs, free=free, coordinates=coordinates, method=method,
                            plant=plant, coulomb_smoothing=coulomb_smoothing,
                            iterations=iterations,
                            converged=converged,
                            identifiability_tolerance=identifiability_tolerance)
    except ParamsError as err:  # e.g. an exp() that overflowed to inf
        raise FitError(f"the fit ended outside the physical laws: {err}") from None
    reasons = suspect_reasons(result, origin, records, min_fit_percent=min_fit_percent,
                              plant=plant)
    return result._replace(verdict="suspect" if reasons else "ok", suspect_reasons=reasons)


def _search_mode_frequencies(staged_fit, init: Params, free: tuple[str, ...], groups,
                             scales: tuple[float, ...], *, max_iterations: int, bounds,
                             progress) -> Params:
    """A start for the full fit: first the parameters outside the higher modes' ``groups``
    (the higher modes held at their start), then, mode by mode, that mode's stiffness
    (``group[0]``) scaled by ``scale²`` for every scale with all ``free`` parameters
    briefly fitted; each mode keeps the lowest-loss short fit."""
    bounds = dict(bounds or {})
    held = {name for group in groups for name in group}
    best = init
    first = tuple(name for name in free if name not in held)
    if first:
        try:
            best = staged_fit(init, first, max_iterations).params
        except FitError:
            pass
    for group in groups:
        name = group[0]
        low, high = bounds.get(name, (None, None))
        trials = []
        for i, scale in enumerate(scales):
            value = float(getattr(best, name)) * float(scale) ** 2
            if (low is not None and value <= low) or (high is not None and value >= high):
                continue
            try:
                result = staged_fit(best.replace(**{name: value}), free,
                                    MODE_SEARCH_ITERATIONS)
            except FitError:
                continue
            if progress is not None:
                progress(Progress("fit", "mode search", i + 1, result.loss,
                                  {"parameter": name, "scale": float(scale)}))
            trials.append((result.loss, i, result.params))
        if trials:
            best = min(trials, key=lambda trial: (trial[0], trial[1]))[2]
    return best


def _summarise(z, r, loss, jac_z, unpack, *, segs, free, coordinates,
               method, plant, coulomb_smoothing, iterations, converged,
               identifiability_tolerance) -> FitResult:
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
    # units, so the covariance is the sandwich A⁺ (Σ_g σ_g² J_gᵀ J_g) A⁺ with A = JᵀJ over
    # all rows (continuity included) and the meat over the data rows only.
    rn = np.asarray(r)
    sizes = [seg.samples for seg in segs for _ in range(len(plant.measured))]
    edges = np.cumsum([0] + sizes)
    inflate = edges[-1] / max(edges[-1] - len(keep_columns), 1)
    meat = np.zeros((len(keep_columns),) * 2)
    for start, stop in zip(edges[:-1], edges[1:], strict=True):
        block = jac_kept[start:stop]
        meat += inflate * float(np.mean(rn[start:stop] ** 2)) * (block.T @ block)
    ident = _identifiability(jac[:edges[-1], interior], tuple(free[i] for i in interior),
                             identifiability_tolerance)
    _, s, vt = np.linalg.svd(jac_kept, full_matrices=False)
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
    scores = [_free_run(params, seg.u_full, seg.y_full, seg.dt, x0[0], method,
                        coulomb_smoothing, plant) for seg, x0 in zip(segs, starts, strict=True)]
    states, fits, white = (list(column) for column in zip(*scores, strict=True))
    return FitResult(
        params=jax.tree.map(lambda v: float(v), params), free=free, std=std, ci95=ci95,
        at_bound=at_bound, covariance=covariance, correlation=correlation,
        x0=[np.asarray(x[0]) for x in starts], states=states, fit_percent=fits,
        whiteness=white, loss=loss, iterations=iterations, converged=converged,
        segments=[int(seg.u.shape[0]) for seg in segs], identifiability=ident,
        plant=plant.spec,
    )


def _identifiability(jac: np.ndarray, free: tuple[str, ...], tolerance: float) -> Identifiability:
    if not free:
        return Identifiability(np.zeros(0), 1.0, tolerance, [])
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0):
        zero = [free[i] for i in np.flatnonzero(norms == 0)]
        s = np.linalg.svd(jac, compute_uv=False)
        return Identifiability(s, math.inf, tolerance, [{name: 1.0} for name in zero])
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    condition = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    combos = []
    for k in np.flatnonzero(s < tolerance * s[0]):
        v = vt[k] / vt[k][np.argmax(np.abs(vt[k]))]
        combos.append({name: round(float(e), 3) for name, e in zip(free, v, strict=True)
                       if abs(e) > 1e-3})
    return Identifiability(s, condition, tolerance, combos)


class Comparison(NamedTuple):
    """:func:`compare`'s scores of fixed parameters on records: per record the estimated
    initial state ``x0`` (n,), the simulated ``states`` (N, n), ``fit_percent`` and
    ``whiteness`` per measured channel."""

    x0: list[np.ndarray]
    states: list[np.ndarray]
    fit_percent: list[dict[str, float]]
    whiteness: list[dict[str, WhitenessTest]]


def compare(
    experiments: Any,
    params: Params,
    *,
    method: str = "zoh",
    plant: str | Plant | None = None,
    estimate_x0: bool = True,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
) -> Comparison:
    """Score ``params`` of ``plant`` on records it was not fitted to, as MATLAB ``compare``
    does: each record simulated open-loop from its logged voltage, from an initial state
    estimated on that record (``estimate_x0``, the parameters held fixed) or from rest at
    its first measured values."""
    plant = get_plant(plant)
    records = _records(experiments)
    if estimate_x0:
        result = fit(records, params, free=(), method=method, warm_start_steps=0,
                     coulomb_smoothing=coulomb_smoothing, plant=plant)
        return Comparison(result.x0, result.states, result.fit_percent, result.whiteness)
    x0s, scores = [], []
    for record in records:
        y = _measured(record, plant)
        x0s.append(np.asarray(plant.state_guess(params, y[:, 0], np.zeros(len(y))), float))
        scores.append(_free_run(params, np.asarray(record.u, float), y, float(record.dt),
                                x0s[-1], method, coulomb_smoothing, plant))
    states, fits, white = (list(column) for column in zip(*scores, strict=True))
    return Comparison(x0s, states, fits, white)


def _free_run(params, u, y, dt, x0, method, coulomb_smoothing, plant):
    """Simulate one record from ``x0``; its states (N, n), FIT % and residual whiteness per
    measured channel."""
    traj = simulate(params, u, dt=dt, x0=x0, method=method, plant=plant,
                    coulomb_smoothing=coulomb_smoothing)
    x = np.asarray(traj.x)
    y = np.asarray(y)
    fitted = [np.asarray(traj.output(name)) for name in plant.measured]
    fits = {c: float(fit_percent(y[i], fitted[i])) for i, c in enumerate(plant.measured)}
    white = {c: whiteness(y[i] - fitted[i], lags=min(25, y.shape[1] - 3))
             for i, c in enumerate(plant.measured)}
    return x, fits, white
