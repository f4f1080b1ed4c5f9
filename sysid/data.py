"""Logged experiments: the :class:`Experiment` record, and reading and writing its files.

An experiment is what a DAQ writes (MODEL.md §1): uniformly sampled times t_k, the voltage
u_k held on [t_k, t_{k+1}) and the measured angles θ (hub) and α (deflection) at t_k. Files
are CSV (a header row), NumPy ``.npz`` or MATLAB ``.mat``; a JSON sidecar ``<file>.json``
beside a log (written by ``sysid synth``: the true parameters and how the log was made) is
read into ``metadata["sidecar"]``. Every problem in a file raises :class:`DataError` with one
message naming the file, the column and the (1-based data) row.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._checks import parse_json
from .errors import ArgumentError
from .errors import DataError as DataError
from .params import PARAM_NAMES, Params
from .simulate import simulate

SIGNALS: tuple[str, ...] = ("t", "u", "theta", "alpha")
"""The signals of an experiment, in file order: time [s], voltage [V], hub and deflection
angles [rad]."""

SIGNAL_UNITS: dict[str, str] = {"t": "s", "u": "V", "theta": "rad", "alpha": "rad"}
"""Units of the signals of an :class:`Experiment`."""

MIN_SAMPLES = 10
"""Fewest samples an experiment may have."""

TIME_TOLERANCE = 1e-6
"""Default largest relative deviation of a time step from the median step (printed-decimal
rounding of the times stays far below it)."""

ANGLE_UNITS = ("rad", "deg")




@dataclasses.dataclass(frozen=True, eq=False)
class Experiment:
    """One logged record, N uniformly spaced samples (the arrays are read-only).

    - ``t`` (N,) s — sample times, t_k = t_0 + k·dt.
    - ``u`` (N,) V — motor voltage applied (held) on [t_k, t_{k+1}).
    - ``theta`` (N,) rad — measured hub angle at t_k.
    - ``alpha`` (N,) rad — measured joint deflection at t_k.
    - ``dt`` s — the sample time, (t_{N-1} − t_0)/(N − 1).
    - ``metadata`` — where it came from: ``source`` (path), ``format``, ``units`` of the
      signals here, ``file_units`` of the angles in the file, ``columns`` (our name → the
      file's), and ``sidecar`` (the JSON sidecar's content) when there is one.
    """

    t: np.ndarray
    u: np.ndarray
    theta: np.ndarray
    alpha: np.ndarray
    dt: float
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name in SIGNALS:
            array = np.array(getattr(self, name), dtype=float)  # a private, read-only copy
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        shapes = {name: getattr(self, name).shape for name in SIGNALS}
        if len(set(shapes.values())) != 1 or len(shapes["t"]) != 1:
            culprit = "t" if len(shapes["t"]) != 1 else next(
                name for name in SIGNALS if shapes[name] != shapes["t"])
            raise ArgumentError(f"t, u, theta and alpha must be 1-D of one length, got {shapes}",
                                argument=culprit)
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def n(self) -> int:
        """Number of samples N."""
        return self.t.shape[0]

    @property
    def tip(self) -> np.ndarray:
        """Tip angle θ + α [rad], shape (N,)."""
        return self.theta + self.alpha


# --- column mappings -------------------------------------------------------------------------


def parse_columns(text: str) -> dict[str, str]:
    """``"t=time,u=Vm,theta=hub,alpha=defl"`` → ``{"t": "time", ...}`` (any subset of names).

    Raises :class:`DataError` for a malformed item, an unknown signal, a signal mapped twice
    or two signals mapped to one column.
    """
    mapping: dict[str, str] = {}
    for item in text.split(","):
        ours, sep, theirs = (part.strip() for part in item.partition("="))
        if not sep or not ours or not theirs:
            raise DataError(f"columns {text!r}: expected NAME=COLUMN[,NAME=COLUMN], got {item!r}",
                            argument="columns")
        if ours not in SIGNALS:
            raise DataError(f"columns {text!r}: unknown signal {ours!r} "
                            f"(signals: {', '.join(SIGNALS)})", argument="columns")
        if ours in mapping:
            raise DataError(f"columns {text!r}: signal {ours!r} is mapped twice",
                            argument="columns")
        mapping[ours] = theirs
    _check_distinct(mapping, f"columns {text!r}")
    return mapping


def _check_distinct(mapping: Mapping[str, str], where: str) -> None:
    """Refuse two of our signals read from one file column."""
    seen: dict[str, str] = {}
    for ours, theirs in mapping.items():
        if theirs in seen:
            raise DataError(f"{where}: signals {seen[theirs]!r} and {ours!r} are both mapped to "
                            f"the file's column {theirs!r} (map each signal to its own column; "
                            "an unmapped signal reads the column of its own name)",
                            argument="columns")
        seen[theirs] = ours


def _column_names(columns: Mapping[str, str] | str | None) -> dict[str, str]:
    """Our signal name → the file's column name, defaults filled in (each column once)."""
    if columns is None:
        return {name: name for name in SIGNALS}
    given = parse_columns(columns) if isinstance(columns, str) else dict(columns)
    unknown = sorted(set(given) - set(SIGNALS), key=str)
    if unknown:
        raise DataError(f"columns: unknown signal {unknown[0]!r} (signals: {', '.join(SIGNALS)})",
                        argument="columns")
    names = {name: str(given.get(name, name)) for name in SIGNALS}
    _check_distinct(names, f"columns {columns!r}")
    return names


# --- loading ---------------------------------------------------------------------------------


def load_experiment(
    path: str | os.PathLike,
    *,
    columns: Mapping[str, str] | str | None = None,
    units: str = "rad",
    time_tolerance: float = TIME_TOLERANCE,
) -> Experiment:
    """Read a log: ``.csv`` (header row), ``.npz`` (named arrays) or ``.mat`` (variables),
    or a folder of the Quanser flexible-link ``.mat`` files (:func:`load_quanser_flexlink`).

    ``columns`` maps our names t, u, theta, alpha to the file's column, array or variable
    names (a mapping or ``"t=time,u=Vm,..."``; unmapped names are looked up as they are).
    ``units`` is the angle unit in the file, ``"rad"`` or ``"deg"`` (converted to rad).
    Times must increase with relative step deviation from the median step at most
    ``time_tolerance``. Raises :class:`DataError`.
    """
    path = Path(path)
    if path.is_dir() and (path / "data_vm.mat").is_file():
        return load_quanser_flexlink(path)
    if units not in ANGLE_UNITS:
        raise DataError(f"{path}: units must be one of {', '.join(ANGLE_UNITS)}, got {units!r}",
                        argument="units")
    if not (math.isfinite(time_tolerance) and time_tolerance >= 0):
        raise DataError(f"{path}: time_tolerance must be a finite number >= 0, "
                        f"got {time_tolerance!r}", argument="time_tolerance")
    names = _column_names(columns)
    readers = {".csv": _read_csv, ".npz": _read_npz, ".mat": _read_mat}
    suffix = path.suffix.lower()
    if suffix not in readers:
        raise DataError(f"{path}: unknown file type {path.suffix!r} (expected .csv, .npz or .mat)",
                        argument="path")
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a file", argument="path")
    if not path.exists():
        raise DataError(f"{path}: file not found", argument="path")
    signals = readers[suffix](path, names)
    if units == "deg":
        signals["theta"] = np.deg2rad(signals["theta"])
        signals["alpha"] = np.deg2rad(signals["alpha"])
    dt = _check_time(signals["t"], path, names["t"], time_tolerance)
    metadata: dict[str, Any] = {
        "source": str(path), "format": suffix[1:], "units": dict(SIGNAL_UNITS),
        "file_units": units, "columns": names,
    }
    sidecar = read_sidecar(path)
    if sidecar is not None:
        metadata["sidecar"] = sidecar
    return Experiment(**signals, dt=dt, metadata=metadata)


def crop(record: Experiment, start: float | None = None, stop: float | None = None
         ) -> Experiment:
    """The samples of ``record`` with ``start`` ≤ t − t₀ < ``stop`` [s after its first
    sample; None: from the first, to the last], its time re-zeroed. ``metadata["crop"]``
    records the window; an empty or reversed window raises :class:`DataError`."""
    elapsed = np.asarray(record.t) - record.t[0]
    low = 0.0 if start is None else float(start)
    high = math.inf if stop is None else float(stop)
    where = str(record.metadata.get("source", "record"))
    if not (math.isfinite(low) and low >= 0 and high > low):
        raise DataError(f"{where}: crop {low:g}:{high:g} s must satisfy 0 <= start < stop",
                        argument="crop")
    keep = (elapsed >= low - 1e-9 * record.dt) & (elapsed < high - 1e-9 * record.dt)
    if keep.sum() < 2:
        raise DataError(f"{where}: crop {low:g}:{high:g} s keeps {int(keep.sum())} of the "
                        f"record's {elapsed[-1] + record.dt:g} s of samples", argument="crop")
    metadata = {key: value[keep] if isinstance(value, np.ndarray) and value.shape == keep.shape
                else value for key, value in record.metadata.items()}  # e.g. theta_ref
    metadata["crop"] = [low, None if math.isinf(high) else high]
    t = np.asarray(record.t)[keep]
    return dataclasses.replace(record, t=t - t[0], u=record.u[keep], theta=record.theta[keep],
                               alpha=record.alpha[keep], metadata=metadata)


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar beside a log: ``data.csv`` → ``data.csv.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


_JSON_KINDS = {dict: "object", list: "array", str: "string", bool: "boolean", int: "number",
               float: "number", type(None): "null"}


def _json_kind(value: object) -> str:
    return _JSON_KINDS.get(type(value), type(value).__name__)


def _short(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


def read_sidecar(path: str | os.PathLike) -> dict[str, Any] | None:
    """The content of the log's JSON sidecar, or None when there is none.

    The sidecar must be a JSON object; its ``params``, when present, an object mapping
    parameter names to finite numbers (the true values of a synthetic log). Anything else
    raises :class:`DataError` naming the sidecar and the key, before any work is done.
    """
    side = sidecar_path(path)
    if not side.is_file():
        return None
    try:
        text = side.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{side}: cannot read the sidecar ({err})", argument="sidecar") from None
    content = parse_json(str(text), where=str(side), error=DataError, argument="sidecar",
                         expected="a valid sidecar")
    if not isinstance(content, dict):
        raise DataError(f"{side}: the sidecar must be a JSON object, got a JSON "
                        f"{_json_kind(content)}", argument="sidecar")
    if "params" in content:
        params = content["params"]
        if not isinstance(params, dict):
            raise DataError(f"{side}: key 'params' must be a JSON object of parameter values, "
                            f"got a JSON {_json_kind(params)}", argument="sidecar")
        for key, value in params.items():
            if key not in PARAM_NAMES:
                raise DataError(f"{side}: params key {key!r} is not a parameter name (known: "
                                f"{', '.join(PARAM_NAMES)})", argument="sidecar")
            number = isinstance(value, int | float) and not isinstance(value, bool)
            try:
                finite = number and math.isfinite(value)
            except OverflowError:  # an integer past float's range
                finite = False
            if not finite:
                shown = _short(repr(value)) if number or isinstance(value, str) else (
                    f"a JSON {_json_kind(value)}")
                raise DataError(f"{side}: params key {key!r} must be a finite number, got "
                                f"{shown}", argument="sidecar")
    return content


def _read_csv(path: Path, names: dict[str, str]) -> dict[str, np.ndarray]:
    columns = read_csv_columns(path, names)
    _check_count(path, len(next(iter(columns.values()))))
    return columns


def read_csv_columns(path: str | os.PathLike, names: Mapping[str, str]) -> dict[str, np.ndarray]:
    """The named columns of a CSV file with a header row, as float arrays (one per sample).

    ``names`` maps our names to the file's column names. Every data row must have as many
    cells as the header row (blank lines carry no sample) and every cell read must be a
    finite number with a decimal point (not a decimal comma); a problem raises
    :class:`DataError` naming the file, the row, its line and the column.
    """
    path = Path(path)
    rows: list[tuple[int, list[str]]] = []
    try:
        with open(path, newline="", encoding="utf-8-sig") as stream:
            reader = csv.reader(stream)
            for row in reader:
                if any(cell.strip() for cell in row):  # blank lines carry no sample
                    rows.append((reader.line_num, row))
    except FileNotFoundError:
        raise DataError(f"{path}: file not found", argument="path") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a folder, not a file", argument="path") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a UTF-8 text (CSV) file", argument="path") from None
    except csv.Error as err:
        raise DataError(f"{path}: not valid CSV near line {reader.line_num} ({err})",
                        argument="path") from None
    except OSError as err:
        raise DataError(f"{path}: cannot read the file ({err.strerror})", argument="path") from None
    if not rows:
        raise DataError(f"{path}: the file is empty (expected a header row naming the columns "
                        f"{', '.join(names.values())}, then one row per sample)", argument="path")
    header = [cell.strip() for cell in rows[0][1]]
    data = rows[1:]
    indices: dict[str, tuple[int, str]] = {}
    for ours, theirs in names.items():
        label = theirs if theirs == ours else f"{theirs} ({ours})"
        if header.count(theirs) != 1:
            problem = "appears more than once" if theirs in header else "is missing"
            raise DataError(f"{path}: column {label!r} {problem} in the header row "
                            f"(columns: {', '.join(repr(c) for c in header)})", argument="path")
        indices[ours] = header.index(theirs), label
    width = len(header)
    out = {ours: np.empty(len(data)) for ours in names}
    for k, (line, row) in enumerate(data):
        if len(row) != width:
            counts = f"the row has {len(row)} cells, the header row {width}"
            for _, (index, label) in indices.items():
                if len(row) <= index or not row[index].strip():
                    raise DataError(f"{path}: row {k + 1} (line {line}), column {label!r}: no "
                                    f"value ({counts})", argument="path")
            hint = ""
            if len(row) > width and _split_decimal(row):
                hint = "; a decimal comma? write 0.5 or quote the cell"
            raise DataError(f"{path}: row {k + 1} (line {line}): {counts} "
                            f"({', '.join(repr(c) for c in header)}){hint}", argument="path")
        for ours, (index, label) in indices.items():
            at = f"{path}: row {k + 1} (line {line}), column {label!r}"
            cell = row[index]
            if not cell.strip():
                raise DataError(f"{at}: no value", argument="path")
            try:
                value = float(cell)
            except ValueError:
                if _DECIMAL_COMMA.fullmatch(cell):
                    raise DataError(f"{at}: {cell!r} uses a decimal comma; write "
                                    f"{cell.strip().replace(',', '.')} (a point is the decimal "
                                    "separator)", argument="path") from None
                raise DataError(f"{at}: {cell!r} is not a number", argument="path") from None
            if not math.isfinite(value):
                raise DataError(f"{at}: {cell!r} is not finite", argument="path")
            out[ours][k] = value
    return out


_DECIMAL_COMMA = re.compile(r"\s*[+-]?(\d+,\d*|,\d+)([eE][+-]?\d+)?\s*")
"""A number written with a decimal comma, e.g. ``0,5`` or ``-1,25e-3``."""

_INTEGER = re.compile(r"\s*[+-]?\d+\s*")
_DIGITS = re.compile(r"\d+([eE][+-]?\d+)?\s*")


def _split_decimal(row: list[str]) -> bool:
    """Whether two neighbouring cells look like one number split at a decimal comma
    (``0,5`` written unquoted: an integer cell followed by a cell of digits)."""
    return any(_INTEGER.fullmatch(a) and _DIGITS.fullmatch(b)
               for a, b in zip(row, row[1:], strict=False))


def _reason(err: BaseException) -> str:
    """One line saying why a foreign reader failed."""
    text = " ".join(str(err).split()) or type(err).__name__
    return _short(text, 200)


def _read_npz(path: Path, names: dict[str, str]) -> dict[str, np.ndarray]:
    unreadable = f"{path}: not a readable .npz archive"
    try:
        loaded = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{unreadable} ({_reason(err)})", argument="path") from None
    except Exception as err:  # numpy and zipfile may raise other types on a damaged file
        raise DataError(f"{unreadable} ({type(err).__name__}: {_reason(err)})",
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
        raise DataError(f"{unreadable} ({_reason(err)})", argument="path") from None
    except Exception as err:  # e.g. zlib.error from a damaged member
        raise DataError(f"{unreadable} ({type(err).__name__}: {_reason(err)})",
                        argument="path") from None
    return _named_arrays(path, arrays, names, kind="array")


def _loadmat(path: Path, argument: str = "path") -> dict[str, Any]:
    """``scipy.io.loadmat(path)``, any failure to read it one :class:`DataError` line."""
    import scipy.io
    from scipy.io.matlab import MatReadError

    unreadable = f"{path}: not a readable MATLAB .mat file"
    try:
        return scipy.io.loadmat(path)
    except (MatReadError, ValueError, OSError, TypeError, NotImplementedError, EOFError) as err:
        raise DataError(f"{unreadable} ({_reason(err)})", argument=argument) from None
    except Exception as err:  # scipy's readers raise other types on damaged files
        raise DataError(f"{unreadable} ({type(err).__name__}: {_reason(err)})",
                        argument=argument) from None


def _read_mat(path: Path, names: dict[str, str]) -> dict[str, np.ndarray]:
    variables = _loadmat(path)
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
    _check_count(path, lengths["t"])
    return out


def _check_count(path: Path, count: int) -> None:
    if count < MIN_SAMPLES:
        raise DataError(f"{path}: has {count} samples; at least {MIN_SAMPLES} are needed",
                        argument="path")


def _check_time(t: np.ndarray, path: Path, column: str, tolerance: float) -> float:
    """The sample time dt [s] of increasing, uniformly spaced times ``t``."""
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        k = bad[0] + 1  # 0-based index of the offending sample
        raise DataError(f"{path}: row {k + 1}, column {column!r}: time {float(t[k])!r} s is not "
                        f"after the previous row's {float(t[k - 1])!r} s (times must increase)",
                        argument="path")
    median = float(np.median(steps))
    deviation = np.abs(steps - median) / median
    worst = int(np.argmax(deviation))
    if deviation[worst] > tolerance:
        raise DataError(
            f"{path}: column {column!r}: time is not uniformly sampled: the step from row "
            f"{worst + 1} to row {worst + 2} is {float(steps[worst])!r} s against a median step "
            f"of {median!r} s (relative deviation {deviation[worst]:.3g} > tolerance "
            f"{tolerance:g}; resample the log, or pass a larger time_tolerance)", argument="path")
    return float((t[-1] - t[0]) / (len(t) - 1))


# --- writing ---------------------------------------------------------------------------------


def save_experiment(experiment: Experiment, path: str | os.PathLike, *,
                    overwrite: bool = False) -> None:
    """Write ``experiment`` as CSV ``t,u,theta,alpha`` (SI, full precision), atomically.

    If ``experiment.metadata`` has a ``"sidecar"``, it is written as JSON to ``<path>.json``
    too. Each file goes to a temporary file in the same folder first and is then renamed, so
    a failure leaves no partial file (:func:`sysid.outputs.write_atomically`). Raises
    ``FileExistsError`` if a target exists and ``overwrite`` is False.
    """
    path = Path(path)
    sidecar = experiment.metadata.get("sidecar")
    targets = [path] + ([sidecar_path(path)] if sidecar is not None else [])
    if not overwrite:
        for target in targets:
            if target.exists() or target.is_symlink():
                raise FileExistsError(f"{target} exists (pass overwrite=True to replace it)")
    from .outputs import write_atomically

    table = np.column_stack([experiment.t, experiment.u, experiment.theta, experiment.alpha])
    write_atomically(path, lambda tmp: write_csv(tmp, SIGNALS, table))
    if sidecar is not None:
        write_atomically(targets[1], lambda tmp: tmp.write_text(
            json.dumps(sidecar, indent=2) + "\n", encoding="utf-8"))


def write_csv(path: str | os.PathLike, columns: Sequence[str], table: ArrayLike) -> None:
    """Write ``table`` (N, len(columns)) under a header row of ``columns``, each float as
    its ``repr`` (the shortest text that reads back to the same float64). The one CSV
    writer (``save_experiment``, ``sysid simulate``)."""
    rows = np.asarray(table, dtype=float)
    with open(path, "w", newline="") as stream:
        stream.write(",".join(columns) + "\n")
        stream.writelines(",".join(map(repr, row)) + "\n" for row in rows.tolist())


# --- the real Quanser SRV02 flexible-link logs (../shared/data/real) ------------------------


def load_quanser_flexlink(folder: str | os.PathLike) -> Experiment:
    """The Leylaz (2020) SRV02 flexible-link record from ``data_vm.mat``, ``data_theta.mat``
    and ``data_alpha.mat`` in ``folder``.

    The files hold ``data_vm`` [t s, Vm V], ``data_theta`` [t s, theta_ref deg, theta deg]
    and ``data_alpha`` [t s, alpha deg]; angles are converted to rad. ``metadata`` names the
    source and holds ``theta_ref`` (N,) rad, the closed loop's reference.
    """
    folder = Path(folder)
    tables: dict[str, np.ndarray] = {}
    for name, width in (("data_vm", 2), ("data_theta", 3), ("data_alpha", 2)):
        file = folder / f"{name}.mat"
        if not file.is_file():
            raise DataError(f"{file}: file not found", argument="folder")
        variables = _loadmat(file, "folder")
        if name not in variables:
            raise DataError(f"{file}: variable {name!r} is missing", argument="folder")
        try:
            table = np.asarray(variables[name], dtype=float)
        except (ValueError, TypeError) as err:
            raise DataError(f"{file}: variable {name!r} is not a numeric table ({_reason(err)})",
                            argument="folder") from None
        if table.ndim != 2 or table.shape[1] != width:
            raise DataError(f"{file}: variable {name!r} has shape {table.shape}; expected "
                            f"(N, {width})", argument="folder")
        tables[name] = table
    t = tables["data_vm"][:, 0]
    for name in ("data_theta", "data_alpha"):
        if tables[name].shape[0] != t.shape[0] or not np.allclose(tables[name][:, 0], t):
            raise DataError(f"{folder / (name + '.mat')}: its times differ from data_vm.mat's",
                            argument="folder")
    for name, table in tables.items():
        bad = np.argwhere(~np.isfinite(table))
        if bad.size:
            raise DataError(f"{folder / (name + '.mat')}: row {bad[0, 0] + 1}, column "
                            f"{bad[0, 1] + 1}: value is not finite", argument="folder")
    _check_count(folder, t.shape[0])
    dt = _check_time(t, folder / "data_vm.mat", "t", TIME_TOLERANCE)
    metadata = {
        "source": str(folder), "format": "mat", "units": dict(SIGNAL_UNITS), "file_units": "deg",
        "rig": "Quanser SRV02 + rotary flexible link (Leylaz, Ma, Sun 2020), closed loop",
        "theta_ref": np.deg2rad(tables["data_theta"][:, 1]),
    }
    return Experiment(t=t, u=tables["data_vm"][:, 1], theta=np.deg2rad(tables["data_theta"][:, 2]),
                      alpha=np.deg2rad(tables["data_alpha"][:, 1]), dt=dt, metadata=metadata)


def synthesize(params: Params, commanded: np.ndarray, *, dt: float,
               x0: np.ndarray | None = None, method: str = "ode", noise: float = 0.0,
               quantize: int | None = None, saturate: float | None = None, seed: int = 0,
               plant=None) -> Experiment:
    """The log a DAQ would record when ``commanded`` (N,) [V] drives ``plant`` (default
    ``flexjoint``; a :class:`~sysid.plants.Plant` or spec whose measured channels are θ and
    α).

    The voltage is clipped to ±``saturate`` V (the clipped voltage is logged as ``u``); the
    plant sees it ``params.delay`` samples late (zeros first) and offset by ``params.u0``;
    N(0, ``noise``²) rad noise from ``numpy.random.default_rng(seed)`` is added to θ and α
    (θ's N draws, then α's; α as the gauge reads it), which are then rounded to the nearest
    of ``quantize`` counts per revolution. Raises :class:`~sysid.SimulationError` if the
    simulation fails.
    """
    u = np.asarray(commanded, dtype=float)
    if saturate is not None:
        u = np.clip(u, -saturate, saturate)
    traj = simulate(params, u, dt=dt, x0=x0, method=method, plant=plant)
    angles = np.stack([np.asarray(traj.theta), np.asarray(traj.alpha)])  # (2, N)
    if noise > 0:
        angles += np.random.default_rng(seed).normal(0.0, noise, angles.shape)
    if quantize is not None:
        count = 2.0 * np.pi / quantize
        angles = np.round(angles / count) * count + 0.0  # + 0.0: no "-0.0" in the log
    t = dt * np.arange(u.shape[0])
    return Experiment(t=t, u=u, theta=angles[0], alpha=angles[1], dt=dt)


SHIPPED_LOGS: tuple[str, ...] = ("quanser2010_prbs.csv", "quanser2010_square.csv",
                                 "quanser2010_chirp.csv", "thesis_vertical_prbs.csv")
"""The synthetic logs the project ships (``data/`` of the repository; installed with the
package under ``<prefix>/share/sysid/data``)."""


def shipped_log(name: str) -> Path:
    """The path of one of :data:`SHIPPED_LOGS`: the repository's ``data/`` folder when sysid
    runs from a checkout, else the copy installed under ``<sys.prefix>/share/sysid/data``."""
    import sys

    if name not in SHIPPED_LOGS:
        raise ArgumentError(f"unknown shipped log {name!r}; the shipped logs are "
                         f"{', '.join(SHIPPED_LOGS)}", argument="name")
    places = [Path(__file__).resolve().parents[1] / "data",
              Path(sys.prefix) / "share" / "sysid" / "data"]
    for folder in places:
        if (folder / name).is_file():
            return folder / name
    raise FileNotFoundError(f"shipped log {name} is not installed (looked in "
                            f"{', '.join(str(p) for p in places)})")
