"""``sysid analyze``: the modal table, resonances and step metrics of a parameter set, as
text, JSON and Bode, pole-zero and step figures."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import sysid

from .. import outputs
from ._common import (
    CommandError,
    add_method_argument,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    commit_files,
    commit_folder,
    file_targets,
    finite_or_none,
    json_writer,
    max_samples,
    plan_file,
    plan_folder,
    read_model,
    record_length,
)

PLOT_FILES = ("bode.png", "pole_zero.png", "step.png")
"""The figures ``--plots`` writes."""


def register(commands) -> None:
    ana = commands.add_parser(
        "analyze", help="modal table, resonances and step metrics of a parameter set",
        description="Print the poles, natural frequencies and damping (MODEL.md section 3; "
        "every oscillatory pole pair of a flexlink:N plant, section 9), the resonances of "
        "each output, and the metrics of a voltage step from the hanging rest; optionally "
        "write them as JSON and draw Bode, pole-zero and step-response figures.",
    )
    ana.set_defaults(handler=run, prog=ana.prog)
    add_params_arguments(ana)
    add_plant_argument(ana)
    ana.add_argument("--step", type=float, default=1.0, metavar="VOLTS",
                     help="step height in V (default %(default)g)")
    ana.add_argument("--duration", type=float, metavar="S",
                     help="step record length in s (default: 8 time constants of the slowest "
                     "non-zero pole, 1 to 20 s)")
    ana.add_argument("--dt", type=float, default=0.002, metavar="S",
                     help="sample time of the step simulation (default %(default)g s)")
    add_method_argument(ana, "the step on the linear model (zoh) or the nonlinear one (ode: "
                        "gravity, hub Coulomb friction Tc)")
    ana.add_argument("--settle-band", type=float, default=0.02, metavar="FRACTION",
                     help="settling band as a fraction of the step (default %(default)g)")
    ana.add_argument("--no-gravity", action="store_true",
                     help="linearise assuming g = 0, as the thesis does (default: about the "
                     "hanging rest, with gravity)")
    ana.add_argument("--json", metavar="FILE.json", help="write the results as JSON")
    ana.add_argument("--plots", metavar="DIR",
                     help="write bode.png, pole_zero.png and step.png into DIR (created if "
                     "missing)")
    add_output_options(ana)


def run(args: argparse.Namespace) -> int:
    from .. import analysis

    model = read_model(args.params, args.set, plant=args.plant, method=args.method)
    model.require_smoothing("analyze")
    params, label, plant, method = model.params, model.label, model.plant, model.method
    if not (math.isfinite(args.step) and args.step != 0):
        raise CommandError(f"--step must be a non-zero, finite number of volts, got {args.step:g}")
    if not 0 < args.settle_band < 1:
        raise CommandError(f"--settle-band must be a fraction between 0 and 1, got "
                           f"{args.settle_band:g}")
    gravity = not args.no_gravity
    duration = (analysis.default_duration(params, gravity=gravity, plant=plant)
                if args.duration is None else args.duration)
    record_length(duration, args.dt, args=args)
    targets = file_targets("analyze")
    json_path = plan_file(targets, args.json, "--json", force=args.force) if args.json else None
    plots = _plan_plots(args, targets) if args.plots else None

    modal = sysid.modes(params, gravity=gravity, plant=plant)
    pairs = _pairs(modal)
    held = _hub_held(plant, params)
    b_v, b_emf = sysid.motor_gains(params)
    speed_gain = float(b_v / (params.Beq + b_emf))
    critical = float(sysid.critical_voltage(params))
    res = analysis.resonances(params, gravity=gravity, plant=plant)
    try:
        step = analysis.step_response(params, volts=args.step, duration=duration, dt=args.dt,
                                      method=method, settle_band=args.settle_band,
                                      max_samples=max_samples(args), plant=plant)
    except sysid.SimulationError as err:
        raise CommandError(f"step simulation failed: {err}", status=1) from None

    _print_analysis(label, gravity, modal, pairs, held, speed_gain, critical, res, step)
    document = {
        "params": label, "plant": plant.spec, "structure": model.used().to_dict(),
        "gravity": gravity,
        "poles": [[float(p.real), float(p.imag)] for p in modal.poles],
        "frequencies_hz": {"free_free": float(modal.free_free_hz),
                           "hub_fixed": float(modal.hub_fixed_hz),
                           "oscillatory": finite_or_none(float(modal.oscillatory_hz))},
        "damping_ratio": finite_or_none(float(modal.damping_ratio)),
        "modes": pairs, "hub_held_hz": held,
        "dc_speed_gain": speed_gain,
        "critical_voltage": finite_or_none(critical),
        "resonances": {name: {"resonance_hz": r.resonance_hz.tolist(),
                              "peak_gain": r.peak_gain.tolist(),
                              "antiresonance_hz": r.antiresonance_hz.tolist()}
                       for name, r in res.items()},
        "step": {name: m.to_dict() for name, m in step.metrics.items()},
        "step_volts": args.step, "step_method": method, "step_duration": duration,
        "dt": args.dt, "settle_band": args.settle_band, "sysid_version": sysid.__version__,
    }
    writers = {} if json_path is None else {json_path: json_writer(document)}
    written = [] if json_path is None else [str(json_path)]
    if plots is not None:
        from ..plots import plot_bode, plot_pole_zero, plot_step

        omega = 2 * np.pi * np.geomspace(0.1, 100.0, 800)
        linearisation = "hanging rest" if gravity else "g = 0"
        bode = {f"{label} ({linearisation})": analysis.frequency_response(
            params, omega, gravity=gravity, plant=plant)}
        figures = {
            "bode.png": lambda path: plot_bode(bode, path, title=label),
            "pole_zero.png": lambda path: plot_pole_zero(
                modal.poles, analysis.zeros(params, gravity=gravity, plant=plant), path,
                title=f"{label}: poles and zeros ({linearisation})"),
            "step.png": lambda path: plot_step(
                step, path, title=f"{label}: {args.step:g} V step ({method})"),
        }
        if isinstance(plots, outputs.FolderTarget):
            commit_files(targets, writers)
            writers = {}
            commit_folder(plots, lambda folder: [draw(folder / name)
                                                 for name, draw in figures.items()])
        else:
            writers.update({plots[name]: draw for name, draw in figures.items()})
        written.append(f"{args.plots}/{{{','.join(PLOT_FILES)}}}")
    if writers:
        commit_files(targets, writers)
    if written:
        print("wrote " + " and ".join(written))
    return 0


def _plan_plots(args: argparse.Namespace, targets: outputs.FileTargets
                ) -> outputs.FolderTarget | dict[str, Path]:
    """A new ``--plots`` folder is written whole; into an existing one go three files."""
    folder = Path(args.plots)
    if not folder.is_dir() or folder.is_symlink():
        return plan_folder(args.plots, "--plots", force=False, command="analyze")
    return {name: plan_file(targets, str(folder / name), "--plots", force=args.force)
            for name in PLOT_FILES}


def _pairs(modal) -> list[dict]:
    """Every oscillatory pole pair by rising frequency: ``frequency_hz`` |λ|/2π and
    ``damping_ratio`` −Re λ/|λ|."""
    return [{"frequency_hz": float(hz), "damping_ratio": float(zeta)}
            for hz, zeta in zip(np.ravel(modal.pair_hz), np.ravel(modal.pair_damping),
                                strict=True) if math.isfinite(float(hz))]


def _hub_held(plant, params) -> list[float] | None:
    """Each link mode's hub-held frequency √(Ks_i/Jl_i)/2π [Hz], for a plant that has them."""
    if not hasattr(plant, "hub_held_hz"):
        return None
    return [float(f) for f in np.ravel(plant.hub_held_hz(params))]


def _print_analysis(label, gravity, modal, pairs, held, speed_gain, critical, res, step
                    ) -> None:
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
    oscillatory = ", ".join(f"{p['frequency_hz']:.5f} Hz (zeta {p['damping_ratio']:.5f})"
                            for p in pairs) or "none"
    hub_held = (", ".join(f"{f:.5f}" for f in held) if held and len(held) > 1
                else f"{float(modal.hub_fixed_hz):.5f}")
    print(f"  natural frequencies: free-free {float(modal.free_free_hz):.5f} Hz, hub held "
          f"{hub_held} Hz, oscillatory pair{'s' if len(pairs) > 1 else ''} {oscillatory}")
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


