"""Model structures ("plants") behind one protocol, selected by a spec string.

- ``"flexjoint"`` — the rotary flexible joint of MODEL.md §2 (the default);
- ``"flexlink:N"`` (N = 1, 2, 3) — N link modes on one hub (MODEL.md §9); ``flexlink:1`` is
  the flexible joint with the state names ``alpha1``, ``alpha1_dot``.

Every layer (``simulate``, ``fit``, analysis, shaping, control) takes ``plant=`` as a
:class:`Plant` or a spec; a user's own structure is a :class:`Plant` subclass.
"""

from __future__ import annotations

from ..errors import ArgumentError
from ._base import LinearModel as LinearModel
from ._base import Plant as Plant
from .link import FLEXJOINT as FLEXJOINT
from .link import MAX_MODES as MAX_MODES
from .link import FlexLink as FlexLink
from .link import motor_gains as motor_gains

PLANT_SPECS: tuple[str, ...] = ("flexjoint",) + tuple(
    f"flexlink:{n}" for n in range(1, MAX_MODES + 1))
"""The spec strings :func:`get_plant` accepts."""


def get_plant(plant: str | Plant | None = None) -> Plant:
    """The :class:`Plant` for a spec string (``"flexjoint"``, ``"flexlink:2"``), a plant
    itself, or None (the default, ``flexjoint``). Raises :class:`~sysid.ArgumentError`
    naming the accepted specs."""
    if plant is None:
        return FLEXJOINT
    if isinstance(plant, Plant):
        return plant
    if isinstance(plant, str):
        text = plant.strip().lower()
        if text == "flexjoint":
            return FLEXJOINT
        head, _, count = text.partition(":")
        # ASCII digits only: str.isdigit accepts '²', which int() refuses
        if head == "flexlink" and count.isascii() and count.isdigit() and (
                1 <= int(count) <= MAX_MODES):
            return FlexLink(modes=int(count))
    raise ArgumentError(f"unknown plant {plant!r} (known: {', '.join(PLANT_SPECS)}, or a "
                        "sysid.plants.Plant)", argument="plant")
