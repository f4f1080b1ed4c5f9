"""``sysid shape``: an input shaper for a given mode or for every oscillatory mode of a
parameter set's plant (the arm mode of ``flexjoint``, the N link modes of ``flexlink:N``)."""

from __future__ import annotations

import argparse
import math

import numpy as np

import sysid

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
    read_model,
    structure_note,
)


def register(commands) -> None:
    shp = commands.add_parser(
        "shape", help="design an input shaper for a mode or for a parameter set's arm mode",
        description="Design an input shaper: the closed forms (zv, zvd, zvdd), the exact "
        "damped EI and 2-hump EI (ei, ei2), the unity-magnitude UM-ZV (umzv, negative "
        "impulses), the gradient design with the least worst-case residual vibration over "
        "+-BAND of wn within --max-duration (robust), or the shortest shaper with V <= "
        "--vtol over +-BAND (si). With --params the modes are the oscillatory pole pairs of "
        "the plant's linear model about the hanging rest: the arm mode of flexjoint, the N "
        "link modes of --plant flexlink:N (zv ... umzv then convolve one shaper per mode; "
        "robust and si take the worst case over every mode's band). Exit status 3 when "
        "the design misses its constraint (si: V above --vtol somewhere in the band) or its "
        "minimax exchange did not close (robust, si); the JSON's \"verdict\" and "
        "\"reasons\" say which and by how much.",
    )
    shp.set_defaults(handler=run, prog=shp.prog)
    shp.add_argument("--wn", type=float, metavar="RAD_S", help="natural frequency in rad/s")
    shp.add_argument("--zeta", type=float, metavar="Z", help="damping ratio, 0 <= Z < 1")
    add_params_arguments(shp, required=False)
    add_plant_argument(shp)
    shp.add_argument("--kind", required=True,
                     choices=("zv", "zvd", "zvdd", "ei", "ei2", "umzv", "robust", "si"))
    shp.add_argument("--band", type=float, default=0.2, metavar="FRACTION",
                     help="plant frequencies within +-FRACTION of wn: the design band of "
                     "robust and si, and where vmax_band is measured (default %(default)g)")
    shp.add_argument("--max-duration", type=float, metavar="TD",
                     help="robust: longest shaper in damped periods Td of the slowest mode "
                     "(default 1); si: a cap on the duration (default 6 Td)")
    shp.add_argument("--vtol", type=float, default=0.05, metavar="FRACTION",
                     help="vibration tolerance of ei, ei2, si and of the insensitivity "
                     "(default %(default)g)")
    shp.add_argument("--dt", type=float, metavar="S",
                     help="robust and si: put the impulse times on this sample grid")
    shp.add_argument("--json", metavar="FILE.json", help="write the shaper as JSON")
    shp.add_argument("--plot", metavar="FILE.png",
                     help="write the impulses and the vibration curve")
    add_output_options(shp)


def run(args: argparse.Namespace) -> int:
    from .. import shaping

    if args.params is not None:
        if args.wn is not None or args.zeta is not None:
            raise CommandError("give either --wn and --zeta, or --params, not both")
        model = read_model(args.params, args.set, plant=args.plant)
        params, label, plant = model.params, model.label, model.plant
        structure_note(model, "the shaper is designed for the linear model's modes, which "
                       "the hub Coulomb friction does not move")
        used = model.used().to_dict()
        try:
            wns, zetas = (np.asarray(v, dtype=float).ravel()
                          for v in shaping.oscillatory_modes(params, plant=plant))
        except ValueError as err:
            raise CommandError(f"--params {args.params}: {err}") from None
        source = (f"{label}: the arm mode (least-damped oscillatory pole pair of the linear "
                  "model about the hanging rest)" if wns.size == 1 else
                  f"{label}, plant {plant.spec}: the {wns.size} oscillatory pole pairs of the "
                  "linear model about the hanging rest")
    else:
        if args.set:
            raise CommandError("--set needs --params")
        if args.plant is not None:
            raise CommandError("--plant needs --params")
        if args.wn is None or args.zeta is None:
            raise CommandError("give the mode as --wn RAD_S --zeta Z, or --params NAME|PATH")
        wn, zeta = args.wn, args.zeta
        if not (math.isfinite(wn) and wn > 0):
            raise CommandError(f"--wn must be a positive, finite number of rad/s, got {wn:g}")
        if not (math.isfinite(zeta) and 0 <= zeta < 1):
            raise CommandError(f"--zeta must be a damping ratio 0 <= Z < 1, got {zeta:g}")
        wns, zetas = np.array([wn]), np.array([zeta])
        source, used = "given", None
    wn, zeta = float(wns[0]), float(zetas[0])  # the slowest mode: the unit of Td
    if not (math.isfinite(args.band) and 0 < args.band < 1):
        raise CommandError(f"--band must be a fraction between 0 and 1, got {args.band:g}")
    if not (math.isfinite(args.vtol) and 0 < args.vtol < 1):
        raise CommandError(f"--vtol must be a fraction between 0 and 1, got {args.vtol:g}")
    if args.max_duration is not None:
        check_positive(args.max_duration, "--max-duration", "damped periods")
        if args.kind not in ("robust", "si"):
            raise CommandError(f"--max-duration applies to --kind robust and si, not "
                               f"{args.kind} (its duration is fixed)")
    if args.dt is not None:
        check_positive(args.dt, "--dt", "seconds")
        if args.kind not in ("robust", "si"):
            raise CommandError(f"--dt applies to --kind robust and si, not {args.kind} (its "
                               "impulse times are fixed)")
    targets, json_path, plot_path = json_and_plot_paths(args, "shape")

    period = shaping.damped_period(wn, zeta)
    design = None
    try:
        if args.kind in ("zv", "zvd", "zvdd", "umzv", "ei", "ei2"):
            shaper = shaping.multimode(wns, zetas, kind=args.kind, vtol=args.vtol)
        elif args.kind == "robust":
            td = 1.0 if args.max_duration is None else args.max_duration
            design = shaping.design(wns, zetas, max_duration=td * period, band=args.band,
                                    dt=args.dt)
            shaper = design.shaper
        else:
            cap = None if args.max_duration is None else args.max_duration * period
            design = shaping.shortest(wns, zetas, band=args.band, vtol=args.vtol,
                                      max_duration=cap, dt=args.dt)
            shaper = design.shaper
    except ValueError as err:
        raise CommandError(f"--kind {args.kind}: {err}") from None
    except shaping.ShapingError as err:
        raise CommandError(f"--kind {args.kind}: the design failed: {err}", status=1) from None

    vmax_band, _ = shaping.worst_vibration(shaper, wns, zetas, band=args.band)
    modes = [{"wn": float(w), "zeta": float(z), "hz": float(w) / (2 * math.pi),
              "td": shaping.damped_period(float(w), float(z)),
              "vmax_band": shaping.worst_vibration(shaper, float(w), float(z),
                                                   band=args.band)[0],
              "insensitivity": shaping.insensitivity(shaper, float(w), float(z),
                                                     vtol=args.vtol)}
             for w, z in zip(wns, zetas, strict=True)]
    insens = modes[0]["insensitivity"]
    excites = shaping.excitation(shaper, float(wns[-1]), float(zetas[-1]))  # above the fastest
    duration = float(shaper.duration)
    amplitudes = [float(a) for a in np.asarray(shaper.amplitudes)]
    times = [float(t) for t in np.asarray(shaper.times)]
    for i, m in enumerate(modes):
        name = "mode" if len(modes) == 1 else f"mode {i + 1}"
        print(f"{name}: wn = {m['wn']:.6g} rad/s ({m['hz']:.6g} Hz), zeta = {m['zeta']:.6g}, "
              f"Td = {m['td']:.6g} s" + (f" ({source})" if i == 0 else ""))
    print(f"{args.kind}: {len(amplitudes)} impulses, duration {duration:.6g} s = "
          f"{duration / period:.4f} Td")
    for a, t in zip(amplitudes, times, strict=True):
        print(f"  A = {a:+.6f} at t = {t:.6f} s ({t / period:.4f} Td)")
    if len(modes) == 1:
        print(f"worst-case V over +-{100 * args.band:g} % of wn: {100 * vmax_band:.4f} %; "
              f"insensitivity I({100 * args.vtol:g} %) = {insens:.5f}")
    else:
        print(f"worst-case V over +-{100 * args.band:g} % of every mode's wn: "
              f"{100 * vmax_band:.4f} %; per mode " + ", ".join(
                  f"{100 * m['vmax_band']:.4f} % (I({100 * args.vtol:g} %) = "
                  f"{m['insensitivity']:.5f})" for m in modes))
    low, high = excites.step_range
    print(f"a shaped unit step stays within [{low:.4g}, {high:.4g}]; worst V over 2-6 wn"
          f"{'' if len(modes) == 1 else ' of the fastest mode'}: "
          f"{100 * excites.high_frequency_v:.1f} % of an unshaped step's"
          + (" (negative impulses: the command reverses and excites higher modes more)"
             if min(amplitudes) < 0 else ""))
    if design is not None:
        print(f"designed in {design.elapsed_s:.2f} s ({design.runs} runs, converged: "
              f"{design.converged})")
    reasons = _misses(args, design, vmax_band)
    document = {"kind": args.kind, "wn": wn, "zeta": zeta, "amplitudes": amplitudes,
                "times": times, "duration": duration, "vmax_band": vmax_band,
                "band": [1 - args.band, 1 + args.band], "insensitivity": insens,
                "vtol": args.vtol, "duration_td": duration / period, "mode_source": source,
                "excitation": {"step_range": list(excites.step_range),
                               "high_frequency_v": excites.high_frequency_v},
                "dt": args.dt, "modes": modes, "structure": used,
                "verdict": _verdict(reasons), "reasons": reasons,
                "sysid_version": sysid.__version__}
    if design is not None:
        document["design_seconds"] = design.elapsed_s
    writers = {} if json_path is None else {json_path: json_writer(document)}
    if plot_path is not None:
        from ..plots import plot_shaper

        writers[plot_path] = lambda tmp: plot_shaper(
            {args.kind: shaper}, wn, zeta, tmp, band=(1 - args.band, 1 + args.band),
            vtol=args.vtol)
    commit_files(targets, writers)
    written = [str(path) for path in writers]
    if written:
        print("wrote " + " and ".join(written))
    if reasons:
        print(f"verdict: {_verdict(reasons).upper()} ({'; '.join(reasons)}); exit status "
              f"{SUSPECT_STATUS}")
        return SUSPECT_STATUS
    return 0


def _verdict(reasons: list[str]) -> str:
    """"ok", "infeasible" (a constraint missed) or "not converged"."""
    if not reasons:
        return "ok"
    return "not converged" if reasons[0].startswith("the minimax") else "infeasible"


VTOL_SLACK = 1e-6
"""Relative slack on --vtol when the si design's worst case is checked (the designer's own
tolerance)."""


def _misses(args: argparse.Namespace, design, vmax_band: float) -> list[str]:
    """The constraints the design misses, and by how much (empty when none): si's V over
    the band above --vtol; a robust or si exchange that did not close."""
    reasons = []
    if args.kind == "si" and vmax_band > args.vtol * (1 + VTOL_SLACK):
        reasons.append(f"worst V over +-{100 * args.band:g} % of wn {100 * vmax_band:.4g} % > "
                       f"--vtol {100 * args.vtol:g} %")
    if design is not None and not design.converged:
        reasons.append(f"the minimax exchange did not close (worst V "
                       f"{100 * design.max_vibration:.4g} % at {design.worst_omega:.4g} "
                       f"rad/s; {design.message})")
    return reasons


