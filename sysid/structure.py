"""What a fit chose besides the values: the model structure that gives the parameters their
meaning (:class:`ModelStructure`), written into ``params.json`` and every result JSON and read
back by :func:`sysid.read_params`, so that every command uses the model the fit used."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from .errors import ParamsError
from .model import COULOMB_SMOOTHING

METHODS = ("zoh", "ode")
"""The simulation methods: the exact ZOH of the linear model, or the nonlinear model's ODE."""

CRITERIA = ("oe", "pem")
"""What a fit minimised: the simulation (output) error or the one-step prediction error."""

FRICTION = {"zoh": "viscous", "ode": "viscous+coulomb"}
"""The friction law each method simulates: viscous damping only (the linear model drops the
hub Coulomb friction Tc), or viscous plus the smoothed Coulomb torque Tc·tanh(θ̇/ε)."""

_KEYS = ("plant", "method", "friction", "coulomb_smoothing", "delay", "criterion", "free",
         "ties")


@dataclasses.dataclass(frozen=True)
class ModelStructure:
    """The structure a parameter set belongs to (immutable; change it with :meth:`replace`).

    - ``plant``: the plant spec (``"flexjoint"``, ``"flexlink:2"``, …);
    - ``method``: ``"zoh"`` (linear model, viscous friction only) or ``"ode"`` (nonlinear
      model: gravity and the hub Coulomb friction ``Tc``); :attr:`friction` names the law;
    - ``coulomb_smoothing``: ε [rad/s] of the smooth sign tanh(θ̇/ε) (with ``"ode"``);
    - ``delay``: the input delay [samples] (the parameter ``delay``);
    - ``criterion``: what the fit minimised, ``"oe"`` or ``"pem"``;
    - ``free``: the fitted parameters (the rest were held); ``ties``: (follower, leader)
      pairs held equal during the fit;
    - ``recorded``: the fields a file stated (the others are these defaults: a hand-written
      parameter file keeps today's ``flexjoint``, ``zoh``). Not part of equality.
    """

    plant: str = "flexjoint"
    method: str = "zoh"
    coulomb_smoothing: float = COULOMB_SMOOTHING
    delay: int = 0
    criterion: str = "oe"
    free: tuple[str, ...] = ()
    ties: tuple[tuple[str, str], ...] = ()
    recorded: frozenset[str] = dataclasses.field(default=frozenset(), compare=False,
                                                 repr=False)

    @property
    def friction(self) -> str:
        """The friction law of :attr:`method` (:data:`FRICTION`)."""
        return FRICTION[self.method]

    def replace(self, **changes) -> ModelStructure:
        """A copy with some fields changed (``recorded`` kept unless given)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: plant, method, friction, coulomb_smoothing, delay, criterion, free
        (a list) and ties ({follower: leader})."""
        return {"plant": self.plant, "method": self.method, "friction": self.friction,
                "coulomb_smoothing": self.coulomb_smoothing, "delay": self.delay,
                "criterion": self.criterion, "free": list(self.free),
                "ties": dict(self.ties)}

    @classmethod
    def of_fit(cls, result, *, method: str, ties: Mapping[str, str] | None = None,
               coulomb_smoothing: float = COULOMB_SMOOTHING) -> ModelStructure:
        """The structure a :class:`~sysid.FitResult` was fitted with: its plant, delay,
        criterion and free set, with the ``method`` and ``ties`` (follower → leader) the fit
        was given."""
        return cls(plant=result.plant, method=method, coulomb_smoothing=coulomb_smoothing,
                   delay=int(result.params.delay), criterion=result.criterion,
                   free=tuple(result.free), ties=tuple(sorted((ties or {}).items())))

    @classmethod
    def from_dict(cls, document: Mapping[str, Any], *, source: str = "structure"
                  ) -> ModelStructure:
        """The structure of a ``"structure"`` JSON object (:meth:`to_dict`'s keys, each
        optional: a missing one takes its default), checked; :class:`~sysid.ParamsError`
        naming ``source`` and the key otherwise. ``recorded`` is the keys given."""
        from .params import PARAM_NAMES
        from .plants import get_plant

        where = f"{source}: \"structure\""
        if not isinstance(document, Mapping):
            raise ParamsError(f"{where} must be a JSON object, got {document!r}",
                              argument="structure")
        unknown = sorted(set(document) - set(_KEYS))
        if unknown:
            raise ParamsError(f"{where}: unknown key {unknown[0]!r} (known: "
                              f"{', '.join(_KEYS)})", argument="structure")
        values: dict[str, Any] = {}

        def choice(key, options):
            value = document[key]
            if value not in options:
                raise ParamsError(f"{where}: {key!r} must be one of {', '.join(options)}, got "
                                  f"{value!r}", argument="structure")
            values[key] = value

        if "plant" in document:
            if not isinstance(document["plant"], str):
                raise ParamsError(f"{where}: 'plant' must be a plant spec string, got "
                                  f"{document['plant']!r}", argument="structure")
            try:
                values["plant"] = get_plant(document["plant"]).spec
            except Exception as err:  # noqa: BLE001  (an ArgumentError naming the spec)
                raise ParamsError(f"{where}: 'plant': {err}", argument="structure") from None
        if "method" in document:
            choice("method", METHODS)
        if "criterion" in document:
            choice("criterion", CRITERIA)
        if "coulomb_smoothing" in document:
            value = document["coulomb_smoothing"]
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not (math.isfinite(value) and value > 0)):
                raise ParamsError(f"{where}: 'coulomb_smoothing' must be a positive number of "
                                  f"rad/s, got {value!r}", argument="structure")
            values["coulomb_smoothing"] = float(value)
        if "delay" in document:
            value = document["delay"]
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ParamsError(f"{where}: 'delay' must be a whole number of samples >= 0, "
                                  f"got {value!r}", argument="structure")
            values["delay"] = value
        if "free" in document:
            free = document["free"]
            if not isinstance(free, list) or any(name not in PARAM_NAMES for name in free):
                raise ParamsError(f"{where}: 'free' must be a list of parameter names, got "
                                  f"{free!r}", argument="structure")
            values["free"] = tuple(free)
        if "ties" in document:
            ties = document["ties"]
            if not isinstance(ties, Mapping) or any(
                    k not in PARAM_NAMES or v not in PARAM_NAMES for k, v in ties.items()):
                raise ParamsError(f"{where}: 'ties' must map parameter names to parameter "
                                  f"names, got {ties!r}", argument="structure")
            values["ties"] = tuple(sorted(ties.items()))
        structure = cls(**values, recorded=frozenset(document) - {"friction"})
        if "friction" in document and document["friction"] != structure.friction:
            raise ParamsError(f"{where}: 'friction' {document['friction']!r} is not the law of "
                              f"method {structure.method!r} ({structure.friction!r})",
                              argument="structure")
        return structure

    def describe(self, params=None) -> str:
        """One phrase for messages: ``method ode (nonlinear model, hub Coulomb friction Tc =
        0.02 N m, fitted)``; ``params`` gives the value of Tc."""
        if self.method == "zoh":
            return "method zoh (linear model, viscous friction only)"
        tc = "" if params is None else f" = {float(params.Tc):.4g} N m"
        how = "fitted" if "Tc" in self.free else "held"
        return f"method ode (nonlinear model, hub Coulomb friction Tc{tc}, {how})"
