"""The ``sysid`` command line.

``sysid simulate --params quanser2010 --input step:1 --duration 4 --dt 0.002 --out sim.csv``
simulates a voltage record and writes a CSV with the header
``t,u,theta,alpha,theta_dot,alpha_dot,tip`` (SI units; row k is t_k = k·dt, the voltage held
on [t_k, t_{k+1}) and the state at t_k, MODEL.md §1). Every check runs before the simulation
and nothing is written unless all of it succeeds. Bad input is reported as one line on stderr
with exit status 2; a failed simulation with status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
from pathlib import Path

import jax
import numpy as np

import sysid

from . import data, signals
from .params import ParamsError, validate
from .simulate import METHODS, Trajectory

CSV_COLUMNS: tuple[str, ...] = ("t", "u", "theta", "alpha", "theta_dot", "alpha_dot", "tip")
"""Columns of the ``simulate`` output file, in order."""


class CommandError(Exception):
    """Bad input (status 2) or a failed run (status 1), reported as one line."""

    def __init__(self, message: str, *, status: int = 2):
        super().__init__(message)
        self.status = status


class _UsageError(Exception):
    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (no usage dump), reported by :func:`main`."""

    def error(self, message: str):
        raise _UsageError(self.prog, message)


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="sysid",
        description="Simulation and identification of the Quanser SRV02 + ROTFLEX flexible joint.",
    )
    parser.add_argument("--version", action="version", version=f"sysid {sysid.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = commands.add_parser(
        "simulate", help="simulate a voltage record and write the states as CSV",
        description="Simulate a voltage record and write t,u,theta,alpha,theta_dot,alpha_dot,tip "
        "(SI units) as CSV. Row k holds t_k = k*dt, the voltage held on [t_k, t_k+1) and the "
        "state at t_k.",
    )
    sim.set_defaults(handler=_simulate, prog=sim.prog)
    _add_model_arguments(sim)
    sim.add_argument("--method", choices=METHODS, default="zoh",
                     help="zoh: exact ZOH of the linear model; ode: nonlinear model (diffrax)")
    sim.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV file")
    sim.add_argument("--plot", metavar="FILE.png", help="also write a PNG figure")
    sim.add_argument("--force", action="store_true", help="overwrite existing output files")

    syn = commands.add_parser(
        "synth", help="simulate a log as a DAQ would record it (noise, quantisation, limits)",
        description="Simulate a logged experiment: the commanded voltage is saturated to "
        "+-SATURATE V (what the plant gets and what is logged as u), the plant sees it DELAY "
        "samples late, and the angles get N(0, NOISE^2) rad sensor noise, then are rounded to "
        "whole encoder counts. Writes t,u,theta,alpha (SI) as CSV and a JSON sidecar "
        "FILE.csv.json with the true parameters and these settings.",
    )
    syn.set_defaults(handler=_synth, prog=syn.prog)
    _add_model_arguments(syn)
    syn.add_argument("--method", choices=METHODS, default="ode",
                     help="ode (default): the nonlinear model (diffrax), as a real rig behaves; "
                     "zoh: exact ZOH of the linear model")
    syn.add_argument("--noise", type=float, default=0.0, metavar="RAD",
                     help="standard deviation of the sensor noise on theta and alpha (default 0)")
    syn.add_argument("--quantize", type=int, metavar="COUNTS_PER_REV",
                     help="round theta and alpha to whole encoder counts, e.g. 4096")
    syn.add_argument("--saturate", type=float, metavar="VOLTS",
                     help="clip the commanded voltage to +-VOLTS (DAC or amplifier limit)")
    syn.add_argument("--delay", type=int, default=0, metavar="SAMPLES",
                     help="input delay in samples: the plant sees u_(k-DELAY), zero before")
    syn.add_argument("--seed", type=int, default=0, metavar="N",
                     help="seed of the noise generator (numpy default_rng, default 0)")
    syn.add_argument("--out", required=True, metavar="FILE.csv",
                     help="output CSV file (the sidecar is FILE.csv.json)")
    syn.add_argument("--force", action="store_true", help="overwrite existing output files")
    return parser


def _add_model_arguments(command: argparse.ArgumentParser) -> None:
    """The options ``simulate`` and ``synth`` share: parameters, input, record, x0."""
    command.add_argument("--params", required=True, metavar="SET|PATH.json",
                         help="a named parameter set (quanser2010, thesis_vertical) or a JSON file")
    command.add_argument("--set", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                         help="override parameters (SI), e.g. --set Ks=1.1 --set Jl=2e-3,Bl=1e-4")
    command.add_argument("--input", required=True, metavar="SPEC",
                         help="step:A | square:A:FREQ_HZ | chirp:A:F0_HZ:F1_HZ | prbs:A[:SEED] | "
                         "multisine:A:F0_HZ:F1_HZ[:SEED] | file:PATH.csv (column u, one row per "
                         "sample); A in V")
    command.add_argument("--duration", required=True, type=float, metavar="S",
                         help="record length in s: N = round(duration/dt) samples")
    command.add_argument("--dt", required=True, type=float, metavar="S", help="sample time in s")
    command.add_argument("--x0", metavar="TH,AL,THD,ALD",
                         help="initial state in rad and rad/s (default 0)")


def main(argv: list[str] | None = None) -> int:
    """Run the ``sysid`` command with ``argv`` (default ``sys.argv[1:]``); returns the status."""
    jax.config.update("jax_enable_x64", True)
    parser = _build_parser()
    argv = _join_negative_values(sys.argv[1:] if argv is None else list(argv))
    try:
        args, unknown = parser.parse_known_args(argv)
        if unknown:
            raise _UsageError(getattr(args, "prog", parser.prog),
                              f"unrecognized arguments: {' '.join(unknown)}")
    except _UsageError as err:
        _report(err.prog, str(err))
        return 2
    except SystemExit as done:  # --help and --version print and exit
        return done.code if isinstance(done.code, int) else 0
    try:
        return args.handler(args)
    except CommandError as err:
        _report(args.prog, str(err))
        return err.status


_NUMERIC_OPTIONS = ("--x0", "--noise", "--saturate", "--delay", "--seed", "--duration", "--dt")


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--x0 -0.1,0,0,0`` → ``--x0=-0.1,0,0,0``: argparse would read the value as an option
    (it only knows plain negatives like ``-1`` and ``-0.5``, not ``-1e-3``), and a one-line
    range error is clearer than "expected one argument"."""
    joined: list[str] = []
    tokens = iter(argv)
    for token in tokens:
        if token in _NUMERIC_OPTIONS:
            value = next(tokens, None)
            if value is not None and value.startswith("-") and value[1:2] in "0123456789.":
                joined.append(f"{token}={value}")
                continue
            joined.append(token)
            if value is not None:
                joined.append(value)
            continue
        joined.append(token)
    return joined


def _report(prog: str, message: str) -> None:
    print(f"{prog}: error: {message}".replace("\n", " "), file=sys.stderr)


# --- simulate --------------------------------------------------------------------------------


def _simulate(args: argparse.Namespace) -> int:
    n, dt = _record_length(args.duration, args.dt)
    x0 = _initial_state(args.x0)
    params, label = _parameters(args.params, args.set)
    out = _output_path(args.out, "--out", force=args.force)
    plot = _output_path(args.plot, "--plot", force=args.force) if args.plot else None
    if plot is not None and os.path.realpath(plot) == os.path.realpath(out):
        raise CommandError(f"--plot {args.plot}: is the same file as --out")
    u = _voltage(args.input, n, dt)

    x = _run(params, u, dt=dt, x0=x0, method=args.method)
    t = dt * np.arange(n)
    table = np.column_stack([t, u, x, x[:, 0] + x[:, 1]])
    title = f"{label}: {args.input}, {args.method}, dt = {dt * 1e3:g} ms"
    _write_outputs(table, out, plot, title=title)

    written = f"wrote {n} rows to {args.out}"
    if plot is not None:
        written += f" and a plot to {args.plot}"
    print(f"{written} ({label}, {args.method}, {n * dt:g} s at {dt * 1e3:g} ms)")
    return 0


# --- synth -----------------------------------------------------------------------------------


def _synth(args: argparse.Namespace) -> int:
    n, dt = _record_length(args.duration, args.dt)
    _check_sensor_options(args, n)
    x0 = _initial_state(args.x0)
    params, label = _parameters(args.params, args.set)
    out = _output_path(args.out, "--out", force=args.force)
    sidecar = data.sidecar_path(out)
    _output_path(str(sidecar), "--out (sidecar)", force=args.force)
    commanded = _voltage(args.input, n, dt)

    log = synthesize(params, commanded, dt=dt, x0=x0, method=args.method, noise=args.noise,
                     quantize=args.quantize, saturate=args.saturate, delay=args.delay,
                     seed=args.seed)
    log = dataclasses.replace(log, metadata={"sidecar": {
        "params": params.to_dict(), "source": "sysid synth", "sysid_version": sysid.__version__,
        "params_label": label, "input": args.input, "duration": args.duration, "dt": dt,
        "method": args.method, "x0": [0.0] * 4 if x0 is None else x0.tolist(),
        "noise": args.noise, "quantize": args.quantize, "saturate": args.saturate,
        "delay": args.delay, "seed": args.seed,
    }})
    try:
        data.save_experiment(log, out, overwrite=args.force)
    except FileExistsError as err:  # appeared since the checks above
        raise CommandError(f"--out {args.out}: {err}") from None
    except OSError as err:
        raise CommandError(f"cannot write {args.out} ({err.strerror})", status=1) from None
    print(f"wrote {n} rows to {args.out} and its sidecar {sidecar.name} "
          f"({label}, {args.method}, {n * dt:g} s at {dt * 1e3:g} ms)")
    return 0


def _check_sensor_options(args: argparse.Namespace, n: int) -> None:
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise CommandError(f"--noise must be a finite number of rad >= 0, got {args.noise:g}")
    if args.quantize is not None and args.quantize < 1:
        raise CommandError(f"--quantize must be a whole number of counts per revolution >= 1, "
                           f"got {args.quantize}")
    if args.saturate is not None and not (math.isfinite(args.saturate) and args.saturate > 0):
        raise CommandError(f"--saturate must be a positive, finite number of volts, "
                           f"got {args.saturate:g}")
    if not 0 <= args.delay < n:
        raise CommandError(f"--delay must be a whole number of samples >= 0 and shorter than "
                           f"the record (N = {n}), got {args.delay}")
    if args.seed < 0:
        raise CommandError(f"--seed must be an integer >= 0, got {args.seed}")


def synthesize(params: sysid.Params, commanded: np.ndarray, *, dt: float,
               x0: np.ndarray | None = None, method: str = "ode", noise: float = 0.0,
               quantize: int | None = None, saturate: float | None = None, delay: int = 0,
               seed: int = 0) -> data.Experiment:
    """The log a DAQ would record when ``commanded`` (N,) [V] drives the plant.

    The voltage is clipped to ±``saturate`` V (the clipped voltage is logged as ``u``); the
    plant sees it ``delay`` samples late (zeros first); N(0, ``noise``²) rad noise from
    ``numpy.random.default_rng(seed)`` is added to θ and α (θ's N draws, then α's), which are
    then rounded to the nearest of ``quantize`` counts per revolution. Status-1
    :class:`CommandError` if the simulation fails.
    """
    u = np.asarray(commanded, dtype=float)
    if saturate is not None:
        u = np.clip(u, -saturate, saturate)
    seen = np.concatenate([np.zeros(delay), u[:u.shape[0] - delay]]) if delay else u
    x = _run(params, seen, dt=dt, x0=x0, method=method)
    angles = x[:, :2].T.copy()  # (2, N): theta, alpha
    if noise > 0:
        angles += np.random.default_rng(seed).normal(0.0, noise, angles.shape)
    if quantize is not None:
        count = 2.0 * np.pi / quantize
        angles = np.round(angles / count) * count + 0.0  # + 0.0: no "-0.0" in the log
    t = dt * np.arange(u.shape[0])
    return data.Experiment(t=t, u=u, theta=angles[0], alpha=angles[1], dt=dt)


def _record_length(duration: float, dt: float) -> tuple[int, float]:
    if not (math.isfinite(dt) and dt > 0):
        raise CommandError(f"--dt must be a positive, finite number of seconds, got {dt:g}")
    if not (math.isfinite(duration) and duration > 0):
        raise CommandError(f"--duration must be a positive, finite number of seconds, "
                           f"got {duration:g}")
    n = round(duration / dt)
    if n < 2:
        raise CommandError(f"--duration {duration:g} s at --dt {dt:g} s gives N = {n} samples; "
                           "at least 2 are needed")
    return n, dt


def _initial_state(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    fields = text.split(",")
    if len(fields) != 4:
        raise CommandError(f"--x0 {text!r}: needs 4 comma-separated numbers TH,AL,THD,ALD "
                           f"(rad, rad, rad/s, rad/s), got {len(fields)}")
    values = []
    for name, field in zip(sysid.STATE_NAMES, fields, strict=True):
        try:
            value = float(field)
        except ValueError:
            raise CommandError(f"--x0 {text!r}: {name} {field!r} is not a number") from None
        if not math.isfinite(value):
            raise CommandError(f"--x0 {text!r}: {name} {field!r} is not finite")
        values.append(value)
    return np.array(values)


def _parameters(source: str, overrides: list[str]) -> tuple[sysid.Params, str]:
    """The ``--params`` set with the ``--set`` overrides, and a label naming both."""
    try:
        base = sysid.load_params(source)
    except ParamsError as err:
        raise CommandError(f"--params: {err}") from None
    changes: dict[str, float] = {}
    given: dict[str, str] = {}
    for item in overrides:
        for assignment in item.split(","):
            name, sep, text = (part.strip() for part in assignment.partition("="))
            if not sep or not name:
                raise CommandError(f"--set {item!r}: expected NAME=VALUE, got {assignment!r}")
            try:
                changes[name] = float(text)
                given[name] = text
            except ValueError:
                raise CommandError(f"--set {name}: value {text!r} is not a number") from None
    if not changes:
        return base, source
    try:
        merged = validate({**base.to_dict(), **changes}, source="--set")
    except ParamsError as err:
        raise CommandError(str(err)) from None
    params = base.replace(**{name: merged[name] for name in changes})
    label = f"{source} with " + ", ".join(f"{k}={v}" for k, v in given.items())
    return params, label


def _output_path(text: str, flag: str, *, force: bool) -> Path:
    path = Path(text)
    folder = path.parent
    if not folder.is_dir():
        raise CommandError(f"{flag} {text}: folder {str(folder)!r} does not exist")
    if path.is_dir():
        raise CommandError(f"{flag} {text}: is a folder, not a file")
    if (path.exists() or path.is_symlink()) and not force:
        raise CommandError(f"{flag} {text}: file exists (pass --force to overwrite it)")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CommandError(f"{flag} {text}: folder {str(folder)!r} is not writable")
    return path


def _voltage(spec: str, n: int, dt: float) -> np.ndarray:
    if spec.startswith("file:"):
        return _read_voltage_csv(spec[len("file:"):], n)
    try:
        return signals.from_spec(spec, n, dt)
    except signals.SignalError as err:
        raise CommandError(f"--input: {err}") from None


def _read_voltage_csv(name: str, n: int) -> np.ndarray:
    """Column ``u`` of a CSV file with a header row; exactly ``n`` data rows, all finite."""
    where = f"--input file:{name}"
    if not name:
        raise CommandError(f"{where}: no file name after 'file:' (expected file:PATH.csv)")
    try:
        u = data.read_csv_columns(name, {"u": "u"})["u"]
    except data.DataError as err:
        raise CommandError(f"--input: {err}") from None
    if len(u) != n:
        raise CommandError(f"{where}: has {len(u)} data rows in column 'u', but "
                           f"round(duration/dt) = {n} are needed")
    return u


def _run(params: sysid.Params, u: np.ndarray, *, dt: float, x0: np.ndarray | None,
         method: str) -> np.ndarray:
    """States (N, 4) of the simulation; a solver failure becomes a CommandError (status 1)."""
    try:
        return np.asarray(sysid.simulate(params, u, dt=dt, x0=x0, method=method).x)
    except sysid.SimulationError as err:
        raise CommandError(f"simulation failed: {err}", status=1) from None


def _write_outputs(table: np.ndarray, out: Path, plot: Path | None, *, title: str) -> None:
    """Write the CSV (and the PNG) to temporary files beside them, then rename both."""
    temporaries: list[Path] = []
    target = out

    def temporary(path: Path) -> Path:
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        temporaries.append(tmp)
        return tmp

    try:
        csv_tmp = temporary(out)
        with open(csv_tmp, "w", newline="") as stream:
            stream.write(",".join(CSV_COLUMNS) + "\n")
            # repr of a float is the shortest text that reads back to the same float64
            stream.writelines(",".join(map(repr, row)) + "\n" for row in table.tolist())
        if plot is not None:
            from .plots import plot_trajectory  # matplotlib only when a plot is asked for

            target = plot
            png_tmp = temporary(plot)
            trajectory = Trajectory(t=table[:, 0], u=table[:, 1], x=table[:, 2:6])
            plot_trajectory(trajectory, png_tmp, title=title)
        target = out
        os.replace(csv_tmp, out)
        if plot is not None:
            target = plot
            os.replace(png_tmp, plot)
    except OSError as err:
        raise CommandError(f"cannot write {target} ({err.strerror})", status=1) from None
    finally:
        for tmp in temporaries:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


if __name__ == "__main__":
    raise SystemExit(main())
