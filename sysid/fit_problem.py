"""The residuals a fit minimises: records cut into segments, the fitted coordinates of the
free parameters, and the jitted residual vector and its Jacobian.

Each record's measured channels (the plant's ``measured`` outputs) are normalised by their
spread; with several segments (multiple shooting) a weighted continuity residual ties each
segment's end to the next one's start, in units of the state's spread.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _export
from .params import _FIELDS, PARAM_SCALES, Params
from .plants import Plant
from .prediction import extended_predictor_states, linear_predictor
from .simulate import effective_input, simulate_with_status
from .zoh import discretize

PREDICTOR_RADIUS = 1.0 - 1e-6
"""A prediction-error fit keeps the predictor's poles (eigenvalues of Ad − L C) within this
radius: a step that would leave it is rejected like one that cannot be simulated."""


def predictor_gain(z, problem: _Problem):
    """The innovations gain L (n, m) of a prediction-error fit: the last n·m unknowns."""
    size, channels = problem.plant.n_states, len(problem.plant.measured)
    return z[z.shape[0] - size * channels:].reshape(size, channels)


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
    return np.stack(_channels(record, plant))


def _channels(record, plant: Plant) -> list[np.ndarray]:
    """The record's measured channels as m arrays (N,), not copied when they are float."""
    try:
        return [np.asarray(getattr(record, name), dtype=float) for name in plant.measured]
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
    guess = np.asarray(_state_guess(plant, init, y.T, rates.T), dtype=float)  # (N, n)
    starts = guess[index[:, 0]]
    rest = np.asarray(_state_guess(plant, init, y[:, 0], np.zeros(len(y))), dtype=float)
    angle_scale = y.std(axis=1)
    angle_scale = np.where(angle_scale > 0, angle_scale, 1.0)
    put = jax.device_put  # host arrays onto the device without a compiled conversion each
    return _Segmented(
        u=put(u[index]), y=put(y[:, index[:, :length]]), scale=put(angle_scale[:, None]),
        state_scale=put(_state_scale(guess, plant.state_names)),
        starts=starts, rest=rest, dt=dt, samples=n, u_full=put(u), y_full=put(y),
    )


@functools.partial(jax.jit, static_argnums=0)
def _state_guess(plant: Plant, params: Params, y, y_rate):
    """:meth:`Plant.state_guess` as one compiled call (run eagerly it is a dozen small
    operations, each compiled on its own the first time a process meets its shape)."""
    return plant.state_guess(params, y, y_rate)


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
    ties: tuple[tuple[str, str], ...] = ()  # (follower, leader): follower = leader
    criterion: str = "oe"  # "oe": simulation error; "pem": one-step prediction error


@functools.partial(jax.jit, static_argnames="problem")
def _unpack(z, init, units, data, problem: _Problem):
    params = init.replace(**{name: jnp.exp(z[i]) if log else units[i] * z[i]
                             for i, (name, log) in enumerate(zip(problem.free, problem.log,
                                                                 strict=True))})
    if problem.ties:
        params = params.replace(**{follower: getattr(params, leader)
                                   for follower, leader in problem.ties})
    size = problem.plant.n_states
    starts = []
    for (_, _, _, _, rest, _), (at, count) in zip(data, problem.layout, strict=True):
        states = z[at: at + size * count].reshape(count, size)
        starts.append(jnp.concatenate([rest[None], states]) if problem.first_fixed else states)
    return params, starts


@functools.partial(jax.jit, static_argnames="problem")
def _residuals(z, init, units, data, weight, problem: _Problem):
    """Normalised data residuals, then continuity residuals, and whether all went well."""
    if problem.criterion == "pem":
        return _innovations(z, init, units, data, problem)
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


def _innovations(z, init, units, data, problem: _Problem):
    """The normalised one-step prediction errors (y_k − C x̂_k)/s of the predictor in
    innovations form from each record's estimated x̂_0, and whether every predictor is stable
    (the poles of Ad − L C at rest within :data:`PREDICTOR_RADIUS`) and ran.

    The linear model (``method="zoh"``) runs x̂_{k+1} = (Ad − L C) x̂_k + Bd u_eff,k + L y_k
    (:func:`~sysid.prediction.linear_predictor`). The nonlinear one
    (``method="ode"``) runs the constant-gain extended predictor x̂_{k+1} = F(x̂_k, u_eff,k)
    + L (y_k − C x̂_k), F one sample of the nonlinear model
    (:func:`~sysid.prediction.extended_predictor_states`)."""
    params, starts = _unpack(z, init, units, data, problem)
    plant = problem.plant
    rows = [plant.output_names.index(name) for name in plant.measured]
    measure = plant.output_matrix(params)[..., rows, :]  # (m, n)
    gain = predictor_gain(z, problem)
    parts, ok = [], True
    for (u, y, scale, _, _, dt), x0, (_, length, _) in zip(data, starts, problem.shapes,
                                                           strict=True):
        ad, bd = discretize(params, dt, plant=plant)
        closed = ad - gain @ measure
        radius = jnp.max(jnp.abs(jnp.linalg.eigvals(jax.lax.stop_gradient(closed))))
        ok = ok & (radius < PREDICTOR_RADIUS)
        applied = effective_input(params, u[0, :length])
        if problem.method == "ode":
            states, ran = extended_predictor_states(
                params, applied, y[:, 0], x0[0], dt, gain, measure, plant=plant,
                coulomb_smoothing=problem.coulomb_smoothing)
            predicted = states @ measure.T  # (N, m)
            ok = ok & ran
        else:
            predicted = linear_predictor(ad, bd, measure, gain, applied, y[:, 0], x0[0],
                                         outputs=True)  # (N, m)
        error = (predicted.T - y[:, 0]) / scale  # (m, N)
        parts.extend(error[c] for c in range(len(rows)))
    return jnp.concatenate(parts), ok & jnp.all(jnp.isfinite(jnp.concatenate(parts)))


@functools.partial(jax.jit, static_argnames="problem")
def _linearize(z, init, units, data, weight, problem: _Problem):
    """Jacobian of the residuals (forward mode: one tangent per unknown through the
    simulator gives it whole), with the residuals and the status as aux."""
    def with_aux(q):
        r, ok = _residuals(q, init, units, data, weight, problem)
        return r, (r, ok)

    return jax.jacfwd(with_aux, has_aux=True)(z)




class _Objective(NamedTuple):
    """The compiled residuals of one fit (:func:`_residuals`, :func:`_linearize` at fixed
    data) and the bounds of the parameter coordinates."""

    init: Params
    units: jnp.ndarray
    data: tuple
    weight: jnp.ndarray
    problem: _Problem
    z_lower: np.ndarray
    z_upper: np.ndarray

    def unpack(self, z):
        return _unpack(z, self.init, self.units, self.data, self.problem)

    def linearize(self, z):
        return _export.call(_linearize, {"problem": self.problem}, z, self.init, self.units,
                            self.data, self.weight)

    def cost(self, z) -> tuple[float, np.ndarray | None]:
        """½‖r‖² and r (on the host), or (inf, None) where the simulation failed or went
        non-finite."""
        r, ok = _export.call(_residuals, {"problem": self.problem}, z, self.init, self.units,
                             self.data, self.weight)
        r = np.asarray(r)
        with np.errstate(over="ignore", invalid="ignore"):  # a diverged trial: inf, refused
            value = 0.5 * float(r @ r)
        if not (bool(ok) and math.isfinite(value)):
            return math.inf, None
        return value, r

    def project(self, z) -> np.ndarray:
        """z (on the host) with its parameter coordinates clipped into their bounds."""
        z = np.array(z, dtype=float)
        n_free = len(self.z_lower)
        z[:n_free] = np.clip(z[:n_free], self.z_lower, self.z_upper)
        return z
