"""Moving-block bootstrap intervals for a fit (``fit(ci="bootstrap")``).

A residual bootstrap: each resample adds to the fitted model's free-run outputs ŷ the
record's residuals e = y − ŷ cut into blocks of L consecutive samples, drawn with
replacement (all measured channels with the same blocks, so their correlation in time and
with each other is kept), and refits from the estimate. The refits are batched: every
resample of a chunk takes the same few Gauss–Newton steps in one compiled, vmapped call of
the fit's residual Jacobian. The block length is the Andrews AR(1) plug-in bandwidth of the
residuals (:func:`sysid.covariance.andrews_bandwidth`), at least 1 and at most N/4.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .covariance import andrews_bandwidth
from .fit_problem import _linearize

BOOTSTRAP_SAMPLES = 200
"""Resamples of ``fit(ci="bootstrap")`` unless ``bootstrap_samples`` says otherwise."""

BOOTSTRAP_STEPS = 4
"""Gauss–Newton steps of each warm-started refit (quadratic convergence from the estimate:
the fourth step moves the parameters by far less than their spread)."""

_CHUNK = 25
"""Resamples per vmapped Jacobian call (bounds the memory: chunk × residuals × unknowns)."""


@functools.partial(jax.jit, static_argnames="problem")
def _batched_linearize(z, init, units, data, ys, weight, problem):
    """The Jacobians (B, R, P), residuals (B, R) and statuses (B,) at z (B, P), record k's
    measured channels replaced by ys[k] (B, m, count, length)."""
    def one(z_b, y_b):
        records = tuple((u, y, scale, state_scale, rest, dt) for (u, _, scale, state_scale,
                                                                   rest, dt), y
                        in zip(data, y_b, strict=True))
        jac, (r, ok) = _linearize(z_b, init, units, records, weight, problem)
        return jac, r, ok

    return jax.vmap(one)(z, ys)


def block_length(residuals: np.ndarray) -> int:
    """L for residuals (m, N): the bandwidth of all channels, within [1, N/4]."""
    n = residuals.shape[1]
    return int(min(max(math.ceil(andrews_bandwidth(residuals.T)), 1), max(n // 4, 1)))


def block_indices(n: int, length: int, rng: np.random.Generator) -> np.ndarray:
    """N sample indices: ⌈N/L⌉ blocks of L consecutive samples, uniform starts, cut to N."""
    count = -(-n // length)
    starts = rng.integers(0, n - length + 1, count)
    return (starts[:, None] + np.arange(length)).ravel()[:n]


def _segmented(y: np.ndarray, count: int, length: int, samples: int) -> np.ndarray:
    """y (m, N) laid out as the fit's segments (m, count, length), as ``_segment`` does."""
    index = np.minimum(np.arange(count)[:, None] * length + np.arange(length), samples - 1)
    return y[:, index]


def bootstrap_draws(objective, z, fitted: list[np.ndarray], measured: list[np.ndarray], *,
                    samples: int, seed: int) -> tuple[np.ndarray, list[int]]:
    """The refitted unknowns (S, P) of ``samples`` resamples (those whose refit failed to
    simulate are dropped) and each record's block length. ``fitted`` and ``measured`` are
    per record the model's and the log's measured channels (m, N). Each step is clipped to
    the bounds of the parameter coordinates, as the fit's are."""
    rng = np.random.default_rng(seed)
    problem = objective.problem
    residuals = [y - f for y, f in zip(measured, fitted, strict=True)]
    lengths = [block_length(e) for e in residuals]
    z = np.asarray(z, dtype=float)
    n_free = len(objective.z_lower)
    draws = []
    for first in range(0, samples, _CHUNK):
        size = min(_CHUNK, samples - first)
        ys = []
        for f, e, length, (count, seg_length, n) in zip(fitted, residuals, lengths,
                                                        problem.shapes, strict=True):
            chunk = np.stack([f + e[:, block_indices(n, length, rng)] for _ in range(size)])
            ys.append(jnp.asarray(np.stack([_segmented(y, count, seg_length, n)
                                            for y in chunk])))
        zb = np.tile(z, (size, 1))
        ok = np.ones(size, bool)
        for _ in range(BOOTSTRAP_STEPS):
            jac, r, status = _batched_linearize(jnp.asarray(zb), objective.init,
                                                objective.units, objective.data, tuple(ys),
                                                objective.weight, problem)
            jac, r = np.asarray(jac), np.asarray(r)
            ok &= np.asarray(status) & np.all(np.isfinite(r), axis=1)
            hessian = np.einsum("bri,brj->bij", jac, jac)
            hessian += 1e-10 * np.einsum("bii->bi", hessian)[:, :, None] * np.eye(z.size)
            gradient = np.einsum("bri,br->bi", jac, r)
            step = -np.einsum("bij,bj->bi", np.linalg.pinv(hessian), gradient)
            zb = zb + step
            zb[:, :n_free] = np.clip(zb[:, :n_free], objective.z_lower, objective.z_upper)
        draws.append(zb[ok])
    return np.concatenate(draws), lengths


def apply_bootstrap(result, draws: np.ndarray, coordinates, lengths: list[int]):
    """``result`` with the intervals, std and parameter covariance of the bootstrap
    ``draws`` (S, P): the 2.5 and 97.5 % percentiles of each free parameter that has an
    interval (identified, not at a bound), its standard deviation, and the covariance of the
    draws in the fit's log (or, for signed ones, z) units."""
    free = result.free
    n_free = len(free)
    values = np.empty((draws.shape[0], n_free))
    log_units = np.empty_like(values)
    for i, c in enumerate(coordinates):
        values[:, i] = np.exp(draws[:, i]) if c.log else c.unit * draws[:, i]
        log_units[:, i] = draws[:, i] if (c.log or c.signed) else np.log(
            np.clip(values[:, i], 1e-300, None))
    std, ci95 = dict(result.std), dict(result.ci95)
    kept = [i for i, name in enumerate(free) if result.std.get(name) is not None]
    for i in kept:
        name = free[i]
        std[name] = float(np.std(values[:, i], ddof=1))
        low, high = np.percentile(values[:, i], [2.5, 97.5])
        ci95[name] = (float(low), float(high))
    covariance = np.array(result.covariance, copy=True)
    if kept and draws.shape[0] > 1:
        block = np.atleast_2d(np.cov(log_units[:, kept].T))
        covariance[np.ix_(kept, kept)] = block
        for i in kept:  # the states' cross terms are not resampled
            others = [j for j in range(covariance.shape[0]) if j not in kept]
            covariance[i, others] = covariance[others, i] = 0.0
    spread = np.sqrt(np.clip(np.diag(covariance), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = covariance / np.outer(spread, spread)
    return result._replace(std=std, ci95=ci95, covariance=covariance,
                           correlation=correlation, ci_method="bootstrap",
                           bootstrap_block_length=list(lengths),
                           bootstrap_samples=int(draws.shape[0]))
