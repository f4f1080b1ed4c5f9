"""Reading logs stored as named arrays: NumPy ``.npz`` archives and MATLAB ``.mat`` files.

Each signal is looked up by its array (or variable) name; it must be a numeric vector (1-D,
or a row or column), finite, and as long as the time vector. Every problem, including a file
the foreign reader cannot parse, raises :class:`~sysid.DataError` in one line naming the file
and the array.
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DataError
from .tables import RowLimitError


def short(text: str, limit: int = 60) -> str:
    """``text`` cut to ``limit`` characters, an ellipsis marking the cut."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def reason(err: BaseException) -> str:
    """One line saying why a foreign reader failed."""
    text = " ".join(str(err).split()) or type(err).__name__
    return short(text, 200)


def read_npz(path: Path, names: dict[str, str], *,
             max_rows: float | None = None) -> dict[str, np.ndarray]:
    """Our signals from the ``.npz`` archive ``path``: only the named arrays are read, each
    checked from its ``.npy`` header (a numeric vector of at most ``max_rows`` values)
    before it is inflated, so an unused or oversized member costs nothing."""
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
    with loaded as archive:
        members = _Members(path, archive, names, max_rows)
        return _named_arrays(path, members, names, kind="array")


class _Members(Mapping):
    """An open archive's arrays by name, each read (bounded) when looked up."""

    def __init__(self, path: Path, archive: Any, names: dict[str, str],
                 max_rows: float | None):
        self.path, self.archive, self.max_rows = path, archive, max_rows
        self.labels = {theirs: theirs if theirs == ours else f"{theirs} ({ours})"
                       for ours, theirs in names.items()}

    def __iter__(self):
        return iter(self.archive.files)

    def __len__(self) -> int:
        return len(self.archive.files)

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.archive.files:
            raise KeyError(key)
        member = key if key in self.archive.zip.namelist() else f"{key}.npy"
        unreadable = f"{self.path}: not a readable .npz archive"
        try:
            with self.archive.zip.open(member) as stream:
                version = np.lib.format.read_magic(stream)
                header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                          else np.lib.format.read_array_header_2_0)
                shape, _, dtype = header(stream)
            check_vector(self.path, "array", self.labels.get(key, key), shape, dtype,
                         self.max_rows)
            with self.archive.zip.open(member) as stream:
                return np.lib.format.read_array(stream, allow_pickle=False)
        except DataError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
            raise DataError(f"{unreadable} ({reason(err)})", argument="path") from None
        except Exception as err:  # e.g. zlib.error from a damaged member
            raise DataError(f"{unreadable} ({type(err).__name__}: {reason(err)})",
                            argument="path") from None


def check_vector(path: Path, kind: str, label: str, shape: tuple[int, ...], dtype: Any,
                 max_rows: float | None) -> None:
    """Refuse, from its declared shape and type, an array that is not a numeric vector (1-D,
    or a row or column) of at most ``max_rows`` values."""
    shape = tuple(int(n) for n in shape)
    if len(shape) > 2 or (len(shape) == 2 and min(shape) > 1):
        raise DataError(f"{path}: {kind} {label!r} has shape {shape}; expected a vector",
                        argument="path")
    if np.dtype(dtype).kind not in "iuf":
        raise DataError(f"{path}: {kind} {label!r} is not numeric (dtype {np.dtype(dtype)})",
                        argument="path")
    count = math.prod(shape)
    if max_rows is not None and count > max_rows:
        raise RowLimitError(f"{path}: {kind} {label!r} holds {count} values, past the limit "
                            f"of {max_rows:.6g} samples", limit=int(max_rows))


def loadmat(path: Path, argument: str = "path", *,
            variable_names: list[str] | None = None) -> dict[str, Any]:
    """``scipy.io.loadmat(path)`` (only ``variable_names`` when given), any failure to read
    it one :class:`DataError` line."""
    import scipy.io
    from scipy.io.matlab import MatReadError

    unreadable = f"{path}: not a readable MATLAB .mat file"
    try:
        return scipy.io.loadmat(path, variable_names=variable_names)
    except (MatReadError, ValueError, OSError, TypeError, NotImplementedError, EOFError) as err:
        raise DataError(f"{unreadable} ({reason(err)})", argument=argument) from None
    except Exception as err:  # scipy's readers raise other types on damaged files
        raise DataError(f"{unreadable} ({type(err).__name__}: {reason(err)})",
                        argument=argument) from None


def read_mat(path: Path, names: dict[str, str], *,
             max_rows: float | None = None) -> dict[str, np.ndarray]:
    """Our signals from the MATLAB file ``path``: the variables' shapes are read from their
    headers first (``scipy.io.whosmat``), and only the named ones, not past ``max_rows``
    values, are loaded."""
    import scipy.io

    try:
        listed = {name: shape for name, shape, _ in scipy.io.whosmat(path)}
    except Exception:  # noqa: BLE001  (loadmat below names the problem)
        listed = None
    wanted = list(names.values())
    if listed is not None and max_rows is not None:
        for ours, theirs in names.items():
            count = math.prod(listed.get(theirs, ()))
            if theirs in listed and count > max_rows:
                label = theirs if theirs == ours else f"{theirs} ({ours})"
                raise RowLimitError(f"{path}: variable {label!r} holds {count} values, past "
                                    f"the limit of {max_rows:.6g} samples",
                                    limit=int(max_rows))
    variables = loadmat(path, variable_names=wanted)
    variables = {k: v for k, v in variables.items() if not k.startswith("__")}
    others = {name: None for name in listed or () if name not in variables}  # listed only
    return _named_arrays(path, {**others, **variables}, names, kind="variable")


def _named_arrays(path: Path, arrays: Mapping[str, Any], names: dict[str, str], *,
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


