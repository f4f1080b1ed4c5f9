"""How well a model's output matches a record: FIT %, RMSE and a residual whiteness test.

``fit_percent`` and ``rmse`` are jnp functions (jit- and grad-compatible, batched over leading
axes, time on the last axis); ``whiteness`` is a numpy/scipy test on one residual record.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.special
from jax import Array
from jax.typing import ArrayLike


def fit_percent(measured: ArrayLike, predicted: ArrayLike) -> Array:
    """FIT % = 100 (1 − ‖y − ŷ‖ / ‖y − mean(y)‖) over the last (time) axis, as MATLAB ``compare``.

    100 is a perfect fit, 0 is no better than the record's mean, and it is negative for a
    prediction worse than the mean. Shape: the broadcast leading axes of the two records.
    """
    y = jnp.asarray(measured)
    error = jnp.linalg.norm(y - predicted, axis=-1)
    spread = jnp.linalg.norm(y - jnp.mean(y, axis=-1, keepdims=True), axis=-1)
    return 100.0 * (1.0 - error / spread)


def rmse(measured: ArrayLike, predicted: ArrayLike) -> Array:
    """Root-mean-square error over the last (time) axis, in the records' unit."""
    return jnp.sqrt(jnp.mean((jnp.asarray(measured) - predicted) ** 2, axis=-1))


class WhitenessTest(NamedTuple):
    """Result of :func:`whiteness` for a residual record of N samples.

    ``autocorrelation`` (lags+1,) is the normalised autocorrelation at lags 0…lags
    (lag 0 is 1); ``bound`` is the ±z/√N band a white sequence stays within at the test's
    level; ``statistic`` is the Ljung–Box Q over lags 1…lags, χ²(lags) for white noise, with
    its ``p_value``; ``white`` is ``p_value ≥ alpha``.
    """

    autocorrelation: np.ndarray
    bound: float
    fraction_outside: float
    statistic: float
    p_value: float
    white: bool


def whiteness(residual: ArrayLike, *, lags: int = 25, alpha: float = 0.01) -> WhitenessTest:
    """Ljung–Box test that a residual record (N,) is white, with its autocorrelation band.

    A model that has captured the dynamics leaves residuals with no autocorrelation; the
    default level 1 % follows MATLAB ``resid``'s 99 % band. Needs N > lags + 1.
    """
    e = np.asarray(residual, dtype=float)
    if e.ndim != 1:
        raise ValueError(f"residual must be one record of shape (N,), got shape {e.shape}")
    n = e.size
    _check_whiteness(n, lags, alpha)
    if not np.all(np.isfinite(e)):
        raise ValueError("residual contains NaN or inf")
    e = e - e.mean()
    return _ljung_box(np.array([float(e[: n - k] @ e[k:]) for k in range(lags + 1)]), n,
                     alpha=alpha)


def _check_whiteness(samples: int, lags: int, alpha: float) -> None:
    """Raise ValueError unless :func:`whiteness` can test ``samples`` with ``lags``, ``alpha``."""
    if not 1 <= lags < samples - 1:
        raise ValueError(f"lags must be between 1 and N - 2 = {samples - 2}, got {lags}")
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")


def _ljung_box(products: np.ndarray, samples: int, *, alpha: float = 0.01) -> WhitenessTest:
    """:func:`whiteness` from the lag products Σ_i e_i e_{i+k}, k = 0…lags (lags+1,), of a
    centred residual e of ``samples`` samples (for a residual formed piece by piece)."""
    energy, lags, n = float(products[0]), len(products) - 1, samples
    if energy == 0.0:
        raise ValueError("residual is constant: whiteness is undefined")
    r = np.asarray(products, dtype=float) / energy
    q = n * (n + 2) * float(np.sum(r[1:] ** 2 / (n - np.arange(1, lags + 1))))
    p = float(scipy.special.chdtrc(lags, q))  # chi2(lags).sf(q)
    bound = float(scipy.special.ndtri(1 - alpha / 2)) / math.sqrt(n)
    return WhitenessTest(
        autocorrelation=r, bound=bound, fraction_outside=float(np.mean(np.abs(r[1:]) > bound)),
        statistic=q, p_value=p, white=p >= alpha,
    )
