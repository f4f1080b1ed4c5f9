"""Physical parameters of the rotary flexible joint, the named sets and the spring geometry.

The parameter record is an immutable PyTree (an `equinox.Module`): every field may be a Python
float or an array, and any leading batch axes on the fields broadcast together in the
simulator (a `Ks` of shape ``(B,)`` simulates ``B`` joints at once). Change a field with
:meth:`Params.replace`, never by mutation. All values are SI.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path

import equinox as eqx
import numpy as np
from jax.typing import ArrayLike

from .errors import ParamsError as ParamsError


def _param(unit: str, meaning: str, *, positive: bool = False, nonnegative: bool = True):
    return eqx.field(
        metadata={"unit": unit, "meaning": meaning, "positive": positive,
                  "nonnegative": nonnegative or positive}
    )


class Params(eqx.Module):
    """Parameters of the SRV02 + ROTFLEX model of MODEL.md §2 (all SI).

    Fields (unit — meaning):

    - ``Jh`` (kg m²) — hub inertia about the motor axis, referred to the load shaft.
    - ``Jl`` (kg m²) — arm (link) inertia about the hinge.
    - ``Ks`` (N m/rad) — joint stiffness of the spring pair.
    - ``Beq`` (N m s/rad) — equivalent viscous damping on the hub (without back-EMF).
    - ``Bl`` (N m s/rad) — viscous damping of the joint deflection.
    - ``Km`` (V s/rad) — motor back-EMF constant.
    - ``Kt`` (N m/A) — motor torque constant.
    - ``Kg`` (1) — gearbox ratio.
    - ``Rm`` (Ω) — armature resistance.
    - ``eta_g`` (1) — gearbox efficiency.
    - ``eta_m`` (1) — motor efficiency.
    - ``m`` (kg) — arm mass.
    - ``h`` (m) — hinge-to-centre-of-gravity distance of the arm.
    - ``g`` (m/s²) — gravity along the arm's swing plane (0 for the horizontal rig).
    - ``Tc`` (N m) — Coulomb friction torque on the hub (smoothed in the model).
    """

    Jh: ArrayLike = _param("kg m^2", "hub inertia referred to the load shaft", positive=True)
    Jl: ArrayLike = _param("kg m^2", "arm inertia about the hinge", positive=True)
    Ks: ArrayLike = _param("N m/rad", "joint stiffness of the spring pair", positive=True)
    Beq: ArrayLike = _param("N m s/rad", "viscous damping on the hub (without back-EMF)")
    Bl: ArrayLike = _param("N m s/rad", "viscous damping of the joint deflection")
    Km: ArrayLike = _param("V s/rad", "motor back-EMF constant")
    Kt: ArrayLike = _param("N m/A", "motor torque constant")
    Kg: ArrayLike = _param("1", "gearbox ratio", positive=True)
    Rm: ArrayLike = _param("ohm", "armature resistance", positive=True)
    eta_g: ArrayLike = _param("1", "gearbox efficiency")
    eta_m: ArrayLike = _param("1", "motor efficiency")
    m: ArrayLike = _param("kg", "arm mass")
    h: ArrayLike = _param("m", "hinge to centre-of-gravity distance")
    g: ArrayLike = _param("m/s^2", "gravity in the swing plane (0: horizontal rig)")
    Tc: ArrayLike = _param("N m", "Coulomb friction torque on the hub")

    def replace(self, **changes) -> Params:
        """A copy with some fields changed: ``p.replace(Ks=1.1, Jl=2e-3)``."""
        unknown = sorted(set(changes) - set(PARAM_NAMES))
        if unknown:
            raise ParamsError(f"unknown parameter {unknown[0]!r} (known: {', '.join(PARAM_NAMES)})")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """The flat ``{name: float}`` mapping of an unbatched parameter set."""
        out = {}
        for name in PARAM_NAMES:
            value = np.asarray(getattr(self, name))
            if value.shape != ():
                raise ParamsError(f"parameter {name!r} is batched (shape {value.shape}); "
                                  "only a single set can be written as a flat mapping")
            out[name] = float(value)
        return out

    def __str__(self) -> str:
        return "Params(" + ", ".join(f"{k}={getattr(self, k)!r}" for k in PARAM_NAMES) + ")"


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))
"""The field names of :class:`Params`, in order."""

PARAM_UNITS: dict[str, str] = {f.name: f.metadata["unit"] for f in dataclasses.fields(Params)}
"""SI unit of each field, for tables and files."""




def validate(values: Mapping[str, object], *, source: str = "parameters") -> dict[str, float]:
    """Check a flat mapping of parameter values and return it as floats.

    Rejects unknown and missing keys, non-numbers, non-finite values, and physically
    impossible values (non-positive inertia, stiffness, gear ratio or resistance; negative
    damping, motor constants, efficiencies, mass, length or friction; efficiencies above 1).
    ``source`` names the file or set in the message.
    """
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        raise ParamsError(f"{source}: unknown parameter {unknown[0]!r} "
                          f"(known: {', '.join(PARAM_NAMES)})")
    missing = [k for k in PARAM_NAMES if k not in values]
    if missing:
        raise ParamsError(f"{source}: missing parameter {missing[0]!r}")
    out = {}
    for f in dataclasses.fields(Params):
        raw = values[f.name]
        if isinstance(raw, bool) or not isinstance(raw, int | float | np.floating | np.integer):
            raise ParamsError(f"{source}: parameter {f.name!r} must be a number, got {raw!r}")
        value = float(raw)
        if not math.isfinite(value):
            raise ParamsError(f"{source}: parameter {f.name!r} must be finite, got {value}")
        if f.metadata["positive"] and value <= 0:
            raise ParamsError(f"{source}: parameter {f.name!r} ({f.metadata['meaning']}) "
                              f"must be > 0, got {value}")
        if f.metadata["nonnegative"] and value < 0:
            raise ParamsError(f"{source}: parameter {f.name!r} ({f.metadata['meaning']}) "
                              f"must be >= 0, got {value}")
        if f.name in ("eta_g", "eta_m") and value > 1:
            raise ParamsError(f"{source}: parameter {f.name!r} is an efficiency and must be "
                              f"<= 1, got {value}")
        out[f.name] = value
    return out


def from_dict(values: Mapping[str, object], *, source: str = "parameters") -> Params:
    """A validated :class:`Params` from a flat ``{name: float}`` mapping."""
    return Params(**validate(values, source=source))


# --- joint stiffness from the spring geometry (MODEL.md §4, Quanser config_rotflex.m) -------

_INCH = 0.0254
SPRINGS: dict[str, tuple[float, float, float]] = {
    "1": (1.0 * _INCH, 0.85, 187.0),
    "2": (1.25 * _INCH, 1.33, 312.8),
    "3": (1.25 * _INCH, 1.78, 565.25),
}
"""Spring number → (free length L [m], initial tension Fr [N], rate K [N/m])."""
HUB_ANCHORS: dict[str, float] = {"A": 1.25 * _INCH, "B": 1.00 * _INCH, "C": 0.75 * _INCH}
"""Hub anchor letter → distance d from the hinge [m]."""
ARM_ANCHORS: dict[str, float] = {"1": 4.0 * _INCH, "2": 3.5 * _INCH, "3": 3.0 * _INCH}
"""Arm anchor number → distance R from the hinge [m]."""
ANCHOR_OFFSET = 1.25 * _INCH
"""Lateral offset r of the hub anchors [m]."""


def spring_stiffness(setting: str = "2/B/2") -> float:
    """Linear joint stiffness Ks [N m/rad] of a spring/hub-anchor/arm-anchor setting.

    ``setting`` is ``"SPRING/HUB/ARM"``, e.g. ``"2/B/2"`` (the default springs, which give
    1.248497532 N m/rad). The formula is the small-angle stiffness of two extension springs
    from hub anchors at (d, ±r) to one arm anchor at distance R (MODEL.md §4).
    """
    parts = setting.split("/")
    if (len(parts) != 3 or parts[0] not in SPRINGS or parts[1].upper() not in HUB_ANCHORS
            or parts[2] not in ARM_ANCHORS):
        raise ParamsError(
            f"spring setting {setting!r} is not SPRING/HUB/ARM with SPRING in "
            f"{'|'.join(SPRINGS)}, HUB in {'|'.join(HUB_ANCHORS)}, ARM in {'|'.join(ARM_ANCHORS)}"
        )
    free_length, tension, rate = SPRINGS[parts[0]]
    d = HUB_ANCHORS[parts[1].upper()]
    R = ARM_ANCHORS[parts[2]]
    r = ANCHOR_OFFSET
    D = r**2 + (R - d) ** 2
    c = 2 * R / D**1.5
    return c * (D * d - R * r**2) * tension + c * (
        D**1.5 * d - D * free_length * d + R * r**2 * free_length
    ) * rate


# --- named sets (MODEL.md §5) ---------------------------------------------------------------

NAMED_SETS: dict[str, Params] = {
    "quanser2010": Params(
        Jh=2.5842e-3, Jl=1.900211e-3, Ks=1.248497532, Beq=1.5e-3, Bl=0.0,
        Km=7.678e-3, Kt=7.683e-3, Kg=70.0, Rm=2.6, eta_g=0.90, eta_m=0.69,
        m=0.064, h=0.149225, g=0.0, Tc=0.0,
    ),
    "thesis_vertical": Params(
        Jh=0.0021, Jl=0.0059, Ks=1.61, Beq=0.0, Bl=0.0,
        Km=0.00767, Kt=0.00767, Kg=70.0, Rm=2.6, eta_g=1.0, eta_m=1.0,
        m=0.403, h=0.06, g=9.81, Tc=0.0,
    ),
}
"""The parameter sets of MODEL.md §5 by name: ``quanser2010`` (horizontal, Quanser 2010 QUARC
files, springs 2/B/2) and ``thesis_vertical`` (the 2007 thesis's vertical link)."""


def load_params(name_or_path: str | os.PathLike) -> Params:
    """A named set (``"quanser2010"``, ``"thesis_vertical"``) or a flat JSON parameter file."""
    key = os.fspath(name_or_path)
    if key in NAMED_SETS:
        return NAMED_SETS[key]
    path = Path(key)
    if not path.suffix and not path.exists():
        raise ParamsError(f"unknown parameter set {key!r} (named sets: "
                          f"{', '.join(NAMED_SETS)}; or give a .json file)")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ParamsError(f"{key}: parameter file not found") from None
    except OSError as err:
        raise ParamsError(f"{key}: cannot read parameter file ({err.strerror})") from None
    try:
        values = json.loads(text)
    except json.JSONDecodeError as err:
        raise ParamsError(f"{key}: not valid JSON (line {err.lineno}, column {err.colno}: "
                          f"{err.msg})") from None
    if not isinstance(values, dict):
        raise ParamsError(f"{key}: expected a JSON object of parameter values")
    return from_dict(values, source=key)


def save_params(params: Params, path: str | os.PathLike, *, overwrite: bool = False) -> None:
    """Write an unbatched set as a flat JSON object of SI floats, atomically."""
    values = validate(params.to_dict(), source="params")
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(values, indent=2) + "\n")
    os.replace(tmp, path)
