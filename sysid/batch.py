"""Many independent fits of one structure at once: Monte Carlo studies, random restarts, a
fleet of rigs.

:func:`fit_batch` fits B problems that share the plant, the free parameters, the method and
the record length — each its own record and its own start — with one Levenberg–Marquardt
loop whose every step is a single compiled, vmapped call for all B: the Jacobians and their
normal equations are formed where they are computed, and only (B, p, p) matrices travel.
Each problem keeps its own damping, acceptance and convergence, and gets its own white
sandwich covariance, as :func:`sysid.fit` with ``ci="white"`` would give it.

What the batch leaves to :func:`sysid.fit`: the Adam warm start, the mode search of the
multi-mode link, multiple shooting (``segment_duration``), several records per problem,
ties, HAC and bootstrap intervals, folds and the suspect-result checks. A problem of the
batch is fitted from exactly its start by Levenberg–Marquardt on the exact Jacobian.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ArgumentError
from .fit_checks import check_records
from .fit_problem import _coordinates, _linearize, _Problem, _residuals, _segment
from .fit_result import Z95
from .identify import CHI2_GAIN, DEFAULT_FREE, _objective
from .limits import MAX_STATE_SAMPLES, check_work
from .params import PARAM_NAMES, Params, as_params
from .plants import Plant, get_plant

MAX_DAMPING = 1e12
"""A problem whose Levenberg–Marquardt damping passes this without a better point is done."""


class BatchFitResult(NamedTuple):
    """The fits of :func:`fit_batch`, problem b in row b of every array.

    ``values`` (B, k) and ``std`` (B, k) are the free parameters' estimates and standard
    deviations (SI units, ``free`` order; NaN std where the parameter is at a bound or
    unidentified), ``ci95`` (B, k, 2) their 95 % intervals; ``x0`` (B, n) the estimated
    initial states; ``covariance`` (B, p, p) that of the fitted unknowns (log-parameter units,
    then the states); ``loss`` (B,) ½‖r‖² of the normalised residuals; ``fit_percent`` (B, m)
    each measured channel's FIT; ``iterations`` (B,) the Levenberg–Marquardt iterations
    each took; ``converged`` (B,) whether it met the tolerance (else it stopped at
    ``max_iterations``); ``ok`` (B,) whether its model could be simulated from its start."""

    free: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    ci95: np.ndarray
    x0: np.ndarray
    covariance: np.ndarray
    loss: np.ndarray
    fit_percent: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    ok: np.ndarray
    starts: tuple[Params, ...]
    plant: str
    channels: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def params(self, index: int) -> Params:
        """Problem ``index``'s start with its fitted free parameters."""
        return self.starts[index].replace(**{name: float(v) for name, v in
                                             zip(self.free, self.values[index], strict=True)})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one entry per problem."""
        def number(x):
            x = float(x)
            return x if math.isfinite(x) else None

        problems = []
        for b in range(len(self)):
            problems.append({
                "params": {n: number(v) for n, v in zip(self.free, self.values[b], strict=True)},
                "std": {n: number(v) for n, v in zip(self.free, self.std[b], strict=True)},
                "ci95": {n: [number(lo), number(hi)] if math.isfinite(lo) else None
                         for n, (lo, hi) in zip(self.free, self.ci95[b], strict=True)},
                "x0": [float(v) for v in self.x0[b]],
                "loss": number(self.loss[b]),
                "fit_percent": {c: number(v) for c, v in
                                zip(self.channels, self.fit_percent[b], strict=True)},
                "iterations": int(self.iterations[b]), "converged": bool(self.converged[b]),
                "ok": bool(self.ok[b])})
        return {"plant": self.plant, "free": list(self.free), "ci": "white",
                "problems": problems}


@functools.partial(jax.jit, static_argnames=("problem", "channels"))
def _normal_equations(z, init, units, data, weight, problem: _Problem, channels: int):
    """For each problem: JᵀJ (p, p), Jᵀr (p,), ½‖r‖², whether it simulated, and per channel
    c the mean square residual and J_cᵀJ_c (channels, p, p), from z (B, p)."""
    def one(z_b, init_b, units_b, data_b):
        jac, (r, ok) = _linearize(z_b, init_b, units_b, data_b, weight, problem)
        per_channel = jac.reshape(channels, -1, jac.shape[1])
        grams = jnp.einsum("cnp,cnq->cpq", per_channel, per_channel)
        square = jnp.mean(r.reshape(channels, -1) ** 2, axis=1)
        good = ok & jnp.all(jnp.isfinite(r))
        return grams.sum(0), jac.T @ r, 0.5 * (r @ r), good, square, grams

    return jax.vmap(one)(z, init, units, data)


@functools.partial(jax.jit, static_argnames="problem")
def _losses(z, init, units, data, weight, problem: _Problem):
    """½‖r‖² (B,) at z (B, p), +inf where a problem failed to simulate."""
    def one(z_b, init_b, units_b, data_b):
        r, ok = _residuals(z_b, init_b, units_b, data_b, weight, problem)
        value = 0.5 * (r @ r)
        return jnp.where(ok & jnp.isfinite(value), value, jnp.inf)

    return jax.vmap(one)(z, init, units, data)


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(x) for x in leaves]), *trees)


def fit_batch(
    experiments: Sequence[Any] | Any,
    init: Params | Sequence[Params],
    *,
    free: Sequence[str] = DEFAULT_FREE,
    plant: str | Plant = "flexjoint",
    method: str = "zoh",
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
    estimate_x0: bool = True,
    coulomb_smoothing: float | None = None,
    max_iterations: int = 100,
    tolerance: float = 1e-10,
    identifiability_tolerance: float = 1e-6,
    max_samples: float = MAX_STATE_SAMPLES,
) -> BatchFitResult:
    """Fit B independent problems of one structure at once.

    ``experiments`` is B records of one length and sample interval (one per problem) and
    ``init`` one start for all or B starts; a single record with B starts fits it B times
    (random restarts). ``free``, ``plant``, ``method``, ``bounds``, ``estimate_x0``,
    ``max_iterations`` and ``tolerance`` mean what they mean for :func:`sysid.fit`;
    ``max_samples`` bounds the B Jacobians together (entries). Raises
    :class:`~sysid.ArgumentError` for records of different shapes or too many entries.
    """
    from .model import COULOMB_SMOOTHING

    plant = get_plant(plant)
    records = [experiments] if hasattr(experiments, "u") else list(experiments)
    single = isinstance(init, Params | Mapping) or not isinstance(init, Sequence)
    starts = [as_params(init, "init")] if single else list(init)
    for k, start in enumerate(starts):
        as_params(start, f"init[{k}]")
    if not records or not starts:
        raise ArgumentError("fit_batch needs at least one record and one start",
                            argument="experiments")
    if len(records) == 1 and len(starts) > 1:
        records = records * len(starts)
    if len(starts) == 1:
        starts = starts * len(records)
    if len(starts) != len(records):
        raise ArgumentError(f"fit_batch: {len(records)} records but {len(starts)} starts",
                            argument="init")
    free = tuple(free)
    unknown = sorted(set(free) - set(PARAM_NAMES))
    if unknown:
        raise ArgumentError(f"free: unknown parameter {unknown[0]!r}", argument="free")
    n0, dt0 = int(np.asarray(records[0].u).shape[0]), float(records[0].dt)
    for b, record in enumerate(records):
        if int(np.asarray(record.u).shape[0]) != n0 or float(record.dt) != dt0:
            raise ArgumentError(
                f"fit_batch: record {b} has {np.asarray(record.u).shape[0]} samples at "
                f"{float(record.dt):g} s, record 0 {n0} at {dt0:g} s: the batch shares one "
                "shape", argument="experiments")
    for start in starts:
        plant.check_params(start, source="fit_batch: init")
    check_records(records[0], starts[0], free=free, estimate_x0=estimate_x0,
                  max_samples=math.inf, plant=plant)
    unknowns = len(free) + (plant.n_states if estimate_x0 else 0)
    check_work(float(len(records)) * len(plant.measured) * n0 * unknowns,
               what=f"{len(records)} Jacobians of {n0} samples × {unknowns} unknowns",
               argument="experiments", limit=max_samples, unit="entries")
    smoothing = COULOMB_SMOOTHING if coulomb_smoothing is None else coulomb_smoothing

    objectives, z0, coordinates = [], [], []
    for record, start in zip(records, starts, strict=True):
        coords = _coordinates(free, start, bounds)
        seg = _segment(record, None, plant, start)
        objective, z = _objective(start, [seg], coords, free=free, plant=plant, method=method,
                                  estimate_x0=estimate_x0, continuity_weight=1.0,
                                  coulomb_smoothing=smoothing)
        objectives.append(objective)
        z0.append(np.asarray(z))
        coordinates.append(coords)
    problem = objectives[0].problem
    args = (_stack([o.init for o in objectives]), _stack([o.units for o in objectives]),
            _stack([o.data for o in objectives]))
    weight = objectives[0].weight
    lower = np.stack([o.z_lower for o in objectives])
    upper = np.stack([o.z_upper for o in objectives])
    channels = len(plant.measured)
    z, n_free = np.stack(z0), len(free)

    def clip(values):
        values = values.copy()
        values[:, :n_free] = np.clip(values[:, :n_free], lower, upper)
        return values

    loss = np.asarray(_losses(jnp.asarray(z), *args, weight, problem))
    ok = np.isfinite(loss)
    active = ok.copy()
    damping = np.full(len(z), 1e-3)
    iterations = np.zeros(len(z), dtype=int)
    converged = np.zeros(len(z), dtype=bool)
    rows = channels * n0
    eye = np.eye(z.shape[1])
    for _ in range(max_iterations):
        if not active.any():
            break
        gram, gradient, _, _, _, _ = (np.asarray(a) for a in _normal_equations(
            jnp.asarray(z), *args, weight, problem, channels))
        diag = np.einsum("bii->bi", gram).copy()
        diag[diag <= 0] = 1.0
        iterations[active] += 1
        pending = active.copy()
        while pending.any():  # the damping rises, at the same Jacobian, until a step helps
            system = gram + damping[:, None, None] * diag[:, :, None] * eye
            step = np.zeros_like(z)
            for b in np.flatnonzero(pending):
                try:
                    step[b] = np.linalg.solve(system[b], -gradient[b])
                except np.linalg.LinAlgError:
                    step[b] = np.nan
            largest = np.max(np.abs(step[:, :n_free]), axis=1, initial=0.0)
            step /= np.where(largest > 1.0, largest, 1.0)[:, None]  # one log unit at most
            trial = np.where(pending[:, None] & np.isfinite(step), clip(z + step), z)
            trial_loss = np.asarray(_losses(jnp.asarray(trial), *args, weight, problem))
            better = pending & (trial_loss < loss)
            decrease = np.where(better, (loss - trial_loss) / np.maximum(loss, 1e-300), 0.0)
            moved = np.max(np.abs(trial - z), axis=1)
            accepted = np.where(better, trial_loss, 0.0)  # a diverged trial's inf stays out
            spread = 2 * accepted / max(rows - z.shape[1], 1)
            gain = 2 * decrease * accepted / np.maximum(spread, 1e-300)
            done = better & ((decrease < tolerance) | (moved < math.sqrt(tolerance))
                             | ((gain > 0) & (gain < CHI2_GAIN)))
            z = np.where(better[:, None], trial, z)
            loss = np.where(better, trial_loss, loss)
            damping = np.where(better, np.maximum(damping / 3, 1e-12), damping)
            failed = pending & ~better
            damping = np.where(failed, damping * 4, damping)
            stalled = failed & (damping > MAX_DAMPING)
            converged |= done | stalled
            active &= ~(done | stalled)
            pending &= ~better & ~stalled
    return _summary(z, loss, ok, iterations, converged, args, weight, problem, channels,
                    coordinates, starts, free, plant, identifiability_tolerance, rows)


def _summary(z, loss, ok, iterations, converged, args, weight, problem, channels,
             coordinates, starts, free, plant, identifiability_tolerance, rows):
    gram, _, _, _, square, grams = (np.asarray(a) for a in _normal_equations(
        jnp.asarray(z), *args, weight, problem, channels))
    n_free, p = len(free), z.shape[1]
    values = np.empty((len(z), n_free))
    scale = np.ones((len(z), p))
    for b, coords in enumerate(coordinates):
        for i, c in enumerate(coords):
            values[b, i] = math.exp(z[b, i]) if c.log else c.unit * z[b, i]
            scale[b, i] = c.dz_dlog(values[b, i]) if values[b, i] > 0 else 1.0
    # The white sandwich of sysid.fit in log-parameter units: A⁺ (Σ_c σ_c² J_cᵀJ_c) A⁺.
    outer = scale[:, :, None] * scale[:, None, :]
    hessian = gram * outer
    meat = np.einsum("bc,bcpq->bpq", square, grams) * outer * rows / max(rows - p, 1)
    covariance = np.empty_like(hessian)
    for b in range(len(z)):
        u, s, vt = np.linalg.svd(hessian[b])
        # the tolerance is on the singular values of J, whose squares these are
        keep = s > identifiability_tolerance ** 2 * s[0] if s.size and s[0] > 0 else s > 0
        inverse = (vt[keep].T / s[keep]) @ u[:, keep].T
        covariance[b] = inverse @ meat[b] @ inverse.T
    spread = np.sqrt(np.clip(np.einsum("bii->bi", covariance)[:, :n_free], 0, None))
    std = np.full_like(values, np.nan)
    ci95 = np.full(values.shape + (2,), np.nan)
    for b, coords in enumerate(coordinates):
        for i, c in enumerate(coords):
            if not (c.lower < z[b, i] < c.upper):
                continue  # at a bound: no interval, as in sysid.fit
            if c.signed:
                std[b, i] = c.unit * spread[b, i]
                ci95[b, i] = values[b, i] + np.array([-1, 1]) * Z95 * std[b, i]
            elif c.log:
                std[b, i] = values[b, i] * spread[b, i]
                ci95[b, i] = values[b, i] * np.exp(np.array([-1, 1]) * Z95 * spread[b, i])
            else:
                std[b, i] = values[b, i] * spread[b, i]
                ci95[b, i] = values[b, i] * (1 + np.array([-1, 1]) * Z95 * spread[b, i])
    fit_percent = 100.0 * (1.0 - np.sqrt(square))  # residuals are normalised by each std
    size = plant.n_states
    return BatchFitResult(
        free=free, values=values, std=std, ci95=ci95, x0=z[:, n_free:n_free + size].copy(),
        covariance=covariance, loss=loss, fit_percent=fit_percent, iterations=iterations,
        converged=converged, ok=ok, starts=tuple(starts), plant=plant.spec,
        channels=tuple(plant.measured))
