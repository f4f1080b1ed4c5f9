"""The shaper container, residual vibration, the closed forms and the exact (Newton) solves
of the EI family."""

from __future__ import annotations

import json
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..errors import ArgumentError
from ..errors import ShapingError as ShapingError

DEFAULT_VTOL = 0.05
"""Default vibration tolerance (5 %) of :func:`ei`, :func:`ei2`, :func:`insensitivity` and
:func:`shortest`."""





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


_PER_MODE = {"zv": zv, "zvd": zvd, "zvdd": zvdd, "ei": ei, "ei2": ei2, "umzv": umzv}
"""The single-mode constructors :func:`multimode` convolves, by kind."""


def multimode(wn: ArrayLike, zeta: ArrayLike = 0.0, *, kind: str = "zvd",
              vtol: float = DEFAULT_VTOL) -> Shaper:
    """The multi-mode shaper of the modes (``wn`` (K,) [rad/s], ``zeta`` (K,) or scalar):
    one single-mode shaper of ``kind`` per mode, convolved (:func:`convolve`).

    ``kind`` is ``"zv"``, ``"zvd"``, ``"zvdd"``, ``"ei"``, ``"ei2"`` (with ``vtol``) or
    ``"umzv"``. V vanishes (ZV family, UM-ZV) or stays within ``vtol`` (EI family) at every
    mode, since the residual vibration of a convolution is the product of its factors' (each
    ≤ 1 for a positive shaper); the duration is the sum of the per-mode durations. For the
    shortest train with a worst case over all modes' bands, use :func:`design` with the same
    ``wn`` and ``zeta`` (for example started from this shaper, ``initial=``).
    """
    if kind not in _PER_MODE:
        raise ArgumentError(f"kind must be one of {', '.join(_PER_MODE)}, got {kind!r}",
                            argument="kind")
    wn_a, zeta_a = _check_mode(wn, zeta)
    wn_a, zeta_a = np.broadcast_arrays(wn_a, zeta_a)
    if wn_a.size == 0:
        raise ArgumentError("multimode needs at least one mode", argument="wn")
    options = {"vtol": vtol} if kind in ("ei", "ei2") else {}
    return convolve(*(_PER_MODE[kind](float(w), float(z), **options)
                      for w, z in zip(wn_a.ravel(), zeta_a.ravel(), strict=True)))
