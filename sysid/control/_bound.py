r"""The physical limit of a move: :func:`time_bound`, the shortest tip settling time any
input within ±vmax can reach on the sampled plant, by linear programming (HiGHS).

For a hub step r, a settling index K is feasible when some command sequence c_0 … c_{M−1}
(held by a zero-order hold, then a constant c_hold from t_M on, all within ±vmax) keeps, on
every plant of the set at once (the *common-input* bound),

- the tip y_k ≤ (1 + max_overshoot) r at every sample,
- |α_k| ≤ max_alpha at every sample, and
- |y_k − r| ≤ band·r for every k ≥ K,

over a horizon of M + d + tail samples (d the input delay). A plant whose tip drifts under a
constant input (the hub's integrator) is at rest only with zero effective input, so there
c_hold is fixed to cancel the bias −u0. The plant is the exact ZOH
discretisation of the linear model (:func:`~sysid.zoh.discretize`) from rest, with the
command delayed by ``params.delay`` samples and biased by ``params.u0`` as
:func:`~sysid.simulate.effective_input` describes. Every y_k is an affine function of the
commands, so each test is one LP; the bound is the least feasible K, found by bisection.

Each LP is solved by constraint generation: a subset of the rows first, then the rows the
solution violates added until none is; the answer is the full LP's (a subset that is
infeasible proves the whole infeasible). The bisection's LPs share one warm-started HiGHS
model of the LP's dual (:mod:`sysid.control._lp`), whose basis has one row per command.
The returned input is replayed on a horizon four times longer than the LP's to check that
the tip stays in the band past the LP's end (``TimeBound.checked_to_s``); where it does not,
the tail doubles (up to 8 s) and the search runs again. The input horizon M doubles too
while the bound lies past 80 % of it.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ArgumentError
from ..limits import MAX_STATE_SAMPLES, check_work
from ..params import Params
from ..plants import Plant, get_plant
from ._loop import _discretize_flat, _flatten_params, _is_real, _tip_and_deflection_rows
from ._lp import FEASIBILITY_TOLERANCE, FeasibilityLp

_REPLAY_FACTOR = 4
"""The replay that checks the band past the LP's horizon is this many times longer."""

_MAX_TAIL_S = 8.0
"""The LP's tail doubles, while the replay sees the tip leave the band, up to this [s]."""


class TimeBound(NamedTuple):
    """The outcome of :func:`time_bound`.

    - ``settling_s``: the bound T [s], the least k·dt from which the tip can stay in the
      band (``inf`` when no input within the longest input horizon tried reaches it);
    - ``u`` (M,): a command sequence [V] that reaches it, one per sample from t = 0,
      followed by ``u_hold`` [V] held from t = M·dt on;
    - ``plants``: how many plants shared the input; ``checked_to_s``: the time [s] up to
      which replaying ``u`` kept every plant's tip in the band (the LP's horizon times
      :data:`_REPLAY_FACTOR`); ``input_horizon_s`` = M·dt and ``horizon_s``, the LP's horizon;
    - ``solves``: LPs solved; ``seconds``: wall time;
    - the problem: ``step`` [rad], ``dt`` [s], ``vmax`` [V], ``band``, ``max_overshoot``
      (fractions of the step), ``max_alpha`` [rad] (``inf`` for none), ``plant`` (its spec).
    """

    settling_s: float
    u: np.ndarray
    u_hold: float
    plants: int
    checked_to_s: float
    input_horizon_s: float
    horizon_s: float
    solves: int
    seconds: float
    step: float
    dt: float
    vmax: float
    band: float
    max_overshoot: float
    max_alpha: float
    plant: str = "flexjoint"

    def to_dict(self) -> dict:
        """The bound as JSON-ready data (what ``sysid bound --json`` writes); angles in
        degrees, fractions in %, ``null`` for an unreachable bound or an absent limit."""
        def finite(value):
            return float(value) if math.isfinite(value) else None

        return {
            "settling_s": finite(self.settling_s), "plants": self.plants,
            "plant": self.plant, "step_deg": math.degrees(self.step), "dt": self.dt,
            "vmax": self.vmax, "band_pct": 100 * self.band,
            "max_overshoot_pct": 100 * self.max_overshoot,
            "max_alpha_deg": finite(math.degrees(self.max_alpha)),
            "u": [float(v) for v in self.u], "u_hold": float(self.u_hold),
            "input_horizon_s": self.input_horizon_s, "horizon_s": self.horizon_s,
            "checked_to_s": finite(self.checked_to_s), "solves": self.solves,
            "seconds": self.seconds,
        }

    def ratio(self, settling_s: float) -> float:
        """``settling_s`` as a multiple of the bound (``nan`` when either is not finite)."""
        if not (math.isfinite(settling_s) and math.isfinite(self.settling_s)):
            return math.nan
        return float(settling_s) / self.settling_s


class _Rows(NamedTuple):
    """The LP's rows, normalised to O(1): ``coefficients`` (R, M + 1) on the commands
    divided by vmax (the last column is c_hold), ``limits`` (R,), ``sample`` (R,) the sample
    index k of each row and ``band`` (R,) whether it is a band row (active from K on)."""

    coefficients: np.ndarray
    limits: np.ndarray
    sample: np.ndarray
    band: np.ndarray


def lp_entries(plants: int, *, dt: float, max_input_horizon: float, tail: float, delay: int,
               alpha: bool) -> float:
    """The entries of the largest LP matrix :func:`time_bound` may build (a float, so an
    absurd request is a number, not an allocation)."""
    inputs = math.ceil(max_input_horizon / dt)
    return float(plants) * (4 if alpha else 2) * (inputs + delay + math.ceil(tail / dt)) \
        * (inputs + 1)


def _impulse_responses(ad: np.ndarray, bd: np.ndarray, rows: np.ndarray, length: int
                       ) -> np.ndarray:
    """g (P, R, length) with g[p, i, m] = rows[p, i] · Ad_p^m · Bd_p: the response of
    output row i at sample k to a unit input held on sample k − 1 − m."""
    plants, n = bd.shape
    g = np.empty((plants, rows.shape[1], length))
    state = bd.copy()
    for m in range(length):
        g[:, :, m] = np.einsum("prn,pn->pr", rows, state)
        state = np.einsum("pij,pj->pi", ad, state)
    return g


def _response_matrix(g: np.ndarray, bias: np.ndarray, inputs: int, delay: int, horizon: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The outputs at samples k = 1 … horizon as an affine map of the commands: ``a``
    (P, R, horizon, inputs + 1) (the last column c_hold, held from sample ``inputs`` on) and
    ``b`` (P, R, horizon), the response to the bias alone. A command on sample j reaches
    the plant on sample j + delay; before sample ``delay`` the plant sees the bias alone."""
    plants, outputs, _ = g.shape
    step_response = np.concatenate([np.zeros((plants, outputs, 1)), np.cumsum(g, -1)], -1)
    k = np.arange(1, horizon + 1)[:, None]
    lag = k - 1 - np.arange(inputs)[None, :] - delay  # (horizon, inputs)
    a = np.where(lag >= 0, g[..., np.clip(lag, 0, None)], 0.0)
    held = np.clip(k[:, 0] - inputs - delay, 0, None)  # samples of c_hold seen by sample k
    a = np.concatenate([a, step_response[..., held][..., None]], -1)
    return a, bias[:, None, None] * step_response[..., k[:, 0]]


def _rows(a: np.ndarray, b: np.ndarray, *, vmax: float, band: float, overshoot: float,
          max_alpha: float, has_alpha: bool) -> _Rows:
    """The normalised rows of the LP from the tip (output 0) and deflection (output 1) maps
    of :func:`_response_matrix` of a positive unit step (the caller flips a negative one)."""
    horizon = a.shape[2]
    samples = np.arange(1, horizon + 1)
    tip, tip_bias = a[:, 0] * vmax, b[:, 0]
    blocks = [(tip, 1 + overshoot - tip_bias, False)]
    blocks.append((-tip, -(1 - band) + tip_bias, True))
    if overshoot > band:  # past the settling time the band is the tighter upper limit
        blocks.append((tip, 1 + band - tip_bias, True))
    if has_alpha:
        alpha, alpha_bias = a[:, 1] * vmax / max_alpha, b[:, 1] / max_alpha
        blocks += [(alpha, 1 - alpha_bias, False), (-alpha, 1 + alpha_bias, False)]
    coefficients = np.concatenate([c.reshape(-1, c.shape[-1]) for c, _, _ in blocks])
    limits = np.concatenate([np.ravel(lim) for _, lim, _ in blocks])
    count = [c.shape[0] * horizon for c, _, _ in blocks]
    sample = np.concatenate([np.tile(samples, c.shape[0]) for c, _, _ in blocks])
    is_band = np.concatenate([np.full(m, flag) for m, (_, _, flag) in zip(count, blocks,
                                                                         strict=True)])
    return _Rows(coefficients, limits, sample, is_band)


def _held_command(ad: np.ndarray, bd: np.ndarray, tip_rows: np.ndarray, bias: np.ndarray,
                  vmax: float) -> float | None:
    """The normalised held command c_hold the plants force, or None when it is free.

    A plant whose tip drifts under a constant input (an eigenvalue of Ad at 1 that the
    input reaches, the hub's integrator) only comes to rest when its effective input is 0,
    so the held command must cancel its bias: c_hold = −u0/vmax. Plants that need
    different values cannot share one input (:class:`~sysid.ArgumentError`)."""
    needed = []
    for a, b, row, u0 in zip(ad, bd, tip_rows, bias, strict=True):
        values, vectors = np.linalg.eig(a)
        unit = np.abs(values - 1) < 1e-9
        if not unit.any():
            continue
        left = np.linalg.inv(vectors)[unit]
        drift = row @ (vectors[:, unit] @ (left @ b))  # tip per sample per volt held
        if abs(drift) > 1e-12 * max(np.abs(row @ b), 1e-300):
            needed.append(-u0 / vmax)
    if not needed:
        return None
    if np.ptp(needed) > 1e-12 or abs(needed[0]) > 1:
        raise ArgumentError("time_bound: the plants' tips come to rest only with zero "
                            "effective input, and their biases u0 ask for different (or "
                            "out-of-range) held commands; no common input can hold them all",
                            argument="params")
    return float(needed[0])


def _check_bound_arguments(*, step, dt, vmax, band, max_overshoot, max_alpha, input_horizon,
                           max_input_horizon, tail) -> None:
    checks = (("step", step, lambda v: v != 0, "a non-zero number of radians"),
              ("dt", dt, lambda v: v > 0, "a positive number of seconds"),
              ("vmax", vmax, lambda v: v > 0, "a positive number of volts"),
              ("band", band, lambda v: 0 < v < 1, "a fraction in (0, 1)"),
              ("max_overshoot", max_overshoot, lambda v: v >= 0, "a fraction >= 0"),
              ("input_horizon", input_horizon, lambda v: v > 0, "a positive number of seconds"),
              ("max_input_horizon", max_input_horizon, lambda v: v >= input_horizon,
               "a number of seconds >= input_horizon"),
              ("tail", tail, lambda v: v > 0, "a positive number of seconds"))
    for name, value, ok, what in checks:
        if not (_is_real(value) and math.isfinite(value) and ok(value)):
            raise ArgumentError(f"time_bound: {name} must be {what}, got {value!r}",
                                argument=name)
    if max_alpha is not None and not (_is_real(max_alpha) and max_alpha > 0):
        raise ArgumentError(f"time_bound: max_alpha must be a positive number of radians or "
                            f"None, got {max_alpha!r}", argument="max_alpha")


def _replay(ad, bd, rows, bias, u, u_hold, delay, samples) -> np.ndarray:
    """The outputs (P, 2, samples) of replaying the commands ``u`` then ``u_hold`` [V]."""
    plants, n = bd.shape
    command = np.concatenate([u, np.full(max(samples - len(u), 0), u_hold)])[:samples]
    effective = np.concatenate([np.zeros(delay), command])[:samples][None, :] + bias[:, None]
    x = np.zeros((plants, n))
    out = np.empty((plants, rows.shape[1], samples))
    for k in range(samples):
        x = np.einsum("pij,pj->pi", ad, x) + bd * effective[:, k, None]
        out[:, :, k] = np.einsum("prn,pn->pr", rows, x)
    return out


def time_bound(
    params: Params,
    *,
    plant: str | Plant | None = None,
    step: float = math.radians(20.0),
    dt: float = 0.002,
    vmax: float = 10.0,
    band: float = 0.02,
    max_overshoot: float = 0.02,
    max_alpha: float | None = math.radians(3.0),
    input_horizon: float = 0.5,
    max_input_horizon: float = 2.0,
    tail: float = 1.0,
    max_samples: float = MAX_STATE_SAMPLES,
) -> TimeBound:
    """The shortest tip settling time any input can reach: the LP bound of the module doc.

    ``params``: one parameter set, or a batch (e.g. :func:`grid_samples` or draws from a
    fit's covariance) for the bound of one input shared by all of them (they must share the
    input delay). ``step`` [rad] the hub move; ``dt`` [s] the sample time; ``vmax`` [V];
    ``band`` and ``max_overshoot`` fractions of the step (2 % each by default);
    ``max_alpha`` [rad] the deflection limit, ``None`` for none. The command is free for
    ``input_horizon`` s and held after; the LP's horizon adds ``tail`` s past it, and the
    input horizon doubles (up to ``max_input_horizon`` s) while the bound is past 80 % of
    it or not reached. A problem whose LP matrix would exceed ``max_samples`` entries is
    refused before it is built (:class:`~sysid.WorkLimitError`).
    """
    start_time = time.perf_counter()
    _check_bound_arguments(step=step, dt=dt, vmax=vmax, band=band, max_overshoot=max_overshoot,
                           max_alpha=max_alpha, input_horizon=input_horizon,
                           max_input_horizon=max_input_horizon, tail=tail)
    plant = get_plant(plant)
    plant.check_params(params)
    flat, _ = _flatten_params(params, jnp.result_type(float))
    plants = int(jax.tree.leaves(flat)[0].shape[0])
    delay = int(params.delay)
    check_work(lp_entries(plants, dt=dt, max_input_horizon=max_input_horizon, tail=tail,
                          delay=delay, alpha=max_alpha is not None),
               what=f"a time bound over {plants} plant(s) with a {max_input_horizon:g} s input",
               argument="max_input_horizon, tail or dt", limit=max_samples,
               unit="LP matrix entries")
    ad, bd = (np.asarray(m, float) for m in _discretize_flat(flat, dt, plant))
    c = jnp.broadcast_to(jnp.asarray(plant.output_matrix(flat), float),
                         (plants,) + tuple(np.shape(plant.output_matrix(flat)))[-2:])
    tip, deflection = _tip_and_deflection_rows(plant.output_names, plant.hub_position, c)
    sign = math.copysign(1.0, step)
    output_rows = np.stack([np.asarray(tip), np.asarray(deflection)], 1) * sign / abs(step)
    has_alpha = max_alpha is not None and bool(np.any(output_rows[:, 1] != 0))
    bias = np.asarray(flat.u0, float) * np.ones(plants)
    alpha_scale = abs(step) / max_alpha if has_alpha else 1.0  # rows are in units of the step
    hold = _held_command(ad, bd, output_rows[:, 0], bias, vmax)
    limits = dict(vmax=vmax, band=band, overshoot=max_overshoot, max_alpha=1 / alpha_scale,
                  has_alpha=has_alpha)
    solves, inputs, tail_samples = 0, math.ceil(input_horizon / dt), math.ceil(tail / dt)
    while True:
        horizon = inputs + delay + tail_samples
        found, solution, used = _least_settling(ad, bd, output_rows, bias, inputs, delay,
                                                horizon, hold, limits)
        solves += used
        if found is not None:
            u, u_hold = solution[:-1] * vmax, float(solution[-1]) * vmax
            replay = _REPLAY_FACTOR * horizon
            out = _replay(ad, bd, output_rows, bias, u, u_hold, delay, replay)
            outside = np.abs(out[:, 0, found - 1:] - 1) > band + 10 * FEASIBILITY_TOLERANCE
            checked = replay if not outside.any() else found + int(np.argmax(outside.any(0)))
            if checked < replay and tail_samples * dt < _MAX_TAIL_S:
                tail_samples *= 2  # the tip leaves the band past the LP's horizon
                continue
        if (found is not None and found <= 0.8 * (inputs + delay)) or \
                2 * inputs * dt > max_input_horizon + 1e-12:
            break
        inputs *= 2
    settings = (float(step), float(dt), float(vmax), float(band), float(max_overshoot),
                math.inf if max_alpha is None else float(max_alpha), plant.spec)
    seconds = time.perf_counter() - start_time
    if found is None:
        return TimeBound(math.inf, np.zeros(0), 0.0, plants, math.nan, inputs * dt,
                         horizon * dt, solves, seconds, *settings)
    return TimeBound(found * dt, u, u_hold, plants, checked * dt, inputs * dt, horizon * dt,
                     solves, seconds, *settings)


def _least_settling(ad, bd, output_rows, bias, inputs: int, delay: int, horizon: int,
                    hold: float | None, limits: dict) -> tuple[int | None, np.ndarray | None,
                                                              int]:
    """The least feasible settling index K ≤ inputs + delay by bisection, the normalised
    commands reaching it and the LPs solved; (None, None, solves) when even K = inputs +
    delay is infeasible."""
    g = _impulse_responses(ad, bd, output_rows, horizon)
    a, b = _response_matrix(g, bias, inputs, delay, horizon)
    rows = _rows(a, b, **limits)
    coefficients, row_limits = rows.coefficients, rows.limits
    if hold is not None:  # a fixed held command moves into the limits
        row_limits = row_limits - coefficients[:, -1] * hold
        coefficients = coefficients[:, :-1]
    chosen = (rows.sample <= inputs + delay + 25) | (rows.sample % 8 == 0)
    lp = FeasibilityLp(coefficients, row_limits, chosen, rows.band, rows.sample)

    def commands(x):
        return x if hold is None else np.append(x, hold)

    high = inputs + delay
    solution = lp.solve(high)
    if solution is None:
        return None, None, lp.solves
    low = 0  # K = 0 would need the tip in the band at rest before the move
    while high - low > 1:
        middle = (low + high) // 2
        x = lp.solve(middle)
        if x is not None:
            high, solution = middle, x
        else:
            low = middle
    return high, commands(solution), lp.solves
