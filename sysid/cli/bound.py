"""``sysid bound``: the shortest tip settling time any input within ±vmax can reach
(:func:`sysid.control.time_bound`), for one plant or one input shared by a parameter grid."""

from __future__ import annotations

import argparse
import math
import sys

import sysid

from .. import control, limits
from ..control._bound import lp_entries
from ._common import (
    CommandError,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    check_positive,
    check_work,
    commit_files,
    grid_spreads,
    json_and_plot_paths,
    json_writer,
    max_samples,
    read_model,
    structure_note,
)


def register(commands) -> None:
    cmd = commands.add_parser(
        "bound", help="the shortest settling time any input can reach (a linear program)",
        description="The least time T from which some voltage sequence within +-vmax keeps "
        "the tip within the band of a hub step, with the tip's overshoot and |alpha| limited "
        "throughout, on the sampled linear plant (exact ZOH, the parameters' delay and "
        "bias): the yardstick for any feedback design. With --robust, one input shared by "
        "every plant of the grid. Solved as linear programs by HiGHS.")
    cmd.set_defaults(handler=run, prog=cmd.prog)
    add_params_arguments(cmd)
    add_plant_argument(cmd)
    add_move_arguments(cmd)
    cmd.add_argument("--band-pct", type=float, default=2.0, metavar="PCT",
                     help="settling band, in %% of the step (default %(default)g)")
    cmd.add_argument("--no-alpha-limit", action="store_true",
                     help="drop the |alpha| limit (the bound of the rigid move)")
    cmd.add_argument("--input-horizon", type=float, default=0.5, metavar="S",
                     help="seconds of free input before it is held (default %(default)g; "
                     "doubled while the bound lies past 80 %% of it)")
    cmd.add_argument("--json", metavar="FILE.json",
                     help="write the bound and its input sequence as JSON")
    add_output_options(cmd)
    cmd.set_defaults(plot=None)


def add_move_arguments(cmd: argparse.ArgumentParser) -> None:
    """The move and its limits, which ``bound`` shares with ``tune``."""
    cmd.add_argument("--step-deg", type=float, default=20.0, metavar="DEG",
                     help="hub reference step in degrees (default %(default)g)")
    cmd.add_argument("--dt", type=float, default=0.002, metavar="S",
                     help="controller sample time (default %(default)g s)")
    cmd.add_argument("--vmax", type=float, default=10.0, metavar="VOLTS",
                     help="voltage limit (default %(default)g V)")
    cmd.add_argument("--robust", metavar="NAME=FRACTION[,NAME=FRACTION]",
                     help="every parameter anywhere within +-FRACTION of its value (the 3^n "
                     "grid {1-f, 1, 1+f}), e.g. Ks=0.2,Jl=0.2")
    cmd.add_argument("--max-alpha-deg", type=float, default=3.0, metavar="DEG",
                     help="limit on max |alpha| (default %(default)g deg)")
    cmd.add_argument("--max-overshoot-pct", type=float, default=2.0, metavar="PCT",
                     help="limit on the tip overshoot (default %(default)g %%)")


def check_move(args: argparse.Namespace) -> tuple[float, dict | None]:
    """The checked step [rad] and grid spreads (None without --robust) of the move."""
    if not (math.isfinite(args.step_deg) and args.step_deg != 0):
        raise CommandError(f"--step-deg must be a non-zero, finite number of degrees, got "
                           f"{args.step_deg:g}")
    check_positive(args.dt, "--dt", "seconds")
    check_positive(args.vmax, "--vmax", "volts")
    check_positive(args.max_alpha_deg, "--max-alpha-deg", "degrees")
    check_positive(args.max_overshoot_pct, "--max-overshoot-pct", "percent")
    spreads = grid_spreads(args.robust) if args.robust else None
    plants = 3 ** len(spreads) if spreads else 1
    if plants > limits.MAX_GRID_PLANTS:
        raise CommandError(f"--robust {args.robust}: a grid of 3^{len(spreads)} = {plants} "
                           f"plants is past the ceiling of {limits.MAX_GRID_PLANTS} (vary at "
                           f"most {int(math.log(limits.MAX_GRID_PLANTS, 3))} parameters)")
    return math.radians(args.step_deg), spreads


def grid(params, spreads: dict | None, flag_text: str | None):
    """The grid samples of ``--robust`` (None without it)."""
    if not spreads:
        return None
    try:
        return control.grid_samples(params, spreads)
    except sysid.ArgumentError as err:
        raise CommandError(f"--robust {flag_text}: {err}") from None


def run(args: argparse.Namespace) -> int:
    model = read_model(args.params, args.set, plant=args.plant)
    params, label, plant = model.params, model.label, model.plant
    step, spreads = check_move(args)
    check_positive(args.band_pct, "--band-pct", "percent")
    if args.band_pct >= 100:
        raise CommandError(f"--band-pct must be below 100, got {args.band_pct:g}")
    check_positive(args.input_horizon, "--input-horizon", "seconds")
    if args.input_horizon < 10 * args.dt:
        raise CommandError(f"--input-horizon {args.input_horizon:g} s is shorter than 10 "
                           f"samples of --dt")
    plants = 3 ** len(spreads) if spreads else 1
    entries = lp_entries(plants, dt=args.dt, max_input_horizon=max(2.0, args.input_horizon),
                         tail=1.0, delay=int(params.delay), alpha=not args.no_alpha_limit)
    check_work(entries, args=args, argument="--dt, --input-horizon or --robust",
               what=f"a time bound over {plants} plant(s) at {args.dt:g} s",
               unit="LP matrix entries")
    targets, json_path, _ = json_and_plot_paths(args, "bound")
    structure_note(model, "the bound is on the linear plant, which leaves out the hub Coulomb "
                   "friction")
    samples = grid(params, spreads, args.robust)
    where = (f"one input for the {3 ** len(spreads)} plants of {args.robust}" if spreads
             else "the nominal model")
    print(f"bounding {label} ({plant.spec}), {where}: {args.step_deg:g} deg step, dt = "
          f"{args.dt:g} s, |u| <= {args.vmax:g} V, band {args.band_pct:g} %, overshoot <= "
          f"{args.max_overshoot_pct:g} %, "
          + ("no |alpha| limit" if args.no_alpha_limit else
             f"|alpha| <= {args.max_alpha_deg:g} deg"), file=sys.stderr, flush=True)
    try:
        result = control.time_bound(
            params if samples is None else samples, plant=plant, step=step, dt=args.dt,
            vmax=args.vmax, band=args.band_pct / 100,
            max_overshoot=args.max_overshoot_pct / 100,
            max_alpha=None if args.no_alpha_limit else math.radians(args.max_alpha_deg),
            input_horizon=args.input_horizon,
            max_input_horizon=max(2.0, args.input_horizon), max_samples=max_samples(args))
    except sysid.WorkLimitError as err:
        raise CommandError(str(err)) from None
    except sysid.ArgumentError as err:
        raise CommandError(f"--params {args.params}: {err}") from None
    except sysid.ShapingError as err:
        raise CommandError(str(err), status=1) from None
    print(describe(result))
    document = dict(result.to_dict(), params=label, robust=spreads,
                    structure=model.structure.replace(method="zoh").to_dict(),
                    sysid_version=sysid.__version__)
    writers = {} if json_path is None else {json_path: json_writer(document)}
    commit_files(targets, writers)
    if writers:
        print("wrote " + " and ".join(str(path) for path in writers))
    return 0 if math.isfinite(result.settling_s) else 1


def describe(result: control.TimeBound, label: str = "bound") -> str:
    """One line: the bound (called ``label``), or why there is none."""
    if not math.isfinite(result.settling_s):
        return (f"  no input within +-{result.vmax:g} V settles within a "
                f"{result.input_horizon_s:g} s input horizon ({result.solves} LPs, "
                f"{result.seconds:.1f} s)")
    return (f"  {label}: {result.settling_s:.3f} s over {result.plants} plant(s) (input checked "
            f"to {result.checked_to_s:g} s; {result.solves} LPs in {result.seconds:.1f} s)")
