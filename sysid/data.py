"""Logged experiments: the :class:`Experiment` record, and reading and writing its files.

An experiment is what a DAQ writes (MODEL.md §1): uniformly sampled times t_k, the voltage
u_k held on [t_k, t_{k+1}) and the measured angles θ (hub) and α (deflection) at t_k. Files
are CSV (a header row), NumPy ``.npz`` or MATLAB ``.mat``; a JSON sidecar ``<file>.json``
beside a log (written by ``sysid synth``: the true parameters and how the log was made) is
read into ``metadata["sidecar"]``. Every problem in a file raises :class:`DataError` with one
message naming the file, the column and the (1-based data) row.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._checks import parse_json
from .archives import loadmat, read_mat, read_npz, reason, short
from .errors import ArgumentError
from .errors import DataError as DataError
from .limits import MAX_STATE_SAMPLES, MIN_STATES
from .params import PARAM_NAMES
from .tables import DELIMITERS, TEXT_SUFFIXES, column_position, read_table

SIGNALS: tuple[str, ...] = ("t", "u", "theta", "alpha")
"""The signals of an experiment, in file order: time [s], voltage [V], hub and deflection
angles [rad]."""

SIGNAL_UNITS: dict[str, str] = {"t": "s", "u": "V", "theta": "rad", "alpha": "rad"}
"""Units of the signals of an :class:`Experiment`."""

MIN_SAMPLES = 10
"""Fewest samples an experiment may have."""

MAX_ROWS = MAX_STATE_SAMPLES // MIN_STATES
"""Default ceiling on the samples :func:`load_experiment` reads from one file: every use of
a log (a simulation, a fit's Jacobian) costs at least the 4 states of the flexible joint
per sample, so a longer log is past the default work ceiling of any command anyway."""

TIME_TOLERANCE = 1e-6
"""Default largest relative deviation of a time step from the median step (printed-decimal
rounding of the times stays far below it)."""

ANGLE_UNITS = ("rad", "deg")

PROVENANCE_KEYS = ("source", "format", "delimiter", "columns", "file_units", "time_unit",
                   "time_tolerance", "scale", "crop", "resample")
"""The ``metadata`` entries of an :class:`Experiment` that say how it was read."""




DT_AGREEMENT = 0.01
"""Largest relative difference an :class:`Experiment`'s ``dt`` may have from the mean step
of its ``t`` (a crop of a jittery clock differs a little; a mistyped ``dt`` by far more)."""


def _private(array: Any) -> bool:
    """Whether ``array`` is already what an :class:`Experiment` keeps: a read-only float64
    array that owns its memory (a loader's, or another record's), so no copy is needed."""
    return (isinstance(array, np.ndarray) and array.dtype == np.float64 and array.base is None
            and not array.flags.writeable)


@dataclasses.dataclass(frozen=True, eq=False)
class Experiment:
    """One logged record, N uniformly spaced samples (the arrays are read-only).

    - ``t`` (N,) s — sample times, t_k = t_0 + k·dt.
    - ``u`` (N,) V — motor voltage applied (held) on [t_k, t_{k+1}).
    - ``theta`` (N,) rad — measured hub angle at t_k.
    - ``alpha`` (N,) rad — measured joint deflection at t_k.
    - ``dt`` s — the sample time, (t_{N-1} − t_0)/(N − 1) (one that differs from that by
      more than :data:`DT_AGREEMENT` raises :class:`~sysid.ArgumentError`).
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
            given = getattr(self, name)
            if not _private(given):
                given = np.array(given, dtype=float)  # a private, read-only copy
                given.setflags(write=False)
            object.__setattr__(self, name, given)
        shapes = {name: getattr(self, name).shape for name in SIGNALS}
        if len(set(shapes.values())) != 1 or len(shapes["t"]) != 1:
            culprit = "t" if len(shapes["t"]) != 1 else next(
                name for name in SIGNALS if shapes[name] != shapes["t"])
            raise ArgumentError(f"t, u, theta and alpha must be 1-D of one length, got {shapes}",
                                argument=culprit)
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "metadata", dict(self.metadata))
        n = self.t.shape[0]
        span = float(self.t[-1] - self.t[0]) / (n - 1) if n >= 2 else self.dt
        if not (math.isfinite(self.dt) and self.dt > 0
                and abs(span - self.dt) <= DT_AGREEMENT * self.dt):
            raise ArgumentError(f"dt = {self.dt!r} s contradicts t, whose samples are "
                                f"{span!r} s apart on average ((t[-1] - t[0]) / (N - 1)); "
                                "give the sample time of t", argument="dt")

    @property
    def n(self) -> int:
        """Number of samples N."""
        return self.t.shape[0]

    @property
    def tip(self) -> np.ndarray:
        """Tip angle θ + α [rad], shape (N,)."""
        return self.theta + self.alpha

    def provenance(self) -> dict[str, Any]:
        """What the loader did, as JSON: the entries of :data:`PROVENANCE_KEYS` in
        ``metadata`` (source, format, delimiter, the file's column of each signal, units,
        time unit, scales, crop, resampling), with the sample count and interval."""
        out = {key: self.metadata[key] for key in PROVENANCE_KEYS if key in self.metadata}
        return {**out, "samples": self.n, "dt": self.dt}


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


TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
"""Units of a log's time column, in seconds each."""

SAMPLE_INTERVAL_RANGE = (1e-5, 0.05)
"""The sample intervals [s] a rig log may have (100 kHz … 20 Hz); anything else is almost
always a time column read in the wrong unit, and is refused."""

SCALED_SIGNALS = ("u", "theta", "alpha")
"""The signals a per-column scale factor may multiply (the time has ``time_unit``)."""


def load_experiment(
    path: str | os.PathLike,
    *,
    columns: Mapping[str, str] | str | None = None,
    units: str = "rad",
    delimiter: str | None = None,
    time_unit: str = "s",
    scale: Mapping[str, float] | None = None,
    start: float | None = None,
    stop: float | None = None,
    resample: float | None = None,
    time_tolerance: float = TIME_TOLERANCE,
    max_rows: float | None = MAX_ROWS,
) -> Experiment:
    """Read a log as recorded: delimited text (``.csv``, ``.txt``, ``.tsv``, ``.dat``:
    :func:`~sysid.tables.read_table`), ``.npz`` (named arrays), ``.mat`` (variables), or a
    folder of the Quanser flexible-link ``.mat`` files (:func:`load_quanser_flexlink`).

    - ``columns`` maps our names t, u, theta, alpha to the file's columns: header names, or
      in text files 1-based positions (``"t=1,u=7,theta=2,alpha=3"``); unmapped names are
      looked up as they are. ``delimiter``: a key of :data:`~sysid.tables.DELIMITERS`, or
      None to detect it.
    - ``time_unit`` (:data:`TIME_UNITS`) converts the time column to seconds. A sample
      interval outside :data:`SAMPLE_INTERVAL_RANGE` is refused with the unit it suggests.
    - ``scale`` multiplies the file's u, theta or alpha values (e.g. ``{"alpha": -2.2222}``
      for a tip deflection in m over a 0.45 m arm, of the opposite sign), before ``units``
      (``"rad"`` or ``"deg"``, the angles' unit after scaling) converts the angles to rad.
    - ``start``/``stop`` [s after the first sample] crop the record (:func:`crop`);
      ``resample`` [s], a whole multiple of the sample interval, decimates it
      (:func:`resample`: every q-th angle sample, the voltage's interval mean).

    Times must increase with relative step deviation from the median step at most
    ``time_tolerance`` (a coarse or jittery clock, e.g. float32 times, needs a larger one;
    the samples are then taken as uniform at the mean step). ``max_rows`` (None: no bound)
    bounds the samples read: a file with more is refused while it is read
    (:func:`~sysid.tables.read_table`; an archive by its arrays' declared shapes), before
    it fills memory. ``metadata`` records the source, format, delimiter, the file's column
    of each signal, the time unit (and a non-default time tolerance), scales, crop and
    resampling. Raises :class:`DataError`.
    """
    path = Path(path)
    factors = _check_options(path, units=units, delimiter=delimiter, time_unit=time_unit,
                             scale=scale, time_tolerance=time_tolerance)
    if path.is_dir() and (path / "data_vm.mat").is_file():
        record = load_quanser_flexlink(path)
        if scale or time_unit != "s" or units != "rad" or columns is not None:
            raise DataError(f"{path}: a Quanser flexible-link folder is read as recorded; "
                            "columns, units, time_unit and scale do not apply to it",
                            argument="path")
        return _window(record, start=start, stop=stop, resample_dt=resample)
    names = _column_names(columns)
    suffix = path.suffix.lower()
    if suffix not in (*TEXT_SUFFIXES, ".npz", ".mat"):
        raise DataError(f"{path}: unknown file type {path.suffix!r} (expected "
                        f"{', '.join(TEXT_SUFFIXES)}, .npz or .mat)", argument="path")
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a file", argument="path")
    if not path.exists():
        raise DataError(f"{path}: file not found", argument="path")
    metadata: dict[str, Any] = {"source": str(path), "format": suffix[1:]}
    if suffix in TEXT_SUFFIXES:
        table = read_table(path, names, delimiter=delimiter, max_rows=max_rows)
        signals, sources, labels = table.columns, table.sources, table.labels
        metadata["delimiter"] = table.delimiter
    else:
        positional = [ours for ours, theirs in names.items()
                      if column_position(theirs) is not None]
        if positional:
            raise DataError(f"{path}: {positional[0]} names column {names[positional[0]]}; "
                            "columns by position are for text files (name the array)",
                            argument="columns")
        signals = (read_npz if suffix == ".npz" else read_mat)(path, names, max_rows=max_rows)
        kind = "array" if suffix == ".npz" else "variable"
        sources = dict(names)
        labels = {ours: f"{kind} {theirs!r}" for ours, theirs in names.items()}
    _check_count(path, len(signals["t"]))
    # in place: the arrays are the reader's own, and a long log's copies would double it
    signals = {ours: np.array(values, dtype=float, copy=None) for ours, values in signals.items()}
    if time_unit != "s":
        signals["t"] *= TIME_UNITS[time_unit]
    for ours, factor in factors.items():
        signals[ours] *= factor
    if units == "deg":
        np.deg2rad(signals["theta"], out=signals["theta"])
        np.deg2rad(signals["alpha"], out=signals["alpha"])
    for values in signals.values():
        values.setflags(write=False)  # the record takes them as they are (no copy)
    dt = _check_time(signals["t"], path, labels["t"], time_tolerance)
    _check_interval(dt, path, labels["t"], time_unit)
    metadata.update({"units": dict(SIGNAL_UNITS), "file_units": units, "columns": sources,
                     "time_unit": time_unit, "scale": factors})
    if time_tolerance != TIME_TOLERANCE:
        metadata["time_tolerance"] = time_tolerance
    sidecar = read_sidecar(path)
    if sidecar is not None:
        metadata["sidecar"] = sidecar
    record = Experiment(**signals, dt=dt, metadata=metadata)
    del signals
    return _window(record, start=start, stop=stop, resample_dt=resample)


def _check_options(path: Path, *, units, delimiter, time_unit, scale, time_tolerance
                   ) -> dict[str, float]:
    """Check the loader's options before the file is read; the scale factors as floats."""
    if units not in ANGLE_UNITS:
        raise DataError(f"{path}: units must be one of {', '.join(ANGLE_UNITS)}, got {units!r}",
                        argument="units")
    if delimiter is not None and delimiter not in DELIMITERS:
        raise DataError(f"{path}: delimiter must be one of {', '.join(DELIMITERS)}, got "
                        f"{delimiter!r}", argument="delimiter")
    if time_unit not in TIME_UNITS:
        raise DataError(f"{path}: time_unit must be one of {', '.join(TIME_UNITS)}, got "
                        f"{time_unit!r}", argument="time_unit")
    if not (math.isfinite(time_tolerance) and time_tolerance >= 0):
        raise DataError(f"{path}: time_tolerance must be a finite number >= 0, "
                        f"got {time_tolerance!r}", argument="time_tolerance")
    factors = {}
    for name, value in dict(scale or {}).items():
        if name not in SCALED_SIGNALS:
            hint = " (the time column's unit is time_unit)" if name == "t" else ""
            raise DataError(f"{path}: scale names {name!r}; it scales "
                            f"{', '.join(SCALED_SIGNALS)}{hint}", argument="scale")
        try:
            factor = float(value)
        except (TypeError, ValueError):
            factor = math.nan
        if not (math.isfinite(factor) and factor != 0):
            raise DataError(f"{path}: scale {name}={value!r} must be a finite, nonzero number",
                            argument="scale")
        factors[name] = factor
    return factors


def _check_interval(dt: float, path: Path, column: str, time_unit: str) -> None:
    """Refuse a sample interval outside :data:`SAMPLE_INTERVAL_RANGE`, naming the time unit
    that would bring it inside."""
    low, high = SAMPLE_INTERVAL_RANGE
    if low <= dt <= high:
        return
    raw = dt / TIME_UNITS[time_unit]
    likely = [unit for unit, size in TIME_UNITS.items()
              if unit != time_unit and low <= raw * size <= high]
    hint = (f"; the times look like {likely[0]}: pass time_unit={likely[0]!r} (--time-unit "
            f"{likely[0]}), giving {raw * TIME_UNITS[likely[0]]:g} s" if likely else
            "; check the time column and its unit (time_unit, --time-unit)")
    raise DataError(f"{path}: {column}: a sample interval of {dt:g} s (read as "
                    f"{time_unit}) is outside {low:g} … {high:g} s{hint}", argument="time_unit")


def _window(record: Experiment, *, start, stop, resample_dt) -> Experiment:
    if start is not None or stop is not None:
        record = crop(record, start, stop)
    if resample_dt is not None:
        record = resample(record, resample_dt)
    return record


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


def resample(record: Experiment, dt: float) -> Experiment:
    """``record`` decimated to the sample interval ``dt`` [s], a whole multiple q of its own.

    The measured angles are subsampled: every q-th sample is kept, unfiltered. A grey-box
    model predicts the angles' values at the sample times, and the subsampled angles are
    exactly those values (noise and all; white noise stays white), so the fit stays
    unbiased and its intervals cover. (An anti-aliasing filter, as in scipy's ``decimate``,
    replaces each sample by a local average the model does not predict: on the shipped PRBS
    log decimated 5× it biased Kt by 0.2 % and every 95 % interval excluded the truth.)
    The voltage is held between samples (zero-order hold), so each new sample is the mean
    of the q it replaces: the held input then has the same integral over every new
    interval as the applied one, and no delay; an input held over whole new intervals (a
    PRBS whose bits last a multiple of ``dt``) is kept exactly. (Filtering the voltage, as
    MATLAB's ``idresamp`` does, shifts a held input by half an old sample and rounds its
    steps; on a 1 ms PRBS log decimated to 2 ms that biased Ks and Kt by up to 3 standard
    deviations.) ``metadata["resample"]`` records it. The whole-multiple test allows the
    record's ``time_tolerance`` (a jittery clock's mean step)."""
    where = str(record.metadata.get("source", "record"))
    target = float(dt)
    factor = target / record.dt if math.isfinite(target) and target > 0 else math.nan
    q = round(factor) if math.isfinite(factor) else 0
    slack = max(1e-6, float(record.metadata.get("time_tolerance", 0.0)))
    if q < 1 or abs(factor - q) > slack * max(q, 1):
        raise DataError(f"{where}: resample {dt!r} s must be a whole multiple of the sample "
                        f"interval {record.dt:g} s", argument="resample")
    if q == 1:
        return record
    if record.n // q < MIN_SAMPLES:
        raise DataError(f"{where}: resample {target:g} s leaves {record.n // q} samples; at "
                        f"least {MIN_SAMPLES} are needed", argument="resample")
    keep = np.arange(0, record.n, q)
    u = np.asarray(record.u, dtype=float)
    signals = {"u": np.add.reduceat(u, keep) / np.diff(np.append(keep, record.n)),
               "theta": np.asarray(record.theta)[keep], "alpha": np.asarray(record.alpha)[keep]}
    metadata = {key: value[keep] if isinstance(value, np.ndarray) and value.shape == (record.n,)
                else value for key, value in record.metadata.items()}
    metadata["resample"] = {"from_dt": record.dt, "to_dt": record.dt * q, "factor": q,
                            "filter": "angles: every q-th sample, unfiltered; voltage: mean "
                                      "over each interval"}
    t = np.asarray(record.t)[keep]
    return Experiment(t=t, **signals, dt=float((t[-1] - t[0]) / (len(t) - 1)),
                      metadata=metadata)


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar beside a log: ``data.csv`` → ``data.csv.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


_JSON_KINDS = {dict: "object", list: "array", str: "string", bool: "boolean", int: "number",
               float: "number", type(None): "null"}


def _json_kind(value: object) -> str:
    return _JSON_KINDS.get(type(value), type(value).__name__)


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
                shown = short(repr(value)) if number or isinstance(value, str) else (
                    f"a JSON {_json_kind(value)}")
                raise DataError(f"{side}: params key {key!r} must be a finite number, got "
                                f"{shown}", argument="sidecar")
    return content


def _check_count(path: Path, count: int) -> None:
    if count < MIN_SAMPLES:
        raise DataError(f"{path}: has {count} samples; at least {MIN_SAMPLES} are needed",
                        argument="path")


def _check_time(t: np.ndarray, path: Path, column: str, tolerance: float) -> float:
    """The sample time dt [s] of increasing, uniformly spaced times ``t`` (one temporary of
    t's size, for a long log)."""
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        k = bad[0] + 1  # 0-based index of the offending sample
        raise DataError(f"{path}: row {k + 1}, {column}: time {float(t[k])!r} s is not "
                        f"after the previous row's {float(t[k - 1])!r} s (times must increase)",
                        argument="path")
    median = float(np.median(steps))
    deviation = steps  # in place: |step - median| / median
    deviation -= median
    np.abs(deviation, out=deviation)
    deviation /= median
    worst = int(np.argmax(deviation))
    if deviation[worst] > tolerance:
        relative = float(deviation[worst])
        if relative < JITTER:
            hint = (f"a coarse or jittery clock (e.g. float32 times)? pass a larger time "
                    f"tolerance, e.g. --time-tolerance {_round_up(relative):g} "
                    "(time_tolerance=), to take the samples as uniform at the mean step")
        else:
            hint = ("samples missing or repeated? crop the log to a uniformly sampled part "
                    "(--start/--stop or PATH@START:STOP; start=, stop=)")
        raise DataError(
            f"{path}: {column}: time is not uniformly sampled: the step from row "
            f"{worst + 1} to row {worst + 2} is {float(t[worst + 1] - t[worst])!r} s against "
            f"a median step of {median!r} s (relative deviation {relative:.3g} > tolerance "
            f"{tolerance:g}; {hint})", argument="path")
    return float((t[-1] - t[0]) / (len(t) - 1))


JITTER = 0.25
"""A time step that deviates from the median by less than this fraction is clock jitter or
rounding (a larger ``time_tolerance`` accepts it); a larger one is a gap."""


def _round_up(value: float) -> float:
    """``value`` rounded up to two significant digits (0.0303 → 0.031)."""
    scale = 10.0 ** (math.floor(math.log10(value)) - 1)
    return math.ceil(value / scale * (1 - 1e-12)) * scale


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
        variables = loadmat(file, "folder")
        if name not in variables:
            raise DataError(f"{file}: variable {name!r} is missing", argument="folder")
        try:
            table = np.asarray(variables[name], dtype=float)
        except (ValueError, TypeError) as err:
            raise DataError(f"{file}: variable {name!r} is not a numeric table ({reason(err)})",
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
    dt = _check_time(t, folder / "data_vm.mat", "column 1 (t)", TIME_TOLERANCE)
    metadata = {
        "source": str(folder), "format": "mat", "units": dict(SIGNAL_UNITS), "file_units": "deg",
        "rig": "Quanser SRV02 + rotary flexible link (Leylaz, Ma, Sun 2020), closed loop",
        "theta_ref": np.deg2rad(tables["data_theta"][:, 1]),
    }
    return Experiment(t=t, u=tables["data_vm"][:, 1], theta=np.deg2rad(tables["data_theta"][:, 2]),
                      alpha=np.deg2rad(tables["data_alpha"][:, 1]), dt=dt, metadata=metadata)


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
