r"""The model's physics as functions of a parameter set: vector field, energy, linearisation,
modes, static equilibrium (MODEL.md §2–3, §9).

The equations themselves live in the plants (:mod:`sysid.plants`); the functions here take
``plant=`` (default ``flexjoint``, state ``x = [θ, α, θ̇, α̇]`` in rad and rad/s; the tip
angle is θ + α). For the flexible joint, with τ = bV·V − Bemf·θ̇ the motor torque on the
load shaft,

    θ̈       = ( Ks α + Bl α̇ − Beq θ̇ − Tc·tanh(θ̇/ε) + τ ) / Jh
    θ̈ + α̈  = ( −Ks α − Bl α̇ − m g h sin(θ + α) ) / Jl

All functions are pure and broadcast over leading batch axes of the parameter fields and of
``x``/``u``; they are jit-, vmap- and grad-compatible, except :func:`modes` (numpy).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .errors import ParamsError
from .params import Params, check_laws
from .plants import FLEXJOINT, LinearModel, Plant, get_plant, motor_gains

COULOMB_SMOOTHING = 0.02
"""Default ε [rad/s] of the smooth Coulomb sign tanh(θ̇/ε)."""

OUTPUT_NAMES: tuple[str, ...] = FLEXJOINT.output_names
"""The rows of the output matrix C: hub angle, deflection, tip angle (all rad)."""

STATE_NAMES: tuple[str, ...] = FLEXJOINT.state_names
"""The components of the flexible joint's state vector, in order."""

__all__ = ["LinearModel", "motor_gains"]  # re-exported from sysid.plants


def vector_field(
    params: Params, x: ArrayLike, u: ArrayLike, *, coulomb_smoothing: float = COULOMB_SMOOTHING,
    plant: str | Plant | None = None,
) -> Array:
    """dx/dt, shape (..., n), at state ``x`` (..., n) and voltage ``u`` (...) [V] of ``plant``
    (default ``flexjoint``: n = 4); ``u`` is the voltage at the motor (bias and delay are
    the simulator's, :func:`sysid.simulate.effective_input`)."""
    return get_plant(plant).vector_field(params, x, u, coulomb_smoothing=coulomb_smoothing)


def energy(params: Params, x: ArrayLike, *, plant: str | Plant | None = None) -> Array:
    """Mechanical energy [J], shape (...): hub and link kinetic, spring and gravity potential."""
    return get_plant(plant).energy(params, x)


def linear_model(params: Params, *, gravity: bool = True,
                 plant: str | Plant | None = None) -> LinearModel:
    """Closed-form linear model of MODEL.md §3 (§9 for ``flexlink:N``; viscous damping only,
    Coulomb friction dropped), y = [θ, α_meas, tip].

    ``gravity=True`` linearises about the hanging rest (A₄₁ and A₄₂ gain −m g h/Jl; no change
    when g = 0); ``gravity=False`` is the thesis's linearisation "assuming gravity is zero".
    """
    return get_plant(plant).linear_model(params, gravity=gravity)


def linearize(
    params: Params,
    x_eq: ArrayLike | None = None,
    u_eq: ArrayLike = 0.0,
    *,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    plant: str | Plant | None = None,
) -> LinearModel:
    """Jacobian linearisation of :func:`vector_field` about ``(x_eq, u_eq)`` by autodiff.

    Unbatched parameters (``jax.vmap`` it for a batch). ``x_eq`` defaults to the hanging rest
    x = 0. With Tc > 0 the smoothed Coulomb term adds Tc/(ε Jh) of damping at θ̇ = 0.
    """
    return get_plant(plant).linearize(params, x_eq, u_eq, coulomb_smoothing=coulomb_smoothing)


class Modes(eqx.Module):
    """Modal summary of the linear model (MODEL.md §3, §9); leading axes follow the parameter
    batch.

    - ``poles`` (..., n) complex [1/s], sorted by real part (slowest first);
    - ``pole_hz`` (..., n): |λ|/2π of each pole; ``pole_damping`` (..., n): −Re λ/|λ|
      (1 for a stable real pole, NaN for λ ≈ 0);
    - ``free_free_hz``: (1/2π)·√(Ks (Jh+Jl)/(Jh Jl)), the thesis's ft (springs only, mode 1);
    - ``hub_fixed_hz``: (1/2π)·√(Ks/Jl), mode 1 with the hub held still;
    - ``oscillatory_hz``: |λ|/2π of the least-damped complex pole pair of A (NaN if none);
    - ``damping_ratio``: −Re λ/|λ| of that pair (NaN if none);
    - ``pair_hz`` and ``pair_damping`` (..., n//2): every complex pole pair, by rising
      frequency, NaN-padded (a ``flexlink:N`` plant has N).

    The mode-1 frequencies are NaN for a plant without ``Jl`` and ``Ks``.
    """

    poles: np.ndarray
    pole_hz: np.ndarray
    pole_damping: np.ndarray
    free_free_hz: np.ndarray
    hub_fixed_hz: np.ndarray
    oscillatory_hz: np.ndarray
    damping_ratio: np.ndarray
    pair_hz: np.ndarray
    pair_damping: np.ndarray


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


def oscillatory_pairs(poles: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Every complex pole pair among ``poles`` (..., n): natural frequencies ωn [rad/s] and
    dampings ζ, each (..., n//2), by rising ωn, NaN-padded where there are fewer pairs."""
    poles = np.asarray(poles)
    zeta = pair_damping(poles)
    is_pair = np.isfinite(zeta)
    omega = np.where(is_pair, np.abs(poles), np.inf)
    order = np.argsort(omega, axis=-1, kind="stable")
    omega = np.take_along_axis(omega, order, -1)[..., : poles.shape[-1] // 2]
    zeta = np.take_along_axis(zeta, order, -1)[..., : poles.shape[-1] // 2]
    found = np.isfinite(omega)
    return np.where(found, omega, np.nan), np.where(found, zeta, np.nan)


@functools.partial(jax.jit, static_argnames=("plant", "gravity"))
def _state_matrix(params: Params, *, plant: Plant, gravity: bool) -> Array:
    """The linear model's A as one compiled call (eagerly, its few dozen small operations
    cost about 5 ms per call, which every fit pays for its checks)."""
    return plant.linear_model(params, gravity=gravity).A


def modes(params: Params, *, gravity: bool = True, plant: str | Plant | None = None) -> Modes:
    """Poles, the natural frequencies of MODEL.md §3 and the damping of every oscillatory
    pair of ``plant`` (default ``flexjoint``).

    Evaluated with numpy (not traceable); ``gravity`` as in :func:`linear_model`. Raises
    :class:`~sysid.ParamsError` for a set that breaks a physical law (e.g. one rebuilt by
    ``jax.tree.map``, which bypasses the check on construction) or whose linear model
    overflows.
    """
    plant = get_plant(plant)
    check_laws(params, source="modes: params")
    plant.check_params(params, source="modes: params")
    A = np.asarray(_state_matrix(params, plant=plant, gravity=gravity), dtype=float)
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
    pair_omega, pair_zeta = oscillatory_pairs(poles)
    with np.errstate(invalid="ignore", divide="ignore"):
        tiny = 1e-9 * np.max(magnitude, axis=-1, keepdims=True)
        pole_damping = np.where(magnitude > tiny, -poles.real / magnitude, np.nan)
        if {"Jl", "Ks"} <= set(plant.param_names):
            jh, jl, ks = (np.asarray(v, dtype=float) for v in (params.Jh, params.Jl, params.Ks))
            free_free = np.sqrt(ks * (jh + jl) / (jh * jl)) / (2 * np.pi)
            hub_fixed = np.sqrt(ks / jl) / (2 * np.pi)
        else:
            free_free = hub_fixed = np.full(poles.shape[:-1], np.nan)
    return Modes(
        poles=poles,
        pole_hz=magnitude / (2 * np.pi),
        pole_damping=pole_damping,
        free_free_hz=free_free,
        hub_fixed_hz=hub_fixed,
        oscillatory_hz=np.where(has_pair, omega_best / (2 * np.pi), np.nan),
        damping_ratio=np.where(has_pair, zeta_best, np.nan),
        pair_hz=pair_omega / (2 * np.pi),
        pair_damping=pair_zeta,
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
