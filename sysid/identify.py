"""Output-error grey-box fitting of the physical parameters, with uncertainty.

:func:`fit` estimates the free parameters (kept positive by a log reparameterisation) and,
optionally, each record's initial state, from one or several records sharing the
parameters. It minimises the per-channel normalised output error of θ and α: a short optax
Adam warm start, then Levenberg–Marquardt on the exact Jacobian (forward-mode autodiff
through the simulator), stopping on convergence. The covariance is the Gauss–Newton
inverse Hessian with each record's and channel's own residual variance (a sandwich, since
the channels are normalised by their spread, not their noise), and the singular values of
the scaled Jacobian tell which parameter combinations the data cannot separate (MODEL.md §7).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .metrics import fit_percent
from .params import PARAM_NAMES, Params
from .simulate import simulate, simulate_with_status

DEFAULT_FREE = ("Ks", "Jl", "Km", "Kt")
"""Free by default. With Jh, Beq, Kg, Rm and the efficiencies fixed, voltage → (θ, α) data
determine Ks/Jh, Ks (1/Jh + 1/Jl), bV/Jh ∝ Kt and Beff/Jh = (Beq + bV Km Kg)/Jh: these four
are then separately identifiable (MODEL.md §7)."""

Z95 = 1.959963984540054


class FitError(RuntimeError):
    """The fit could not start or diverged; the message says where."""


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
    """What :func:`fit` found. ``std``, ``ci95`` are None for fixed parameters and for free
    ones the data cannot identify; ``ci95`` is the log-normal 95 % interval. ``states`` are
    the fitted model's (N, 4) states per record, from its estimated ``x0``."""

    params: Params
    free: tuple[str, ...]
    std: dict[str, float | None]
    ci95: dict[str, tuple[float, float] | None]
    covariance: np.ndarray
    correlation: np.ndarray
    x0: list[np.ndarray]
    states: list[np.ndarray]
    fit_percent: list[dict[str, float]]
    loss: float
    iterations: int
    converged: bool
    identifiability: Identifiability


def _records(experiments) -> list:
    if not isinstance(experiments, Sequence):
        experiments = [experiments]
    if not experiments:
        raise ValueError("fit needs at least one experiment")
    return list(experiments)


def fit(
    experiments: Any,
    init: Params,
    *,
    free: Sequence[str] = DEFAULT_FREE,
    method: str = "zoh",
    estimate_x0: bool = True,
    warm_start_steps: int = 100,
    learning_rate: float = 0.05,
    max_iterations: int = 100,
    tolerance: float = 1e-10,
    identifiability_tolerance: float = 1e-5,
) -> FitResult:
    """Fit the ``free`` parameters of ``init`` to one record or a list of records.

    Each record has ``u`` (N,) V, ``theta`` and ``alpha`` (N,) rad and ``dt`` s. Residuals
    are (θ̂ − θ)/s_θ and (α̂ − α)/s_α with s the record's standard deviation of that channel.
    ``estimate_x0`` (default) adds each record's initial state [θ, α, θ̇, α̇] to the
    unknowns; with ``False`` the record starts at rest at its first measured angles, whose
    noise then biases the fit. Stops when the
    relative decrease of the loss and the step are below ``tolerance``. Raises
    :class:`FitError` if the start cannot be simulated or the fit diverges.
    """
    records = _records(experiments)
    free = tuple(free)
    unknown = sorted(set(free) - set(PARAM_NAMES))
    if unknown:
        raise ValueError(f"free: unknown parameter {unknown[0]!r}")
    if not free:
        raise ValueError("free: at least one parameter must be free")
    start_values = [float(getattr(init, name)) for name in free]
    if any(v <= 0 for v in start_values):
        bad = free[[v <= 0 for v in start_values].index(True)]
        raise ValueError(f"free parameter {bad!r} must start positive (it is fitted in log)")

    data = [(jnp.asarray(r.u), jnp.stack([jnp.asarray(r.theta), jnp.asarray(r.alpha)]),
             float(r.dt)) for r in records]
    scales = [jnp.std(y, axis=1, keepdims=True) for _, y, _ in data]
    x0_start = [jnp.array([float(y[0, 0]), float(y[1, 0]), 0.0, 0.0]) for _, y, _ in data]
    n_free = len(free)

    def unpack(z):
        params = init.replace(**{name: jnp.exp(z[i]) for i, name in enumerate(free)})
        if estimate_x0:
            x0s = [z[n_free + 4 * k: n_free + 4 * k + 4] for k in range(len(data))]
        else:
            x0s = x0_start
        return params, x0s

    def residuals(z):
        """Normalised residuals (M,) and whether every simulation went well."""
        params, x0s = unpack(z)
        parts, ok = [], True
        for (u, y, dt), scale, x0 in zip(data, scales, x0s, strict=True):
            _, x, status = simulate_with_status(params, u, x0=x0.astype(u.dtype), dt=dt,
                                                method=method, autodiff="forward")
            parts.append(((x[:, :2].T - y) / scale).ravel())
            ok = ok & (status == 0)
        return jnp.concatenate(parts), ok

    residuals_jit = jax.jit(residuals)
    # Forward mode: p tangents through the simulator give the whole Jacobian at once.
    def residuals_with_aux(q):
        r, ok = residuals(q)
        return r, (r, ok)

    linearize_jit = jax.jit(jax.jacfwd(residuals_with_aux, has_aux=True))

    def cost(z):
        r, ok = residuals_jit(z)
        value = 0.5 * float(r @ r)
        if not (bool(ok) and math.isfinite(value)):
            return math.inf, None
        return value, r

    z = jnp.asarray(np.concatenate([np.log(start_values)]
                                   + ([np.concatenate(x0_start)] if estimate_x0 else [])))
    current, r = cost(z)
    if r is None:
        raise FitError("the starting parameters cannot be simulated (non-finite states)")

    # Warm start: Adam on the log parameters (gradient Jᵀr), keeping the best point seen.
    if warm_start_steps > 0:
        optimiser = optax.adam(learning_rate)
        state = optimiser.init(z)
        best_z, best = z, current
        trial = z
        for _ in range(warm_start_steps):
            jac, (r_trial, ok) = linearize_jit(trial)
            value = 0.5 * float(r_trial @ r_trial)
            if not (bool(ok) and math.isfinite(value)):
                break
            if value < best:
                best_z, best = trial, value
            updates, state = optimiser.update(jac.T @ r_trial, state)
            trial = optax.apply_updates(trial, updates)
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
            trial = z + step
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
        if decrease < tolerance or np.max(np.abs(step)) < math.sqrt(tolerance):
            converged = True
            break
    if not math.isfinite(current):
        raise FitError("the fit diverged (non-finite loss)")

    jac = np.asarray(linearize_jit(z)[0])
    m, p = jac.shape
    # Each (record, channel) block of residuals has its own noise level in normalised
    # units, so the covariance is the sandwich A⁺ (Σ_g σ_g² J_gᵀ J_g) A⁺ with A = JᵀJ.
    rn = np.asarray(r)
    bounds = np.cumsum([0] + [n for y in (y for _, y, _ in data) for n in (y.shape[1],) * 2])
    inflate = m / max(m - p, 1)
    meat = np.zeros((p, p))
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        block = jac[start:stop]
        meat += inflate * float(np.mean(rn[start:stop] ** 2)) * (block.T @ block)
    ident = _identifiability(jac[:, :n_free], free, identifiability_tolerance)
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    keep = s > identifiability_tolerance * s[0]
    inv = (vt[keep].T / s[keep] ** 2) @ vt[keep]
    covariance = inv @ meat @ inv
    std_log = np.sqrt(np.clip(np.diag(covariance), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = covariance / np.outer(std_log, std_log)
    params, x0s = unpack(z)
    unidentified = {name for combo in ident.unidentifiable for name, e in combo.items()
                    if abs(e) > 0.1}
    std: dict[str, float | None] = {}
    ci95: dict[str, tuple[float, float] | None] = {}
    for name in PARAM_NAMES:
        if name in free and name not in unidentified:
            i = free.index(name)
            value = float(getattr(params, name))
            std[name] = value * float(std_log[i])
            ci95[name] = (value * math.exp(-Z95 * std_log[i]), value * math.exp(Z95 * std_log[i]))
        else:
            std[name], ci95[name] = None, None
    fits, states = [], []
    for (u, y, dt), x0 in zip(data, x0s, strict=True):
        traj = simulate(params, u, dt=dt, x0=x0, method=method)
        states.append(np.asarray(traj.x))
        fits.append({"theta": float(fit_percent(y[0], traj.theta)),
                     "alpha": float(fit_percent(y[1], traj.alpha))})
    return FitResult(
        params=jax.tree.map(lambda v: float(v), params), free=free, std=std, ci95=ci95,
        covariance=covariance, correlation=correlation,
        x0=[np.asarray(x) for x in x0s], states=states, fit_percent=fits, loss=current,
        iterations=iterations, converged=converged, identifiability=ident,
    )


def _identifiability(jac: np.ndarray, free: tuple[str, ...], tolerance: float) -> Identifiability:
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
