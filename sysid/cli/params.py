"""``sysid params``: a starting parameter set from rig constants (PATH.json)."""

from __future__ import annotations

import argparse

import sysid

from ..rig import derivation_table, from_rig
from ._common import (
    CommandError,
    add_output_options,
    add_plant_argument,
    commit_files,
    file_targets,
    parameters,
    plan_file,
)

_CONSTANTS = (
    ("--hub-inertia", "hub_inertia", "KG_M2", "hub inertia Jh [kg m^2]"),
    ("--arm-mass", "arm_mass", "KG", "mass of the (uniform) arm [kg]"),
    ("--arm-length", "arm_length", "M", "length of the arm from the hinge [m]"),
    ("--tip-mass", "tip_mass", "KG", "point mass at the arm's tip [kg] (default 0)"),
    ("--Rm", "Rm", "OHM", "armature resistance [ohm]"),
    ("--Kg", "Kg", "RATIO", "gear ratio"),
    ("--Km", "Km", "V_S_PER_RAD", "back-emf constant [V s/rad]"),
    ("--Kt", "Kt", "N_M_PER_A", "torque constant [N m/A] (default: Km)"),
    ("--eta-g", "eta_g", "FRACTION", "gearbox efficiency"),
    ("--eta-m", "eta_m", "FRACTION", "motor efficiency"),
    ("--mode-hz", "mode_hz", "HZ", "measured hub-held frequency of the arm mode [Hz] (gives Ks)"),
)


def register(commands) -> None:
    cmd = commands.add_parser(
        "params", help="build a starting parameter set from rig constants",
        description="Start from --base (a named set or a parameter file, with --set "
        "overrides), put in the rig constants given, derive Jl, m, h from the arm's mass and "
        "length and a tip mass, Kt from Km, and Ks from a measured hub-held mode frequency; "
        "print what was derived from what and write PATH.json (usable by --init/--params).",
    )
    cmd.set_defaults(handler=run, prog=cmd.prog)
    cmd.add_argument("--base", default="quanser2010", metavar="SET|PATH.json",
                     help="the set the rest is taken from (default %(default)s)")
    cmd.add_argument("--set", action="append", default=[], metavar="NAME=VALUE[,NAME=VALUE]",
                     help="override parameters of the base (SI)")
    add_plant_argument(cmd)
    for flag, dest, metavar, text in _CONSTANTS:
        cmd.add_argument(flag, dest=dest, type=float, metavar=metavar, help=text)
    plane = cmd.add_mutually_exclusive_group()
    plane.add_argument("--vertical", dest="vertical", action="store_const", const=True,
                       help="the link hangs in a vertical plane (g = 9.81)")
    plane.add_argument("--horizontal", dest="vertical", action="store_const", const=False,
                       help="the arm turns in a horizontal plane (g = 0)")
    cmd.add_argument("--out", required=True, metavar="PATH.json", help="the parameter file")
    add_output_options(cmd)


def run(args: argparse.Namespace) -> int:
    base, label, plant = parameters(args.base, args.set, flag="--base", plant=args.plant)
    constants = {dest: getattr(args, dest) for _, dest, _, _ in _CONSTANTS
                 if getattr(args, dest) is not None}
    try:
        params, steps = from_rig(base, vertical=args.vertical, **constants)
        plant.check_params(params, source="the derived set")
        sysid.params.validate(params.to_dict(), source="the derived set")
    except sysid.SysidError as err:
        raise CommandError(str(err)) from None
    targets = file_targets("params")
    inputs = [] if args.base in sysid.NAMED_SETS else [args.base]
    out = plan_file(targets, args.out, "--out", force=args.force, inputs=inputs)
    commit_files(targets, {out: lambda tmp: sysid.save_params(params, tmp, overwrite=True,
                                                               plant=plant.spec)})
    print(f"from {label}:")
    print(derivation_table(steps) if steps else "(no rig constants given: the base as it is)")
    print(f"wrote {args.out} ({plant.spec})")
    return 0
