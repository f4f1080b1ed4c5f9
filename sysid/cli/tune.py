"""``sysid tune``: full-state feedback gains (and a shaper) by gradient descent, nominal or
robust over a parameter grid."""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

import sysid

from .. import control, limits
from ._common import (
    CommandError,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    check_positive,
    check_work,
    commit_files,
    json_and_plot_paths,
    json_writer,
    max_samples,
    parameters,
)


def register(commands) -> None:
    tun = commands.add_parser(
        "tune", help="tune full-state feedback gains (and a shaper) by gradient descent",
        description="Tune K of u = K (x_ref - x) for the fastest tip settling (2 %%) after a "
        "hub step, on the loop as the rig runs it (sampled, zero-order hold, clipped "
        "voltage), with max |alpha|, tip overshoot and a stability margin as constraints; "
        "with --robust, for every sample of a parameter grid at once. Prints the design "
        "against the LQR baseline (Q = diag(170, 50, 0.2, 2), R = 1 for the flexible joint; "
        "for flexlink:N 170 on theta, 50 on each alpha_i, 0.2 on theta_dot, 2 on each "
        "alpha_i_dot).",
    )
    tun.set_defaults(handler=run, prog=tun.prog)
    add_params_arguments(tun)
    add_plant_argument(tun)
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
    tun.add_argument("--tolerance", type=float, default=0.002, metavar="S",
                     help="stop the search once the shortest settling time is bracketed "
                     "within S seconds (default %(default)g s; e.g. 0.05 for a quick draft)")
    tun.add_argument("--velocity", choices=control.VELOCITIES, default="exact",
                     help="rates fed back: exact, or the rig's 50 Hz dirty derivative")
    tun.add_argument("--method", choices=control.METHODS, default="zoh",
                     help="zoh (default): design on the exact ZOH of the linear model; ode: "
                     "on the nonlinear model (gravity, hub Coulomb friction Tc; slower)")
    tun.add_argument("--json", metavar="FILE.json", help="write the design as JSON")
    tun.add_argument("--plot", metavar="FILE.png", help="write the closed-loop responses")
    add_output_options(tun)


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


def run(args: argparse.Namespace) -> int:
    from .. import shaping

    params, label, plant = parameters(args.params, args.set, plant=args.plant)
    if not (math.isfinite(args.step_deg) and args.step_deg != 0):
        raise CommandError(f"--step-deg must be a non-zero, finite number of degrees, got "
                           f"{args.step_deg:g}")
    check_positive(args.dt, "--dt", "seconds")
    check_positive(args.vmax, "--vmax", "volts")
    check_positive(args.max_alpha_deg, "--max-alpha-deg", "degrees")
    check_positive(args.max_overshoot_pct, "--max-overshoot-pct", "percent")
    check_positive(args.horizon, "--horizon", "seconds")
    check_positive(args.tolerance, "--tolerance", "seconds")
    if args.horizon < 20 * args.dt:
        raise CommandError(f"--horizon {args.horizon:g} s is shorter than 20 samples of --dt")
    spreads = _spreads(args.robust) if args.robust else None
    plants = 3 ** len(spreads) if spreads else 1
    if plants > limits.MAX_GRID_PLANTS:
        raise CommandError(f"--robust {args.robust}: a grid of 3^{len(spreads)} = {plants} "
                           f"plants is past the ceiling of {limits.MAX_GRID_PLANTS} (vary at "
                           f"most {int(math.log(limits.MAX_GRID_PLANTS, 3))} parameters)")
    states = plant.n_states + (0 if args.velocity == "exact"  # + the dirty derivative's
                               else 2 * len(plant.measured))  # filter states
    check_work(args.horizon / args.dt * plants * states, args=args,
               argument="--horizon, --dt or --robust",
               what=f"a {args.horizon:g} s loop at {args.dt:g} s over {plants} plant(s)")
    targets, json_path, plot_path = json_and_plot_paths(args, "tune")

    try:
        samples = control.grid_samples(params, spreads) if spreads else None
    except sysid.ArgumentError as err:
        raise CommandError(f"--robust {args.robust}: {err}") from None
    k_lqr = control.lqr(params, plant=plant)
    shaper = None
    if args.shaper != "none":
        try:
            wn, zeta = control.loop_mode(params, k_lqr, plant=plant)
        except ValueError as err:
            raise CommandError(f"--shaper {args.shaper}: {err} (use --shaper none)",
                               status=1) from None
        make = {"zv": shaping.zv, "zvd": shaping.zvd, "ei": shaping.ei,
                "robust": shaping.zv}[args.shaper]
        shaper = make(wn, zeta)
    step = math.radians(args.step_deg)

    def show(report: sysid.Progress) -> None:
        print(f"  {report.message}", file=sys.stderr, flush=True)

    where = f"over the {plants} samples of {args.robust}" if spreads else "on the nominal model"
    structure = "" if plant.spec == "flexjoint" else f" ({plant.spec})"
    print(f"tuning {label}{structure} {where}: {args.step_deg:g} deg step, dt = {args.dt:g} s, "
          f"|u| <= {args.vmax:g} V, |alpha| <= {args.max_alpha_deg:g} deg, overshoot <= "
          f"{args.max_overshoot_pct:g} %", file=sys.stderr, flush=True)
    try:
        result = control.tune(params, plant=plant, samples=samples, step=step, dt=args.dt,
                              vmax=args.vmax, horizon=args.horizon,
                              max_alpha_deg=args.max_alpha_deg,
                              max_overshoot_pct=args.max_overshoot_pct,
                              tolerance=args.tolerance, velocity=args.velocity,
                              method=args.method, shaper=shaper,
                              co_design=args.shaper == "robust", progress=show,
                              max_samples=max_samples(args))
    except sysid.SimulationError as err:
        raise CommandError(f"closed-loop simulation failed: {err}", status=1) from None

    base_label = "LQR" if shaper is None else "LQR + " + ("zv" if args.shaper == "robust"
                                                          else args.shaper)
    _print_tuning(result, spreads is not None, base_label)
    document = result.to_dict(params=label, robust=spreads)
    writers = {} if json_path is None else {json_path: json_writer(document)}
    if plot_path is not None:
        from ..plots import plot_closed_loop

        evaluate = samples if samples is not None else params
        loops = {
            name: control.closed_loop(
                evaluate, gains,
                control.step_reference(step, args.horizon, args.dt, shaper=sh,
                                       max_samples=max_samples(args), plant=plant),
                plant=plant, dt=args.dt, vmax=args.vmax, velocity=args.velocity,
                method=args.method)
            for name, gains, sh in (("LQR", result.baseline_gains, shaper),
                                    ("tuned", result.gains, result.shaper))}
        writers[plot_path] = lambda tmp: plot_closed_loop(
            loops, tmp, title=f"{label}: {args.step_deg:g} deg step, {where}")
    commit_files(targets, writers)
    written = [str(path) for path in writers]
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

