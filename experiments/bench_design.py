"""Benchmark: the gradient-based shaper designer and gain tuner against derivative-free search.

What a user without sysid would do is a derivative-free search (scipy Nelder–Mead, as
SHAPING.md's reference optimum was found, or differential evolution) on the same objective.
Both sides get the same problem, in the same run:

- **Shaper** (SHAPING.md, ωn = 2π·3 rad/s, ζ = 0.02): least worst-case V over ±20 % of ωn,
  positive amplitudes, duration ≤ 1.0 Td (3 impulses) and ≤ 1.5 Td (4 impulses). sysid:
  ``shaping.design``. Reference: Nelder–Mead (8 starts) and differential evolution on the
  maximum of V over a 401-point band grid, amplitudes by softmax and times sorted within the
  duration. Every result's worst case is then measured on one 20 001-point grid.
- **Gains** (``quanser2010``, 20° step, 2 ms, ±10 V, max |α| ≤ 3°, tip overshoot ≤ 2 %):
  the fastest 2 % tip settling. sysid: ``control.tune``. Reference: Nelder–Mead from the LQR
  gain on the measured settling time plus quadratic penalties on the constraints (the
  SHAPING.md recipe), on the same jitted sampled loop. Robust: the same over the Ks, Jl ×
  {0.8, 1, 1.2} grid (overshoot ≤ 2.5 %), minimax. Each gain problem also gets its time
  bound (``control.time_bound``: the shortest settling any input within ±10 V reaches, for
  the grid one input shared by the nine plants), and every design's settling as a multiple
  of it; and the two-degree-of-freedom design (``tune(feedforward=True)``: u_ff tuned with
  K from the bound's input), timed with its own bound computation.

Times are wall times after a first call that compiles (reported apart).

    python experiments/bench_design.py [--quick] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import sysid  # noqa: E402
from sysid import control, shaping  # noqa: E402

WN, ZETA = 2 * math.pi * 3.0, 0.02
TD = 2 * math.pi / (WN * math.sqrt(1 - ZETA**2))
FINE = np.linspace(0.8, 1.2, 20001) * WN


def true_worst(shaper) -> float:
    return float(np.max(np.asarray(shaping.residual_vibration(shaper, FINE, ZETA))))


def derivative_free_shaper(n: int, duration: float, *, method: str, starts: int, seed: int):
    grid = jnp.asarray(np.linspace(0.8, 1.2, 401) * WN)

    def decode(z):
        a = np.exp(z[:n] - np.max(z[:n]))
        a /= a.sum()
        times = np.sort(np.clip(z[n:], 0.0, 1.0)) * duration
        return shaping.Shaper(a, np.concatenate([[0.0], times]))

    v = jax.jit(lambda a, t: jnp.max(shaping.residual_vibration(shaping.Shaper(a, t), grid,
                                                                 ZETA)))

    def objective(z):
        s = decode(z)
        return float(v(jnp.asarray(s.amplitudes), jnp.asarray(s.times)))

    rng = np.random.default_rng(seed)
    best = None
    if method == "nelder-mead":
        for k in range(starts):
            z0 = np.concatenate([np.zeros(n), np.linspace(0, 1, n)[1:]]) if k == 0 else \
                np.concatenate([rng.normal(0, 0.5, n), np.sort(rng.uniform(0, 1, n - 1))])
            res = scipy.optimize.minimize(objective, z0, method="Nelder-Mead",
                                          options={"maxiter": 4000, "xatol": 1e-8,
                                                   "fatol": 1e-10})
            if best is None or res.fun < best.fun:
                best = res
    else:
        bounds = [(-4, 4)] * n + [(0, 1)] * (n - 1)
        best = scipy.optimize.differential_evolution(objective, bounds, seed=seed,
                                                     tol=1e-10, maxiter=600, polish=True)
    return decode(best.x)


def shaper_rows(quick: bool) -> list[dict]:
    rows = []
    for td, n in ((1.0, 3), (1.5, 4)):
        duration = td * TD
        shaping.design(WN, ZETA, max_duration=duration, band=0.2)  # compile
        tick = time.perf_counter()
        ours = shaping.design(WN, ZETA, max_duration=duration, band=0.2)
        ours_s = time.perf_counter() - tick
        rows.append({"problem": f"shaper ±20 %, ≤ {td:g} Td", "tool": "sysid shaping.design",
                     "seconds": ours_s, "worst_v_pct": 100 * true_worst(ours.shaper)})
        for method, starts in (("nelder-mead", 2 if quick else 8),
                               ("differential-evolution", 1)):
            if quick and method == "differential-evolution":
                continue
            tick = time.perf_counter()
            shaper = derivative_free_shaper(n, duration, method=method, starts=starts, seed=1)
            rows.append({"problem": f"shaper ±20 %, ≤ {td:g} Td",
                         "tool": f"scipy {method}" + (f" ({starts} starts)"
                                                      if method == "nelder-mead" else ""),
                         "seconds": time.perf_counter() - tick,
                         "worst_v_pct": 100 * true_worst(shaper)})
    return rows


def derivative_free_gains(params, samples, *, max_overshoot: float, max_iter: int):
    step = math.radians(20.0)
    ref = control.step_reference(step, 1.5, 0.002)
    where = params if samples is None else samples
    k0 = control.lqr(params)
    t = np.arange(ref.size) * 0.002

    loop = jax.jit(lambda k: control.closed_loop(where, k, ref))

    def objective(z):
        lp = loop(jnp.asarray(z * k0))
        tip = np.asarray(lp.tip).reshape(-1, t.size)
        alpha = np.degrees(np.max(np.abs(np.asarray(lp.alpha))))
        outside = np.abs(tip - step) > 0.02 * step
        last = np.array([t[np.flatnonzero(o)[-1]] if o.any() else 0.0 for o in outside])
        settle = float(np.max(last))
        over = float(np.max(100 * (tip.max(axis=1) - step) / step))
        if not np.all(np.isfinite(tip)):
            return 1e6
        return settle + 10 * max(0.0, alpha - 3.0) ** 2 + 10 * max(0.0, over - max_overshoot) ** 2

    objective(np.ones(4))  # compile
    tick = time.perf_counter()
    res = scipy.optimize.minimize(objective, np.ones(4), method="Nelder-Mead",
                                  options={"maxiter": max_iter, "xatol": 1e-6, "fatol": 1e-6})
    seconds = time.perf_counter() - tick
    gains = res.x * k0
    m = control.loop_metrics(control.closed_loop(where, gains, ref)).worst()
    return gains, m, seconds, res.nfev


def gain_rows(quick: bool) -> list[dict]:
    q = sysid.load_params("quanser2010")
    grid = control.grid_samples(q, {"Ks": 0.2, "Jl": 0.2})
    rows = []
    for label, samples, over in (("gains, nominal", None, 2.0),
                                 ("gains, robust 3×3 grid", grid, 2.5)):
        bound = control.time_bound(q if samples is None else samples,
                                   max_overshoot=over / 100)
        rows.append({"problem": label, "tool": "LP time bound (HiGHS, warm-started dual)",
                     "seconds": bound.seconds, "bound_s": bound.settling_s,
                     "plants": bound.plants})
        tick = time.perf_counter()
        control.tune(q, samples=samples, max_overshoot_pct=over)
        first = time.perf_counter() - tick
        tick = time.perf_counter()
        ours = control.tune(q, samples=samples, max_overshoot_pct=over)
        seconds = time.perf_counter() - tick
        m = ours.worst_case if samples is not None else ours.metrics
        rows.append({"problem": label, "tool": "sysid control.tune", "seconds": seconds,
                     "first_call_seconds": first, "settling_s": float(m.tip_settling_s),
                     "overshoot_pct": float(m.tip_overshoot_pct),
                     "max_alpha_deg": float(m.max_alpha_deg),
                     "meets": bool(ours.feasible),
                     "bound_ratio": bound.ratio(float(m.tip_settling_s))})
        tick = time.perf_counter()
        two_dof = control.tune(q, samples=samples, max_overshoot_pct=over, feedforward=True)
        m = two_dof.worst_case if samples is not None else two_dof.metrics
        rows.append({"problem": label, "tool": "sysid control.tune(feedforward=True)",
                     "seconds": time.perf_counter() - tick, "settling_s": float(m.tip_settling_s),
                     "overshoot_pct": float(m.tip_overshoot_pct),
                     "max_alpha_deg": float(m.max_alpha_deg), "meets": bool(two_dof.feasible),
                     "bound_ratio": bound.ratio(float(m.tip_settling_s))})
        gains, m, nm_seconds, nfev = derivative_free_gains(
            q, samples, max_overshoot=over, max_iter=300 if quick else 2000)
        meets = (math.isfinite(float(m.tip_settling_s)) and m.max_alpha_deg <= 3.0
                 and m.tip_overshoot_pct <= over)
        rows.append({"problem": label, "tool": f"scipy Nelder-Mead ({nfev} loops)",
                     "seconds": nm_seconds, "settling_s": float(m.tip_settling_s),
                     "overshoot_pct": float(m.tip_overshoot_pct),
                     "max_alpha_deg": float(m.max_alpha_deg), "meets": bool(meets),
                     "bound_ratio": bound.ratio(float(m.tip_settling_s))})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer starts and iterations")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args(argv)
    print(f"machine: {platform.processor() or platform.machine()}, jax {jax.__version__}")
    rows = shaper_rows(args.quick) + gain_rows(args.quick)
    for row in rows:
        if "worst_v_pct" in row:
            quality = f"worst V {row['worst_v_pct']:.4f} %"
        elif "bound_s" in row:
            quality = f"no input settles before {row['bound_s']:.3f} s ({row['plants']} plants)"
        else:
            quality = (f"settling {row['settling_s']:.4f} s ({row['bound_ratio']:.2f}× the "
                       f"bound), overshoot {row['overshoot_pct']:.2f} %, max α "
                       f"{row['max_alpha_deg']:.2f}°, meets: {row['meets']}")
        print(f"{row['problem']:<26} {row['tool']:<40} {row['seconds']:8.2f} s  {quality}")
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(rows, stream, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
