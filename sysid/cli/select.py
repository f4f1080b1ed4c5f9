"""``sysid select``: fit candidate structures and rank them on held-out records
(DIR/select.json, DIR/select.png, DIR/params.json of the chosen one)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

import sysid

from ..select import CRITERIA, DEFAULT_FIT_MARGIN, Candidate, check_candidates
from ._common import (
    SUSPECT_STATUS,
    CommandError,
    add_data_argument,
    add_log_arguments,
    add_output_options,
    add_params_arguments,
    commit_folder,
    json_text,
    max_samples,
    parameters,
    plan_folder,
    read_logs,
    warn_reversed_deflections,
)
from .fit import add_starts_argument, check_starts


def register(commands) -> None:
    sel = commands.add_parser(
        "select", help="fit candidate model structures and rank them on held-out logs",
        description="Fit each candidate structure to the DATA logs and rank them by open-loop "
        "FIT on the --validate logs (mean over logs and channels, from estimated initial "
        "states); among candidates within --fit-margin points of the best, the lowest "
        "information criterion wins. A log may be cropped as PATH@START:STOP (seconds; either "
        "side may be empty). Writes DIR/select.json, DIR/select.png (the best three on the "
        "validation logs) and DIR/params.json (the chosen fit, usable by --params/--init).",
    )
    sel.set_defaults(handler=run, prog=sel.prog)
    add_data_argument(sel, what="the estimation logs")
    sel.add_argument("--validate", nargs="+", required=True, metavar="DATA",
                     help="held-out logs the candidates are ranked on (same forms as DATA)")
    add_params_arguments(sel, flag="--init", what="the candidates' shared start")
    sel.add_argument("--candidates", required=True, metavar="SPEC[;SPEC…]",
                     help="';'-separated candidates, each 'PLANT [free=A,B,…] [delay=D|LO:HI] "
                     "[method=zoh|ode] [NAME=VALUE …]', e.g. 'flexjoint free=Ks,Jl,Km,Kt,Tc; "
                     "flexlink:2 free=Ks,Jl,Km,Kt,Tc,u0,gs,Ks2,Jl2,c2 delay=0:2'; the nonlinear "
                     "method is used where Tc is free")
    sel.add_argument("--criterion", choices=CRITERIA, default="aic",
                     help="information criterion on the estimation logs (default %(default)s)")
    sel.add_argument("--fit-margin", type=float, default=DEFAULT_FIT_MARGIN, metavar="PCT",
                     help="held-out FIT points within which the criterion decides (default "
                     "%(default)g)")
    sel.add_argument("--no-cross-check", action="store_true",
                     help="skip refitting each candidate on the validation logs (the check "
                     "that each mode's frequency is reproducible)")
    add_log_arguments(sel)
    add_starts_argument(sel)
    sel.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_output_options(sel, folder=True)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.fit_margin) and args.fit_margin >= 0):
        raise CommandError(f"--fit-margin must be a finite number >= 0, got {args.fit_margin:g}")
    params, label, _ = parameters(args.init, args.set, flag="--init")
    try:
        candidates = [Candidate.parse(text) for text in args.candidates.split(";")
                      if text.strip()]
    except sysid.ArgumentError as err:
        raise CommandError(f"--candidates: {err}") from None
    if not candidates:
        raise CommandError("--candidates: name at least one candidate")
    records = read_logs(args.data, args, flag="DATA")
    checks = read_logs(args.validate, args, flag="--validate")
    inputs = [str(r.metadata.get("source", "")) for r in [*records, *checks]]
    if args.init not in sysid.NAMED_SETS:
        inputs.append(args.init)
    target = plan_folder(args.out, "--out", force=args.force, command="select", inputs=inputs)
    limit = max_samples(args)
    check_starts(args.starts)
    try:  # every candidate, delay and start checked, and its work bounded, before any fit
        check_candidates(candidates, [*records, *checks], init=params, max_samples=limit,
                         starts=args.starts)
    except sysid.SysidError as err:
        raise CommandError(f"--candidates: {err}") from None
    warn_reversed_deflections([*records, *checks], [*args.data, *args.validate], params)
    print(f"selecting among {len(candidates)} candidate(s) on {len(records)} estimation and "
          f"{len(checks)} validation log(s) ...", flush=True)
    try:
        selection = sysid.select(records, candidates, init=params, validate=checks,
                                 criterion=args.criterion, fit_margin=args.fit_margin,
                                 cross_check=not args.no_cross_check, progress=_show_progress,
                                 max_samples=limit, starts=args.starts)
    except (ValueError, sysid.ArgumentError) as err:
        raise CommandError(str(err)) from None
    except sysid.FitError as err:
        raise CommandError(f"fit failed: {err}", status=1) from None
    print(selection_table(selection))
    _write(target, selection, records, checks, args, title=label)
    print(f"wrote {args.out}/select.json, select.png and params.json")
    reasons = _chosen_reasons(selection)
    if reasons:
        print(f"verdict: SUSPECT (the chosen candidate: {'; '.join(reasons)}); exit status "
              f"{SUSPECT_STATUS}")
        return SUSPECT_STATUS
    return 0


def _chosen_reasons(selection: sysid.Selection) -> list[str]:
    """Why the chosen candidate's fit is not to be trusted: its fit's suspect reasons (a
    fit that did not converge among them) and what was found unphysical under it."""
    best = selection.best
    return [*best.fit.suspect_reasons,
            *(r for r in best.unphysical if r not in best.fit.suspect_reasons)]


def selection_table(selection: sysid.Selection) -> str:
    """The ranked candidates, one line each, with what was found unphysical under them."""
    channels = list(selection.best.held_out)
    head = (f"{'rank':<5}{'candidate':<58}{'delay':>6}"
            + "".join(f"{'held-out ' + c:>17}" for c in channels)
            + "".join(f"{'from rest ' + c:>17}" for c in channels)
            + f"{selection.criterion.upper():>12}{'fit s':>8}")
    lines = [head]
    for rank, r in enumerate(selection.ranked, start=1):
        name = r.candidate.describe()
        name = name if len(name) <= 56 else name[:53] + "..."
        lines.append(f"{rank:<5}{name:<58}{r.delay:>6}"
                     + "".join(f"{r.held_out[c]:>16.1f}%" for c in channels)
                     + "".join(f"{r.held_out_from_rest[c]:>16.1f}%" for c in channels)
                     + f"{r.criteria[selection.criterion]:>12.5g}{r.seconds:>8.1f}")
        for finding in r.unphysical:
            lines.append(f"{'':5}unphysical: {finding}")
        if r.fit.start_spread is not None:
            lines.append(f"{'':5}{r.fit.start_spread.summary()}")
        for reason in r.fit.suspect_reasons:
            lines.append(f"{'':5}suspect: {reason}")
    best = selection.best
    lines.append(f"chosen: {best.candidate.describe()} (delay {best.delay})")
    for name in best.candidate.free:
        value = float(getattr(best.fit.params, name))
        ci = best.fit.ci95.get(name)
        interval = "no interval" if ci is None else f"95 % interval {ci[0]:.5g} … {ci[1]:.5g}"
        lines.append(f"  {name:<4} = {value:.5g}  ({interval})")
    return "\n".join(lines)


def _show_progress(report: sysid.Progress) -> None:
    """One line on stderr per LM iteration."""
    if report.stage == "lm":
        print(f"  {report.detail.get('candidate', '')}: LM {report.iteration:3d}: loss "
              f"{report.loss:.6g}", file=sys.stderr, flush=True)


def _write(target, selection, records, checks, args, *, title: str) -> None:
    from ..plots import plot_candidates

    best = selection.best
    structure = sysid.ModelStructure.of_fit(best.fit, method=best.method)  # the chosen one's
    reasons = _chosen_reasons(selection)
    document = {**selection.to_dict(), "structure": structure.to_dict(),
                "verdict": "suspect" if reasons else "ok", "reasons": reasons,
                "data": list(args.data), "validate": list(args.validate),
                "logs": [r.provenance() for r in records],
                "validation_logs": [r.provenance() for r in checks],
                "init": title, "sysid_version": sysid.__version__}

    def fill(folder: Path) -> None:
        (folder / "select.json").write_text(json_text(document))
        sysid.save_params(best.fit.params, folder / "params.json", structure=structure)
        shown = {}
        for rank, r in enumerate(selection.ranked[:3], start=1):
            plant = sysid.get_plant(r.candidate.plant)
            shown[f"{rank}. {r.candidate.plant}, {len(r.candidate.free)} free, d={r.delay} "
                  f"({r.score:.1f} %)"] = [
                np.stack([np.asarray(plant.outputs(r.fit.params, x))[:, plant.output_names.index(c)]
                          for c in plant.measured], axis=1) for x in r.validation.states]
        plot_candidates(checks, shown, folder / "select.png",
                        title="held-out logs: the best three candidates, open loop")

    commit_folder(target, fill)
