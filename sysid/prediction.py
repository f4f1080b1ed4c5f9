"""K-step-ahead predictions of a linear model with an innovations gain, as MATLAB's
``compare(data, model, K)`` makes them: what :func:`sysid.compare` scores with ``horizon``.

The one-step predictor of a prediction-error fit (``fit(criterion="pem")``) is
x̂_{k+1|k} = Ad x̂_{k|k−1} + Bd u_eff,k + L (y_k − C x̂_{k|k−1}). The K-step prediction of
y_k uses the data up to k − K: from x̂_{k−K+1|k−K} the model runs K − 1 samples on the input
alone. Written against the free run s_k from the same x̂_0 (s_{k+1} = Ad s_k + Bd u_eff,k),
that is ŷ_{k|k−K} = C (s_k + Ad^{K−1} d_{k−K+1}) with d_j = x̂_{j|j−1} − s_j (d_j = 0 for
j ≤ 0): one pass of the predictor and one of the free run give every k at once. K = 1 is the
one-step prediction (its errors are the innovations), K = ∞ the simulation.

The nonlinear model (``method="ode"``) has the constant-gain extended predictor x̂_{k+1} =
F(x̂_k, u_eff,k) + L (y_k − C x̂_k), F one sample of the model
(:func:`extended_predictor_states`); its K-step prediction runs every x̂_{k−K+1|k−K} K − 1
samples on the input, all of them as one batch of simulations.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import ArgumentError
from .limits import MAX_STATE_SAMPLES, check_work
from .params import Params
from .plants import Plant, get_plant
from .simulate import effective_input, simulate
from .tolerances import DEFAULT_TOLERANCES
from .zoh import discretize, zoh_response, zoh_states


def check_horizon(horizon: float) -> float:
    """``horizon`` as a float: a whole number of samples ≥ 1, or ``math.inf`` (the
    simulation); :class:`~sysid.ArgumentError` naming ``horizon`` otherwise."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, float, np.integer,
                                                             np.floating)):
        raise ArgumentError(f"horizon must be a whole number of samples >= 1 or inf, got "
                            f"{horizon!r}", argument="horizon")
    value = float(horizon)
    if value == math.inf:
        return value
    if not (math.isfinite(value) and value >= 1 and value == int(value)):
        raise ArgumentError(f"horizon must be a whole number of samples >= 1 or inf, got "
                            f"{horizon!r}", argument="horizon")
    return value


def check_predictor_gain(gain: ArrayLike, plant: Plant) -> np.ndarray:
    """The innovations gain L as a finite float array (n, m) for ``plant`` (n states, m
    measured channels); :class:`~sysid.ArgumentError` naming ``predictor_gain`` otherwise."""
    try:
        value = np.asarray(gain, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentError("predictor_gain must be an array of numbers",
                            argument="predictor_gain") from None
    shape = (plant.n_states, len(plant.measured))
    if value.shape != shape:
        raise ArgumentError(f"predictor_gain must have shape {shape} (states "
                            f"{', '.join(plant.state_names)} by measured channels "
                            f"{', '.join(plant.measured)}) for plant {plant.spec}, got "
                            f"{value.shape}", argument="predictor_gain")
    if not np.all(np.isfinite(value)):
        raise ArgumentError("predictor_gain has values that are not finite",
                            argument="predictor_gain")
    return value


def predictor_radius(params: Params, predictor_gain: ArrayLike, *, dt: float,
                     plant: str | Plant | None = None) -> float:
    """The spectral radius of Ad − L C, the one-step predictor's state matrix for
    ``params`` of ``plant`` at sample time ``dt`` [s] (the exact ZOH of the linear model,
    as the prediction-error fit keeps it, with ``method="ode"`` too: its linearisation at
    rest). Below 1 the predictor forgets its start; at or above 1 its predictions grow
    without bound."""
    plant = get_plant(plant)
    gain = np.asarray(predictor_gain, float)
    ad, _ = discretize(params, dt, plant=plant)
    rows = [plant.output_names.index(name) for name in plant.measured]
    measure = np.asarray(plant.output_matrix(params), float)[np.asarray(rows)]
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(ad, float) - gain @ measure))))


def check_predictor_stable(params: Params, predictor_gain: ArrayLike, *, dt: float,
                           plant: str | Plant | None = None) -> float:
    """:func:`predictor_radius`, refused with :class:`~sysid.ArgumentError` naming
    ``predictor_gain`` (and the radius) unless it is below 1."""
    radius = predictor_radius(params, predictor_gain, dt=dt, plant=plant)
    if not radius < 1.0:  # NaN too
        raise ArgumentError(f"predictor_gain makes the predictor unstable with these "
                            f"parameters at dt {dt:g} s: the spectral radius of Ad - L C is "
                            f"{radius:.6g}, not below 1 (use the gain a prediction-error fit "
                            "of these parameters wrote)", argument="predictor_gain")
    return radius


def predictor_x0(params: Params, u: ArrayLike, y: ArrayLike, *, dt: float,
                 predictor_gain: ArrayLike, x0: ArrayLike, plant: str | Plant | None = None,
                 method: str = "zoh", coulomb_smoothing: float | None = None,
                 iterations: int = 5) -> np.ndarray:
    """The predictor's initial state x̂_0 (n,) estimated on a record as the
    prediction-error fit estimates it: minimising the one-step prediction errors, each
    channel divided by its spread (the fit's criterion, ``y.std``), with the parameters and
    the gain held. ``x0`` (n,) is the start; ``u`` (N,) [V], ``y`` (m, N) [rad], ``dt``
    [s], as :func:`predict`. The linear predictor's errors are affine in x̂_0, so one
    Gauss-Newton step (differences are exact) reaches the minimum; the nonlinear one takes
    up to ``iterations``. On the record a prediction-error fit ran on this is the fit's own
    x̂_0 (to the fit's tolerance), so ``predict(..., horizon=1)`` from it gives the fit's
    ``prediction_fit_percent``; on another record it is that record's best start."""
    y = np.asarray(y, float)
    spread = y.std(axis=1)
    weight = 1.0 / np.where(spread > 0, spread, 1.0)  # (m,)
    state = np.asarray(x0, float).copy()

    def errors(start):
        predicted = predict(params, u, y, dt=dt, predictor_gain=predictor_gain, horizon=1,
                            x0=start, plant=plant, method=method,
                            coulomb_smoothing=coulomb_smoothing)
        return ((predicted.T - y) * weight[:, None]).ravel()

    current = errors(state)
    for _ in range(iterations):
        steps = 1e-4 * np.maximum(1.0, np.abs(state))
        jacobian = np.stack([(errors(state + h * e) - current) / h
                             for h, e in zip(steps, np.eye(state.size), strict=True)], axis=1)
        step = np.linalg.lstsq(jacobian, -current, rcond=None)[0]
        trial = state + step
        candidate = errors(trial)
        if not (np.all(np.isfinite(candidate)) and candidate @ candidate <= current @ current):
            break
        done = candidate @ candidate >= (1 - 1e-12) * (current @ current)
        state, current = trial, candidate
        if done or method == "zoh":
            break
    return state


def linear_predictor(ad, bd, measure, gain, applied, y, x0, *, outputs: bool = False):
    """The one-step predictor x̂_{k+1} = (Ad − L C) x̂_k + Bd u_eff,k + L y_k of the linear
    model from ``x0`` (n,): its states x̂_{k|k−1} (N, n), or with ``outputs`` the predicted
    channels C x̂_k (N, m) without forming the states. ``applied`` (N,) [V] is the voltage
    reaching the motor, ``y`` (m, N) the measured channels, ``measure`` C (m, n), ``gain``
    L (n, m). One system driven through 1 + m inputs, u and each measured channel, on the
    blocked exact-ZOH products (:func:`~sysid.zoh.zoh_response`). Traceable (the fit
    differentiates it)."""
    closed = ad - gain @ measure
    inputs = jnp.concatenate([bd[:, None], gain], -1)  # (n, 1 + m): Bd, then L
    drives = jnp.concatenate([applied[None], y]).T[None]  # (1, N, 1 + m)
    return zoh_response(closed, inputs, drives, x0[None],
                        measure if outputs else None)[0]


def extended_predictor_states(params: Params, applied, y, x0, dt, gain, measure, *,
                              plant: Plant, coulomb_smoothing: float):
    """The states x̂_{k|k−1} (N, n) of the constant-gain extended predictor x̂_{k+1} =
    F(x̂_k, u_k) + L (y_k − C x̂_k) from ``x0`` (n,), and whether every sample's solve met
    the fit's tolerances. ``applied`` (N,) [V] is the voltage reaching the motor, ``y``
    (m, N) the measured channels, ``gain`` L (n, m), ``measure`` C (m, n). F is one Tsit5
    step across the sample with the input held (the ZOH), as ``simulate(method="ode")``
    takes it; where any step's error estimate misses the tolerances the whole record is
    predicted again with an adaptive solve per sample. Traceable (the fit differentiates
    it in forward mode)."""
    import diffrax

    from .stepper import adaptive_step, tsit5_step

    coefficients = plant.coefficients(params)
    rtol, atol = DEFAULT_TOLERANCES.rtol, DEFAULT_TOLERANCES.atol

    def rates(state, u_k):
        return jnp.stack(jnp.broadcast_arrays(*plant.rates(
            coefficients, state, u_k, coulomb_smoothing=coulomb_smoothing)))

    def correction(state, y_k):  # state (n, 1): L times the innovation
        return (gain @ (y_k - measure @ state[:, 0]))[:, None]

    def fixed(state, inputs):
        u_k, y_k = inputs
        advanced, ratio = tsit5_step(rates, state, u_k, dt, rtol=rtol, atol=atol)
        return advanced + correction(state, y_k), (state[:, 0], ratio)

    def adaptive_sample(carry, inputs):
        state, failed = carry
        u_k, y_k = inputs
        advanced, missed = adaptive_step(rates, state, u_k, dt, rtol=rtol, atol=atol,
                                         max_steps=DEFAULT_TOLERANCES.max_steps,
                                         adjoint=diffrax.ForwardMode())  # the fit's jacfwd
        return (advanced + correction(state, y_k), failed | missed), state[:, 0]

    inputs = (applied[:, None], y.T)  # u_k (1,) for the batch of one, y_k (m,)
    _, (states, ratios) = jax.lax.scan(fixed, x0[:, None], inputs)

    def adaptive():
        (_, failed), values = jax.lax.scan(adaptive_sample, (x0[:, None], jnp.array(False)),
                                           inputs)
        return values, ~failed

    return jax.lax.cond(jnp.all(ratios <= 1.0), lambda: (states, jnp.array(True)), adaptive)


@functools.partial(jax.jit, static_argnames=("plant", "coulomb_smoothing"))
def _extended_states(params, applied, y, x0, dt, gain, measure, *, plant, coulomb_smoothing):
    return extended_predictor_states(params, applied, y, x0, dt, gain, measure, plant=plant,
                                     coulomb_smoothing=coulomb_smoothing)


def predict(params: Params, u: ArrayLike, y: ArrayLike, *, dt: float,
            predictor_gain: ArrayLike, horizon: float, x0: ArrayLike,
            plant: str | Plant | None = None, method: str = "zoh",
            coulomb_smoothing: float | None = None,
            max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """The measured channels predicted ``horizon`` K samples ahead, (N, m) [rad].

    ``u`` (N,) [V] is the logged command (the parameters' delay and bias are applied), ``y``
    (m, N) the measured channels of ``plant`` in its ``measured`` order, ``x0`` (n,) the
    predictor's and the free run's initial state, ``predictor_gain`` L (n, m), ``dt`` [s].
    Row k is ŷ_{k|k−K}; K = 1 gives the one-step predictions, ``math.inf`` the simulation.
    ``method="ode"`` predicts with the nonlinear model (its extended predictor, and the
    simulations from each predicted state; ``coulomb_smoothing`` as in
    :func:`~sysid.simulate`; a batch past ``max_samples`` state samples is refused before
    any work, :class:`~sysid.WorkLimitError`). A gain whose predictor is unstable with
    ``params`` (:func:`check_predictor_stable`) is refused, :class:`~sysid.ArgumentError`.
    Float64 needs ``jax_enable_x64``."""
    from .model import COULOMB_SMOOTHING

    plant = get_plant(plant)
    horizon = check_horizon(horizon)
    gain = check_predictor_gain(predictor_gain, plant)
    if method not in ("zoh", "ode"):
        raise ArgumentError(f"method must be 'zoh' or 'ode', got {method!r}",
                            argument="method")
    smoothing = COULOMB_SMOOTHING if coulomb_smoothing is None else float(coulomb_smoothing)
    check_predictor_stable(params, gain, dt=dt, plant=plant)
    if method == "ode":
        return _predict_nonlinear(params, u, y, dt=dt, gain=gain, horizon=horizon, x0=x0,
                                  plant=plant, coulomb_smoothing=smoothing,
                                  max_samples=max_samples)
    dtype = jnp.result_type(float)
    y = jnp.asarray(y, dtype)
    applied = effective_input(params, jnp.asarray(u, dtype))
    ad, bd = discretize(params, dt, plant=plant)
    rows = [plant.output_names.index(name) for name in plant.measured]
    measure = jnp.asarray(plant.output_matrix(params), dtype)[np.asarray(rows)]  # (m, n)
    x0 = jnp.asarray(x0, dtype)
    free = zoh_states(ad[None], bd[None], applied[None], x0[None])[0]  # (N, n): s_k
    if horizon == math.inf:
        return np.asarray(free @ measure.T)
    predicted = linear_predictor(ad, bd, measure, jnp.asarray(gain, dtype), applied, y,
                                 x0)  # (N, n): x̂_{k|k−1}
    steps = int(min(horizon, free.shape[0] + 1)) - 1  # K − 1 samples on the input alone
    correction = predicted - free  # d_k
    if steps:
        shifted = jnp.concatenate([jnp.zeros((steps, x0.shape[0]), dtype),
                                   correction[:correction.shape[0] - steps]])
        correction = shifted @ jnp.linalg.matrix_power(ad, steps).T
    return np.asarray((free + correction) @ measure.T)


def _predict_nonlinear(params, u, y, *, dt, gain, horizon, x0, plant, coulomb_smoothing,
                       max_samples):
    """:func:`predict` for the nonlinear model: the extended predictor's states, then each
    x̂_{j|j−1} run K − 1 samples on the logged input (one batch of simulations)."""
    from .errors import SimulationError

    dtype = jnp.result_type(float)
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    rows = [plant.output_names.index(name) for name in plant.measured]
    measure = np.asarray(plant.output_matrix(params), float)[np.asarray(rows)]  # (m, n)
    x0 = np.asarray(x0, float)
    if horizon == math.inf:
        x = np.asarray(simulate(params, u, dt=dt, x0=x0, method="ode", plant=plant,
                                coulomb_smoothing=coulomb_smoothing).x)
        return x @ measure.T
    applied = effective_input(params, jnp.asarray(u, dtype))
    states, ran = _extended_states(params, applied, jnp.asarray(y, dtype),
                                   jnp.asarray(x0, dtype), jnp.asarray(dt, dtype),
                                   jnp.asarray(gain, dtype), jnp.asarray(measure, dtype),
                                   plant=plant, coulomb_smoothing=coulomb_smoothing)
    if not bool(ran):
        raise SimulationError("the extended predictor's solve failed on this record")
    states = np.asarray(states)
    samples = u.shape[0]
    steps = int(min(horizon, samples + 1)) - 1
    if steps == 0:
        return states @ measure.T
    # x̂_{k|k−K}: from x̂_{j|j−1}, j = k − K + 1, K − 1 samples on the logged input; the
    # first K − 1 samples have no data behind them and are the free run from x0
    free = np.asarray(simulate(params, u, dt=dt, x0=x0, method="ode", plant=plant,
                               coulomb_smoothing=coulomb_smoothing).x)
    predicted = free @ measure.T
    if steps >= samples:
        return predicted
    starts = np.arange(1, samples - steps)  # j = 1 … N − K: predicts k = j + K − 1
    check_work(float(starts.size) * (steps + 1) * plant.n_states, argument="horizon",
               what=f"a {steps + 1}-step prediction of the nonlinear model over {samples} "
               "samples", limit=max_samples)
    # the windows carry the voltage as it reaches the motor (delay and bias applied once)
    applied = np.asarray(applied, float)
    windows = applied[starts[:, None] + np.arange(steps + 1)]  # (J, K); the last not applied
    ahead = np.asarray(simulate(params.replace(u0=0.0, delay=0), windows, dt=dt,
                                x0=states[starts], method="ode", plant=plant,
                                coulomb_smoothing=coulomb_smoothing).x)
    predicted[starts + steps] = ahead[:, steps] @ measure.T
    return predicted
