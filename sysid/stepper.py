"""The one Tsit5 stepper behind ``simulate(method="ode")`` and the nonlinear closed loop.

Both integrate the batch as one vectorised system, the state laid out as (n, B) so every
operation runs over the batch, and both hold the input constant within a sample. Two pieces:

- :func:`tsit5_step`: one explicit step of diffrax's Tsit5 tableau, unrolled (its stage loop
  costs more than the few stages of this small system), with the embedded error estimate;
- :func:`adaptive_step`: a ``diffrax.diffeqsolve`` across one sample with a PID controller,
  for the samples where the fixed steps miss their tolerances.

The error norm is the worst trajectory's RMS error (:func:`worst_rms`), so each trajectory of
the batch meets the tolerances on its own.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import Array

if TYPE_CHECKING:
    import diffrax

Rates = Callable[[Array, Array], Array]
"""``rates(y, u)``: the time derivative (n, B) of the state y (n, B) under the input u."""


@functools.cache
def _tableau():
    import diffrax  # imported when first needed: it takes a good part of `import sysid`

    return diffrax.Tsit5.tableau


def worst_rms(error: Array) -> Array:
    """The largest over the batch of the RMS over the state of ``error`` (n, B)."""
    return jnp.max(jnp.sqrt(jnp.mean(error**2, axis=0)))


def _combine(y: Array, h, weights, ks: list[Array]) -> Array:
    terms = [float(w) * k for w, k in zip(weights, ks, strict=False) if w != 0]
    return y + h * sum(terms[1:], terms[0])


def tsit5_step(rates: Rates, y: Array, u: Array, h, *, rtol: float, atol: float
               ) -> tuple[Array, Array]:
    """One Tsit5 step of length ``h`` [s] from ``y`` (n, B) under ``u``: the new state and
    its error ratio (the worst trajectory's RMS of error/(atol + rtol·|y|), ≤ 1 meets the
    tolerances; NaN where a state went non-finite). The ratio carries no gradient: it is a
    test, not an output."""
    tableau = _tableau()
    ks = [rates(y, u)]
    for row in tableau.a_lower:
        ks.append(rates(_combine(y, h, row, ks), u))
    y1 = _combine(y, h, tableau.b_sol, ks)
    y_error = _combine(jnp.zeros_like(y), h, tableau.b_error, ks)
    scale = atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y1))
    return y1, jax.lax.stop_gradient(worst_rms(y_error / scale))


def adaptive_step(rates: Rates, y: Array, u: Array, dt, *, rtol: float, atol: float,
                  max_steps: int, adjoint: diffrax.AbstractAdjoint | None = None
                  ) -> tuple[Array, Array]:
    """The state after one sample of ``dt`` [s] from ``y`` (n, B) under ``u`` by an adaptive
    Tsit5 ``diffeqsolve``, and whether the solver failed (bool)."""
    import diffrax

    term = diffrax.ODETerm(lambda t, state, args: rates(state, args))
    controller = diffrax.PIDController(rtol=rtol, atol=atol, norm=worst_rms)
    options = {} if adjoint is None else {"adjoint": adjoint}
    sol = diffrax.diffeqsolve(term, diffrax.Tsit5(), 0.0, dt, dt, y, args=u,
                              stepsize_controller=controller, saveat=diffrax.SaveAt(t1=True),
                              max_steps=max_steps, throw=False, **options)
    return sol.ys[-1], sol.result != diffrax.RESULTS.successful
