"""``sysid tune``: full-state feedback gains (and a shaper) by gradient descent, nominal or
robust over a parameter grid."""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

import sysid

from .. import control
from ._common import (
    SUSPECT_STATUS,
    CommandError,
    add_method_argument,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    check_positive,
    check_work,
    commit_files,
    json_and_plot_paths,
    json_writer,
    max_samples,
    read_model,
)
from .bound import add_move_arguments, check_move, describe, grid


def register(commands) -> None:
    tun = commands.add_parser(
        "tune", help="tune full-state feedback gains (and a shaper) by gradient descent",
        description="Tune K of u = K (x_ref - x) for the fastest tip settling (2 %%) after a "
        "hub step, on the loop as the rig runs it (sampled, zero-order hold, clipped "
        "voltage), with max |alpha|, tip overshoot and a stability margin as constraints; "
        "with --robust, for every sample of a parameter grid at once. Prints the design "
        "against the LQR baseline (Q = diag(170, 50, 0.2, 2), R = 1 for the flexible joint; "
        "for flexlink:N 170 on theta, 50 on each alpha_i, 0.2 on theta_dot, 2 on each "
        "alpha_i_dot). Exit status 3 when the design misses a constraint (the JSON's "
        "\"verdict\" \"infeasible\" and \"reasons\" name each and by how much).",
    )
    tun.set_defaults(handler=run, prog=tun.prog)
    add_params_arguments(tun)
    add_plant_argument(tun)
    add_move_arguments(tun)
    tun.add_argument("--shaper", choices=("none", "zv", "zvd", "ei", "robust"), default="none",
                     help="shape the reference: zv/zvd/ei on the LQR loop's oscillatory mode, "
                     "held while K is tuned; robust: a shaper co-designed with K (default "
                     "none)")
    tun.add_argument("--horizon", type=float, default=1.5, metavar="S",
                     help="simulated time after the step (default %(default)g s)")
    tun.add_argument("--tolerance", type=float, default=0.002, metavar="S",
                     help="stop the search once the shortest settling time is bracketed "
                     "within S seconds (default %(default)g s; e.g. 0.05 for a quick draft)")
    tun.add_argument("--velocity", choices=control.VELOCITIES, default="exact",
                     help="rates fed back: exact, or the rig's 50 Hz dirty derivative")
    add_method_argument(tun, "zoh: design on the exact ZOH of the linear model; ode: on "
                        "the nonlinear model (gravity, hub Coulomb friction Tc; slower)")
    tun.add_argument("--integral", action="store_true",
                     help="add integral action on the hub error (gain Ki, anti-windup by "
                     "conditional integration), tuned with K: for hub friction (--method ode) "
                     "or a voltage bias); it runs within --integral-zone-deg of the reference")
    tun.add_argument("--integral-zone-deg", type=float, default=1.0, metavar="DEG",
                     help="with --integral: the hub error within which the integral runs "
                     "(default %(default)g deg)")
    tun.add_argument("--feedforward", action="store_true",
                     help="two degrees of freedom: u = u_ff + K (x_ref - x), the feedforward "
                     "u_ff tuned with K from the time bound's input, x_ref the nominal "
                     "model's response to it (JSON u_ff, x_ref); not with --shaper")
    tun.add_argument("--no-bound", action="store_true",
                     help="skip the time bound (sysid bound) the design is measured against")
    tun.add_argument("--json", metavar="FILE.json", help="write the design as JSON")
    tun.add_argument("--plot", metavar="FILE.png", help="write the closed-loop responses")
    add_output_options(tun)


def run(args: argparse.Namespace) -> int:
    from .. import shaping

    model = read_model(args.params, args.set, plant=args.plant, method=args.method)
    model.require_smoothing("tune")
    params, label, plant, method = model.params, model.label, model.plant, model.method
    step, spreads = check_move(args)
    check_positive(args.horizon, "--horizon", "seconds")
    check_positive(args.integral_zone_deg, "--integral-zone-deg", "degrees")
    check_positive(args.tolerance, "--tolerance", "seconds")
    if args.horizon < 20 * args.dt:
        raise CommandError(f"--horizon {args.horizon:g} s is shorter than 20 samples of --dt")
    plants = 3 ** len(spreads) if spreads else 1
    states = plant.n_states + (0 if args.velocity == "exact"  # + the dirty derivative's
                               else 2 * len(plant.measured))  # filter states
    check_work(args.horizon / args.dt * plants * states, args=args,
               argument="--horizon, --dt or --robust",
               what=f"a {args.horizon:g} s loop at {args.dt:g} s over {plants} plant(s)")
    targets, json_path, plot_path = json_and_plot_paths(args, "tune")

    samples = grid(params, spreads, args.robust)
    k_lqr = control.lqr(params, plant=plant)
    shaper = None
    if args.feedforward and args.shaper != "none":
        raise CommandError("--feedforward replaces the reference shaper: drop --shaper")
    if args.shaper != "none":
        try:
            wn, zeta = control.loop_mode(params, k_lqr, plant=plant)
        except ValueError as err:
            raise CommandError(f"--shaper {args.shaper}: {err} (use --shaper none)",
                               status=1) from None
        make = {"zv": shaping.zv, "zvd": shaping.zvd, "ei": shaping.ei,
                "robust": shaping.zv}[args.shaper]
        shaper = make(wn, zeta)

    shown = []

    def show(report: sysid.Progress) -> None:  # once per change, not once per solve
        if not shown or report.message != shown[-1]:
            shown.append(report.message)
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
                              method=method, shaper=shaper,
                              co_design=args.shaper == "robust", integral=args.integral,
                              integral_zone=math.radians(args.integral_zone_deg),
                              feedforward=args.feedforward,
                              progress=show,
                              max_samples=max_samples(args))
    except sysid.SimulationError as err:
        raise CommandError(f"closed-loop simulation failed: {err}", status=1) from None

    base_label = "LQR" if shaper is None else "LQR + " + ("zv" if args.shaper == "robust"
                                                          else args.shaper)
    _print_tuning(result, spreads is not None, base_label)
    bound = None if args.no_bound else _bound(result, params, samples, plant, args)
    document = {**result.to_dict(params=label, robust=spreads, bound=bound),
                "structure": model.used().to_dict()}
    writers = {} if json_path is None else {json_path: json_writer(document)}
    if plot_path is not None:
        from ..plots import plot_closed_loop

        evaluate = samples if samples is not None else params
        pair = ({} if result.feedforward is None else
                dict(feedforward=result.feedforward, state_reference=result.state_reference))
        loops = {
            name: control.closed_loop(
                evaluate, gains,
                control.step_reference(step, args.horizon, args.dt, shaper=sh,
                                       max_samples=max_samples(args), plant=plant),
                plant=plant, dt=args.dt, vmax=args.vmax, velocity=args.velocity,
                method=method, integral_zone=result.integral_zone, **extra)
            for name, gains, sh, extra in (("LQR", result.baseline_gains, shaper, {}),
                                           ("tuned", result.gains, result.shaper, pair))}
        writers[plot_path] = lambda tmp: plot_closed_loop(
            loops, tmp, title=f"{label}: {args.step_deg:g} deg step, {where}")
    commit_files(targets, writers)
    written = [str(path) for path in writers]
    if written:
        print("wrote " + " and ".join(written))
    if not result.feasible:
        print(f"verdict: INFEASIBLE ({'; '.join(result.reasons())}); exit status "
              f"{SUSPECT_STATUS}")
        return SUSPECT_STATUS
    return 0


def _bound(result, params, samples, plant, args) -> control.TimeBound | None:
    """The time bound of the design's move (one input shared by the grid with --robust),
    printed with the design's settling as a multiple of it; None (said why) when it
    cannot be computed."""
    print("  bounding the move by linear programming (--no-bound skips it)", file=sys.stderr,
          flush=True)
    try:
        bound = control.time_bound(
            params if samples is None else samples, plant=plant, step=result.step,
            dt=result.dt, vmax=result.vmax, max_overshoot=result.max_overshoot_pct / 100,
            max_alpha=math.radians(result.max_alpha_deg), max_samples=max_samples(args))
    except (sysid.ArgumentError, sysid.ShapingError) as err:
        print(f"  no time bound: {err}")
        return None
    print(describe(bound, "the bound" if samples is None else "the common-input bound"))
    for name, metrics in (("tuned", result.metrics), ("tuned, worst", result.worst_case),
                          ("LQR", result.baseline_metrics),
                          ("LQR, worst", result.baseline_worst_case)):
        if metrics is not None and (samples is not None or "worst" not in name):
            ratio = bound.ratio(float(metrics.tip_settling_s))
            if math.isfinite(ratio):
                print(f"  {name}: {float(metrics.tip_settling_s):.4f} s = {ratio:.2f}x the "
                      "bound")
    return bound


def _print_tuning(result, robust: bool, baseline: str) -> None:
    size = len(result.state_names)

    def row(name, gains, m):
        settle = (f"{float(m.tip_settling_s):.4f}" if math.isfinite(float(m.tip_settling_s))
                  else "not reached")
        return (f"  {name:<16}{settle:>11}{float(m.tip_overshoot_pct):>12.2f}"
                f"{float(m.max_alpha_deg):>12.3f}{float(m.max_voltage):>9.3f}   K = ["
                + ", ".join(f"{v:.5g}" for v in gains[:size]) + "]"
                + (f", Ki = {gains[size]:.5g}" if len(gains) > size else ""))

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

