"""The errors sysid raises, all under one base class :class:`SysidError`.

Catch ``SysidError`` to handle anything sysid reports; catch a subclass for one kind. The
argument-like errors are also ``ValueError`` (bad input) and the run-time failures are also
``RuntimeError``, so code written against the builtin types keeps working.
"""

from __future__ import annotations


class SysidError(Exception):
    """Base class of every error sysid raises on purpose."""


class ArgumentError(SysidError, ValueError):
    """An argument of a sysid function is invalid; ``argument`` names it (None if several)."""

    def __init__(self, message: str, *, argument: str | None = None):
        super().__init__(message)
        self.argument = argument


class ParamsError(ArgumentError):
    """A parameter set or file is invalid; the message names the key."""


class DataError(ArgumentError):
    """A log file is unreadable or invalid; the message names the file, column and row."""


class SignalError(ArgumentError):
    """A signal's options or spec string are invalid; the message says which and why."""


class WorkLimitError(ArgumentError):
    """The requested work (samples × batch × states, a grid, a horizon) is past its ceiling;
    ``requested`` and ``limit`` are the two counts."""

    def __init__(self, message: str, *, argument: str | None = None, requested: float = 0.0,
                 limit: float = 0.0):
        super().__init__(message, argument=argument)
        self.requested = requested
        self.limit = limit


class OutputError(SysidError):
    """An output path may not be written (not sysid's, in use by another run, unsafe)."""


class SimulationError(SysidError, RuntimeError):
    """A simulation failed: the adaptive solver gave up, or a state became non-finite."""


class FitError(SysidError, RuntimeError):
    """The fit could not start or diverged; the message says where."""


class ShapingError(SysidError, RuntimeError):
    """A shaper solve or design failed to converge; the message says what to change."""
