"""The ``sysid`` command line: one module per command, shared parsing in ``_common``.

``sysid simulate --params quanser2010 --input step:1 --duration 4 --dt 0.002 --out sim.csv``
simulates a voltage record and writes a CSV with the header
``t,u,theta,alpha,theta_dot,alpha_dot,tip`` (SI units; row k is t_k = k·dt, the voltage held
on [t_k, t_{k+1}) and the state at t_k, MODEL.md §1).

The promises every command keeps:

- Every check runs before any work; bad input is one line on stderr and exit status 2, and
  nothing is created or changed.
- A command writes only its own files, recorded in a ``.sysid-manifest.json``; ``--force``
  replaces only what sysid wrote and is unchanged since (:mod:`sysid.outputs`). A second run
  into the same output while one is writing it fails at once.
- Requested work is bounded before allocation (``--max-samples``, :mod:`sysid.limits`).
- Ctrl-C (SIGINT) and SIGTERM end the command with one line, exit status 130 or 143, and
  leave the previous output intact.
- Status 1: the run failed (a simulation or a fit); status 3: ``fit`` finished but its result
  is suspect (the reasons are printed and in result.json).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

import jax
import numpy as np

import sysid

from . import analyze, bound, certify, compare, demo, fit, params, select, shape, simulate, tune
from ._cache import enable_compilation_cache
from ._common import (
    CommandError,
    Parser,
    Terminated,
    UsageError,
    join_negative_values,
    new_run,
    report,
)
from .simulate import csv_columns as csv_columns

_COMMANDS = (simulate, fit, select, compare, params, analyze, shape, demo, tune, bound,
             certify)

INTERRUPTED = {signal.SIGINT: 130, signal.SIGTERM: 143}
"""Exit status after each signal (128 + its number, as shells report it)."""


def build_parser() -> Parser:
    parser = Parser(
        prog="sysid",
        description="Simulation and identification of the Quanser SRV02 + ROTFLEX flexible joint.",
    )
    parser.add_argument("--version", action="version", version=f"sysid {sysid.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in _COMMANDS:
        command.register(commands)
    cache_help = ("do not use the persistent compilation cache (also SYSID_NO_CACHE=1); "
                  "the cache makes a repeated command skip compiling")
    parser.add_argument("--no-cache", action="store_true", help=cache_help)
    for command in commands.choices.values():  # also accepted after the command's name
        command.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS,
                             help=cache_help)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``sysid`` command with ``argv`` (default ``sys.argv[1:]``); returns the status.

    Called without ``argv`` (the console script), the process exits as soon as the command
    is done (after its last line, or after an interrupted command's one line), skipping an
    interpreter shutdown that may race JAX's threads and costs about 0.2 s.
    """
    jax.config.update("jax_enable_x64", True)
    parser = build_parser()
    argv_given = argv is not None
    argv = join_negative_values(sys.argv[1:] if argv is None else list(argv))
    try:
        args, unknown = parser.parse_known_args(argv)
        if unknown:
            raise UsageError(getattr(args, "prog", parser.prog),
                             f"unrecognized arguments: {' '.join(unknown)}")
    except UsageError as err:
        report(err.prog, str(err))
        return 2
    except SystemExit as done:  # --help and --version print and exit
        return done.code if isinstance(done.code, int) else 0
    enable_compilation_cache(disabled=args.no_cache)
    status = _run(args)
    if not argv_given:  # every output is committed by now; skip JAX's interpreter teardown
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def _run(args) -> int:
    run = new_run()
    previous = {}
    try:
        for signum in INTERRUPTED:
            previous[signum] = signal.signal(signum, run.on_signal)
    except ValueError:  # not the main thread: leave the signals alone
        previous = {}
    previous_hook = sys.unraisablehook
    sys.unraisablehook = run.unraisable
    try:
        with np.errstate(all="ignore"):  # non-finite results are checked and reported
            status = args.handler(args)
        run.check_signals()
        return status
    except CommandError as err:
        report(args.prog, str(err))
        return err.status
    except sysid.SysidError as err:
        report(args.prog, str(err))
        return 2 if isinstance(err, ValueError) else 1
    except (KeyboardInterrupt, Terminated):
        signum = run.signalled if run.signalled is not None else signal.SIGINT
        report(args.prog, run.interrupted_message())
        return INTERRUPTED[signum]
    finally:
        sys.unraisablehook = previous_hook
        run.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
