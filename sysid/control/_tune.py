"""Gradient tuning of the gains (and optionally a co-designed shaper): :func:`tune`, its
:class:`TuneResult`, and the named steps it runs — build the problem, lower the settling
target, co-design, summarise."""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..errors import ArgumentError
from ..limits import MAX_STATE_SAMPLES
from ..params import Params
from ..plants import FLEXJOINT, Plant, get_plant
from ..progress import Progress, ProgressCallback
from ..shaping import Shaper
from ..zoh import discretize
from ._design import _gain_vector, lqr
from ._loop import (
    INTEGRAL_ZONE,
    LoopMetrics,
    _discretize_flat,
    _flatten_params,
    _is_real,
    _samples,
    _step_reference,
    check_choices,
    closed_loop,
    loop_metrics,
)
from ._loss import _feedforward_pair, _Limits, _tuning_loss, _unpack, use_forward_mode

_pair_of = jax.jit(_feedforward_pair, static_argnames=("n", "vmax", "delay"))
"""The pair outside the loss, compiled once per layout (op by op, each call's scan recompiled)."""

INTEGRAL_START_PER_S = 1.0
"""The integral gain's start as a multiple of the hub gain K_θ [1/s]."""

FEEDFORWARD_GAIN_START = 0.5
"""A feedforward design starts K at this fraction of the baseline: full LQR gains drag the
off-nominal plants onto the nominal x_ref (worst case 0.59 s against the bound input's
0.276 s open loop on the Ks, Jl grid)."""

FEEDFORWARD_FIRST_TARGET = 1.1
"""A feedforward design's first settling target, as a multiple of its start's time bound."""


class TuneResult(NamedTuple):
    """The outcome of :func:`tune`.

    - ``gains`` (n,): K of u = K (x_ref − x̂) for the states ``state_names`` of ``plant``
      (its spec), or (n + 1,) with the integral gain K_i last; ``shaper``: the co-designed
      or given shaper (None without one);
    - ``metrics``: :class:`LoopMetrics` of the nominal parameters on the sampled, saturated
      loop; ``worst_case``: the worst of each over ``samples`` (None without samples), and
      ``sample_metrics`` per sample;
    - ``baseline_gains``, ``baseline_metrics``, ``baseline_worst_case``: the same for the
      starting gains (continuous LQR with :func:`lqr_weights` unless ``init`` was given)
      with the starting shaper ``baseline_shaper``;
    - ``feedforward`` (N,) [V] and ``state_reference`` (N, n): the two-degree-of-freedom
      pair of a ``feedforward=True`` design (None otherwise); past their end a replay holds
      x_ref's last row and u_ff's last value (the bound's held command, 0 for a hub that
      integrates);
    - ``feasible``: every constraint met (on every sample); ``history``: the (settling target
      [s], met) pairs the search tried; ``evaluations``: loss-and-gradient evaluations;
      ``seconds``: wall time;
    - the design's settings: ``step`` [rad], ``dt`` [s], ``vmax`` [V], ``velocity``,
      ``method``, ``max_alpha_deg`` [deg], ``max_overshoot_pct`` [%].
    """

    gains: np.ndarray
    shaper: object | None
    metrics: LoopMetrics
    worst_case: LoopMetrics | None
    sample_metrics: LoopMetrics | None
    baseline_gains: np.ndarray
    baseline_metrics: LoopMetrics
    baseline_worst_case: LoopMetrics | None
    feasible: bool
    history: list
    evaluations: int
    seconds: float
    baseline_shaper: object | None = None
    plant: str = "flexjoint"
    state_names: tuple[str, ...] = FLEXJOINT.state_names
    step: float = math.nan
    dt: float = math.nan
    vmax: float = math.nan
    velocity: str = "exact"
    method: str = "zoh"
    max_alpha_deg: float = math.nan
    max_overshoot_pct: float = math.nan
    integral_zone: float = math.inf
    feedforward: np.ndarray | None = None
    state_reference: np.ndarray | None = None

    def reasons(self) -> list[str]:
        """Why the design is infeasible (empty when ``feasible``): each constraint the
        worst case over the samples (the nominal metrics without samples) misses, and by
        how much."""
        if self.feasible:
            return []
        measured = self.metrics if self.worst_case is None else self.worst_case
        where = "" if self.worst_case is None else "worst case over the samples: "
        found = shortfalls(measured, max_alpha_deg=self.max_alpha_deg,
                           max_overshoot_pct=self.max_overshoot_pct)
        return [where + text for text in found] or [
            "no solve of the search met the constraints on the design set"]

    def to_dict(self, *, params: str | None = None, robust: dict | None = None,
                bound=None) -> dict:
        """The design as JSON-ready data (what ``sysid tune --json`` writes): the gains and
        the law, the settings, the shaper, the metrics (nominal and worst case) of the
        design and of the LQR baseline, feasibility and the limits. ``params`` labels the
        parameter set and ``robust`` records the grid spreads the samples came from (the
        result knows neither). A plant other than ``flexjoint`` adds ``plant`` (its spec)
        and ``states`` (the order of K). ``bound``, a :class:`~sysid.control.TimeBound` of
        the same move, adds ``bound`` {settling_s, plants, seconds} and ``bound_ratio``
        {nominal, worst_case}: each settling time as a multiple of it (null where either is
        not finite)."""
        from .. import __version__

        def metrics(m):
            return None if m is None else m.to_dict()

        def shaper(s):
            return None if s is None else s.to_dict()

        size = len(self.state_names)
        document = {"K": [float(v) for v in self.gains[:size]], "law": "u = K (x_ref - x)"}
        if len(self.gains) > size:
            document.update(Ki=float(self.gains[size]),
                            integral_zone_deg=math.degrees(self.integral_zone),
                            law="u = K (x_ref - x) + Ki * sum(dt * (theta_ref - theta)), "
                                "summed while |theta_ref - theta| <= integral_zone_deg")
        if self.plant != FLEXJOINT.spec:
            document.update(plant=self.plant, states=list(self.state_names))
        if self.feedforward is not None:
            document["law"] = document["law"].replace("u = K", "u = u_ff + K")
            document.update(u_ff=[float(v) for v in self.feedforward],
                            x_ref=[[float(v) for v in row] for row in self.state_reference])
        document.update({
            "dt": self.dt, "vmax": self.vmax,
            "shaper": shaper(self.shaper),
            "metrics": metrics(self.metrics),
            "worst_case": metrics(self.worst_case),
            "baseline_lqr": {"K": [float(v) for v in self.baseline_gains],
                             "shaper": shaper(self.baseline_shaper),
                             "metrics": metrics(self.baseline_metrics),
                             "worst_case": metrics(self.baseline_worst_case)},
            "feasible": bool(self.feasible),
            "verdict": "feasible" if self.feasible else "infeasible",
            "reasons": self.reasons(),
            "step_deg": round(math.degrees(self.step), 12), "velocity": self.velocity,
            "method": self.method,
            "robust": None if robust is None else dict(robust),
            "limits": {"max_alpha_deg": self.max_alpha_deg,
                       "max_overshoot_pct": self.max_overshoot_pct},
            "params": params, "seconds": self.seconds, "sysid_version": __version__,
        })
        if bound is not None:
            def ratio(m):
                value = None if m is None else bound.ratio(float(m.tip_settling_s))
                return None if value is None or not math.isfinite(value) else value

            document["bound"] = {key: bound.to_dict()[key]
                                 for key in ("settling_s", "plants", "seconds")}
            document["bound_ratio"] = {"nominal": ratio(self.metrics),
                                       "worst_case": ratio(self.worst_case)}
        return document


def _meets(m: LoopMetrics, *, max_alpha_deg, max_overshoot_pct) -> bool:
    return not shortfalls(m, max_alpha_deg=max_alpha_deg, max_overshoot_pct=max_overshoot_pct)


def _figure(value: float, unit: str) -> str:
    """``0.43 deg``, or ``not finite`` (never a printed NaN)."""
    return f"{value:.4g} {unit}" if math.isfinite(value) else "not finite"


def shortfalls(m: LoopMetrics, *, max_alpha_deg: float, max_overshoot_pct: float
               ) -> list[str]:
    """Which constraint the unbatched metrics ``m`` miss and by how much, one phrase each
    (empty when all are met): the tip never settling within the horizon, the tip overshoot
    above ``max_overshoot_pct`` [%], the |α| peak above ``max_alpha_deg`` [deg]."""
    out = []
    if not math.isfinite(float(m.tip_settling_s)):
        out.append("the tip does not settle within the horizon")
    overshoot, alpha = float(m.tip_overshoot_pct), float(m.max_alpha_deg)
    if not overshoot <= max_overshoot_pct:
        out.append(f"tip overshoot {_figure(overshoot, '%')} > max_overshoot_pct "
                   f"{max_overshoot_pct:g} %")
    if not alpha <= max_alpha_deg:
        out.append(f"|alpha| peak {_figure(alpha, 'deg')} > max_alpha_deg {max_alpha_deg:g} "
                   "deg")
    return out


class _Problem(NamedTuple):
    """One tuning problem, built once by :func:`_tuning_problem`."""

    plant: Plant
    params: Params  # the nominal set
    samples: Params | None  # the robust set, or None
    design_set: Params  # the set designed on, every field flattened to (B,) floats
    n: int  # time samples of the horizon
    k0: np.ndarray  # the baseline gains (n_states,)
    scale: Array  # (n_states [+ 1],): K = z[:len(scale)] · scale, the start at z = 1
    ad: Array  # (B, n_states, n_states) ZOH matrices of the design set
    bd: Array  # (B, n_states)
    limits: _Limits
    constraints: dict  # max_alpha_deg, max_overshoot_pct: what a measured design must meet
    step: float  # rad
    dt: float  # s
    vmax: float  # V
    horizon: float  # s
    settle_band: float  # fraction of the step
    velocity: str
    method: str
    substeps: int  # fixed Tsit5 steps per sample in the gradient (1 for zoh)
    integral_zone: float  # rad, the hub error within which the integral runs
    feedforward: tuple | None = None  # nominal (Ad, Bd, u0, hold) of the 2-DOF pair
    feedforward_start: np.ndarray | None = None  # (M,) the bound's input over vmax
    delay: int = 0  # samples, the command's delay (the design set shares it)
    bound: float = math.nan  # s, the feedforward start's time bound


class _Tally:
    """What a tune counts as it goes: loss-and-gradient ``evaluations`` and the
    (target, met) ``history`` of its solves."""

    def __init__(self) -> None:
        self.evaluations = 0
        self.history: list[tuple[float, bool]] = []
        self.best_z: np.ndarray | None = None  # the chosen optimisation vector


def _check_tune_arguments(*, step, horizon, max_alpha_deg, max_overshoot_pct, tolerance, dt,
                          vmax, settle_band, stability_margin, velocity, method,
                          design_substeps, co_design, shaper,
                          integral_zone=INTEGRAL_ZONE, feedforward=False) -> None:
    """Raise :class:`~sysid.ArgumentError` naming the first bad argument of :func:`tune`."""
    if not (_is_real(step) and math.isfinite(step) and step != 0):
        raise ArgumentError(f"step must be a non-zero number of rad, got {step}",
                            argument="step")
    for name, value in (("horizon", horizon), ("max_alpha_deg", max_alpha_deg),
                        ("max_overshoot_pct", max_overshoot_pct), ("tolerance", tolerance),
                        ("dt", dt), ("vmax", vmax)):
        if not (_is_real(value) and math.isfinite(value) and value > 0):
            raise ArgumentError(f"{name} must be positive, got {value}", argument=name)
    if not 0 < settle_band < 1:
        raise ArgumentError(f"settle_band must be a fraction in (0, 1), got {settle_band}",
                            argument="settle_band")
    if not stability_margin >= 0:
        raise ArgumentError(f"stability_margin must be >= 0, got {stability_margin}",
                            argument="stability_margin")
    check_choices(method=method, velocity=velocity)
    if not (isinstance(design_substeps, int) and design_substeps >= 1):
        raise ArgumentError(f"design_substeps must be an integer >= 1, got {design_substeps!r}",
                            argument="design_substeps")
    if co_design and shaper is None:
        raise ArgumentError("co_design needs a starting shaper", argument="shaper")
    if feedforward and shaper is not None:
        raise ArgumentError("feedforward replaces the reference shaper: give one or the other",
                            argument="feedforward")
    if not (_is_real(integral_zone) and integral_zone > 0):
        raise ArgumentError(f"integral_zone must be a positive number of radians (inf for "
                            f"always), got {integral_zone!r}", argument="integral_zone")


def _tuning_problem(params: Params, samples: Params | None, plant: Plant,
                    init: ArrayLike | None, *, step, dt, vmax, horizon, settle_band,
                    max_alpha_deg, max_overshoot_pct, stability_margin, velocity, method,
                    design_substeps, max_samples, integral=False,
                    integral_zone=INTEGRAL_ZONE, feedforward=False) -> _Problem:
    """Build the problem: the design set flattened, the horizon's sample count (refused past
    ``max_samples`` state samples), the starting gains and their scale, the design set's
    ZOH matrices and the constraint limits (with their 5 % margin)."""
    plant.check_params(params)
    if samples is not None:
        plant.check_params(samples, source="samples")
    design_set, _ = _flatten_params(params if samples is None else samples,
                                    jnp.result_type(float))
    plants = int(jax.tree.leaves(design_set)[0].shape[0]) if jax.tree.leaves(design_set) else 1
    n = _samples(horizon, dt, name="horizon", per_sample=plant.n_states * plants,
                 max_samples=max_samples, what=f"a tuning loop over {plants} plant(s)")
    k0 = lqr(params, plant=plant) if init is None else _gain_vector(init, plant, "init")
    scale = np.where(np.abs(k0) > 1e-6, k0, 1.0)
    if integral:  # start K_i at K_θ · 1 s⁻¹: an integral time of a second
        scale = np.append(scale, k0[plant.hub_position] * INTEGRAL_START_PER_S)
    ad, bd = _discretize_flat(design_set, dt, plant)
    nominal = start = None
    bound = math.nan
    if feedforward:
        nominal, start, bound = _feedforward_start(
            params, samples, plant, step=step, dt=dt, vmax=vmax, n=n, settle_band=settle_band,
            max_overshoot_pct=max_overshoot_pct, max_alpha_deg=max_alpha_deg,
            max_samples=max_samples)
    return _Problem(
        plant=plant, params=params, samples=samples, design_set=design_set, n=n, k0=k0,
        scale=jnp.asarray(scale), ad=ad, bd=bd,
        limits=_Limits(band=0.95 * settle_band * abs(step),
                       overshoot=0.95 * max_overshoot_pct / 100 * abs(step),
                       alpha=math.radians(0.99 * max_alpha_deg),
                       rho=math.exp(-stability_margin * dt)),
        constraints=dict(max_alpha_deg=max_alpha_deg, max_overshoot_pct=max_overshoot_pct),
        step=float(step), dt=float(dt), vmax=float(vmax), horizon=float(horizon),
        settle_band=float(settle_band), velocity=velocity, method=method,
        substeps=1 if method == "zoh" else design_substeps,
        integral_zone=float(integral_zone), feedforward=nominal, feedforward_start=start,
        delay=int(params.delay), bound=float(bound))


def _feedforward_start(params, samples, plant, *, step, dt, vmax, n, settle_band,
                       max_overshoot_pct, max_alpha_deg, max_samples):
    """The nominal model (Ad, Bd, u0, hold) of the 2-DOF pair and the feedforward's start:
    the time bound's input for the design set (one input shared by the samples), with 5 %
    margins on the band and the overshoot and 2 % on |α|, over vmax (M,)."""
    from ._bound import time_bound

    bound = time_bound(params if samples is None else samples, plant=plant, step=step,
                       dt=dt, vmax=vmax, band=0.95 * settle_band,
                       max_overshoot=0.95 * max_overshoot_pct / 100,
                       max_alpha=math.radians(0.98 * max_alpha_deg), max_samples=max_samples)
    if math.isfinite(bound.settling_s):
        start, hold = np.asarray(bound.u, float)[:n] / vmax, bound.u_hold
    else:
        start, hold = np.zeros(min(n, math.ceil(0.5 / dt))), 0.0
    ad, bd = (jnp.asarray(m) for m in discretize(params, dt, plant=plant))
    dtype = jnp.result_type(float)
    return ((ad, bd, jnp.asarray(params.u0, dtype), jnp.asarray(hold, dtype)), start,
            bound.settling_s)


def _pair(problem: _Problem, z):
    """The design's (u_ff (N,), x_ref (N, n)) from the optimisation vector, or None."""
    if problem.feedforward is None:
        return None
    size = problem.feedforward_start.size
    return _pair_of(jnp.asarray(z)[len(z) - size:], problem.feedforward, n=problem.n,
                    vmax=problem.vmax, delay=problem.delay)


def _measure(problem: _Problem, gains, shaper, where: Params, pair=None) -> LoopMetrics:
    """Metrics of a design on the parameters ``where``, by :func:`closed_loop`'s checked
    solver (not the fixed steps the gradient goes through)."""
    reference = _step_reference(problem.step, problem.n, problem.dt, shaper)
    extra = {} if pair is None else dict(feedforward=pair[0], state_reference=pair[1])
    loop = closed_loop(where, gains, reference, plant=problem.plant, dt=problem.dt,
                       vmax=problem.vmax, method=problem.method, velocity=problem.velocity,
                       integral_zone=problem.integral_zone, **extra)
    return loop_metrics(loop, settle_band=problem.settle_band)


def _measure_nominal_and_samples(problem: _Problem, gains, shaper, pair
                                 ) -> tuple[LoopMetrics, LoopMetrics | None]:
    """The metrics on the nominal parameters and on the samples (None without them), from
    one loop over both, flattened like the design set so that the search's compiled loop
    is reused where the set is the nominal alone."""
    nominal, _ = _flatten_params(problem.params, jnp.result_type(float))
    where = nominal
    if problem.samples is not None:
        where = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nominal, problem.design_set)
    metrics = _measure(problem, gains, shaper, where, pair)
    first = jax.tree.map(lambda v: v[0], metrics)
    if problem.samples is None:
        return first, None
    _, batch = _flatten_params(problem.samples)
    return first, jax.tree.map(lambda v: v[1:].reshape(batch), metrics)


def _design_objective(problem: _Problem, fixed, co_design: bool, n_impulses: int,
                      tally: _Tally):
    """The L-BFGS objective ``f(z, target) -> (loss, gradient)`` in numpy, counting
    evaluations in ``tally``."""
    plants = int(problem.bd.shape[0])

    def objective(z, target):
        tally.evaluations += 1
        value, gradient = _tuning_loss(
            jnp.asarray(z), target, problem.design_set, problem.scale, fixed, problem.step,
            problem.limits, problem.ad, problem.bd, plant=problem.plant, n=problem.n,
            dt=problem.dt, vmax=problem.vmax, velocity=problem.velocity, co_design=co_design,
            n_impulses=n_impulses, method=problem.method, substeps=problem.substeps,
            integral_zone=problem.integral_zone, nominal=problem.feedforward,
            ff_length=0 if problem.feedforward is None else problem.feedforward_start.size,
            ff_delay=problem.delay,
            forward_mode=use_forward_mode(method=problem.method, plants=plants, size=len(z)))
        return float(value), np.asarray(gradient, float)

    return objective


def _report(progress: ProgressCallback | None, tally: _Tally, target: float, met: bool,
            measured: LoopMetrics, constraints: dict, loss: float) -> None:
    """Send one :class:`~sysid.progress.Progress` of stage ``"target"`` (after a solve).
    Its message names the target, the measured settling time and each constraint missed
    (no evaluation count: a repeated outcome repeats the message word for word)."""
    if progress is None:
        return
    settling = float(measured.tip_settling_s)
    missed = shortfalls(measured, **constraints)
    if met:
        text = f"met (measured {settling:.4f} s)"
    elif missed:
        text = "missed: " + "; ".join(missed)
    else:
        text = f"missed: the tip settles in {settling:.4f} s"
    progress(Progress(
        task="tune", stage="target", iteration=len(tally.history), loss=float(loss),
        detail={"target": float(target), "met": bool(met), "settling": settling,
                "evaluations": tally.evaluations},
        message=f"settling target {target:.4f} s {text}"))


def _lower_the_target(problem: _Problem, z, base_shaper, co_design: bool, tally: _Tally, *,
                      max_rounds: int, tolerance: float, progress: ProgressCallback | None):
    """The settling-target search from the optimisation vector ``z``: for each target T an
    L-BFGS solve of the violations; a solve that meets the constraints is kept when it
    settles faster than the best so far; T is lowered by 10 % after a success and bisected
    after a failure (relaxed by 30 % while nothing is feasible). Returns ((gains (n,),
    shaper or None), the best measured worst-case metrics or None)."""
    n_imp = 0 if base_shaper is None else int(np.asarray(base_shaper.amplitudes).size)
    fixed = None if base_shaper is None else (jnp.asarray(base_shaper.amplitudes),
                                              jnp.asarray(base_shaper.times))
    objective = _design_objective(problem, fixed, co_design, n_imp, tally)

    def decode(zz):
        gains, sh = _unpack(jnp.asarray(zz), problem.scale, fixed, co_design, n_imp)
        return np.asarray(gains), None if sh is None else Shaper(*map(np.asarray, sh))

    def measure(zz):
        return _measure(problem, *decode(zz), problem.design_set, _pair(problem, zz)).worst()

    horizon = problem.horizon
    m = measure(z)
    best_z, best = (z, m) if _meets(m, **problem.constraints) else (None, None)
    upper = float(m.tip_settling_s) if best is not None else None
    lower = 0.0
    target = 0.9 * upper if upper is not None else 0.5 * horizon
    if math.isfinite(problem.bound):  # a feedforward design starts just above its bound
        target = min(target, FEEDFORWARD_FIRST_TARGET * problem.bound)
    candidate = z
    import scipy.optimize

    for _ in range(max_rounds):
        res = scipy.optimize.minimize(objective, z if best_z is None else best_z,
                                      args=(target,), jac=True, method="L-BFGS-B",
                                      options={"maxiter": 300})
        candidate = res.x
        m = measure(candidate)
        usable = _meets(m, **problem.constraints)
        ok = usable and float(m.tip_settling_s) <= target + 1e-12
        tally.history.append((float(target), ok))
        _report(progress, tally, target, ok, m, problem.constraints, res.fun)
        improved = usable and (best is None or m.tip_settling_s < best.tip_settling_s)
        if improved:
            best_z, best = candidate, m  # an improvement even when it missed the target
            upper = float(m.tip_settling_s)
        if not ok and improved and upper - lower >= tolerance:
            # a near miss that still beat the best: keep lowering, by bisection once the
            # failures so far bracket the best closely
            target = max(0.9 * upper, 0.5 * (lower + upper))
            continue
        if not ok:
            lower = max(lower, float(target))
            if upper is None:  # nothing feasible yet: relax the target
                target = min(0.8 * horizon, 1.3 * target)
                lower = 0.0
                continue
        if upper - lower < tolerance:
            break
        target = max(0.9 * upper, 0.5 * (lower + upper)) if ok else 0.5 * (lower + upper)
    chosen = candidate if best_z is None else best_z
    tally.best_z = np.asarray(chosen)
    return decode(chosen), best


def _shaper_start(gains_z, shaper, transparent: bool = False) -> np.ndarray:
    """The optimisation vector of gains ``gains_z`` (n,) and ``shaper`` (or, ``transparent``,
    a copy whose first impulse carries nearly all the weight)."""
    a = np.clip(np.asarray(shaper.amplitudes, float), 1e-3, None)
    if transparent:
        a = np.r_[1.0, np.full(a.size - 1, 0.02)]
    gaps = np.maximum(np.diff(np.asarray(shaper.times, float)), 1e-3)
    return np.concatenate([gains_z, np.log(a / a.sum()), gaps + np.log(-np.expm1(-gaps))])


def _co_design(problem: _Problem, shaper, tally: _Tally, **search):
    """Gains and shaper optimised together from two starts — the given shaper with the
    starting gains, and a nearly transparent copy with the gains tuned alone — the faster
    feasible one kept (so the co-design is never worse than tuning K alone)."""
    ones = np.ones(problem.scale.shape[0])
    (k_alone, _), _ = _lower_the_target(problem, ones, None, False, tally, **search)
    runs = [_lower_the_target(problem, _shaper_start(ones, shaper), shaper, True, tally,
                              **search),
            _lower_the_target(problem, _shaper_start(k_alone / np.asarray(problem.scale),
                                                     shaper, transparent=True),
                              shaper, True, tally, **search)]
    feasible_runs = [r for r in runs if r[1] is not None]
    return min(feasible_runs or runs, key=lambda r: float(
        r[1].tip_settling_s) if r[1] is not None else math.inf)


def _summarise(problem: _Problem, gains, impulses, shaper, co_design: bool, best, tally: _Tally,
               seconds: float) -> TuneResult:
    """Measure the design and the baseline, nominal and over the samples, as a
    :class:`TuneResult`."""
    gains = np.asarray(gains, float)
    result_shaper = shaper
    if impulses is not None and co_design:
        result_shaper = Shaper(np.asarray(impulses.amplitudes, float),
                               np.asarray(impulses.times, float), name="co-designed")
    pair = None if tally.best_z is None else _pair(problem, tally.best_z)
    nominal, per = _measure_nominal_and_samples(problem, gains, result_shaper, pair)
    step_pair = None
    if pair is not None:  # the step law as a pair, so that it runs the design's compiled loop
        reference = _step_reference(problem.step, problem.n, problem.dt, shaper)
        hub = jnp.zeros((problem.n, problem.plant.n_states), reference.dtype)
        step_pair = (jnp.zeros_like(reference), hub.at[:, problem.plant.hub_position].set(
            reference))
    base_gains = np.zeros(gains.size)  # K_i = 0 where the design integrates: the same law,
    base_gains[:problem.k0.size] = problem.k0  # through the design's compiled loop
    base_nominal, base_per = _measure_nominal_and_samples(problem, base_gains, shaper,
                                                          step_pair)
    worst = None if per is None else per.worst()
    base_worst = None if base_per is None else base_per.worst()
    return TuneResult(
        gains, result_shaper, nominal, worst, per, problem.k0, base_nominal, base_worst,
        best is not None, tally.history, tally.evaluations, seconds, baseline_shaper=shaper,
        plant=problem.plant.spec, state_names=problem.plant.state_names, step=problem.step,
        dt=problem.dt, vmax=problem.vmax, velocity=problem.velocity, method=problem.method,
        max_alpha_deg=problem.constraints["max_alpha_deg"],
        max_overshoot_pct=problem.constraints["max_overshoot_pct"],
        integral_zone=problem.integral_zone,
        feedforward=None if pair is None else np.asarray(pair[0], float),
        state_reference=None if pair is None else np.asarray(pair[1], float))


def tune(
    params: Params,
    *,
    plant: str | Plant | None = None,
    samples: Params | None = None,
    step: float = math.radians(20.0),
    dt: float = 0.002,
    vmax: float = 10.0,
    horizon: float = 1.5,
    settle_band: float = 0.02,
    max_alpha_deg: float = 3.0,
    max_overshoot_pct: float = 2.0,
    stability_margin: float = 3.0,
    velocity: str = "exact",
    method: str = "zoh",
    design_substeps: int = 4,
    init: ArrayLike | None = None,
    shaper=None,
    co_design: bool = False,
    integral: bool = False,
    integral_zone: float = INTEGRAL_ZONE,
    feedforward: bool = False,
    max_rounds: int = 24,
    tolerance: float = 0.002,
    progress: ProgressCallback | None = None,
    max_samples: float = MAX_STATE_SAMPLES,
) -> TuneResult:
    """Tune K (n,) by gradient descent for the fastest tip settling under the constraints.

    ``plant`` is the model structure (default ``"flexjoint"``); the tip and the deflection
    are its ``"tip"`` and ``"alpha"`` outputs (:class:`ClosedLoop`). The loop is simulated
    as the rig runs it (sampled at ``dt`` [s], ZOH, clipped to ±``vmax`` [V], the input
    delay and bias of the parameters, ``velocity`` exact or filtered), for a hub step of
    ``step`` rad over ``horizon`` s, on the linear plant (``method="zoh"``) or with
    ``method="ode"`` on the nonlinear one (gravity, hub Coulomb friction; the gradients then
    go through ``design_substeps`` fixed Tsit5 steps per sample, and every measured metric
    through :func:`closed_loop`'s checked solver). Constraints: max |α| ≤
    ``max_alpha_deg``, tip overshoot ≤ ``max_overshoot_pct``, every pole of the sampled
    linear loop (with its delay line) inside |z| ≤ e^{−σ dt} (σ = ``stability_margin``
    1/s). With ``samples`` (a batched :class:`~sysid.params.Params`, e.g.
    :func:`grid_samples` or draws from a fit's covariance) they must hold on every sample
    and the settling time minimised is the worst one: the minimax, in epigraph form.

    The steps: build the problem (:func:`_tuning_problem`: design set, starting gains —
    ``init`` or :func:`lqr` with :func:`lqr_weights` — limits), lower the settling target
    (:func:`_lower_the_target`), optionally co-design the shaper (:func:`_co_design`), and
    summarise (:func:`_summarise`). For each target T, L-BFGS (jax gradients through the
    loop) minimises the squared violations of the tip band ±``settle_band`` after T and of
    the constraints (with a 5 % margin). A solve whose measured metrics meet the
    constraints on every sample is kept when it settles faster than the best so far; T is
    lowered by 10 % after a success and bisected after a failure, until the bracket is
    below ``tolerance`` s or after ``max_rounds`` solves. A ``shaper`` (a
    :class:`~sysid.shaping.Shaper`) shapes the reference; with ``co_design`` its amplitudes
    and times are optimised with K (non-negative, summing to 1), from two starts: the given
    shaper with the initial gains, and a nearly transparent copy of it with the gains tuned
    without a shaper — so the co-design is never worse than tuning K alone.

    With ``integral`` the law adds integral action on the hub error (the last of n + 1
    gains, K_i [V/(rad s)], with conditional-integration anti-windup; :func:`closed_loop`),
    started at K_θ·1 s⁻¹ and tuned with K; the stability margin then covers the
    integrator's pole too. It matters where the plant resists a constant offset, e.g. hub
    Coulomb friction (``method="ode"``) or a voltage bias; the baseline stays LQR without it.

    With ``feedforward`` the law has two degrees of freedom, u_k = clip(u_ff,k + K (x_ref,k −
    x̂_k)): u_ff (the first 0.5 s or more of the horizon's commands, each within ±vmax) is
    optimised with K, and x_ref is always the nominal model's response to it, so the pair is
    consistent. It starts from :func:`~sysid.control.time_bound`'s input for the design set
    (one input shared by the samples) with small margins, so the design begins near the
    physical limit and the search shapes the feedback around it. Not with a shaper.

    ``progress`` receives a :class:`~sysid.progress.Progress` after each solve (task
    ``"tune"``, stage ``"target"``, ``iteration`` the solve's number, ``loss`` the solve's
    final objective, ``detail`` {target [s], met, settling [s] (measured, NaN if it does
    not settle), evaluations (so far)}; its ``message`` names the constraints missed
    (:func:`shortfalls`) and repeats word for word when the outcome does). A horizon
    whose loop over the design set would need more than ``max_samples`` state samples
    (time samples × plants × n) is refused before any work
    (:class:`~sysid.WorkLimitError`, argument ``"horizon/dt"``).
    """
    start_time = time.perf_counter()
    plant = get_plant(plant)
    _check_tune_arguments(step=step, horizon=horizon, max_alpha_deg=max_alpha_deg,
                          max_overshoot_pct=max_overshoot_pct, tolerance=tolerance, dt=dt,
                          vmax=vmax, settle_band=settle_band, stability_margin=stability_margin,
                          velocity=velocity, method=method, design_substeps=design_substeps,
                          co_design=co_design, shaper=shaper, integral_zone=integral_zone,
                          feedforward=feedforward)
    problem = _tuning_problem(params, samples, plant, init, step=step, dt=dt, vmax=vmax,
                              horizon=horizon, settle_band=settle_band,
                              max_alpha_deg=max_alpha_deg, max_overshoot_pct=max_overshoot_pct,
                              stability_margin=stability_margin, velocity=velocity,
                              method=method, design_substeps=design_substeps,
                              max_samples=max_samples, integral=bool(integral),
                              integral_zone=integral_zone, feedforward=bool(feedforward))
    tally = _Tally()
    search = dict(max_rounds=max_rounds, tolerance=tolerance, progress=progress)
    if shaper is None or not co_design:
        start = np.ones(problem.scale.shape[0])
        if problem.feedforward is not None:
            start = np.concatenate([FEEDFORWARD_GAIN_START * start,
                                    problem.feedforward_start])
        (gains, impulses), best = _lower_the_target(problem, start, shaper,
                                                    False, tally, **search)
    else:
        (gains, impulses), best = _co_design(problem, shaper, tally, **search)
    return _summarise(problem, gains, impulses, shaper, co_design, best, tally,
                      time.perf_counter() - start_time)
