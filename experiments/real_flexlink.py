"""Fit the real Quanser SRV02 flexible-link log (Leylaz et al. 2020) and validate open-loop.

Fits Ks, Jl, Km, Kt and the hub's Coulomb friction Tc on the nonlinear model to the first
half of the record (2.5 s), then simulates the second half from the logged voltage with the
parameters held (its initial state estimated, as MATLAB ``compare`` does) and reports FIT %
for θ and α on both halves, a figure, and where the remaining error sits in frequency.

The log is read from ``../shared/data/real/quanser_srv02_flexlink_leylaz2020`` (it may not
be redistributed); without it the script says so and exits 0.

    python experiments/real_flexlink.py [--data DIR] [--out real_flexlink.png] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.signal  # noqa: E402

import sysid  # noqa: E402

DEFAULT_DATA = (Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
                / "quanser_srv02_flexlink_leylaz2020")
FREE = ("Ks", "Jl", "Km", "Kt", "Tc")


def starting_parameters() -> sysid.Params:
    """The source's nominal rig: SRV02 high gear, Jeq = 0.002084 kg m² (no ROTFLEX load),
    link m = 0.065 kg, L = 0.419 m (Jl = m L²/3), Ks ≈ 1.3 N m/rad, Beq = 0.015; a guess of
    10 mN m for the Coulomb friction."""
    return sysid.load_params("quanser2010").replace(
        Jh=2.084e-3, Jl=0.065 * 0.419**2 / 3, Ks=1.3, Beq=0.015, m=0.065, h=0.419 / 2,
        Tc=0.01)


def halves(record: sysid.Experiment) -> tuple[sysid.Experiment, sysid.Experiment]:
    n = len(record.t) // 2

    def part(rows: slice) -> sysid.Experiment:
        return dataclasses.replace(record, t=record.t[rows] - record.t[rows][0],
                                   u=record.u[rows], theta=record.theta[rows],
                                   alpha=record.alpha[rows])

    return part(slice(0, n)), part(slice(n, None))


def residual_spectrum(record: sysid.Experiment, alpha_model: np.ndarray, *, split_hz=10.0):
    """Where the α error lives: the share of its variance above ``split_hz``, the mean
    voltage→residual coherence there, and the FIT % that error alone would still allow."""
    fs = 1.0 / record.dt
    residual = np.asarray(record.alpha) - alpha_model
    f, power = scipy.signal.welch(residual, fs=fs, nperseg=256)
    _, coherence = scipy.signal.coherence(record.u, residual, fs=fs, nperseg=256)
    high = f >= split_hz
    high_variance = float(np.sum(power[high]) * (f[1] - f[0]))
    share = high_variance / float(np.sum(power) * (f[1] - f[0]))
    ceiling = 100 * (1 - np.sqrt(high_variance / np.var(record.alpha)))
    return {"split_hz": split_hz, "share_above": share,
            "coherence_above": float(np.mean(coherence[high])), "fit_ceiling_pct": ceiling}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of the .mat files")
    parser.add_argument("--out", type=Path, default=Path("real_flexlink.png"), help="figure")
    parser.add_argument("--json", type=Path, help="write the numbers here")
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"skipped: the real log folder {args.data} is not here")
        return 0
    record = sysid.load_quanser_flexlink(args.data)
    train, test = halves(record)
    start = time.perf_counter()
    result = sysid.fit(train, starting_parameters(), free=FREE, method="ode")
    seconds = time.perf_counter() - start
    check = sysid.compare(test, result.params, method="ode")
    print(f"fitted {', '.join(FREE)} on the first {train.t[-1] + train.dt:.2f} s in "
          f"{seconds:.1f} s ({result.iterations} LM iterations, converged: {result.converged})")
    for name in FREE:
        low, high = result.ci95[name]
        print(f"  {name:<3} = {getattr(result.params, name):.5g}  "
              f"(95 % interval {low:.5g} … {high:.5g})")
    fit, val = result.fit_percent[0], check.fit_percent[0]
    print(f"FIT on the fitted half:     θ {fit['theta']:.1f} %, α {fit['alpha']:.1f} %")
    print(f"FIT on the validation half: θ {val['theta']:.1f} %, α {val['alpha']:.1f} %")
    spectrum = residual_spectrum(test, check.states[0][:, 1])
    print(f"validation α error: {100 * spectrum['share_above']:.0f} % of its variance above "
          f"{spectrum['split_hz']:g} Hz, coherence with the voltage there "
          f"{spectrum['coherence_above']:.2f}; a model exact below {spectrum['split_hz']:g} Hz "
          f"would still be limited to α FIT ≈ {spectrum['fit_ceiling_pct']:.1f} %")

    from sysid.plots import plot_fit

    plot_fit([train, test], [result.states[0], check.states[0]], args.out,
             title="Quanser SRV02 flexible link: fitted half (left) and validation half")
    print(f"wrote {args.out}")
    if args.json:
        args.json.write_text(json.dumps({
            "params": {name: getattr(result.params, name) for name in FREE},
            "ci95": {name: list(result.ci95[name]) for name in FREE},
            "fit_percent": fit, "validation_fit_percent": val,
            "residual_spectrum": spectrum, "fit_seconds": seconds}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
