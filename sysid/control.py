r"""Full-state feedback as the rig runs it: a sampled, saturated loop, and its baselines.

The law is u_k = clip(K (x_ref,k − x̂_k), −vmax, vmax) with x_ref,k = [θ_ref,k, 0, 0, 0],
computed at each sample t_k = k·dt and held until t_{k+1} (zero-order hold). x̂_k is the
state, or with ``velocity="filtered"`` the measured angles and their rates from the rig's
"dirty derivative": a second-order high-pass ω_c² s / (s² + 2ζ ω_c s + ω_c²) on θ and α
(MODEL.md §8), discretised exactly for a held input, so the rate estimate at t_k has seen the
angles up to t_{k−1}. The plant is the exact ZOH discretisation of the linear model, or the
nonlinear model integrated with diffrax's Tsit5 tableau (fixed sub-steps per sample, each
step's embedded error estimate checked). Everything is jit-, vmap- and grad-compatible and
batched over parameter samples and gains.

MODEL.md writes u = −K x; with x_ref = 0 that is the same K.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
from jax import Array
from jax.typing import ArrayLike

from .analysis import step_metrics
from .errors import ArgumentError, ParamsError, WorkLimitError
from .limits import MAX_GRID_PLANTS, MAX_STATE_SAMPLES, check_work
from .model import COULOMB_SMOOTHING, least_damped_pair, linear_model
from .params import PARAM_NAMES, Params
from .plants import FLEXJOINT
from .shaping import Shaper, shape_command
from .simulate import METHODS as SIMULATION_METHODS
from .simulate import SimulationError, check_dt, discretize
from .stepper import adaptive_step, tsit5_step

METHODS = SIMULATION_METHODS
VELOCITIES = ("exact", "filtered")
LQR_WEIGHTS = (np.diag([170.0, 50.0, 0.2, 2.0]), np.eye(1))
"""The Quanser setup's LQR weights Q = diag(170, 50, 0.2, 2), R = 1 (MODEL.md §6)."""


class ClosedLoop(eqx.Module):
    """A simulated closed-loop record. Shapes: ``t`` (N,) s; ``reference`` (..., N) rad;
    ``x`` (..., N, 4) the plant state at t_k; ``u`` (..., N) the voltage held on
    [t_k, t_{k+1}) after saturation."""

    t: Array
    reference: Array
    x: Array
    u: Array

    @property
    def tip(self) -> Array:
        """Tip angle θ + α [rad], shape (..., N)."""
        return self.x[..., 0] + self.x[..., 1]

    @property
    def alpha(self) -> Array:
        """Deflection α [rad], shape (..., N)."""
        return self.x[..., 1]


def _filter_matrices(hz: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of z̈ = ω²(y − z) − 2ζω ż (states z, ż; ż is the rate)."""
    w = 2 * math.pi * hz
    a = np.array([[0.0, 1.0, 0.0], [-w * w, -2 * zeta * w, w * w], [0.0, 0.0, 0.0]])
    e = scipy.linalg.expm(a * dt)
    return e[:2, :2], e[:2, 2]


ADAPTIVE = 0
"""``substeps`` value that integrates each sample with diffrax's adaptive Tsit5."""


def _nonlinear_step(plant, coefficients, substeps: int, dt, rtol: float, atol: float,
                    coulomb_smoothing: float, max_steps: int = 4096):
    """One sample of the nonlinear plant for the batch (state (4, B)): ``substeps`` equal
    Tsit5 steps, each error estimate kept (the largest error ratio is returned), or with
    ``substeps == ADAPTIVE`` a ``diffeqsolve`` with a PID controller (inf when it fails)."""
    def rates(y, u):
        return jnp.stack(jnp.broadcast_arrays(*plant.rates(
            coefficients, y, u, coulomb_smoothing=coulomb_smoothing)))

    if substeps == ADAPTIVE:
        def adaptive(y, u):
            y1, failed = adaptive_step(rates, y, u, dt, rtol=rtol, atol=atol,
                                       max_steps=max_steps)
            return y1, jnp.where(failed, jnp.inf, 0.0).astype(y.dtype)

        return adaptive

    h = dt / substeps

    def substep(carry, _):
        y, worst, u = carry
        y1, ratio = tsit5_step(rates, y, u, h, rtol=rtol, atol=atol)
        return (y1, jnp.maximum(worst, ratio), u), None

    def step(y, u):
        start = (y, jnp.zeros((), y.dtype), jnp.broadcast_to(u, y.shape[1:]))
        (y, worst, _), _ = jax.lax.scan(substep, start, None, length=substeps)
        return y, worst

    return step


@functools.partial(jax.jit, static_argnames=(
    "dt", "vmax", "method", "velocity", "filter_hz", "filter_zeta", "substeps", "rtol", "atol",
    "coulomb_smoothing"))
def _loop(params, gains, reference, x0, *, dt, vmax, method, velocity, filter_hz, filter_zeta,
          substeps, rtol, atol, coulomb_smoothing):
    dtype = reference.dtype
    params = jax.tree.map(lambda leaf: jnp.asarray(leaf, dtype), params)
    param_batch = jnp.broadcast_shapes(*(jnp.shape(v) for v in jax.tree.leaves(params)))
    batch = jnp.broadcast_shapes(param_batch, gains.shape[:-1], reference.shape[:-1],
                                 x0.shape[:-1])
    flat = math.prod(batch)
    n = reference.shape[-1]
    r = jnp.broadcast_to(reference, batch + (n,)).reshape(flat, n).T  # (N, B)
    k = jnp.broadcast_to(gains, batch + (4,)).reshape(flat, 4).T  # (4, B)
    x_start = jnp.broadcast_to(x0, batch + (4,)).reshape(flat, 4).T  # (4, B)
    p = jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, batch).reshape(flat), params)

    if method == "zoh":
        ad, bd = discretize(p, dt)  # (B, 4, 4), (B, 4)
        ad, bd = jnp.moveaxis(ad, 0, -1), bd.T  # (4, 4, B), (4, B)

        def advance(x, u):
            return jnp.einsum("rcb,cb->rb", ad, x) + bd * u, jnp.zeros((), dtype)
    else:
        advance = _nonlinear_step(FLEXJOINT, FLEXJOINT.coefficients(p), substeps, dt, rtol, atol,
                                  coulomb_smoothing)

    fa, fb = _filter_matrices(filter_hz, filter_zeta, dt)

    def sample(carry, r_k):
        x, z = carry  # plant (4, B); filter (2 channels, 2 states, B)
        if velocity == "exact":
            estimate = x
        else:
            estimate = jnp.stack([x[0], x[1], z[0, 1], z[1, 1]])
            angles = x[:2]
            z = (jnp.einsum("ij,cjb->cib", jnp.asarray(fa, dtype), z)
                 + jnp.asarray(fb, dtype)[None, :, None] * angles[:, None, :])
        command = (k[0] * (r_k - estimate[0]) - k[1] * estimate[1] - k[2] * estimate[2]
                   - k[3] * estimate[3])
        u = jnp.clip(command, -vmax, vmax)
        x_next, error = advance(x, u)
        return (x_next, z), (x.T, u, error)

    z0 = jnp.stack([jnp.stack([x_start[0], jnp.zeros_like(x_start[0])]),
                    jnp.stack([x_start[1], jnp.zeros_like(x_start[1])])])
    _, (states, u, errors) = jax.lax.scan(sample, (x_start, z0), r, unroll=4)
    x = jnp.swapaxes(states, 0, 1).reshape(batch + (n, 4))
    u = u.T.reshape(batch + (n,))
    return x, u, jnp.max(errors), jnp.all(jnp.isfinite(x[..., -1, :]))


def closed_loop(
    params: Params,
    gains: ArrayLike,
    reference: ArrayLike,
    *,
    dt: float = 0.002,
    vmax: float = 10.0,
    method: str = "zoh",
    velocity: str = "exact",
    filter_hz: float = 50.0,
    filter_zeta: float = 0.9,
    x0: ArrayLike | None = None,
    substeps: int | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
) -> ClosedLoop:
    """Simulate the sampled, saturated loop u = K (x_ref − x̂) for a hub reference.

    ``gains`` (..., 4) is K for [θ, α, θ̇, α̇]; ``reference`` (..., N) the hub reference
    θ_ref,k [rad] at each sample (shape it before, e.g. with a shaper); parameter fields,
    gains, reference and ``x0`` (..., 4) broadcast over leading batch axes. ``method`` is
    ``"zoh"`` (the exact ZOH of the linear model) or ``"ode"`` (the nonlinear model, Tsit5,
    ``substeps`` equal steps per sample, each step's error estimate checked against
    ``rtol``/``atol``; by default one, and where a step misses the tolerances — e.g. the
    stiff smoothed Coulomb friction of a fitted hub — the record is run again with diffrax's
    adaptive Tsit5 within every sample (``substeps=ADAPTIVE`` asks for that directly; inside
    a caller's jit only the first is tried)); ``velocity`` ``"exact"`` or ``"filtered"`` (the
    dirty derivative at ``filter_hz`` and ``filter_zeta``). Raises
    :class:`~sysid.simulate.SimulationError` when a nonlinear step misses its tolerance or
    a state becomes non-finite (inside a caller's jit: an equinox runtime error).
    """
    if method not in METHODS:
        raise ArgumentError(f"method must be one of {METHODS}, got {method!r}",
                            argument="method")
    if velocity not in VELOCITIES:
        raise ArgumentError(f"velocity must be one of {VELOCITIES}, got {velocity!r}",
                            argument="velocity")
    for name, value in (("dt", dt), ("vmax", vmax), ("filter_hz", filter_hz),
                        ("filter_zeta", filter_zeta)):
        if not (_is_real(value) and math.isfinite(value) and value > 0):
            raise ArgumentError(f"{name} must be a positive number, got {value!r}",
                                argument=name)
    if filter_hz >= 0.5 / dt:
        raise ArgumentError(f"filter_hz {filter_hz} must be below the Nyquist frequency "
                            f"{0.5 / dt:g} Hz", argument="filter_hz")
    if substeps is not None and not (isinstance(substeps, int) and substeps >= 0):
        raise ArgumentError(f"substeps must be an integer >= 1, ADAPTIVE (0) or None, got "
                            f"{substeps!r}", argument="substeps")
    reference = jnp.asarray(reference)
    if not jnp.issubdtype(reference.dtype, jnp.floating):
        reference = reference.astype(jnp.result_type(float))
    if reference.ndim == 0 or reference.shape[-1] < 2:
        raise ArgumentError(f"reference must have a time axis of at least 2 samples, got shape "
                            f"{reference.shape}", argument="reference")
    gains = jnp.asarray(gains, reference.dtype)
    if gains.shape[-1:] != (4,):
        raise ArgumentError(f"gains must have shape (..., 4), got {gains.shape}",
                            argument="gains")
    x0 = jnp.zeros(4, reference.dtype) if x0 is None else jnp.asarray(x0, reference.dtype)
    tries = [substeps] if substeps is not None else (
        [1] if method == "zoh" else [1, ADAPTIVE])
    for count in tries:
        x, u, error, finite = _loop(params, gains, reference, x0, dt=float(dt),
                                    vmax=float(vmax), method=method, velocity=velocity,
                                    filter_hz=float(filter_hz), filter_zeta=float(filter_zeta),
                                    substeps=count, rtol=float(rtol), atol=float(atol),
                                    coulomb_smoothing=float(coulomb_smoothing))
        if isinstance(error, jax.core.Tracer) or float(error) <= 1.0 or not bool(finite):
            break
    how = "the adaptive solver" if count == ADAPTIVE else f"{count} sub-steps per sample"
    message_error = (f"a nonlinear step missed rtol={rtol:g}/atol={atol:g} with {how}: pass "
                     "more substeps, substeps=ADAPTIVE or looser tolerances")
    message_finite = "the closed loop produced non-finite states: check gains and parameters"
    if isinstance(error, jax.core.Tracer):
        x = eqx.error_if(x, error > 1.0, message_error)
        x = eqx.error_if(x, ~finite, message_finite)
    elif not bool(finite):
        raise SimulationError(message_finite)
    elif float(error) > 1.0:
        raise SimulationError(message_error)
    n = reference.shape[-1]
    t = jnp.arange(n, dtype=reference.dtype) * dt
    return ClosedLoop(t=t, reference=jnp.broadcast_to(reference, u.shape), x=x, u=u)


def _is_real(value: object) -> bool:
    """Whether ``value`` is one concrete real number (a bool or a string is not)."""
    if isinstance(value, bool | str | bytes) or isinstance(value, jax.core.Tracer):
        return False
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return np.asarray(value).dtype.kind in "iuf"


def _samples(duration: float, dt: float, *, name: str, per_sample: float, max_samples: float,
             what: str) -> int:
    """round(``duration``/``dt``) + 1 samples [s / s], after checking both and that
    ``per_sample`` state samples per time sample stay within ``max_samples``."""
    if not (_is_real(duration) and math.isfinite(duration) and duration > 0):
        raise ArgumentError(f"{name} must be a positive, finite number of seconds, got "
                            f"{duration!r}", argument=name)
    check_dt(dt)
    steps = float(duration) / float(dt)
    check_work((steps + 1) * per_sample, what=f"{what} of {float(duration):g} s at dt = "
               f"{float(dt):g} s", argument=f"{name}/dt", limit=max_samples)
    return int(round(steps)) + 1


def step_reference(step: float, duration: float, dt: float, *, shaper=None,
                   max_samples: float = MAX_STATE_SAMPLES) -> Array:
    """A hub reference stepping to ``step`` rad at t = 0, ``round(duration/dt) + 1`` samples
    (``duration`` and ``dt`` in s), shaped by a :class:`~sysid.shaping.Shaper` when given
    (the shaped command is exact for impulse times on the sample grid; see
    :func:`~sysid.shaping.shape_command`). A reference whose loop would need more than
    ``max_samples`` state samples (4 per time sample) is refused before it is allocated
    (:class:`~sysid.WorkLimitError`, argument ``"duration/dt"``)."""
    if not (_is_real(step) and math.isfinite(step)):
        raise ArgumentError(f"step must be a finite number of rad, got {step!r}",
                            argument="step")
    n = _samples(duration, dt, name="duration", per_sample=4, max_samples=max_samples,
                 what="a step reference")
    return _step_reference(float(step), n, dt, shaper)


def loop_mode(params: Params, gains: ArrayLike) -> tuple[float, float]:
    """(ωn [rad/s], ζ) of the least-damped complex pole pair of the continuous loop A − B K
    (the mode a reference shaper for this loop should cancel); unbatched. ValueError if the
    loop has no oscillatory pair."""
    lin = linear_model(params)
    gains = np.asarray(gains, dtype=float)
    poles = np.linalg.eigvals(np.asarray(lin.A, float) - np.asarray(lin.B, float) @ gains[None])
    _, omega, zeta = least_damped_pair(poles)
    if not np.isfinite(zeta):
        raise ArgumentError("the closed loop has no oscillatory pole pair to shape",
                            argument="gains")
    return float(omega), float(zeta)


# --- metrics ---------------------------------------------------------------------------------


class LoopMetrics(NamedTuple):
    """Step metrics of a closed-loop record (arrays over its batch; NaN where undefined).

    ``tip_settling_s``: when the tip enters ±``settle_band`` of the reference step for good (NaN if
    it does not settle within the record); ``tip_overshoot_pct``: tip beyond the final
    reference in % of the step; ``max_alpha_deg``: largest |α|; ``max_voltage``: largest |u|.
    """

    tip_settling_s: np.ndarray
    tip_overshoot_pct: np.ndarray
    max_alpha_deg: np.ndarray
    max_voltage: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready (scalars for an unbatched record; NaN becomes None)."""
        def clean(v):
            v = np.asarray(v, dtype=float)
            if v.ndim == 0:
                return float(v) if math.isfinite(v) else None
            return [float(e) if math.isfinite(e) else None for e in v.ravel()]
        return {name: clean(value) for name, value in self._asdict().items()}

    def worst(self) -> LoopMetrics:
        """The worst value of each metric over the batch (an unsettled record gives NaN)."""
        def worst_of(v):
            v = np.asarray(v, dtype=float)
            return np.nan if np.any(np.isnan(v)) else float(np.max(v))
        return LoopMetrics(*(worst_of(v) for v in self))


def loop_metrics(loop: ClosedLoop, *, settle_band: float = 0.02) -> LoopMetrics:
    """Measure tip settling, tip overshoot, max |α| and max |u| of each record in ``loop``."""
    t = np.asarray(loop.t)
    tip = np.asarray(loop.tip)
    ref = np.asarray(loop.reference)
    shape = tip.shape[:-1]
    tip2, ref2 = tip.reshape(-1, t.size), ref.reshape(-1, t.size)
    settling, overshoot = [], []
    for y, r in zip(tip2, ref2, strict=True):
        m = step_metrics(t, y, settle_band=settle_band, final=float(r[-1]), initial=float(y[0]))
        settling.append(m.settling_time)
        overshoot.append(m.overshoot_pct if m.settles else
                         max(0.0, 100 * (np.max(y) - r[-1]) / (r[-1] - y[0])))
    return LoopMetrics(
        tip_settling_s=np.array(settling).reshape(shape),
        tip_overshoot_pct=np.array(overshoot).reshape(shape),
        max_alpha_deg=np.degrees(np.max(np.abs(np.asarray(loop.alpha)), axis=-1)),
        max_voltage=np.max(np.abs(np.asarray(loop.u)), axis=-1),
    )


# --- baselines -------------------------------------------------------------------------------


def lqr(params: Params, q: ArrayLike | None = None, r: ArrayLike | None = None, *,
        dt: float | None = None) -> np.ndarray:
    """LQR gain K (4,) for u = −K x: continuous (``dt`` None), or MATLAB ``dlqr``'s on the
    ZOH-sampled plant (cost Σ xᵀQx + uᵀRu per sample).

    Defaults to the Quanser weights :data:`LQR_WEIGHTS`; unbatched parameters.
    """
    q = LQR_WEIGHTS[0] if q is None else np.asarray(q, float)
    r = LQR_WEIGHTS[1] if r is None else np.atleast_2d(np.asarray(r, float))
    lin = linear_model(params)
    a, b = np.asarray(lin.A, float), np.asarray(lin.B, float)
    if dt is None:
        p = scipy.linalg.solve_continuous_are(a, b, q, r)
        return np.linalg.solve(r, b.T @ p)[0]
    ad, bd = (np.asarray(v, float) for v in discretize(params, dt))
    bd = bd[:, None]
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    return np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)[0]


def place(params: Params, poles: ArrayLike, *, dt: float | None = None) -> np.ndarray:
    """Pole-placement gain K (4,) for u = −K x; with ``dt``, the s-plane ``poles`` are mapped
    by e^{s dt} and placed on the ZOH-sampled plant (MODEL.md §6's discrete design)."""
    poles = np.asarray(poles, complex)
    if dt is None:
        lin = linear_model(params)
        a, b = np.asarray(lin.A, float), np.asarray(lin.B, float)
    else:
        ad, bd = discretize(params, dt)
        a, b = np.asarray(ad, float), np.asarray(bd, float)[:, None]
        poles = np.exp(poles * dt)
    return scipy.signal.place_poles(a, b, poles).gain_matrix[0]


# --- gradient tuning -------------------------------------------------------------------------


def grid_samples(params: Params, spreads: dict[str, float], *, levels: int = 3,
                 max_plants: int = MAX_GRID_PLANTS) -> Params:
    """A batched :class:`~sysid.params.Params` on the grid of each named parameter scaled by
    ``levels`` factors evenly spaced in [1 − s, 1 + s] (s = ``spreads[name]``, a fraction in
    (0, 1)): with the defaults the 3ⁿ grid {0.8, 1, 1.2}ⁿ for spreads of 0.2. The nominal
    point is included when ``levels`` is odd.

    Refused before anything is built: a grid of more than ``max_plants`` plants
    (``levels`` ** len(spreads); :class:`~sysid.WorkLimitError`, argument ``"spreads"``),
    and a grid value that breaks a physical law, such as an efficiency above 1
    (:class:`~sysid.ParamsError` naming the parameter, the nominal value and the spread).
    """
    if not spreads:
        raise ArgumentError("spreads must name at least one parameter", argument="spreads")
    if isinstance(levels, bool) or not isinstance(levels, int | np.integer) or levels < 2:
        raise ArgumentError(f"levels must be an integer >= 2, got {levels!r}", argument="levels")
    for name, spread in spreads.items():
        if name not in PARAM_NAMES:
            raise ArgumentError(f"unknown parameter {name!r} in spreads (known: "
                                f"{', '.join(PARAM_NAMES)})", argument="spreads")
        if not (_is_real(spread) and 0 < spread < 1):
            raise ArgumentError(f"spread of {name} must be a fraction in (0, 1), got {spread!r}",
                                argument="spreads")
    plants = float(levels) ** len(spreads)
    if not plants <= max_plants:
        raise WorkLimitError(f"spreads: a grid of {levels} levels of {len(spreads)} parameters "
                             f"({', '.join(spreads)}) has {plants:.4g} plants, past the ceiling "
                             f"of {max_plants:.4g} (spread fewer parameters, or raise the "
                             "ceiling with max_plants=)", argument="spreads", requested=plants,
                             limit=float(max_plants))
    axes = []
    for name, spread in spreads.items():
        nominal = np.asarray(getattr(params, name), dtype=float)
        if nominal.shape != ():
            raise ArgumentError(f"grid_samples needs an unbatched params; {name!r} has shape "
                                f"{nominal.shape}", argument="params")
        axis = float(nominal) * np.linspace(1 - spread, 1 + spread, int(levels))
        try:
            params.replace(**{name: axis})
        except ParamsError as err:
            raise ParamsError(f"spreads: {name} = {float(nominal):g} with spread {spread:g} "
                              f"gives {axis.min():g} .. {axis.max():g} on the grid, and "
                              f"{str(err).removeprefix('Params: ')}", argument="spreads") from None
        axes.append(axis)
    mesh = [m.ravel() for m in np.meshgrid(*axes, indexing="ij")]
    return params.replace(**dict(zip(spreads, mesh, strict=True)))


def _step_reference(step, n: int, dt: float, shaper) -> Array:
    """The hub reference: a step of ``step`` rad at t = 0 over ``n`` samples, shaped by
    :func:`~sysid.shaping.shape_command` when ``shaper`` is given."""
    command = jnp.full(n, step)
    return command if shaper is None else shape_command(shaper, command, dt=dt, length=n)


class TuneResult(NamedTuple):
    """The outcome of :func:`tune`.

    - ``gains`` (4,): K of u = K (x_ref − x̂); ``shaper``: the co-designed or given shaper
      (None without one);
    - ``metrics``: :class:`LoopMetrics` of the nominal parameters on the sampled, saturated
      loop; ``worst_case``: the worst of each over ``samples`` (None without samples), and
      ``sample_metrics`` per sample;
    - ``baseline_gains``, ``baseline_metrics``, ``baseline_worst_case``: the same for the
      starting gains (continuous LQR with the Quanser weights unless ``init`` was given) with
      the starting shaper;
    - ``feasible``: every constraint met (on every sample); ``history``: the (settling target
      [s], met) pairs the search tried; ``evaluations``: loss-and-gradient evaluations;
      ``seconds``: wall time.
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


class _Limits(NamedTuple):
    band: float  # rad, the tip band the search enforces after the target time
    overshoot: float  # rad
    alpha: float  # rad
    rho: float  # largest allowed |z| of the sampled closed loop


def _unpack(z, scale, base_shaper, co_design: bool, n_impulses: int):
    """Gains and shaper (amplitudes, times) from the optimisation vector z."""
    gains = z[:4] * scale
    if base_shaper is None:
        return gains, None
    if not co_design:
        return gains, base_shaper
    amplitudes = jax.nn.softmax(z[4:4 + n_impulses])  # non-negative, summing to 1
    gaps = jax.nn.softplus(z[4 + n_impulses:])  # increasing times from 0
    return gains, (amplitudes, jnp.concatenate([jnp.zeros(1, gaps.dtype), jnp.cumsum(gaps)]))


@functools.partial(jax.jit, static_argnames=("n", "dt", "vmax", "velocity", "co_design",
                                             "n_impulses", "method", "substeps"))
def _tuning_loss(z, target, design_set, scale, base_shaper, step, limits: _Limits, ad, bd, *,
                 n, dt, vmax, velocity, co_design, n_impulses, method, substeps):
    """Squared constraint violations (and a small tracking term) of a design, and its
    gradient; jitted once per static layout so that repeated designs do not recompile."""

    def loss(z):
        gains, sh = _unpack(z, scale, base_shaper, co_design, n_impulses)
        t = jnp.arange(n) * dt
        reference = _step_reference(step, n, dt, None if sh is None else Shaper(*sh))
        x, u, _, _ = _loop(design_set, gains, reference, jnp.zeros(4, reference.dtype), dt=dt,
                           vmax=vmax, method=method, velocity=velocity, filter_hz=50.0,
                           filter_zeta=0.9, substeps=substeps, rtol=1e-6, atol=1e-9,
                           coulomb_smoothing=COULOMB_SMOOTHING)
        sign = jnp.sign(step)
        error = (x[..., 0] + x[..., 1] - step) * sign
        band_term = jnp.sum(jnp.where(t >= target,
                                      jax.nn.relu(jnp.abs(error) - limits.band) ** 2, 0.0))
        over_term = jnp.sum(jax.nn.relu(error - limits.overshoot) ** 2)
        alpha_term = jnp.sum(jax.nn.relu(jnp.abs(x[..., 1]) - limits.alpha) ** 2)
        closed = ad - bd[:, :, None] * gains[None, None, :]
        rho = jnp.max(jnp.abs(jnp.linalg.eigvals(closed)))
        stab_term = jax.nn.relu(rho - limits.rho) ** 2 / dt**2
        tracking = jnp.mean(t * jnp.abs(error)) / (jnp.abs(step) * n * dt)
        return (band_term / limits.band**2 + over_term / limits.overshoot**2
                + alpha_term / limits.alpha**2 + 1e4 * stab_term + 1e-3 * tracking)

    return jax.value_and_grad(loss)(z)


def _meets(m: LoopMetrics, *, max_alpha_deg, max_overshoot_pct) -> bool:
    return (math.isfinite(float(m.tip_settling_s))
            and float(m.tip_overshoot_pct) <= max_overshoot_pct
            and float(m.max_alpha_deg) <= max_alpha_deg)


def tune(
    params: Params,
    *,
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
    max_rounds: int = 24,
    tolerance: float = 0.002,
    progress=None,
    max_samples: float = MAX_STATE_SAMPLES,
) -> TuneResult:
    """Tune K by gradient descent for the fastest tip settling under the constraints.

    The loop is simulated as the rig runs it (sampled at ``dt``, ZOH, clipped to ±``vmax``,
    ``velocity`` exact or filtered), for a hub step of ``step`` rad over ``horizon`` s, on
    the linear plant (``method="zoh"``) or with ``method="ode"`` on the nonlinear one (gravity, hub
    Coulomb friction; the gradients then go through ``design_substeps`` fixed Tsit5 steps
    per sample, and every measured metric through :func:`closed_loop`'s checked solver).
    Constraints: max |α| ≤ ``max_alpha_deg``, tip overshoot ≤ ``max_overshoot_pct``, every
    pole of the sampled linear loop inside |z| ≤ e^{−σ dt} (σ = ``stability_margin`` 1/s).
    With ``samples`` (a batched :class:`~sysid.params.Params`, e.g. :func:`grid_samples`
    or draws from a fit's
    covariance) they must hold on every sample and the settling time minimised is the worst
    one: the minimax, in epigraph form.

    The search lowers a settling target T. For each T, L-BFGS (jax gradients through the
    loop) minimises the squared violations of the tip band ±``settle_band`` after T and of the
    constraints (with a 5 % margin). A solve whose measured metrics meet the constraints on
    every sample is kept when it settles faster than the best so far; T is lowered by 10 %
    after a success and bisected after a failure, until the bracket is below ``tolerance`` s
    or after ``max_rounds`` solves. A ``shaper`` (a :class:`~sysid.shaping.Shaper`) shapes
    the reference; with ``co_design`` its amplitudes and times are optimised with K
    (non-negative, summing to 1), from two starts: the given shaper with the initial gains,
    and a nearly transparent copy of it with the gains tuned without a shaper — so the
    co-design is never worse than tuning K alone. ``progress`` is called with a dict after
    each solve. A horizon whose loop over the design set would need more than
    ``max_samples`` state samples (time samples × plants × 4) is refused before any work
    (:class:`~sysid.WorkLimitError`, argument ``"horizon/dt"``).
    """
    import time

    start_time = time.perf_counter()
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
    if velocity not in VELOCITIES:
        raise ArgumentError(f"velocity must be one of {VELOCITIES}, got {velocity!r}",
                            argument="velocity")
    if method not in METHODS:
        raise ArgumentError(f"method must be one of {METHODS}, got {method!r}",
                            argument="method")
    if not (isinstance(design_substeps, int) and design_substeps >= 1):
        raise ArgumentError(f"design_substeps must be an integer >= 1, got {design_substeps!r}",
                            argument="design_substeps")
    if co_design and shaper is None:
        raise ArgumentError("co_design needs a starting shaper", argument="shaper")
    plants = math.prod(jnp.broadcast_shapes(*(np.shape(v) for v in jax.tree.leaves(
        params if samples is None else samples))))
    n = _samples(horizon, dt, name="horizon", per_sample=4 * max(plants, 1),
                 max_samples=max_samples, what=f"a tuning loop over {max(plants, 1)} plant(s)")
    design_set = params if samples is None else samples
    design_set = jax.tree.map(lambda v: jnp.atleast_1d(jnp.asarray(v, float)), design_set)
    k0 = lqr(params) if init is None else np.asarray(init, float)
    if k0.shape != (4,):
        raise ArgumentError(f"init must be 4 gains, got shape {k0.shape}", argument="init")
    scale = jnp.asarray(np.where(np.abs(k0) > 1e-6, k0, 1.0))
    ad, bd = discretize(design_set, dt)
    ad, bd = ad.reshape(-1, 4, 4), bd.reshape(-1, 4)
    limits = _Limits(band=0.95 * settle_band * abs(step),
                     overshoot=0.95 * max_overshoot_pct / 100 * abs(step),
                     alpha=math.radians(0.99 * max_alpha_deg),
                     rho=math.exp(-stability_margin * dt))
    constraints = dict(max_alpha_deg=max_alpha_deg, max_overshoot_pct=max_overshoot_pct)
    evaluations = 0
    history: list = []

    def metrics_of(gains, sh, where):
        ref = _step_reference(step, n, dt, sh)
        return loop_metrics(closed_loop(where, gains, ref, dt=dt, vmax=vmax, method=method,
                                        velocity=velocity), settle_band=settle_band)

    def search(z, base_shaper, design_co):
        nonlocal evaluations
        n_imp = 0 if base_shaper is None else int(np.asarray(base_shaper.amplitudes).size)
        fixed = None if base_shaper is None else (jnp.asarray(base_shaper.amplitudes),
                                                  jnp.asarray(base_shaper.times))

        def decode(zz):
            gains, sh = _unpack(jnp.asarray(zz), scale, fixed, design_co, n_imp)
            return np.asarray(gains), None if sh is None else Shaper(*map(np.asarray, sh))

        def f(zz, target):
            nonlocal evaluations
            evaluations += 1
            v, g = _tuning_loss(jnp.asarray(zz), target, design_set, scale, fixed, step, limits,
                                ad, bd, n=n, dt=dt, vmax=vmax, velocity=velocity,
                                co_design=design_co, n_impulses=n_imp, method=method,
                                substeps=1 if method == "zoh" else design_substeps)
            return float(v), np.asarray(g, float)

        def measure(zz):
            return metrics_of(*decode(zz), design_set).worst()

        m = measure(z)
        best_z, best = (z, m) if _meets(m, **constraints) else (None, None)
        upper = float(m.tip_settling_s) if best is not None else None
        lower = 0.0
        target = 0.9 * upper if upper is not None else 0.5 * horizon
        candidate = z
        for _ in range(max_rounds):
            res = scipy.optimize.minimize(f, z if best_z is None else best_z, args=(target,),
                                          jac=True, method="L-BFGS-B",
                                          options={"maxiter": 300})
            candidate = res.x
            m = measure(candidate)
            usable = _meets(m, **constraints)
            ok = usable and float(m.tip_settling_s) <= target + 1e-12
            history.append((float(target), ok))
            if progress is not None:
                progress({"target": float(target), "met": ok,
                          "settling": float(m.tip_settling_s), "evaluations": evaluations})
            if usable and (best is None or m.tip_settling_s < best.tip_settling_s):
                best_z, best = candidate, m  # an improvement even when it missed the target
                upper = float(m.tip_settling_s)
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
        return decode(chosen), best

    def shaper_start(gains_z, sh, transparent=False):
        a = np.clip(np.asarray(sh.amplitudes, float), 1e-3, None)
        if transparent:
            a = np.r_[1.0, np.full(a.size - 1, 0.02)]
        gaps = np.maximum(np.diff(np.asarray(sh.times, float)), 1e-3)
        return np.concatenate([gains_z, np.log(a / a.sum()), gaps + np.log(-np.expm1(-gaps))])

    if shaper is None or not co_design:
        (gains, impulses), best = search(np.ones(4), shaper, False)
    else:
        (k_alone, _), _ = search(np.ones(4), None, False)
        runs = [search(shaper_start(np.ones(4), shaper), shaper, True),
                search(shaper_start(k_alone / np.asarray(scale), shaper, transparent=True),
                       shaper, True)]
        feasible_runs = [r for r in runs if r[1] is not None]
        (gains, impulses), best = min(feasible_runs or runs, key=lambda r: float(
            r[1].tip_settling_s) if r[1] is not None else math.inf)
    gains = np.asarray(gains, float)
    result_shaper = shaper
    if impulses is not None and co_design:
        result_shaper = Shaper(np.asarray(impulses.amplitudes, float),
                               np.asarray(impulses.times, float), name="co-designed")

    nominal = metrics_of(gains, result_shaper, params)
    base_nominal = metrics_of(k0, shaper, params)
    worst = per = base_worst = None
    if samples is not None:
        per = metrics_of(gains, result_shaper, samples)
        worst = per.worst()
        base_worst = metrics_of(k0, shaper, samples).worst()
    return TuneResult(gains, result_shaper, nominal, worst, per, k0, base_nominal, base_worst,
                      best is not None, history, evaluations, time.perf_counter() - start_time)
