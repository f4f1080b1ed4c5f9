"""``sysid fit``: the free parameters from logged records, with intervals, a verdict and an
output folder (result.json, params.json, fit.png)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

import sysid

from .. import data, fit_checks
from ..covariance import CI_METHODS
from ..folds import check_folds, fold_pieces
from ..identify import check_fit
from ..simulate import METHODS
from ._common import (
    SUSPECT_STATUS,
    CommandError,
    add_data_argument,
    add_log_arguments,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    commit_folder,
    fit_cells,
    json_text,
    max_samples,
    plan_folder,
    preload_plotting,
    read_logs,
    read_model,
    warn_reversed_deflections,
)


def register(commands) -> None:
    fit = commands.add_parser(
        "fit", help="fit the physical parameters to logged records, with uncertainty",
        description="Fit the free parameters (default Ks,Jl,Km,Kt: identifiable with Jh, Beq, "
        "Kg, Rm and the efficiencies fixed, MODEL.md section 7) to one or more logs sharing "
        "them; each log's initial state is estimated. Writes DIR/result.json, DIR/params.json "
        "(usable by --params/--init) and DIR/fit.png.",
    )
    fit.set_defaults(handler=run, prog=fit.prog)
    add_data_argument(fit, what="the logs to fit")
    add_params_arguments(fit, flag="--init", what="the starting parameters")
    add_plant_argument(fit)
    fit.add_argument("--free", default=",".join(sysid.DEFAULT_FREE), metavar="NAMES",
                     help="comma-separated free parameters (default %(default)s)")
    add_log_arguments(fit)
    fit.add_argument("--tie", action="append", default=[], metavar="NAME=FREE[,NAME=FREE]",
                     help="make a parameter equal a free one throughout the fit, e.g. Kt=Km "
                     "(one unknown for both)")
    fit.add_argument("--method", choices=METHODS, default=None,
                     help="zoh: linear model; ode: nonlinear model (gravity, friction); "
                     "default: the method a params.json given as --init was fitted with, "
                     "else zoh")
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
    fit.add_argument("--ci", choices=CI_METHODS, default="auto",
                     help="covariance behind the intervals: white (white residuals), hac "
                     "(coloured residuals: Newey-West, prewhitened), bootstrap (200 "
                     "moving-block resamples, refitted) or auto (default: hac when the "
                     "residuals of some log are not white)")
    fit.add_argument("--criterion", choices=("oe", "pem"), default="oe",
                     help="what the fit minimises: oe (default: the simulation error, for "
                     "open-loop logs) or pem (the one-step prediction error of a Kalman "
                     "predictor whose gain is estimated too: consistent for logs taken in "
                     "closed loop; with --method ode the constant-gain extended predictor "
                     "of the nonlinear model)")
    fit.add_argument("--folds", type=int, metavar="K",
                     help="refit on K contiguous blocks of the log (each log alone when there "
                     "are several) and flag a model error when they disagree beyond their "
                     "intervals")
    add_starts_argument(fit)
    fit.add_argument("--out", required=True, metavar="DIR", help="output folder")
    fit.add_argument("--min-fit", type=float, default=fit_checks.SUSPECT_FIT_PERCENT, metavar="PCT",
                     help="a channel whose FIT %% is below this marks the result suspect "
                     "(exit status 3; default %(default)g)")
    add_output_options(fit, folder=True)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.min_fit) and args.min_fit <= 100):
        raise CommandError(f"--min-fit must be a FIT percentage <= 100, got {args.min_fit:g}")
    check_starts(args.starts)
    model = read_model(args.init, args.set, flag="--init", plant=args.plant, method=args.method)
    params, label, plant = model.params, model.label, model.plant
    args.method = model.method
    free = tuple(name.strip() for name in args.free.split(",") if name.strip())
    unknown = [name for name in free if name not in sysid.PARAM_NAMES]
    if unknown or not free:
        raise CommandError(f"--free {args.free!r}: unknown parameter {unknown[0]!r}"
                           if unknown else "--free: name at least one parameter")
    preload_plotting()
    records = read_logs(args.data, args, flag="DATA")
    checks = read_logs(args.validate, args, flag="--validate")
    sources = [str(r.metadata.get("source", text)) for r, text in
               zip([*records, *checks], [*args.data, *args.validate], strict=True)]
    inputs = [*sources, *([args.init] if args.init not in sysid.NAMED_SETS else [])]
    inputs += [str(data.sidecar_path(p)) for p in sources]
    target = plan_folder(args.out, "--out", force=args.force, command="fit", inputs=inputs)
    bounds = _bounds(args.bounds, free) if args.bounds else None
    ties = _ties(args.tie)
    if args.segment is not None and not (math.isfinite(args.segment) and args.segment > 0):
        raise CommandError(f"--segment must be a positive number of seconds, got {args.segment:g}")
    if not (math.isfinite(args.continuity) and args.continuity >= 0):
        raise CommandError(f"--continuity must be a finite weight >= 0, got {args.continuity:g}")
    samples = sum(len(r.t) for r in records)
    if args.folds is not None:  # each fold long enough, named by the flag, before any work
        try:
            check_folds(args.folds, records, name="--folds")
            fit_checks.check_records(fold_pieces(records, args.folds), params, free=free,
                                     segment_duration=args.segment, plant=plant,
                                     max_samples=max_samples(args))
        except sysid.SysidError as err:
            message = str(err)
            raise CommandError(message if message.startswith("--folds") else
                               f"--folds {args.folds}: the {args.folds} folds: {message}") from None
    try:  # every check of the fit before any work
        check_fit(records, params, free=free, bounds=bounds, ties=ties, method=args.method,
                  plant=plant, segment_duration=args.segment, continuity_weight=args.continuity,
                  max_samples=max_samples(args), ci=args.ci, folds=args.folds,
                  criterion=args.criterion, starts=args.starts)
    except sysid.SysidError as err:
        raise CommandError(str(err)) from None
    warn_reversed_deflections([*records, *checks], [*args.data, *args.validate], params)
    print(f"fitting {', '.join(free)} to {len(records)} record(s), {samples} samples "
          f"({args.method}) ...", flush=True)
    try:
        result = sysid.fit(records, params, free=free, bounds=bounds, ties=ties,
                           method=args.method,
                           segment_duration=args.segment, continuity_weight=args.continuity,
                           min_fit_percent=args.min_fit, plant=plant,
                           progress=_show_progress, ci=args.ci, folds=args.folds,
                           criterion=args.criterion, starts=args.starts)
        comparison = (sysid.compare(checks, result.params, method=args.method, plant=plant)
                      if checks else None)
    except ValueError as err:
        raise CommandError(str(err)) from None
    except sysid.FitError as err:
        raise CommandError(f"fit failed: {err}", status=1) from None
    validation = None
    if comparison is not None:
        validation = {c: float(np.mean([f[c] for f in comparison.fit_percent]))
                      for c in plant.measured}
    truth = _sidecar_truth(records)
    print(_fit_table(result, truth))
    for follower, leader in sorted(ties.items()):
        print(f"{follower:<10} {float(getattr(result.params, follower)):13.6g} (tied to {leader})")
    _print_fit_summary(result, validation)
    print_starts(result)
    if comparison is not None and len(checks) > 1:
        for text, scores in zip(args.validate, comparison.fit_percent, strict=True):
            print(f"  validation {text}: {fit_cells(scores)}")
    for line in fit_checks.start_offsets(result, records, plant=plant):
        print(f"warning: {line}")
    _write_fit(target, result, records, checks, comparison, validation, args, title=label,
               plant=plant)
    print(f"wrote {args.out}/result.json, params.json and fit.png")
    reasons = list(result.suspect_reasons)
    if reasons:
        print(f"verdict: SUSPECT ({'; '.join(reasons)}); exit status {SUSPECT_STATUS}")
        return SUSPECT_STATUS
    return 0


def structure_of(result, args) -> sysid.ModelStructure:
    """The structure the fit chose (written into result.json and params.json)."""
    return sysid.ModelStructure.of_fit(result, method=args.method, ties=_ties(args.tie))
def add_starts_argument(command) -> None:
    """``--starts N``: the seeded starts each fit screens (sysid.starts)."""
    from ..starts import DEFAULT_STARTS

    command.add_argument("--starts", type=int, default=DEFAULT_STARTS, metavar="N",
                         help="fit N starts at once (the given one, one from the data's mode "
                         "frequency, seeded ones within x1/2 .. x2) and continue from the "
                         "best; starts that reach other optima with similar losses make the "
                         "result suspect (default %(default)s; 1: the given start alone)")


def check_starts(value: int) -> None:
    """Refuse a ``--starts`` outside 1 … MAX_STARTS."""
    from ..identify import MAX_STARTS

    if not 1 <= value <= MAX_STARTS:
        raise CommandError(f"--starts must be a whole number in 1 … {MAX_STARTS}, got {value} "
                           "(1 fits from the given start alone)")


def print_starts(result) -> None:
    """The schema starts used and the one-line summary of the start screening."""
    for name, value in result.schema_starts.items():
        print(f"note: {name} was freed at 0, which its scale cannot leave; it started from "
              f"{value:g} {sysid.PARAM_UNITS[name]} (sysid.params.FREE_STARTS)")
    if result.start_spread is not None:
        print(result.start_spread.summary())


def _show_progress(report: sysid.Progress) -> None:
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


def _ties(items: list[str]) -> dict[str, str]:
    ties: dict[str, str] = {}
    for item in (part for text in items for part in text.split(",") if part.strip()):
        follower, sep, leader = (piece.strip() for piece in item.partition("="))
        if not sep or not follower or not leader:
            raise CommandError(f"--tie {item!r}: expected NAME=FREE, e.g. Kt=Km")
        if follower in ties:
            raise CommandError(f"--tie: {follower!r} is tied twice")
        ties[follower] = leader
    return ties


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
    fits = "; ".join(fit_cells(f) for f in result.fit_percent)
    print(f"FIT: {fits}" + (f" | validation: {fit_cells(validation)}" if validation else ""))
    status = "converged" if result.converged else "NOT converged"
    print(f"{status} after {result.iterations} Levenberg-Marquardt iterations, "
          f"loss {result.loss:.6g}")
    for name in result.at_bound:
        print(f"warning: {name} ended at its bound; no interval is given for it")
    residuals = "innovations" if result.criterion == "pem" else "residuals"
    if result.criterion == "pem":
        spread = "; ".join(", ".join(f"{c} {math.degrees(v):.3g} deg" for c, v in r.items())
                           for r in result.innovation_std)
        predicted = "; ".join(fit_cells(f) for f in result.prediction_fit_percent)
        print(f"prediction error: one-step FIT {predicted}; rms innovations {spread} "
              "(predictor gain L in result.json)")
    for i, fit_white in enumerate(result.whiteness):
        coloured = [c for c, test in fit_white.items() if not test.white]
        if coloured:
            print(f"note: record {i + 1}: the {residuals} of {' and '.join(coloured)} are "
                  "not white (Ljung-Box, 1 %): the model leaves structure in the data")
    effective = "; ".join(", ".join(f"{c} {n:.0f}" for c, n in record.items())
                          for record in result.effective_samples)
    basis = {"hac": "HAC (coloured residuals; Newey-West, prewhitened)",
             "bootstrap": f"moving-block bootstrap ({result.bootstrap_samples} resamples, "
                          f"blocks of {', '.join(map(str, result.bootstrap_block_length))} "
                          "samples)"}.get(result.ci_method, "white residuals")
    print(f"intervals: {basis}; effective samples per channel: {effective}")
    if result.folds is not None:
        print(result.folds.summary())
    for combo in result.identifiability.unidentifiable:
        product = " · ".join(f"{k}^{v:g}" for k, v in combo.items())
        print(f"warning: the data cannot determine {product}: fix one of "
              f"{', '.join(combo)} (no interval is given for them)")


def _write_fit(target, result, records, checks, comparison, validation, args, *, title: str,
               plant) -> None:
    """Write the three files into a fresh folder beside ``--out``, then swap it in."""
    from ..plots import plot_fit

    structure = structure_of(result, args)
    document = {
        **result.to_dict(),
        "structure": structure.to_dict(),
        "validation_fit_percent": validation,
        "validation_fit_percent_per_log": (None if comparison is None
                                           else list(comparison.fit_percent)),
        "data": [str(p) for p in args.data], "validate": [str(p) for p in args.validate],
        "logs": [r.provenance() for r in records],
        "validation_logs": [r.provenance() for r in checks],
        "method": args.method, "min_fit_percent": args.min_fit,
        "ties": _ties(args.tie),
        "sysid_version": sysid.__version__,
    }

    def fill(folder: Path) -> None:
        (folder / "result.json").write_text(json_text(document))
        sysid.save_params(result.params, folder / "params.json", structure=structure)
        states = [*result.states, *([] if comparison is None else comparison.states)]
        predicted = [np.asarray(plant.outputs(result.params, x)) for x in states]
        plot_fit([*records, *checks], predicted, folder / "fit.png", title=f"fit from {title}",
                 held_out=len(checks))

    commit_folder(target, fill)
