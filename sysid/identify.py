"""Grey-box fitting of the physical parameters, with uncertainty: output error, or the
prediction error of a Kalman predictor for records taken in closed loop.

:func:`fit` estimates the free parameters (kept positive by a log reparameterisation, or on
a linear scale with a lower bound 0 for Beq, Bl and Tc, and inside optional bounds by
projection) and each record's initial state,
from one or several records sharing the parameters. It minimises the per-channel normalised
output error of θ and α: Levenberg–Marquardt on the exact Jacobian (forward-mode autodiff
through the simulator), stopping on convergence, after a short optax Adam warm start for
the nonlinear model. With ``criterion="pem"`` it minimises instead the one-step prediction
errors of the predictor in innovations form (the extended one, with a constant gain, for
the nonlinear model), its gain estimated with the parameters.

Long or drifting records can be cut into segments (multiple shooting): each segment starts
from its own estimated state, simulated as one batch, and a weighted continuity residual ties
each segment's end to the next one's start. A large weight gives the single-shooting optimum
with a better-conditioned path to it; a small one lets unmodelled drift restart at each
segment instead of spoiling the whole record.

The residuals are built in :mod:`sysid.fit_problem`; the covariance, intervals and
identifiability of the result in :mod:`sysid.fit_result`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .bootstrap import BOOTSTRAP_SAMPLES, apply_bootstrap, bootstrap_draws
from .errors import ArgumentError, ParamsError
from .errors import FitError as FitError
from .fit_checks import CRITERIA as CRITERIA
from .fit_checks import MAX_STARTS as MAX_STARTS
from .fit_checks import SUSPECT_FIT_PERCENT, check_fit, suspect_reasons
from .fit_problem import (
    _coordinates,
    _Objective,
    _Problem,
    _records,
    _segment,
    predictor_gain,
)
from .fit_result import FitResult as FitResult
from .fit_result import Identifiability as Identifiability
from .fit_result import _summarise
from .folds import fold_check
from .limits import MAX_STATE_SAMPLES
from .model import COULOMB_SMOOTHING
from .params import Params, as_params
from .plants import Plant, get_plant
from .progress import Progress
from .starts import DEFAULT_STARTS, screen_starts
from .zoh import discretize

DEFAULT_FREE = ("Ks", "Jl", "Km", "Kt")
"""Free by default. With Jh, Beq, Kg, Rm and the efficiencies fixed, voltage → (θ, α) data
determine Ks/Jh, Ks (1/Jh + 1/Jl), bV/Jh ∝ Kt and Beff/Jh = (Beq + bV Km Kg)/Jh: these four
are then separately identifiable (MODEL.md §7)."""

MODE_SEARCH_SCALES: tuple[float, ...] = tuple(float(v) for v in np.geomspace(0.6, 1.6, 21))
"""Frequency factors :func:`fit` tries for each higher link mode: ×0.6 … ×1.6 in steps of
5 %, so that one lies within 2.5 % of the truth. Measured on an 8 s log of a mode with
ζ ≈ 0.006: a full fit converges from within ±6 % of the frequency, and the loss after
:data:`MODE_SEARCH_ITERATIONS` iterations falls toward the truth only within that span (it
is flat, the mode lost, beyond)."""

MODE_SEARCH_ITERATIONS = 8
"""LM iterations of each short fit of the mode search."""



def fit(
    experiments: Any,
    init: Params,
    *,
    free: Sequence[str] = DEFAULT_FREE,
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
    ties: Mapping[str, str] | None = None,
    method: str = "zoh",
    estimate_x0: bool = True,
    segment_duration: float | None = None,
    continuity_weight: float = 100.0,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    warm_start_steps: int | None = None,
    learning_rate: float = 0.01,
    max_iterations: int = 100,
    tolerance: float = 1e-10,
    identifiability_tolerance: float = 1e-5,
    min_fit_percent: float = SUSPECT_FIT_PERCENT,
    max_samples: float = MAX_STATE_SAMPLES,
    plant: str | Plant | None = None,
    mode_search: Sequence[float] | None = MODE_SEARCH_SCALES,
    progress: Callable[[Progress], None] | None = None,
    ci: str = "auto",
    folds: int | None = None,
    bootstrap_samples: int = BOOTSTRAP_SAMPLES,
    seed: int = 0,
    criterion: str = "oe",
    starts: int = DEFAULT_STARTS,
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
      to ``(lower, upper)`` in SI units (None for no bound). ``ties`` maps a parameter to
      the free one it must equal (``{"Kt": "Km"}``: one unknown for both; the tied one is
      not free and follows it, also in the result).
    - ``warm_start_steps`` Adam steps (rate ``learning_rate``) precede Levenberg–Marquardt.
      None (default): :data:`ODE_WARM_START_STEPS` for ``method="ode"``, where friction
      makes the loss rough (on the second rig's unit 7 log a Coulomb fit ends at loss 225
      without, 216 after 10 steps, 197 after 20 or 30); for ``"zoh"`` LM alone, and again
      after that many Adam steps only where LM does not converge or a channel's FIT ends
      below ``min_fit_percent``, keeping the lower loss (from 120 random starts ×0.2–×5 of the
      truth, LM alone reaches the optimum from 111, Adam first from 112, this from 113).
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
      and goes on from the lowest loss. The search runs on the exact ZOH of the linear
      model with the nonlinear-only parameters (Tc) held, whatever ``method`` the final fit
      uses, and the Adam warm start is skipped (the search's short fits are one). None or
      () turns it off; a plant without higher modes (flexjoint) never searches.
    - ``progress`` is called with a :class:`~sysid.progress.Progress` (task ``"fit"``)
      every Adam step and LM iteration (stage ``"mode search"`` for the search's
      candidates, with ``detail`` naming the parameter and factor).
    - ``min_fit_percent`` sets when the result's ``verdict`` is ``"suspect"`` (see
      :class:`FitResult`); ``max_samples`` bounds the Jacobian (residuals × unknowns).

    - ``ci`` chooses the covariance behind ``std`` and ``ci95``: ``"white"`` (residuals
      white within each record and channel), ``"hac"`` (heteroscedasticity- and
      autocorrelation-consistent: Newey–West on the per-sample scores, Andrews' bandwidth,
      after whitening each residual channel by its own AR model; :mod:`sysid.covariance`)
      or ``"auto"`` (default: HAC when the whiteness test of some record's channel
      rejects, else white). The result says which it used and each channel's effective
      sample size. ``"bootstrap"``:
      percentile intervals of ``bootstrap_samples`` moving-block resamples of the residuals,
      refitted from the estimate in batches (:mod:`sysid.bootstrap`; ``seed`` seeds the
      blocks).
    - ``folds`` (K ≥ 2) refits the free parameters on K contiguous blocks of the record
      (each record alone when there are several), warm-started from the estimate, and tests
      whether the folds agree within their own intervals (:func:`sysid.folds.fold_check`);
      ``result.folds`` holds each fold's estimates and held-out FIT and the model-error
      flag.

    - ``criterion``: ``"oe"`` (default) minimises the output (simulation) error, unbiased
      when the input is independent of the disturbances (open loop). ``"pem"`` minimises
      the one-step prediction errors of the predictor in innovations form, x̂_{k+1} = Ad x̂_k
      + Bd u_k + L (y_k − C x̂_k), on the exact ZOH of the linear model (``method="zoh"``),
      or with ``method="ode"`` the constant-gain extended predictor x̂_{k+1} = F(x̂_k, u_k)
      + L (y_k − C x̂_k), F one sample of the nonlinear model (no segments; one sample time
      for all records), estimating the innovations gain L (n × m, shared by the records)
      with the parameters: consistent also for records taken in closed loop, where the
      voltage reacts to the disturbances. L starts from the stationary Kalman predictor of
      the starting model's linearisation and every step keeps the poles of Ad − L C (at
      rest) inside the unit circle; ``result.predictor_gain`` holds it.

    - ``starts`` (default :data:`~sysid.starts.DEFAULT_STARTS`): before its own descent the
      fit screens that many starts at once with :func:`sysid.fit_batch` on the longest
      record (:mod:`sysid.starts`: the given one, one from the data's mode frequency,
      seeded ones within ×1/2 … ×2, ``seed`` seeding them), goes on from the best (the
      given start unless another's loss is more than 1 % lower), and turns the verdict
      suspect when starts reach optima apart beyond their intervals with losses within
      1 %; ``result.start_spread`` holds them. 1 turns it off; ties, segments and
      ``criterion="pem"`` are not screened (the spread says so).

    Before any work, :func:`~sysid.fit_checks.check_fit` makes every check (free
    parameters, method, ties, bounds, the options, and :func:`check_records`: records too
    short for the unknowns); a
    field freed while 0 starts from its :data:`~sysid.params.FREE_STARTS` value
    (``result.schema_starts``).

    Stops when the relative decrease of the loss and the step are below ``tolerance``.
    Raises :class:`FitError` if the start cannot be simulated or the fit diverges.
    """
    as_params(init, "init")
    plant = get_plant(plant)
    records = _records(experiments)
    setup = check_fit(records, init, free=free, bounds=bounds, ties=ties, method=method,
                      plant=plant, estimate_x0=estimate_x0, segment_duration=segment_duration,
                      continuity_weight=continuity_weight, max_samples=max_samples, ci=ci,
                      folds=folds, bootstrap_samples=bootstrap_samples, criterion=criterion,
                      starts=starts)
    free, init, ties = tuple(free), setup.start, setup.ties
    origin = init
    groups = [group for group in plant.higher_mode_parameters if group[0] in free]
    if mode_search and groups:
        init = _search_mode_frequencies(
            records, init, free, groups, tuple(mode_search), plant=plant, bounds=bounds,
            estimate_x0=estimate_x0, segment_duration=segment_duration,
            continuity_weight=continuity_weight, coulomb_smoothing=coulomb_smoothing,
            max_iterations=max_iterations, tolerance=tolerance, progress=progress, ties=ties)
        warm_start_steps = 0  # the search's LM fits are the warm start
    spread = None
    if starts > 1:
        spread, init = screen_starts(
            records, init, free, count=starts, seed=seed, plant=plant, method=method,
            bounds=bounds, ties=ties, segment_duration=segment_duration,
            criterion=criterion, estimate_x0=estimate_x0, coulomb_smoothing=coulomb_smoothing,
            max_iterations=max_iterations, tolerance=tolerance, max_samples=max_samples)
    coordinates = _coordinates(free, init, bounds)
    segs = [_segment(r, segment_duration, plant, init) for r in records]
    gain0 = None
    if criterion == "pem":
        if len({seg.dt for seg in segs}) > 1:
            raise ArgumentError("criterion='pem': the records must share one sample time "
                                "(the predictor gain is the same for all)", argument="data")
        gain0 = _starting_predictor_gain(init, segs, plant)
    objective, z = _objective(init, segs, coordinates, free=free, plant=plant, method=method,
                              estimate_x0=estimate_x0, continuity_weight=continuity_weight,
                              coulomb_smoothing=coulomb_smoothing, ties=ties,
                              criterion=criterion, gain0=gain0)
    current, r = objective.cost(z)
    if r is None:
        raise FitError("the starting parameters cannot be simulated (non-finite states)")
    # the linear fit starts with LM alone and retries after the warm start only where LM
    # stalls or ends on a poor fit (a far start's local minimum); the nonlinear one always
    # warms up
    retry_warm = warm_start_steps is None and method != "ode"
    if warm_start_steps is None:
        warm_start_steps = ODE_WARM_START_STEPS if method == "ode" else 0

    def descend(steps):
        point, loss, residuals = z, current, r
        if steps > 0:
            point, loss, residuals = _warm_start(objective, point, loss, steps=steps,
                                                 learning_rate=learning_rate,
                                                 progress=progress)
        point, loss, residuals, iterations, converged = _levenberg_marquardt(
            objective, point, loss, residuals, n_free=len(free),
            max_iterations=max_iterations, tolerance=tolerance, progress=progress)
        if not math.isfinite(loss):
            raise FitError("the fit diverged (non-finite loss)")
        return point, loss, residuals, iterations, converged

    def summarise(point, loss, residuals, iterations, converged):
        try:
            summary = _summarise(
                point, residuals, loss, np.asarray(objective.linearize(point)[0]),
                objective.unpack, segs=segs, free=free, coordinates=coordinates,
                method=method, plant=plant, coulomb_smoothing=coulomb_smoothing,
                iterations=iterations, converged=converged,
                identifiability_tolerance=identifiability_tolerance, ci=ci,
                criterion=criterion)
            if criterion == "pem":
                gain = np.asarray(predictor_gain(jnp.asarray(point), objective.problem))
                summary = summary._replace(predictor_gain=gain)
            return summary
        except ParamsError as err:  # e.g. an exp() that overflowed to inf
            raise FitError(f"the fit ended outside the physical laws: {err}") from None

    descent = descend(warm_start_steps)
    result = summarise(*descent)
    if retry_warm and (not result.converged or any(
            not value >= min_fit_percent for fits in result.criterion_fit_percent
            for value in fits.values())):
        try:
            retried = descend(ODE_WARM_START_STEPS)
        except FitError:  # the retry diverged: the first descent stands
            retried = None
        if retried is not None and retried[1] < descent[1]:
            descent, result = retried, summarise(*retried)
    z = descent[0]
    if ci == "bootstrap":
        rows = [plant.output_names.index(name) for name in plant.measured]
        fitted = [np.asarray(plant.outputs(result.params, x))[:, rows].T
                  for x in result.states]
        draws, lengths = bootstrap_draws(objective, z, fitted,
                                         [np.asarray(seg.y_full) for seg in segs],
                                         samples=bootstrap_samples, seed=seed)
        if draws.shape[0] < 2:
            raise FitError("the bootstrap refits all failed to simulate")
        result = apply_bootstrap(result, draws, coordinates, lengths)
    reasons = suspect_reasons(result, origin, records, min_fit_percent=min_fit_percent,
                              plant=plant)
    if spread is not None:
        reasons = (*reasons, *spread.reasons())
    result = result._replace(verdict="suspect" if reasons else "ok", suspect_reasons=reasons,
                             start_spread=spread, schema_starts=dict(setup.schema_starts))
    if folds is None:
        return result

    def refit(piece, start):
        return fit(piece, start, free=free, bounds=bounds, ties=dict(ties), method=method,
                   estimate_x0=estimate_x0, segment_duration=segment_duration,
                   continuity_weight=continuity_weight, coulomb_smoothing=coulomb_smoothing,
                   warm_start_steps=0, max_iterations=max_iterations, tolerance=tolerance,
                   identifiability_tolerance=identifiability_tolerance,
                   min_fit_percent=min_fit_percent, max_samples=max_samples, plant=plant,
                   mode_search=None, ci=ci, starts=1)

    def score(pieces, params):
        from .scoring import compare  # scoring fits the initial states with fit

        return compare(pieces, params, method=method, plant=plant,
                       coulomb_smoothing=coulomb_smoothing)

    return result._replace(folds=fold_check(records, result, folds=folds, refit=refit,
                                            compare=score))


def _objective(init, segs, coordinates, *, free, plant, method, estimate_x0,
               continuity_weight, coulomb_smoothing, ties=(), criterion="oe",
               gain0=None) -> tuple[_Objective, jnp.ndarray]:
    """The compiled residuals of the fit and its starting unknowns z: the free parameters'
    coordinates, then per record the states that start its segments (the first one only
    when ``estimate_x0``), then for ``criterion="pem"`` the predictor gain ``gain0`` (n, m)
    row by row."""
    size = plant.n_states
    first_fixed = not estimate_x0
    layout, offset = [], len(free)
    for seg in segs:
        count = seg.u.shape[0] - (1 if first_fixed else 0)
        layout.append((offset, count))
        offset += size * count
    problem = _Problem(
        free=free, log=tuple(c.log for c in coordinates), layout=tuple(layout),
        shapes=tuple((seg.u.shape[0], seg.y.shape[2], seg.samples) for seg in segs),
        first_fixed=first_fixed, method=method, coulomb_smoothing=float(coulomb_smoothing),
        plant=plant, ties=tuple(ties), criterion=criterion)
    put = jax.device_put  # no compiled conversion per host array
    objective = _Objective(
        init=init, units=put(np.array([c.unit for c in coordinates], dtype=float)),
        data=tuple((seg.u, seg.y, seg.scale, seg.state_scale, put(np.asarray(seg.rest)),
                    put(np.float64(seg.dt))) for seg in segs),
        weight=put(np.float64(continuity_weight)), problem=problem,
        z_lower=np.array([c.lower for c in coordinates]),
        z_upper=np.array([c.upper for c in coordinates]))
    z0 = [np.array([c.of(float(getattr(init, name)))
                    for c, name in zip(coordinates, free, strict=True)])]
    for seg in segs:
        z0.append((seg.starts[1:] if first_fixed else seg.starts).ravel())
    if criterion == "pem":
        z0.append(np.asarray(gain0, dtype=float).ravel())
    return objective, put(np.concatenate(z0))


def _starting_predictor_gain(init: Params, segs, plant: Plant) -> np.ndarray:
    """A stable starting innovations gain L (n, m): the stationary Kalman predictor of the
    starting model for a white input disturbance of 0.1 V (Q = 0.01 Bd Bdᵀ, the structure
    of a hub torque) and channel noise of 0.1 % of each channel's spread."""
    import scipy.linalg

    seg = segs[0]
    ad, bd = (np.asarray(m, dtype=float) for m in discretize(init, seg.dt, plant=plant))
    rows = [plant.output_names.index(name) for name in plant.measured]
    c = np.asarray(plant.output_matrix(init), dtype=float)[rows]
    q = 0.01 * np.outer(bd, bd) + 1e-14 * np.eye(bd.size)
    r = np.diag((1e-3 * np.asarray(seg.scale, dtype=float)[:, 0]) ** 2)
    p = scipy.linalg.solve_discrete_are(ad.T, c.T, q, r)
    return ad @ p @ c.T @ np.linalg.inv(c @ p @ c.T + r)


ODE_WARM_START_STEPS = 30
"""Adam steps before LM in a nonlinear (``method="ode"``) fit by default."""


def _warm_start(objective: _Objective, z, current: float, *, steps: int,
                learning_rate: float, progress):
    """Adam on z (gradient Jᵀr) for ``steps`` steps, keeping the best point seen:
    (z, loss, residuals) there.

    The steps are queued without waiting for each one's loss (JAX dispatches
    asynchronously); the losses are read once at the end, and the steps after the first
    that failed to simulate are discarded."""
    import optax  # imported when first needed, as for the commands that do not fit

    trial = jax.device_put(np.asarray(z, dtype=float))
    state = optax.adam(learning_rate).init(trial)
    rate = jax.device_put(np.float64(learning_rate))
    lower, upper = jax.device_put(objective.z_lower), jax.device_put(objective.z_upper)
    trials, values, oks = [], [], []
    for _ in range(steps):
        jac, (r_trial, ok) = objective.linearize(trial)
        next_trial, state, value = _adam_step(rate, jac, r_trial, state, trial, lower, upper)
        trials.append(trial)
        values.append(value)
        oks.append(ok)
        trial = next_trial
    best_z, best = z, current
    if steps:
        values = np.asarray(jnp.stack(values))
        usable = np.asarray(jnp.stack(oks)) & np.isfinite(values)
        for step_index in range(steps):
            if not usable[step_index]:
                break
            if values[step_index] < best:
                best_z, best = trials[step_index], float(values[step_index])
            if progress is not None:
                progress(Progress("fit", "adam", step_index + 1, float(values[step_index])))
    current, r = objective.cost(best_z)
    return np.asarray(best_z), current, r


@jax.jit
def _adam_step(learning_rate, jac, r, state, z, lower, upper):
    """One optax Adam update of z from the gradient Jᵀr, the parameter coordinates clipped
    into their bounds (the first ``lower.size`` entries), and ½‖r‖² at z: one compiled call
    per step instead of the update's dozen small array operations."""
    import optax

    updates, state = optax.adam(learning_rate).update(jac.T @ r, state)
    moved = z + updates
    n_free = lower.shape[0]
    moved = moved.at[:n_free].set(jnp.clip(moved[:n_free], lower, upper))
    return moved, state, 0.5 * (r @ r)


CHI2_GAIN = 0.01
"""LM stops once an iteration lowers χ² (the loss over the residual variance) by less than
this: a hundredth of what moving the estimate by one standard error costs."""


def _levenberg_marquardt(objective: _Objective, z, current: float, r, *, n_free: int,
                         max_iterations: int, tolerance: float, progress, held=()):
    """Levenberg–Marquardt on the exact Jacobian from z until the relative decrease of the
    loss or the step is below ``tolerance``, or χ² falls by less than
    :data:`CHI2_GAIN`: (z, loss, residuals, iterations,
    converged). The parameter coordinates at the indices ``held`` do not move (their
    Jacobian columns are dropped), so one compiled objective serves fits of subsets."""
    active = np.setdiff1d(np.arange(np.size(z)), np.asarray(held, dtype=int))
    z = np.asarray(z, dtype=float)  # on the host: each trial is one transfer, not a dozen ops
    damping = 1e-3
    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007
        jac = np.asarray(objective.linearize(z)[0])[:, active]
        rn = np.asarray(r)
        gradient = jac.T @ rn
        hessian = jac.T @ jac
        diag = np.diag(hessian).copy()
        diag[diag <= 0] = 1.0
        while True:
            try:
                step = np.zeros(np.size(z))
                step[active] = np.linalg.solve(hessian + damping * np.diag(diag), -gradient)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            # A trust region of one log unit (a factor e) per iteration on the parameters:
            # a weakly seen parameter must not leap onto a plateau such as Tc → 0.
            largest = float(np.max(np.abs(step[:n_free]), initial=0.0))
            if largest > 1.0:
                step = step / largest
            trial = objective.project(z + step)
            step = trial - z
            value, r_trial = objective.cost(trial)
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
        # The decrease in χ² units, 2 Δloss / s² with s² = ‖r‖²/(m − unknowns): moving the
        # estimate by one standard error (the fit's own covariance) changes χ² by 1, so an
        # iteration that gains less than CHI2_GAIN of that changes no reported number. On
        # real data with model error the loss otherwise creeps down a flat valley for a
        # hundred iterations.
        spread = 2 * current / max(rn.size - step.size, 1)
        gain = 2 * decrease * current / max(spread, 1e-300)
        if (decrease < tolerance or np.max(np.abs(step)) < math.sqrt(tolerance)
                or 0 < gain < CHI2_GAIN):
            converged = True
            break
    return z, current, r, iterations, converged


def _search_mode_frequencies(records, init: Params, free: tuple[str, ...], groups,
                             scales: tuple[float, ...], *, plant: Plant, bounds,
                             estimate_x0: bool, segment_duration, continuity_weight: float,
                             coulomb_smoothing: float, max_iterations: int, tolerance: float,
                             progress, ties=()) -> Params:
    """A start for the full fit: first the parameters outside the higher modes' ``groups``
    (the higher modes held at their start), then, mode by mode, that mode's stiffness
    (``group[0]``) scaled by ``scale²`` for every scale with all ``free`` parameters
    briefly fitted; each mode keeps the lowest-loss short fit.

    All of it runs on the exact ZOH of the linear model with the nonlinear-only parameters
    held, whatever the final method: the search only has to find each mode's basin, and a
    nonlinear fit per trial would cost minutes. The short fits share one compiled objective
    over the searched parameters; the first one holds the mode columns."""
    names = tuple(n for n in free if n not in plant.nonlinear_parameters)
    bounds = {k: v for k, v in (bounds or {}).items() if k in names}
    mode_names = {name for group in groups for name in group}
    held_first = [i for i, name in enumerate(names) if name in mode_names]

    def short_fit(start: Params, iterations: int, held=()) -> tuple[float, Params]:
        coordinates = _coordinates(names, start, bounds)
        segs = [_segment(r, segment_duration, plant, start) for r in records]
        objective, z = _objective(start, segs, coordinates, free=names, plant=plant,
                                  method="zoh", estimate_x0=estimate_x0,
                                  continuity_weight=continuity_weight,
                                  coulomb_smoothing=coulomb_smoothing, ties=ties)
        current, r = objective.cost(z)
        if r is None:
            return math.inf, start
        z, current, _, _, _ = _levenberg_marquardt(
            objective, z, current, r, n_free=len(names), max_iterations=iterations,
            tolerance=tolerance, progress=None, held=held)
        if not math.isfinite(current):
            return math.inf, start
        try:
            fitted = objective.unpack(z)[0]
            # plain floats, like the start, so every short fit hits one compiled objective
            params = start.replace(**{n: float(getattr(fitted, n))
                                      for n in (*names, *(f for f, _ in ties))})
            plant.check_params(params, source="mode search")
        except ParamsError:
            return math.inf, start
        return current, params

    best = init
    if len(held_first) < len(names):
        loss, params = short_fit(init, max_iterations, held_first)
        if math.isfinite(loss):
            best = params
    for group in groups:
        name = group[0]
        low, high = bounds.get(name, (None, None))
        trials = []
        for i, scale in enumerate(scales):
            value = float(getattr(best, name)) * float(scale) ** 2
            if (low is not None and value <= low) or (high is not None and value >= high):
                continue
            loss, params = short_fit(best.replace(**{name: value}), MODE_SEARCH_ITERATIONS)
            if not math.isfinite(loss):
                continue
            if progress is not None:
                progress(Progress("fit", "mode search", i + 1, loss,
                                  {"parameter": name, "scale": float(scale)}))
            trials.append((loss, i, params))
        if trials:
            best = min(trials, key=lambda trial: (trial[0], trial[1]))[2]
    return best
