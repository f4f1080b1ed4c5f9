"""Long-run covariance of a fit's score: white (today's sandwich) or HAC for residuals that
are coloured, with the effective sample size of a residual channel.

A least-squares fit solves Σ_t g_t = 0 with the per-sample score g_t = Σ_c J_ctᵀ r_ct (the
Jacobian rows of sample t, one per measured channel c, times the residuals). Its covariance
is the sandwich A⁻¹ Ω A⁻¹ with A = JᵀJ and Ω the long-run variance of Σ_t g_t. White
residuals give Ω = Σ_t g_t g_tᵀ's expectation, σ² JᵀJ per channel; residuals correlated in
time (coloured measurement noise, a model that misses some dynamics) need the
autocovariances of g_t too: :func:`hac_meat` is the Newey–West (Bartlett kernel) estimate
with an Andrews (1991) AR(1) plug-in bandwidth, of the scores :func:`whitened_scores` gives
after each residual channel is whitened by its own AR model. That prewhitening is what keeps
the estimate honest at autocorrelations near 1 and the same whatever the sampling rate.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

CI_METHODS = ("auto", "white", "hac", "bootstrap")
"""How :func:`sysid.fit` computes its intervals: ``"white"`` (residuals white within each
record and channel), ``"hac"`` (:func:`hac_meat`), ``"auto"`` (HAC where the whiteness
test rejects on any record or channel, else white) or ``"bootstrap"`` (moving blocks of
the residuals, batched warm refits: :mod:`sysid.bootstrap`)."""


class LongRunVariance(NamedTuple):
    """Ω (p, p) of one record's score sum and the Bartlett bandwidth used (lags, ≥ 1; the
    weights are 1 − j/bandwidth for lags j < bandwidth)."""

    omega: np.ndarray
    bandwidth: float


def _autocovariance(v: np.ndarray, lag: int) -> np.ndarray:
    """Γ_j = Σ_t v_t v_{t−j}ᵀ (not divided by T: Ω is of the sum)."""
    return v[lag:].T @ v[:v.shape[0] - lag]


def andrews_bandwidth(v: np.ndarray) -> float:
    """Andrews' (1991) AR(1) plug-in bandwidth of the Bartlett kernel for the series v (T, k):
    1.1447 (α̂ T)^⅓ with α̂ = Σ_a 4ρ_a²/((1−ρ_a)⁶(1+ρ_a)²) / Σ_a 1/(1−ρ_a)⁴ from an AR(1) fit
    ρ_a to each standardised component (components weighted alike, whatever their units).
    At least 1 and at most T − 1."""
    t = v.shape[0]
    num = den = 0.0
    for column in v.T:
        x, y = column[:-1], column[1:]
        energy = float(x @ x)
        if energy == 0.0:
            continue
        rho = min(max(float(x @ y) / energy, -0.99), 0.99)
        num += 4 * rho ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
        den += 1 / (1 - rho) ** 4
    if den == 0.0:
        return 1.0
    return float(min(max(1.1447 * (num / den * t) ** (1 / 3), 1.0), t - 1))


def bartlett(v: np.ndarray, bandwidth: float) -> np.ndarray:
    """Γ_0 + Σ_{1 ≤ j < bandwidth} (1 − j/bandwidth)(Γ_j + Γ_jᵀ) for the series v (T, k)."""
    omega = _autocovariance(v, 0)
    for lag in range(1, min(int(math.ceil(bandwidth)), v.shape[0])):
        weight = 1.0 - lag / bandwidth
        if weight <= 0:
            break
        gamma = _autocovariance(v, lag)
        omega = omega + weight * (gamma + gamma.T)
    return omega


def hac_meat(scores: np.ndarray, *, bandwidth_columns: slice | None = None
             ) -> LongRunVariance:
    """Long-run variance Ω (p, p) of Σ_t g_t for one record's per-sample scores (T, p): the
    Bartlett estimate at the :func:`andrews_bandwidth` of columns ``bandwidth_columns``
    (default all; a fit passes its parameters', leaving out initial-state columns whose
    scores live only at the record's start). A fit passes :func:`whitened_scores`, which
    leave the kernel little colour to estimate."""
    g = np.asarray(scores, dtype=float)
    columns = slice(None) if bandwidth_columns is None else bandwidth_columns
    bandwidth = andrews_bandwidth(g[:, columns])
    omega = bartlett(g, bandwidth)
    return LongRunVariance(0.5 * (omega + omega.T), bandwidth)


def effective_samples(residual: np.ndarray) -> float:
    """The number of independent samples a residual record (N,) is worth: N (1 − ρ)/(1 + ρ)
    with ρ its lag-1 autocorrelation (exact for AR(1) noise, the variance of a mean), within
    [1, N]. N for white residuals; about N/99 at ρ = 0.98."""
    e = np.asarray(residual, dtype=float)
    e = e - e.mean()
    energy = float(e @ e)
    n = e.size
    if n < 3 or energy == 0.0:
        return float(n)
    rho = float(e[1:] @ e[:-1]) / energy
    rho = min(max(rho, -0.999), 0.999)
    return float(min(max(n * (1 - rho) / (1 + rho), 1.0), n))


MAX_AR_ORDER = 10
"""The highest autoregression order :func:`ar_whitening` tries for a residual channel."""


def ar_whitening(residual: np.ndarray, max_order: int = MAX_AR_ORDER) -> np.ndarray:
    """The whitening filter a = [1, −a_1, …, −a_p] of an AR(p) model of ``residual`` (N,),
    so that a(L) r is close to white: Yule–Walker estimates (stable by construction) for each
    order up to ``max_order``, the order chosen by BIC. [1.0] for a constant or too short a
    series."""
    import scipy.linalg

    e = np.asarray(residual, dtype=float)
    e = e - e.mean()
    n = e.size
    top = int(min(max_order, max(n // 10, 0)))
    spectrum = np.fft.rfft(e, 2 * n)
    acov = np.fft.irfft(np.abs(spectrum) ** 2)[:top + 1] / n  # biased: keeps the model stable
    if top < 1 or acov[0] <= 0:
        return np.array([1.0])
    best, best_bic = np.array([1.0]), n * math.log(acov[0])
    for order in range(1, top + 1):
        coefficients = scipy.linalg.solve_toeplitz(acov[:order], acov[1:order + 1])
        innovation = acov[0] - coefficients @ acov[1:order + 1]
        if innovation <= 0:
            break
        bic = n * math.log(innovation) + order * math.log(n)
        if bic < best_bic:
            best, best_bic = np.concatenate([[1.0], -coefficients]), bic
    return best


def whitened_scores(jacobians: list[np.ndarray], residuals: list[np.ndarray]) -> np.ndarray:
    """One record's per-sample scores (N, p) after each channel's residual is whitened by its
    own AR model (:func:`ar_whitening`), with the same sum Σ_t g_t.

    ``jacobians[c]`` (N, p) and ``residuals[c]`` (N,) are channel c's rows. With the whitening
    filter a_c the residual is r = a_c(L)⁻¹ w exactly (zero initial conditions), so
    Σ_t J_tᵀ r_t = Σ_s J̃_sᵀ w_s, where J̃ = a_c(L)⁻ᵀ J is the Jacobian filtered backwards in
    time (a banded triangular solve). The colour of the residuals moves, exactly, from the
    kernel's window into J̃, and the innovations w left to the kernel are close to white.
    This is prewhitening in the manner of Andrews and Monahan (1992), done on the residual
    channels rather than on the score vector: an AR model per channel is estimated far more
    accurately than a VAR(1) of all p scores, which is what keeps a log's intervals the same
    when it is read at 1 ms or decimated to 2 ms."""
    import scipy.linalg

    total = None
    for jac, r in zip(jacobians, residuals, strict=True):
        r = np.asarray(r, dtype=float)
        jac = np.asarray(jac, dtype=float)
        a = ar_whitening(r)
        w = np.convolve(r, a)[:r.size]
        if a.size == 1:
            filtered = jac
        else:  # a(L)ᵀ is upper triangular with a_k on its k-th superdiagonal
            order = a.size - 1
            bands = np.zeros((order + 1, r.size))
            for k in range(order + 1):
                bands[order - k, k:] = a[k]
            filtered = scipy.linalg.solve_banded((0, order), bands, jac)
        part = filtered * w[:, None]
        total = part if total is None else total + part
    return total
