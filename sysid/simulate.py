"""Jitted, batched, differentiable simulation of sampled voltage records.

Sampling convention (MODEL.md §1): row k holds t_k = k·dt and the state at t_k; the voltage
u_k is held on [t_k, t_{k+1}). Two methods:

- ``"zoh"``: the exact zero-order-hold discretisation (matrix exponential) of the linear
  model about the hanging rest (:func:`sysid.model.linear_model`), run as a two-level blocked
  recursion so each sequential step does batched work (small float64 scans are slow on CPU).
- ``"ode"``: the nonlinear model (gravity, Coulomb friction) integrated by diffrax with an
  adaptive Tsit5 step and the solver restarted at every sample, so the held input never
  crosses a step.

Float64 is recommended (``jax.config.update("jax_enable_x64", True)`` before any array is
made); ``import sysid`` does not change it.
"""

from __future__ import annotations

import functools
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .model import COULOMB_SMOOTHING, linear_model, vector_field
from .params import Params

METHODS = ("zoh", "ode")


class Trajectory(eqx.Module):
    """A simulated (or logged) record. Shapes: ``t`` (N,) s, ``u`` (..., N) V, ``x`` (..., N, 4).

    ``x[..., k, :]`` is the state [θ, α, θ̇, α̇] at ``t[k]``; ``u[..., k]`` is held on
    [t_k, t_{k+1}).
    """

    t: Array
    u: Array
    x: Array

    @property
    def theta(self) -> Array:
        """Hub angle θ [rad], shape (..., N)."""
        return self.x[..., 0]

    @property
    def alpha(self) -> Array:
        """Joint deflection α [rad], shape (..., N)."""
        return self.x[..., 1]

    @property
    def theta_dot(self) -> Array:
        """Hub rate θ̇ [rad/s], shape (..., N)."""
        return self.x[..., 2]

    @property
    def alpha_dot(self) -> Array:
        """Deflection rate α̇ [rad/s], shape (..., N)."""
        return self.x[..., 3]

    @property
    def tip(self) -> Array:
        """Tip angle θ + α [rad], shape (..., N)."""
        return self.x[..., 0] + self.x[..., 1]


def discretize(params: Params, dt: ArrayLike) -> tuple[Array, Array]:
    """Exact ZOH discretisation of :func:`~sysid.model.linear_model` (hanging rest).

    Returns ``Ad`` (..., 4, 4) = e^{A dt} and ``Bd`` (..., 4) = ∫₀^dt e^{A s} ds · B, from one
    matrix exponential of the augmented matrix [[A, B], [0, 0]]·dt.
    """
    lin = linear_model(params, gravity=True)
    batch = lin.A.shape[:-2]
    top = jnp.concatenate([lin.A, lin.B], -1)
    augmented = jnp.concatenate([top, jnp.zeros(batch + (1, 5), top.dtype)], -2) * dt
    e = jax.scipy.linalg.expm(augmented)
    return e[..., :4, :4], e[..., :4, 4]


def _apply(a: Array, z: Array) -> Array:
    """a @ z on the last axis; ``a`` (P, 4, 4), ``z`` (P or B, ..., 4) with P ∈ {1, B}."""
    a = a.reshape(a.shape[:1] + (1,) * (z.ndim - 2) + a.shape[1:])
    return jnp.sum(a * z[..., None, :], -1)


def _zoh(ad: Array, bd: Array, u: Array, x0: Array) -> Array:
    """States (B, N, 4) of x_{k+1} = Ad x_k + Bd u_k; ``ad`` (P,4,4), ``bd`` (P,4), P ∈ {1, B}.

    Two levels: the N samples are cut into nb blocks of L ≈ √(N/2); a scan over the L
    in-block steps runs all blocks at once (first from zero, to get each block's forced end
    state), a scan over the nb blocks chains the block start states with Ad^L, and a second
    in-block scan produces every state. About 2L + nb sequential steps instead of N.
    """
    batch, n = u.shape
    length = max(1, round(math.sqrt(n / 2)))
    n_blocks = -(-n // length)
    u_blocks = jnp.pad(u, ((0, 0), (0, n_blocks * length - n))).reshape(batch, n_blocks, length)
    u_steps = jnp.moveaxis(u_blocks, -1, 0)  # (L, B, nb)
    bd_b = bd[:, None, :]

    def in_block(z, u_k):
        return _apply(ad, z) + bd_b * u_k[..., None], z

    forced_end, _ = jax.lax.scan(in_block, jnp.zeros((batch, n_blocks, 4), u.dtype), u_steps)
    ad_block = jnp.linalg.matrix_power(ad, length)

    def across_blocks(s, end):
        return _apply(ad_block, s) + end, s

    _, starts = jax.lax.scan(across_blocks, x0, jnp.moveaxis(forced_end, 1, 0))
    _, states = jax.lax.scan(in_block, jnp.moveaxis(starts, 0, 1), u_steps)  # (L, B, nb, 4)
    states = jnp.transpose(states, (1, 2, 0, 3)).reshape(batch, n_blocks * length, 4)
    return states[:, :n]


def _ode(
    params: Params, u: Array, x0: Array, dt: Array, *, rtol: float, atol: float,
    max_steps: int, coulomb_smoothing: float,
) -> Array:
    """States (B, N, 4) of the nonlinear model; parameter leaves of shape () or (B,)."""
    term = diffrax.ODETerm(
        lambda t, y, args: vector_field(args[0], y, args[1], coulomb_smoothing=coulomb_smoothing)
    )
    solver = diffrax.Tsit5()
    controller = diffrax.PIDController(rtol=rtol, atol=atol)

    def one_sample(p, x, u_k):
        sol = diffrax.diffeqsolve(
            term, solver, 0.0, dt, dt, x, args=(p, u_k), stepsize_controller=controller,
            saveat=diffrax.SaveAt(t1=True), max_steps=max_steps,
        )
        return sol.ys[-1]

    param_axes = jax.tree.map(lambda leaf: 0 if jnp.ndim(leaf) else None, params)
    step_all = jax.vmap(one_sample, in_axes=(param_axes, 0, 0))

    @jax.checkpoint
    def body(x, u_k):
        return step_all(params, x, u_k), x

    _, states = jax.lax.scan(body, x0, u.T)
    return jnp.moveaxis(states, 0, 1)


@functools.partial(
    jax.jit, static_argnames=("method", "rtol", "atol", "max_steps", "coulomb_smoothing")
)
def _simulate(params, u, x0, dt, *, method, rtol, atol, max_steps, coulomb_smoothing):
    leaves = [jnp.asarray(v) for v in jax.tree.leaves(params)]
    param_batch = jnp.broadcast_shapes(*(leaf.shape for leaf in leaves))
    batch = jnp.broadcast_shapes(param_batch, u.shape[:-1], x0.shape[:-1])
    n = u.shape[-1]
    flat = math.prod(batch)
    u_flat = jnp.broadcast_to(u, batch + (n,)).reshape(flat, n)
    x0_flat = jnp.broadcast_to(x0, batch + (4,)).reshape(flat, 4)

    def flatten_params(leaf):
        if param_batch == ():
            return leaf
        return jnp.broadcast_to(leaf, batch).reshape(flat)

    p_flat = jax.tree.map(flatten_params, params)
    if method == "zoh":
        ad, bd = discretize(p_flat, dt)
        ad, bd = ad.reshape(-1, 4, 4), bd.reshape(-1, 4)
        x = _zoh(ad, bd, u_flat, x0_flat)
    else:
        x = _ode(p_flat, u_flat, x0_flat, dt, rtol=rtol, atol=atol, max_steps=max_steps,
                 coulomb_smoothing=coulomb_smoothing)
    x = eqx.error_if(
        x, ~jnp.all(jnp.isfinite(x)),
        "simulation produced non-finite states: check the parameters (positive inertias, "
        "stiffness and resistance), the input and dt",
    )
    t = jnp.arange(n, dtype=u.dtype) * dt
    return Trajectory(t=t, u=u_flat.reshape(batch + (n,)), x=x.reshape(batch + (n, 4)))


def simulate(
    params: Params,
    u: ArrayLike,
    *,
    dt: float,
    x0: ArrayLike | None = None,
    method: str = "zoh",
    rtol: float = 1e-9,
    atol: float = 1e-11,
    max_steps: int = 256,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
) -> Trajectory:
    """Simulate voltage records ``u`` (..., N) [V] sampled at ``dt`` [s] from ``x0`` (..., 4).

    Leading batch axes of the parameter fields, of ``u`` and of ``x0`` broadcast together;
    the result has ``x`` of shape (batch..., N, 4). ``method`` is ``"zoh"`` (exact ZOH of the
    linear model about the hanging rest) or ``"ode"`` (the nonlinear model, adaptive Tsit5
    with tolerances ``rtol``/``atol`` restarted at each sample, at most ``max_steps`` steps
    per sample). Jitted: a call with new values of the same shapes does not recompile.
    Differentiable in ``params``, ``u`` and ``x0``. Raises if the solver fails or a state
    becomes non-finite.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(dt, int | float | np.floating) and not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    u = jnp.asarray(u)
    dtype = jnp.result_type(float, u.dtype)
    u = u.astype(dtype)
    if u.ndim == 0:
        raise ValueError("u must have a time axis: shape (..., N)")
    x0 = jnp.zeros(4, dtype) if x0 is None else jnp.asarray(x0, dtype)
    if x0.shape[-1:] != (4,):
        raise ValueError(f"x0 must have shape (..., 4), got {x0.shape}")
    params = jax.tree.map(lambda v: jnp.asarray(v, dtype), params)
    return _simulate(params, u, x0, jnp.asarray(dt, dtype), method=method, rtol=rtol,
                     atol=atol, max_steps=max_steps, coulomb_smoothing=coulomb_smoothing)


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
