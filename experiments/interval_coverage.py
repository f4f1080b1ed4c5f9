"""Coverage of `sysid.fit`'s 95 % intervals when the output noise is coloured (issue 15).

Synthetic ``quanser2010`` logs (3000 samples at 2 ms, a PRBS of 0.1 s bits at ±1.5 V) with
output noise of four kinds: (a) white, (b) AR(1) with ρ = 0.9 and ρ = 0.98, σ = 3e-3 rad
stationary, (c) AR(1) ρ = 0.9 noise of 1e-3 rad and then a 4096-count encoder on θ and α.
Each seed's log is fitted from a start 10–20 % away (free Ks, Jl, Km, Kt) once per interval
method; the script counts how often each parameter's interval holds the truth. It also
counts how often ``fit(folds=3)`` flags a model error on chirp logs of the right structure
and of a two-mode link fitted as a flexible joint, and (``--resampling-seeds``) how much the
intervals of one log change when it is read at 1 ms and decimated to 2 ms.

    python experiments/interval_coverage.py [--seeds 200] [--flag-seeds 100] [--json F]
        [--methods white,hac,auto,bootstrap] [--noises "white,AR(1) rho 0.9"]
        [--resampling-seeds 40]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

import sysid
from sysid import signals

jax.config.update("jax_enable_x64", True)

TRUTH = sysid.load_params("quanser2010")
FREE = ("Ks", "Jl", "Km", "Kt")
START = TRUTH.replace(Ks=0.8 * TRUTH.Ks, Jl=1.2 * TRUTH.Jl, Km=1.1 * TRUTH.Km, Kt=0.9 * TRUTH.Kt)
DT, SAMPLES = 0.002, 3000
NOISES = {  # name: (rho, stationary sigma [rad], encoder counts per revolution or None)
    "white": (0.0, 3e-3, None),
    "AR(1) rho 0.9": (0.9, 3e-3, None),
    "AR(1) rho 0.98": (0.98, 3e-3, None),
    "quantised + AR(1) rho 0.9": (0.9, 1e-3, 4096),
}
METHODS = ("white", "hac", "auto")
"""The interval methods compared by default (``--methods`` adds ``bootstrap``)."""


def ar1(rng: np.random.Generator, rho: float, sigma: float, shape: tuple[int, int]) -> np.ndarray:
    """Stationary AR(1) noise (channels, N) of standard deviation ``sigma``."""
    shocks = rng.normal(0.0, sigma * np.sqrt(1 - rho ** 2), shape)
    out = np.empty(shape)
    out[:, 0] = rng.normal(0.0, sigma, shape[0])
    for k in range(1, shape[1]):
        out[:, k] = rho * out[:, k - 1] + shocks[:, k]
    return out


def coloured_log(seed: int, rho: float, sigma: float, counts: int | None = None,
                 samples: int = SAMPLES) -> sysid.Experiment:
    """One seed's log of the true ``quanser2010`` plant with the given output noise."""
    rng = np.random.default_rng(seed)
    u = signals.prbs(samples, DT, amplitude=1.5, seed=seed, bit_time=0.1)
    traj = sysid.simulate(TRUTH, u, dt=DT)
    angles = np.stack([np.asarray(traj.theta), np.asarray(traj.alpha)])
    angles = angles + ar1(rng, rho, sigma, angles.shape)
    if counts is not None:
        step = 2 * np.pi / counts
        angles = np.round(angles / step) * step
    return sysid.Experiment(t=DT * np.arange(samples), u=u, theta=angles[0], alpha=angles[1],
                            dt=DT)


LINK = TRUTH.replace(Jl2=2e-4, Ks2=2e-4 * (6.3 * (TRUTH.Ks / TRUTH.Jl) ** 0.5) ** 2, Bl2=2e-5,
                     c2=0.6)
"""The truth with a second link mode at 6.3 f1, which a flexjoint model lacks."""


def chirp_log(params: sysid.Params, plant: str, seed: int,
              samples: int = SAMPLES) -> sysid.Experiment:
    """A 0.3-15 Hz chirp at ±1.5 V (each third of the log excites other frequencies), white
    output noise of 3e-3 rad: the fold test's log."""
    u = signals.chirp(samples, DT, amplitude=1.5, f0=0.3, f1=15.0)
    traj = sysid.simulate(params, u, dt=DT, plant=plant)
    noise = np.random.default_rng(seed).normal(0.0, 3e-3, (2, samples))
    return sysid.Experiment(t=DT * np.arange(samples), u=u,
                            theta=np.asarray(traj.output("theta")) + noise[0],
                            alpha=np.asarray(traj.output("alpha")) + noise[1], dt=DT)


def fine_log(seed: int, rho: float, sigma: float = 3e-3,
             samples: int = 2 * SAMPLES) -> sysid.Experiment:
    """One seed's log of the true plant sampled at 1 ms (the same PRBS, 0.1 s bits), AR(1)
    output noise of ``rho`` per millisecond: the resampling study's log."""
    dt = DT / 2
    rng = np.random.default_rng(seed)
    u = signals.prbs(samples, dt, amplitude=1.5, seed=seed, bit_time=0.1)
    traj = sysid.simulate(TRUTH, u, dt=dt)
    noise = ar1(rng, rho, sigma, (2, samples))
    return sysid.Experiment(t=dt * np.arange(samples), u=u, theta=np.asarray(traj.theta)
                            + noise[0], alpha=np.asarray(traj.alpha) + noise[1], dt=dt)


def resampling_ratios(seeds: int, rho: float, ci: str = "auto") -> np.ndarray:
    """(seeds, 4): each free parameter's std from the 2 ms decimation of :func:`fine_log`
    over its std from the 1 ms log itself (1 where the intervals are the same)."""
    ratios = []
    for seed in range(seeds):
        fine = fine_log(seed, rho)
        std = [sysid.fit(record, START, free=FREE, ci=ci).std
               for record in (fine, sysid.data.resample(fine, DT))]
        ratios.append([std[1][name] / std[0][name] for name in FREE])
    return np.array(ratios)


def flag_rates(seeds: int, folds: int = 3) -> dict[str, float]:
    """How often ``fit(folds=...)`` raises the model-error flag on chirp logs of the right
    structure (flexjoint) and of a wrong one (a flexlink:2 log fitted as flexjoint)."""
    flags = {"right structure": 0, "wrong structure": 0}
    for seed in range(seeds):
        for name, (params, plant) in {"right structure": (TRUTH, "flexjoint"),
                                      "wrong structure": (LINK, "flexlink:2")}.items():
            result = sysid.fit(chirp_log(params, plant, seed), START, free=FREE, folds=folds)
            flags[name] += result.folds.model_error
    return {name: count / seeds for name, count in flags.items()}


def covered(result: sysid.FitResult) -> dict[str, bool]:
    """Whether each free parameter's 95 % interval holds the truth."""
    return {name: bool(result.ci95[name] is not None
                       and result.ci95[name][0] < float(getattr(TRUTH, name))
                       < result.ci95[name][1]) for name in FREE}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=200)
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma-separated ci options (also: bootstrap)")
    parser.add_argument("--noises", default=",".join(NOISES),
                        help="comma-separated noise kinds, of: " + ", ".join(NOISES))
    parser.add_argument("--flag-seeds", type=int, default=100,
                        help="seeds of the model-error flag study (0: skip it)")
    parser.add_argument("--resampling-seeds", type=int, default=40,
                        help="seeds of the 1 ms / 2 ms study (0: skip it)")
    parser.add_argument("--json", help="write the table here")
    args = parser.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(","))
    noises = {name: NOISES[name.strip()] for name in args.noises.split(",")}
    table = {}
    if args.flag_seeds:
        tick = time.perf_counter()
        table["model-error flag"] = flag_rates(args.flag_seeds)
        print(f"model-error flag (3 folds, chirp logs, {args.flag_seeds} seeds): "
              + ", ".join(f"{k} {100 * v:.0f} %" for k, v in table["model-error flag"].items())
              + f" ({time.perf_counter() - tick:.0f} s)", flush=True)
    for rho in ((0.0, 0.95, 0.99) if args.resampling_seeds else ()):
        tick = time.perf_counter()
        ratios = resampling_ratios(args.resampling_seeds, rho)
        within = np.mean(np.abs(ratios - 1) <= 0.15, axis=0)
        table[f"resampling, AR(1) rho {rho} per ms"] = {
            "mean_ratio": dict(zip(FREE, ratios.mean(0).tolist(), strict=True)),
            "median_ratio": dict(zip(FREE, np.median(ratios, 0).tolist(), strict=True)),
            "within_15_percent": dict(zip(FREE, within.tolist(), strict=True))}
        print(f"2 ms std / 1 ms std, AR(1) rho {rho} per ms, {args.resampling_seeds} seeds: "
              + "  ".join(f"{k} mean {m:.2f} median {d:.2f} ({100 * w:.0f} % within 15 %)"
                          for k, m, d, w in zip(FREE, ratios.mean(0), np.median(ratios, 0),
                                                within, strict=True))
              + f" ({time.perf_counter() - tick:.0f} s)", flush=True)
    for noise, (rho, sigma, counts) in (noises.items() if args.seeds > 0 else ()):
        tick = time.perf_counter()
        hits = {m: dict.fromkeys(FREE, 0) for m in methods}
        chose_hac = 0
        for seed in range(args.seeds):
            record = coloured_log(seed, rho, sigma, counts)
            for method in methods:
                result = sysid.fit(record, START, free=FREE, ci=method)
                for name, inside in covered(result).items():
                    hits[method][name] += inside
                chose_hac += method == "auto" and result.ci_method == "hac"
        table[noise] = {"coverage": {m: {k: v / args.seeds for k, v in h.items()}
                                     for m, h in hits.items()},
                        "auto_chose_hac": chose_hac / args.seeds,
                        "seconds": time.perf_counter() - tick}
        row = "  ".join(f"{m} " + " ".join(f"{k} {100 * v:.0f}" for k, v in c.items())
                        for m, c in table[noise]["coverage"].items())
        print(f"{noise:<28} {row}  (auto chose hac in {100 * chose_hac / args.seeds:.0f} %; "
              f"{table[noise]['seconds']:.0f} s)", flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"seeds": args.seeds, "cases": table}, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
