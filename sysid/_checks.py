"""Small input checks shared by the entry points: concrete real arrays, the first offending
element, and JSON text parsed into one-line errors."""

from __future__ import annotations

import json

import jax
import numpy as np

from .errors import ArgumentError


def concrete_reals(value: object) -> np.ndarray | None:
    """``value`` as a numpy array of real numbers; None for a JAX tracer (not known yet).
    Raises ``TypeError`` when it is not real and numeric (a bool is not a number)."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        array = np.asarray(value)
    except Exception:  # an arbitrary object: numpy's errors vary
        array = None
    if array is None or array.dtype.kind not in "iuf" or isinstance(value, bool):
        raise TypeError(f"not a real number: {value!r}")
    return array


def first_bad(values: np.ndarray, bad: np.ndarray) -> tuple[float, str] | None:
    """The first element of ``values`` where ``bad`` holds and, for an array, where it is
    (``" at index i of shape S"``); None when nothing is bad."""
    if not np.any(bad):
        return None
    if values.ndim == 0:
        return float(values), ""
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    shown = index[0] if len(index) == 1 else index
    return float(values[index]), f" at index {shown} of shape {values.shape}"


def parse_json(text: str, *, where: str, error: type[ArgumentError], argument: str,
               expected: str) -> object:
    """``json.loads(text)``, every failure one ``error`` line naming ``where`` (the file)
    and what was ``expected`` (used when the nesting is too deep to parse)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{where}: not valid JSON (line {err.lineno}, column {err.colno}: "
                    f"{err.msg})", argument=argument) from None
    except RecursionError:
        raise error(f"{where}: not {expected} (nested too deeply to parse)",
                    argument=argument) from None
    except ValueError as err:  # e.g. an integer literal past Python's digit limit
        raise error(f"{where}: not valid JSON ({err})".replace("\n", " "),
                    argument=argument) from None
