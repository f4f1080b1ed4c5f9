"""K-step-ahead predictions of a linear model with an innovations gain, as MATLAB's
``compare(data, model, K)`` makes them: what :func:`sysid.compare` scores with ``horizon``.

The one-step predictor of a prediction-error fit (``fit(criterion="pem")``) is
x̂_{k+1|k} = Ad x̂_{k|k−1} + Bd u_eff,k + L (y_k − C x̂_{k|k−1}). The K-step prediction of
y_k uses the data up to k − K: from x̂_{k−K+1|k−K} the model runs K − 1 samples on the input
alone. Written against the free run s_k from the same x̂_0 (s_{k+1} = Ad s_k + Bd u_eff,k),
that is ŷ_{k|k−K} = C (s_k + Ad^{K−1} d_{k−K+1}) with d_j = x̂_{j|j−1} − s_j (d_j = 0 for
j ≤ 0): one pass of the predictor and one of the free run give every k at once. K = 1 is the
one-step prediction (its errors are the innovations), K = ∞ the simulation.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import ArgumentError
from .params import Params
from .plants import Plant, get_plant
from .simulate import effective_input
from .zoh import discretize, zoh_states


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


def predict(params: Params, u: ArrayLike, y: ArrayLike, *, dt: float,
            predictor_gain: ArrayLike, horizon: float, x0: ArrayLike,
            plant: str | Plant | None = None) -> np.ndarray:
    """The measured channels predicted ``horizon`` K samples ahead, (N, m) [rad].

    ``u`` (N,) [V] is the logged command (the parameters' delay and bias are applied), ``y``
    (m, N) the measured channels of ``plant`` in its ``measured`` order, ``x0`` (n,) the
    predictor's and the free run's initial state, ``predictor_gain`` L (n, m), ``dt`` [s].
    Row k is ŷ_{k|k−K}; K = 1 gives the one-step predictions, ``math.inf`` the simulation.
    Float64 needs ``jax_enable_x64``."""
    plant = get_plant(plant)
    horizon = check_horizon(horizon)
    gain = check_predictor_gain(predictor_gain, plant)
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
    gain = jnp.asarray(gain, dtype)
    closed = ad - gain @ measure
    channels = len(rows)
    # superposition: the predictor is driven by u through Bd and by each y_c through L[:, c]
    drives = jnp.concatenate([applied[None], y])  # (1 + m, N)
    columns = jnp.concatenate([bd[None], gain.T])  # (1 + m, n)
    starts = jnp.concatenate([x0[None], jnp.zeros((channels, x0.shape[0]), dtype)])
    predicted = jnp.sum(zoh_states(jnp.broadcast_to(closed, (channels + 1,) + closed.shape),
                                   columns, drives, starts), axis=0)  # (N, n): x̂_{k|k−1}
    steps = int(min(horizon, free.shape[0] + 1)) - 1  # K − 1 samples on the input alone
    correction = predicted - free  # d_k
    if steps:
        shifted = jnp.concatenate([jnp.zeros((steps, x0.shape[0]), dtype),
                                   correction[:correction.shape[0] - steps]])
        correction = shifted @ jnp.linalg.matrix_power(ad, steps).T
    return np.asarray((free + correction) @ measure.T)
