r"""The flexible joint (MODEL.md §2–3) and the N-mode flexible link (MODEL.md §9) on one hub.

State x = [θ, α₁ … α_N, θ̇, α̇₁ … α̇_N] (rad, rad/s). With τ = bV·V − Bemf·θ̇ the motor
torque on the load shaft (bV = ηg ηm Kt Kg/Rm, Bemf = bV Km Kg) and V the effective voltage
(bias and delay applied by the simulator),

    Jh θ̈              = τ − Beq θ̇ − Tc tanh(θ̇/ε) + Σᵢ (Ks_i α_i + Bl_i α̇_i)
    Jl_i (θ̈ + α̈_i)    = −Ks_i α_i − Bl_i α̇_i − [i = 1] m g h sin(θ + α₁)

Mode 1 uses (Jl, Ks, Bl); mode i ≥ 2 uses (Jl{i}, Ks{i}, Bl{i}) and the gauge weight c{i}.
Outputs: θ; the deflection channel as its gauge reads it, α_meas = gs·(α₁ + Σ_{i≥2} c_i α_i);
the tip θ + Σᵢ α_i. With N = 1 (and gs = 1) this is exactly the flexible joint of §2, which
is :data:`FLEXJOINT` with its historical state names.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..params import Params
from ._base import LinearModel, Plant

MAX_MODES = 3
"""The most link modes :class:`FlexLink` carries (the fields of :class:`~sysid.Params`)."""

TORQUE_TO_EMF_BAND = (0.5, 2.0)
"""The range of Kt/Km :meth:`FlexLink.consistency` accepts. A DC motor's torque constant
[N m/A] and back-EMF constant [V s/rad] are one number in SI (the power balance Kt·i·ω =
Km·ω·i); the model's efficiencies ηg ηm carry the losses, so a fit that moves Kt/Km far
from 1 has absorbed something else: angles logged in degrees read as radians scale Kt by
57.3 and Km by 1/57.3 (Kt/Km = 3283) while every FIT stays the same, since only Kt·c and
Km/c are seen. The Quanser data sheet's 7.683e-3 / 7.678e-3 is 1.0007; a factor 2 either
way leaves room for a rig whose constants are quoted on another basis."""


def motor_gains(params: Params) -> tuple[Array, Array]:
    """Voltage gain bV [N m/V] and back-EMF damping Bemf [N m s/rad] on the load shaft.

    τ = bV·V − Bemf·θ̇ with bV = ηg ηm Kt Kg / Rm and Bemf = ηg ηm Kt Km Kg² / Rm.
    """
    p = params
    gain = jnp.asarray(p.eta_g) * p.eta_m * p.Kt * p.Kg / p.Rm
    return gain, gain * p.Km * p.Kg


def mode_fields(i: int) -> tuple[str, str, str, str | None]:
    """The (inertia, stiffness, damping, gauge weight) field names of link mode ``i`` ≥ 1
    (mode 1 has no weight: c₁ ≡ 1)."""
    if i == 1:
        return "Jl", "Ks", "Bl", None
    return f"Jl{i}", f"Ks{i}", f"Bl{i}", f"c{i}"


class LinkCoefficients(eqx.Module):
    """The parameter combinations of the equations of motion (SI, per inertia), computed
    once per simulation so that divisions and parameter cotangents stay out of the steps.
    ``hub_stiffness`` etc. are tuples over the modes."""

    hub_stiffness: tuple       # Ks_i / Jh
    hub_joint_damping: tuple   # Bl_i / Jh
    hub_damping: Array         # (Beq + Bemf) / Jh
    hub_friction: Array        # Tc / Jh
    hub_voltage_gain: Array    # bV / Jh
    tip_stiffness: tuple       # Ks_i / Jl_i
    tip_damping: tuple         # Bl_i / Jl_i
    tip_gravity: Array         # m g h / Jl (mode 1)


class FlexLink(Plant):
    """``flexlink:N``: N parallel link modes on one hub (MODEL.md §9), 2N + 2 states."""

    modes: int = eqx.field(static=True, default=1)
    names: str = eqx.field(static=True, default="link")  # "joint": the §2 state names

    def __check_init__(self):
        if not (isinstance(self.modes, int) and 1 <= self.modes <= MAX_MODES):
            raise ValueError(f"flexlink: modes must be 1 … {MAX_MODES}, got {self.modes!r}")

    @property
    def spec(self) -> str:
        return "flexjoint" if self.names == "joint" else f"flexlink:{self.modes}"

    @property
    def state_names(self) -> tuple[str, ...]:
        if self.names == "joint":
            return ("theta", "alpha", "theta_dot", "alpha_dot")
        angles = ("theta",) + tuple(f"alpha{i}" for i in range(1, self.modes + 1))
        return angles + tuple(f"{name}_dot" for name in angles)

    @property
    def output_names(self) -> tuple[str, ...]:
        return ("theta", "alpha", "tip")

    @property
    def measured(self) -> tuple[str, ...]:
        return ("theta", "alpha")

    @property
    def hub_position(self) -> int:
        return 0

    @property
    def hub_rate(self) -> int:
        return self.modes + 1

    @property
    def oscillatory_count(self) -> int:
        return self.modes

    @property
    def nonlinear_parameters(self) -> tuple[str, ...]:
        """The hub's Coulomb friction (tanh-smoothed; zero slope at rest, so the linear
        model has no trace of it)."""
        return ("Tc",)

    def consistency(self, params: Params, *, free=None) -> list[str]:
        """Kt/Km outside :data:`TORQUE_TO_EMF_BAND` when Kt or Km was fitted (``free``)."""
        if free is not None and not {"Kt", "Km"} & set(free):
            return []
        kt, km = float(params.Kt), float(params.Km)
        low, high = TORQUE_TO_EMF_BAND
        if not (kt > 0 and km > 0) or low <= kt / km <= high:
            return []
        ratio = kt / km
        hint = ("if the log's angles are in degrees, read it with --units deg (a scale c on "
                "both angles gives Kt·c and Km/c, which no FIT can see)" if ratio > high else
                "check the angles' units and scales (--units, --scale) and the fixed motor "
                "and gear constants (Kg, Rm, the efficiencies)")
        return [f"Kt/Km = {ratio:.3g} (Kt {kt:.4g} N m/A, Km {km:.4g} V s/rad) is outside "
                f"{low:g} … {high:g}: a DC motor's torque and back-EMF constants are equal in "
                f"SI; {hint}"]

    @property
    def higher_mode_parameters(self) -> tuple[tuple[str, ...], ...]:
        """(Ks_i, Jl_i, Bl_i, c_i) of each mode i = 2 … N."""
        return tuple((f"Ks{i}", f"Jl{i}", f"Bl{i}", f"c{i}") for i in range(2, self.modes + 1))

    @property
    def param_names(self) -> tuple[str, ...]:
        names = ["Jh", "Beq", "Km", "Kt", "Kg", "Rm", "eta_g", "eta_m", "m", "h", "g", "Tc",
                 "u0", "delay", "gs"]
        for i in range(1, self.modes + 1):
            names.extend(n for n in mode_fields(i) if n is not None)
        return tuple(names)

    def mode_params(self, params: Params) -> list[tuple]:
        """Per mode i = 1 … N: (Jl_i, Ks_i, Bl_i, c_i) with c₁ = 1."""
        out = []
        for i in range(1, self.modes + 1):
            jl, ks, bl, c = mode_fields(i)
            out.append((getattr(params, jl), getattr(params, ks), getattr(params, bl),
                        1.0 if c is None else getattr(params, c)))
        return out

    def coefficients(self, params: Params) -> LinkCoefficients:
        p = params
        b_v, b_emf = motor_gains(p)
        jh = jnp.asarray(p.Jh)
        modes = self.mode_params(p)
        return LinkCoefficients(
            hub_stiffness=tuple(ks / jh for _, ks, _, _ in modes),
            hub_joint_damping=tuple(bl / jh for _, _, bl, _ in modes),
            hub_damping=(p.Beq + b_emf) / jh, hub_friction=p.Tc / jh,
            hub_voltage_gain=b_v / jh,
            tip_stiffness=tuple(ks / jnp.asarray(jl) for jl, ks, _, _ in modes),
            tip_damping=tuple(bl / jnp.asarray(jl) for jl, _, bl, _ in modes),
            tip_gravity=p.m * p.g * p.h / jnp.asarray(p.Jl),
        )

    def rates(self, coefficients: LinkCoefficients, x, u, *, coulomb_smoothing: float):
        c = coefficients
        n = self.modes
        theta, alphas = x[0], [x[i] for i in range(1, n + 1)]
        theta_dot, alpha_dots = x[n + 1], [x[n + 1 + i] for i in range(1, n + 1)]
        # The order of operations for N = 1 is that of the flexible joint's historical code.
        hub_acc = c.hub_stiffness[0] * alphas[0] + c.hub_joint_damping[0] * alpha_dots[0]
        for i in range(1, n):
            hub_acc = (hub_acc + c.hub_stiffness[i] * alphas[i]
                       + c.hub_joint_damping[i] * alpha_dots[i])
        hub_acc = (hub_acc - c.hub_damping * theta_dot + c.hub_voltage_gain * u
                   - c.hub_friction * jnp.tanh(theta_dot / coulomb_smoothing))
        deflection_acc = []
        for i in range(n):
            tip_acc = -c.tip_stiffness[i] * alphas[i] - c.tip_damping[i] * alpha_dots[i]
            if i == 0:
                tip_acc = tip_acc - c.tip_gravity * jnp.sin(theta + alphas[0])
            deflection_acc.append(tip_acc - hub_acc)
        return (theta_dot, *alpha_dots, hub_acc, *deflection_acc)

    def output_matrix(self, params: Params) -> Array:
        n = self.modes
        gs = jnp.asarray(params.gs)
        weights = [jnp.ones_like(gs)] + [jnp.asarray(c, gs.dtype) * jnp.ones_like(gs)
                                         for _, _, _, c in self.mode_params(params)[1:]]
        shape = jnp.broadcast_shapes(*(jnp.shape(w) for w in weights))
        zero, one = jnp.zeros(shape, gs.dtype), jnp.ones(shape, gs.dtype)
        rows = [
            [one] + [zero] * (2 * n + 1),
            [zero] + [jnp.broadcast_to(gs * w, shape) for w in weights] + [zero] * (n + 1),
            [one] * (n + 1) + [zero] * (n + 1),
        ]
        return jnp.stack([jnp.stack(row, -1) for row in rows], -2)

    def linear_model(self, params: Params, *, gravity: bool = True) -> LinearModel:
        """Closed-form linear model about the hanging rest (viscous damping only; Coulomb
        friction dropped). ``gravity=False`` is the thesis's linearisation "assuming gravity
        is zero". Broadcasts over the parameter batch."""
        p = params
        n = self.modes
        b_v, b_emf = motor_gains(p)
        jh = jnp.asarray(p.Jh)
        modes = self.mode_params(p)
        grav = p.m * p.g * p.h / jnp.asarray(p.Jl) if gravity else 0.0 * jnp.asarray(p.Jl)
        hub_damping = (p.Beq + b_emf) / jh
        # θ̈ row: Σ_j (Ks_j α_j + Bl_j α̇_j)/Jh − (Beq + Bemf)/Jh θ̇ + bV/Jh V
        hub_pos = [0.0 * jh] + [ks / jh for _, ks, _, _ in modes]
        hub_vel = [-hub_damping] + [bl / jh for _, _, bl, _ in modes]
        rows_pos, rows_vel = [], []
        for i, (jl, ks, bl, _) in enumerate(modes):
            # α̈_i = −θ̈ − (Ks_i α_i + Bl_i α̇_i)/Jl_i − [i = 1] grav (θ + α₁)
            pos = [-e for e in hub_pos]
            vel = [-e for e in hub_vel]
            pos[1 + i] = pos[1 + i] - ks / jnp.asarray(jl)
            vel[1 + i] = vel[1 + i] - bl / jnp.asarray(jl)
            if i == 0:
                pos[0] = pos[0] - grav
                pos[1] = pos[1] - grav
            rows_pos.append(pos)
            rows_vel.append(vel)
        size = 2 * n + 2
        zeros = [0.0 * jh] * (n + 1)
        rows = []
        for k in range(n + 1):  # the position rows: d(q_k)/dt = q̇_k
            rows.append([0.0 * jh] * (n + 1 + k) + [1.0 + 0.0 * jh] + [0.0 * jh] * (n - k))
        rows.append(hub_pos + hub_vel)
        rows.extend(pos + vel for pos, vel in zip(rows_pos, rows_vel, strict=True))
        shape = jnp.broadcast_shapes(*(jnp.shape(e) for row in rows for e in row),
                                     jnp.shape(b_v / jh))
        A = jnp.stack([jnp.stack([jnp.broadcast_to(e, shape) for e in row], -1)
                       for row in rows], -2)
        b_col = zeros + [b_v / jh] + [-b_v / jh] * n
        B = jnp.stack([jnp.broadcast_to(e, shape) for e in b_col], -1)[..., None]
        C = self.output_matrix(p).astype(A.dtype)
        assert A.shape[-1] == size
        return LinearModel(A=A, B=B, C=C, D=jnp.zeros((C.shape[-2], 1), A.dtype),
                           state_names=self.state_names, output_names=self.output_names)

    def energy(self, params: Params, x: ArrayLike) -> Array:
        """Kinetic energy of the hub and of each mode's inertia, spring energy of each mode
        and the gravity potential of mode 1 [J], shape (...)."""
        p = params
        x = jnp.asarray(x)
        n = self.modes
        theta, theta_dot = x[..., 0], x[..., n + 1]
        total = 0.5 * p.Jh * theta_dot**2
        for i, (jl, ks, _, _) in enumerate(self.mode_params(p)):
            alpha, alpha_dot = x[..., 1 + i], x[..., n + 2 + i]
            total = total + 0.5 * jl * (theta_dot + alpha_dot) ** 2 + 0.5 * ks * alpha**2
        return total + p.m * p.g * p.h * (1.0 - jnp.cos(theta + x[..., 1]))

    def state_guess(self, params: Params, y: ArrayLike, y_rate: ArrayLike) -> Array:
        """[θ, α_meas/gs, 0 …, θ̇, α̇_meas/gs, 0 …] from y = [θ, α_meas]: the deflection
        read as mode 1 alone."""
        y, y_rate = jnp.asarray(y), jnp.asarray(y_rate)
        gs = jnp.asarray(params.gs, y.dtype)
        zero = jnp.zeros(y.shape[:-1], y.dtype)
        rest = [zero] * (self.modes - 1)
        return jnp.stack([y[..., 0], y[..., 1] / gs, *rest,
                          y_rate[..., 0], y_rate[..., 1] / gs, *rest], -1)

    def hub_held_hz(self, params: Params) -> np.ndarray:
        """Each mode's frequency with the hub held still, √(Ks_i/Jl_i)/2π [Hz] (..., N)."""
        return np.stack([np.sqrt(np.asarray(ks, float) / np.asarray(jl, float)) / (2 * np.pi)
                         for jl, ks, _, _ in self.mode_params(params)], -1)


FLEXJOINT = FlexLink(modes=1, names="joint")
"""The rotary flexible joint of MODEL.md §2 (states θ, α, θ̇, α̇): the default plant."""
