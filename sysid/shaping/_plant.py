"""A shaper on the plant: the arm modes of a parameter set, parameter draws from a fit's
covariance, shaping a sampled command and judging it by the simulated arm motion."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..errors import ArgumentError
from ..errors import ShapingError as ShapingError
from ..limits import MAX_STATE_SAMPLES, check_work
from ..model import modes as _model_modes
from ..model import pair_damping
from ..params import PARAM_NAMES, Params
from ..plants import Plant, get_plant
from ..simulate import Trajectory, check_dt, simulate
from ._shapers import Shaper, _check_shaper, _is_traced
from ._vibration import _check_duration


def oscillatory_modes(params: Params, *, gravity: bool = True,
                      plant: str | Plant | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(ωn [rad/s], ζ) of every oscillatory pole pair of the plant's linear model, by rising
    frequency: each of shape (..., K), the parameter batch's shape then K pairs (1 for
    ``flexjoint``, N for ``flexlink:N``; default plant ``flexjoint``).

    From :func:`sysid.model.modes`: ωn = 2π·``pair_hz``, ζ = ``pair_damping`` (the complex
    pole pairs of :func:`~sysid.model.linear_model` about the rest state, ``gravity`` as
    there). These are the modes a multi-mode shaper (:func:`multimode`, :func:`design` with
    the arrays) is designed for. Raises ValueError where the model has no oscillatory pair,
    or where parameter sets of one batch have different numbers of them.
    """
    m = _model_modes(params, gravity=gravity, plant=plant)
    wn = 2 * np.pi * np.asarray(m.pair_hz, dtype=float)
    zeta = np.asarray(m.pair_damping, dtype=float)
    found = np.isfinite(wn) & np.isfinite(zeta)
    if not np.all(np.any(found, axis=-1)):
        raise ArgumentError("the linear model has no oscillatory pole pair for some parameter "
                            "sets (overdamped arm)", argument="params")
    count = int(np.max(np.sum(found, axis=-1)))
    if not np.all(found[..., :count]):
        raise ArgumentError("the parameter sets have different numbers of oscillatory pole "
                            "pairs (some modes overdamped)", argument="params")
    return wn[..., :count], zeta[..., :count]


def arm_mode(params: Params, *, gravity: bool = True,
             plant: str | Plant | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(ωn [rad/s], ζ) of the least-damped of :func:`oscillatory_modes`: the arm mode of
    ``flexjoint`` (its only pair), the shape of the parameter batch.

    The same pair as :func:`sysid.model.modes`' ``oscillatory_hz`` and ``damping_ratio``. A
    multi-mode plant (``flexlink:N``) has N such pairs; shape for all of them with
    :func:`oscillatory_modes`. Raises ValueError where the model has no oscillatory pair.
    """
    wn, zeta = oscillatory_modes(params, gravity=gravity, plant=plant)
    k = np.argmin(zeta, axis=-1)[..., None]
    return (np.take_along_axis(wn, k, -1)[..., 0], np.take_along_axis(zeta, k, -1)[..., 0])


def draw_params(params: Params, free: Sequence[str], covariance: ArrayLike, n: int, *,
                seed: int = 0) -> Params:
    """``n`` parameter sets drawn log-normally about ``params``: a batched :class:`Params`.

    log(pᵢ) ~ N(log(p̂ᵢ), Σ) for the ``free`` names, with Σ the leading len(free) block of
    ``covariance`` (log units, as :class:`sysid.identify.FitResult` reports it:
    ``draw_params(fit.params, fit.free, fit.covariance, 200)``); other fields stay scalar.
    """
    free = tuple(free)
    unknown = [f for f in free if f not in PARAM_NAMES]
    if unknown:
        raise ArgumentError(f"unknown parameter {unknown[0]!r} in free", argument="free")
    cov = np.asarray(covariance, dtype=float)
    k = len(free)
    if cov.ndim != 2 or cov.shape[0] < k or cov.shape[1] < k:
        raise ArgumentError(f"covariance must be at least {k}×{k} for free={free}, got {cov.shape}",
                            argument="covariance")
    if int(n) < 1:
        raise ArgumentError(f"n must be >= 1, got {n!r}", argument="n")
    check_work(int(n) * max(k, 1), what=f"{int(n)} draws of {k} parameters", argument="n",
               unit="values")
    block = 0.5 * (cov[:k, :k] + cov[:k, :k].T)
    w, v = np.linalg.eigh(block)
    if np.any(w < -1e-9 * max(1.0, float(np.max(np.abs(w))))):
        raise ArgumentError("covariance is not positive semi-definite", argument="covariance")
    root = v * np.sqrt(np.clip(w, 0, None))
    z = np.random.default_rng(seed).standard_normal((int(n), k)) @ root.T
    changes = {name: float(getattr(params, name)) * np.exp(z[:, i]) for i, name in
               enumerate(free)}
    return params.replace(**changes)


# --- applying a shaper ----------------------------------------------------------------------


def shape_command(shaper: Shaper, command: ArrayLike, *, dt: float,
                  length: int | None = None, max_samples: float = MAX_STATE_SAMPLES) -> Array:
    """The command (..., N) sampled at ``dt`` [s] convolved with the shaper's impulses.

    Sample k is t_k = k·dt. Before t = 0 the command is 0 (at rest); after its last sample it
    holds its last value (a step stays up, a pulse that has ended stays 0), so that with
    ΣA = 1 the shaped command ends at the command's final value. An impulse at tᵢ = (m + f)·dt,
    0 ≤ f < 1, is split linearly between samples m and m + 1 (weights 1 − f and f): exact for
    times on the grid (design with ``dt`` to get them), a first-order approximation of the
    delay otherwise. The result has ``length`` samples, by default N + ⌈duration/dt⌉ so that
    the whole shaped command is included (which needs concrete impulse times; pass
    ``length`` under ``jit``). Differentiable in the amplitudes, the times and the command.
    More than ``max_samples`` output samples (batch × length) are refused before anything is
    allocated (:class:`~sysid.WorkLimitError`).
    """
    shaper = _check_shaper(shaper)
    check_dt(dt)
    u = jnp.asarray(command)
    if u.ndim == 0 or u.shape[-1] == 0:
        raise ArgumentError("command must have a time axis: shape (..., N), N ≥ 1",
                            argument="command")
    if not jnp.issubdtype(u.dtype, jnp.floating):
        u = u.astype(jnp.result_type(float))
    a = jnp.asarray(shaper.amplitudes, u.dtype)
    t = jnp.asarray(shaper.times, u.dtype)
    n = u.shape[-1]
    if length is None:
        if _is_traced(shaper.times):
            raise ArgumentError("pass length= when the shaper's times are traced",
                                argument="length")
        times = np.asarray(shaper.times, dtype=float)
        if np.any(times < 0):
            raise ArgumentError("shaper times must be >= 0 to shape a command", argument="shaper")
        delay = float(np.max(times)) / dt
        check_work((n + delay) * (math.prod(u.shape[:-1]) + a.shape[0]),
                   what=f"a command shaped by impulses up to {float(np.max(times)):g} s at dt = "
                   f"{float(dt):g} s", argument="dt", limit=max_samples, unit="samples")
        length = n + int(math.ceil(delay - 1e-9))
    length = int(length)
    if length < 1:
        raise ArgumentError(f"length must be >= 1, got {length}", argument="length")
    check_work(length * (math.prod(u.shape[:-1]) + a.shape[0]),
               what=f"a shaped command of {length} samples", argument="length",
               limit=max_samples, unit="samples")
    pos = t / dt
    rounded = jnp.round(pos)
    pos = jnp.where(jnp.abs(pos - rounded) < 1e-9, rounded, pos)
    m = jnp.floor(jax.lax.stop_gradient(pos))
    f = pos - m
    k = jnp.arange(length)
    idx = k[None, :] - m.astype(int)[:, None]  # (n_impulses, length)

    def sample(j):
        vals = u[..., jnp.clip(j, 0, n - 1)]
        return jnp.where(j < 0, 0.0, vals)

    shaped = (a * (1 - f))[:, None] * sample(idx) + (a * f)[:, None] * sample(idx - 1)
    return jnp.sum(shaped, axis=-2)


class ArmVibration(NamedTuple):
    """Residual arm vibration of a command, shaped and unshaped, on the simulated plant.

    From ``window_start`` [s] on (the command's last change plus the shaper's duration and
    the plant's input delay, when both commands have ended), in the measured output
    (``alpha`` by default: the deflection as its gauge reads it):

    - ``shaped_amplitudes`` / ``unshaped_amplitudes`` (K,) [rad]: the amplitude of each
      oscillatory mode's oscillation in the output at ``window_start``,
      2·|wₖᵀ(x − x*ₖ)·(c vₖ)| for the pole pair λₖ (right/left eigenvectors vₖ, wₖ of the
      linear model, c the output's row of C, x*ₖ the forced rest of that mode under the held
      final voltage) applied to the simulated state: the oscillation that is left, without
      the non-oscillatory decay of the real poles; the modes are those of
      :func:`oscillatory_modes`, by rising frequency ``mode_hz`` (K,) [Hz];
    - ``*_amplitude`` [rad]: their sum over the modes (the one arm mode's amplitude for
      ``flexjoint``), a bound on the oscillation's envelope;
    - ``*_peak`` [rad]: max |y(t) − y(t_end)| over the window, the raw motion;
    - ``*_rms`` [rad]: the standard deviation of the output over the window.

    ``shaped``/``unshaped`` are the :class:`~sysid.simulate.Trajectory` records (equal
    lengths). For a linear plant and impulse times on the sample grid, mode k's
    ``reductions[k]`` = V(ωₖ, ζₖ)·e^{ζₖ ωₖ tₙ} exactly (V relative to an unshaped command at
    t = 0).
    """

    shaped_amplitude: float
    unshaped_amplitude: float
    shaped_peak: float
    unshaped_peak: float
    shaped_rms: float
    unshaped_rms: float
    window_start: float
    shaped: Trajectory
    unshaped: Trajectory
    mode_hz: np.ndarray
    shaped_amplitudes: np.ndarray
    unshaped_amplitudes: np.ndarray

    @property
    def reduction(self) -> float:
        """shaped_amplitude / unshaped_amplitude (0: no residual vibration left)."""
        return self.shaped_amplitude / self.unshaped_amplitude

    @property
    def reductions(self) -> np.ndarray:
        """shaped / unshaped amplitude of each mode (K,)."""
        return self.shaped_amplitudes / self.unshaped_amplitudes


def _oscillatory_eigen(params: Params, plant: Plant):
    """Every oscillatory pole pair of the plant's linear model, by rising |λ|: the poles λ
    (K,) (Im > 0), right eigenvectors V (n, K), left rows W (K, n), and B (n,) and C (p, n)."""
    lin = plant.linear_model(params, gravity=True)
    a = np.asarray(lin.A, dtype=float)
    if a.shape != (plant.n_states, plant.n_states):
        raise ArgumentError("residual_arm_vibration takes one (unbatched) parameter set",
                            argument="params")
    lam, vecs = np.linalg.eig(a)
    upper = np.flatnonzero(np.isfinite(pair_damping(lam)))
    if upper.size == 0:
        raise ArgumentError("the linear model has no oscillatory pole pair (overdamped arm)",
                            argument="params")
    upper = upper[np.argsort(np.abs(lam[upper]), kind="stable")]
    left = np.linalg.inv(vecs)
    return (lam[upper], vecs[:, upper], left[upper], np.asarray(lin.B, dtype=float)[:, 0],
            np.asarray(lin.C, dtype=float))


def residual_arm_vibration(params: Params, shaper: Shaper, command: ArrayLike, *, dt: float,
                           method: str = "zoh", tail: float = 1.0,
                           x0: ArrayLike | None = None,
                           max_samples: float = MAX_STATE_SAMPLES,
                           plant: str | Plant | None = None,
                           output: str = "alpha") -> ArmVibration:
    """Simulate a voltage ``command`` (N,) [V] shaped and unshaped on ``plant`` (default
    ``flexjoint``) and measure what its ``output`` (the deflection α) does.

    The shaped command is :func:`shape_command`; both records are extended by holding their
    last value to the same length: the command's last change, plus the shaper's duration,
    plus the plant's input delay, plus ``tail`` [s]. Both are simulated together with
    :func:`sysid.simulate` (``method`` ``"zoh"``: the linear plant; ``"ode"``: the nonlinear
    one), and the residual vibration of every oscillatory mode is measured over the window
    after the shaped command has ended (see :class:`ArmVibration`). More than
    ``max_samples`` state samples are refused before anything is simulated
    (:class:`~sysid.WorkLimitError`, argument ``"tail/dt"``).
    """
    shaper = _check_shaper(shaper)
    plant = get_plant(plant)
    u = np.asarray(command, dtype=float)
    if u.ndim != 1 or u.size < 1:
        raise ArgumentError(f"command must have shape (N,), got {u.shape}", argument="command")
    tail = _check_duration(tail, "tail")
    if not (isinstance(dt, int | float | np.floating) and math.isfinite(dt) and dt > 0):
        raise ArgumentError(f"dt must be a positive number of seconds, got {dt!r}", argument="dt")
    if output not in plant.output_names:
        raise ArgumentError(f"output must be one of plant {plant.spec}'s outputs "
                            f"{plant.output_names}, got {output!r}", argument="output")
    lam, v, w, b, c = _oscillatory_eigen(params, plant)
    row = c[plant.output_names.index(output)]
    changes = np.nonzero(np.diff(u) != 0)[0]
    last_change = int(changes[-1]) + 1 if changes.size else 0
    shaper_end = float(np.max(np.asarray(shaper.times, dtype=float)))
    check_work(2 * plant.n_states * (u.size + (shaper_end + tail) / dt), what=f"two records "
               f"of the command plus {shaper_end + tail:g} s at dt = {dt:g} s",
               argument="tail/dt", limit=max_samples)
    delay = int(math.ceil(shaper_end / dt - 1e-9))
    start = last_change + delay + int(params.delay) + 1
    total = max(start + int(math.ceil(tail / dt)), u.size + delay)
    total = -(-total // 256) * 256  # a few lengths only, so the simulator compiles rarely
    shaped = np.asarray(shape_command(shaper, u, dt=dt, length=total))
    unshaped = np.concatenate([u, np.full(total - u.size, u[-1])]) if total > u.size else u
    commands = np.stack([shaped, unshaped])
    traj = simulate(params, commands, dt=dt, x0=x0, method=method, plant=plant)
    x = np.asarray(traj.x, dtype=float)
    y = np.asarray(traj.output(output), dtype=float)[:, start:]
    peak = np.max(np.abs(y - y[:, -1:]), axis=1)
    rms = y.std(axis=1)
    final = commands[:, -1] + float(params.u0)  # the held voltage at the motor
    coordinates = x[:, start] @ w.T + (w @ b)[None, :] * final[:, None] / lam[None, :]
    amplitudes = 2 * np.abs(coordinates * (row @ v)[None, :])  # (2, K)

    def one(i):
        return eqx.tree_at(lambda t: (t.u, t.x), traj, (traj.u[i], traj.x[i]))

    return ArmVibration(
        shaped_amplitude=float(np.sum(amplitudes[0])),
        unshaped_amplitude=float(np.sum(amplitudes[1])),
        shaped_peak=float(peak[0]), unshaped_peak=float(peak[1]), shaped_rms=float(rms[0]),
        unshaped_rms=float(rms[1]), window_start=start * dt, shaped=one(0), unshaped=one(1),
        mode_hz=np.abs(lam) / (2 * np.pi), shaped_amplitudes=amplitudes[0],
        unshaped_amplitudes=amplitudes[1],
    )
