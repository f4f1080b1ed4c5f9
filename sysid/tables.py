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
import stat
import warnings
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


CHUNK_CHARS = 1 << 20
"""Characters :func:`read_table` reads at a time (1 Mi: some 10 MB in memory while a piece
is parsed)."""

MAX_LINE_CHARS = 1 << 24
"""Longest line :func:`read_table` accepts (16 Mi characters; a log's lines are short)."""


class RowLimitError(DataError):
    """The file holds more data rows than the reader was allowed (``limit``); raised while
    reading, before the rest of the file is read."""

    def __init__(self, message: str, *, limit: int):
        super().__init__(message, argument="path")
        self.limit = limit


def read_table(path: str | os.PathLike, names: Mapping[str, str], *,
               delimiter: str | None = None, max_rows: float | None = None) -> Table:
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

    The file is streamed in pieces of :data:`CHUNK_CHARS` characters: only the chosen
    columns are kept, in float64 arrays grown in place by a quarter at a time, so memory is
    the arrays (8 bytes per value, up to a quarter more while growing) and a few MB.
    More than ``max_rows`` data rows raise :class:`RowLimitError` as soon as they are read
    (or, for a file whose size says it holds more than four times as many, after its first
    piece).
    """
    path = Path(path)
    if delimiter is not None and delimiter not in DELIMITERS:
        raise DataError(f"{path}: delimiter must be one of {', '.join(DELIMITERS)}, got "
                        f"{delimiter!r}", argument="delimiter")
    limit = math.inf if max_rows is None else max_rows
    with _Chunks(path) as chunks:
        pieces = iter(chunks)
        comment, first, rest = None, None, ""
        for start, text in pieces:
            lines = text.splitlines(keepends=True)
            for index, line in enumerate(lines):
                if not line.strip():
                    continue
                if line.lstrip().startswith(COMMENT_PREFIXES):
                    comment = line.splitlines()[0].lstrip()[1:]
                    continue
                first, rest = (start + index, line.splitlines()[0]), "".join(lines[index + 1:])
                break
            if first is not None:
                break
        wanted = ", ".join(names.values())
        if first is None:
            raise DataError(f"{path}: the file is empty (expected a header row naming the "
                            f"columns {wanted}, then one row per sample)", argument="path")
        if delimiter is None:
            delimiter = _detect(first[1])
        cells = _split(first[1], delimiter)
        header: tuple[str, ...] = ()
        rows = [(first[0], cells)]
        if not all(_is_number(cell) for cell in cells):
            header = tuple(cell.strip() for cell in cells)
            rows = []
        width = len(header) if header else len(cells)
        if not header and comment is not None:
            # a commented header names the first columns (a lab's may stop short, or end
            # with a date); it labels them, and lets them be picked by name
            named = tuple(cell.strip() for cell in _split(comment, delimiter))
            if 2 <= len(named) <= width:
                header = named + ("",) * (width - len(named))
        positions = {ours: _resolve(path, ours, theirs, header, width)
                     for ours, theirs in names.items()}
        chosen: dict[int, str] = {}
        for ours, position in positions.items():
            chosen.setdefault(position, ours)
            if chosen[position] != ours:
                raise DataError(f"{path}: signals {chosen[position]!r} and {ours!r} both read "
                                f"column {position + 1}", argument="columns")
        reader = _Rows(path, delimiter, header, width, positions, limit)
        reader.check_estimate(chunks.estimate_rows())
        reader.store(rows)
        reader.add_text(first[0] + 1, rest)
        for start, text in pieces:
            reader.add_text(start, text)
    out = reader.finish()
    sources = {ours: header[position] if header and header[position] else str(position + 1)
               for ours, position in positions.items()}
    labels = {ours: _label(position, header, ours) for ours, position in positions.items()}
    return Table(out, delimiter, sources, labels, header)


class _Rows:
    """The chosen columns of the data rows read so far, in arrays grown as needed."""

    def __init__(self, path: Path, delimiter: str, header: tuple[str, ...], width: int,
                 positions: dict[str, int], limit: float):
        self.path, self.delimiter, self.header = path, delimiter, header
        self.width, self.positions, self.limit = width, positions, limit
        self.count = 0
        self.columns = [np.empty(0) for _ in positions]
        self.order = np.array(list(positions.values()), dtype=int)

    def check_estimate(self, rows: float) -> None:
        """Refuse a file whose estimated ``rows`` are more than four times the limit (before
        reading on; the first piece's lines may be shorter than the rest, e.g. zeros before
        the motion starts, by 3x in the shipped PRBS log repeated)."""
        if rows > 4 * self.limit:
            self._refuse(f"about {rows:.3g} data rows (estimated from its size)")

    def reserve(self, rows: float) -> None:
        """Room for ``rows`` rows in all."""
        rows = int(min(rows, self.limit + 1))
        for column in self.columns:
            if rows > column.shape[0]:
                # ndarray.resize grows in place (realloc), with no second copy in memory
                column.resize(rows, refcheck=False)

    def finish(self) -> dict[str, np.ndarray]:
        """Our name → its float array, one value per data row."""
        for column in self.columns:
            column.resize(self.count, refcheck=False)
        return dict(zip(self.positions, self.columns, strict=True))

    def _refuse(self, count: str) -> None:
        raise RowLimitError(f"{self.path}: holds {count}, past the limit of {self.limit:.6g} "
                            "samples", limit=int(self.limit))

    def _grow(self, rows: int) -> None:
        if self.count + rows > self.limit:
            self._refuse(f"more than {self.limit:.6g} data rows")
        room = self.columns[0].shape[0]
        if self.count + rows > room:
            self.reserve(max(self.count + rows, 1.25 * room + 1024))

    def add_text(self, start: int, text: str) -> None:
        """The data rows of ``text``, whose first line is line ``start`` of the file: parsed
        by numpy's reader when every line is a plain row of finite numbers, else (comment
        lines, quotes, a bad cell) row by row, which names the first bad row."""
        block = _plain_block(text, self.delimiter) if not _exotic(text) else None
        if (block is not None and block.shape[1] == self.width
                and np.isfinite(block[:, self.order]).all()):
            rows = block.shape[0]
            self._grow(rows)
            for column, position in zip(self.columns, self.order, strict=True):
                column[self.count:self.count + rows] = block[:, position]
            self.count += rows
            return
        self.store([(number, _split(line, self.delimiter)) for number, line
                    in _numbered(start, text)
                    if not line.lstrip().startswith(COMMENT_PREFIXES)])

    def store(self, rows: list[tuple[int, list[str]]]) -> None:
        """Check and keep ``rows`` (line number, cells), the next data rows."""
        path, header, width = self.path, self.header, self.width
        self._grow(len(rows))
        for line, row in rows:
            k = self.count
            if len(row) != width:
                counts = f"the row has {len(row)} cells, the {'header' if header else 'first'} " \
                         f"row {width}"
                for ours, position in self.positions.items():
                    if len(row) <= position or not row[position].strip():
                        raise DataError(f"{path}: row {k + 1} (line {line}), "
                                        f"{_label(position, header, ours)}: no value ({counts})",
                                        argument="path")
                hint = ""
                if self.delimiter == "comma" and len(row) > width and _split_decimal(row):
                    hint = "; a decimal comma? write 0.5 or quote the cell"
                raise DataError(f"{path}: row {k + 1} (line {line}): {counts}{hint}",
                                argument="path")
            for i, (ours, position) in enumerate(self.positions.items()):
                at = f"{path}: row {k + 1} (line {line}), {_label(position, header, ours)}"
                cell = row[position]
                if not cell.strip():
                    raise DataError(f"{at}: no value", argument="path")
                try:
                    value = float(cell)
                except ValueError:
                    if _DECIMAL_COMMA.fullmatch(cell):
                        raise DataError(f"{at}: {cell!r} uses a decimal comma; write "
                                        f"{cell.strip().replace(',', '.')} (a point is the "
                                        "decimal separator)", argument="path") from None
                    raise DataError(f"{at}: {cell!r} is not a number",
                                    argument="path") from None
                if not math.isfinite(value):
                    raise DataError(f"{at}: {cell!r} is not finite", argument="path")
                self.columns[i][k] = value
            self.count += 1


_EXOTIC = "\r\v\f\x1c\x1d\x1e\x85\u2028\u2029\""
"""Characters that end a line for ``str.splitlines`` but not for numpy's reader, and the
quote: text holding one is read row by row."""


def _exotic(text: str) -> bool:
    return any(character in text for character in _EXOTIC)


def _plain_block(text: str, delimiter: str) -> np.ndarray | None:
    """``text`` as a (rows, cells) float array by numpy's reader (every cell, so that a row
    of another width fails), or None where that reader refuses it; it accepts a subset of
    what ``float`` does (no underscores, no quotes, no comments), and skips blank lines."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" on an empty piece
            return np.loadtxt(io.StringIO(text), dtype=float, delimiter=DELIMITERS[delimiter],
                              comments=None, ndmin=2, encoding=None)
    except ValueError:
        return None


class _Chunks:
    """The file's text in pieces that end at a line break: ``(number of the piece's first
    line, text)``; every read problem (missing, a folder, not UTF-8, NUL bytes, a line past
    :data:`MAX_LINE_CHARS`) raises one :class:`DataError`."""

    def __init__(self, path: Path):
        self.path = path
        self.line = 1
        self.size: int | None = None
        self.first: tuple[int, int] | None = None  # the first piece's (characters, lines)
        try:
            # universal newlines: \r\n and \r end one line, as for str.splitlines
            self.stream = open(path, encoding="utf-8-sig", newline=None)
            status = os.fstat(self.stream.fileno())
        except OSError as err:
            raise self._error(err) from None
        if stat.S_ISREG(status.st_mode):
            self.size = status.st_size

    def _error(self, err: Exception) -> DataError:
        path = self.path
        if isinstance(err, FileNotFoundError):
            return DataError(f"{path}: file not found", argument="path")
        if isinstance(err, IsADirectoryError):
            return DataError(f"{path}: is a folder, not a file", argument="path")
        if isinstance(err, UnicodeDecodeError):
            return DataError(f"{path}: not a UTF-8 text file", argument="path")
        return DataError(f"{path}: cannot read the file ({err.strerror})", argument="path")

    def __enter__(self) -> _Chunks:
        return self

    def __exit__(self, *exc) -> None:
        self.stream.close()

    def __iter__(self):
        rest = ""
        while True:
            try:
                block = self.stream.read(CHUNK_CHARS)
            except (OSError, UnicodeDecodeError) as err:
                raise self._error(err) from None
            if "\x00" in block:
                raise DataError(f"{self.path}: not a text file (it holds NUL bytes)",
                                argument="path")
            if not block:
                break
            text = rest + block
            cut = text.rfind("\n") + 1
            if cut == 0:
                if len(text) > MAX_LINE_CHARS:
                    raise DataError(f"{self.path}: line {self.line} is longer than "
                                    f"{MAX_LINE_CHARS} characters (not a log)", argument="path")
                rest = text
                continue
            piece, rest = text[:cut], text[cut:]
            yield from self._piece(piece)
        if rest:
            yield from self._piece(rest)

    def _piece(self, piece: str):
        start = self.line
        lines = len(piece.splitlines()) if _exotic(piece) else piece.count("\n") + (
            not piece.endswith("\n"))
        if self.first is None:
            self.first = (len(piece), lines)
        self.line += lines
        yield start, piece

    def estimate_rows(self) -> float:
        """The file's number of lines, estimated from its size and its first piece."""
        if self.size is None or self.first is None or not self.first[0]:
            return 1024
        characters, lines = self.first
        if characters >= self.size:  # the first piece is the whole file
            return lines
        return lines * self.size / characters


def _numbered(start: int, text: str) -> list[tuple[int, str]]:
    """The non-blank lines of ``text`` with their 1-based numbers, the first being ``start``."""
    return [(number, line) for number, line in enumerate(text.splitlines(), start=start)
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
