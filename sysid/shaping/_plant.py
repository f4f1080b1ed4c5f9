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
from ..model import least_damped_pair
from ..model import modes as _model_modes
from ..params import PARAM_NAMES, Params
from ..simulate import Trajectory, check_dt, simulate
from ._shapers import Shaper, _check_shaper, _is_traced
from ._vibration import _check_duration


def arm_mode(params: Params, *, gravity: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(ωn [rad/s], ζ) of the arm's lightly damped pole pair of the linear model.

    From :func:`sysid.model.modes` (the least-damped complex pair of
    :func:`~sysid.model.linear_model`): ωn = 2π·``oscillatory_hz``, ζ = ``damping_ratio``.
    A batched ``params`` (e.g. :func:`draw_params`) gives arrays of its batch shape. Raises
    ValueError where the model has no oscillatory pair.
    """
    m = _model_modes(params, gravity=gravity)
    wn = 2 * np.pi * np.asarray(m.oscillatory_hz, dtype=float)
    zeta = np.asarray(m.damping_ratio, dtype=float)
    if np.any(~np.isfinite(wn)) or np.any(~np.isfinite(zeta)):
        raise ArgumentError("the linear model has no oscillatory pole pair for some parameter "
                            "sets (overdamped arm)", argument="params")
    return wn, zeta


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

    From ``window_start`` [s] on (the command's last change plus the shaper's duration, when
    both commands have ended):

    - ``*_amplitude`` [rad]: the amplitude of the arm-mode oscillation in α at
      ``window_start``, 2·|wₖᵀ(x − x*ₖ)·vₖ,α| for the arm's pole pair λₖ (right/left
      eigenvectors vₖ, wₖ of the linear model, x*ₖ the forced rest of that mode under the held
      final voltage) applied to the simulated state: the oscillation that is left, without the
      non-oscillatory decay of the real poles;
    - ``*_peak`` [rad]: max |α(t) − α(t_end)| over the window, the raw motion;
    - ``*_rms`` [rad]: the standard deviation of α over the window.

    ``shaped``/``unshaped`` are the :class:`~sysid.simulate.Trajectory` records (equal
    lengths). For a linear plant and impulse times on the sample grid,
    ``reduction`` = V(ωn, ζ)·e^{ζ ωn tₙ} exactly (V relative to an unshaped command at t = 0).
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

    @property
    def reduction(self) -> float:
        """shaped_amplitude / unshaped_amplitude (0: no residual vibration left)."""
        return self.shaped_amplitude / self.unshaped_amplitude


def _arm_eigen(params: Params):
    """The arm pole λ (Im > 0), its right eigenvector v (4,) and left row w (4,), and B (4,)."""
    from ..model import linear_model

    lin = linear_model(params, gravity=True)
    a = np.asarray(lin.A, dtype=float)
    if a.shape != (4, 4):
        raise ArgumentError("residual_arm_vibration takes one (unbatched) parameter set",
                            argument="params")
    lam, vecs = np.linalg.eig(a)
    k, _, zeta = least_damped_pair(lam)
    k = int(k)
    if not np.isfinite(zeta):
        raise ArgumentError("the linear model has no oscillatory pole pair (overdamped arm)",
                            argument="params")
    left = np.linalg.inv(vecs)
    return lam[k], vecs[:, k], left[k], np.asarray(lin.B, dtype=float)[:, 0]


def residual_arm_vibration(params: Params, shaper: Shaper, command: ArrayLike, *, dt: float,
                           method: str = "zoh", tail: float = 1.0,
                           x0: ArrayLike | None = None,
                           max_samples: float = MAX_STATE_SAMPLES) -> ArmVibration:
    """Simulate a voltage ``command`` (N,) [V] shaped and unshaped and measure what α does.

    The shaped command is :func:`shape_command`; both records are extended by holding their
    last value to the same length: the command's last change, plus the shaper's duration,
    plus ``tail`` [s]. Both are simulated together with :func:`sysid.simulate` (``method``
    ``"zoh"``: the linear plant; ``"ode"``: the nonlinear one), and the residual α vibration
    is measured over the window after the shaped command has ended (see
    :class:`ArmVibration`). More than ``max_samples`` state samples are refused before
    anything is simulated (:class:`~sysid.WorkLimitError`, argument ``"tail/dt"``).
    """
    shaper = _check_shaper(shaper)
    u = np.asarray(command, dtype=float)
    if u.ndim != 1 or u.size < 1:
        raise ArgumentError(f"command must have shape (N,), got {u.shape}", argument="command")
    tail = _check_duration(tail, "tail")
    if not (isinstance(dt, int | float | np.floating) and math.isfinite(dt) and dt > 0):
        raise ArgumentError(f"dt must be a positive number of seconds, got {dt!r}", argument="dt")
    lam, v, w, b = _arm_eigen(params)
    changes = np.nonzero(np.diff(u) != 0)[0]
    last_change = int(changes[-1]) + 1 if changes.size else 0
    shaper_end = float(np.max(np.asarray(shaper.times, dtype=float)))
    check_work(2 * 4 * (u.size + (shaper_end + tail) / dt), what=f"two records of the "
               f"command plus {shaper_end + tail:g} s at dt = {dt:g} s", argument="tail/dt",
               limit=max_samples)
    delay = int(math.ceil(shaper_end / dt - 1e-9))
    start = last_change + delay + 1
    total = max(start + int(math.ceil(tail / dt)), u.size + delay)
    total = -(-total // 256) * 256  # a few lengths only, so the simulator compiles rarely
    shaped = np.asarray(shape_command(shaper, u, dt=dt, length=total))
    unshaped = np.concatenate([u, np.full(total - u.size, u[-1])]) if total > u.size else u
    commands = np.stack([shaped, unshaped])
    traj = simulate(params, commands, dt=dt, x0=x0, method=method)
    x = np.asarray(traj.x, dtype=float)
    alpha = x[:, start:, 1]
    peak = np.max(np.abs(alpha - alpha[:, -1:]), axis=1)
    rms = alpha.std(axis=1)
    coordinate = x[:, start] @ w + (w @ b) * commands[:, -1] / lam
    amplitude = 2 * np.abs(coordinate * v[1])

    def one(i):
        return eqx.tree_at(lambda t: (t.u, t.x), traj, (traj.u[i], traj.x[i]))

    return ArmVibration(
        shaped_amplitude=float(amplitude[0]), unshaped_amplitude=float(amplitude[1]),
        shaped_peak=float(peak[0]), unshaped_peak=float(peak[1]), shaped_rms=float(rms[0]),
        unshaped_rms=float(rms[1]), window_start=start * dt, shaped=one(0), unshaped=one(1),
    )
