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

from . import control, data, signals
from ._files import write_folder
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

    fit = commands.add_parser(
        "fit", help="fit the physical parameters to logged records, with uncertainty",
        description="Fit the free parameters (default Ks,Jl,Km,Kt: identifiable with Jh, Beq, "
        "Kg, Rm and the efficiencies fixed, MODEL.md section 7) to one or more logs sharing "
        "them; each log's initial state is estimated. Writes DIR/result.json, DIR/params.json "
        "(usable by --params/--init) and DIR/fit.png.",
    )
    fit.set_defaults(handler=_fit, prog=fit.prog)
    fit.add_argument("data", nargs="+", metavar="DATA", help="log files (.csv, .npz, .mat)")
    fit.add_argument("--init", required=True, metavar="SET|PATH.json",
                     help="starting parameters: a named set or a JSON file")
    fit.add_argument("--set", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                     help="override starting parameters (SI)")
    fit.add_argument("--free", default=",".join(sysid.DEFAULT_FREE), metavar="NAMES",
                     help="comma-separated free parameters (default %(default)s)")
    fit.add_argument("--columns", metavar="t=NAME,u=NAME,theta=NAME,alpha=NAME",
                     help="column names in the logs when they differ from t,u,theta,alpha")
    fit.add_argument("--units", choices=data.ANGLE_UNITS, default="rad",
                     help="angle unit in the logs (default rad)")
    fit.add_argument("--method", choices=METHODS, default="zoh",
                     help="zoh (default): linear model; ode: nonlinear model (gravity, friction)")
    fit.add_argument("--bounds", metavar="NAME=LO:HI[,NAME=LO:HI]",
                     help="bounds on free parameters in SI (either side may be empty), "
                     "e.g. Ks=0.5:3,Jl=:0.01")
    fit.add_argument("--segment", type=float, metavar="SECONDS",
                     help="multiple shooting: cut each log into segments of about this "
                     "length, each from its own estimated state (for long or drifting logs)")
    fit.add_argument("--continuity", type=float, default=100.0, metavar="WEIGHT",
                     help="with --segment: weight of the jump between segments "
                     "(default %(default)g; 0 lets every segment restart freely)")
    fit.add_argument("--validate", nargs="+", default=[], metavar="DATA",
                     help="logs to report the fitted model's FIT %% on (not fitted; "
                     "each from its own estimated initial state)")
    fit.add_argument("--out", required=True, metavar="DIR", help="output folder")
    fit.add_argument("--force", action="store_true", help="replace an existing output folder")

    ana = commands.add_parser(
        "analyze", help="modal table, resonances and step metrics of a parameter set",
        description="Print the poles, natural frequencies and damping (MODEL.md section 3), "
        "the resonances, and the metrics of a voltage step from the hanging rest; optionally "
        "write them as JSON and draw Bode, pole-zero and step-response figures.",
    )
    ana.set_defaults(handler=_analyze, prog=ana.prog)
    _add_params_arguments(ana)
    ana.add_argument("--step", type=float, default=1.0, metavar="VOLTS",
                     help="step height in V (default %(default)g)")
    ana.add_argument("--duration", type=float, metavar="S",
                     help="step record length in s (default: 8 time constants of the slowest "
                     "non-zero pole, 1 to 20 s)")
    ana.add_argument("--dt", type=float, default=0.002, metavar="S",
                     help="sample time of the step simulation (default %(default)g s)")
    ana.add_argument("--method", choices=METHODS, default="zoh",
                     help="step on the linear model (zoh, default) or the nonlinear one (ode)")
    ana.add_argument("--band", type=float, default=0.02, metavar="FRACTION",
                     help="settling band as a fraction of the step (default %(default)g)")
    ana.add_argument("--no-gravity", action="store_true",
                     help="linearise assuming g = 0, as the thesis does (default: about the "
                     "hanging rest, with gravity)")
    ana.add_argument("--json", metavar="FILE.json", help="write the results as JSON")
    ana.add_argument("--plots", metavar="DIR",
                     help="write bode.png, pole_zero.png and step.png into DIR (created if "
                     "missing)")
    ana.add_argument("--force", action="store_true", help="overwrite existing output files")

    shp = commands.add_parser(
        "shape", help="design an input shaper for a mode or for a parameter set's arm mode",
        description="Design an input shaper: the closed forms (zv, zvd, zvdd), the exact "
        "damped EI and 2-hump EI (ei, ei2), the unity-magnitude UM-ZV (umzv, negative "
        "impulses), the gradient design with the least worst-case residual vibration over "
        "+-BAND of wn within --max-duration (robust), or the shortest shaper with V <= "
        "--vtol over +-BAND (si). With --params the mode is the least-damped oscillatory "
        "pole pair of the linear model about the hanging rest (the arm mode).",
    )
    shp.set_defaults(handler=_shape, prog=shp.prog)
    shp.add_argument("--wn", type=float, metavar="RAD_S", help="natural frequency in rad/s")
    shp.add_argument("--zeta", type=float, metavar="Z", help="damping ratio, 0 <= Z < 1")
    _add_params_arguments(shp, required=False)
    shp.add_argument("--kind", required=True,
                     choices=("zv", "zvd", "zvdd", "ei", "ei2", "umzv", "robust", "si"))
    shp.add_argument("--band", type=float, default=0.2, metavar="FRACTION",
                     help="plant frequencies within +-FRACTION of wn: the design band of "
                     "robust and si, and where vmax_band is measured (default %(default)g)")
    shp.add_argument("--max-duration", type=float, metavar="TD",
                     help="robust: longest shaper in damped periods Td (default 1); si: a "
                     "cap on the duration (default 6 Td)")
    shp.add_argument("--vtol", type=float, default=0.05, metavar="FRACTION",
                     help="vibration tolerance of ei, ei2, si and of the insensitivity "
                     "(default %(default)g)")
    shp.add_argument("--dt", type=float, metavar="S",
                     help="robust and si: put the impulse times on this sample grid")
    shp.add_argument("--json", metavar="FILE.json", help="write the shaper as JSON")
    shp.add_argument("--plot", metavar="FILE.png",
                     help="write the impulses and the vibration curve")
    shp.add_argument("--force", action="store_true", help="overwrite existing output files")

    dem = commands.add_parser(
        "demo", help="identify -> shape -> tune on a shipped log, with a report",
        description="On the shipped synthetic log data/quanser2010_prbs.csv: fit Ks, Jl, Km, "
        "Kt from a start 30-50 %% off (intervals, validation on a second log), design an "
        "open-loop shaper robust to +-20 %% in Ks and Jl and judge it by the motion of a "
        "bang-bang move, tune feedback gains with a co-designed reference shaper for the "
        "worst case over that grid, check the result on the nonlinear plant with the rig's "
        "filtered velocities, and write figures, report.md and result.json to --out.",
    )
    dem.set_defaults(handler=_demo, prog=dem.prog)
    dem.add_argument("--out", default="sysid-demo", metavar="DIR",
                     help="output folder (default %(default)s)")
    dem.add_argument("--force", action="store_true", help="replace an existing output folder")

    tun = commands.add_parser(
        "tune", help="tune full-state feedback gains (and a shaper) by gradient descent",
        description="Tune K of u = K (x_ref - x) for the fastest tip settling (2 %%) after a "
        "hub step, on the loop as the rig runs it (sampled, zero-order hold, clipped "
        "voltage), with max |alpha|, tip overshoot and a stability margin as constraints; "
        "with --robust, for every sample of a parameter grid at once. Prints the design "
        "against the LQR baseline (Q = diag(170, 50, 0.2, 2), R = 1).",
    )
    tun.set_defaults(handler=_tune, prog=tun.prog)
    _add_params_arguments(tun)
    tun.add_argument("--step-deg", type=float, default=20.0, metavar="DEG",
                     help="hub reference step in degrees (default %(default)g)")
    tun.add_argument("--dt", type=float, default=0.002, metavar="S",
                     help="controller sample time (default %(default)g s)")
    tun.add_argument("--vmax", type=float, default=10.0, metavar="VOLTS",
                     help="voltage limit (default %(default)g V)")
    tun.add_argument("--robust", metavar="NAME=FRACTION[,NAME=FRACTION]",
                     help="design for each parameter anywhere within +-FRACTION of its value "
                     "(the 3^n grid {1-f, 1, 1+f}), e.g. Ks=0.2,Jl=0.2")
    tun.add_argument("--shaper", choices=("none", "zv", "zvd", "ei", "robust"), default="none",
                     help="shape the reference: zv/zvd/ei on the LQR loop's oscillatory mode, "
                     "held while K is tuned; robust: a shaper co-designed with K (default "
                     "none)")
    tun.add_argument("--max-alpha-deg", type=float, default=3.0, metavar="DEG",
                     help="limit on max |alpha| (default %(default)g deg)")
    tun.add_argument("--max-overshoot-pct", type=float, default=2.0, metavar="PCT",
                     help="limit on the tip overshoot (default %(default)g %%)")
    tun.add_argument("--horizon", type=float, default=1.5, metavar="S",
                     help="simulated time after the step (default %(default)g s)")
    tun.add_argument("--velocity", choices=control.VELOCITIES, default="exact",
                     help="rates fed back: exact, or the rig's 50 Hz dirty derivative")
    tun.add_argument("--plant", choices=control.PLANTS, default="linear",
                     help="design on the linear plant (default) or the nonlinear one "
                     "(gravity, hub Coulomb friction Tc; slower)")
    tun.add_argument("--json", metavar="FILE.json", help="write the design as JSON")
    tun.add_argument("--plot", metavar="FILE.png", help="write the closed-loop responses")
    tun.add_argument("--force", action="store_true", help="overwrite existing output files")
    return parser


def _add_params_arguments(command: argparse.ArgumentParser, *, required: bool = True) -> None:
    """``--params`` and its ``--set`` overrides."""
    command.add_argument("--params", required=required, metavar="SET|PATH.json",
                         help="a named parameter set (quanser2010, thesis_vertical) or a JSON "
                         "file (e.g. a fit's params.json)")
    command.add_argument("--set", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                         help="override parameters (SI), e.g. --set Ks=1.1 --set Jl=2e-3,Bl=1e-4")


def _add_model_arguments(command: argparse.ArgumentParser) -> None:
    """The options ``simulate`` and ``synth`` share: parameters, input, record, x0."""
    _add_params_arguments(command)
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


_NUMERIC_OPTIONS = ("--x0", "--noise", "--saturate", "--delay", "--seed", "--duration", "--dt",
                    "--step", "--band", "--step-deg", "--vmax", "--max-alpha-deg",
                    "--max-overshoot-pct", "--horizon", "--wn", "--zeta", "--max-duration",
                    "--vtol")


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

    try:
        log = data.synthesize(params, commanded, dt=dt, x0=x0, method=args.method,
                              noise=args.noise, quantize=args.quantize,
                              saturate=args.saturate, delay=args.delay, seed=args.seed)
    except sysid.SimulationError as err:
        raise CommandError(f"simulation failed: {err}", status=1) from None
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


def _fit(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if not out.parent.is_dir():
        raise CommandError(f"--out {args.out}: folder {str(out.parent)!r} does not exist")
    if out.exists() and not args.force:
        raise CommandError(f"--out {args.out}: exists (pass --force to replace it)")
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {args.out}: is a file, not a folder")
    params, label = _parameters(args.init, args.set, flag="--init")
    free = tuple(name.strip() for name in args.free.split(",") if name.strip())
    unknown = [name for name in free if name not in sysid.PARAM_NAMES]
    if unknown or not free:
        raise CommandError(f"--free {args.free!r}: unknown parameter {unknown[0]!r}"
                           if unknown else "--free: name at least one parameter")
    try:
        columns = data.parse_columns(args.columns) if args.columns else None
        records = [data.load_experiment(p, columns=columns, units=args.units) for p in args.data]
        checks = [data.load_experiment(p, columns=columns, units=args.units)
                  for p in args.validate]
    except data.DataError as err:
        raise CommandError(str(err)) from None
    bounds = _bounds(args.bounds, free) if args.bounds else None
    if args.segment is not None and not (math.isfinite(args.segment) and args.segment > 0):
        raise CommandError(f"--segment must be a positive number of seconds, got {args.segment:g}")
    if not (math.isfinite(args.continuity) and args.continuity >= 0):
        raise CommandError(f"--continuity must be a finite weight >= 0, got {args.continuity:g}")
    samples = sum(len(r.t) for r in records)
    print(f"fitting {', '.join(free)} to {len(records)} record(s), {samples} samples "
          f"({args.method}) ...", flush=True)
    try:
        result = sysid.fit(records, params, free=free, bounds=bounds, method=args.method,
                           segment_duration=args.segment, continuity_weight=args.continuity,
                           progress=_show_progress)
        comparison = (sysid.compare(checks, result.params, method=args.method)
                      if checks else None)
    except ValueError as err:
        raise CommandError(str(err)) from None
    except sysid.FitError as err:
        raise CommandError(f"fit failed: {err}", status=1) from None
    validation = None
    if comparison is not None:
        validation = {c: float(np.mean([f[c] for f in comparison.fit_percent]))
                      for c in ("theta", "alpha")}
    truth = _sidecar_truth(records)
    print(_fit_table(result, truth))
    _print_fit_summary(result, validation)
    _write_fit(out, result, records, validation, args, title=label)
    print(f"wrote {out}/result.json, params.json and fit.png")
    return 0


def _show_progress(report: sysid.FitProgress) -> None:
    """One line on stderr per LM iteration and every 25 Adam steps."""
    if report.stage == "lm" or report.iteration % 25 == 0:
        stage = "Levenberg-Marquardt" if report.stage == "lm" else "Adam warm start"
        print(f"  {stage} {report.iteration:3d}: loss {report.loss:.6g}", file=sys.stderr,
              flush=True)


def _bounds(text: str, free: tuple[str, ...]) -> dict[str, tuple[float | None, float | None]]:
    bounds: dict[str, tuple[float | None, float | None]] = {}
    for item in (part.strip() for part in text.split(",")):
        name, sep, span = item.partition("=")
        low, colon, high = span.partition(":")
        if not sep or not colon:
            raise CommandError(f"--bounds {item!r}: expected NAME=LO:HI (either side may be "
                               "empty)")
        name = name.strip()
        if name not in free:
            raise CommandError(f"--bounds {item!r}: {name!r} is not among --free")
        limits = []
        for side, value in (("lower", low), ("upper", high)):
            value = value.strip()
            try:
                number = float(value) if value else None
            except ValueError:
                raise CommandError(f"--bounds {item!r}: {side} bound {value!r} is not a "
                                   "number") from None
            if number is not None and not math.isfinite(number):
                raise CommandError(f"--bounds {item!r}: {side} bound must be finite")
            limits.append(number)
        bounds[name] = (limits[0], limits[1])
    return bounds


def _sidecar_truth(records) -> dict[str, float] | None:
    sidecar = records[0].metadata.get("sidecar")
    if isinstance(sidecar, dict) and isinstance(sidecar.get("params"), dict):
        return sidecar["params"]
    return None


def _fit_table(result, truth: dict[str, float] | None) -> str:
    lines = [f"{'parameter':<10} {'estimate':>13} {'± std':>11} {'95 % interval':>27}"
             + (f" {'true':>13}" if truth else "")]
    for name in sysid.PARAM_NAMES:
        value = getattr(result.params, name)
        if name in result.free:
            std, ci = result.std[name], result.ci95[name]
            spread = (f"{std:11.3e}" if std is not None else
                      f"{'(at bound)':>11}" if name in result.at_bound else
                      f"{'(not ident.)':>11}")
            interval = f"[{ci[0]:.5g}, {ci[1]:.5g}]" if ci is not None else "—"
            row = f"{name:<10} {value:13.6g} {spread} {interval:>27}"
            if truth and name in truth:
                row += f" {truth[name]:13.6g}"
            lines.append(row)
    return "\n".join(lines)


def _print_fit_summary(result, validation) -> None:
    fits = "; ".join(f"θ {f['theta']:.2f} %, α {f['alpha']:.2f} %" for f in result.fit_percent)
    print(f"FIT: {fits}" + (f" | validation: θ {validation['theta']:.2f} %, "
                            f"α {validation['alpha']:.2f} %" if validation else ""))
    status = "converged" if result.converged else "NOT converged"
    print(f"{status} after {result.iterations} Levenberg-Marquardt iterations, "
          f"loss {result.loss:.6g}")
    for name in result.at_bound:
        print(f"warning: {name} ended at its bound; no interval is given for it")
    for i, fit_white in enumerate(result.whiteness):
        coloured = [c for c, test in fit_white.items() if not test.white]
        if coloured:
            print(f"note: record {i + 1}: the residuals of {' and '.join(coloured)} are not "
                  "white (Ljung-Box, 1 %): the model leaves structure in the data")
    for combo in result.identifiability.unidentifiable:
        product = " · ".join(f"{k}^{v:g}" for k, v in combo.items())
        print(f"warning: the data cannot determine {product}: fix one of "
              f"{', '.join(combo)} (no interval is given for them)")


def _write_fit(out: Path, result, records, validation, args, *, title: str) -> None:
    """Write the three files into a fresh folder beside ``out``, then swap it in."""
    import json

    from .plots import plot_fit

    ident = result.identifiability
    document = {
        "params": {name: {"value": float(getattr(result.params, name)),
                          "free": name in result.free, "std": result.std[name],
                          "ci95": list(result.ci95[name]) if result.ci95[name] else None}
                   for name in sysid.PARAM_NAMES},
        "fit_percent": {c: float(np.mean([f[c] for f in result.fit_percent]))
                        for c in ("theta", "alpha")},
        "fit_percent_per_record": result.fit_percent,
        "validation_fit_percent": validation,
        "x0": [[float(v) for v in x0] for x0 in result.x0],
        "at_bound": list(result.at_bound), "segments": result.segments,
        "whiteness": [{c: {"p_value": test.p_value, "white": test.white,
                           "fraction_outside": test.fraction_outside}
                       for c, test in fit_white.items()} for fit_white in result.whiteness],
        "converged": result.converged, "iterations": result.iterations,
        "loss": result.loss,
        "identifiability": {"ok": ident.ok, "condition_number": ident.condition_number,
                            "singular_values": [float(v) for v in ident.singular_values],
                            "unidentifiable": ident.unidentifiable},
        "correlation": np.where(np.isfinite(result.correlation), result.correlation,
                                0.0)[:len(result.free), :len(result.free)].tolist(),
        "data": [str(p) for p in args.data], "validate": [str(p) for p in args.validate],
        "method": args.method, "sysid_version": sysid.__version__,
    }
    def fill(folder: Path) -> None:
        (folder / "result.json").write_text(json.dumps(document, indent=2) + "\n")
        sysid.save_params(result.params, folder / "params.json")
        plot_fit(records, result.states, folder / "fit.png", title=f"fit from {title}")

    try:
        write_folder(out, fill)
    except OSError as err:
        raise CommandError(f"cannot write {out} ({err.strerror})", status=1) from None


# --- analyze ---------------------------------------------------------------------------------

_PLOT_FILES = ("bode.png", "pole_zero.png", "step.png")


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _analyze(args: argparse.Namespace) -> int:

    from . import analysis

    params, label = _parameters(args.params, args.set)
    if not (math.isfinite(args.step) and args.step != 0):
        raise CommandError(f"--step must be a non-zero, finite number of volts, got {args.step:g}")
    if not 0 < args.band < 1:
        raise CommandError(f"--band must be a fraction between 0 and 1, got {args.band:g}")
    gravity = not args.no_gravity
    duration = (analysis.default_duration(params, gravity=gravity) if args.duration is None
                else args.duration)
    _record_length(duration, args.dt)
    json_path = _output_path(args.json, "--json", force=args.force) if args.json else None
    plot_dir = _plot_folder(args.plots, force=args.force) if args.plots else None

    modal = sysid.modes(params, gravity=gravity)
    b_v, b_emf = sysid.motor_gains(params)
    speed_gain = float(b_v / (params.Beq + b_emf))
    critical = float(sysid.critical_voltage(params))
    res = analysis.resonances(params, gravity=gravity)
    try:
        step = analysis.step_response(params, volts=args.step, duration=duration, dt=args.dt,
                                      method=args.method, band=args.band)
    except sysid.SimulationError as err:
        raise CommandError(f"step simulation failed: {err}", status=1) from None

    _print_analysis(label, gravity, modal, speed_gain, critical, res, step)
    document = {
        "params": label, "gravity": gravity,
        "poles": [[float(p.real), float(p.imag)] for p in modal.poles],
        "frequencies_hz": {"free_free": float(modal.free_free_hz),
                           "hub_fixed": float(modal.hub_fixed_hz),
                           "oscillatory": _finite_or_none(float(modal.oscillatory_hz))},
        "damping_ratio": _finite_or_none(float(modal.damping_ratio)),
        "dc_speed_gain": speed_gain,
        "critical_voltage": _finite_or_none(critical),
        "resonances": {name: {"resonance_hz": r.resonance_hz.tolist(),
                              "peak_gain": r.peak_gain.tolist(),
                              "antiresonance_hz": r.antiresonance_hz.tolist()}
                       for name, r in res.items()},
        "step": {name: m.to_dict() for name, m in step.metrics.items()},
        "step_volts": args.step, "step_method": args.method, "step_duration": duration,
        "dt": args.dt, "band": args.band, "sysid_version": sysid.__version__,
    }
    written = [] if json_path is None else [_write_json(json_path, document)]
    if plot_dir is not None:
        from .plots import plot_bode, plot_pole_zero, plot_step

        omega = 2 * np.pi * np.geomspace(0.1, 100.0, 800)
        linearisation = "hanging rest" if gravity else "g = 0"
        bode = {f"{label} ({linearisation})": analysis.frequency_response(params, omega,
                                                                          gravity=gravity)}
        plot_dir.mkdir(exist_ok=True)
        _atomic_write(plot_dir / "bode.png", lambda tmp: plot_bode(bode, tmp, title=label))
        _atomic_write(plot_dir / "pole_zero.png", lambda tmp: plot_pole_zero(
            modal.poles, analysis.zeros(params, gravity=gravity), tmp,
            title=f"{label}: poles and zeros ({linearisation})"))
        _atomic_write(plot_dir / "step.png", lambda tmp: plot_step(
            step, tmp, title=f"{label}: {args.step:g} V step ({args.method})"))
        written.append(f"{plot_dir}/{{{','.join(_PLOT_FILES)}}}")
    if written:
        print("wrote " + " and ".join(written))
    return 0


def _json_and_plot_paths(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    """The checked ``--json`` and ``--plot`` paths (None where not given)."""
    json_path = _output_path(args.json, "--json", force=args.force) if args.json else None
    plot_path = _output_path(args.plot, "--plot", force=args.force) if args.plot else None
    if json_path and plot_path and os.path.realpath(json_path) == os.path.realpath(plot_path):
        raise CommandError(f"--plot {args.plot}: is the same file as --json")
    return json_path, plot_path


def _write_json(path: Path, document: dict) -> str:
    """Write ``document`` as indented JSON to ``path`` atomically; returns the path's text."""
    import json

    _atomic_write(path, lambda tmp: tmp.write_text(json.dumps(document, indent=2) + "\n"))
    return str(path)


def _plot_folder(text: str, *, force: bool) -> Path:
    folder = Path(text)
    if folder.exists() and not folder.is_dir():
        raise CommandError(f"--plots {text}: is a file, not a folder")
    if not folder.parent.is_dir():
        raise CommandError(f"--plots {text}: folder {str(folder.parent)!r} does not exist")
    if not force:
        present = [name for name in _PLOT_FILES if (folder / name).exists()]
        if present:
            raise CommandError(f"--plots {text}: {present[0]} exists (pass --force to "
                               "overwrite it)")
    writable = folder if folder.is_dir() else folder.parent
    if not os.access(writable, os.W_OK | os.X_OK):
        raise CommandError(f"--plots {text}: folder {str(writable)!r} is not writable")
    return folder


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path`` and rename it into place."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:
        raise CommandError(f"cannot write {path} ({err.strerror})", status=1) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _print_analysis(label, gravity, modal, speed_gain, critical, res, step) -> None:
    where = "about the hanging rest" if gravity else "assuming g = 0"
    print(f"{label}: linear model {where}")
    print(f"  {'pole [1/s]':<28}{'f [Hz]':>10}{'zeta':>10}")
    for pole, hz, zeta in zip(modal.poles, modal.pole_hz, modal.pole_damping, strict=True):
        if pole.imag < -1e-9:
            continue
        text = (f"{pole.real:.6g} ± {abs(pole.imag):.6g}j" if pole.imag > 1e-9
                else f"{pole.real:.6g}")
        damping = f"{zeta:.5f}" if math.isfinite(zeta) else "-"
        print(f"  {text:<28}{hz:>10.5f}{damping:>10}")
    oscillatory = (f"{float(modal.oscillatory_hz):.5f} Hz (zeta {float(modal.damping_ratio):.5f})"
                   if math.isfinite(float(modal.oscillatory_hz)) else "none")
    print(f"  natural frequencies: free-free {float(modal.free_free_hz):.5f} Hz, hub held "
          f"{float(modal.hub_fixed_hz):.5f} Hz, oscillatory pair {oscillatory}")
    print(f"  steady hub speed gain bV/Beff = {speed_gain:.6g} rad/s per V")
    if math.isfinite(critical):
        print(f"  no static equilibrium above {critical:.6g} V (the arm goes over the top)")
    for name, r in res.items():
        peaks = ", ".join(f"{f:.4f} Hz ({20 * math.log10(g):.1f} dB)"
                          for f, g in zip(r.resonance_hz, r.peak_gain, strict=True)) or "none"
        notches = ", ".join(f"{f:.4f} Hz" for f in r.antiresonance_hz) or "none"
        print(f"  V -> {name}: resonance {peaks}; anti-resonance {notches}")
    seconds = float(step.trajectory.t[-1])
    print(f"{step.volts:g} V step from rest ({step.method}, {seconds:g} s), angles in deg:")
    print(f"  {'output':<8}{'final':>10}{'peak':>10}{'t_peak':>9}{'rise':>9}{'settle':>9}"
          f"{'overshoot':>11}")
    for name, m in step.metrics.items():
        def cell(v, width, scale=1.0, unit=""):
            return f"{v * scale:>{width}.4g}{unit}" if math.isfinite(v) else f"{'-':>{width}}"
        overshoot = (cell(m.overshoot_pct, 10, 1, "%") if math.isfinite(m.overshoot_pct)
                     else cell(m.overshoot_pct, 11))
        line = (f"  {name:<8}{cell(m.final, 10, 180 / math.pi)}{cell(m.peak, 10, 180 / math.pi)}"
                f"{cell(m.peak_time, 9)}{cell(m.rise_time, 9)}{cell(m.settling_time, 9)}"
                f"{overshoot}")
        if m.note:
            line += f"  ({m.note})"
        print(line)


# --- demo ------------------------------------------------------------------------------------


def _demo(args: argparse.Namespace) -> int:
    from . import demo

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {args.out}: is a file, not a folder")
    if out.exists() and not args.force:
        raise CommandError(f"--out {args.out}: folder exists (pass --force to replace it)")
    if not out.parent.is_dir():
        raise CommandError(f"--out {args.out}: folder {str(out.parent)!r} does not exist")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise CommandError(f"--out {args.out}: folder {str(out.parent)!r} is not writable")
    try:
        result = demo.run_into(out, force=args.force,
                               progress=lambda line: print(line, flush=True))
    except FileNotFoundError as err:
        raise CommandError(str(err), status=1) from None
    except sysid.SimulationError as err:
        raise CommandError(f"simulation failed: {err}", status=1) from None
    print(f"done in {result['seconds']:.0f} s: {out}/report.md, result.json and "
          f"{len(list(out.glob('*.png')))} figures")
    return 0


# --- shape -----------------------------------------------------------------------------------


def _shape(args: argparse.Namespace) -> int:

    from . import shaping

    if args.params is not None:
        if args.wn is not None or args.zeta is not None:
            raise CommandError("give either --wn and --zeta, or --params, not both")
        params, label = _parameters(args.params, args.set)
        try:
            wn, zeta = (float(v) for v in shaping.arm_mode(params))
        except ValueError as err:
            raise CommandError(f"--params {args.params}: {err}") from None
        source = (f"{label}: the arm mode (least-damped oscillatory pole pair of the linear "
                  "model about the hanging rest)")
    else:
        if args.set:
            raise CommandError("--set needs --params")
        if args.wn is None or args.zeta is None:
            raise CommandError("give the mode as --wn RAD_S --zeta Z, or --params NAME|PATH")
        wn, zeta = args.wn, args.zeta
        if not (math.isfinite(wn) and wn > 0):
            raise CommandError(f"--wn must be a positive, finite number of rad/s, got {wn:g}")
        if not (math.isfinite(zeta) and 0 <= zeta < 1):
            raise CommandError(f"--zeta must be a damping ratio 0 <= Z < 1, got {zeta:g}")
        source = "given"
    if not (math.isfinite(args.band) and 0 < args.band < 1):
        raise CommandError(f"--band must be a fraction between 0 and 1, got {args.band:g}")
    if not (math.isfinite(args.vtol) and 0 < args.vtol < 1):
        raise CommandError(f"--vtol must be a fraction between 0 and 1, got {args.vtol:g}")
    if args.max_duration is not None:
        _check_positive(args.max_duration, "--max-duration", "damped periods")
        if args.kind not in ("robust", "si"):
            raise CommandError(f"--max-duration applies to --kind robust and si, not "
                               f"{args.kind} (its duration is fixed)")
    if args.dt is not None:
        _check_positive(args.dt, "--dt", "seconds")
        if args.kind not in ("robust", "si"):
            raise CommandError(f"--dt applies to --kind robust and si, not {args.kind} (its "
                               "impulse times are fixed)")
    json_path, plot_path = _json_and_plot_paths(args)

    period = shaping.damped_period(wn, zeta)
    design = None
    try:
        if args.kind in ("zv", "zvd", "zvdd", "umzv"):
            shaper = getattr(shaping, args.kind)(wn, zeta)
        elif args.kind in ("ei", "ei2"):
            shaper = getattr(shaping, args.kind)(wn, zeta, vtol=args.vtol)
        elif args.kind == "robust":
            td = 1.0 if args.max_duration is None else args.max_duration
            design = shaping.design(wn, zeta, max_duration=td * period, band=args.band,
                                    dt=args.dt)
            shaper = design.shaper
        else:
            cap = None if args.max_duration is None else args.max_duration * period
            design = shaping.shortest(wn, zeta, band=args.band, vtol=args.vtol,
                                      max_duration=cap, dt=args.dt)
            shaper = design.shaper
    except ValueError as err:
        raise CommandError(f"--kind {args.kind}: {err}") from None
    except shaping.ShapingError as err:
        raise CommandError(f"--kind {args.kind}: the design failed: {err}", status=1) from None

    vmax_band, _ = shaping.worst_vibration(shaper, wn, zeta, band=args.band)
    insens = shaping.insensitivity(shaper, wn, zeta, vtol=args.vtol)
    excites = shaping.excitation(shaper, wn, zeta)
    duration = float(shaper.duration)
    amplitudes = [float(a) for a in np.asarray(shaper.amplitudes)]
    times = [float(t) for t in np.asarray(shaper.times)]
    print(f"mode: wn = {wn:.6g} rad/s ({wn / (2 * math.pi):.6g} Hz), zeta = {zeta:.6g}, "
          f"Td = {period:.6g} s ({source})")
    print(f"{args.kind}: {len(amplitudes)} impulses, duration {duration:.6g} s = "
          f"{duration / period:.4f} Td")
    for a, t in zip(amplitudes, times, strict=True):
        print(f"  A = {a:+.6f} at t = {t:.6f} s ({t / period:.4f} Td)")
    print(f"worst-case V over +-{100 * args.band:g} % of wn: {100 * vmax_band:.4f} %; "
          f"insensitivity I({100 * args.vtol:g} %) = {insens:.5f}")
    low, high = excites.step_range
    print(f"a shaped unit step stays within [{low:.4g}, {high:.4g}]; worst V over 2-6 wn: "
          f"{100 * excites.high_frequency_v:.1f} % of an unshaped step's"
          + (" (negative impulses: the command reverses and excites higher modes more)"
             if min(amplitudes) < 0 else ""))
    if design is not None:
        print(f"designed in {design.elapsed_s:.2f} s ({design.runs} runs, converged: "
              f"{design.converged})")
    document = {"kind": args.kind, "wn": wn, "zeta": zeta, "amplitudes": amplitudes,
                "times": times, "duration": duration, "vmax_band": vmax_band,
                "band": [1 - args.band, 1 + args.band], "insensitivity": insens,
                "vtol": args.vtol, "duration_td": duration / period, "mode_source": source,
                "excitation": {"step_range": list(excites.step_range),
                               "high_frequency_v": excites.high_frequency_v},
                "dt": args.dt, "sysid_version": sysid.__version__}
    if design is not None:
        document["design_seconds"] = design.elapsed_s
    written = [] if json_path is None else [_write_json(json_path, document)]
    if plot_path is not None:
        from .plots import plot_shaper

        _atomic_write(plot_path, lambda tmp: plot_shaper(
            {args.kind: shaper}, wn, zeta, tmp, band=(1 - args.band, 1 + args.band),
            vtol=args.vtol))
        written.append(str(plot_path))
    if written:
        print("wrote " + " and ".join(written))
    return 0


# --- tune ------------------------------------------------------------------------------------


def _spreads(text: str) -> dict[str, float]:
    """``Ks=0.2,Jl=0.2`` → {"Ks": 0.2, "Jl": 0.2}, each a fraction in (0, 1)."""
    spreads: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = (part.strip() for part in item.partition("="))
        if not sep or not name:
            raise CommandError(f"--robust {text!r}: expected NAME=FRACTION, got {item!r}")
        if name not in sysid.PARAM_NAMES:
            raise CommandError(f"--robust {text!r}: unknown parameter {name!r}")
        try:
            fraction = float(value)
        except ValueError:
            raise CommandError(f"--robust {name}: {value!r} is not a number") from None
        if not 0 < fraction < 1:
            raise CommandError(f"--robust {name}: the spread must be a fraction between 0 and "
                               f"1, got {value}")
        spreads[name] = fraction
    return spreads


def _check_positive(value: float, flag: str, unit: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise CommandError(f"{flag} must be a positive, finite number of {unit}, got {value:g}")


def _tune(args: argparse.Namespace) -> int:

    from . import shaping

    params, label = _parameters(args.params, args.set)
    if not (math.isfinite(args.step_deg) and args.step_deg != 0):
        raise CommandError(f"--step-deg must be a non-zero, finite number of degrees, got "
                           f"{args.step_deg:g}")
    _check_positive(args.dt, "--dt", "seconds")
    _check_positive(args.vmax, "--vmax", "volts")
    _check_positive(args.max_alpha_deg, "--max-alpha-deg", "degrees")
    _check_positive(args.max_overshoot_pct, "--max-overshoot-pct", "percent")
    _check_positive(args.horizon, "--horizon", "seconds")
    if args.horizon < 20 * args.dt:
        raise CommandError(f"--horizon {args.horizon:g} s is shorter than 20 samples of --dt")
    spreads = _spreads(args.robust) if args.robust else None
    json_path, plot_path = _json_and_plot_paths(args)

    samples = control.grid_samples(params, spreads) if spreads else None
    k_lqr = control.lqr(params)
    shaper = None
    if args.shaper != "none":
        try:
            wn, zeta = control.loop_mode(params, k_lqr)
        except ValueError as err:
            raise CommandError(f"--shaper {args.shaper}: {err} (use --shaper none)",
                               status=1) from None
        make = {"zv": shaping.zv, "zvd": shaping.zvd, "ei": shaping.ei,
                "robust": shaping.zv}[args.shaper]
        shaper = make(wn, zeta)
    step = math.radians(args.step_deg)

    def show(report):
        state = "met" if report["met"] else "missed"
        print(f"  settling target {report['target']:.4f} s {state} (measured "
              f"{report['settling']:.4f} s, {report['evaluations']} evaluations)",
              file=sys.stderr, flush=True)

    where = f"over the {len(np.atleast_1d(samples.Ks))} samples of {args.robust}" if spreads \
        else "on the nominal model"
    print(f"tuning {label} {where}: {args.step_deg:g} deg step, dt = {args.dt:g} s, "
          f"|u| <= {args.vmax:g} V, |alpha| <= {args.max_alpha_deg:g} deg, overshoot <= "
          f"{args.max_overshoot_pct:g} %", file=sys.stderr, flush=True)
    try:
        result = control.tune(params, samples=samples, step=step, dt=args.dt, vmax=args.vmax,
                              horizon=args.horizon, max_alpha_deg=args.max_alpha_deg,
                              max_overshoot_pct=args.max_overshoot_pct,
                              velocity=args.velocity, plant=args.plant, shaper=shaper,
                              co_design=args.shaper == "robust", progress=show)
    except sysid.SimulationError as err:
        raise CommandError(f"closed-loop simulation failed: {err}", status=1) from None

    base_label = "LQR" if shaper is None else "LQR + " + ("zv" if args.shaper == "robust"
                                                          else args.shaper)
    _print_tuning(result, spreads is not None, base_label)
    document = {
        "K": [float(v) for v in result.gains], "law": "u = K (x_ref - x)",
        "dt": args.dt, "vmax": args.vmax,
        "shaper": None if result.shaper is None else result.shaper.to_dict(),
        "metrics": result.metrics.to_dict(),
        "worst_case": None if result.worst_case is None else result.worst_case.to_dict(),
        "baseline_lqr": {"K": [float(v) for v in result.baseline_gains],
                         "shaper": None if shaper is None else shaper.to_dict(),
                         "metrics": result.baseline_metrics.to_dict(),
                         "worst_case": None if result.baseline_worst_case is None
                         else result.baseline_worst_case.to_dict()},
        "feasible": result.feasible, "step_deg": args.step_deg, "velocity": args.velocity,
        "plant": args.plant,
        "robust": spreads, "limits": {"max_alpha_deg": args.max_alpha_deg,
                                      "max_overshoot_pct": args.max_overshoot_pct},
        "params": label, "seconds": result.seconds, "sysid_version": sysid.__version__,
    }
    written = [] if json_path is None else [_write_json(json_path, document)]
    if plot_path is not None:
        from .plots import plot_closed_loop

        evaluate = samples if samples is not None else params
        loops = {
            name: control.closed_loop(
                evaluate, gains,
                control.step_reference(step, args.horizon, args.dt, shaper=sh),
                dt=args.dt, vmax=args.vmax, velocity=args.velocity, plant=args.plant)
            for name, gains, sh in (("LQR", result.baseline_gains, shaper),
                                    ("tuned", result.gains, result.shaper))}
        _atomic_write(plot_path, lambda tmp: plot_closed_loop(
            loops, tmp, title=f"{label}: {args.step_deg:g} deg step, {where}"))
        written.append(str(plot_path))
    if written:
        print("wrote " + " and ".join(written))
    return 0


def _print_tuning(result, robust: bool, baseline: str) -> None:
    def row(name, gains, m):
        settle = (f"{float(m.tip_settling_s):.4f}" if math.isfinite(float(m.tip_settling_s))
                  else "none")
        return (f"  {name:<16}{settle:>11}{float(m.tip_overshoot_pct):>12.2f}"
                f"{float(m.max_alpha_deg):>12.3f}{float(m.max_voltage):>9.3f}   K = ["
                + ", ".join(f"{v:.5g}" for v in gains) + "]")

    print(f"  {'design':<16}{'settle [s]':>11}{'overshoot %':>12}{'|alpha| deg':>12}"
          f"{'|u| [V]':>9}")
    print(row(baseline, result.baseline_gains, result.baseline_metrics))
    print(row("tuned", result.gains, result.metrics))
    if robust:
        print(row(f"{baseline}, worst", result.baseline_gains, result.baseline_worst_case))
        print(row("tuned, worst", result.gains, result.worst_case))
    if result.shaper is not None:
        sh = result.shaper
        print(f"  shaper {sh.name or ''}: amplitudes "
              + ", ".join(f"{a:.4f}" for a in np.asarray(sh.amplitudes)) + " at "
              + ", ".join(f"{t:.4f}" for t in np.asarray(sh.times)) + " s")
    verdict = "meets" if result.feasible else "does NOT meet"
    print(f"  the design {verdict} the constraints; {result.evaluations} gradient "
          f"evaluations in {result.seconds:.1f} s")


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


def _parameters(source: str, overrides: list[str], *, flag: str = "--params"
                ) -> tuple[sysid.Params, str]:
    """The ``--params`` (or ``--init``) set with the ``--set`` overrides, and a label."""
    try:
        base = sysid.load_params(source)
    except ParamsError as err:
        raise CommandError(f"{flag}: {err}") from None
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
