"""``sysid certify``: a design's metrics over N drawn plants (sysid.certify), on every device
of this process and, with the multi-controller flags, over processes and hosts."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile

import jax
import numpy as np

import sysid

from .. import certify as cert
from ..structure import METHODS, ModelStructure
from ._common import (
    SUSPECT_STATUS,
    CommandError,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    check_positive,
    commit_files,
    json_and_plot_paths,
    json_writer,
    max_samples,
    read_json_object,
    read_model,
    report,
)

LIMIT_FLAGS = {"max_settling": "tip_settling_s", "max_overshoot_pct": "tip_overshoot_pct",
               "max_alpha_deg": "max_alpha_deg", "max_voltage": "max_voltage",
               "max_vibration_pct": "residual_vibration_pct"}


def register(commands) -> None:
    cmd = commands.add_parser(
        "certify", help="a design's metrics over N plants drawn from a fit or from ranges",
        description="Draw N plants about --params (or a fit's estimate) from --vary ranges "
        "or from the fit's covariance (--fit result.json), run a design on each: the "
        "sampled, saturated closed loop of a sysid tune JSON (--tune) or the residual "
        "vibration of a sysid shape JSON (--shaper) at each plant's arm mode, and report "
        "the worst case, quantiles, the fraction meeting the --max-* specification and "
        "the worst plants. The plants are shared over all devices; with --coordinator, "
        "--num-processes and --process-id (or --cluster, for an environment JAX detects, "
        "e.g. SLURM) over processes and hosts too, process 0 reporting. The closed loop is "
        "simulated by the method the --params (or --fit) file was fitted with, else the "
        "design's. Exit status 3 when some plant misses the specification (the JSON's "
        "\"verdict\" \"missed\" and \"reasons\" name each limit and by how much).")
    cmd.set_defaults(handler=run, prog=cmd.prog)
    design = cmd.add_mutually_exclusive_group(required=True)
    design.add_argument("--tune", metavar="FILE.json", help="a sysid tune --json design")
    design.add_argument("--shaper", metavar="FILE.json", help="a sysid shape --json shaper")
    add_params_arguments(cmd, required=False, what="the nominal parameters (not with --fit)")
    add_plant_argument(cmd)
    cmd.add_argument("--method", choices=METHODS, default=None,
                     help="--tune: simulate the loop on the linear model (zoh) or the "
                     "nonlinear one (ode: gravity, hub Coulomb friction Tc); default: the "
                     "method the --params or --fit file was fitted with, else the design's; "
                     "a --method that differs from the fit's is used, with a warning")
    draws = cmd.add_mutually_exclusive_group(required=True)
    draws.add_argument("--vary", metavar="NAME=LOW:HIGH[,…]",
                       help="draw each named parameter between LOW and HIGH times its "
                       "nominal value (log-uniform), e.g. Ks=0.8:1.2,Jl=0.8:1.2")
    draws.add_argument("--fit", metavar="RESULT.json",
                       help="draw log-normally from a sysid fit result.json (its estimates, "
                       "standard deviations and correlation)")
    cmd.add_argument("--n", type=int, default=1000, metavar="N", help="plants (default 1000)")
    cmd.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    cmd.add_argument("--horizon", type=float, default=1.5, metavar="S",
                     help="--tune: seconds of closed loop per plant (default 1.5)")
    for flag, metric in LIMIT_FLAGS.items():
        cmd.add_argument("--" + flag.replace("_", "-"), type=float, dest=flag, metavar="X",
                         help=f"specification: {metric} at most X")
    cmd.add_argument("--worst", type=int, default=10, metavar="K",
                     help="list the K plants furthest past the specification (default 10)")
    cmd.add_argument("--json", metavar="FILE.json", help="write the certificate as JSON")
    cmd.add_argument("--coordinator", metavar="HOST:PORT",
                     help="the multi-controller coordinator (process 0's address)")
    cmd.add_argument("--num-processes", type=int, metavar="P")
    cmd.add_argument("--process-id", type=int, metavar="I")
    cmd.add_argument("--cluster", action="store_true",
                     help="join the processes JAX finds in the environment (SLURM, Open MPI)")
    cmd.add_argument("--join-timeout", type=float, default=60.0, metavar="SECONDS",
                     help="multi-process: how long to wait for every process to join "
                     "(default 60); past it the command ends with one line, status 2")
    add_output_options(cmd)
    cmd.set_defaults(plot=None)


def _vary(text: str, nominal: sysid.Params) -> dict[str, tuple[float, float]]:
    ranges = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, span = item.partition("=")
        low, _, high = span.partition(":")
        try:
            factors = float(low), float(high)
        except ValueError:
            raise CommandError(f"--vary {item!r}: write NAME=LOW:HIGH with numbers (factors "
                               "of the nominal value)") from None
        if name not in sysid.PARAM_NAMES or getattr(nominal, name, None) is None:
            raise CommandError(f"--vary {item!r}: no parameter {name!r}")
        if not (0 < factors[0] < factors[1] and math.isfinite(factors[1])):
            raise CommandError(f"--vary {item!r}: need 0 < LOW < HIGH")
        value = float(getattr(nominal, name))
        if value <= 0:
            raise CommandError(f"--vary {item!r}: {name} is {value:g}; factors need a "
                               "positive nominal value")
        ranges[name] = (factors[0] * value, factors[1] * value)
    if not ranges:
        raise CommandError("--vary: name at least one parameter")
    return ranges


def _from_fit(path: str, nominal: sysid.Params | None):
    document = read_json_object(path, "--fit")
    structure = None
    if "structure" in document:
        try:
            structure = ModelStructure.from_dict(document["structure"], source=f"--fit {path}")
        except sysid.ParamsError as err:
            raise CommandError(str(err)) from None
    try:
        entries = document["params"]
        free = [name for name, e in entries.items() if e.get("free") and e.get("std")]
        values = {name: float(e["value"]) for name, e in entries.items()
                  if name in sysid.PARAM_NAMES and name != "delay" and e.get("value") is not None}
        correlation = np.asarray(document["correlation"], dtype=float)
        ordered = [name for name, e in entries.items() if e.get("free")]
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise CommandError(f"--fit {path}: not a sysid fit result.json ({err})") from None
    if not free:
        raise CommandError(f"--fit {path}: no free parameter with a standard deviation")
    index = [ordered.index(name) for name in free]
    if correlation.shape != (len(ordered), len(ordered)):
        raise CommandError(f"--fit {path}: the correlation is not {len(ordered)}×{len(ordered)}")
    spread = np.array([float(entries[name]["std"]) / values[name] for name in free])
    covariance = correlation[np.ix_(index, index)] * np.outer(spread, spread)
    base = nominal if nominal is not None else sysid.load_params("quanser2010")
    try:
        return base.replace(**values), free, covariance, structure
    except sysid.SysidError as err:
        raise CommandError(f"--fit {path}: {err}") from None


def _loop_method(args, design, fitted: ModelStructure | None, source: str | None, *,
                 warned: bool) -> str:
    """The method the loops are simulated by: ``--method``, else the one the fit
    (``fitted``, from ``source``) used, else the design's; one warning line where the
    choice contradicts the fit (unless ``warned`` already) or the design."""
    recorded = fitted is not None and "method" in fitted.recorded
    if args.method is not None:
        if recorded and args.method != fitted.method and not warned:
            print(f"warning: --method {args.method}: {source} was fitted with "
                  f"{fitted.describe()}; using {args.method} as asked", file=sys.stderr)
        return args.method
    if not recorded:
        return design.method
    if fitted.method != design.method:
        print(f"warning: --tune {args.tune} was designed with method {design.method}; the "
              f"plants are certified with method {fitted.method}, the one {source} was fitted "
              f"with (give --method {design.method} for the design's)", file=sys.stderr)
    return fitted.method


def _verdict(result) -> tuple[str, list[str]]:
    """"met" (every plant meets every limit), "missed" with one reason per limit missed
    (how many plants, the worst value), or "no specification" without limits."""
    if not result.limits:
        return "no specification", []
    reasons = []
    for name, limit in result.limits.items():
        values = np.asarray(result.metrics[name], dtype=float)
        over = ~(values <= limit)
        if over.any():
            finite = values[np.isfinite(values)]
            worst = ("never settles" if name == "tip_settling_s" and np.any(np.isposinf(values))
                     else "not finite" if finite.size < values.size else f"{finite.max():.4g}")
            flag = next(f for f, m in LIMIT_FLAGS.items() if m == name).replace("_", "-")
            reasons.append(f"{name}: {int(over.sum())} of {values.size} plants above --{flag} "
                           f"{limit:g} (worst {worst})")
    return ("missed" if reasons else "met"), reasons


def _join_processes(args) -> None:
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if args.cluster and any(v is not None for v in explicit):
        raise CommandError("--cluster or --coordinator/--num-processes/--process-id, not both")
    if any(v is not None for v in explicit):
        if any(v is None for v in explicit):
            raise CommandError("--coordinator, --num-processes and --process-id go together")
        if not (args.num_processes >= 1 and 0 <= args.process_id < args.num_processes):
            raise CommandError(f"--process-id {args.process_id} must be in 0 … "
                               f"{args.num_processes - 1}")
    elif not args.cluster:
        return
    timeout = args.join_timeout
    if not (math.isfinite(timeout) and 1 <= timeout <= 86400):
        raise CommandError(f"--join-timeout must be a number of seconds in 1 … 86400, got "
                           f"{timeout:g}")
    # CPU devices talk through gloo (no effect on accelerators, which bring their own)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    where = "the processes of the environment" if args.cluster else (
        f"process {args.process_id} of {args.num_processes} at {args.coordinator}")
    print(f"{args.prog}: {where}: waiting up to {timeout:g} s for all processes to join "
          "(--join-timeout)", file=sys.stderr, flush=True)
    options = {"initialization_timeout": max(1, math.ceil(timeout))}
    if not args.cluster:
        options.update(coordinator_address=args.coordinator, num_processes=args.num_processes,
                       process_id=args.process_id)
    failure, log = _initialize_distributed(options)
    if failure is None:
        return
    if "DEADLINE_EXCEEDED" in log:
        message = (f"cannot join the processes: {where}: not all processes joined within "
                   f"--join-timeout {timeout:g} s (start every process, with the same "
                   "--coordinator and --num-processes, or wait longer)")
    else:
        detail = next((line.strip() for line in log.splitlines()
                       if "Status" in line or "status" in line), "") or str(failure)
        message = f"cannot join the processes: {where}: {detail}"
    # the failed runtime cannot be shut down cleanly, and JAX's own exit hook would print
    # its C++ complaints: end this process now, with the one line
    report(args.prog, message)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(2)


def _initialize_distributed(options: dict) -> tuple[Exception | None, str]:
    """``jax.distributed.initialize(**options)`` with the native runtime's log (file
    descriptor 2) captured; returns (the exception or None, that log). A peer that never
    comes is an exception here, not an abort: JAX's client, by default, ends the process
    (SIGABRT, a C++ stack) when joining fails, so its error callback is replaced for this
    call by one that leaves the failure to ``initialize`` to raise."""
    from jax._src import distributed

    runtime = getattr(distributed, "_jax", None)
    real_client = getattr(runtime, "get_distributed_runtime_client", None)

    def client(*positional, **keywords):
        keywords.setdefault("missed_heartbeat_callback", lambda *status: None)
        return real_client(*positional, **keywords)

    sys.stderr.flush()
    saved = os.dup(2)
    failure: Exception | None = None
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            if real_client is not None:
                runtime.get_distributed_runtime_client = client
            try:
                jax.distributed.initialize(**options)
            except Exception as err:  # noqa: BLE001  (the runtime's errors are plain)
                failure = err
                with contextlib.suppress(Exception):
                    jax.distributed.shutdown()
        finally:
            if real_client is not None:
                runtime.get_distributed_runtime_client = real_client
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        log = captured.read().decode("utf-8", "replace")
    if failure is None and log:
        sys.stderr.write(log)  # a successful join's own messages are the user's to see
    return failure, log


def run(args: argparse.Namespace) -> int:
    check_positive(args.horizon, "--horizon", "seconds")
    if args.n < 1:
        raise CommandError(f"--n must be at least 1, got {args.n}")
    if args.worst < 0:
        raise CommandError(f"--worst must be >= 0, got {args.worst}")
    limits = {metric: getattr(args, flag) for flag, metric in LIMIT_FLAGS.items()
              if getattr(args, flag) is not None}
    for metric, value in limits.items():
        if not math.isfinite(value):
            raise CommandError(f"the limit on {metric} must be finite, got {value:g}")
    if args.fit is None and args.params is None:
        raise CommandError("--params is needed with --vary (--fit brings its own estimate)")
    if args.method is not None and args.shaper:
        raise CommandError("--method applies to --tune (a shaper is certified on the linear "
                           "arm mode)")
    nominal, plant, model = None, None, None
    if args.params is not None:
        model = read_model(args.params, args.set, plant=args.plant, method=args.method)
        nominal, plant = model.params, model.plant
    if args.tune:
        try:
            design = cert.LoopDesign.from_dict(read_json_object(args.tune, "--tune"),
                                               horizon=args.horizon)
        except sysid.ArgumentError as err:
            raise CommandError(f"--tune {args.tune}: {err}") from None
        wrong = sorted(set(limits) - set(cert.LOOP_METRICS))
    else:
        document = read_json_object(args.shaper, "--shaper")
        try:
            design = sysid.shaping.Shaper.from_dict(document)
        except sysid.SysidError as err:
            raise CommandError(f"--shaper {args.shaper}: {err}") from None
        wrong = sorted(set(limits) - set(cert.SHAPER_METRICS))
    if wrong:
        flag = next(f for f, m in LIMIT_FLAGS.items() if m == wrong[0]).replace("_", "-")
        raise CommandError(f"--{flag} does not apply to --{'tune' if args.tune else 'shaper'}")
    _join_processes(args)  # before anything starts JAX's backend, after the checks
    reporting = jax.process_index() == 0  # only process 0 plans and writes the output
    targets, json_path, _ = json_and_plot_paths(args, "certify") if reporting else (None,) * 3
    fitted, source = (None, None) if model is None else (model.structure, "--params")
    if args.fit is not None:
        center, free, covariance, from_fit = _from_fit(args.fit, nominal)
        if from_fit is not None:
            fitted, source = from_fit, f"--fit {args.fit}"
        samples = cert.draw_plants(center, args.n, seed=args.seed, free=free,
                                   covariance=covariance)
    else:
        samples = cert.draw_plants(nominal, args.n, seed=args.seed,
                                   ranges=_vary(args.vary, nominal))
    used = None
    if isinstance(design, cert.LoopDesign):
        where = f"{source} {args.params}" if source == "--params" else source
        design = design._replace(method=_loop_method(args, design, fitted, where,
                                                     warned=source == "--params"))
        used = (fitted or ModelStructure()).replace(
            method=design.method, plant=plant.spec if plant is not None else design.plant)
        if used.method == "ode" and used.coulomb_smoothing != sysid.COULOMB_SMOOTHING:
            raise CommandError(f"{where}: its Coulomb smoothing {used.coulomb_smoothing:g} "
                               "rad/s differs from the one sysid certify simulates with")
    result = cert.certify(design, samples, limits=limits, plant=plant,
                          max_samples=max_samples(args))
    if not reporting:
        return 0
    verdict, reasons = _verdict(result)
    document = {**result.to_dict(worst=args.worst), "verdict": verdict, "reasons": reasons,
                "structure": None if used is None else used.to_dict()}
    print(f"certified {result.kind} on {result.n} plants ({result.devices} device(s), "
          f"{result.processes} process(es)); varied: {', '.join(sorted(result.params))}")
    for name, row in document["metrics"].items():
        quantiles = ", ".join(f"{q} {_text(v)}" for q, v in row["quantiles"].items())
        limit = "" if row["limit"] is None else f"  (limit {row['limit']:g})"
        print(f"  {name:<24} worst {_text(row['worst'])}  quantiles {quantiles}{limit}")
    if limits:
        print(f"meeting the specification: {100 * result.fraction_meeting():.2f} % of "
              f"{result.n}")
    commit_files(targets, {} if json_path is None else {json_path: json_writer(document)})
    if json_path is not None:
        print(f"wrote {args.json}")
    if verdict == "missed":
        print(f"verdict: MISSED ({'; '.join(reasons)}); exit status {SUSPECT_STATUS}")
        return SUSPECT_STATUS
    return 0


def _text(value) -> str:
    return "inf" if value is None else f"{value:.4g}"
