"""OE against PEM on closed-loop synthetic logs, over many seeds (issue 18's bias table and
coverage).

Each seed's log is ``control.closed_loop_log`` of ``quanser2010`` under its LQR gains, the
reference either ±20° square steps of 1 s (``--reference squares``, five steps in the
record) or random steps (``--reference steps``: a new level, uniform in ±20°, every 0.1 s:
the richer excitation an identification run would use), 5000 samples at 2 ms, a white hub
torque of the given level held over each sample, the 50 Hz dirty derivative in the loop and
4096-count encoders (or, with ``--white``, white encoder noise of one count's standard
deviation, 4.4e-4 rad, instead of the quantiser). Each log is fitted by output error and by
prediction error from the same start (Ks ×0.8, Jl ×1.2, Km ×1.1, Kt ×0.9; free Ks, Jl, Km,
Kt), and the script reports per criterion and level: the mean and largest worst-parameter
error, how often each 95 % interval holds the truth, how often the residuals (OE) or
innovations (PEM) pass the whiteness test, the fits' median times and the median over
seeds of the PEM / OE time ratio.

    python experiments/pem_coverage.py [--seeds 100] [--torques 0.005,0.0125,0.03] [--white]
                                       [--reference squares|steps] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sysid  # noqa: E402
from sysid import control  # noqa: E402

TRUTH = sysid.load_params("quanser2010")
FREE = ("Ks", "Jl", "Km", "Kt")
SAMPLES, DT = 5000, 0.002
START = TRUTH.replace(Ks=0.8 * TRUTH.Ks, Jl=1.2 * TRUTH.Jl, Km=1.1 * TRUTH.Km,
                      Kt=0.9 * TRUTH.Kt)
COUNT = 2 * np.pi / 4096


def square() -> np.ndarray:
    t = np.arange(SAMPLES) * DT
    return np.radians(20.0) * np.sign(np.sin(2 * np.pi * 0.5 * t + 1e-9))


def random_steps(seed: int, hold: int = 50) -> np.ndarray:
    """A new hub level, uniform in ±20°, every ``hold`` samples (its own random stream)."""
    levels = np.random.default_rng([seed, 1]).uniform(-20.0, 20.0, -(-SAMPLES // hold))
    return np.radians(np.repeat(levels, hold)[:SAMPLES])


def one_seed(seed: int, torque: float, white: bool, reference: str = "squares") -> dict:
    noise = dict(noise=COUNT / np.sqrt(12)) if white else dict(quantize=4096)
    target = square() if reference == "squares" else random_steps(seed)
    log = control.closed_loop_log(TRUTH, np.asarray(control.lqr(TRUTH)), target,
                                  torque_noise=torque, seed=seed, **noise)
    out = {}
    for criterion in ("oe", "pem"):
        tick = time.perf_counter()
        result = sysid.fit(log, START, free=FREE, criterion=criterion)
        seconds = time.perf_counter() - tick
        errors = {n: float(getattr(result.params, n) / getattr(TRUTH, n) - 1) * 100
                  for n in FREE}
        covered = {n: bool(result.ci95[n][0] <= float(getattr(TRUTH, n)) <= result.ci95[n][1])
                   for n in FREE}
        out[criterion] = {"seconds": seconds, "errors_percent": errors, "covered": covered,
                          "white": all(t.white for t in result.whiteness[0].values())}
    return out


def summary(runs: list[dict], criterion: str) -> dict:
    worst = [max(abs(v) for v in r[criterion]["errors_percent"].values()) for r in runs]
    return {
        "mean_worst_error_percent": float(np.mean(worst)),
        "max_worst_error_percent": float(np.max(worst)),
        "mean_error_percent": {n: float(np.mean([r[criterion]["errors_percent"][n]
                                                 for r in runs])) for n in FREE},
        "coverage_percent": {n: float(100 * np.mean([r[criterion]["covered"][n]
                                                     for r in runs])) for n in FREE},
        "white_percent": float(100 * np.mean([r[criterion]["white"] for r in runs])),
        "median_seconds": float(np.median([r[criterion]["seconds"] for r in runs])),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--torques", default="0.005,0.0125,0.03",
                        help="hub torque levels [N m per sample], comma-separated")
    parser.add_argument("--white", action="store_true",
                        help="white encoder noise instead of the 4096-count quantiser")
    parser.add_argument("--reference", choices=("squares", "steps"), default="squares",
                        help="the loop's reference: 1 s squares or 0.1 s random steps")
    parser.add_argument("--json", help="write every number here")
    args = parser.parse_args(argv)
    levels = [float(v) for v in args.torques.split(",")]
    document = {"seeds": args.seeds, "white": args.white, "reference": args.reference,
                "levels": {}}
    for torque in levels:
        runs = [one_seed(1000 + s, torque, args.white, args.reference)
                for s in range(args.seeds)]
        level = {c: summary(runs, c) for c in ("oe", "pem")}
        level["pem_over_oe_time"] = float(np.median([r["pem"]["seconds"] / r["oe"]["seconds"]
                                                     for r in runs]))
        document["levels"][str(torque)] = level
        print(f"torque {torque:g} N m: PEM / OE time, median over seeds "
              f"{level['pem_over_oe_time']:.2f}", flush=True)
        for c in ("oe", "pem"):
            s = level[c]
            coverage = ", ".join(f"{n} {v:.0f} %" for n, v in s["coverage_percent"].items())
            print(f"torque {torque:g} N m, {c}: worst error mean "
                  f"{s['mean_worst_error_percent']:.2f} % "
                  f"(max {s['max_worst_error_percent']:.2f} %); coverage {coverage}; white "
                  f"{s['white_percent']:.0f} %; median {s['median_seconds']:.2f} s", flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(document, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
