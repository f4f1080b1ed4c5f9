"""Jitted, batched, differentiable simulation of sampled voltage records.

Sampling convention (MODEL.md §1): row k holds t_k = k·dt and the state at t_k; the voltage
u_k is held on [t_k, t_{k+1}). Two methods:

- ``"zoh"``: the exact zero-order-hold discretisation (matrix exponential) of the linear
  model about the hanging rest (:func:`sysid.model.linear_model`), evaluated in blocks as one
  matrix product so that only one step in ~20 is sequential (small float64 scans are slow
  on CPU, jax issue 36799).
- ``"ode"``: the nonlinear model (gravity, Coulomb friction) with diffrax's Tsit5, the input
  held within each sample (no step crosses a switch): one error-checked step per sample,
  and where any step misses rtol/atol an adaptive ``diffeqsolve`` restarted at every
  sample. A batch is one vectorised system with shared steps, controlled by the worst
  trajectory's error.

Float64 is recommended (``jax.config.update("jax_enable_x64", True)`` before any array is
made); ``import sysid`` does not change it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from . import _export
from ._checks import concrete_reals, first_bad
from .data import Experiment
from .errors import ArgumentError
from .errors import SimulationError as SimulationError
from .model import COULOMB_SMOOTHING
from .params import Params, as_params
from .plants import FLEXJOINT, Plant, get_plant
from .stepper import adaptive_step, tsit5_step
from .tolerances import DEFAULT_TOLERANCES
from .zoh import discretize, zoh_outputs, zoh_states

METHODS = ("zoh", "ode")


class Trajectory(eqx.Module):
    """A simulated (or logged) record of a plant. Shapes: ``t`` (N,) s, ``u`` (..., N) V,
    ``x`` (..., N, n) states, ``output_matrix`` C (p, n) or (..., p, n).

    ``x[..., k, :]`` is the state (named by ``state_names``) at ``t[k]``; the outputs
    :attr:`y` = C x (``output_names``: θ, the deflection as its gauge reads it and the tip
    for the link plants) are computed on demand; ``u[..., k]`` is the commanded voltage held
    on [t_k, t_{k+1}).
    """

    t: Array
    u: Array
    x: Array
    output_matrix: Array
    state_names: tuple[str, ...] = eqx.field(static=True, default=FLEXJOINT.state_names)
    output_names: tuple[str, ...] = eqx.field(static=True, default=FLEXJOINT.output_names)

    @property
    def y(self) -> Array:
        """The outputs (..., N, p)."""
        return jnp.einsum("...on,...kn->...ko", self.output_matrix, self.x)

    def output(self, name: str) -> Array:
        """The output ``name`` (..., N): one row of C times the states."""
        row = jnp.asarray(self.output_matrix)[..., self.output_names.index(name), :]
        return jnp.einsum("...n,...kn->...k", row, self.x)

    def state(self, name: str) -> Array:
        """The state component ``name`` (..., N)."""
        return self.x[..., self.state_names.index(name)]

    @property
    def theta(self) -> Array:
        """Hub angle θ [rad], shape (..., N)."""
        return self.output("theta")

    @property
    def alpha(self) -> Array:
        """Deflection as the gauge reads it [rad], shape (..., N) (α for ``flexjoint``)."""
        return self.output("alpha")

    @property
    def tip(self) -> Array:
        """Tip angle θ + Σ α_i [rad], shape (..., N)."""
        return self.output("tip")


def effective_input(params: Params, u: ArrayLike) -> Array:
    """The voltage reaching the motor, u_eff,k = u_{k−d} + u0 (MODEL.md §9), for records
    ``u`` (..., N): ``delay`` d samples (0 before the record starts) and the bias ``u0``
    (broadcast over the parameter batch)."""
    u = jnp.asarray(u)
    if params.delay:
        d = min(params.delay, u.shape[-1])
        u = jnp.concatenate([jnp.zeros(u.shape[:-1] + (d,), u.dtype), u[..., :u.shape[-1] - d]],
                            -1)
    return u + jnp.asarray(params.u0, u.dtype)[..., None]


def _ode(
    plant: Plant, params: Params, u: Array, x0: Array, dt: Array, *, rtol: float, atol: float,
    max_steps: int, coulomb_smoothing: float, autodiff: str,
) -> Array:
    """States (B, N, n) of the nonlinear model, and whether the solver failed in any sample.

    Parameter leaves have shape () or (B,). The batch is integrated as one system with the
    state as (n, B), so every operation is vectorised over the batch; steps are shared and
    the error norm is the worst trajectory's RMS error, so each trajectory meets the
    tolerances on its own. The record is first run with one Tsit5 step per sample (diffrax's
    tableau, unrolled); when every step's embedded error estimate meets rtol/atol (the test
    an adaptive controller applies to a first step of dt) that is the answer, otherwise the
    whole record is solved again with an adaptive ``diffeqsolve`` per sample. The
    straight-line first pass keeps the forward pass and its gradient free of loop overhead.
    """

    coefficients = plant.coefficients(params)

    def rates(y, u_k):
        return jnp.stack(jnp.broadcast_arrays(*plant.rates(
            coefficients, y, u_k, coulomb_smoothing=coulomb_smoothing)))

    import diffrax

    adjoint = (diffrax.ForwardMode() if autodiff == "forward"
               else diffrax.RecursiveCheckpointAdjoint(checkpoints=4))

    @jax.checkpoint
    def one_step(y, u_k):
        y1, error = tsit5_step(rates, y, u_k, dt, rtol=rtol, atol=atol)
        return y1, (y.T, error)  # rows (B, n): a cheap final transpose

    @jax.checkpoint
    def adaptive_sample(carry, u_k):
        y, failed = carry
        y1, missed = adaptive_step(rates, y, u_k, dt, rtol=rtol, atol=atol,
                                   max_steps=max_steps, adjoint=adjoint)
        return (y1, failed | missed), y.T

    def adaptive():
        (_, failed), states = jax.lax.scan(adaptive_sample, (x0.T, jnp.array(False)), u.T)
        return states, failed

    _, (one_step_states, errors) = jax.lax.scan(one_step, x0.T, u.T)
    # errors is NaN where a state went non-finite, which also sends us to the adaptive path
    states, failed = jax.lax.cond(jnp.all(errors <= 1.0),
                                  lambda: (one_step_states, jnp.array(False)), adaptive)
    return jnp.swapaxes(states, 0, 1), failed


_ODE_CHUNK = 1024
"""Batch size above which ``"ode"`` runs chunk by chunk, so that its working set stays in
cache (about 1.2× faster at B = 8192 on a 2-core CPU; ``"zoh"`` gains nothing from it)."""

_REDUCE_CHUNK = 128
"""Trajectories per chunk of a reduced ``"zoh"`` simulation, whose outputs then stay in
cache until reduced (64–256 measured within 15 % of each other at B = 1024, N = 5000)."""


@functools.partial(
    jax.jit,
    static_argnames=("plant", "method", "rtol", "atol", "max_steps", "coulomb_smoothing",
                     "autodiff", "reduce", "outputs"),
)
def _simulate(params, u, x0, dt, *, plant, method, rtol, atol, max_steps, coulomb_smoothing,
              autodiff, reduce=None, outputs=None):
    """(t (N,), x (batch..., N, n), status); parameter leaves are cast
    to the dtype of ``u``, which is the commanded voltage (bias and delay applied here).

    With ``reduce``, the second element is instead ``reduce(y)`` for each trajectory, the
    pytree's leaves with the batch axes in front, where y (N, len(outputs)) holds the
    outputs indexed by ``outputs``; the batch runs chunk by chunk so that no more than a
    chunk's outputs (and, for ``"zoh"``, no states at all) are ever formed."""
    params = jax.tree.map(lambda leaf: jnp.asarray(leaf, u.dtype), params)
    x0 = x0.astype(u.dtype)
    size = plant.n_states
    param_batch = jnp.broadcast_shapes(*(leaf.shape for leaf in jax.tree.leaves(params)))
    batch = jnp.broadcast_shapes(param_batch, u.shape[:-1], x0.shape[:-1])
    n = u.shape[-1]
    flat = math.prod(batch)
    u_flat = jnp.broadcast_to(u, batch + (n,)).reshape(flat, n)
    x0_flat = jnp.broadcast_to(x0, batch + (size,)).reshape(flat, size)

    def flatten_params(leaf):
        if param_batch == ():
            return leaf
        return jnp.broadcast_to(leaf, batch).reshape(flat)

    p_flat = jax.tree.map(flatten_params, params)

    def states(p, u_chunk, x0_chunk):
        u_chunk = effective_input(p, u_chunk)
        if method == "zoh":
            ad, bd = discretize(p, dt, plant=plant)
            return zoh_states(ad.reshape(-1, size, size), bd.reshape(-1, size), u_chunk,
                              x0_chunk), False
        return _ode(plant, p, u_chunk, x0_chunk, dt, rtol=rtol, atol=atol,
                    max_steps=max_steps, coulomb_smoothing=coulomb_smoothing,
                    autodiff=autodiff)

    def reduced(p, u_chunk, x0_chunk):
        c = plant.output_matrix(p)[..., list(outputs), :]
        c = c.reshape(-1, len(outputs), size)
        if method == "zoh":
            ad, bd = discretize(p, dt, plant=plant)
            y = zoh_outputs(ad.reshape(-1, size, size), bd.reshape(-1, size), c,
                            effective_input(p, u_chunk), x0_chunk)
            failed = False
        else:
            x, failed = states(p, u_chunk, x0_chunk)
            y = jnp.einsum("bon,bkn->bko", jnp.broadcast_to(c, (x.shape[0],) + c.shape[1:]), x)
        # a non-finite state reaches every output through C's nonzero entries
        return jax.vmap(reduce)(y), failed, jnp.all(jnp.isfinite(y[:, -1]))

    def run(p, u_chunk, x0_chunk):
        if reduce is not None:
            return reduced(p, u_chunk, x0_chunk)
        x, failed = states(p, u_chunk, x0_chunk)
        # Both recursions carry a non-finite state forward, so the last state tells.
        return x, failed, jnp.all(jnp.isfinite(x[:, -1]))

    chunk = (_ODE_CHUNK if method == "ode" else _REDUCE_CHUNK if reduce is not None
             else flat)
    if flat <= chunk:
        result, solver_failed, finite = run(p_flat, u_flat, x0_flat)
    else:
        n_chunks = -(-flat // chunk)

        def split(leaf):
            if jnp.ndim(leaf) == 0:
                return leaf
            pad = [(0, n_chunks * chunk - flat)] + [(0, 0)] * (leaf.ndim - 1)
            return jnp.pad(leaf, pad, mode="edge").reshape((n_chunks, chunk) + leaf.shape[1:])

        p_mapped, p_fixed = eqx.partition(jax.tree.map(split, p_flat),
                                          lambda leaf: jnp.ndim(leaf) > 0)

        def run_chunk(args):
            mapped, u_chunk, x0_chunk = args
            return run(eqx.combine(mapped, p_fixed), u_chunk, x0_chunk)

        result, failures, finite = jax.lax.map(run_chunk,
                                               (p_mapped, split(u_flat), split(x0_flat)))
        result = jax.tree.map(lambda leaf: leaf.reshape((n_chunks * chunk,) + leaf.shape[2:])
                              [:flat], result)
        solver_failed, finite = jnp.any(failures), jnp.all(finite)
    status = jnp.where(solver_failed, _SOLVER_FAILED, jnp.where(finite, _OK, _NON_FINITE))
    result = jax.tree.map(lambda leaf: leaf.reshape(batch + leaf.shape[1:]), result)
    return jnp.arange(n, dtype=u.dtype) * dt, result, status


_OK, _NON_FINITE, _SOLVER_FAILED = 0, 1, 2




def _failure_message(status: int, max_steps: int) -> str:
    if status == _SOLVER_FAILED:
        return (f"the ODE solver failed within a sample (more than max_steps={max_steps} steps, "
                "or a non-finite state): increase max_steps, loosen rtol/atol, or check the "
                "parameters")
    return ("simulation produced non-finite states: check the parameters (positive inertias, "
            "stiffness and resistance), the input and dt")


def check_dt(dt: ArrayLike, *, argument: str = "dt") -> None:
    """Raise :class:`~sysid.ArgumentError` unless a concrete sample time ``dt`` [s] (a number
    or an array of any shape) is real, finite and > 0 everywhere; a traced ``dt`` (inside
    ``jit``) passes unchecked."""
    try:
        value = concrete_reals(dt)
    except TypeError:
        value = np.zeros(0)
    if value is None:
        return
    if value.size == 0:
        raise ArgumentError(f"{argument} must be a positive number of seconds, got {dt!r}",
                            argument=argument)
    with np.errstate(invalid="ignore"):
        found = first_bad(value, ~(np.isfinite(value) & (value > 0)))
    if found is not None:
        raise ArgumentError(f"{argument} must be a positive, finite number of seconds, got "
                            f"{found[0]!r}{found[1]}", argument=argument)


def _checked_inputs(params, u, x0, *, dt, method, plant, autodiff):
    """The checks :func:`simulate` and :func:`simulate_reduce` share: (plant, u, x0) as a
    :class:`Plant`, a float array (..., N) and an array (..., n) of its dtype."""
    as_params(params, "params")
    plant = get_plant(plant)
    if method not in METHODS:
        raise ArgumentError(f"method must be one of {METHODS}, got {method!r}", argument="method")
    if autodiff not in ("reverse", "forward"):
        raise ArgumentError(f"autodiff must be 'reverse' or 'forward', got {autodiff!r}",
                            argument="autodiff")
    check_dt(dt)
    plant.check_params(params)
    u = jnp.asarray(u)
    if u.ndim == 0:
        raise ArgumentError("u must have a time axis: shape (..., N)", argument="u")
    if u.shape[-1] == 0:
        raise ArgumentError(f"u must hold at least one time sample: shape (..., N) with "
                            f"N >= 1, got shape {u.shape}", argument="u")
    if not jnp.issubdtype(u.dtype, jnp.floating):
        u = u.astype(jnp.result_type(float))
    size = plant.n_states
    if x0 is None:
        x0 = np.zeros(size, u.dtype)
    elif not isinstance(x0, jax.Array):
        x0 = np.asarray(x0, u.dtype)
    if x0.shape[-1:] != (size,):
        raise ArgumentError(f"x0 must have shape (..., {size}) for plant {plant.spec}, got "
                            f"{x0.shape}", argument="x0")
    return plant, u, x0


def _raise_on_failure(result, status, max_steps: int):
    """``result``, or :class:`SimulationError` for a failed ``status`` (inside a caller's
    trace, an ``equinox`` runtime error on every leaf of ``result``)."""
    if isinstance(status, jax.core.Tracer):  # inside the caller's jit/grad: fail at run time
        def guard(leaf):
            for code in (_NON_FINITE, _SOLVER_FAILED):
                leaf = eqx.error_if(leaf, status == code, _failure_message(code, max_steps))
            return leaf

        return jax.tree.map(guard, result)
    if int(status) != _OK:
        raise SimulationError(_failure_message(int(status), max_steps))
    return result


def simulate(
    params: Params,
    u: ArrayLike,
    *,
    dt: float,
    x0: ArrayLike | None = None,
    method: str = "zoh",
    plant: str | Plant | None = None,
    rtol: float = DEFAULT_TOLERANCES.rtol,
    atol: float = DEFAULT_TOLERANCES.atol,
    max_steps: int = DEFAULT_TOLERANCES.max_steps,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    autodiff: str = "reverse",
) -> Trajectory:
    """Simulate voltage records ``u`` (..., N) [V] sampled at ``dt`` [s] from ``x0`` (..., n).

    ``plant`` is the model structure (a :class:`~sysid.plants.Plant` or a spec such as
    ``"flexlink:2"``; default ``"flexjoint"``, n = 4). Leading batch axes of the parameter
    fields, of ``u`` and of ``x0`` broadcast together; the result has ``x`` of shape
    (batch..., N, n), the outputs ``y`` (batch..., N, p) and ``u`` broadcast to
    (batch..., N). The voltage reaching the motor is ``u`` delayed by ``params.delay``
    samples plus ``params.u0`` (:func:`effective_input`). ``method`` is ``"zoh"`` (exact ZOH
    of the linear model about the rest state) or ``"ode"`` (the nonlinear model, adaptive
    Tsit5 with tolerances ``rtol``/``atol``, restarted at each sample, at most
    ``max_steps`` steps per sample). Jitted: a call with new values of the same shapes does
    not recompile. Differentiable in ``params``, ``u`` and ``x0``: for ``"ode"``,
    ``autodiff="reverse"`` (``jax.grad``, ``jax.vjp``) or ``"forward"`` (``jax.jacfwd``,
    ``jax.jvp``), the mode the adaptive pass supports. Raises :class:`SimulationError` if
    the solver fails or a state becomes non-finite (inside a caller's ``jit``, an
    ``equinox`` runtime error with the same text).
    """
    plant, u, x0 = _checked_inputs(params, u, x0, dt=dt, method=method, plant=plant,
                                   autodiff=autodiff)
    t, x, status = simulate_with_status(
        params, u, x0=x0, dt=dt, method=method, plant=plant, rtol=rtol, atol=atol,
        max_steps=max_steps, coulomb_smoothing=coulomb_smoothing, autodiff=autodiff)
    x = _raise_on_failure(x, status, max_steps)
    if u.shape != x.shape[:-1]:
        u = jnp.broadcast_to(u, x.shape[:-1])
    return Trajectory(t=t, u=u, x=x, output_matrix=plant_output_matrix(plant, params),
                      state_names=plant.state_names, output_names=plant.output_names)


def simulate_reduce(
    params: Params,
    u: ArrayLike,
    reduce: Callable[[Array], Any],
    *,
    dt: float,
    x0: ArrayLike | None = None,
    outputs: Sequence[str] | None = None,
    method: str = "zoh",
    plant: str | Plant | None = None,
    rtol: float = DEFAULT_TOLERANCES.rtol,
    atol: float = DEFAULT_TOLERANCES.atol,
    max_steps: int = DEFAULT_TOLERANCES.max_steps,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    autodiff: str = "reverse",
) -> Any:
    """``reduce`` of each simulated trajectory's outputs, without the batch's states.

    For Monte Carlo studies that need a few numbers per trajectory (a loss, a peak, a
    settling time): ``reduce(y)`` maps one trajectory's outputs y (N, p) — the plant's
    outputs named in ``outputs`` (default all of ``plant.output_names``, in that order) —
    to a pytree of arrays; it is called under ``jax.vmap``, so it must be a JAX function.
    The result is that pytree with the batch axes (batch...) of :func:`simulate` in front of
    each leaf. The batch runs in chunks of a few hundred trajectories whose outputs stay in
    cache; ``"zoh"`` never forms the states at all (its blocked product is (n + L) × (L·p)
    rather than (L·n) wide), so it is about 2–4× faster than :func:`simulate` plus the same
    reduction at B = 1024 (``experiments/bench_simulate.py``). The other arguments, the
    failure handling and the derivatives are those of :func:`simulate`. Jitted, with
    ``reduce`` part of the compiled program's key: pass the same function object to reuse it.
    """
    if not callable(reduce):
        raise ArgumentError(f"reduce must be a function of the outputs (N, p), got {reduce!r}",
                            argument="reduce")
    plant, u, x0 = _checked_inputs(params, u, x0, dt=dt, method=method, plant=plant,
                                   autodiff=autodiff)
    names = plant.output_names if outputs is None else tuple(outputs)
    unknown = [name for name in names if name not in plant.output_names]
    if unknown or not names:
        raise ArgumentError(f"outputs must name some of {', '.join(plant.output_names)} for "
                            f"plant {plant.spec}, got {list(names)}", argument="outputs")
    _, result, status = _simulate(
        params, u, x0, dt, plant=plant, method=method, rtol=rtol, atol=atol,
        max_steps=max_steps, coulomb_smoothing=coulomb_smoothing, autodiff=autodiff,
        reduce=reduce, outputs=tuple(plant.output_names.index(name) for name in names))
    return _raise_on_failure(result, status, max_steps)


@functools.partial(jax.jit, static_argnums=0)
def plant_output_matrix(plant: Plant, params: Params) -> Array:
    """``plant.output_matrix(params)`` as one compiled call (eagerly, it is several small
    operations, each compiled on its own the first time a process meets it)."""
    return plant.output_matrix(params)


def simulate_with_status(params, u, *, x0, dt, method="zoh", plant=None,
                         rtol=DEFAULT_TOLERANCES.rtol, atol=DEFAULT_TOLERANCES.atol,
                         max_steps=DEFAULT_TOLERANCES.max_steps,
                         coulomb_smoothing=COULOMB_SMOOTHING, autodiff="reverse"):
    """:func:`simulate` without the checks: ``(t, x, status)``, status 0 when it went
    well (for callers that handle failures themselves inside their own ``jit``, like the
    fit). ``u`` and ``x0`` must already be float arrays of one dtype."""
    static = dict(plant=get_plant(plant), method=method, rtol=rtol, atol=atol,
                  max_steps=max_steps, coulomb_smoothing=coulomb_smoothing, autodiff=autodiff)
    return _export.call(_simulate, static, params, u, x0, dt)


def shard_batch(tree, *, devices=None):
    """Place every array leaf of ``tree`` with its leading (batch) axis split over ``devices``.

    ``devices`` defaults to all JAX devices; leaves with no axes, or whose leading axis does
    not divide by the device count, are replicated. Feed the result to :func:`simulate`:
    jit propagates the sharding, so each device simulates its share of the batch.
    """
    devices = jax.devices() if devices is None else list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def place(leaf):
        leaf = jnp.asarray(leaf)
        if leaf.ndim and leaf.shape[0] % len(devices) == 0:
            return jax.device_put(leaf, split)
        return jax.device_put(leaf, replicated)

    return jax.tree.map(place, tree)


def synthesize(params: Params, commanded: np.ndarray, *, dt: float,
               x0: np.ndarray | None = None, method: str = "ode", noise: float = 0.0,
               quantize: int | None = None, saturate: float | None = None, seed: int = 0,
               plant=None) -> Experiment:
    """The log a DAQ would record when ``commanded`` (N,) [V] drives ``plant`` (default
    ``flexjoint``; a :class:`~sysid.plants.Plant` or spec whose measured channels are θ and
    α).

    The voltage is clipped to ±``saturate`` V (the clipped voltage is logged as ``u``); the
    plant sees it ``params.delay`` samples late (zeros first) and offset by ``params.u0``;
    N(0, ``noise``²) rad noise from ``numpy.random.default_rng(seed)`` is added to θ and α
    (θ's N draws, then α's; α as the gauge reads it), which are then rounded to the nearest
    of ``quantize`` counts per revolution. Raises :class:`~sysid.SimulationError` if the
    simulation fails.
    """
    u = np.asarray(commanded, dtype=float)
    if saturate is not None:
        u = np.clip(u, -saturate, saturate)
    traj = simulate(params, u, dt=dt, x0=x0, method=method, plant=plant)
    angles = np.stack([np.asarray(traj.theta), np.asarray(traj.alpha)])  # (2, N)
    if noise > 0:
        angles += np.random.default_rng(seed).normal(0.0, noise, angles.shape)
    if quantize is not None:
        count = 2.0 * np.pi / quantize
        angles = np.round(angles / count) * count + 0.0  # + 0.0: no "-0.0" in the log
    t = dt * np.arange(u.shape[0])
    return Experiment(t=t, u=u, theta=angles[0], alpha=angles[1], dt=dt)
