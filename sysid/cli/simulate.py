"""``sysid simulate`` (a voltage record → the states as CSV) and ``sysid synth`` (a log as a
DAQ would record it, with its JSON sidecar)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

import sysid

from .. import data
from ..simulate import METHODS, Trajectory
from ._common import (
    CommandError,
    add_method_argument,
    add_model_arguments,
    add_output_options,
    commit_files,
    file_targets,
    initial_state,
    json_text,
    plan_file,
    read_model,
    record_length,
    voltage,
)


def csv_columns(plant: sysid.Plant) -> tuple[str, ...]:
    """Columns of the ``simulate`` output file: t, u, the outputs θ, α (as its gauge reads
    it) and the tip, then one per state of the plant not already among them. For
    ``flexjoint``: t,u,theta,alpha,theta_dot,alpha_dot,tip (the historical order)."""
    if plant.spec == "flexjoint":
        return ("t", "u", "theta", "alpha", "theta_dot", "alpha_dot", "tip")
    outputs = plant.output_names
    return ("t", "u", *outputs, *(name for name in plant.state_names if name not in outputs))


def csv_table(plant: sysid.Plant, trajectory: Trajectory) -> np.ndarray:
    """The rows (N, len(columns)) of :func:`csv_columns` for one simulated record."""
    columns = csv_columns(plant)[2:]
    values = [np.asarray(trajectory.output(name)) if name in plant.output_names
              else np.asarray(trajectory.state(name)) for name in columns]
    return np.column_stack([np.asarray(trajectory.t), np.asarray(trajectory.u), *values])


def register(commands) -> None:
    sim = commands.add_parser(
        "simulate", help="simulate a voltage record and write the states as CSV",
        description="Simulate a voltage record and write t,u,theta,alpha,tip and the states "
        "(SI units) as CSV: for flexjoint t,u,theta,alpha,theta_dot,alpha_dot,tip; for "
        "flexlink:N the outputs then theta,alpha1..alphaN and their rates. Row k holds "
        "t_k = k*dt, the voltage held on [t_k, t_k+1) and the state at t_k.",
    )
    sim.set_defaults(handler=run_simulate, prog=sim.prog)
    add_model_arguments(sim)
    add_method_argument(sim, "zoh: exact ZOH of the linear model; ode: nonlinear model "
                        "(diffrax)")
    sim.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV file")
    sim.add_argument("--plot", metavar="FILE.png", help="also write a PNG figure")
    add_output_options(sim)

    syn = commands.add_parser(
        "synth", help="simulate a log as a DAQ would record it (noise, quantisation, limits)",
        description="Simulate a logged experiment: the commanded voltage is saturated to "
        "+-SATURATE V (what the plant gets and what is logged as u), the plant sees it DELAY "
        "samples late, and the angles get N(0, NOISE^2) rad sensor noise, then are rounded to "
        "whole encoder counts. Writes t,u,theta,alpha (SI) as CSV and a JSON sidecar "
        "FILE.csv.json with the true parameters and these settings.",
    )
    syn.set_defaults(handler=run_synth, prog=syn.prog)
    add_model_arguments(syn)
    syn.add_argument("--method", choices=METHODS, default=None,
                     help="ode: the nonlinear model (diffrax), as a real rig behaves; zoh: "
                     "exact ZOH of the linear model; default: the method the --params file "
                     "was fitted with (its \"structure\"), else ode; a --method that differs "
                     "is used, with a warning")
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
    add_output_options(syn)


def _input_files(spec: str) -> list[str]:
    return [spec[len("file:"):]] if spec.startswith("file:") else []


def run_simulate(args: argparse.Namespace) -> int:
    model = read_model(args.params, args.set, plant=args.plant, method=args.method)
    params, label, plant, method = model.params, model.label, model.plant, model.method
    n, dt = record_length(args.duration, args.dt, args=args, states=plant.n_states)
    x0 = initial_state(args.x0, plant)
    targets = file_targets("simulate")
    inputs = _input_files(args.input)
    out = plan_file(targets, args.out, "--out", force=args.force, inputs=inputs)
    plot = (plan_file(targets, args.plot, "--plot", force=args.force, inputs=inputs)
            if args.plot else None)
    u = voltage(args.input, n, dt, args=args)

    trajectory = _run(params, u, dt=dt, x0=x0, method=method, plant=plant,
                      coulomb_smoothing=model.structure.coulomb_smoothing)
    table = csv_table(plant, trajectory)
    title = f"{label}: {args.input}, {method}, dt = {dt * 1e3:g} ms"
    writers = {out: lambda tmp: data.write_csv(tmp, csv_columns(plant), table)}
    if plot is not None:
        def draw(tmp: Path) -> None:
            from ..plots import plot_trajectory  # matplotlib only when a plot is asked for

            plot_trajectory(trajectory, tmp, title=title)
        writers[plot] = draw
    commit_files(targets, writers)

    written = f"wrote {n} rows to {args.out}"
    if plot is not None:
        written += f" and a plot to {args.plot}"
    structure = "" if plant.spec == "flexjoint" else f"{plant.spec}, "
    print(f"{written} ({label}, {structure}{method}, {n * dt:g} s at {dt * 1e3:g} ms)")
    return 0


def run_synth(args: argparse.Namespace) -> int:
    model = read_model(args.params, args.set, plant=args.plant, method=args.method,
                       default_method="ode")
    model.require_smoothing("synth")
    params, label, plant, method = model.params, model.label, model.plant, model.method
    n, dt = record_length(args.duration, args.dt, args=args, states=plant.n_states)
    _check_sensor_options(args, n)
    x0 = initial_state(args.x0, plant)
    if args.delay:
        if params.delay:
            raise CommandError(f"--delay {args.delay}: the parameters already give a delay of "
                               f"{params.delay} samples (give one or the other)")
        params = params.replace(delay=args.delay)
    targets = file_targets("synth")
    inputs = _input_files(args.input)
    out = plan_file(targets, args.out, "--out", force=args.force, inputs=inputs)
    sidecar = plan_file(targets, str(data.sidecar_path(out)), "--out (sidecar)",
                        force=args.force, inputs=inputs)
    commanded = voltage(args.input, n, dt, args=args)

    try:
        log = sysid.synthesize(params, commanded, dt=dt, x0=x0, method=method,
                              noise=args.noise, quantize=args.quantize,
                              saturate=args.saturate, seed=args.seed, plant=plant)
    except sysid.SimulationError as err:
        raise CommandError(f"simulation failed: {err}", status=1) from None
    for name in ("theta", "alpha"):
        bad = np.flatnonzero(~np.isfinite(getattr(log, name)))
        if bad.size:
            raise CommandError(f"--noise {args.noise:g}: the synthesized {name} is not finite "
                               f"from row {bad[0] + 1} on (the noise overflows float64); "
                               "nothing was written")
    document = {
        "params": {k: v for k, v in params.to_dict().items() if k != "delay"},
        **({} if plant.spec == "flexjoint" else {"plant": plant.spec}),
        "source": "sysid synth", "sysid_version": sysid.__version__,
        "params_label": label, "input": args.input, "duration": args.duration, "dt": dt,
        "method": method, "x0": [0.0] * plant.n_states if x0 is None else x0.tolist(),
        "noise": args.noise, "quantize": args.quantize, "saturate": args.saturate,
        "delay": params.delay, "seed": args.seed,
    }
    plain = dataclasses.replace(log, metadata={})
    commit_files(targets, {
        out: lambda tmp: data.save_experiment(plain, tmp, overwrite=True),
        sidecar: lambda tmp: tmp.write_text(json_text(document), encoding="utf-8"),
    })
    print(f"wrote {n} rows to {args.out} and its sidecar {sidecar.name} "
          f"({label}, {method}, {n * dt:g} s at {dt * 1e3:g} ms)")
    return 0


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


def _run(params: sysid.Params, u: np.ndarray, *, dt: float, x0: np.ndarray | None,
         method: str, plant: sysid.Plant, coulomb_smoothing: float) -> Trajectory:
    """The simulated record; a solver failure becomes a CommandError (status 1)."""
    try:
        return sysid.simulate(params, u, dt=dt, x0=x0, method=method, plant=plant,
                              coulomb_smoothing=coulomb_smoothing)
    except sysid.SimulationError as err:
        raise CommandError(f"simulation failed: {err}", status=1) from None
