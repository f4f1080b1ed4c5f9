"""``sysid demo``: identify -> shape -> tune on a shipped log, with figures and a report."""

from __future__ import annotations

import argparse
from pathlib import Path

import sysid

from ._common import CommandError, add_output_options, commit_folder, plan_folder


def register(commands) -> None:
    dem = commands.add_parser(
        "demo", help="identify -> shape -> tune on a shipped log, with a report",
        description="On the shipped synthetic log data/quanser2010_prbs.csv: fit Ks, Jl, Km, "
        "Kt from a start 30-50 %% off (intervals, validation on a second log), design an "
        "open-loop shaper robust to +-20 %% in Ks and Jl and judge it by the motion of a "
        "bang-bang move, tune feedback gains with a co-designed reference shaper for the "
        "worst case over that grid, check the result on the nonlinear plant with the rig's "
        "filtered velocities, and write figures, report.md and result.json to --out.",
    )
    dem.set_defaults(handler=run, prog=dem.prog)
    dem.add_argument("--out", default="sysid-demo", metavar="DIR",
                     help="output folder (default %(default)s)")
    add_output_options(dem, folder=True)


def run(args: argparse.Namespace) -> int:
    from .. import demo

    target = plan_folder(args.out, "--out", force=args.force, command="demo")
    try:
        result = commit_folder(target, lambda staging: demo.run(
            staging, progress=lambda report: print(report.message, flush=True),
            label=args.out))
    except FileNotFoundError as err:
        raise CommandError(str(err), status=1) from None
    except sysid.SimulationError as err:
        raise CommandError(f"simulation failed: {err}", status=1) from None
    out = Path(args.out)
    print(f"done in {result['seconds']:.0f} s: {out}/report.md, result.json and "
          f"{len(list(out.glob('*.png')))} figures")
    return 0
