"""How a shaper fares around its mode: insensitivity, vibration bands, curves, the worst case
over a band and the excitation of higher frequencies."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ..errors import ArgumentError
from ..errors import ShapingError as ShapingError
from ..limits import check_work
from ._shapers import DEFAULT_VTOL, Shaper, _check_mode, _check_shaper, _check_vtol, _parts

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

        import scipy.optimize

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
    ``zeta`` and ``band`` broadcast, so one band per mode is allowed; ``band`` 0 for the
    modes themselves): ``(V, ω [rad/s] where it occurs)``, from the designers' fine grid
    refined by a parabola at each local maximum."""
    shaper = _check_shaper(shaper)
    bands, _, _, _ = _mode_bands(wn, zeta, band, allow_zero=True)
    om, _, v2 = _worst(np.asarray(shaper.amplitudes), np.asarray(shaper.times), bands)
    i = int(np.argmax(v2))
    return math.sqrt(max(float(v2[i]), 0.0) / _PCT2), float(om[i])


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


def _check_band(band, *, allow_zero: bool = False) -> float | np.ndarray:
    """A half-width fraction in (0, 1) ([0, 1) with ``allow_zero``): a float, or an array
    (one per mode) when ``band`` is one."""
    try:
        b = np.asarray(band, dtype=float)
    except (TypeError, ValueError):
        b = np.full(1, np.nan)
    ok = (0 <= b) & (b < 1) if allow_zero else (0 < b) & (b < 1)
    if b.size == 0 or not (np.all(np.isfinite(b)) and np.all(ok)):
        expected = "[0, 1)" if allow_zero else "(0, 1)"
        raise ArgumentError(f"band must be a half-width fraction of ωn in {expected} "
                            f"(0.2 is ±20 %), or one per mode, got {band!r}", argument="band")
    return float(b) if b.ndim == 0 else b


def _mode_bands(wn, zeta, band, *, allow_zero: bool = False
                ) -> tuple[_Bands, np.ndarray, np.ndarray, str]:
    """The design bands [1 − band, 1 + band]·ωn at ζ of the modes (``wn``, ``zeta`` and
    ``band`` broadcast together, then flattened): the bands, ωn (M,), ζ (M,) and a label of
    the band (``0.2``, or ``0.1/0.2`` per mode)."""
    wn_a, zeta_a = _modes_from(wn, zeta)
    b = _check_band(band, allow_zero=allow_zero)
    if isinstance(b, float):
        label = f"{b:g}"
    else:
        try:
            wn_b, zeta_b, b = np.broadcast_arrays(np.asarray(wn, float), np.asarray(zeta, float),
                                                  b)
        except ValueError:
            raise ArgumentError(f"band {b.tolist()} does not match the modes (wn of shape "
                                f"{np.shape(wn)})", argument="band") from None
        wn_a, zeta_a, b = wn_b.ravel(), zeta_b.ravel(), b.ravel()
        label = "/".join(f"{x:g}" for x in b)
    return _Bands(wn_a * (1 - b), wn_a * (1 + b), zeta_a), wn_a, zeta_a, label


def _check_duration(value, name: str = "max_duration") -> float:
    d = float(value)
    if not (math.isfinite(d) and d > 0):
        raise ArgumentError(f"{name} must be a positive duration in seconds, got {value!r}",
                            argument=name)
    return d


def _modes_from(wn, zeta) -> tuple[np.ndarray, np.ndarray]:
    wn_a, zeta_a = _check_mode(wn, zeta)
    wn_a, zeta_a = np.broadcast_arrays(wn_a, zeta_a)
    wn_a, zeta_a = wn_a.ravel(), zeta_a.ravel()
    if wn_a.size == 0:
        raise ArgumentError("at least one mode is needed", argument="wn")
    return wn_a, zeta_a
