r"""The rotary flexible joint: Lagrange vector field, energy, linearisation, modes (MODEL.md §2–3).

State ``x = [θ, α, θ̇, α̇]`` (rad, rad, rad/s, rad/s): hub angle θ, arm deflection α relative
to the hub; the tip angle is θ + α. Input: motor voltage V. With τ = bV·V − Bemf·θ̇ the motor
torque on the load shaft,

    θ̈       = ( Ks α + Bl α̇ − Beq θ̇ − Tc·tanh(θ̇/ε) + τ ) / Jh
    θ̈ + α̈  = ( −Ks α − Bl α̇ − m g h sin(θ + α) ) / Jl

All functions are pure and broadcast over leading batch axes of the parameter fields and of
``x``/``u``; they are jit-, vmap- and grad-compatible.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .errors import ParamsError
from .params import Params, check_laws

COULOMB_SMOOTHING = 0.02
"""Default ε [rad/s] of the smooth Coulomb sign tanh(θ̇/ε)."""

OUTPUT_NAMES: tuple[str, ...] = ("theta", "alpha", "tip")
"""The rows of the output matrix C: hub angle, deflection, tip angle (all rad)."""

STATE_NAMES: tuple[str, ...] = ("theta", "alpha", "theta_dot", "alpha_dot")
"""The components of the state vector, in order."""


def motor_gains(params: Params) -> tuple[Array, Array]:
    """Voltage gain bV [N m/V] and back-EMF damping Bemf [N m s/rad] on the load shaft.

    τ = bV·V − Bemf·θ̇ with bV = ηg ηm Kt Kg / Rm and Bemf = ηg ηm Kt Km Kg² / Rm.
    """
    p = params
    gain = jnp.asarray(p.eta_g) * p.eta_m * p.Kt * p.Kg / p.Rm
    return gain, gain * p.Km * p.Kg


def vector_field(
    params: Params, x: ArrayLike, u: ArrayLike, *, coulomb_smoothing: float = COULOMB_SMOOTHING
) -> Array:
    """dx/dt, shape (..., 4), at state ``x`` (..., 4) and voltage ``u`` (...) [V]."""
    x = jnp.asarray(x)
    rates = state_rates(rate_coefficients(params), *(x[..., i] for i in range(4)), u,
                        coulomb_smoothing=coulomb_smoothing)
    return jnp.stack(jnp.broadcast_arrays(*rates), -1)


class RateCoefficients(NamedTuple):
    """The eight combinations of parameters the equations of motion use (SI, per inertia).

    θ̈ = hub_stiffness·α + hub_joint_damping·α̇ − hub_damping·θ̇ − hub_friction·tanh(θ̇/ε)
        + hub_voltage_gain·V;  θ̈ + α̈ = −tip_stiffness·α − tip_damping·α̇ − tip_gravity·sin(θ+α).
    Computing them once per simulation keeps divisions and parameter cotangents out of the
    per-step work.
    """

    hub_stiffness: Array
    hub_joint_damping: Array
    hub_damping: Array
    hub_friction: Array
    hub_voltage_gain: Array
    tip_stiffness: Array
    tip_damping: Array
    tip_gravity: Array


def rate_coefficients(params: Params) -> RateCoefficients:
    """The :class:`RateCoefficients` of a parameter set (broadcast over its batch axes)."""
    p = params
    b_v, b_emf = motor_gains(p)
    jh, jl = jnp.asarray(p.Jh), jnp.asarray(p.Jl)
    return RateCoefficients(
        hub_stiffness=p.Ks / jh, hub_joint_damping=p.Bl / jh, hub_damping=(p.Beq + b_emf) / jh,
        hub_friction=p.Tc / jh, hub_voltage_gain=b_v / jh, tip_stiffness=p.Ks / jl,
        tip_damping=p.Bl / jl, tip_gravity=p.m * p.g * p.h / jl,
    )


def state_rates(
    c: RateCoefficients, theta, alpha, theta_dot, alpha_dot, u, *,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
) -> tuple[Array, Array, Array, Array]:
    """The four components of dx/dt from the four state components (any broadcast shapes).

    The component form of :func:`vector_field`, for callers that keep the batch on the minor
    axis and the coefficients outside their time loop (the nonlinear simulator).
    """
    hub_acc = (c.hub_stiffness * alpha + c.hub_joint_damping * alpha_dot
               - c.hub_damping * theta_dot + c.hub_voltage_gain * u
               - c.hub_friction * jnp.tanh(theta_dot / coulomb_smoothing))
    tip_acc = (-c.tip_stiffness * alpha - c.tip_damping * alpha_dot
               - c.tip_gravity * jnp.sin(theta + alpha))
    return theta_dot, alpha_dot, hub_acc, tip_acc - hub_acc


def energy(params: Params, x: ArrayLike) -> Array:
    """Mechanical energy [J], shape (...): hub and link kinetic, spring and gravity potential."""
    p = params
    x = jnp.asarray(x)
    theta, alpha, theta_dot, alpha_dot = (x[..., i] for i in range(4))
    kinetic = 0.5 * p.Jh * theta_dot**2 + 0.5 * p.Jl * (theta_dot + alpha_dot) ** 2
    potential = 0.5 * p.Ks * alpha**2 + p.m * p.g * p.h * (1.0 - jnp.cos(theta + alpha))
    return kinetic + potential


class LinearModel(eqx.Module):
    """Continuous-time state space ẋ = A x + B V, y = C x + D V (y = [θ, α, tip]).

    Shapes: ``A`` (..., 4, 4), ``B`` (..., 4, 1), ``C`` (3, 4), ``D`` (3, 1); leading axes
    follow the parameter batch.
    """

    A: Array
    B: Array
    C: Array
    D: Array


_C = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [1.0, 1.0, 0, 0]])


def linear_model(params: Params, *, gravity: bool = True) -> LinearModel:
    """Closed-form linear model of MODEL.md §3 (viscous damping only; Coulomb friction dropped).

    ``gravity=True`` linearises about the hanging rest (A₄₁ and A₄₂ gain −m g h/Jl; no change
    when g = 0); ``gravity=False`` is the thesis's linearisation "assuming gravity is zero".
    """
    p = params
    b_v, b_emf = motor_gains(p)
    b_eff = p.Beq + b_emf
    jh, jl = jnp.asarray(p.Jh), jnp.asarray(p.Jl)
    stiff_sum = p.Ks * (jh + jl) / (jh * jl)
    grav = p.m * p.g * p.h / jl if gravity else 0.0 * jl
    zero, one = jnp.zeros_like(jh), jnp.ones_like(jh)
    rows = [
        [zero, zero, one, zero],
        [zero, zero, zero, one],
        [zero, p.Ks / jh, -b_eff / jh, p.Bl / jh],
        [-grav, -stiff_sum - grav, b_eff / jh, -p.Bl * (jh + jl) / (jh * jl)],
    ]
    shape = jnp.broadcast_shapes(*(jnp.shape(e) for row in rows for e in row))
    A = jnp.stack([jnp.stack([jnp.broadcast_to(e, shape) for e in row], -1) for row in rows], -2)
    shape = jnp.broadcast_shapes(shape, jnp.shape(b_v / jh))
    A = jnp.broadcast_to(A, shape + (4, 4))
    Bcol = jnp.stack([jnp.broadcast_to(e, shape) for e in (zero, zero, b_v / jh, -b_v / jh)],
                     -1)[..., None]
    dtype = A.dtype
    return LinearModel(A=A, B=Bcol, C=jnp.asarray(_C, dtype), D=jnp.zeros((3, 1), dtype))


def linearize(
    params: Params,
    x_eq: ArrayLike | None = None,
    u_eq: ArrayLike = 0.0,
    *,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
) -> LinearModel:
    """Jacobian linearisation of :func:`vector_field` about ``(x_eq, u_eq)`` by autodiff.

    Unbatched parameters (``jax.vmap`` it for a batch). ``x_eq`` defaults to the hanging rest
    x = 0. With Tc > 0 the smoothed Coulomb term adds Tc/(ε Jh) of damping at θ̇ = 0.
    """
    dtype = jnp.result_type(float, *(jnp.asarray(v) for v in jax.tree.leaves(params)))
    x_eq = jnp.zeros(4, dtype) if x_eq is None else jnp.asarray(x_eq, dtype)
    u_eq = jnp.asarray(u_eq, dtype)

    def f(x, u):
        return vector_field(params, x, u, coulomb_smoothing=coulomb_smoothing)

    A, b = jax.jacfwd(f, argnums=(0, 1))(x_eq, u_eq)
    return LinearModel(A=A, B=b[:, None], C=jnp.asarray(_C, dtype), D=jnp.zeros((3, 1), dtype))


class Modes(eqx.Module):
    """Modal summary of the linear model (MODEL.md §3); leading axes follow the parameter batch.

    - ``poles`` (..., 4) complex [1/s], sorted by real part (slowest first);
    - ``pole_hz`` (..., 4): |λ|/2π of each pole; ``pole_damping`` (..., 4): −Re λ/|λ|
      (1 for a stable real pole, NaN for λ ≈ 0);
    - ``free_free_hz``: (1/2π)·√(Ks (Jh+Jl)/(Jh Jl)), the thesis's ft (springs only);
    - ``hub_fixed_hz``: (1/2π)·√(Ks/Jl), the arm mode with the hub held still;
    - ``oscillatory_hz``: |λ|/2π of the least-damped complex pole pair of A (NaN if none);
    - ``damping_ratio``: −Re λ/|λ| of that pair (NaN if none).
    """

    poles: np.ndarray
    pole_hz: np.ndarray
    pole_damping: np.ndarray
    free_free_hz: np.ndarray
    hub_fixed_hz: np.ndarray
    oscillatory_hz: np.ndarray
    damping_ratio: np.ndarray


def pair_damping(poles: ArrayLike) -> np.ndarray:
    """ζ = −Re λ/|λ| of each pole λ (..., n) that is the upper member of a complex pair
    (Im λ > 1e-9·max(|λ|, 1)), +inf for real poles and lower members; shape (..., n)."""
    poles = np.asarray(poles)
    magnitude = np.abs(poles)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(poles.imag > 1e-9 * np.maximum(magnitude, 1.0), -poles.real / magnitude,
                        np.inf)


def least_damped_pair(poles: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The least-damped complex pole pair among ``poles`` (..., n): its index along the last
    axis (of the member with Im > 0), its natural frequency ωn = |λ| [rad/s] and damping ζ;
    ωn and ζ are NaN (the index arbitrary) where there is no complex pair. The one routine
    behind :func:`modes`, the shaper's arm mode and the closed loop's mode."""
    poles = np.asarray(poles)
    zeta = pair_damping(poles)
    best = np.argmin(zeta, axis=-1)
    zeta_best = np.take_along_axis(zeta, best[..., None], -1)[..., 0]
    omega_best = np.take_along_axis(np.abs(poles), best[..., None], -1)[..., 0]
    has_pair = np.isfinite(zeta_best)
    return best, np.where(has_pair, omega_best, np.nan), np.where(has_pair, zeta_best, np.nan)


def modes(params: Params, *, gravity: bool = True) -> Modes:
    """Poles, the three natural frequencies of MODEL.md §3 and the damping of the arm mode.

    Evaluated with numpy (not traceable); ``gravity`` as in :func:`linear_model`. Raises
    :class:`~sysid.ParamsError` for a set that breaks a physical law (e.g. one rebuilt by
    ``jax.tree.map``, which bypasses the check on construction) or whose linear model
    overflows.
    """
    check_laws(params, source="modes: params")
    A = np.asarray(linear_model(params, gravity=gravity).A, dtype=float)
    if not np.all(np.isfinite(A)):
        raise ParamsError("modes: params: the linear model has non-finite entries (the "
                          "parameter values are too extreme for float arithmetic)",
                          argument="params")
    poles = np.linalg.eigvals(A)
    order = np.argsort(-poles.real, axis=-1, kind="stable")
    poles = np.take_along_axis(poles, order, -1)
    magnitude = np.abs(poles)
    _, omega_best, zeta_best = least_damped_pair(poles)
    has_pair = np.isfinite(zeta_best)
    jh, jl, ks = (np.asarray(v, dtype=float) for v in (params.Jh, params.Jl, params.Ks))
    with np.errstate(invalid="ignore", divide="ignore"):
        tiny = 1e-9 * np.max(magnitude, axis=-1, keepdims=True)
        pole_damping = np.where(magnitude > tiny, -poles.real / magnitude, np.nan)
    return Modes(
        poles=poles,
        pole_hz=magnitude / (2 * np.pi),
        pole_damping=pole_damping,
        free_free_hz=np.sqrt(ks * (jh + jl) / (jh * jl)) / (2 * np.pi),
        hub_fixed_hz=np.sqrt(ks / jl) / (2 * np.pi),
        oscillatory_hz=np.where(has_pair, omega_best / (2 * np.pi), np.nan),
        damping_ratio=np.where(has_pair, zeta_best, np.nan),
    )


def critical_voltage(params: Params) -> Array:
    """Voltage [V] above which a vertical arm has no static equilibrium (∞ when g = 0).

    At rest the hub torque bV·V must be carried by gravity: sin(θ+α) = bV V/(m g h) ≤ 1.
    ∞ too when the motor gives no torque (Kt = 0). Raises :class:`~sysid.ParamsError` for a
    concrete set that breaks a physical law.
    """
    check_laws(params, source="critical_voltage: params")
    b_v, _ = motor_gains(params)
    weight = jnp.asarray(params.m) * params.g * params.h
    return jnp.where(weight > 0, weight / b_v, jnp.inf)


def static_equilibrium(params: Params, voltage: ArrayLike) -> Array:
    """The rest state [θ, α, 0, 0] under a constant ``voltage`` (...), shape (..., 4).

    α = −bV V/Ks and sin(θ + α) = bV V/(m g h), on the branch with the arm below the pivot;
    NaN where ``voltage`` exceeds :func:`critical_voltage` (no equilibrium) or g = 0 and
    V ≠ 0 (the hub turns forever).
    """
    b_v, _ = motor_gains(params)
    torque = b_v * jnp.asarray(voltage)
    alpha = -torque / params.Ks
    weight = jnp.asarray(params.m) * params.g * params.h
    ratio = jnp.where(torque == 0, 0.0, torque / jnp.where(weight > 0, weight, jnp.nan))
    tip = jnp.where(jnp.abs(ratio) <= 1, jnp.arcsin(jnp.clip(ratio, -1, 1)), jnp.nan)
    alpha = jnp.where(jnp.isnan(tip), jnp.nan, alpha)
    zero = jnp.zeros_like(tip)
    return jnp.stack(jnp.broadcast_arrays(tip - alpha, alpha, zero, zero), -1)
