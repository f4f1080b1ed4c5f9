"""Reading delimited text logs: CSV, tab- or whitespace-separated, with comment lines.

A lab's DAQ writes many dialects of one table: a comma, a tab or runs of spaces between the
cells; comment lines starting with ``%`` or ``#`` (MATLAB's and Python's habits); a header
row naming the columns, or none. :func:`read_table` reads them all and picks columns by
header name or by 1-based position; every problem raises :class:`~sysid.DataError` with one
line naming the file, the row and its line, and the column.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import DataError

DELIMITERS: dict[str, str | None] = {"comma": ",", "tab": "\t", "semicolon": ";",
                                     "whitespace": None}
"""The cell separators :func:`read_table` knows, by name (None: runs of spaces or tabs)."""

COMMENT_PREFIXES = ("%", "#")
"""A line whose first non-blank character is one of these is a comment."""

TEXT_SUFFIXES = (".csv", ".txt", ".tsv", ".dat")
"""File name endings read as delimited text."""


class Table(NamedTuple):
    """What :func:`read_table` read: ``columns`` (our name → float array, one per data row),
    ``delimiter`` (a key of :data:`DELIMITERS`), ``sources`` (our name → the file's column:
    its header name, or its 1-based position as digits when no header names it), ``labels``
    (our name → the column as messages name it) and ``header`` (the column names, or ()
    when the file has none)."""

    columns: dict[str, np.ndarray]
    delimiter: str
    sources: dict[str, str]
    labels: dict[str, str]
    header: tuple[str, ...]


def column_position(spec: str) -> int | None:
    """The 0-based position a column spec names (``"3"`` → 2), or None for a name."""
    text = spec.strip()
    if not text.isdigit():
        return None
    position = int(text)
    return position - 1 if position >= 1 else -1


def read_table(path: str | os.PathLike, names: Mapping[str, str], *,
               delimiter: str | None = None) -> Table:
    """The columns ``names`` (our name → the file's column name, or its 1-based position as
    digits) of a delimited text file, as float arrays.

    ``delimiter`` is a key of :data:`DELIMITERS`, or None to detect it from the first
    non-comment line (a tab, else a comma, else a semicolon, else whitespace). Blank lines and
    comment lines (:data:`COMMENT_PREFIXES`) carry no sample. The first other line is the
    header row when any of its cells is not a number; otherwise the data start there and
    the last comment line before them, split by the same delimiter, names the first columns
    (e.g. ``%Time (s)<TAB>Hub angle…``; it may name fewer than there are). Every data row
    must have as many cells as the first and every cell read must be a finite number with a
    decimal point (not a decimal comma).
    """
    path = Path(path)
    if delimiter is not None and delimiter not in DELIMITERS:
        raise DataError(f"{path}: delimiter must be one of {', '.join(DELIMITERS)}, got "
                        f"{delimiter!r}", argument="delimiter")
    lines = _lines(path)
    comment, first = None, None
    for index, (_, text) in enumerate(lines):
        if text.lstrip().startswith(COMMENT_PREFIXES):
            comment = text.lstrip()[1:]
            continue
        first = index
        break
    wanted = ", ".join(names.values())
    if first is None:
        raise DataError(f"{path}: the file is empty (expected a header row naming the columns "
                        f"{wanted}, then one row per sample)", argument="path")
    if delimiter is None:
        delimiter = _detect(lines[first][1])
    rows = [(number, _split(text, delimiter)) for number, text in lines[first:]
            if not text.lstrip().startswith(COMMENT_PREFIXES)]
    header: tuple[str, ...] = ()
    if not all(_is_number(cell) for cell in rows[0][1]):
        header = tuple(cell.strip() for cell in rows[0][1])
        rows = rows[1:]
    width = len(header) if header else len(rows[0][1])
    if not header and comment is not None:
        # a commented header names the first columns (a lab's may stop short, or end with
        # a date); it labels them, and lets them be picked by name
        named = tuple(cell.strip() for cell in _split(comment, delimiter))
        if 2 <= len(named) <= width:
            header = named + ("",) * (width - len(named))
    positions = {ours: _resolve(path, ours, theirs, header, width)
                 for ours, theirs in names.items()}
    chosen = {}
    for ours, position in positions.items():
        chosen.setdefault(position, ours)
        if chosen[position] != ours:
            raise DataError(f"{path}: signals {chosen[position]!r} and {ours!r} both read "
                            f"column {position + 1}", argument="columns")
    out = {ours: np.empty(len(rows)) for ours in names}
    for k, (line, row) in enumerate(rows):
        if len(row) != width:
            counts = f"the row has {len(row)} cells, the {'header' if header else 'first'} " \
                     f"row {width}"
            for ours, position in positions.items():
                if len(row) <= position or not row[position].strip():
                    raise DataError(f"{path}: row {k + 1} (line {line}), "
                                    f"{_label(position, header, ours)}: no value ({counts})",
                                    argument="path")
            hint = ""
            if delimiter == "comma" and len(row) > width and _split_decimal(row):
                hint = "; a decimal comma? write 0.5 or quote the cell"
            raise DataError(f"{path}: row {k + 1} (line {line}): {counts}{hint}",
                            argument="path")
        for ours, position in positions.items():
            at = f"{path}: row {k + 1} (line {line}), {_label(position, header, ours)}"
            cell = row[position]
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
    sources = {ours: header[position] if header and header[position] else str(position + 1)
               for ours, position in positions.items()}
    labels = {ours: _label(position, header, ours) for ours, position in positions.items()}
    return Table(out, delimiter, sources, labels, header)


def _lines(path: Path) -> list[tuple[int, str]]:
    """The file's non-blank lines with their 1-based numbers."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as stream:
            text = stream.read()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found", argument="path") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a folder, not a file", argument="path") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a UTF-8 text file", argument="path") from None
    except OSError as err:
        raise DataError(f"{path}: cannot read the file ({err.strerror})", argument="path") from None
    if "\x00" in text:
        raise DataError(f"{path}: not a text file (it holds NUL bytes)", argument="path")
    return [(number, line) for number, line in enumerate(text.splitlines(), start=1)
            if line.strip()]


def _detect(line: str) -> str:
    if "\t" in line:
        return "tab"
    if "," in line:
        return "comma"
    if ";" in line:
        return "semicolon"
    return "whitespace"


def _split(text: str, delimiter: str) -> list[str]:
    separator = DELIMITERS[delimiter]
    if separator is None:
        return text.split()
    try:
        return next(csv.reader(io.StringIO(text), delimiter=separator), [])
    except csv.Error:
        return text.split(separator)


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _label(position: int, header: tuple[str, ...], ours: str) -> str:
    """How messages name the column: ``column 'theta'``, ``column 'hub' (theta)`` or
    ``column 2 (theta)``."""
    if header and position < len(header) and header[position]:
        name = header[position]
        return f"column {name!r}" if name == ours else f"column {name!r} ({ours})"
    return f"column {position + 1} ({ours})"


def _resolve(path: Path, ours: str, theirs: str, header: tuple[str, ...], width: int) -> int:
    """The 0-based position of the file's column ``theirs`` (a name or 1-based digits)."""
    position = column_position(theirs)
    if position is not None:
        if not 0 <= position < width:
            raise DataError(f"{path}: column {theirs} ({ours}) does not exist: the rows have "
                            f"{width} columns (1 … {width})", argument="columns")
        return position
    if not header:
        raise DataError(f"{path}: no header row names the columns (the first line is data); "
                        f"name {ours!r} by its 1-based position, e.g. --columns "
                        "t=1,u=2,theta=3,alpha=4", argument="columns")
    if header.count(theirs) != 1:
        problem = "appears more than once" if theirs in header else "is missing"
        label = theirs if theirs == ours else f"{theirs} ({ours})"
        raise DataError(f"{path}: column {label!r} {problem} in the header row "
                        f"(columns: {', '.join(repr(c) for c in header)}) (or name it by its "
                        "position, e.g. theta=2)", argument="path")
    return header.index(theirs)


_DECIMAL_COMMA = re.compile(r"\s*[+-]?(\d+,\d*|,\d+)([eE][+-]?\d+)?\s*")
"""A number written with a decimal comma, e.g. ``0,5`` or ``-1,25e-3``."""

_INTEGER = re.compile(r"\s*[+-]?\d+\s*")
_DIGITS = re.compile(r"\d+([eE][+-]?\d+)?\s*")


def _split_decimal(row: list[str]) -> bool:
    """Whether two neighbouring cells look like one number split at a decimal comma
    (``0,5`` written unquoted: an integer cell followed by a cell of digits)."""
    return any(_INTEGER.fullmatch(a) and _DIGITS.fullmatch(b)
               for a, b in zip(row, row[1:], strict=False))
