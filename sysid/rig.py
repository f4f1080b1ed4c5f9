"""A starting parameter set from a rig's constants (what a lab's data sheet gives).

:func:`from_rig` turns the hub inertia, the arm's mass and length, a tip mass, the motor's
Rm, Kg, Km (and Kt, equal to Km in SI unless given), the efficiencies and a measured
hub-held mode frequency into the parameters the model reads, and says how each was derived,
so a fit starts from a set a controls engineer can check line by line.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .errors import ArgumentError
from .params import PARAM_UNITS, Params

STANDARD_GRAVITY = 9.81
"""g [m/s²] for a vertical link."""


class Derivation(NamedTuple):
    """One parameter of :func:`from_rig`'s set: its ``name``, ``value`` (SI) and ``source``
    (the constants and the formula it came from, or the base set)."""

    name: str
    value: float
    source: str


def from_rig(base: Params, *, hub_inertia: float | None = None,
             arm_mass: float | None = None, arm_length: float | None = None,
             tip_mass: float = 0.0, Rm: float | None = None, Kg: float | None = None,
             Km: float | None = None, Kt: float | None = None, eta_g: float | None = None,
             eta_m: float | None = None, mode_hz: float | None = None,
             vertical: bool | None = None) -> tuple[Params, list[Derivation]]:
    """``base`` with the parameters the given constants determine, and one
    :class:`Derivation` per parameter that changed or was derived.

    - ``hub_inertia`` [kg m²] → Jh; ``Rm`` [Ω], ``Kg``, ``Km`` [V s/rad], ``eta_g``,
      ``eta_m`` as given; ``Kt`` [N m/A] = ``Km`` unless given (equal in SI units).
    - ``arm_mass`` [kg] and ``arm_length`` [m] (a uniform arm pinned at the hub) with a
      point ``tip_mass`` [kg] at its end → Jl = m_a L²/3 + m_t L², the gravity arm
      m = m_a + m_t and h = (m_a L/2 + m_t L)/m (MODEL.md §2). ``vertical`` True (the
      link hangs in a vertical plane) sets g = 9.81 m/s², False (it turns in a horizontal
      plane) g = 0; None keeps the base's g.
    - ``mode_hz`` [Hz], the measured hub-held (clamped hub) frequency of the arm's first
      mode → Ks = (2π f)² Jl − m g h, the stiffness that puts it there.

    Raises :class:`~sysid.ArgumentError` naming the constant for a value that is not a
    positive finite number, or for a mode frequency that the arm's gravity alone exceeds.
    """
    given = {"hub_inertia": hub_inertia, "arm_mass": arm_mass, "arm_length": arm_length,
             "Rm": Rm, "Kg": Kg, "Km": Km, "Kt": Kt, "eta_g": eta_g, "eta_m": eta_m,
             "mode_hz": mode_hz}
    for name, value in given.items():
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ArgumentError(f"{name} must be a positive number, got {value!r}",
                                argument=name)
    if not (math.isfinite(tip_mass) and tip_mass >= 0):
        raise ArgumentError(f"tip_mass must be a number >= 0, got {tip_mass!r}",
                            argument="tip_mass")
    if (arm_mass is None) != (arm_length is None):
        missing = "arm_length" if arm_length is None else "arm_mass"
        raise ArgumentError(f"the arm needs both its mass and its length ({missing} is "
                            "missing)", argument=missing)
    changes: dict[str, float] = {}
    steps: list[Derivation] = []

    def put(name: str, value: float, source: str) -> None:
        changes[name] = float(value)
        steps.append(Derivation(name, float(value), source))

    if hub_inertia is not None:
        put("Jh", hub_inertia, "hub inertia")
    for name, value in (("Rm", Rm), ("Kg", Kg), ("Km", Km), ("eta_g", eta_g),
                        ("eta_m", eta_m)):
        if value is not None:
            put(name, value, "given")
    if Kt is not None:
        put("Kt", Kt, "given")
    elif Km is not None:
        put("Kt", Km, "= Km (torque and back-emf constants are equal in SI units)")
    if arm_mass is not None:
        length = float(arm_length)
        put("Jl", arm_mass * length**2 / 3 + tip_mass * length**2,
            "m_arm L²/3 + m_tip L² (uniform arm and a point tip mass about the hub)")
        total = arm_mass + tip_mass
        put("m", total, "m_arm + m_tip")
        put("h", (arm_mass * length / 2 + tip_mass * length) / total,
            "(m_arm L/2 + m_tip L)/m: the centre of mass from the hinge")
    if vertical is not None:
        put("g", STANDARD_GRAVITY if vertical else 0.0,
            "the link hangs in a vertical plane" if vertical
            else "the arm turns in a horizontal plane: no gravity torque")
    params = base.replace(**changes)
    if mode_hz is not None:
        gravity = float(params.m) * float(params.g) * float(params.h)
        stiffness = (2 * math.pi * mode_hz) ** 2 * float(params.Jl) - gravity
        if not stiffness > 0:
            raise ArgumentError(f"mode_hz {mode_hz:g} Hz is below the arm's pendulum frequency "
                                f"{math.sqrt(gravity / float(params.Jl)) / (2 * math.pi):.3g} "
                                "Hz: no positive stiffness gives it", argument="mode_hz")
        put("Ks", stiffness, f"(2π · {mode_hz:g} Hz)² Jl − m g h: the measured hub-held mode")
        params = params.replace(Ks=stiffness)
    return params, steps


def derivation_table(steps: list[Derivation]) -> str:
    """The derivations as a table: parameter, value, unit, where it came from."""
    lines = [f"{'parameter':<10}{'value':>14}  {'unit':<10}from"]
    for step in steps:
        lines.append(f"{step.name:<10}{step.value:>14.6g}  {PARAM_UNITS[step.name]:<10}"
                     f"{step.source}")
    return "\n".join(lines)
