"""Long-run covariance of a fit's score: white (today's sandwich) or HAC for residuals that
are coloured, with the effective sample size of a residual channel.

A least-squares fit solves Σ_t g_t = 0 with the per-sample score g_t = Σ_c J_ctᵀ r_ct (the
Jacobian rows of sample t, one per measured channel c, times the residuals). Its covariance
is the sandwich A⁻¹ Ω A⁻¹ with A = JᵀJ and Ω the long-run variance of Σ_t g_t. White
residuals give Ω = Σ_t g_t g_tᵀ's expectation, σ² JᵀJ per channel; residuals correlated in
time (coloured measurement noise, a model that misses some dynamics) need the
autocovariances of g_t too: :func:`hac_meat` is the Newey–West (Bartlett kernel) estimate
with an Andrews (1991) AR(1) plug-in bandwidth, after Andrews and Monahan's (1992) VAR(1)
prewhitening, which is what keeps it honest at autocorrelations near 1.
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

MAX_PREWHITEN_EIGENVALUE = 0.99
"""The cap on the singular values of the VAR(1) prewhitening matrix (Andrews and Monahan
used 0.97, which understates the variance of ρ = 0.98 noise 2.3 times): above it the
recolouring (I − Φ)⁻¹ would amplify the estimate's own error without bound."""


class LongRunVariance(NamedTuple):
    """Ω (p, p) of one record's score sum, the Bartlett bandwidth used (lags, ≥ 1; the
    weights are 1 − j/bandwidth for lags j < bandwidth) and the prewhitening matrix Φ
    (p, p), or None where none was applied."""

    omega: np.ndarray
    bandwidth: float
    prewhitening: np.ndarray | None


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


def hac_meat(scores: np.ndarray, *, prewhiten: bool = True,
             bandwidth_columns: slice | None = None) -> LongRunVariance:
    """Long-run variance Ω (p, p) of Σ_t g_t for one record's per-sample scores (T, p).

    With ``prewhiten`` (Andrews–Monahan), a VAR(1) g_t = Φ g_{t−1} + v_t is fitted by least
    squares (its eigenvalues capped at :data:`MAX_PREWHITEN_EIGENVALUE` in modulus), the
    Bartlett estimate is taken of v and recoloured: Ω = (I − Φ)⁻¹ Ω_v (I − Φ)⁻ᵀ. The
    bandwidth is :func:`andrews_bandwidth` of the scores themselves, columns
    ``bandwidth_columns`` (default all; a fit passes its parameters', leaving out
    initial-state columns whose scores live only at the record's start). That is longer
    than Andrews–Monahan's choice, the plug-in of the prewhitened v, which misses the
    staircase correlation of encoder quantisation (83–85 % coverage of the 95 % intervals
    against 90–95 % so, in experiments/interval_coverage.py)."""
    g = np.asarray(scores, dtype=float)
    t, p = g.shape
    columns = slice(None) if bandwidth_columns is None else bandwidth_columns
    phi = None
    v = g
    if prewhiten and t > 4 * p + 2:
        x, y = g[:-1], g[1:]
        gram = x.T @ x
        active = np.diag(gram) > 0
        phi = np.zeros((p, p))
        if active.any():
            sub = np.ix_(active, active)
            phi[sub] = np.linalg.lstsq(x[:, active], y[:, active], rcond=None)[0].T
        u, s, vt = np.linalg.svd(phi)
        if s.size and s[0] > MAX_PREWHITEN_EIGENVALUE:
            phi = (u * np.minimum(s, MAX_PREWHITEN_EIGENVALUE)) @ vt
        v = y - x @ phi.T
    bandwidth = andrews_bandwidth(g[:, columns])
    omega_v = bartlett(v, bandwidth)
    if phi is None:
        return LongRunVariance(omega_v, bandwidth, None)
    recolour = np.linalg.inv(np.eye(p) - phi)
    omega = recolour @ omega_v @ recolour.T
    return LongRunVariance(0.5 * (omega + omega.T), bandwidth, phi)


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
