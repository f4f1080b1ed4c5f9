r"""Input shapers: closed forms, exact EI shapers, residual vibration and gradient design.

A shaper is a train of impulses {(Aᵢ, tᵢ)}, t₁ = 0, ΣAᵢ = 1, convolved with a reference or
voltage command. For a plant mode (ω [rad/s], ζ) its residual vibration, in the
Singer–Seering convention of SHAPING.md (relative to one unit impulse at the last impulse
time tₙ), is

    V(ω, ζ) = |Σᵢ Aᵢ e^{−ζ ω (tₙ − tᵢ)} e^{j ω_d tᵢ}|,   ω_d = ω √(1 − ζ²).

Layers:

- :class:`Shaper`, an immutable PyTree, and its constructors :func:`zv`, :func:`zvd`,
  :func:`zvdd` (closed forms), :func:`ei`, :func:`ei2`, :func:`umzv` (damped forms found by
  solving their defining equations with Newton's method) and :func:`convolve` (multi-mode);
- :func:`residual_vibration` (jnp, broadcasting, differentiable), :func:`insensitivity`,
  :func:`vibration_band`, :func:`sensitivity_curve`;
- the designers :func:`design` (worst case over frequency bands), :func:`robust` (worst case
  over sampled modes) and :func:`shortest` (specified insensitivity): an epigraph
  formulation solved by SLSQP with jax derivatives and an exchange of the worst frequencies,
  so that the result's *true* worst case (checked on a fine grid refined to each local
  maximum) is the optimised one;
- :func:`shape_command`, :func:`arm_mode`, :func:`draw_params` and
  :func:`residual_arm_vibration`: applying a shaper to a sampled command and judging it by
  the arm motion the simulated plant makes.

Float64 is recommended (``jax.config.update("jax_enable_x64", True)`` before any array is
made); ``import sysid`` does not change it. In float32 the solves and designs stop at about
1e-6 relative accuracy.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from jax import Array
from jax.typing import ArrayLike

from .errors import ArgumentError
from .errors import ShapingError as ShapingError
from .limits import MAX_STATE_SAMPLES, check_work
from .model import modes as _model_modes
from .params import PARAM_NAMES, Params
from .simulate import Trajectory, check_dt, simulate

DEFAULT_VTOL = 0.05
"""Default vibration tolerance (5 %) of :func:`ei`, :func:`ei2`, :func:`insensitivity` and
:func:`shortest`."""

__all__ = [
    "DEFAULT_VTOL", "ArmVibration", "Excitation", "SensitivityCurve", "Shaper", "ShaperDesign",
    "ShapingError", "arm_mode", "convolve", "damped_period", "design", "draw_params", "ei",
    "excitation",
    "ei2",
    "insensitivity", "residual_arm_vibration", "residual_vibration", "robust",
    "sensitivity_curve", "shape_command", "shortest", "umzv", "vibration_band",
    "worst_vibration", "zv", "zvd", "zvdd",
]




# --- the shaper container -----------------------------------------------------------------


def _as_array(value):
    """Leave jax arrays (and tracers) alone; turn lists and scalars into float numpy arrays."""
    if isinstance(value, jax.Array):
        return value
    return np.asarray(value, dtype=float)


def _is_traced(*values) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree.leaves(values))


class Shaper(eqx.Module):
    """An impulse train: ``amplitudes`` (n,) [1] at ``times`` (n,) [s], in increasing time.

    The constructors give t₁ = 0 and ΣAᵢ = 1 (a unity-gain shaper keeps a command's final
    value). Being a PyTree it can be differentiated through (``jax.grad`` with respect to a
    ``Shaper``) and batched with ``jax.vmap``; ``name`` is static metadata.
    """

    amplitudes: Array = eqx.field(converter=_as_array)
    times: Array = eqx.field(converter=_as_array)
    name: str = eqx.field(default="", static=True)

    def __check_init__(self):
        a, t = self.amplitudes, self.times
        if a.ndim != 1 or t.shape != a.shape or a.shape[0] == 0:
            raise ArgumentError(f"a Shaper needs amplitudes and times of the same shape (n,), "
                                f"n ≥ 1; got {a.shape} and {t.shape}", argument="amplitudes")
        if not _is_traced(a, t):
            a_np, t_np = np.asarray(a), np.asarray(t)
            if not (np.all(np.isfinite(a_np)) and np.all(np.isfinite(t_np))):
                bad = "amplitudes" if not np.all(np.isfinite(a_np)) else "times"
                raise ArgumentError("Shaper amplitudes and times must be finite", argument=bad)
            if np.any(np.diff(t_np) < 0):
                raise ArgumentError(f"Shaper times must be non-decreasing, got {t_np.tolist()}",
                                    argument="times")

    @property
    def n_impulses(self) -> int:
        """Number of impulses n."""
        return int(self.amplitudes.shape[0])

    @property
    def duration(self) -> Array:
        """tₙ − t₁ [s], the delay the shaper adds to a command."""
        return self.times[-1] - self.times[0]

    @property
    def gain(self) -> Array:
        """ΣAᵢ, the shaper's DC gain (1 for the constructors and designers)."""
        return jnp.sum(jnp.asarray(self.amplitudes))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready ``{"name", "amplitudes", "times", "duration"}`` (floats, seconds)."""
        a = np.asarray(self.amplitudes, dtype=float)
        t = np.asarray(self.times, dtype=float)
        return {"name": self.name, "amplitudes": a.tolist(), "times": t.tolist(),
                "duration": float(t[-1] - t[0])}

    def to_json(self) -> str:
        """:meth:`to_dict` as a JSON string."""
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Shaper:
        """The inverse of :meth:`to_dict` (``duration`` is recomputed, not read)."""
        try:
            return cls(values["amplitudes"], values["times"], name=str(values.get("name", "")))
        except KeyError as err:
            raise ArgumentError(f"a shaper mapping needs {err.args[0]!r}",
                                argument="values") from None


# --- validation -----------------------------------------------------------------------------


def _check_mode(wn, zeta, *, name_wn: str = "wn", name_zeta: str = "zeta"):
    """Check concrete (ωn, ζ): ωn > 0 finite, 0 ≤ ζ < 1; return float64 arrays."""
    wn_a = np.asarray(wn, dtype=float)
    zeta_a = np.asarray(zeta, dtype=float)
    if not np.all(np.isfinite(wn_a)) or np.any(wn_a <= 0):
        raise ArgumentError(f"{name_wn} must be a positive natural frequency in rad/s, got {wn!r}",
                            argument=name_wn)
    if not np.all(np.isfinite(zeta_a)) or np.any(zeta_a < 0) or np.any(zeta_a >= 1):
        raise ArgumentError(f"{name_zeta} must be a damping ratio in [0, 1) (an underdamped mode), "
                            f"got {zeta!r}", argument=name_zeta)
    return wn_a, zeta_a


def _check_vtol(vtol) -> float:
    v = float(vtol)
    if not (math.isfinite(v) and 0 < v < 1):
        raise ArgumentError(f"vtol must be a vibration fraction in (0, 1) (0.05 is 5 %), got "
                            f"{vtol!r}", argument="vtol")
    return v


def _check_shaper(shaper) -> Shaper:
    if not isinstance(shaper, Shaper):
        raise TypeError(f"expected a Shaper, got {type(shaper).__name__}")
    return shaper


def damped_period(wn: float, zeta: float) -> float:
    """Td = 2π/ω_d [s] of a mode (ωn [rad/s], ζ)."""
    wn_a, zeta_a = _check_mode(wn, zeta)
    return float(2 * np.pi / (wn_a * np.sqrt(1 - zeta_a**2)))


# --- residual vibration -----------------------------------------------------------------------


def _parts(a, t, t_last, omega, zeta):
    """Σ Aᵢ e^{−ζω(tₙ−tᵢ)} (cos, sin)(ω_d tᵢ) over the last axis of ``a``/``t`` (…, n)."""
    omega = jnp.asarray(omega)[..., None]
    zeta = jnp.asarray(zeta)[..., None]
    wd = omega * jnp.sqrt(1 - zeta**2)
    w = a * jnp.exp(zeta * omega * (t - t_last))
    return jnp.sum(w * jnp.cos(wd * t), -1), jnp.sum(w * jnp.sin(wd * t), -1)


def _safe_sqrt(x):
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def residual_vibration(shaper: Shaper, omega: ArrayLike, zeta: ArrayLike = 0.0) -> Array:
    """Residual vibration V (fraction, 1 = unshaped) of a mode (``omega`` [rad/s], ``zeta``).

    Singer–Seering convention (SHAPING.md): relative to one unit impulse at the last impulse
    time, V = e^{−ζωtₙ} |Σ Aᵢ e^{ζωtᵢ} e^{jω_d tᵢ}|. ``omega`` and ``zeta`` broadcast
    together; the result has their broadcast shape. Differentiable with respect to the
    shaper's amplitudes and times, ``omega`` and ``zeta`` (the gradient at an exact zero of V
    is taken as 0). Raises ValueError for concrete ζ outside [0, 1) or negative ω.
    """
    shaper = _check_shaper(shaper)
    if not _is_traced(omega, zeta):
        om, ze = np.asarray(omega, dtype=float), np.asarray(zeta, dtype=float)
        if not np.all(np.isfinite(om)) or np.any(om < 0):
            raise ArgumentError(f"omega must be non-negative frequencies in rad/s, got {omega!r}",
                                argument="omega")
        if not np.all(np.isfinite(ze)) or np.any(ze < 0) or np.any(ze >= 1):
            raise ArgumentError(f"zeta must be damping ratios in [0, 1), got {zeta!r}",
                                argument="zeta")
    a = jnp.asarray(shaper.amplitudes)
    t = jnp.asarray(shaper.times)
    c, s = _parts(a, t, jnp.max(t), omega, zeta)
    return _safe_sqrt(c**2 + s**2)


# Scale-free form used by the solvers: times τ in units of Td, frequencies r in units of ωn,
# so ω_d t = 2π r τ and ζ ω t = 2π ζ r τ/√(1−ζ²).


def _scaled_parts(a, tau, r, zeta):
    r = jnp.asarray(r)[..., None]
    wd_t = 2 * jnp.pi * r * tau
    decay = jnp.exp(2 * jnp.pi * zeta / jnp.sqrt(1 - zeta**2) * r * (tau - tau[..., -1:]))
    w = a * decay
    return jnp.sum(w * jnp.cos(wd_t), -1), jnp.sum(w * jnp.sin(wd_t), -1)


def _scaled_v2(a, tau, r, zeta):
    c, s = _scaled_parts(a, tau, r, zeta)
    return c**2 + s**2


_dv2_dr = jax.grad(_scaled_v2, argnums=2)


# --- closed forms -----------------------------------------------------------------------------


def _k_td(wn, zeta):
    wn_a, zeta_a = _check_mode(wn, zeta)
    if wn_a.shape or zeta_a.shape:
        raise ArgumentError("shaper constructors take one mode: scalar wn and zeta "
                            "(use convolve for several modes)", argument="wn")
    wn_f, zeta_f = float(wn_a), float(zeta_a)
    root = math.sqrt(1 - zeta_f**2)
    return math.exp(-zeta_f * math.pi / root), 2 * math.pi / (wn_f * root), zeta_f


def _binomial_shaper(wn, zeta, order: int, name: str) -> Shaper:
    k, td, _ = _k_td(wn, zeta)
    coefficients = np.array([math.comb(order, i) * k**i for i in range(order + 1)])
    return Shaper(coefficients / (1 + k) ** order, np.arange(order + 1) * td / 2, name=name)


def zv(wn: float, zeta: float = 0.0) -> Shaper:
    """Zero-vibration shaper of a mode (``wn`` [rad/s], ``zeta``): [1, K]/(1+K) at [0, Td/2].

    K = exp(−ζπ/√(1−ζ²)), Td = 2π/ω_d. Duration Td/2.
    """
    return _binomial_shaper(wn, zeta, 1, "ZV")


def zvd(wn: float, zeta: float = 0.0) -> Shaper:
    """ZV-derivative shaper: [1, 2K, K²]/(1+K)² at [0, Td/2, Td]. Duration Td."""
    return _binomial_shaper(wn, zeta, 2, "ZVD")


def zvdd(wn: float, zeta: float = 0.0) -> Shaper:
    """ZV-double-derivative shaper: [1, 3K, 3K², K³]/(1+K)³ at [0, Td/2, Td, 3Td/2]."""
    return _binomial_shaper(wn, zeta, 3, "ZVDD")


# --- exact solves of the defining equations (Newton with jax Jacobians) ---------------------


def _newton(fun, x0, args, *, what: str, max_iter: int = 60):
    """Solve the square system fun(x, *args) = 0 by Newton's method with backtracking.

    ``fun`` is a jitted jnp function; its Jacobian comes from ``jax.jacfwd``. Converged when
    ‖F‖∞ ≤ 1e3·eps (float64: 2e-13). Raises :class:`ShapingError` otherwise.
    """
    jac = _jacobians.setdefault(fun, jax.jit(jax.jacfwd(fun)))
    x = np.asarray(x0, dtype=float)
    dtype = jnp.asarray(x).dtype
    tol = 1e3 * float(np.finfo(dtype).eps)
    f = np.asarray(fun(x, *args), dtype=float)
    norm = np.max(np.abs(f))
    for _ in range(max_iter):
        if norm <= tol:
            return x
        j = np.asarray(jac(x, *args), dtype=float)
        step = np.linalg.lstsq(j, -f, rcond=None)[0]
        lam = 1.0
        while True:
            x_new = x + lam * step
            f_new = np.asarray(fun(x_new, *args), dtype=float)
            norm_new = np.max(np.abs(f_new))
            if np.isfinite(norm_new) and (norm_new < norm or lam < 1e-3):
                break
            lam /= 2
        if not np.isfinite(norm_new) or (lam < 1e-3 and norm_new >= norm):
            break
        x, f, norm = x_new, f_new, norm_new
    if norm <= 1e3 * tol:
        return x
    raise ShapingError(f"the {what} equations did not converge (residual {norm:.2e}); "
                       "the damping or tolerance may be outside the range where this shaper "
                       "exists (try a smaller zeta or vtol)")


_jacobians: dict = {}


def _continuation(fun, x0, zeta: float, args, *, what: str):
    """Solve fun(x, ζ, *args) = 0 from the undamped solution ``x0`` (ζ = 0): directly, else by
    marching ζ from 0 in steps (halved on failure), each Newton solve starting from the last."""
    try:
        return _newton(fun, x0, (zeta, *args), what=what)
    except ShapingError:
        pass
    x, done, step = np.asarray(x0, dtype=float), 0.0, zeta / 4
    while done < zeta:
        target = min(zeta, done + step)
        try:
            x = _newton(fun, x, (target, *args), what=what)
            done = target
            step *= 1.5
        except ShapingError:
            step /= 2
            if step < zeta * 1e-4:
                raise
    return x


@jax.jit
def _ei_equations(x, zeta, vtol):
    # x = [A1, A2, A3, τ2, τ3, r_lo, r_hi]
    a, tau = x[:3], jnp.concatenate([jnp.zeros(1, x.dtype), x[3:5]])
    c_lo, s_lo = _scaled_parts(a, tau, x[5], zeta)
    c_hi, s_hi = _scaled_parts(a, tau, x[6], zeta)
    one = jnp.ones((), x.dtype)
    return jnp.stack([
        jnp.sum(a) - 1, _scaled_v2(a, tau, one, zeta) - vtol**2,
        _dv2_dr(a, tau, one, zeta), c_lo, s_lo, c_hi, s_hi,
    ])


@jax.jit
def _ei2_equations(x, zeta, vtol):
    # x = [A1..A4, τ2..τ4, r_hump_lo, r_hump_hi, r_zero_lo, r_zero_hi]
    a, tau = x[:4], jnp.concatenate([jnp.zeros(1, x.dtype), x[4:7]])
    one = jnp.ones((), x.dtype)
    c1, s1 = _scaled_parts(a, tau, one, zeta)
    c_lo, s_lo = _scaled_parts(a, tau, x[9], zeta)
    c_hi, s_hi = _scaled_parts(a, tau, x[10], zeta)
    return jnp.stack([
        jnp.sum(a) - 1, c1, s1,
        _scaled_v2(a, tau, x[7], zeta) - vtol**2, _dv2_dr(a, tau, x[7], zeta),
        _scaled_v2(a, tau, x[8], zeta) - vtol**2, _dv2_dr(a, tau, x[8], zeta),
        c_lo, s_lo, c_hi, s_hi,
    ])


@jax.jit
def _umzv_equations(x, zeta):
    a = jnp.array([1.0, -1.0, 1.0], x.dtype)
    tau = jnp.concatenate([jnp.zeros(1, x.dtype), x])
    return jnp.stack(_scaled_parts(a, tau, jnp.ones((), x.dtype), zeta))


def _scaled_curve(a, tau, zeta, r):
    return np.asarray(_scaled_v2(jnp.asarray(a), jnp.asarray(tau), jnp.asarray(r), zeta))


def _nearest_extrema(a, tau, zeta, *, kind: str, side: int, after: float = 1.0):
    """First local min/max of the scaled V² beyond ratio ``after`` on ``side`` (±1)."""
    r = after + side * np.linspace(1e-3, 0.9, 1800)
    v = _scaled_curve(a, tau, zeta, r)
    inner = v[1:-1]
    if kind == "min":
        hits = np.nonzero((inner <= v[:-2]) & (inner <= v[2:]))[0]
    else:
        hits = np.nonzero((inner >= v[:-2]) & (inner >= v[2:]))[0]
    if hits.size == 0:
        raise ShapingError(f"no local {kind} of the starting shaper's vibration found")
    return float(r[hits[0] + 1])


def ei(wn: float, zeta: float = 0.0, *, vtol: float = DEFAULT_VTOL) -> Shaper:
    """Extra-insensitive shaper: 3 impulses, duration ≈ Td, V(ωn) = ``vtol``.

    Exact damped form: the amplitudes A₁…A₃, times t₂, t₃ and two flanking frequencies
    ω₁ < ωn < ω₂ solve, by Newton's method from the undamped closed form
    [(1+V), 2(1−V), (1+V)]/4 at [0, Td/2, Td], the seven equations ΣA = 1, V(ωn) = Vtol,
    ∂V/∂ω(ωn) = 0 and V(ω₁) = V(ω₂) = 0 (both quadratures of each), continued in ζ from 0
    where a direct solve fails. ζ = 0 gives the closed form. Raises :class:`ShapingError` if
    the solve fails.
    """
    _, td, zeta_f = _k_td(wn, zeta)
    v = _check_vtol(vtol)
    a0 = np.array([(1 + v) / 4, (1 - v) / 2, (1 + v) / 4])
    tau0 = np.array([0.0, 0.5, 1.0])
    lo = _nearest_extrema(a0, tau0, 0.0, kind="min", side=-1)
    hi = _nearest_extrema(a0, tau0, 0.0, kind="min", side=+1)
    x0 = np.concatenate([a0, tau0[1:], [lo, hi]])
    x = _continuation(_ei_equations, x0, zeta_f, (v,), what="EI")
    _check_solution(x[:3], x[3:5], "EI")
    return Shaper(x[:3], np.concatenate([[0.0], x[3:5]]) * td, name="EI")


def _check_solution(amplitudes, later_times, what: str) -> None:
    """A solve must give positive amplitudes at increasing times (not another root)."""
    times = np.concatenate([[0.0], later_times])
    if np.any(np.asarray(amplitudes) <= 0) or np.any(np.diff(times) <= 0):
        raise ShapingError(f"the {what} solve converged to a root with non-positive amplitudes "
                           "or unordered times; the damping or tolerance is outside the range "
                           "where this shaper exists (try a smaller zeta or vtol)")


def _ei2_undamped(v: float) -> tuple[np.ndarray, np.ndarray]:
    x = (v**2 * (math.sqrt(1 - v**2) + 1)) ** (1 / 3)
    a1 = (3 * x**2 + 2 * x + 3 * v**2) / (16 * x)
    return np.array([a1, 0.5 - a1, 0.5 - a1, a1]), np.array([0.0, 0.5, 1.0, 1.5])


def ei2(wn: float, zeta: float = 0.0, *, vtol: float = DEFAULT_VTOL) -> Shaper:
    """Two-hump extra-insensitive shaper: 4 impulses, duration ≈ 1.5 Td, V(ωn) = 0.

    Exact damped form: A₁…A₄, t₂…t₄, the hump frequencies h₁ < ωn < h₂ and the outer zeros
    z₁ < h₁, z₂ > h₂ solve the eleven equations ΣA = 1, V(ωn) = 0, V(hₖ) = Vtol,
    ∂V/∂ω(hₖ) = 0, V(zₖ) = 0 (both quadratures of each zero), by Newton's method from the
    undamped closed form of SHAPING.md (X = (V²(√(1−V²)+1))^{1/3}, A₁ = A₄ =
    (3X²+2X+3V²)/(16X), A₂ = A₃ = ½ − A₁ at [0, ½, 1, 3/2]·Td), which is exact for ζ = 0.
    """
    _, td, zeta_f = _k_td(wn, zeta)
    v = _check_vtol(vtol)
    a0, tau0 = _ei2_undamped(v)
    h_lo = _nearest_extrema(a0, tau0, 0.0, kind="max", side=-1)
    h_hi = _nearest_extrema(a0, tau0, 0.0, kind="max", side=+1)
    z_lo = _nearest_extrema(a0, tau0, 0.0, kind="min", side=-1, after=h_lo)
    z_hi = _nearest_extrema(a0, tau0, 0.0, kind="min", side=+1, after=h_hi)
    x0 = np.concatenate([a0, tau0[1:], [h_lo, h_hi, z_lo, z_hi]])
    x = _continuation(_ei2_equations, x0, zeta_f, (v,), what="two-hump EI")
    _check_solution(x[:4], x[4:7], "two-hump EI")
    return Shaper(x[:4], np.concatenate([[0.0], x[4:7]]) * td, name="EI2")


def umzv(wn: float, zeta: float = 0.0) -> Shaper:
    """Unity-magnitude ZV shaper (negative impulses): [1, −1, 1] at [0, t₂, t₃].

    For ζ = 0, t₂ = Td/6 and t₃ = Td/3 exactly. Damped: the amplitudes stay ±1 and t₂, t₃
    solve V(ωn) = 0 (both quadratures) by Newton's method from the undamped times — the
    exact damped UM-ZV, not Singhose's polynomial fit. Duration ≈ Td/3. Its peak command is
    the unshaped one's, but it drives the actuator from +1 to −1 and back.
    """
    _, td, zeta_f = _k_td(wn, zeta)
    x = _continuation(_umzv_equations, np.array([1 / 6, 1 / 3]), zeta_f, (), what="UM-ZV")
    _check_solution(np.ones(3), x, "UM-ZV")
    return Shaper(np.array([1.0, -1.0, 1.0]), np.concatenate([[0.0], x]) * td, name="UMZV")


def convolve(*shapers: Shaper, tol: float = 1e-9) -> Shaper:
    """The shaper of several shapers in series (multi-mode shaping): their convolution.

    Impulses are the products Aᵢ Bⱼ at tᵢ + sⱼ, sorted by time; impulses closer than ``tol``
    times the total duration are merged (skipped when traced, so the result is
    jit/grad-compatible with n·m impulses).
    """
    if not shapers:
        raise ArgumentError("convolve needs at least one shaper", argument="shapers")
    for s in shapers:
        _check_shaper(s)
    if len(shapers) == 1:
        return shapers[0]
    a, t = jnp.asarray(shapers[0].amplitudes), jnp.asarray(shapers[0].times)
    for s in shapers[1:]:
        a = (a[:, None] * jnp.asarray(s.amplitudes)[None, :]).ravel()
        t = (t[:, None] + jnp.asarray(s.times)[None, :]).ravel()
    order = jnp.argsort(t, stable=True)
    a, t = a[order], t[order]
    name = "*".join(s.name or "shaper" for s in shapers)
    if _is_traced(a, t):
        return Shaper(a, t, name=name)
    a_np, t_np = np.asarray(a, dtype=float), np.asarray(t, dtype=float)
    gap = tol * max(float(t_np[-1] - t_np[0]), 1e-300)
    groups = np.concatenate([[0], np.cumsum(np.diff(t_np) > gap)])
    merged_a = np.bincount(groups, weights=a_np)
    merged_t = np.bincount(groups, weights=t_np) / np.bincount(groups)
    return Shaper(merged_a, merged_t, name=name)


# --- insensitivity --------------------------------------------------------------------------

_BAND_RTOL = 1e-9
"""Relative slack on Vtol for membership of the band (so that EI's V(ωn) = Vtol counts)."""


@jax.jit
def _v2_curve(a, t, omega, zeta):
    c, s = _parts(a, t, t[-1], omega, zeta)
    return c**2 + s**2


def _curve(shaper: Shaper, omega, zeta) -> np.ndarray:
    a = jnp.asarray(shaper.amplitudes)
    t = jnp.asarray(shaper.times)
    return np.sqrt(np.maximum(np.asarray(_v2_curve(a, t, jnp.asarray(omega), zeta)), 0.0))


def _parabola_vertex(x, y, i):
    """Vertex (x*, y*) of the parabola through (x, y) at indices i−1, i, i+1 (interior i)."""
    y0, y1, y2 = y[i - 1], y[i], y[i + 1]
    h = x[i + 1] - x[i]
    denom = y0 - 2 * y1 + y2
    safe = np.where(denom < 0, denom, -1.0)
    offset = np.where(denom < 0, 0.5 * (y0 - y2) / safe, 0.0)
    offset = np.clip(offset, -1.0, 1.0)
    return x[i] + offset * h, y1 - 0.25 * (y0 - y2) * offset


def _edge(shaper, wn, zeta, threshold, side: int) -> float:
    """Band edge ratio on ``side`` (±1): first r beyond 1 where V > threshold."""
    step, start = 5e-4, 1.0
    r_max = 8.0
    while True:
        if side < 0:
            r = np.linspace(start, max(start - 4.0, 0.0), int(round(min(start, 4.0) / step)) + 1)
        else:
            r = start + np.arange(int(round(4.0 / step)) + 1) * step
        v = _curve(shaper, r * wn, zeta)
        over = v > threshold
        # narrow excursions between samples: refine interior local maxima
        inner = np.nonzero((v[1:-1] >= v[:-2]) & (v[1:-1] >= v[2:]))[0] + 1
        if inner.size:
            r_peak, _ = _parabola_vertex(r, v, inner)
            v_peak = _curve(shaper, r_peak * wn, zeta)
            hidden = inner[(v_peak > threshold) & ~over[inner]]
        else:
            hidden = np.zeros(0, int)
        first = np.nonzero(over)[0]
        k = int(first[0]) if first.size else len(r)
        if hidden.size and hidden[0] < k:
            i = int(hidden[0])
            lo_r = r[i - 1]
            hi_r = float(_parabola_vertex(r, v, np.array([i]))[0][0])
        elif first.size:
            lo_r, hi_r = r[k - 1], r[k]
        else:
            if side < 0 and r[-1] <= 0:
                return 0.0
            start = float(r[-1])
            if side > 0 and start >= r_max:
                return math.inf
            continue

        def f(x):
            return float(_curve(shaper, np.array([x * wn]), zeta)[0]) - threshold

        a, b = sorted((float(lo_r), float(hi_r)))
        return float(scipy.optimize.brentq(f, a, b, xtol=1e-14, rtol=1e-13))


def vibration_band(shaper: Shaper, wn: float, zeta: float = 0.0, *,
                   vtol: float = DEFAULT_VTOL) -> tuple[float, float]:
    """Edges (r₁, r₂), as ratios ω/ωn, of the contiguous band around ωn where V ≤ ``vtol``.

    The vibration curve is scanned outward from ωn on a 5e-4 grid of ratios, with each local
    maximum between samples refined by a parabola, and each edge is then located by Brent's
    method to 1e-13. Points where V touches ``vtol`` (EI's V(ωn)) count as inside (a relative
    slack of 1e-9). (nan, nan) if V(ωn) > vtol; r₂ = inf if V stays below ``vtol`` up to 8 ωn.
    """
    shaper = _check_shaper(shaper)
    wn_a, zeta_a = _check_mode(wn, zeta)
    wn_f, zeta_f = float(wn_a), float(zeta_a)
    threshold = _check_vtol(vtol) * (1 + _BAND_RTOL)
    if _curve(shaper, np.array([wn_f]), zeta_f)[0] > threshold:
        return math.nan, math.nan
    return (_edge(shaper, wn_f, zeta_f, threshold, -1), _edge(shaper, wn_f, zeta_f, threshold, 1))


def insensitivity(shaper: Shaper, wn: float, zeta: float = 0.0, *,
                  vtol: float = DEFAULT_VTOL) -> float:
    """Insensitivity I(vtol): width/ωn of the contiguous band around ωn with V ≤ ``vtol``.

    The edges come from :func:`vibration_band` (root-found); 0 if V(ωn) > vtol.
    """
    lo, hi = vibration_band(shaper, wn, zeta, vtol=vtol)
    return 0.0 if math.isnan(lo) else hi - lo


class SensitivityCurve(NamedTuple):
    """Residual vibration V (fraction) against the frequency ratio ω/ωn, both shape (K,)."""

    ratio: np.ndarray
    vibration: np.ndarray


def sensitivity_curve(shaper: Shaper, wn: float, zeta: float = 0.0, *,
                      ratio: ArrayLike | None = None, low: float = 0.0, high: float = 2.0,
                      num: int = 401) -> SensitivityCurve:
    """V over frequency ratios ω/ωn (given as ``ratio``, or ``num`` points from ``low`` to
    ``high``), at the damping ``zeta`` of the design mode."""
    shaper = _check_shaper(shaper)
    wn_a, zeta_a = _check_mode(wn, zeta)
    if ratio is None:
        check_work(num, what=f"a curve of {num} points", argument="num", unit="points")
    r = np.linspace(low, high, num) if ratio is None else np.asarray(ratio, dtype=float)
    if r.ndim != 1 or np.any(r < 0):
        raise ArgumentError("ratio must be a 1-D array of non-negative frequency ratios",
                            argument="ratio")
    return SensitivityCurve(r, _curve(shaper, r * float(wn_a), float(zeta_a)))


# --- gradient-based design ------------------------------------------------------------------
#
# Variables x = [A₁…Aₙ, τ₂…τₙ, u] with tᵢ = τᵢ·T (T the time unit, t₁ = 0) and u the epigraph
# variable in percent². minimax: min u s.t. u − (100 V(ω_k, ζ_k))² ≥ 0 for the active
# frequencies k, ΣA = 1, τᵢ ≤ τᵢ₊₁, 0 ≤ τ ≤ 1, A ≥ 0 (or |A| ≤ bound). shortest: min τₙ s.t.
# (100 Vtol)² − (100 V_k)² ≥ 0, same constraints. The active set starts as a coarse grid of
# each band and is enlarged, after each SLSQP solve, by the local maxima of V found on a fine
# grid of every band (parabola-refined, then evaluated exactly) that exceed the bound: an
# exchange method, so the solution's true worst case equals the optimised bound.

_PCT2 = 1e4


@jax.jit
def _v2_jac(a, tau, t_unit, omega, zeta):
    """Scaled V² (K,) at (ω_k, ζ_k) and its Jacobians (K, n), (K, n−1) in A and τ."""

    def f(a, tau):
        t = jnp.concatenate([jnp.zeros(1, tau.dtype), tau]) * t_unit
        return _PCT2 * _v2_curve(a, t, omega, zeta)

    ja, jt = jax.jacfwd(f, argnums=(0, 1))(a, tau)
    return f(a, tau), ja, jt


@jax.jit
def _v2_only(a, tau, t_unit, omega, zeta):
    """Scaled V² (K,) alone, for SLSQP's line searches."""
    t = jnp.concatenate([jnp.zeros(1, tau.dtype), tau]) * t_unit
    return _PCT2 * _v2_curve(a, t, omega, zeta)


def _pad(n: int, multiple: int) -> int:
    return max(multiple, -(-n // multiple) * multiple)


class _Bands:
    """Frequency bands [ω_lo, ω_hi] at damping ζ, each shape (M,); a point mode has lo = hi."""

    def __init__(self, lo, hi, zeta):
        self.lo = np.asarray(lo, dtype=float).ravel()
        self.hi = np.asarray(hi, dtype=float).ravel()
        self.zeta = np.asarray(zeta, dtype=float).ravel()

    @property
    def points(self) -> np.ndarray:
        return self.lo == self.hi

    def initial(self, count: int = 9) -> tuple[np.ndarray, np.ndarray]:
        s = np.linspace(0.0, 1.0, count)
        om = np.where(self.points[:, None], self.lo[:, None],
                      self.lo[:, None] + s[None, :] * (self.hi - self.lo)[:, None])
        ze = np.broadcast_to(self.zeta[:, None], om.shape)
        pairs = np.unique(np.stack([om.ravel(), ze.ravel()], 1), axis=0)
        return pairs[:, 0], pairs[:, 1]

    def check_grid(self, duration: float) -> tuple[np.ndarray, np.ndarray]:
        """Fine grids (M, G): at least 64 samples per oscillation of V(ω), at least 801."""
        if np.all(self.points):
            return self.lo[:, None], self.zeta[:, None]
        cycles = np.max((self.hi - self.lo) * duration) / (2 * np.pi)
        g = _pad(max(801, int(64 * cycles) + 1), 400) + 1
        s = np.linspace(0.0, 1.0, g)
        om = self.lo[:, None] + s[None, :] * (self.hi - self.lo)[:, None]
        return om, np.broadcast_to(self.zeta[:, None], om.shape)


def _worst(a, t, bands: _Bands):
    """The local maxima of V over every band (band ends included; every sampled point):
    arrays ω, ζ and 1e4·V², from a fine grid refined by a parabola through each maximum."""
    om, ze = bands.check_grid(float(t[-1] - t[0]))
    a_j, t_j = jnp.asarray(a), jnp.asarray(t)
    v2 = np.asarray(_v2_curve(a_j, t_j, jnp.asarray(om), jnp.asarray(ze))) * _PCT2
    g = v2.shape[1]
    left = np.concatenate([np.full((v2.shape[0], 1), -np.inf), v2[:, :-1]], 1)
    right = np.concatenate([v2[:, 1:], np.full((v2.shape[0], 1), -np.inf)], 1)
    rows, cols = np.nonzero((v2 >= left) & (v2 >= right))
    interior = (cols > 0) & (cols < g - 1) & ~bands.points[rows]
    cand_om = om[rows, cols].copy()
    if np.any(interior):
        ri, ci = rows[interior], cols[interior]
        y0, y1, y2 = v2[ri, ci - 1], v2[ri, ci], v2[ri, ci + 1]
        denom = y0 - 2 * y1 + y2
        offset = np.where(denom < 0, 0.5 * (y0 - y2) / np.where(denom < 0, denom, -1), 0.0)
        h = om[ri, ci + 1] - om[ri, ci]
        cand_om[interior] = om[ri, ci] + np.clip(offset, -1, 1) * h
    cand_ze = ze[rows, cols]
    k = len(cand_om)
    kp = _pad(k, 64)
    om_p = np.concatenate([cand_om, np.full(kp - k, cand_om[0])])
    ze_p = np.concatenate([cand_ze, np.full(kp - k, cand_ze[0])])
    v2c = np.asarray(_v2_curve(a_j, t_j, jnp.asarray(om_p), jnp.asarray(ze_p)))[:k] * _PCT2
    v2c = np.maximum(v2c, v2[rows, cols])
    return cand_om, cand_ze, v2c


class Excitation(NamedTuple):
    """What a shaper's impulses ask of the actuator and of unmodelled modes.

    ``step_range`` (min, max): the extremes of the shaped unit step, the partial sums
    A₁, A₁ + A₂, …; outside [0, 1] (negative impulses) the shaped command overshoots its
    target and reverses, so a voltage command near the limit saturates. ``high_frequency_v``:
    the worst V over ω ∈ [2, 6]·ωn at the mode's ζ, what is left of a step's excitation at
    frequencies above the design mode (a unit step has V = 1) — negative shapers pass more
    of it to higher bending modes.
    """

    step_range: tuple[float, float]
    high_frequency_v: float


def excitation(shaper: Shaper, wn: float, zeta: float = 0.0) -> Excitation:
    """:class:`Excitation` of a shaper designed for the mode (``wn`` [rad/s], ``zeta``)."""
    shaper = _check_shaper(shaper)
    wn_a, zeta_a = _check_mode(wn, zeta)
    order = np.argsort(np.asarray(shaper.times, dtype=float), kind="stable")
    sums = np.cumsum(np.asarray(shaper.amplitudes, dtype=float)[order])
    high = _curve(shaper, np.linspace(2.0, 6.0, 2001) * float(wn_a), float(zeta_a))
    return Excitation((float(min(0.0, sums.min())), float(sums.max())), float(np.max(high)))


def worst_vibration(shaper: Shaper, wn: ArrayLike, zeta: ArrayLike = 0.0, *,
                    band: float = 0.2) -> tuple[float, float]:
    """The true worst case of V over ω ∈ [1 − band, 1 + band]·ωn of each mode (``wn``,
    ``zeta`` broadcast; ``band`` 0 for the modes themselves): ``(V, ω where it occurs)``, from
    the designers' fine grid refined by a parabola at each local maximum."""
    shaper = _check_shaper(shaper)
    wn_a, zeta_a = _modes_from(wn, zeta)
    b = _check_band(band, allow_zero=True)
    om, _, v2 = _worst(np.asarray(shaper.amplitudes), np.asarray(shaper.times),
                       _Bands(wn_a * (1 - b), wn_a * (1 + b), zeta_a))
    i = int(np.argmax(v2))
    return math.sqrt(max(float(v2[i]), 0.0) / _PCT2), float(om[i])


class _Solve(NamedTuple):
    a: np.ndarray
    t: np.ndarray
    worst_v2: float          # true worst case, percent²
    worst_omega: float
    worst_zeta: float
    iterations: int
    rounds: int
    converged: bool
    message: str


def _exchange(bands: _Bands, a0, t0, *, t_unit: float, mode: str, vtol: float | None,
              lower: float, upper: float, fixed_times: bool, max_rounds: int = 30,
              max_iter: int = 500, ftol: float = 1e-10) -> _Solve:
    """One epigraph (``mode="minimax"``) or shortest-duration (``"shortest"``) SLSQP solve
    with the exchange of worst frequencies; ``a0``/``t0`` the start (t0[0] = 0)."""
    n = len(a0)
    omega, zeta = bands.initial()
    a0 = np.asarray(a0, dtype=float)
    tau0 = np.asarray(t0[1:], dtype=float) / t_unit
    n_tau = 0 if fixed_times else n - 1
    fixed_tau = tau0.copy()
    cache: dict = {}
    values_cache: dict = {}
    grid: dict = {}

    def set_active(om, ze):
        k = len(om)
        kp = _pad(k, 64)
        grid["k"] = k
        grid["om"] = jnp.asarray(np.concatenate([om, np.full(kp - k, om[0])]))
        grid["ze"] = jnp.asarray(np.concatenate([ze, np.full(kp - k, ze[0])]))
        cache.clear()
        values_cache.clear()

    def split(x):
        a = x[:n]
        tau = fixed_tau if fixed_times else x[n:n + n_tau]
        return a, tau

    def values(x):
        key = x.tobytes()
        if key in cache:
            return cache[key][0]
        if key not in values_cache:
            values_cache.clear()
            a, tau = split(x)
            v = _v2_only(a, tau, t_unit, grid["om"], grid["ze"])
            values_cache[key] = np.asarray(v)[:grid["k"]]
        return values_cache[key]

    def evaluate(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            a, tau = split(x)
            k = grid["k"]
            v, ja, jt = _v2_jac(a, tau, t_unit, grid["om"], grid["ze"])
            ja, jt = np.asarray(ja), np.asarray(jt)
            jac = np.concatenate([ja[:k], jt[:k, :n_tau]], 1)
            cache[key] = (np.asarray(v)[:k], jac)
        return cache[key]

    set_active(omega, zeta)
    n_x = n + n_tau + (1 if mode == "minimax" else 0)

    def vib_constraint(x):
        v = values(x)
        return (x[-1] if mode == "minimax" else _PCT2 * vtol**2) - v

    def vib_jacobian(x):
        _, jac = evaluate(x)
        out = np.zeros((jac.shape[0], n_x))
        out[:, :n + n_tau] = -jac
        if mode == "minimax":
            out[:, -1] = 1.0
        return out

    sum_jac = np.zeros((1, n_x))
    sum_jac[0, :n] = 1.0
    constraints = [
        {"type": "eq", "fun": lambda x: np.array([np.sum(x[:n]) - 1.0]),
         "jac": lambda x: sum_jac},
        {"type": "ineq", "fun": vib_constraint, "jac": vib_jacobian},
    ]
    if n_tau > 1:
        order = np.zeros((n_tau - 1, n_x))
        idx = np.arange(n_tau - 1)
        order[idx, n + idx] = -1.0
        order[idx, n + idx + 1] = 1.0
        constraints.append({"type": "ineq", "fun": lambda x: order @ x,
                            "jac": lambda x: order})
    bounds = [(lower, upper)] * n + [(0.0, 1.0)] * n_tau
    if mode == "minimax":
        bounds.append((0.0, None))
        objective_grad = np.zeros(n_x)
        objective_grad[-1] = 1.0
    else:
        objective_grad = np.zeros(n_x)
        objective_grad[n + n_tau - 1] = 1.0

    def objective(x):
        return float(x[-1] if mode == "minimax" else x[n + n_tau - 1]), objective_grad

    x = np.concatenate([a0, tau0 if not fixed_times else np.zeros(0)])
    if mode == "minimax":
        x = np.append(x, np.max(values(np.append(x, 0.0))) * 1.01 + 1e-12)
    iterations, converged, message = 0, False, ""
    rounds = 0
    for _ in range(max_rounds):
        rounds += 1
        res = scipy.optimize.minimize(
            objective, x, jac=True, method="SLSQP", bounds=bounds, constraints=constraints,
            options={"maxiter": max_iter, "ftol": ftol},
        )
        iterations += int(res.nit)
        message = str(res.message)
        x = np.clip(res.x, [b[0] if b[0] is not None else -np.inf for b in bounds],
                    [b[1] if b[1] is not None else np.inf for b in bounds])
        a, tau = split(x)
        t = np.concatenate([[0.0], np.maximum.accumulate(np.clip(tau, 0, 1))]) * t_unit
        cand_om, cand_ze, cand_v2 = _worst(a, t, bands)
        bound = x[-1] if mode == "minimax" else _PCT2 * vtol**2
        worst_i = int(np.argmax(cand_v2))
        if mode == "shortest" and np.max(values(x)) > bound * (1 + 1e-6):
            break  # infeasible even on the active frequencies: more of them will not help
        if cand_v2[worst_i] <= bound * (1 + 1e-7) + 1e-14:
            converged = True
            break
        new = cand_v2 > bound * (1 + 1e-9)
        # points already active are violated only within SLSQP's tolerance: not added again
        # (duplicate constraints make its subproblems degenerate)
        known = np.any((np.abs(cand_om[:, None] - omega[None, :]) <= 1e-10 * omega[None, :])
                       & (cand_ze[:, None] == zeta[None, :]), axis=1)
        new &= ~known
        if not np.any(new):
            converged = cand_v2[worst_i] <= bound * (1 + 1e-5) + 1e-12
            break
        omega = np.concatenate([omega, cand_om[new]])
        zeta = np.concatenate([zeta, cand_ze[new]])
        set_active(omega, zeta)
        if mode == "minimax":
            x[-1] = max(x[-1], float(cand_v2[worst_i]))
    return _Solve(a=np.asarray(a), t=t, worst_v2=float(cand_v2[worst_i]),
                  worst_omega=float(cand_om[worst_i]), worst_zeta=float(cand_ze[worst_i]),
                  iterations=iterations, rounds=rounds, converged=converged, message=message)


class ShaperDesign(NamedTuple):
    """What a designer found.

    ``max_vibration`` is the true worst case of V (fraction) over the design set — every
    band's fine grid refined to each local maximum, or every sampled mode — reached at
    (``worst_omega`` [rad/s], ``worst_zeta``); ``duration`` [s] is the shaper's. ``converged``
    is True when the exchange closed (the worst case equals the optimised bound to 1e-7
    relative); ``message`` is the best run's last SLSQP message; ``runs`` the number of
    (impulse count, start) runs tried and ``elapsed_s`` the wall time.
    """

    shaper: Shaper
    max_vibration: float
    worst_omega: float
    worst_zeta: float
    duration: float
    converged: bool
    iterations: int
    runs: int
    elapsed_s: float
    message: str

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready mapping (the shaper as :meth:`Shaper.to_dict`)."""
        out = self._asdict()
        out["shaper"] = self.shaper.to_dict()
        return out


def _check_band(band, *, allow_zero: bool = False) -> float:
    b = float(band)
    ok = (0 <= b < 1) if allow_zero else (0 < b < 1)
    if not (math.isfinite(b) and ok):
        expected = "[0, 1)" if allow_zero else "(0, 1)"
        raise ArgumentError(f"band must be a half-width fraction of ωn in {expected} "
                            f"(0.2 is ±20 %), got {band!r}", argument="band")
    return b


def _check_duration(value, name: str = "max_duration") -> float:
    d = float(value)
    if not (math.isfinite(d) and d > 0):
        raise ArgumentError(f"{name} must be a positive duration in seconds, got {value!r}",
                            argument=name)
    return d


def _check_counts(n_impulses) -> list[int] | None:
    if n_impulses is None:
        return None
    counts = [n_impulses] if isinstance(n_impulses, int | np.integer) else list(n_impulses)
    if not counts or any(not isinstance(c, int | np.integer) or c < 2 or c > 64
                         for c in counts):
        raise ArgumentError(f"n_impulses must be an integer (or integers) in [2, 64], "
                            f"got {n_impulses!r}", argument="n_impulses")
    return sorted({int(c) for c in counts})


def _modes_from(wn, zeta) -> tuple[np.ndarray, np.ndarray]:
    wn_a, zeta_a = _check_mode(wn, zeta)
    wn_a, zeta_a = np.broadcast_arrays(wn_a, zeta_a)
    wn_a, zeta_a = wn_a.ravel(), zeta_a.ravel()
    if wn_a.size == 0:
        raise ArgumentError("at least one mode is needed", argument="wn")
    return wn_a, zeta_a


def _starts(n: int, duration: float, count: int, rng, initial, *,
            negative: bool = False) -> list[tuple]:
    """Starting shapers: the given ones, then equal spacing over ``duration`` with binomial
    (ZVᵏ-like) and uniform amplitudes (for ``negative``: first alternating ±1, UM-like), then
    seeded random ones."""
    given = []
    for s in initial:
        if s.n_impulses == n:
            t = np.asarray(s.times, dtype=float) - float(s.times[0])
            given.append((np.asarray(s.amplitudes, dtype=float), np.minimum(t, duration)))
    equal = np.linspace(0.0, duration, n)
    binomial = np.array([math.comb(n - 1, i) for i in range(n)], dtype=float)
    out = [(binomial / binomial.sum(), equal), (np.full(n, 1.0 / n), equal)]
    if negative:
        m = n if n % 2 else n - 1
        alternating = np.concatenate([(-1.0) ** np.arange(m), np.zeros(n - m)])
        out.insert(0, (alternating, np.linspace(0.0, duration, n)))
    while len(out) < count:
        t = np.concatenate([[0.0], np.sort(rng.uniform(0.0, duration, n - 1))])
        out.append((rng.dirichlet(np.ones(n)), t))
    return given + out[:count]


def _tidy(a, t, *, tol: float = 1e-10) -> Shaper:
    """Drop impulses with |A| ≤ tol, merge coincident ones, start at t = 0, renormalise ΣA."""
    a, t = np.asarray(a, dtype=float), np.asarray(t, dtype=float)
    keep = np.abs(a) > tol
    a, t = a[keep], t[keep]
    scale = max(float(t[-1] - t[0]), 1e-300)
    groups = np.concatenate([[0], np.cumsum(np.diff(t) > 1e-9 * scale)])
    merged_a = np.bincount(groups, weights=a)
    first = np.concatenate([[0], np.nonzero(np.diff(groups))[0] + 1])
    merged_t = t[first] - t[0]
    return Shaper(merged_a / merged_a.sum(), merged_t)


def _snap_times(t: np.ndarray, dt: float, last_index: int) -> np.ndarray:
    """Grid times: the samples on either side of each impulse time, capped at ``last_index``."""
    pos = t / dt
    near = np.abs(pos - np.round(pos)) < 1e-9
    lo = np.where(near, np.round(pos), np.floor(pos))
    hi = np.where(near, np.round(pos), np.ceil(pos))
    idx = np.unique(np.clip(np.concatenate([lo, hi]), 0, last_index).astype(int))
    return idx * dt


def _split_onto(a, t, grid_t, dt):
    """Amplitudes on ``grid_t`` by splitting each impulse linearly between its neighbours."""
    out = np.zeros(len(grid_t))
    pos = np.clip(t / dt, 0, grid_t[-1] / dt)
    for ai, p in zip(a, pos, strict=True):
        j = np.searchsorted(grid_t / dt, p - 1e-9)
        j = min(max(j, 0), len(grid_t) - 1)
        gj = grid_t[j] / dt
        if abs(gj - p) < 1e-9 or j == 0:
            out[j] += ai
        else:
            g0 = grid_t[j - 1] / dt
            f = (p - g0) / (gj - g0)
            out[j - 1] += ai * (1 - f)
            out[j] += ai * f
    return out


class _Options(NamedTuple):
    lower: float
    upper: float
    counts: list[int] | None
    starts: int
    seed: int
    initial: list
    dt: float | None


def _options(negative, amplitude_bound, n_impulses, starts, seed, initial, dt) -> _Options:
    bound = float(amplitude_bound)
    if not (math.isfinite(bound) and bound >= 1):
        raise ArgumentError(f"amplitude_bound must be >= 1, got {amplitude_bound!r}",
                            argument="amplitude_bound")
    starts_i = int(starts)
    if starts_i < 1:
        raise ArgumentError(f"starts must be >= 1, got {starts!r}", argument="starts")
    if initial is None:
        initial_list = []
    elif isinstance(initial, Shaper):
        initial_list = [initial]
    else:
        initial_list = [_check_shaper(s) for s in initial]
    dt_f = None if dt is None else _check_duration(dt, "dt")
    return _Options(lower=-bound if negative else 0.0, upper=bound if negative else 1.0,
                    counts=_check_counts(n_impulses), starts=starts_i, seed=int(seed),
                    initial=initial_list, dt=dt_f)


def _final(bands: _Bands, shaper: Shaper, best: _Solve, runs: int, iterations: int,
           started: float, name: str) -> ShaperDesign:
    shaper = Shaper(shaper.amplitudes, shaper.times, name=name)
    om, ze, v2 = _worst(np.asarray(shaper.amplitudes), np.asarray(shaper.times), bands)
    i = int(np.argmax(v2))
    return ShaperDesign(
        shaper=shaper, max_vibration=math.sqrt(max(float(v2[i]), 0.0) / _PCT2),
        worst_omega=float(om[i]), worst_zeta=float(ze[i]),
        duration=float(shaper.duration), converged=bool(best.converged),
        iterations=iterations, runs=runs, elapsed_s=time.perf_counter() - started,
        message=best.message,
    )


def _minimax_design(bands: _Bands, wn: np.ndarray, zeta: np.ndarray, duration: float,
                    opts: _Options, name: str) -> ShaperDesign:
    started = time.perf_counter()
    periods = 2 * np.pi / (wn * np.sqrt(1 - zeta**2))
    if opts.dt is not None and opts.dt > duration:
        raise ArgumentError(f"dt = {opts.dt} s is longer than max_duration = {duration} s",
                            argument="dt")
    if opts.counts is None:
        n_fast = int(math.floor(2 * duration / periods.min() + 1e-9)) + 1
        if opts.lower < 0:  # negative impulses: UM-like trains need more impulses per period
            n_fast = max(n_fast + 1, 3)
        counts = [c for c in (n_fast, n_fast + 1) if 2 <= c <= 64] or [2]
    else:
        counts = opts.counts
    counts = sorted(set(counts) | {s.n_impulses for s in opts.initial if s.n_impulses >= 2})
    rng = np.random.default_rng(opts.seed)
    best, runs, iterations = None, 0, 0
    for n in counts:
        for a0, t0 in _starts(n, duration, opts.starts, rng, opts.initial,
                              negative=opts.lower < 0):
            solve = _exchange(bands, a0, t0, t_unit=duration, mode="minimax", vtol=None,
                              lower=opts.lower, upper=opts.upper, fixed_times=False)
            runs += 1
            iterations += solve.iterations
            if best is None or solve.worst_v2 < best.worst_v2 * (1 - 1e-9):
                best = solve
    if opts.dt is not None:
        last = int(math.floor(duration / opts.dt + 1e-9))
        grid_t = _snap_times(best.t, opts.dt, last)
        a0 = _split_onto(best.a, best.t, grid_t, opts.dt)
        t_unit = max(float(grid_t[-1]), opts.dt)
        best = _exchange(bands, a0, grid_t, t_unit=t_unit, mode="minimax", vtol=None,
                         lower=opts.lower, upper=opts.upper, fixed_times=True)
        runs += 1
        iterations += best.iterations
    return _final(bands, _tidy(best.a, best.t), best, runs, iterations, started, name)


def design(wn: ArrayLike, zeta: ArrayLike = 0.0, *, max_duration: float, band: float = 0.2,
           n_impulses: int | Sequence[int] | None = None, negative: bool = False,
           amplitude_bound: float = 1.0, dt: float | None = None, starts: int = 2,
           seed: int = 0, initial: Shaper | Sequence[Shaper] | None = None) -> ShaperDesign:
    """The shaper of duration ≤ ``max_duration`` [s] minimising the worst-case V over bands.

    Each mode (``wn`` [rad/s], ``zeta``; scalars or arrays that broadcast, several modes for
    multi-mode shaping) contributes the band ω ∈ [1 − band, 1 + band]·ωn at its ζ. Solved as
    the epigraph problem min u s.t. V(ω_k, ζ_k)² ≤ u, ΣA = 1, 0 ≤ A ≤ 1 (``negative``: |A| ≤
    ``amplitude_bound``), t₁ = 0 ≤ t₂ ≤ … ≤ tₙ ≤ ``max_duration``, by SLSQP with jax
    Jacobians; the active frequencies k are exchanged until the band's true maximum (a fine
    grid refined at each local maximum) equals u, so ``max_vibration`` is the true worst case.

    Impulse counts: ``n_impulses`` (one or several), else n = ⌊2T/Td⌋ + 1 and n + 1 with Td
    the damped period of the fastest mode (one more with ``negative``): as many as a train of
    half-period ZV stages of that duration has. Each count is started from ``starts``
    shapers (equal spacing with binomial, then uniform amplitudes — with ``negative`` first
    alternating ±1 — then seeded random ones; ``initial`` shapers, e.g. a :func:`convolve`
    of single-mode shapers, are tried first, their counts added) and the best is kept.
    Compiled functions are cached at module level: a second design with the same impulse
    counts does not recompile. Typically 0.1–2 s per single-mode design on a laptop CPU.

    ``dt`` [s]: impulse times on the sample grid. The continuous optimum's times are replaced
    by the samples on either side of each (at most ⌊max_duration/dt⌋·dt), its amplitudes
    split linearly onto them, and the amplitudes over these fixed times are re-optimised by the
    same epigraph problem (convex in A), so the grid shaper is the best on those samples.
    """
    wn_a, zeta_a = _modes_from(wn, zeta)
    b = _check_band(band)
    duration = _check_duration(max_duration)
    opts = _options(negative, amplitude_bound, n_impulses, starts, seed, initial, dt)
    bands = _Bands(wn_a * (1 - b), wn_a * (1 + b), zeta_a)
    return _minimax_design(bands, wn_a, zeta_a, duration, opts, f"minimax±{b:g}")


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


def robust(modes: Params | ArrayLike, zeta: ArrayLike | None = None, *, max_duration: float,
           band: float = 0.0, n_impulses: int | Sequence[int] | None = None,
           negative: bool = False, amplitude_bound: float = 1.0, dt: float | None = None,
           starts: int = 2, seed: int = 0,
           initial: Shaper | Sequence[Shaper] | None = None) -> ShaperDesign:
    """The shaper of duration ≤ ``max_duration`` minimising the worst V over sampled modes.

    ``modes`` is a batched :class:`~sysid.params.Params` (e.g. from :func:`draw_params`;
    its arm modes come from :func:`arm_mode`) or natural frequencies ωn (M,) [rad/s] with
    damping ratios ``zeta`` (M,). With ``band`` > 0 each sample also covers ±band of its ωn.
    Otherwise as :func:`design` (the same epigraph/exchange solve, counts and ``dt``).
    """
    if isinstance(modes, Params):
        if zeta is not None:
            raise ArgumentError("zeta is taken from the parameter samples; do not pass it",
                                argument="zeta")
        wn_a, zeta_a = arm_mode(modes)
    else:
        if zeta is None:
            raise ArgumentError("robust needs zeta with natural frequencies (or pass Params)",
                                argument="zeta")
        wn_a, zeta_a = np.asarray(modes, dtype=float), np.asarray(zeta, dtype=float)
    wn_a, zeta_a = _modes_from(wn_a, zeta_a)
    b = _check_band(band, allow_zero=True)
    duration = _check_duration(max_duration)
    opts = _options(negative, amplitude_bound, n_impulses, starts, seed, initial, dt)
    bands = _Bands(wn_a * (1 - b), wn_a * (1 + b), zeta_a)
    return _minimax_design(bands, wn_a, zeta_a, duration, opts, f"robust{len(wn_a)}")


def shortest(wn: ArrayLike, zeta: ArrayLike = 0.0, *, band: float,
             vtol: float = DEFAULT_VTOL, max_duration: float | None = None,
             n_impulses: int | Sequence[int] | None = None, negative: bool = False,
             amplitude_bound: float = 1.0, dt: float | None = None, starts: int = 2,
             seed: int = 0) -> ShaperDesign:
    """The shortest shaper with V ≤ ``vtol`` over ω ∈ [1 − band, 1 + band]·ωn (SI shaper).

    Specified insensitivity I = 2·band. Solved directly: min tₙ s.t. V(ω_k, ζ_k) ≤ vtol,
    ΣA = 1, A ≥ 0 (``negative``: |A| ≤ ``amplitude_bound``), t₁ = 0 ≤ … ≤ tₙ, by SLSQP with
    jax Jacobians and the exchange of worst frequencies of :func:`design`. Impulse counts
    from 3 up to ⌊2T/Td⌋ + 2 for the cap T and the fastest mode's Td (or ``n_impulses``),
    ``starts`` starts each; the search stops when a count no longer shortens the best
    feasible shaper. ``max_duration`` caps tₙ (default 6 Td of the slowest mode); ValueError,
    with the best worst case reachable within it, if no shaper within it meets ``vtol``.

    ``dt``: the continuous optimum's times are moved onto the samples on either side of each,
    the amplitudes re-optimised (minimax), and the last sample moved one step later until the
    worst case is within ``vtol``.
    """
    wn_a, zeta_a = _modes_from(wn, zeta)
    b = _check_band(band)
    v = _check_vtol(vtol)
    opts = _options(negative, amplitude_bound, n_impulses, starts, seed, None, dt)
    started = time.perf_counter()
    periods = 2 * np.pi / (wn_a * np.sqrt(1 - zeta_a**2))
    cap = 6 * float(periods.max()) if max_duration is None else _check_duration(max_duration)
    bands = _Bands(wn_a * (1 - b), wn_a * (1 + b), zeta_a)
    rng = np.random.default_rng(opts.seed)
    tol = v * v * _PCT2 * (1 + 1e-6)
    best, runs, iterations = None, 0, 0
    n_cap = int(math.floor(2 * cap / float(periods.min()) + 1e-9)) + 2
    counts = opts.counts or list(range(3, min(max(n_cap, 3), 64) + 1))
    for n in counts:
        improved = False
        guess = min(cap, (n - 1) / 2 * float(periods.max()))
        for a0, t0 in _starts(n, guess, opts.starts, rng, [], negative=opts.lower < 0):
            solve = _exchange(bands, a0, t0, t_unit=cap, mode="shortest", vtol=v,
                              lower=opts.lower, upper=opts.upper, fixed_times=False)
            runs += 1
            iterations += solve.iterations
            if solve.worst_v2 <= tol and (best is None or solve.t[-1] < best.t[-1] * (1 - 1e-7)):
                best, improved = solve, True
        if opts.counts is None and best is not None and not improved:
            break
    if best is None:
        reach = _minimax_design(bands, wn_a, zeta_a, cap, opts, "")
        raise ArgumentError(f"no shaper of duration ≤ {cap:.6g} s keeps V ≤ {v:g} over ±{b:g} "
                            f"of the given modes (the best within it reaches "
                            f"{100 * reach.max_vibration:.4g} %): raise max_duration",
                            argument="max_duration")
    if opts.dt is not None:
        last = int(math.ceil(best.t[-1] / opts.dt - 1e-9))
        for _ in range(64):
            grid_t = _snap_times(best.t, opts.dt, last)
            if grid_t[-1] < last * opts.dt:
                grid_t = np.append(grid_t, last * opts.dt)
            a0 = _split_onto(best.a, best.t, grid_t, opts.dt)
            snapped = _exchange(bands, a0, grid_t, t_unit=max(float(grid_t[-1]), opts.dt),
                                mode="minimax", vtol=None, lower=opts.lower, upper=opts.upper,
                                fixed_times=True)
            runs += 1
            iterations += snapped.iterations
            if snapped.worst_v2 <= tol:
                best = snapped
                break
            last += 1
        else:
            raise ShapingError("could not place the shortest shaper on the dt grid")
    return _final(bands, _tidy(best.a, best.t), best, runs, iterations, started,
                  f"SI{2 * b:g}")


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
    from .model import linear_model

    lin = linear_model(params, gravity=True)
    a = np.asarray(lin.A, dtype=float)
    if a.shape != (4, 4):
        raise ArgumentError("residual_arm_vibration takes one (unbatched) parameter set",
                            argument="params")
    lam, vecs = np.linalg.eig(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        zeta = np.where(lam.imag > 1e-9 * np.maximum(np.abs(lam), 1.0),
                        -lam.real / np.abs(lam), np.inf)
    k = int(np.argmin(zeta))
    if not np.isfinite(zeta[k]):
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
        return Trajectory(t=traj.t, u=traj.u[i], x=traj.x[i])

    return ArmVibration(
        shaped_amplitude=float(amplitude[0]), unshaped_amplitude=float(amplitude[1]),
        shaped_peak=float(peak[0]), unshaped_peak=float(peak[1]), shaped_rms=float(rms[0]),
        unshaped_rms=float(rms[1]), window_start=start * dt, shaped=one(0), unshaped=one(1),
    )
