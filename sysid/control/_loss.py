"""The differentiable objective of :func:`~sysid.control.tune`: the constraint limits, the
optimisation vector's unpacking into gains and shaper, the sampled closed loop's state
matrix (with its delay line) and the jitted loss with its gradient."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..model import COULOMB_SMOOTHING
from ..shaping import Shaper
from ..tolerances import LOOP_TOLERANCES
from ..zoh import zoh_states
from ._loop import _loop, _step_reference, _tip_and_deflection_rows

FORWARD_MODE_MAX_SIZE = 16
"""The most unknowns for which :func:`use_forward_mode` may choose forward mode."""


class _Limits(NamedTuple):
    band: float  # rad, the tip band the search enforces after the target time
    overshoot: float  # rad
    alpha: float  # rad
    rho: float  # largest allowed |z| of the sampled closed loop


def _unpack(z, scale, base_shaper, co_design: bool, n_impulses: int):
    """Gains (n,) and shaper (amplitudes, times) from the optimisation vector z: the first
    n = ``scale.size`` entries are the gains over ``scale``, then (with ``co_design``) the
    impulse logits and the softplus-preimages of the gaps between impulse times."""
    size = scale.shape[-1]
    gains = z[:size] * scale
    if base_shaper is None:
        return gains, None
    if not co_design:
        return gains, base_shaper
    amplitudes = jax.nn.softmax(z[size:size + n_impulses])  # non-negative, summing to 1
    gaps = jax.nn.softplus(z[size + n_impulses:])  # increasing times from 0
    return gains, (amplitudes, jnp.concatenate([jnp.zeros(1, gaps.dtype), jnp.cumsum(gaps)]))


def _sampled_loop_matrix(ad: Array, bd: Array, gains: Array, delay: int, *, hub: int = 0,
                         dt: float = 0.0) -> Array:
    """The sampled closed loop's state matrix (B, n + d [+ 1], n + d [+ 1]) under u = −K x
    with the command ``delay`` d samples late: the state [x, b₀ … b_{d−1}] of the plant and
    the delay line, x⁺ = Ad x + Bd b₀, b_i⁺ = b_{i+1}, b_{d−1}⁺ = −K x (Ad x − Bd K x when
    d = 0). With n + 1 gains the integral ξ of the hub error is a further state:
    ξ⁺ = ξ − dt x[hub] and the command adds K_i ξ (``hub``, ``dt`` [s] place it)."""
    batch, size = bd.shape
    if gains.shape[-1] == size + 1:
        # the integral as a plant state: x' = [x, ξ], Ad' = [[Ad, 0], [−dt e_hub, 1]],
        # Bd' = [Bd, 0] and the gain row [K, −K_i] (u = −K' x')
        dtype = ad.dtype
        integrator_row = jnp.zeros(size + 1, dtype).at[hub].set(-dt).at[size].set(1.0)
        ad = jnp.concatenate([jnp.concatenate([ad, jnp.zeros((batch, size, 1), dtype)], -1),
                              jnp.broadcast_to(integrator_row, (batch, 1, size + 1))], -2)
        bd = jnp.concatenate([bd, jnp.zeros((batch, 1), dtype)], -1)
        gains = jnp.concatenate([gains[:size], -gains[size:]])
        size += 1
    if not delay:
        return ad - bd[:, :, None] * gains[None, None, :]
    dtype = ad.dtype
    plant_rows = jnp.concatenate([ad, bd[:, :, None],
                                  jnp.zeros((batch, size, delay - 1), dtype)], -1)
    shift_rows = jnp.concatenate([jnp.zeros((delay - 1, size + 1), dtype),
                                  jnp.eye(delay - 1, dtype=dtype)], -1)
    command_row = jnp.concatenate([-gains.astype(dtype), jnp.zeros(delay, dtype)])[None]
    lower = jnp.broadcast_to(jnp.concatenate([shift_rows, command_row]),
                             (batch, delay, size + delay))
    return jnp.concatenate([plant_rows, lower], -2)


def _feedforward_pair(z_ff, nominal, n: int, vmax: float, delay: int):
    """The two-degree-of-freedom pair of the optimisation vector's feedforward part
    ``z_ff`` (M,): u_ff (n,) = vmax · clip(z_ff, ±1), then the held ``nominal[3]`` V, and
    x_ref (n, size) the nominal model's exact-ZOH response to it (``nominal`` = (Ad (size,
    size), Bd (size,), bias u0 [V], hold [V]), the command ``delay`` samples late)."""
    ad, bd, bias, hold = nominal
    u = jnp.concatenate([vmax * jnp.clip(z_ff, -1.0, 1.0),
                         jnp.full(n - z_ff.shape[0], hold, z_ff.dtype)])
    applied = jnp.concatenate([jnp.zeros(delay, u.dtype), u])[:n] + bias
    x = zoh_states(ad[None], bd[None], applied[None], jnp.zeros((1, bd.shape[-1]), u.dtype))
    return u, x[0]


@functools.partial(jax.jit, static_argnames=("plant", "n", "dt", "vmax", "velocity",
                                             "co_design", "n_impulses", "method", "substeps",
                                             "integral_zone", "ff_length", "ff_delay",
                                             "forward_mode"))
def _tuning_loss(z, target, design_set, scale, base_shaper, step, limits: _Limits, ad, bd, *,
                 plant, n, dt, vmax, velocity, co_design, n_impulses, method, substeps,
                 integral_zone=math.inf, nominal=None, ff_length=0, ff_delay=0,
                 forward_mode=False):
    """Squared constraint violations (and a small tracking term) of a design, and its
    gradient; jitted once per static layout so that repeated designs do not recompile.
    With ``ff_length`` M > 0 the last M entries of z are the feedforward (no shaper then),
    and the loop runs u = u_ff + K (x_ref − x̂) (:func:`_feedforward_pair` of ``nominal``).
    ``forward_mode`` takes the gradient in forward mode, every direction of z at once
    (:func:`use_forward_mode` says when that is the faster)."""

    def loss(z):
        gains, sh = _unpack(z, scale, base_shaper, co_design, n_impulses)
        t = jnp.arange(n) * dt
        reference = _step_reference(step, n, dt, None if sh is None else Shaper(*sh))
        pair = {}
        if ff_length:
            u_ff, x_ref = _feedforward_pair(z[z.shape[0] - ff_length:], nominal, n, vmax,
                                            ff_delay)
            pair = dict(feedforward=u_ff, state_reference=x_ref)
        x, u, _, _ = _loop(design_set, gains, reference,
                           jnp.zeros(plant.n_states, reference.dtype), plant=plant, dt=dt,
                           vmax=vmax, method=method, velocity=velocity, filter_hz=50.0,
                           filter_zeta=0.9, substeps=substeps, rtol=LOOP_TOLERANCES.rtol,
                           atol=LOOP_TOLERANCES.atol, max_steps=LOOP_TOLERANCES.max_steps,
                           coulomb_smoothing=COULOMB_SMOOTHING, integral_zone=integral_zone,
                           **pair)
        tip_row, deflection_row = _tip_and_deflection_rows(
            plant.output_names, plant.hub_position,
            jnp.asarray(plant.output_matrix(design_set), x.dtype))
        tip = jnp.einsum("...n,...kn->...k", tip_row, x)
        deflection = jnp.einsum("...n,...kn->...k", deflection_row, x)
        sign = jnp.sign(step)
        error = (tip - step) * sign
        band_term = jnp.sum(jnp.where(t >= target,
                                      jax.nn.relu(jnp.abs(error) - limits.band) ** 2, 0.0))
        over_term = jnp.sum(jax.nn.relu(error - limits.overshoot) ** 2)
        alpha_term = jnp.sum(jax.nn.relu(jnp.abs(deflection) - limits.alpha) ** 2)
        closed = _sampled_loop_matrix(ad, bd, gains, design_set.delay, hub=plant.hub_position,
                                      dt=dt)
        rho = jnp.max(jnp.abs(jnp.linalg.eigvals(closed)))
        stab_term = jax.nn.relu(rho - limits.rho) ** 2 / dt**2
        tracking = jnp.mean(t * jnp.abs(error)) / (jnp.abs(step) * n * dt)
        return (band_term / limits.band**2 + over_term / limits.overshoot**2
                + alpha_term / limits.alpha**2 + 1e4 * stab_term + 1e-3 * tracking)

    if not forward_mode:
        return jax.value_and_grad(loss)(z)
    directions = jnp.eye(z.shape[0], dtype=z.dtype)
    return jax.vmap(lambda v: jax.jvp(loss, (z,), (v,)), out_axes=(None, 0))(directions)


def use_forward_mode(*, method: str, plants: int, size: int) -> bool:
    """Whether :func:`_tuning_loss` should take its gradient in forward mode: for the
    nonlinear loop of one plant and at most :data:`FORWARD_MODE_MAX_SIZE` unknowns. Each
    fixed Tsit5 step of one plant is a few hundred scalar operations, so the loop is bound
    by the cost of running an operation, not its width: carrying the ``size`` tangents with
    the primal costs little, while reverse mode runs the loop a second time, backwards,
    over stored residuals (measured on the real rig's integral design, 5 unknowns: 7.5 ms
    against 11.6 ms an evaluation). With several plants a step has real work, and with the
    linear loop the step is one small product: there reverse mode is as fast or faster
    (the Ks, Jl grid of nine plants, zoh: 1.7 ms reverse, 5.0 ms forward)."""
    return method == "ode" and plants == 1 and size <= FORWARD_MODE_MAX_SIZE
