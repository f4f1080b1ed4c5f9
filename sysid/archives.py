"""Reading logs stored as named arrays: NumPy ``.npz`` archives and MATLAB ``.mat`` files.

Each signal is looked up by its array (or variable) name; it must be a numeric vector (1-D,
or a row or column), finite, and as long as the time vector. Every problem, including a file
the foreign reader cannot parse, raises :class:`~sysid.DataError` in one line naming the file
and the array.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DataError


def short(text: str, limit: int = 60) -> str:
    """``text`` cut to ``limit`` characters, an ellipsis marking the cut."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def reason(err: BaseException) -> str:
    """One line saying why a foreign reader failed."""
    text = " ".join(str(err).split()) or type(err).__name__
    return short(text, 200)


def read_npz(path: Path, names: dict[str, str]) -> dict[str, np.ndarray]:
    unreadable = f"{path}: not a readable .npz archive"
    try:
        loaded = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{unreadable} ({reason(err)})", argument="path") from None
    except Exception as err:  # numpy and zipfile may raise other types on a damaged file
        raise DataError(f"{unreadable} ({type(err).__name__}: {reason(err)})",
                        argument="path") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):  # a .npy array under a .npz name
        shape = getattr(loaded, "shape", None)
        raise DataError(f"{unreadable}: it holds one .npy array (shape {shape}), not named "
                        "arrays (write it with numpy.savez(path, t=..., u=..., theta=..., "
                        "alpha=...))", argument="path")
    try:
        with loaded as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{unreadable} ({reason(err)})", argument="path") from None
    except Exception as err:  # e.g. zlib.error from a damaged member
        raise DataError(f"{unreadable} ({type(err).__name__}: {reason(err)})",
                        argument="path") from None
    return _named_arrays(path, arrays, names, kind="array")


def loadmat(path: Path, argument: str = "path") -> dict[str, Any]:
    """``scipy.io.loadmat(path)``, any failure to read it one :class:`DataError` line."""
    import scipy.io
    from scipy.io.matlab import MatReadError

    unreadable = f"{path}: not a readable MATLAB .mat file"
    try:
        return scipy.io.loadmat(path)
    except (MatReadError, ValueError, OSError, TypeError, NotImplementedError, EOFError) as err:
        raise DataError(f"{unreadable} ({reason(err)})", argument=argument) from None
    except Exception as err:  # scipy's readers raise other types on damaged files
        raise DataError(f"{unreadable} ({type(err).__name__}: {reason(err)})",
                        argument=argument) from None


def read_mat(path: Path, names: dict[str, str]) -> dict[str, np.ndarray]:
    variables = loadmat(path)
    variables = {k: v for k, v in variables.items() if not k.startswith("__")}
    return _named_arrays(path, variables, names, kind="variable")


def _named_arrays(path: Path, arrays: dict[str, Any], names: dict[str, str], *,
                  kind: str) -> dict[str, np.ndarray]:
    """Our signals from a file's named arrays: 1-D, or row or column vectors, all finite."""
    if not arrays:
        raise DataError(f"{path}: the file is empty (expected {kind}s "
                        f"{', '.join(names.values())})", argument="path")
    out: dict[str, np.ndarray] = {}
    for ours, theirs in names.items():
        label = theirs if theirs == ours else f"{theirs} ({ours})"
        if theirs not in arrays:
            raise DataError(f"{path}: {kind} {label!r} is missing "
                            f"({kind}s: {', '.join(repr(k) for k in sorted(arrays))})",
                            argument="path")
        raw = np.asarray(arrays[theirs])
        if raw.ndim > 2 or (raw.ndim == 2 and min(raw.shape) > 1):
            raise DataError(f"{path}: {kind} {label!r} has shape {raw.shape}; expected a vector",
                            argument="path")
        if raw.dtype.kind not in "iuf":
            raise DataError(f"{path}: {kind} {label!r} is not numeric (dtype {raw.dtype})",
                            argument="path")
        values = raw.astype(float).ravel()
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise DataError(f"{path}: row {bad[0] + 1}, {kind} {label!r}: value "
                            f"{float(values[bad[0]])!r} is not finite", argument="path")
        out[ours] = values
    lengths = {ours: len(values) for ours, values in out.items()}
    for ours, length in lengths.items():
        if length != lengths["t"]:
            raise DataError(f"{path}: {kind} {names[ours]!r} ({ours}) has {length} samples but "
                            f"{kind} {names['t']!r} (t) has {lengths['t']}", argument="path")
    return out


