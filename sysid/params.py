"""Physical parameters of the rotary flexible joint, the named sets and the spring geometry.

The parameter record is an immutable PyTree (an `equinox.Module`): every field may be a Python
float or an array, and any leading batch axes on the fields broadcast together in the
simulator (a `Ks` of shape ``(B,)`` simulates ``B`` joints at once). Change a field with
:meth:`Params.replace`, never by mutation. All values are SI.

Two levels of checking:

- the *physical laws* (finite; inertias, stiffness, gear ratio and resistance > 0; damping,
  motor constants, mass, length, gravity and friction >= 0; efficiencies in (0, 1]) hold for
  every :class:`Params`: constructing one, or :meth:`Params.replace`, checks each concrete
  value (every element of a batched field) and raises :class:`~sysid.ParamsError`. Values
  traced by ``jit``/``vmap``/``grad`` are not checked (they are not known yet), nor are
  PyTrees rebuilt by ``jax.tree.map`` (which bypasses construction);
- the *physical ranges* :data:`PARAM_RANGES`, generous bounds for a bench-top SRV02-class
  rig, are enforced by :func:`validate` (parameter files, ``--set``); a fitted estimate may
  leave them, which :func:`out_of_range` reports.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import numpy as np
from jax.typing import ArrayLike

from ._checks import concrete_reals, first_bad, parse_json
from .errors import ParamsError as ParamsError
from .errors import WorkLimitError
from .limits import read_bounded

if TYPE_CHECKING:
    from .structure import ModelStructure

LAWS = ("positive", "nonnegative", "efficiency", "real", "count")
"""The physical laws a field may obey: > 0; >= 0; in (0, 1]; any finite real; an integer
>= 0."""


def _param(unit: str, meaning: str, *, law: str, low: float, high: float, scale: str,
           typical: float = 1.0, free_start: float | None = None, **default):
    """A :class:`Params` field: its unit, meaning, ``law`` (one of :data:`LAWS`), physical
    range [``low``, ``high``], the ``scale`` a fit moves it on (``"log"``, ``"linear"``, or
    ``"fixed"``: never fitted by gradient), for a linear one its ``typical`` magnitude
    (the fit's step unit when it starts at 0), and ``free_start``: the value a fit starts a
    field from when it is freed while 0 (a value it could not leave on its scale; None:
    such a start is refused). ``default`` (``default=…``) makes it optional."""
    if law not in LAWS or scale not in ("log", "linear", "fixed"):
        raise ValueError(f"bad field declaration: law {law!r}, scale {scale!r}")
    return eqx.field(
        metadata={"unit": unit, "meaning": meaning, "law": law, "range": (low, high),
                  "scale": scale, "typical": typical, "free_start": free_start},
        **default,
    )


def _as_delay(value):
    """The static ``delay`` field as a Python int (rejecting anything not a whole number)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ParamsError(f"Params: parameter 'delay' must be a whole number of samples, got "
                          f"{value!r} (input delay, samples)", argument="delay")
    if not (math.isfinite(value) and value == int(value) and value >= 0):
        raise ParamsError(f"Params: parameter 'delay' must be a whole number of samples >= 0, "
                          f"got {value!r} (input delay, samples)", argument="delay")
    return int(value)


class Params(eqx.Module):
    """Parameters of the SRV02 + ROTFLEX model of MODEL.md §2 (all SI).

    Fields (unit — meaning; physical range of :data:`PARAM_RANGES`):

    - ``Jh`` (kg m²) — hub inertia about the motor axis, referred to the load shaft;
      > 0, range 1e-7 … 10.
    - ``Jl`` (kg m²) — arm (link) inertia about the hinge; > 0, range 1e-7 … 10.
    - ``Ks`` (N m/rad) — joint stiffness of the spring pair; > 0, range 1e-4 … 1e4.
    - ``Beq`` (N m s/rad) — equivalent viscous damping on the hub (without back-EMF);
      >= 0, range 0 … 10.
    - ``Bl`` (N m s/rad) — viscous damping of the joint deflection; >= 0, range 0 … 10.
    - ``Km`` (V s/rad) — motor back-EMF constant; >= 0, range 0 … 10.
    - ``Kt`` (N m/A) — motor torque constant; >= 0, range 0 … 10.
    - ``Kg`` (1) — gearbox ratio; > 0, range 1e-2 … 1e4.
    - ``Rm`` (Ω) — armature resistance; > 0, range 1e-3 … 1e3.
    - ``eta_g`` (1) — gearbox efficiency; in (0, 1].
    - ``eta_m`` (1) — motor efficiency; in (0, 1].
    - ``m`` (kg) — arm mass; >= 0, range 0 … 100.
    - ``h`` (m) — hinge-to-centre-of-gravity distance of the arm; >= 0, range 0 … 10.
    - ``g`` (m/s²) — gravity along the arm's swing plane (0 for the horizontal rig);
      >= 0, range 0 … 30.
    - ``Tc`` (N m) — Coulomb friction torque on the hub (smoothed in the model); >= 0,
      range 0 … 100.

    Optional fields (MODEL.md §9; the defaults leave the model of §2 unchanged):

    - ``u0`` (V) — actuator voltage bias, V_eff = V + u0; any real, default 0.
    - ``delay`` (samples) — integer input delay d, u_eff,k = u_{k−d} (0 before the record
      starts); a static field (a Python int, part of the structure, never traced or
      batched); default 0.
    - ``gs`` (1) — gauge gain: the deflection channel reads gs·(α₁ + Σ c_i α_i); > 0,
      default 1.
    - ``Jl2``, ``Ks2``, ``Bl2``, ``c2`` and ``Jl3``, ``Ks3``, ``Bl3``, ``c3`` — inertia
      (kg m²), stiffness (N m/rad), damping (N m s/rad) and gauge weight (1) of link modes
      2 and 3 of the ``flexlink:N`` plant; None (absent) unless that plant needs them.

    Construction and :meth:`replace` enforce the laws (the first column) on every concrete
    value and raise :class:`~sysid.ParamsError` naming the field, its meaning, the first
    offending value and the law; :func:`validate` also enforces the ranges.
    """

    Jh: ArrayLike = _param("kg m^2", "hub inertia referred to the load shaft", law="positive",
                           low=1e-7, high=10.0, scale="log")
    Jl: ArrayLike = _param("kg m^2", "arm inertia about the hinge", law="positive",
                           low=1e-7, high=10.0, scale="log")
    Ks: ArrayLike = _param("N m/rad", "joint stiffness of the spring pair", law="positive",
                           low=1e-4, high=1e4, scale="log")
    Beq: ArrayLike = _param("N m s/rad", "viscous damping on the hub (without back-EMF)",
                            law="nonnegative", low=0.0, high=10.0, free_start=1e-3, scale="linear")
    Bl: ArrayLike = _param("N m s/rad", "viscous damping of the joint deflection",
                           law="nonnegative", low=0.0, high=10.0, free_start=1e-3, scale="linear")
    Km: ArrayLike = _param("V s/rad", "motor back-EMF constant", law="nonnegative", low=0.0,
                           high=10.0, free_start=7.7e-3, scale="log")
    Kt: ArrayLike = _param("N m/A", "motor torque constant", law="nonnegative", low=0.0, high=10.0,
                           free_start=7.7e-3, scale="log")
    Kg: ArrayLike = _param("1", "gearbox ratio", law="positive", low=1e-2, high=1e4, scale="log")
    Rm: ArrayLike = _param("ohm", "armature resistance", law="positive", low=1e-3, high=1e3,
                           scale="log")
    eta_g: ArrayLike = _param("1", "gearbox efficiency", law="efficiency", low=0.0, high=1.0,
                              scale="log")
    eta_m: ArrayLike = _param("1", "motor efficiency", law="efficiency", low=0.0, high=1.0,
                              scale="log")
    m: ArrayLike = _param("kg", "arm mass", law="nonnegative", low=0.0, high=100.0,
                          free_start=0.064, scale="log")
    h: ArrayLike = _param("m", "hinge to centre-of-gravity distance", law="nonnegative", low=0.0,
                          high=10.0, free_start=0.15, scale="log")
    g: ArrayLike = _param("m/s^2", "gravity in the swing plane (0: horizontal rig)",
                          law="nonnegative", low=0.0, high=30.0, scale="log")
    Tc: ArrayLike = _param("N m", "Coulomb friction torque on the hub", law="nonnegative", low=0.0,
                           high=100.0, free_start=0.01, scale="linear")
    u0: ArrayLike = _param("V", "actuator (amplifier) voltage bias", law="real", low=-10.0,
                           high=10.0, scale="linear", typical=0.1, default=0.0)
    delay: int = eqx.field(static=True, default=0, converter=_as_delay,
                           metadata={"unit": "samples", "meaning": "input delay",
                                     "law": "count", "range": (0, 1000), "scale": "fixed",
                                     "typical": 1.0, "free_start": None})
    gs: ArrayLike = _param("1", "gauge gain of the deflection channel", law="positive",
                           low=1e-3, high=1e3, scale="log", default=1.0)
    Jl2: ArrayLike | None = _param("kg m^2", "link mode 2 inertia", law="positive", low=1e-9,
                                   high=10.0, scale="log", default=None)
    Ks2: ArrayLike | None = _param("N m/rad", "link mode 2 stiffness", law="positive",
                                   low=1e-4, high=1e5, scale="log", default=None)
    Bl2: ArrayLike | None = _param("N m s/rad", "link mode 2 damping", law="nonnegative",
                                   low=0.0, high=10.0, scale="linear", typical=1e-4,
                                   free_start=1e-4, default=None)
    c2: ArrayLike | None = _param("1", "link mode 2 output weight in the gauge", law="real",
                                  low=-100.0, high=100.0, scale="linear", default=None)
    Jl3: ArrayLike | None = _param("kg m^2", "link mode 3 inertia", law="positive", low=1e-9,
                                   high=10.0, scale="log", default=None)
    Ks3: ArrayLike | None = _param("N m/rad", "link mode 3 stiffness", law="positive",
                                   low=1e-4, high=1e5, scale="log", default=None)
    Bl3: ArrayLike | None = _param("N m s/rad", "link mode 3 damping", law="nonnegative",
                                   low=0.0, high=10.0, scale="linear", typical=1e-4,
                                   free_start=1e-4, default=None)
    c3: ArrayLike | None = _param("1", "link mode 3 output weight in the gauge", law="real",
                                  low=-100.0, high=100.0, scale="linear", default=None)

    def __check_init__(self):
        check_laws(self, source="Params")

    def replace(self, **changes) -> Params:
        """A copy with some fields changed: ``p.replace(Ks=1.1, Jl=2e-3)``; the physical
        laws are checked as on construction (:class:`~sysid.ParamsError`)."""
        unknown = sorted(set(changes) - set(PARAM_NAMES))
        if unknown:
            raise ParamsError(f"unknown parameter {unknown[0]!r} (known: {', '.join(PARAM_NAMES)})",
                              argument=unknown[0])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """The flat ``{name: float}`` mapping of an unbatched parameter set: the required
        fields, and the optional ones that are present and differ from their default
        (``delay`` as an int), so a set of MODEL.md §2 maps as it always has."""
        out = {}
        for f in _FIELDS:
            name = f.name
            value = getattr(self, name)
            if value is None:
                continue
            if f.default is not dataclasses.MISSING and not isinstance(
                    value, jax.core.Tracer) and np.array_equal(value, f.default):
                continue
            value = np.asarray(value)
            if value.shape != ():
                raise ParamsError(f"parameter {name!r} is batched (shape {value.shape}); "
                                  "only a single set can be written as a flat mapping",
                                  argument=name)
            out[name] = int(value) if name == "delay" else float(value)
        return out

    def __str__(self) -> str:
        return "Params(" + ", ".join(f"{k}={getattr(self, k)!r}" for k in PARAM_NAMES
                                     if getattr(self, k) is not None) + ")"


_FIELDS: tuple[dataclasses.Field, ...] = dataclasses.fields(Params)

PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in _FIELDS)
"""The field names of :class:`Params`, in order."""

PARAM_UNITS: dict[str, str] = {f.name: f.metadata["unit"] for f in _FIELDS}
"""SI unit of each field, for tables and files."""

REQUIRED_PARAMS: tuple[str, ...] = tuple(f.name for f in _FIELDS
                                         if f.default is dataclasses.MISSING)
"""The fields every parameter set and file must give (those of MODEL.md §2)."""

PARAM_SCALES: dict[str, str] = {f.name: f.metadata["scale"] for f in _FIELDS}
"""How a fit moves each field: ``"log"`` (kept positive), ``"linear"`` (may be 0 or signed,
bounded by its law) or ``"fixed"`` (an integer, chosen by comparing fits, never by
gradient)."""

FREE_STARTS: dict[str, float] = {f.name: f.metadata["free_start"] for f in _FIELDS
                                 if f.metadata["free_start"] is not None}
"""Where :func:`sysid.fit` starts a field freed while 0, which its scale cannot leave (a
log scale never reaches 0; a linear one steps in units of the start): Beq and Bl 1e-3
N m s/rad (Bl: about 1 % damping of the SRV02 joint, 2·0.01·√(Ks Jl)), Km 7.7e-3 V s/rad
and Kt 7.7e-3 N m/A (the SRV02 motor), m 0.064 kg and h 0.15 m (the ROTFLEX arm), Tc 0.01
N m (10 mN m of hub friction: the guess the SRV02 study starts from; the motor's torque
at 0.5 V stalled is 64 mN m) and Bl2, Bl3 1e-4 N m s/rad. The fit says when it used one
(:attr:`~sysid.FitResult.schema_starts`)."""

PARAM_RANGES: dict[str, tuple[float, float]] = {f.name: f.metadata["range"] for f in _FIELDS}
"""Physical range ``(low, high)`` of each field, both ends inclusive, in its SI unit: two to
three orders of magnitude beyond any value of a bench-top SRV02-class rig (both named sets
and MODEL.md's published values lie well inside). :func:`validate` enforces it; a fitted
estimate outside it is suspect (:func:`out_of_range`)."""


def check_laws(params: Params, *, source: str = "params") -> None:
    """Raise :class:`~sysid.ParamsError` when a concrete value of ``params`` breaks a
    physical law (see :class:`Params`); every element of a batched field is checked, and
    the message names the field, its meaning, the first offending value and the law.

    Traced values (inside ``jit``, ``vmap``, ``grad``) and ``None`` leaves (filter specs)
    are skipped, so this costs no device synchronisation inside a transformation. Runs on
    every construction; call it on a set rebuilt by ``jax.tree.map``, which bypasses that.
    """
    for f in _FIELDS:
        value = getattr(params, f.name)
        if value is None or isinstance(value, jax.core.Tracer | jax.ShapeDtypeStruct):
            continue
        problem = _law_problem(f, _as_numbers(f, value, source))
        if problem is not None:
            raise ParamsError(f"{source}: {problem}", argument=f.name)


def _unit_text(unit: str) -> str:
    return "dimensionless" if unit == "1" else unit


def _as_numbers(f: dataclasses.Field, value: object, source: str) -> np.ndarray:
    """``value`` as a float array, or ParamsError when it is not numeric (bool is not)."""
    try:
        array = concrete_reals(value)
    except TypeError:
        array = None
    if array is None:
        raise ParamsError(f"{source}: parameter {f.name!r} must be a number "
                          f"({f.metadata['meaning']}, {_unit_text(f.metadata['unit'])}), "
                          f"got {value!r}", argument=f.name)
    return array.astype(float, copy=False)


_LAW_TEXT = {"positive": "must be > 0", "nonnegative": "must be >= 0",
             "efficiency": "is an efficiency and must be in (0, 1]", "real": "must be finite",
             "count": "must be a whole number >= 0"}


def _law_problem(f: dataclasses.Field, values: np.ndarray) -> str | None:
    """What physical law of field ``f`` the float array ``values`` breaks first (None if
    none): finite, then its own law (:data:`LAWS`)."""
    meta = f.metadata
    law = meta["law"]
    context = f"({meta['meaning']}, {_unit_text(meta['unit'])})"
    with np.errstate(invalid="ignore"):
        checks = [(~np.isfinite(values), "must be finite")]
        if law == "efficiency":
            checks.append((~((values > 0) & (values <= 1)), _LAW_TEXT[law]))
        elif law == "positive":
            checks.append((~(values > 0), _LAW_TEXT[law]))
        elif law == "nonnegative":
            checks.append((~(values >= 0), _LAW_TEXT[law]))
        elif law == "count":
            checks.append((~((values >= 0) & (values == np.round(values))), _LAW_TEXT[law]))
    for bad, law_text in checks:
        found = first_bad(values, bad)
        if found is not None:
            value, where = found
            return f"parameter {f.name!r} {law_text}, got {value!r}{where} {context}"
    return None


def _range_problem(f: dataclasses.Field, value: float) -> str | None:
    """Why the lawful scalar ``value`` lies outside field ``f``'s physical range (or None)."""
    low, high = f.metadata["range"]
    if low <= value <= high:
        return None
    unit = _unit_text(f.metadata["unit"])
    return (f"parameter {f.name!r} must lie in its physical range {low:g} .. {high:g} {unit} "
            f"for a bench-top rig, got {value!r} ({f.metadata['meaning']}; see "
            "sysid.params.PARAM_RANGES)")


def validate(values: Mapping[str, object], *, source: str = "parameters",
             ranges: bool = True) -> dict[str, float]:
    """Check a flat mapping of parameter values and return it as floats.

    Rejects unknown keys and missing required ones (:data:`REQUIRED_PARAMS`; the optional
    fields take their defaults, a link mode given as null is absent), non-numbers (a bool
    is not one), and values that break a physical law (non-finite; non-positive inertia,
    stiffness, gear ratio, resistance or gauge gain; negative damping, motor constants,
    mass, length, gravity or friction; efficiencies outside (0, 1]; a delay that is not a
    whole number) and, with ``ranges``, values outside
    :data:`PARAM_RANGES`. ``source`` names the file or set in the one-line
    :class:`~sysid.ParamsError`.
    """
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        raise ParamsError(f"{source}: unknown parameter {unknown[0]!r} "
                          f"(known: {', '.join(PARAM_NAMES)})", argument=unknown[0])
    missing = [k for k in REQUIRED_PARAMS if k not in values]
    if missing:
        raise ParamsError(f"{source}: missing parameter {missing[0]!r}", argument=missing[0])
    out = {}
    for f in _FIELDS:
        if f.name not in values or (values[f.name] is None
                                    and f.default is None):  # an absent link mode
            continue
        raw = values[f.name]
        if isinstance(raw, bool) or not isinstance(raw, int | float | np.floating | np.integer):
            raise ParamsError(f"{source}: parameter {f.name!r} must be a number, got {raw!r}",
                              argument=f.name)
        try:
            value = float(raw)
        except OverflowError:  # an int beyond float's range
            value = math.copysign(math.inf, raw)
        problem = _law_problem(f, np.asarray(value))
        if problem is None and ranges:
            problem = _range_problem(f, value)
        if problem is not None:
            raise ParamsError(f"{source}: {problem}", argument=f.name)
        out[f.name] = int(value) if f.metadata["law"] == "count" else value
    return out


def out_of_range(params: Params) -> dict[str, str]:
    """The fields of an unbatched ``params`` outside :data:`PARAM_RANGES`, each with why
    (``{"Ks": "1e-300 N m/rad is below ..."}``); empty when every value is in range. For
    flagging a fitted estimate as suspect."""
    out = {}
    present = params.to_dict()
    for f in _FIELDS:
        if f.name not in present:
            continue
        value = present[f.name]
        low, high = f.metadata["range"]
        if not low <= value <= high:
            side = "below" if value < low else "above" if value > high else "outside"
            out[f.name] = (f"{value!r} {_unit_text(f.metadata['unit'])} is {side} the "
                           f"physical range {low:g} .. {high:g} of the {f.metadata['meaning']}")
    return out


def from_dict(values: Mapping[str, object], *, source: str = "parameters",
              ranges: bool = True) -> Params:
    """A validated :class:`Params` from a flat ``{name: float}`` mapping (:func:`validate`)."""
    return Params(**validate(values, source=source, ranges=ranges))


def as_params(value: object, argument: str) -> Params:
    """``value`` if it is a :class:`Params`; :class:`~sysid.ParamsError` naming ``argument``
    otherwise (a plain dict of values too: the functions take checked parameters). The one
    entry check of ``fit``, ``fit_batch``, ``simulate`` and ``compare``."""
    if isinstance(value, Params):
        return value
    what = "a dict" if isinstance(value, Mapping) else f"a {type(value).__name__}"
    raise ParamsError(f"{argument} must be a sysid.Params, got {what}; make one with "
                      "sysid.params.from_dict(values) or sysid.load_params(name_or_path)",
                      argument=argument)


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


MAX_BASE_DEPTH = 32
"""Most parameter files a ``"base"`` chain may pass through."""


def load_params(name_or_path: str | os.PathLike, *, ranges: bool = True) -> Params:
    """A named set (``"quanser2010"``, ``"thesis_vertical"``) or a flat JSON parameter file.

    A file's values are checked by :func:`validate` (physical laws, and with ``ranges`` the
    physical ranges too); any problem, including a file that is not UTF-8 JSON or is nested
    too deeply to parse, raises one :class:`~sysid.ParamsError` naming the file. A file's
    ``"plant"`` entry (written by ``sysid fit``) is read by :func:`read_params`.
    """
    return read_params(name_or_path, ranges=ranges)[0]


def read_params(name_or_path: str | os.PathLike, *, ranges: bool = True,
                _chain: tuple[str, ...] = ()) -> tuple[Params, ModelStructure]:
    """:func:`load_params`, and the :class:`~sysid.structure.ModelStructure` the file records
    (its ``"structure"`` entry, written by ``sysid fit`` and ``sysid select``, and its
    ``"plant"``); its ``recorded`` names the fields the file stated, the others keep the
    defaults (``flexjoint``, ``zoh``): all of them for a named set or a hand-written file.

    A file may name a ``"base"``: a named set, or another parameter file (relative to this
    one's folder), whose values it starts from; its own keys override them, and it inherits
    the base's structure (and plant) unless it names one (``{"base": "quanser2010", "Ks":
    1.1}``)."""
    from .structure import ModelStructure

    key = os.fspath(name_or_path)
    if key in NAMED_SETS:
        return NAMED_SETS[key], ModelStructure(delay=NAMED_SETS[key].delay)
    path = Path(key)
    if not path.suffix and not path.exists():
        raise ParamsError(f"unknown parameter set {key!r} (named sets: "
                          f"{', '.join(NAMED_SETS)}; or give a .json file)", argument="params")
    try:
        raw = read_bounded(path)
    except WorkLimitError as err:
        raise ParamsError(f"{key}: not a parameter file ({err.limit / 2**20:g} MiB read and "
                          "more follows)", argument="params") from None
    except FileNotFoundError:
        raise ParamsError(f"{key}: parameter file not found", argument="params") from None
    except IsADirectoryError:
        raise ParamsError(f"{key}: is a folder, not a parameter file", argument="params") from None
    except OSError as err:
        raise ParamsError(f"{key}: cannot read parameter file ({err.strerror})",
                          argument="params") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ParamsError(f"{key}: not a UTF-8 text (JSON) file (byte {err.start} cannot be "
                          "decoded)", argument="params") from None
    values = parse_json(text, where=key, error=ParamsError, argument="params",
                        expected="a flat JSON object of parameter values")
    if not isinstance(values, dict):
        raise ParamsError(f"{key}: expected a JSON object of parameter values, got a JSON "
                          f"{type(values).__name__}", argument="params")
    plant = values.pop("plant", None)
    if plant is not None and not isinstance(plant, str):
        raise ParamsError(f"{key}: \"plant\" must be a plant spec string such as "
                          f"\"flexlink:2\", got {plant!r}", argument="plant")
    structure = None
    if "structure" in values:
        structure = ModelStructure.from_dict(values.pop("structure"), source=key)
    if "base" in values:
        base_key = values.pop("base")
        if not isinstance(base_key, str) or not base_key:
            raise ParamsError(f"{key}: \"base\" must name a parameter set ("
                              f"{', '.join(NAMED_SETS)}) or a parameter file, got {base_key!r}",
                              argument="base")
        if base_key not in NAMED_SETS:
            base_key = os.fspath(path.parent / base_key)
        chain = (*_chain, os.path.realpath(key))
        if len(chain) > MAX_BASE_DEPTH:
            raise ParamsError(f"{chain[0]}: its \"base\" chain is more than {MAX_BASE_DEPTH} "
                              f"files deep (at {key})", argument="base_depth")
        if base_key not in NAMED_SETS and os.path.realpath(base_key) in chain:
            raise ParamsError(f"{key}: \"base\" {base_key!r} leads back to {key} (a cycle)",
                              argument="base")
        try:
            base, base_structure = read_params(base_key, ranges=False, _chain=chain)
        except ParamsError as err:
            if err.argument == "base_depth":
                raise
            raise ParamsError(f"{key}: base: {err}", argument="base") from None
        values = {**{k: v for k, v in base.to_dict().items() if v is not None}, **values}
        if structure is None:  # inherited; its delay becomes this file's
            structure = base_structure.replace(recorded=base_structure.recorded - {"delay"})
            if plant is not None:
                structure = structure.replace(plant=plant,
                                              recorded=structure.recorded | {"plant"})
    params = from_dict(values, source=key, ranges=ranges)
    return params, _structure_of(key, params, structure, plant)


def _structure_of(key: str, params: Params, structure: ModelStructure | None,
                  plant: str | None) -> ModelStructure:
    """The structure of file ``key``: its own (checked against its ``"plant"`` and its
    ``delay``), else its plant's with the defaults."""
    from .structure import ModelStructure

    if structure is None:
        return ModelStructure(delay=params.delay,
                              **({} if plant is None else {"plant": plant}),
                              recorded=frozenset() if plant is None else frozenset({"plant"}))
    if plant is not None and "plant" in structure.recorded and plant != structure.plant:
        raise ParamsError(f"{key}: \"plant\" {plant!r} differs from the \"structure\"'s "
                          f"plant {structure.plant!r}", argument="plant")
    if plant is not None and "plant" not in structure.recorded:
        structure = structure.replace(plant=plant, recorded=structure.recorded | {"plant"})
    if "delay" in structure.recorded and structure.delay != params.delay:
        raise ParamsError(f"{key}: the \"structure\"'s delay {structure.delay} differs from "
                          f"the parameter 'delay' {params.delay}", argument="delay")
    return structure.replace(delay=params.delay)


def save_params(params: Params, path: str | os.PathLike, *, overwrite: bool = False,
                plant: str | None = None, structure: ModelStructure | None = None) -> None:
    """Write an unbatched set as a flat JSON object of SI floats, atomically, with the spec
    of its ``plant`` as a ``"plant"`` entry when given, and a fit's ``structure`` (a
    :class:`~sysid.structure.ModelStructure`, its plant then the ``"plant"``) as a
    ``"structure"`` entry, which :func:`read_params` returns.

    Any set that obeys the physical laws is written, also one outside
    :data:`PARAM_RANGES` (a suspect fit); reading it back then needs
    ``load_params(path, ranges=False)``.
    """
    values = validate(params.to_dict(), source="params", ranges=False)
    if structure is not None:
        if plant is not None and plant != structure.plant:
            raise ParamsError(f"plant {plant!r} differs from the structure's plant "
                              f"{structure.plant!r}", argument="plant")
        if structure.delay != params.delay:
            raise ParamsError(f"the structure's delay {structure.delay} differs from the "
                              f"parameter 'delay' {params.delay}", argument="delay")
        plant = structure.plant
    document = {**values} if plant is None else {"plant": plant, **values}
    if structure is not None:
        document = {"plant": plant, "structure": structure.to_dict(), **values}
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
    from .outputs import write_atomically

    write_atomically(path, lambda tmp: tmp.write_text(json.dumps(document, indent=2) + "\n"))
