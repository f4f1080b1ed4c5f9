r"""The sampled, saturated closed loop: :class:`ClosedLoop`, :func:`closed_loop` (the
dirty-derivative filter, the nonlinear step, the jitted loop), :func:`step_reference` and
the loop metrics (:class:`LoopMetrics`, :func:`loop_metrics`). The law and the plant are
described in :mod:`sysid.control`.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..analysis import step_metrics
from ..errors import ArgumentError
from ..limits import MAX_STATE_SAMPLES, check_work
from ..model import COULOMB_SMOOTHING
from ..params import Params
from ..plants import FLEXJOINT, Plant, get_plant
from ..shaping import shape_command
from ..simulate import METHODS as SIMULATION_METHODS
from ..simulate import SimulationError, check_dt
from ..stepper import adaptive_step, tsit5_step
from ..tolerances import LOOP_TOLERANCES
from ..zoh import discretize

METHODS = SIMULATION_METHODS
VELOCITIES = ("exact", "filtered")
INTEGRAL_ZONE = math.radians(1.0)
"""The default hub error [rad] within which the integral of the law runs (1°)."""


def _tip_and_deflection_rows(output_names: tuple[str, ...], hub_position: int,
                             output_matrix: Array) -> tuple[Array, Array]:
    """The rows (..., n) of C giving the tip angle and the deflection: the outputs named
    ``"tip"`` and ``"alpha"`` where the plant has them, else the hub position state and
    zeros (a plant without a flexible link)."""
    c = jnp.asarray(output_matrix)
    size = c.shape[-1]
    if "tip" in output_names:
        tip = c[..., output_names.index("tip"), :]
    else:
        tip = jnp.broadcast_to(jnp.eye(size, dtype=c.dtype)[hub_position], c.shape[:-2] + (size,))
    if "alpha" in output_names:
        deflection = c[..., output_names.index("alpha"), :]
    else:
        deflection = jnp.zeros(c.shape[:-2] + (size,), c.dtype)
    return tip, deflection


class ClosedLoop(eqx.Module):
    """A simulated closed-loop record. Shapes: ``t`` (N,) s; ``reference`` (..., N) rad;
    ``x`` (..., N, n) the plant state at t_k (named by ``state_names``); ``u`` (..., N) the
    commanded voltage held on [t_k, t_{k+1}) after saturation (the plant receives it
    ``params.delay`` samples later, plus ``params.u0``); ``output_matrix`` C (p, n) or
    (..., p, n) of the plant's outputs y = C x (named by ``output_names``).

    A record built without ``output_matrix`` reads as the flexible joint with unit gauge
    gain (tip = x₀ + x₁, deflection x₁).
    """

    t: Array
    reference: Array
    x: Array
    u: Array
    output_matrix: Array | None = None
    state_names: tuple[str, ...] = eqx.field(static=True, default=FLEXJOINT.state_names)
    output_names: tuple[str, ...] = eqx.field(static=True, default=FLEXJOINT.output_names)
    hub_position: int = eqx.field(static=True, default=0)

    @property
    def y(self) -> Array:
        """The plant's outputs (..., N, p) = C x."""
        if self.output_matrix is None:
            x = self.x
            return jnp.stack([x[..., 0], x[..., 1], x[..., 0] + x[..., 1]], -1)
        return jnp.einsum("...on,...kn->...ko", self.output_matrix, self.x)

    def output(self, name: str) -> Array:
        """The output ``name`` (..., N) (one row of C times the states)."""
        return self.y[..., self.output_names.index(name)]

    def state(self, name: str) -> Array:
        """The state component ``name`` (..., N)."""
        return self.x[..., self.state_names.index(name)]

    @property
    def tip(self) -> Array:
        """Tip angle [rad], shape (..., N): the plant's ``"tip"`` output (θ + Σ α_i for the
        link plants), else its hub position."""
        if self.output_matrix is None:
            return self.x[..., 0] + self.x[..., 1]
        row, _ = _tip_and_deflection_rows(self.output_names, self.hub_position,
                                          self.output_matrix)
        return jnp.einsum("...n,...kn->...k", row, self.x)

    @property
    def alpha(self) -> Array:
        """Deflection [rad] as the gauge reads it, shape (..., N): the plant's ``"alpha"``
        output (α for ``flexjoint``, gs·(α₁ + Σ c_i α_i) for ``flexlink:N``), else 0."""
        if self.output_matrix is None:
            return self.x[..., 1]
        _, row = _tip_and_deflection_rows(self.output_names, self.hub_position,
                                          self.output_matrix)
        return jnp.einsum("...n,...kn->...k", row, self.x)


def _filter_matrices(hz: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of z̈ = ω²(y − z) − 2ζω ż (states z, ż; ż is the rate)."""
    import scipy.linalg

    w = 2 * math.pi * hz
    a = np.array([[0.0, 1.0, 0.0], [-w * w, -2 * zeta * w, w * w], [0.0, 0.0, 0.0]])
    e = scipy.linalg.expm(a * dt)
    return e[:2, :2], e[:2, 2]


ADAPTIVE = 0
"""``substeps`` value that integrates each sample with diffrax's adaptive Tsit5."""


def _nonlinear_step(plant: Plant, coefficients, substeps: int, dt, rtol: float, atol: float,
                    coulomb_smoothing: float, max_steps: int = LOOP_TOLERANCES.max_steps):
    """One sample of the nonlinear plant for the batch (state (n, B)): ``substeps`` equal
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
        if substeps == 1:  # a loop of one step costs more than the step on CPU
            (y, worst, _), _ = substep(start, None)
        else:
            (y, worst, _), _ = jax.lax.scan(substep, start, None, length=substeps)
        return y, worst

    return step


def _flatten_params(params: Params, dtype=None) -> tuple[Params, tuple[int, ...]]:
    """``params`` with every array field broadcast to the common batch and flattened to
    (B,) (B = its size, 1 when unbatched), and that batch shape."""
    leaves = [jnp.asarray(v) if dtype is None else jnp.asarray(v, dtype)
              for v in jax.tree.leaves(params)]
    batch = jnp.broadcast_shapes(*(v.shape for v in leaves))
    flat = max(math.prod(batch), 1)
    return jax.tree.map(lambda leaf: jnp.broadcast_to(
        jnp.asarray(leaf) if dtype is None else jnp.asarray(leaf, dtype), batch).reshape(flat),
        params), batch


def _discretize_flat(params: Params, dt: float, plant: Plant) -> tuple[Array, Array]:
    """ZOH matrices ``Ad`` (B, n, n), ``Bd`` (B, n) of a flattened parameter batch (B,)
    (vmapped, so a plant whose linear model is not batched works too)."""
    return jax.vmap(lambda q: discretize(q, dt, plant=plant))(params)


def _measured_rows(plant: Plant, params: Params, flat: int, dtype) -> Array:
    """The rows C_m (B, m, n) of the output matrix that the rig measures
    (``plant.measured``), for a flattened parameter batch of size B = ``flat``."""
    c = jnp.asarray(plant.output_matrix(params), dtype)
    c = jnp.broadcast_to(c, (flat,) + c.shape[-2:])
    rows = [plant.output_names.index(name) for name in plant.measured]
    return c[:, jnp.asarray(rows), :]


def _feedback(gains: Array, estimate: Array, r_k: Array, hub: int) -> Array:
    """K (x_ref − x̂) with x_ref = r_k on the hub position and 0 elsewhere; ``gains`` and
    ``estimate`` (n, B), ``r_k`` (B,), summed in state order."""
    command = None
    for i in range(gains.shape[0]):
        if i == hub:
            term = gains[i] * (r_k - estimate[i])
            command = term if command is None else command + term
        else:
            term = gains[i] * estimate[i]
            command = -term if command is None else command - term
    return command


@functools.partial(jax.jit, static_argnames=(
    "plant", "dt", "vmax", "method", "velocity", "filter_hz", "filter_zeta", "substeps", "rtol",
    "atol", "max_steps", "coulomb_smoothing", "integral_zone"))
def _loop(params, gains, reference, x0, *, plant, dt, vmax, method, velocity, filter_hz,
          filter_zeta, substeps, rtol, atol, max_steps, coulomb_smoothing,
          integral_zone=math.inf, feedforward=None, state_reference=None):
    """The sampled loop: states (batch..., N, n), commands (batch..., N), the largest step
    error ratio and whether every final state is finite. ``gains`` and ``x0`` (..., n),
    ``reference`` (..., N), and for two degrees of freedom ``feedforward`` (..., N) [V]
    and ``state_reference`` (..., N, n) (None: none, and x_ref the hub reference); the
    batch is flattened onto the minor axis (state (n, B))."""
    dtype = reference.dtype
    size = plant.n_states
    params = jax.tree.map(lambda leaf: jnp.asarray(leaf, dtype), params)
    param_batch = jnp.broadcast_shapes(*(jnp.shape(v) for v in jax.tree.leaves(params)))
    batch = jnp.broadcast_shapes(param_batch, gains.shape[:-1], reference.shape[:-1],
                                 x0.shape[:-1])
    flat = math.prod(batch)
    n = reference.shape[-1]
    r = jnp.broadcast_to(reference, batch + (n,)).reshape(flat, n).T  # (N, B)
    two_dof = feedforward is not None
    if two_dof:
        ff = jnp.broadcast_to(feedforward, batch + (n,)).reshape(flat, n).T  # (N, B)
        x_ref = jnp.moveaxis(jnp.broadcast_to(state_reference, batch + (n, size)).reshape(
            flat, n, size), 0, -1)  # (N, n, B)
        r = (r, ff, x_ref)
    x_start = jnp.broadcast_to(x0, batch + (size,)).reshape(flat, size).T  # (n, B)
    p = jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, batch).reshape(flat), params)

    integral = gains.shape[-1] == size + 1  # the last gain multiplies ∫(θ_ref − θ̂) dt
    k = jnp.broadcast_to(gains, batch + (gains.shape[-1],)).reshape(flat, -1).T  # (n[+1], B)

    if method == "zoh":
        ad, bd = _discretize_flat(p, dt, plant)  # (B, n, n), (B, n)
        ad, bd = jnp.moveaxis(ad, 0, -1), bd.T  # (n, n, B), (n, B)

        def advance(x, u):
            return jnp.einsum("rcb,cb->rb", ad, x) + bd * u, jnp.zeros((), dtype)
    else:
        advance = _nonlinear_step(plant, plant.coefficients(p), substeps, dt, rtol, atol,
                                  coulomb_smoothing, max_steps)

    measure = _measured_rows(plant, p, flat, dtype)  # (B, m, n)
    fa, fb = (jnp.asarray(v, dtype) for v in _filter_matrices(filter_hz, filter_zeta, dt))
    delay = params.delay  # static: a Python int
    bias = p.u0  # (B,)
    hub = plant.hub_position

    def sample(carry, inputs):
        # plant (n, B); filter (m channels, 2 states, B); delay line (d, B); integral (B,)
        x, z, line, accumulated = carry
        r_k = inputs[0] if two_dof else inputs
        if velocity == "exact":
            estimate = x
        else:
            y = jnp.einsum("bmn,nb->mb", measure, x)
            estimate = plant.state_guess(p, y.T, z[:, 1, :].T).T
            z = jnp.einsum("ij,cjb->cib", fa, z) + fb[None, :, None] * y[:, None, :]
        if two_dof:
            _, ff_k, x_ref_k = inputs
            raw = ff_k + jnp.sum(k[:size] * (x_ref_k - estimate), 0)
            hub_target = x_ref_k[hub]
        else:
            raw = _feedback(k[:size], estimate, r_k, hub)
            hub_target = r_k
        if integral:
            raw = raw + k[size] * accumulated
            hub_error = hub_target - estimate[hub]
            # conditional integration (anti-windup): hold the integral while the command is
            # saturated and the error would drive it further into the limit
            winding = (jnp.abs(raw) > vmax) & (jnp.sign(k[size] * hub_error) == jnp.sign(raw))
            hold = winding | (jnp.abs(hub_error) > integral_zone)
            accumulated = jnp.where(hold, accumulated, accumulated + dt * hub_error)
        u = jnp.clip(raw, -vmax, vmax)
        if delay:
            applied, line = line[0], jnp.concatenate([line[1:], u[None]])
        else:
            applied = u
        x_next, error = advance(x, applied + bias)
        return (x_next, z, line, accumulated), (x.T, u, error)

    y_start = jnp.einsum("bmn,nb->mb", measure, x_start)
    z0 = jnp.stack([y_start, jnp.zeros_like(y_start)], 1)
    line0 = jnp.zeros((delay, flat), dtype)
    carry0 = (x_start, z0, line0, jnp.zeros(flat, dtype))
    _, (states, u, errors) = jax.lax.scan(sample, carry0, r, unroll=4)
    x = jnp.swapaxes(states, 0, 1).reshape(batch + (n, size))
    u = u.T.reshape(batch + (n,))
    return x, u, jnp.max(errors), jnp.all(jnp.isfinite(x[..., -1, :]))


def check_choices(*, method: str, velocity: str) -> None:
    """Raise :class:`~sysid.ArgumentError` unless ``method`` is one of :data:`METHODS` and
    ``velocity`` one of :data:`VELOCITIES`."""
    for name, value, choices in (("method", method, METHODS),
                                 ("velocity", velocity, VELOCITIES)):
        if value not in choices:
            raise ArgumentError(f"{name} must be one of {choices}, got {value!r}",
                                argument=name)


def closed_loop(
    params: Params,
    gains: ArrayLike,
    reference: ArrayLike,
    *,
    plant: str | Plant | None = None,
    dt: float = 0.002,
    vmax: float = 10.0,
    method: str = "zoh",
    velocity: str = "exact",
    filter_hz: float = 50.0,
    filter_zeta: float = 0.9,
    x0: ArrayLike | None = None,
    substeps: int | None = LOOP_TOLERANCES.substeps,
    rtol: float = LOOP_TOLERANCES.rtol,
    atol: float = LOOP_TOLERANCES.atol,
    max_steps: int = LOOP_TOLERANCES.max_steps,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    integral_zone: float = INTEGRAL_ZONE,
    feedforward: ArrayLike | None = None,
    state_reference: ArrayLike | None = None,
) -> ClosedLoop:
    """Simulate the sampled, saturated loop u = K (x_ref − x̂) for a hub reference.

    ``plant`` is the model structure (default ``"flexjoint"``, n = 4: θ, α, θ̇, α̇);
    ``gains`` (..., n) is K for its states in ``plant.state_names`` order, or (..., n + 1)
    with integral action: the last entry K_i [V/(rad s)] multiplies the integral
    ξ_k = Σ_{j<k} dt (θ_ref,j − θ̂_j) of the hub error, u_k = clip(K (x_ref,k − x̂_k) +
    K_i ξ_k), and ξ is held (conditional integration, the anti-windup) on a sample whose
    unclipped command is past ±vmax with the error pushing it further, and while the hub
    error is larger than ``integral_zone`` [rad] (default 1°; ``math.inf`` integrates
    always), so the integral removes the offset friction or a bias leaves near the target
    instead of winding up during the move. With two degrees of freedom, ``feedforward``
    u_ff (..., N) [V] and ``state_reference`` x_ref (..., N, n) (given together, e.g. from
    :func:`feedforward_pair`) make the law u_k = clip(u_ff,k + K (x_ref,k − x̂_k)) (the
    integral then acts on x_ref's hub entry); ``reference``
    (..., N) the hub reference θ_ref,k [rad] at each sample (shape it before, e.g. with a
    shaper); parameter fields, gains, reference and ``x0`` (..., n) (default 0) broadcast
    over leading batch axes. The plant receives the command ``params.delay`` samples late
    (zeros before the start) plus the bias ``params.u0`` [V]. ``method`` is ``"zoh"`` (the
    exact ZOH of the linear model) or ``"ode"`` (the nonlinear model, Tsit5, ``substeps``
    equal steps per sample, each step's error estimate checked against ``rtol``/``atol``;
    by default one, and where a step misses the tolerances — e.g. the stiff smoothed
    Coulomb friction of a fitted hub — the record is run again with diffrax's adaptive Tsit5
    within every sample, at most ``max_steps`` steps each (``substeps=ADAPTIVE`` asks for
    that directly; inside a caller's jit only the first is tried)); the defaults of
    ``substeps``, ``rtol``, ``atol`` and ``max_steps`` are
    :data:`~sysid.tolerances.LOOP_TOLERANCES`'. ``velocity`` ``"exact"`` or ``"filtered"``
    (the dirty derivative at ``filter_hz`` [Hz] and ``filter_zeta`` on the measured
    channels, the state guessed by ``plant.state_guess``). Raises
    :class:`~sysid.simulate.SimulationError` when a nonlinear step misses its tolerance or
    a state becomes non-finite (inside a caller's jit: an equinox runtime error).
    """
    plant = get_plant(plant)
    check_choices(method=method, velocity=velocity)
    for name, value in (("dt", dt), ("vmax", vmax), ("filter_hz", filter_hz),
                        ("filter_zeta", filter_zeta)):
        if not (_is_real(value) and math.isfinite(value) and value > 0):
            raise ArgumentError(f"{name} must be a positive number, got {value!r}",
                                argument=name)
    if not (_is_real(integral_zone) and integral_zone > 0):
        raise ArgumentError(f"integral_zone must be a positive number of radians (inf for "
                            f"always), got {integral_zone!r}", argument="integral_zone")
    if filter_hz >= 0.5 / dt:
        raise ArgumentError(f"filter_hz {filter_hz} must be below the Nyquist frequency "
                            f"{0.5 / dt:g} Hz", argument="filter_hz")
    if substeps is not None and not (isinstance(substeps, int) and substeps >= 0):
        raise ArgumentError(f"substeps must be an integer >= 1, ADAPTIVE (0) or None, got "
                            f"{substeps!r}", argument="substeps")
    if isinstance(max_steps, bool) or not (isinstance(max_steps, int) and max_steps >= 1):
        raise ArgumentError(f"max_steps must be an integer >= 1, got {max_steps!r}",
                            argument="max_steps")
    plant.check_params(params)
    size = plant.n_states
    reference = jnp.asarray(reference)
    if not jnp.issubdtype(reference.dtype, jnp.floating):
        reference = reference.astype(jnp.result_type(float))
    if reference.ndim == 0 or reference.shape[-1] < 2:
        raise ArgumentError(f"reference must have a time axis of at least 2 samples, got shape "
                            f"{reference.shape}", argument="reference")
    gains = jnp.asarray(gains, reference.dtype)
    if gains.ndim == 0 or gains.shape[-1] not in (size, size + 1):
        raise ArgumentError(f"gains must have shape (..., {size}) for plant {plant.spec} "
                            f"(states {', '.join(plant.state_names)}), or (..., {size + 1}) "
                            f"with the integral gain last, got {gains.shape}",
                            argument="gains")
    x0 = jnp.zeros(size, reference.dtype) if x0 is None else jnp.asarray(x0, reference.dtype)
    if x0.shape[-1:] != (size,):
        raise ArgumentError(f"x0 must have shape (..., {size}) for plant {plant.spec}, got "
                            f"{x0.shape}", argument="x0")
    if (feedforward is None) != (state_reference is None):
        raise ArgumentError("feedforward and state_reference go together (two degrees of "
                            "freedom)", argument="feedforward")
    if feedforward is not None:
        feedforward = jnp.asarray(feedforward, reference.dtype)
        state_reference = jnp.asarray(state_reference, reference.dtype)
        n_ref = reference.shape[-1]
        if feedforward.ndim == 0 or feedforward.shape[-1] != n_ref:
            raise ArgumentError(f"feedforward must have shape (..., {n_ref}) like the "
                                f"reference, got {feedforward.shape}", argument="feedforward")
        if state_reference.shape[-2:] != (n_ref, size):
            raise ArgumentError(f"state_reference must have shape (..., {n_ref}, {size}), got "
                                f"{state_reference.shape}", argument="state_reference")
    tries = [substeps] if substeps is not None else (
        [1] if method == "zoh" else [1, ADAPTIVE])
    for count in tries:
        x, u, error, finite = _loop(params, gains, reference, x0, plant=plant, dt=float(dt),
                                    vmax=float(vmax), method=method, velocity=velocity,
                                    filter_hz=float(filter_hz), filter_zeta=float(filter_zeta),
                                    substeps=count, rtol=float(rtol), atol=float(atol),
                                    max_steps=int(max_steps),
                                    coulomb_smoothing=float(coulomb_smoothing),
                                    integral_zone=float(integral_zone),
                                    feedforward=feedforward, state_reference=state_reference)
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
    c = jnp.asarray(plant.output_matrix(params), reference.dtype)
    return ClosedLoop(t=t, reference=jnp.broadcast_to(reference, u.shape), x=x, u=u,
                      output_matrix=c, state_names=plant.state_names,
                      output_names=plant.output_names, hub_position=plant.hub_position)


def feedforward_pair(params: Params, feedforward: ArrayLike, samples: int, *, dt: float,
                     hold: float = 0.0, plant: str | Plant | None = None
                     ) -> tuple[Array, Array]:
    """A consistent two-degree-of-freedom pair for :func:`closed_loop`: the command u_ff
    (``samples``,) [V] — ``feedforward`` (M,), then ``hold`` V — and x_ref (``samples``, n),
    the exact-ZOH response of the linear model of ``params`` (unbatched: the nominal model,
    with its delay and bias) to it from rest. A loop on that very model then tracks x_ref
    with zero error, whatever K: feedback acts only on what the model gets wrong."""
    from ..simulate import simulate

    feedforward = np.asarray(feedforward, float)
    if feedforward.ndim != 1 or not 0 < feedforward.size <= samples:
        raise ArgumentError(f"feedforward must be a vector of at most {samples} samples, got "
                            f"shape {feedforward.shape}", argument="feedforward")
    u = np.concatenate([feedforward, np.full(samples - feedforward.size, float(hold))])
    trajectory = simulate(params, u, dt=dt, plant=plant)
    return jnp.asarray(u), trajectory.x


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
                   max_samples: float = MAX_STATE_SAMPLES,
                   plant: str | Plant | None = None) -> Array:
    """A hub reference stepping to ``step`` rad at t = 0, ``round(duration/dt) + 1`` samples
    (``duration`` and ``dt`` in s), shaped by a :class:`~sysid.shaping.Shaper` when given
    (the shaped command is exact for impulse times on the sample grid; see
    :func:`~sysid.shaping.shape_command`). A reference whose loop would need more than
    ``max_samples`` state samples (n per time sample, n the state size of ``plant``,
    default ``flexjoint``: 4) is refused before it is allocated
    (:class:`~sysid.WorkLimitError`, argument ``"duration/dt"``)."""
    if not (_is_real(step) and math.isfinite(step)):
        raise ArgumentError(f"step must be a finite number of rad, got {step!r}",
                            argument="step")
    n = _samples(duration, dt, name="duration", per_sample=get_plant(plant).n_states,
                 max_samples=max_samples, what="a step reference")
    return _step_reference(float(step), n, dt, shaper)


def _step_reference(step, n: int, dt: float, shaper) -> Array:
    """The hub reference: a step of ``step`` rad at t = 0 over ``n`` samples, shaped by
    :func:`~sysid.shaping.shape_command` when ``shaper`` is given."""
    command = jnp.full(n, step)
    return command if shaper is None else shape_command(shaper, command, dt=dt, length=n)


# --- metrics ---------------------------------------------------------------------------------


class LoopMetrics(NamedTuple):
    """Step metrics of a closed-loop record (arrays over its batch; NaN where undefined).

    ``tip_settling_s``: when the tip enters ±``settle_band`` of the reference step for good (NaN if
    it does not settle within the record); ``tip_overshoot_pct``: tip beyond the final
    reference in % of the step; ``max_alpha_deg``: largest |α| (the deflection as the gauge
    reads it, :attr:`ClosedLoop.alpha`); ``max_voltage``: largest commanded |u|.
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
    """Measure tip settling, tip overshoot, max |α| and max |u| of each record in ``loop``
    (the tip and deflection are the plant's outputs, :attr:`ClosedLoop.tip` and
    :attr:`ClosedLoop.alpha`)."""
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
