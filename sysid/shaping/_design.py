"""Gradient-based shaper design: the epigraph minimax over frequency bands or sampled modes
(:func:`design`, :func:`robust`) and the shortest shaper of a given insensitivity
(:func:`shortest`), solved by SLSQP with jax derivatives and an exchange of worst frequencies."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ..errors import ArgumentError
from ..errors import ShapingError as ShapingError
from ..params import Params
from ..plants import Plant
from ._plant import oscillatory_modes
from ._shapers import DEFAULT_VTOL, Shaper, _check_shaper, _check_vtol
from ._vibration import (
    _PCT2,
    _Bands,
    _check_band,
    _check_duration,
    _mode_bands,
    _pad,
    _v2_jac,
    _v2_only,
    _worst,
)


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
    import scipy.optimize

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


def _check_counts(n_impulses) -> list[int] | None:
    if n_impulses is None:
        return None
    counts = [n_impulses] if isinstance(n_impulses, int | np.integer) else list(n_impulses)
    if not counts or any(not isinstance(c, int | np.integer) or c < 2 or c > 64
                         for c in counts):
        raise ArgumentError(f"n_impulses must be an integer (or integers) in [2, 64], "
                            f"got {n_impulses!r}", argument="n_impulses")
    return sorted({int(c) for c in counts})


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
    multi-mode shaping, e.g. :func:`oscillatory_modes` of a ``flexlink:2`` set) contributes
    the band ω ∈ [1 − band, 1 + band]·ωn at its ζ (``band`` one fraction, or one per mode),
    and the worst V over all of them is minimised. Solved as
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
    bands, wn_a, zeta_a, label = _mode_bands(wn, zeta, band)
    duration = _check_duration(max_duration)
    opts = _options(negative, amplitude_bound, n_impulses, starts, seed, initial, dt)
    return _minimax_design(bands, wn_a, zeta_a, duration, opts, f"minimax±{label}")


def robust(modes: Params | ArrayLike, zeta: ArrayLike | None = None, *, max_duration: float,
           band: float = 0.0, n_impulses: int | Sequence[int] | None = None,
           negative: bool = False, amplitude_bound: float = 1.0, dt: float | None = None,
           starts: int = 2, seed: int = 0,
           initial: Shaper | Sequence[Shaper] | None = None,
           plant: str | Plant | None = None) -> ShaperDesign:
    """The shaper of duration ≤ ``max_duration`` [s] minimising the worst V over sampled
    modes.

    ``modes`` is a (batched) :class:`~sysid.params.Params` (e.g. from :func:`draw_params`)
    of ``plant`` (default ``flexjoint``): every oscillatory mode of every sample, from
    :func:`oscillatory_modes` (M samples × K modes: both link modes of ``flexlink:2``), is a
    design point; or natural frequencies ωn (M,) [rad/s] with damping ratios ``zeta`` (M,).
    With ``band`` > 0 each point also covers ±band of its ωn. Otherwise as :func:`design`
    (the same epigraph/exchange solve, counts and ``dt``).
    """
    if isinstance(modes, Params):
        if zeta is not None:
            raise ArgumentError("zeta is taken from the parameter samples; do not pass it",
                                argument="zeta")
        wn_a, zeta_a = oscillatory_modes(modes, plant=plant)
    elif plant is not None:
        raise ArgumentError("plant= applies when modes is a Params", argument="plant")
    else:
        if zeta is None:
            raise ArgumentError("robust needs zeta with natural frequencies (or pass Params)",
                                argument="zeta")
        wn_a, zeta_a = np.asarray(modes, dtype=float), np.asarray(zeta, dtype=float)
    bands, wn_a, zeta_a, _ = _mode_bands(wn_a, zeta_a, band, allow_zero=True)
    duration = _check_duration(max_duration)
    opts = _options(negative, amplitude_bound, n_impulses, starts, seed, initial, dt)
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
    bands, wn_a, zeta_a, label = _mode_bands(wn, zeta, band)
    v = _check_vtol(vtol)
    opts = _options(negative, amplitude_bound, n_impulses, starts, seed, None, dt)
    started = time.perf_counter()
    periods = 2 * np.pi / (wn_a * np.sqrt(1 - zeta_a**2))
    cap = 6 * float(periods.max()) if max_duration is None else _check_duration(max_duration)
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
        raise ArgumentError(f"no shaper of duration ≤ {cap:.6g} s keeps V ≤ {v:g} over ±{label} "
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
                  "SI" + "/".join(f"{2 * x:g}" for x in np.atleast_1d(_check_band(band))))
