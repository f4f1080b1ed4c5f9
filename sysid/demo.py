"""The end-to-end demonstration behind ``sysid demo``: identify → shape → tune → verify.

On a shipped log (a synthetic ``quanser2010`` PRBS record whose sidecar holds the true
parameters): fit Ks, Jl, Km, Kt from a start far from the truth, with intervals; design an
open-loop input shaper that is robust to ±20 % in Ks and Jl about the fit and judge it by the
arm motion it leaves after a bang-bang move; tune feedback gains with a co-designed reference
shaper for the worst case over the same grid; verify on the nonlinear plant with the rig's
dirty-derivative velocities; write figures, ``report.md`` and ``result.json``.

This is an edge module (files, figures, progress lines), not part of the core API.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import analysis, control, data, identify, scoring, shaping
from .outputs import json_text
from .params import load_params
from .progress import Progress

START_FACTORS = {"Ks": 0.7, "Jl": 1.5, "Km": 1.3, "Kt": 0.8}
"""How far from the truth the fit starts (multiples of the log's true values)."""

SPREADS = {"Ks": 0.2, "Jl": 0.2}
"""The model error the designs must tolerate: Ks and Jl anywhere within ±20 % of the fit."""

STEP_DEG = 20.0
DT = 0.002


def _fmt(value: float, digits: int = 4) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"


def run(out: Path, *, log_name: str = "quanser2010_prbs.csv",
        check_name: str = "quanser2010_chirp.csv",
        progress: Callable[[Progress], None] | None = None, label: str | None = None) -> dict:
    """Run the demonstration and write its files into the (new or empty) folder ``out``
    (called ``label`` in the progress lines).

    Returns the numbers written to ``result.json``. ``progress`` gets a
    :class:`~sysid.progress.Progress` (task ``"demo"``, stage ``"1/5"`` … ``"5/5"``, the
    line to show as ``message``) as each stage starts and ends; by default the message is
    printed.
    """
    lines = itertools.count(1)

    def report(stage: str, text: str) -> None:
        update = Progress("demo", stage, next(lines), message=text)
        if progress is None:
            print(update.message, flush=True)
        else:
            progress(update)

    started = time.perf_counter()
    out = Path(out)
    log = data.load_experiment(data.shipped_log(log_name))
    check = data.load_experiment(data.shipped_log(check_name))
    truth = (log.metadata.get("sidecar") or {}).get("params", {})
    nominal = load_params("quanser2010")
    start = nominal.replace(**{k: f * truth.get(k, getattr(nominal, k))
                               for k, f in START_FACTORS.items()})

    report("1/5", f"[1/5] fitting Ks, Jl, Km, Kt to {log_name} ({log.n} samples) from a start "
             "30-50 % off ...")
    tick = time.perf_counter()
    fit = identify.fit(log, start, free=tuple(START_FACTORS))
    fit_seconds = time.perf_counter() - tick
    validation = scoring.compare(check, fit.params)
    fitted = fit.params
    report("1/5", f"      converged in {fit.iterations} iterations, {fit_seconds:.1f} s; FIT θ "
             f"{fit.fit_percent[0]['theta']:.1f} %, α {fit.fit_percent[0]['alpha']:.1f} %; "
             f"unseen {check_name}: θ {validation.fit_percent[0]['theta']:.1f} %, "
             f"α {validation.fit_percent[0]['alpha']:.1f} %")

    draws = shaping.draw_params(fitted, fit.free, fit.covariance, 200, seed=0)
    wn_draws, zeta_draws = shaping.arm_mode(draws)
    grid = control.grid_samples(fitted, SPREADS)
    wn_grid, zeta_grid = shaping.arm_mode(grid)
    wn, zeta = (float(v) for v in shaping.arm_mode(fitted))
    period = shaping.damped_period(wn, zeta)

    report("2/5", f"[2/5] shaping the open-loop move: arm mode {wn / (2 * math.pi):.3f} Hz, "
             f"ζ = {zeta:.3f}; robust design over the {wn_grid.size} grid modes "
             f"({wn_grid.min() / (2 * math.pi):.2f}-{wn_grid.max() / (2 * math.pi):.2f} Hz) ...")
    robust_design = shaping.robust(wn_grid, zeta_grid, max_duration=period, dt=DT)
    shapers = {"ZV": shaping.zv(wn, zeta), "ZVD": shaping.zvd(wn, zeta),
               "EI": shaping.ei(wn, zeta), "robust": robust_design.shaper}
    volts, half = 1.0, int(round(0.25 / DT))
    bang_bang = np.concatenate([np.full(half, volts), np.full(half, -volts), np.zeros(1)])
    open_loop = {}
    for name, sh in shapers.items():
        worst_v, _ = shaping.worst_vibration(sh, wn_grid, zeta_grid, band=0.0)
        residual = [shaping.residual_arm_vibration(
            fitted.replace(Ks=float(grid.Ks[i]), Jl=float(grid.Jl[i])), sh, bang_bang, dt=DT,
            method="ode") for i in range(wn_grid.size)]
        open_loop[name] = {
            "shaper": sh.to_dict(), "duration_td": float(sh.duration) / period,
            "worst_v_over_grid": worst_v,
            "worst_residual_deg": math.degrees(max(r.shaped_amplitude for r in residual)),
            "unshaped_worst_residual_deg": math.degrees(max(r.unshaped_amplitude
                                                            for r in residual)),
        }
    nominal_motion = shaping.residual_arm_vibration(fitted, robust_design.shaper, bang_bang,
                                                    dt=DT, method="ode")

    step = math.radians(STEP_DEG)
    k_lqr = control.lqr(fitted)
    loop_wn, loop_zeta = control.loop_mode(fitted, k_lqr)
    report("3/5", f"[3/5] tuning K with a co-designed reference shaper for the worst of "
             f"{wn_grid.size} plants (Ks, Jl × 0.8/1/1.2), {STEP_DEG:g}° step, {DT * 1e3:g} ms, "
             "±10 V ...")
    tick = time.perf_counter()
    tuned = control.tune(fitted, samples=grid, step=step, dt=DT, max_overshoot_pct=2.5,
                         shaper=shaping.zv(loop_wn, loop_zeta), co_design=True)
    tune_seconds = time.perf_counter() - tick
    report("3/5", f"      worst case {tuned.worst_case.tip_settling_s:.3f} s settling, "
             f"{tuned.worst_case.tip_overshoot_pct:.2f} % overshoot, "
             f"{tuned.worst_case.max_alpha_deg:.2f}°, in {tune_seconds:.1f} s")

    report("4/5", "[4/5] comparing with LQR and LQR + ZV, and verifying on the nonlinear "
             "plant with the rig's 50 Hz dirty derivative ...")
    horizon = 1.5
    reference = {"LQR": control.step_reference(step, horizon, DT),
                 "LQR + ZV": control.step_reference(step, horizon, DT,
                                                    shaper=shaping.zv(loop_wn, loop_zeta)),
                 "tuned": control.step_reference(step, horizon, DT, shaper=tuned.shaper)}
    gains = {"LQR": k_lqr, "LQR + ZV": k_lqr, "tuned": tuned.gains}
    loops, closed = {}, {}
    for name in gains:
        loops[name] = control.closed_loop(grid, gains[name], reference[name])
        worst = control.loop_metrics(loops[name])
        check_loop = control.closed_loop(fitted, gains[name], reference[name],
                                         method="ode", velocity="filtered")
        closed[name] = {"K": [float(v) for v in gains[name]],
                        "shaper": (None if name == "LQR" else
                                   (tuned.shaper if name == "tuned" else
                                    shaping.zv(loop_wn, loop_zeta)).to_dict()),
                        "nominal": control.loop_metrics(control.closed_loop(
                            fitted, gains[name], reference[name])).to_dict(),
                        "worst_case": worst.worst().to_dict(),
                        "nonlinear_filtered": control.loop_metrics(check_loop).to_dict()}

    report("5/5", f"[5/5] writing figures and the report to {label or out}/ ...")
    from .plots import plot_bode, plot_closed_loop, plot_fit, plot_shaper, plot_trajectory

    measured = analysis.empirical_frequency_response(log, segment_length=1024)
    f = measured.frequency_hz[(measured.frequency_hz > 0.3) & (measured.frequency_hz < 40)]
    plot_fit([log, check], [fit.states[0], validation.states[0]], out / "fit.png",
             title=f"fit to {log_name} (left) and the unseen {check_name} (right)")
    plot_bode({"fitted": analysis.frequency_response(fitted, 2 * np.pi * f, dt=log.dt),
               "start": analysis.frequency_response(start, 2 * np.pi * f, dt=log.dt)},
              out / "bode.png", measured=measured,
              title=f"{log_name}: measured H1 (dots) and the models")
    plot_shaper(shapers, wn, zeta, out / "shapers.png",
                band=(wn_grid.min() / wn, wn_grid.max() / wn),
                title="open-loop shapers on the fitted arm mode (band: the ±20 % Ks, Jl grid)")
    plot_trajectory(nominal_motion.unshaped, out / "move_unshaped.png",
                    title="bang-bang move, unshaped (nonlinear plant)")
    plot_trajectory(nominal_motion.shaped, out / "move_robust.png",
                    title="bang-bang move, robust shaper (nonlinear plant)")
    plot_closed_loop({k: loops[k] for k in ("LQR", "tuned")}, out / "closed_loop.png",
                     title=f"{STEP_DEG:g}° step on the 9 grid plants: LQR and the tuned design")

    params_table = {name: {"start": float(getattr(start, name)),
                           "estimate": float(getattr(fitted, name)),
                           "ci95": list(fit.ci95[name]), "truth": truth.get(name)}
                    for name in fit.free}
    result = {
        "log": log_name, "validation_log": check_name,
        "fit": {"params": params_table, "fit_percent": fit.fit_percent[0],
                "validation_fit_percent": validation.fit_percent[0],
                "converged": fit.converged, "seconds": fit_seconds},
        "arm_mode": {"hz": wn / (2 * math.pi), "zeta": zeta,
                     "fit_draws_hz": [float(wn_draws.min() / (2 * math.pi)),
                                      float(wn_draws.max() / (2 * math.pi))],
                     "grid_hz": [float(wn_grid.min() / (2 * math.pi)),
                                 float(wn_grid.max() / (2 * math.pi))]},
        "open_loop_shapers": open_loop,
        "closed_loop": closed,
        "tuned_shaper": tuned.shaper.to_dict() if tuned.shaper is not None else None,
        "tune_seconds": tune_seconds, "seconds": time.perf_counter() - started,
    }
    (out / "result.json").write_text(json_text(result))
    (out / "report.md").write_text(_report(result))
    return result


def _report(r: dict) -> str:
    fit = r["fit"]
    lines = [
        "# sysid demo: identify → shape → tune",
        "",
        f"Log: `{r['log']}` (synthetic, `quanser2010`, encoder-quantised); validation: "
        f"`{r['validation_log']}`.",
        "",
        "## 1. Identification",
        "",
        "| parameter | start | estimate | 95 % interval | truth |",
        "|---|---|---|---|---|",
    ]
    for name, p in fit["params"].items():
        lo, hi = p["ci95"]
        lines.append(f"| {name} | {p['start']:.5g} | {p['estimate']:.5g} | "
                     f"[{lo:.5g}, {hi:.5g}] | {_fmt(p['truth'], 5)} |")
    lines += [
        "",
        f"FIT on the log: θ {fit['fit_percent']['theta']:.2f} %, α "
        f"{fit['fit_percent']['alpha']:.2f} %; on the unseen log: θ "
        f"{fit['validation_fit_percent']['theta']:.2f} %, α "
        f"{fit['validation_fit_percent']['alpha']:.2f} % ({fit['seconds']:.1f} s).",
        "",
        "![fit](fit.png)",
        "",
        "![bode](bode.png)",
        "",
        "## 2. Robust open-loop shaping",
        "",
        f"Arm mode of the fit: {r['arm_mode']['hz']:.4f} Hz, ζ = {r['arm_mode']['zeta']:.4f}. "
        f"The fit's own uncertainty moves it only over {r['arm_mode']['fit_draws_hz'][0]:.4f}–"
        f"{r['arm_mode']['fit_draws_hz'][1]:.4f} Hz (200 draws from its covariance), so the "
        f"designs are made robust to model error instead: Ks and Jl within ±20 %, arm mode "
        f"{r['arm_mode']['grid_hz'][0]:.2f}–{r['arm_mode']['grid_hz'][1]:.2f} Hz.",
        "",
        "| shaper | duration [Td] | worst V over the grid | worst residual α after a "
        "bang-bang move (nonlinear) | unshaped, same window |",
        "|---|---|---|---|---|",
    ]
    for name, s in r["open_loop_shapers"].items():
        lines.append(f"| {name} | {s['duration_td']:.3f} | {100 * s['worst_v_over_grid']:.2f} % "
                     f"| {s['worst_residual_deg']:.4f}° | "
                     f"{s['unshaped_worst_residual_deg']:.3f}° |")
    lines += [
        "",
        "![shapers](shapers.png)",
        "",
        "![unshaped move](move_unshaped.png) ![shaped move](move_robust.png)",
        "",
        "## 3. Feedback gains with a co-designed shaper, robust over the grid",
        "",
        "u = K (x_ref − x), sampled at 2 ms, ±10 V, 20° hub step; metrics measured on the "
        "sampled, saturated loop (worst case over the 9 plants; last column: nominal plant, "
        "nonlinear model, dirty-derivative velocities).",
        "",
        "| design | K | worst settling [s] | worst overshoot | worst max α | nominal "
        "settling | nonlinear + filtered settling |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c in r["closed_loop"].items():
        w, n, v = c["worst_case"], c["nominal"], c["nonlinear_filtered"]
        lines.append(
            f"| {name} | [{', '.join(f'{k:.4g}' for k in c['K'])}] | "
            f"{_fmt(w['tip_settling_s'])} | {_fmt(w['tip_overshoot_pct'], 3)} % | "
            f"{_fmt(w['max_alpha_deg'], 3)}° | {_fmt(n['tip_settling_s'])} | "
            f"{_fmt(v['tip_settling_s'])} |")
    if r["tuned_shaper"] is not None:
        sh = r["tuned_shaper"]
        lines += ["", "Co-designed reference shaper: amplitudes "
                  + ", ".join(f"{a:.4f}" for a in sh["amplitudes"]) + " at "
                  + ", ".join(f"{t:.4f}" for t in sh["times"]) + " s."]
    lines += ["", "![closed loop](closed_loop.png)", "",
              f"Total {r['seconds']:.0f} s ({r['tune_seconds']:.0f} s of it tuning).", ""]
    return "\n".join(lines)
