"""What the commands share: one-line errors, argument parsing helpers, the checked reading of
parameters, records and inputs, and the planning and committing of outputs."""

from __future__ import annotations

import argparse
import math
import re
import signal
import sys
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

import sysid

from .. import data, limits, outputs, signals
from .._checks import parse_json
from ..errors import ArgumentError, OutputError, ParamsError, SysidError
from ..model import COULOMB_SMOOTHING
from ..outputs import json_text
from ..params import read_params, validate
from ..plants import PLANT_SPECS, get_plant
from ..structure import ModelStructure
from ..tables import RowLimitError, read_table

SUSPECT_STATUS = 3
"""Exit status of a run that finished but whose result fails its checks: a suspect or
unconverged fit, a design that misses a constraint, a certificate whose plants miss the
specification (the output is written, with a ``"verdict"`` and its ``"reasons"``)."""


class CommandError(SysidError):
    """Bad input (status 2) or a failed run (status 1), reported as one line."""

    def __init__(self, message: str, *, status: int = 2):
        super().__init__(message)
        self.status = status


class UsageError(Exception):
    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (no usage dump), reported by ``main``."""

    def error(self, message: str):
        raise UsageError(self.prog, message)


class Terminated(Exception):
    """SIGTERM, raised in the main thread like SIGINT's KeyboardInterrupt."""


# --- the outputs of this run, for the interrupt message ---------------------------------------


class Run:
    """The state of one ``main`` call: the planned outputs and the signal that arrived."""

    def __init__(self) -> None:
        self.targets: list[outputs.FolderTarget | outputs.FileTargets] = []
        self.signalled: int | None = None

    def on_signal(self, signum: int, frame) -> None:
        self.signalled = signum
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated

    def unraisable(self, unraisable) -> None:
        """``sys.unraisablehook`` while the command runs: the exception :meth:`on_signal`
        raised inside a callback that cannot propagate it (JAX's garbage collection callback)
        is dropped silently, as :meth:`check_signals` raises it again; anything else goes to
        Python's default hook."""
        if self.signalled is not None and isinstance(unraisable.exc_value,
                                                     KeyboardInterrupt | Terminated):
            return
        sys.__unraisablehook__(unraisable)

    def check_signals(self) -> None:
        """Raise now if a signal arrived whose exception something swallowed (JAX's garbage
        collection callbacks do), so the output is never written after a Ctrl-C."""
        if self.signalled == signal.SIGINT:
            raise KeyboardInterrupt
        if self.signalled is not None:
            raise Terminated

    def interrupted_message(self) -> str:
        written = [t for t in self.targets if t.committed]
        if written:
            return "interrupted after the output was written; it is complete"
        if any(t.existed for t in self.targets):
            return "interrupted; the previous output is unchanged"
        return "interrupted; nothing was written"

    def close(self) -> None:
        for target in self.targets:
            target.close()


RUN = Run()
"""The current command's run (replaced by each ``main`` call)."""


def preload_plotting() -> None:
    """Import matplotlib (through :mod:`sysid.plots`) in a background thread, for a command
    that will draw a figure at its end: the half second of the import then overlaps the
    command's own work instead of following it."""
    import threading

    def load():
        try:
            from .. import plots  # noqa: F401
        except Exception:  # noqa: BLE001  (the command's own import will report it)
            pass

    threading.Thread(target=load, name="sysid-preload-plots", daemon=True).start()


def new_run() -> Run:
    global RUN
    RUN = Run()
    return RUN


def plan_folder(text: str, flag: str, *, force: bool, command: str,
                inputs: Iterable[str] = ()) -> outputs.FolderTarget:
    """The checked, locked output folder of ``flag`` (see :func:`sysid.outputs.plan_folder`)."""
    try:
        target = outputs.plan_folder(text, force=force, command=command, label=f"{flag} {text}",
                                     inputs=inputs)
    except OutputError as err:
        raise CommandError(str(err)) from None
    RUN.targets.append(target)
    return target


def file_targets(command: str) -> outputs.FileTargets:
    targets = outputs.FileTargets(command)
    RUN.targets.append(targets)
    return targets


def plan_file(targets: outputs.FileTargets, text: str, flag: str, *, force: bool,
              inputs: Iterable[str] = ()) -> Path:
    """The checked, locked output file of ``flag``, added to ``targets``."""
    try:
        return outputs.plan_file(targets, text, force=force, label=f"{flag} {text}",
                                 inputs=inputs)
    except OutputError as err:
        raise CommandError(str(err)) from None


def commit_files(targets: outputs.FileTargets,
                 writers: Mapping[Path, Callable[[Path], None]]) -> None:
    """Write every planned file at once (nothing if a signal has arrived)."""
    RUN.check_signals()
    try:
        targets.commit(writers)
    except OutputError as err:
        raise CommandError(str(err), status=1) from None
    except OSError as err:
        raise CommandError(f"cannot write {err.filename or 'the output'} ({err.strerror})",
                           status=1) from None


def commit_folder(target: outputs.FolderTarget, fill: Callable[[Path], object]):
    """Fill a staging folder and swap it in as the target (nothing if a signal arrived)."""
    RUN.check_signals()
    try:
        return target.commit(lambda folder: (fill(folder), RUN.check_signals())[0])
    except OutputError as err:
        raise CommandError(str(err), status=1) from None
    except OSError as err:
        raise CommandError(f"cannot write {target.label} ({err.strerror})", status=1) from None


def json_writer(document: dict) -> Callable[[Path], None]:
    """A writer of ``document`` as strict JSON (:func:`json_text`), for
    :func:`commit_files`."""
    return lambda tmp: tmp.write_text(json_text(document))


def json_and_plot_paths(args: argparse.Namespace, command: str
                        ) -> tuple[outputs.FileTargets, Path | None, Path | None]:
    """The checked ``--json`` and ``--plot`` paths (None where not given), locked."""
    targets = file_targets(command)
    json_path = plan_file(targets, args.json, "--json", force=args.force) if args.json else None
    plot_path = plan_file(targets, args.plot, "--plot", force=args.force) if args.plot else None
    return targets, json_path, plot_path


# --- arguments -------------------------------------------------------------------------------


def add_params_arguments(command: argparse.ArgumentParser, *, required: bool = True,
                         flag: str = "--params", what: str = "parameters") -> None:
    """``flag`` (``--params``, or ``--init`` for a fit's start) and its ``--set`` overrides."""
    command.add_argument(flag, required=required, metavar="SET|PATH.json",
                         help=f"{what}: a named set (quanser2010, thesis_vertical) or a JSON "
                         "file (e.g. a fit's params.json; it may name a \"base\" set)")
    command.add_argument("--set", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                         help="override them (SI; any parameter the plant reads), e.g. --set "
                         "Ks=1.1 --set Jl=2e-3,Bl=1e-4")


def add_data_argument(command: argparse.ArgumentParser, *, what: str = "logs") -> None:
    """The positional ``DATA`` logs of a command that reads them."""
    command.add_argument("data", nargs="+", metavar="DATA",
                         help=f"{what}: delimited text (.csv, .txt, .tsv, .dat), .npz, .mat, or "
                         "a Quanser flexible-link folder, each optionally cropped as "
                         "PATH@START:STOP (seconds)")


def add_model_arguments(command: argparse.ArgumentParser) -> None:
    """The options ``simulate`` and ``synth`` share: parameters, input, record, x0."""
    add_params_arguments(command)
    add_plant_argument(command)
    command.add_argument("--input", required=True, metavar="SPEC",
                         help="step:A | square:A:FREQ_HZ | chirp:A:F0_HZ:F1_HZ | prbs:A[:SEED] | "
                         "multisine:A:F0_HZ:F1_HZ[:SEED] | file:PATH.csv (column u, one row per "
                         "sample); A in V")
    command.add_argument("--duration", required=True, type=float, metavar="S",
                         help="record length in s: N = round(duration/dt) samples")
    command.add_argument("--dt", required=True, type=float, metavar="S", help="sample time in s")
    command.add_argument("--x0", metavar="TH,AL,THD,ALD",
                         help="initial state in rad and rad/s (default 0), one number per "
                         "state of the plant (flexlink:2: TH,AL1,AL2,THD,AL1D,AL2D)")


def add_output_options(command: argparse.ArgumentParser, *, folder: bool = False) -> None:
    """``--force`` and ``--max-samples``, which every command takes."""
    command.add_argument("--force", action="store_true",
                         help=("replace a previous sysid output folder (only one sysid wrote, "
                               "unchanged since)") if folder else
                         "overwrite output files that sysid wrote before (unchanged since)")
    command.add_argument("--max-samples", type=float, default=float(limits.MAX_STATE_SAMPLES),
                         metavar="N",
                         help="ceiling on the work asked for, in state samples (time samples x "
                         "batch x states; default %(default).0e, about 0.8 GB of float64)")


def add_method_argument(command: argparse.ArgumentParser, what: str) -> None:
    """``--method`` (``what`` says what each method does here), by default the method the
    ``--params`` file was fitted with (:func:`read_model`)."""
    from ..structure import METHODS

    command.add_argument("--method", choices=METHODS, default=None,
                         help=f"{what}; default: the method the --params file was fitted "
                         "with (its \"structure\", written by sysid fit/select), else zoh; "
                         "a --method that differs is used, with a warning")


NUMERIC_OPTIONS = ("--x0", "--noise", "--saturate", "--delay", "--seed", "--duration", "--dt",
                   "--step", "--band", "--step-deg", "--vmax", "--max-alpha-deg",
                   "--max-overshoot-pct", "--horizon", "--wn", "--zeta", "--max-duration",
                   "--vtol", "--max-samples", "--min-fit")


def join_negative_values(argv: list[str]) -> list[str]:
    """``--x0 -0.1,0,0,0`` → ``--x0=-0.1,0,0,0``: argparse would read the value as an option
    (it only knows plain negatives like ``-1`` and ``-0.5``, not ``-1e-3``), and a one-line
    range error is clearer than "expected one argument"."""
    joined: list[str] = []
    tokens = iter(argv)
    for token in tokens:
        if token in NUMERIC_OPTIONS:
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


def report(prog: str, message: str) -> None:
    print(f"{prog}: error: {message}".replace("\n", " "), file=sys.stderr)


def check_positive(value: float, flag: str, unit: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise CommandError(f"{flag} must be a positive, finite number of {unit}, got {value:g}")


def max_samples(args: argparse.Namespace) -> float:
    """The checked ``--max-samples`` ceiling."""
    value = args.max_samples
    if not (math.isfinite(value) and value >= 1):
        raise CommandError(f"--max-samples must be a number of state samples >= 1, got "
                           f"{value:g}")
    return value


def check_work(count: float, *, what: str, argument: str, args: argparse.Namespace,
               unit: str = "state samples") -> None:
    """Refuse work past ``--max-samples`` before anything is allocated."""
    try:
        limits.check_work(count, what=what, argument=argument, limit=max_samples(args),
                          unit=unit)
    except SysidError as err:
        raise CommandError(str(err)) from None


def record_length(duration: float, dt: float, *, args: argparse.Namespace, states: int = 4,
                  batch: int = 1, duration_flag: str = "--duration") -> tuple[int, float]:
    """N = round(duration/dt) after checking both and the work N·batch·states."""
    if not (math.isfinite(dt) and dt > 0):
        raise CommandError(f"--dt must be a positive, finite number of seconds, got {dt:g}")
    if not (math.isfinite(duration) and duration > 0):
        raise CommandError(f"{duration_flag} must be a positive, finite number of seconds, "
                           f"got {duration:g}")
    check_work(duration / dt * states * batch, argument=f"{duration_flag} or --dt", args=args,
               what=f"a {duration:g} s record at {dt:g} s")
    n = round(duration / dt)
    if n < 2:
        raise CommandError(f"{duration_flag} {duration:g} s at --dt {dt:g} s gives N = {n} "
                           "samples; at least 2 are needed")
    return n, dt


def initial_state(text: str | None, plant: sysid.Plant = sysid.FLEXJOINT) -> np.ndarray | None:
    """The ``--x0`` state, one number per state of ``plant`` (None when not given)."""
    if text is None:
        return None
    fields = text.split(",")
    names = plant.state_names
    if len(fields) != len(names):
        raise CommandError(f"--x0 {text!r}: needs {len(names)} comma-separated numbers "
                           f"({','.join(names)}: rad and rad/s) for plant {plant.spec}, got "
                           f"{len(fields)}")
    values = []
    for name, field in zip(names, fields, strict=True):
        try:
            value = float(field)
        except ValueError:
            raise CommandError(f"--x0 {text!r}: {name} {field!r} is not a number") from None
        if not math.isfinite(value):
            raise CommandError(f"--x0 {text!r}: {name} {field!r} is not finite")
        values.append(value)
    return np.array(values)


_WINDOW = re.compile(r"^(.*)@([^@:/]*):([^@:/]*)$")


def add_log_arguments(command: argparse.ArgumentParser) -> None:
    """How the command reads its logs: columns, delimiter, units, scales, crop, resampling
    (:func:`sysid.load_experiment`'s options, the same for every log)."""
    command.add_argument("--columns", metavar="t=COL,u=COL,theta=COL,alpha=COL",
                         help="the logs' columns by header name or 1-based position when they "
                         "differ from t,u,theta,alpha, e.g. t=1,u=7,theta=2,alpha=3")
    command.add_argument("--delimiter", choices=tuple(data.DELIMITERS), default=None,
                         help="cell separator of text logs (default: detected)")
    command.add_argument("--time-unit", choices=tuple(data.TIME_UNITS), default="s",
                         help="unit of the time column (default s)")
    command.add_argument("--units", choices=data.ANGLE_UNITS, default="rad",
                         help="angle unit in the logs after --scale (default rad)")
    command.add_argument("--scale", action="append", default=[],
                         metavar="NAME=FACTOR[,NAME=FACTOR]",
                         help="multiply the file's u, theta or alpha values (negative flips the "
                         "sign), e.g. alpha=-2.2222 for a tip deflection in m over a 0.45 m arm")
    command.add_argument("--start", type=float, metavar="S",
                         help="crop: drop the samples before S seconds after each log's first "
                         "(a log's own PATH@START:STOP replaces --start/--stop)")
    command.add_argument("--stop", type=float, metavar="S",
                         help="crop: drop the samples from S seconds after each log's first")
    command.add_argument("--resample", type=float, metavar="DT",
                         help="decimate to DT seconds (a whole multiple of the sample interval): "
                         "every q-th angle sample, the voltage's mean over each new interval")
    command.add_argument("--time-tolerance", type=float, default=data.TIME_TOLERANCE,
                         metavar="FRACTION",
                         help="largest relative deviation of a time step from the median step "
                         "(default %(default)g); a coarse or jittery clock, e.g. float32 "
                         "times, needs more: the samples are then taken as uniform at the "
                         "mean step")


def _scales(items: list[str]) -> dict[str, float]:
    scales: dict[str, float] = {}
    for item in (part for text in items for part in text.split(",") if part.strip()):
        name, sep, value = (piece.strip() for piece in item.partition("="))
        if not sep or not name:
            raise CommandError(f"--scale {item!r}: expected NAME=FACTOR")
        if name in scales:
            raise CommandError(f"--scale: {name!r} is scaled twice")
        try:
            scales[name] = float(value)
        except ValueError:
            raise CommandError(f"--scale {item!r}: {value!r} is not a number") from None
    return scales


def read_logs(texts: list[str], args: argparse.Namespace, *, flag: str) -> list:
    """The logs named by ``texts``, each ``PATH`` or ``PATH@START:STOP`` (a crop in seconds
    after the log's first sample; either side may be empty; it replaces ``--start`` and
    ``--stop``), read with the options of :func:`add_log_arguments`."""
    try:
        columns = data.parse_columns(args.columns) if args.columns else None
    except data.DataError as err:
        raise CommandError(str(err)) from None
    scales = _scales(args.scale)
    records = []
    # every sample costs at least MIN_STATES state samples of work: a longer log is refused
    # while it is read, before it fills memory (the command checks the logs' total after)
    budget = max_samples(args) / limits.MIN_STATES
    for text in texts:
        match = _WINDOW.match(text)
        path, window = (match.group(1), match.groups()[1:]) if match and not Path(
            text).exists() else (text, None)
        bounds = [args.start, args.stop]
        if window is not None:
            try:
                bounds = [float(v) if v else None for v in window]
            except ValueError:
                raise CommandError(f"{flag} {text}: the crop START:STOP must be numbers of "
                                   "seconds") from None
        try:
            record = data.load_experiment(
                path, columns=columns, units=args.units, delimiter=args.delimiter,
                time_unit=args.time_unit, scale=scales, start=bounds[0], stop=bounds[1],
                resample=args.resample, time_tolerance=args.time_tolerance,
                max_rows=budget)
        except RowLimitError as err:
            raise CommandError(f"{err}: at {limits.MIN_STATES} states per sample the log is "
                               f"past the work ceiling of {max_samples(args):.3g} state samples "
                               "(raise it with --max-samples)") from None
        except data.DataError as err:
            raise CommandError(str(err)) from None
        records.append(record)
    return records


def warn_reversed_deflections(records: list, texts: list[str], params) -> None:
    """Print a warning for each log whose α looks reversed against the plant's sign
    convention (:func:`sysid.fit_checks.deflection_sign`), with the ``--scale`` that fixes
    it."""
    from ..fit_checks import deflection_sign

    for record, text in zip(records, texts, strict=True):
        sign = deflection_sign(record, params)
        if sign.reversed:
            factor = -float(record.metadata.get("scale", {}).get("alpha", 1.0))
            print(f"warning: {text}: alpha looks reversed against the plant's convention (it "
                  f"correlates {sign.correlation:+.2f} with the deflection the hub's motion "
                  f"predicts near {sign.frequency_hz:.2g} Hz); if the sensor reads the other "
                  f"way, pass --scale alpha={factor:g}", flush=True)


_SYMBOLS = {"theta": "θ", "alpha": "α"}


def fit_cells(scores: Mapping[str, float]) -> str:
    """Per-channel FIT percentages as one line: ``θ 99.12 %, α 97.80 %``."""
    return ", ".join(f"{_SYMBOLS.get(c, c)} {v:.2f} %" for c, v in scores.items())


def add_plant_argument(command: argparse.ArgumentParser) -> None:
    """``--plant``: the model structure (default: the one the parameter file records, else
    flexjoint)."""
    command.add_argument("--plant", metavar="|".join(PLANT_SPECS), default=None,
                         help="model structure: flexjoint (the rotary flexible joint, "
                         "default) or flexlink:N (N link modes on one hub, MODEL.md §9; needs "
                         "Jl2, Ks2, Bl2, c2 … in the parameters or --set); default: the plant "
                         "a params.json written by sysid fit records, else flexjoint")


class Model(NamedTuple):
    """What a command reads from ``--params`` (:func:`read_model`): the set with its
    ``--set`` overrides, a ``label``, the ``plant``, the ``structure`` the file records (the
    defaults for a named set or a hand-written file) and the ``method`` the command uses."""

    params: sysid.Params
    label: str
    plant: sysid.Plant
    structure: ModelStructure
    method: str

    def used(self) -> ModelStructure:
        """The structure this command's results come from (the file's, with the method and
        plant used), for the result JSON."""
        return self.structure.replace(method=self.method, plant=self.plant.spec)

    def require_smoothing(self, command: str, flag: str = "--params") -> None:
        """Refuse a nonlinear structure whose Coulomb smoothing ε differs from the one
        ``command`` simulates with (:data:`sysid.COULOMB_SMOOTHING`)."""
        eps = self.structure.coulomb_smoothing
        if self.method == "ode" and eps != COULOMB_SMOOTHING:
            raise CommandError(f"{flag} {self.label}: its Coulomb smoothing {eps:g} rad/s "
                               f"differs from the {COULOMB_SMOOTHING:g} rad/s sysid {command} "
                               "simulates the nonlinear model with")


def parameters(source: str, overrides: list[str], *, flag: str = "--params",
               plant: str | None = None) -> tuple[sysid.Params, str, sysid.plants.Plant]:
    """The ``--params`` (or ``--init``) set with the ``--set`` overrides, a label, and the
    plant: ``plant`` (the ``--plant`` value) or the one the file records, else flexjoint;
    the set must give every parameter the plant reads (:func:`read_model` also gives the
    structure)."""
    model = read_model(source, overrides, flag=flag, plant=plant)
    return model.params, model.label, model.plant


def read_model(source: str, overrides: list[str], *, flag: str = "--params",
               plant: str | None = None, method: str | None = None,
               default_method: str = "zoh") -> Model:
    """:func:`parameters` and the structure: the method is ``method`` (the ``--method``
    value), else the one the file was fitted with, else ``default_method``. A ``method``
    that contradicts the file's is used, with one warning line on stderr naming both."""
    try:
        base, structure = read_params(source)
    except ParamsError as err:
        raise CommandError(f"{flag}: {err}") from None
    recorded = structure.plant if "plant" in structure.recorded else None
    try:
        chosen = get_plant(plant if plant is not None else recorded)
    except ArgumentError as err:
        where = "--plant" if plant is not None else f"{flag} {source}"
        raise CommandError(f"{where}: {err}") from None
    if plant is not None and recorded is not None and get_plant(recorded) != chosen:
        raise CommandError(f"--plant {plant}: {source} holds parameters of plant {recorded} "
                           "(leave --plant out to use it)")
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
    params, label = base, source
    if changes:
        try:
            merged = validate({**base.to_dict(), **changes}, source="--set")
            params = base.replace(**{name: merged[name] for name in changes})
        except ParamsError as err:
            raise CommandError(str(err)) from None
        label = f"{source} with " + ", ".join(f"{k}={v}" for k, v in given.items())
    try:
        chosen.check_params(params, source=f"{flag} {source}")
    except ParamsError as err:
        raise CommandError(str(err)) from None
    fitted = "method" in structure.recorded
    used = method if method is not None else structure.method if fitted else default_method
    if method is not None and fitted and method != structure.method:
        print(f"warning: --method {method}: {source} was fitted with "
              f"{structure.describe(params)}; using {method} as asked", file=sys.stderr,
              flush=True)
    return Model(params, label, chosen, structure.replace(delay=params.delay), used)


def structure_note(model: Model, what: str) -> None:
    """For a command that works on the linear model alone (``what`` says what): one line on
    stderr where the file was fitted with the nonlinear model, naming what is left out."""
    if model.structure.method == "ode" and "method" in model.structure.recorded:
        print(f"note: {model.label} was fitted with {model.structure.describe(model.params)}; "
              f"{what}", file=sys.stderr, flush=True)


def voltage(spec: str, n: int, dt: float, *, args: argparse.Namespace) -> np.ndarray:
    """The ``--input`` record of ``n`` samples at ``dt`` s."""
    if spec.startswith("file:"):
        return read_voltage_csv(spec[len("file:"):], n)
    try:
        return signals.from_spec(spec, n, dt, max_samples=max_samples(args))
    except signals.SignalError as err:
        raise CommandError(f"--input: {err}") from None


def read_voltage_csv(name: str, n: int) -> np.ndarray:
    """Column ``u`` of a CSV file with a header row; exactly ``n`` data rows, all finite."""
    where = f"--input file:{name}"
    if not name:
        raise CommandError(f"{where}: no file name after 'file:' (expected file:PATH.csv)")
    try:
        u = read_table(name, {"u": "u"}, max_rows=n).columns["u"]
    except RowLimitError:
        raise CommandError(f"{where}: has more than {n} data rows in column 'u', but "
                           f"round(duration/dt) = {n} are needed") from None
    except data.DataError as err:
        raise CommandError(f"--input: {err}") from None
    if len(u) != n:
        raise CommandError(f"{where}: has {len(u)} data rows in column 'u', but "
                           f"round(duration/dt) = {n} are needed")
    return u


def read_json_object(path: str, flag: str) -> dict:
    """The JSON object in the file ``path`` given with ``flag``; a :class:`CommandError`
    naming both where it cannot be read, is not UTF-8, not JSON or not an object."""
    try:
        text = limits.read_bounded(path).decode("utf-8")
    except limits.WorkLimitError as err:
        raise CommandError(f"{flag} {path}: not a JSON file ({err.limit / 2**20:g} MiB read "
                           "and more follows)") from None
    except OSError as err:
        raise CommandError(f"{flag} {path}: cannot read it ({err.strerror})") from None
    except UnicodeDecodeError:
        raise CommandError(f"{flag} {path}: not UTF-8 text") from None
    document = parse_json(text, where=f"{flag} {path}", error=sysid.ArgumentError,
                          argument=flag, expected="a JSON object")
    if not isinstance(document, dict):
        raise CommandError(f"{flag} {path}: not a JSON object")
    return document


def finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def grid_spreads(text: str) -> dict[str, float]:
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
