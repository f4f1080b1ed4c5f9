"""Structure selection on the real Quanser SRV02 flexible-link log (Leylaz et al. 2020).

The 5 s log is split in halves. For each split (fit the first half, validate on the second,
and the reverse) :func:`sysid.select` fits the candidate structures below and ranks them by
open-loop FIT on the held-out half (MATLAB ``compare``: from an estimated initial state;
also reported from rest), with AIC, residual whiteness and the physicality checks. The
script prints both candidate tables, the chosen structure's parameters with intervals, the
residual spectrum of the held-out α error, and the H1 estimate of the whole log against the
chosen model at the two link modes; it writes an overlay figure and, with ``--json``, every
number.

The log is read from ``../shared/data/real/quanser_srv02_flexlink_leylaz2020`` (it may not
be redistributed); without it the script says so and exits 0.

    python experiments/real_flexlink.py [--data DIR] [--out real_flexlink.png] [--json FILE]
                                        [--quick]

``--quick`` tries only the one-mode baseline and the two-mode link with one sample of delay,
without the cross-check refits (what the test suite runs).
"""

from __future__ import annotations

import argparse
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
BASELINE = "flexjoint free=Ks,Jl,Km,Kt,Tc"
CANDIDATES = (
    BASELINE,
    "flexjoint free=Ks,Jl,Km,Kt,Tc,u0,gs",
    "flexlink:2 free=Ks,Jl,Km,Kt,Tc,u0,gs,Ks2,Jl2,c2 delay=0:1",
)
QUICK = (BASELINE, "flexlink:2 free=Ks,Jl,Km,Kt,Tc,u0,gs,Ks2,Jl2,c2 delay=1")
SPLITS = {"first half -> second": (0, 1), "second half -> first": (1, 0)}


def starting_parameters() -> sysid.Params:
    """The source's nominal rig: SRV02 high gear, Jeq = 0.002084 kg m² (no ROTFLEX load),
    link m = 0.065 kg, L = 0.419 m (Jl = m L²/3), Ks ≈ 1.3 N m/rad, Beq = 0.015; a guess of
    10 mN m for the Coulomb friction; for a second bending mode, a tenth of the link inertia
    at 19 Hz hub-held (a uniform clamped-free beam's f2/f1 ≈ 6.3 times the first mode's
    ≈ 3 Hz), 3 % damped, gauge weight 1."""
    jl = 0.065 * 0.419**2 / 3
    jl2 = 0.1 * jl
    ks2 = jl2 * (2 * np.pi * 19.0) ** 2
    return sysid.load_params("quanser2010").replace(
        Jh=2.084e-3, Jl=jl, Ks=1.3, Beq=0.015, m=0.065, h=0.419 / 2, Tc=0.01,
        Jl2=jl2, Ks2=ks2, Bl2=2 * 0.03 * np.sqrt(ks2 * jl2), c2=1.0)


def halves(record: sysid.Experiment) -> tuple[sysid.Experiment, sysid.Experiment]:
    """The first and the last half of the record, each with its time from 0."""
    middle = len(record.t) // 2 * record.dt
    return sysid.data.crop(record, None, middle), sysid.data.crop(record, middle, None)


def residual_spectrum(record: sysid.Experiment, alpha_model: np.ndarray, *, split_hz=10.0):
    """Where the α error lives: the share of its variance above ``split_hz``, the mean
    voltage→residual coherence there and in 40–80 Hz, and the FIT % that the error above
    ``split_hz`` alone would still allow."""
    fs = 1.0 / record.dt
    residual = np.asarray(record.alpha) - alpha_model
    f, power = scipy.signal.welch(residual, fs=fs, nperseg=256)
    _, coherence = scipy.signal.coherence(record.u, residual, fs=fs, nperseg=256)
    high = f >= split_hz
    band = (f >= 40) & (f <= 80)
    high_variance = float(np.sum(power[high]) * (f[1] - f[0]))
    share = high_variance / float(np.sum(power) * (f[1] - f[0]))
    ceiling = 100 * (1 - np.sqrt(high_variance / np.var(record.alpha)))
    return {"split_hz": split_hz, "share_above": share,
            "coherence_above": float(np.mean(coherence[high])),
            "share_40_80_hz": float(np.sum(power[band]) / np.sum(power)),
            "coherence_40_80_hz": float(np.mean(coherence[band])),
            "fit_ceiling_pct": ceiling}


def measured_alpha(result: sysid.CandidateResult, k: int = 0) -> np.ndarray:
    """The chosen model's α as the gauge reads it on validation record ``k`` (N,)."""
    plant = sysid.get_plant(result.candidate.plant)
    y = np.asarray(plant.outputs(result.fit.params, result.validation.states[k]))
    return y[:, plant.output_names.index("alpha")]


def study(record: sysid.Experiment, candidates=CANDIDATES, *, cross_check: bool = True):
    """Both splits' :class:`~sysid.Selection` and their wall times [s]."""
    parts = halves(record)
    out = {}
    for name, (a, b) in SPLITS.items():
        tick = time.perf_counter()
        out[name] = (sysid.select(parts[a], candidates, init=starting_parameters(),
                                  validate=parts[b], cross_check=cross_check),
                     time.perf_counter() - tick)
    return parts, out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of the .mat files")
    parser.add_argument("--out", type=Path, default=Path("real_flexlink.png"), help="figure")
    parser.add_argument("--json", type=Path, help="write the numbers here")
    parser.add_argument("--quick", action="store_true", help="two candidates, no cross-check")
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"skipped: the real log folder {args.data} is not here")
        return 0
    from sysid.cli.select import selection_table

    record = sysid.load_quanser_flexlink(args.data)
    parts, selections = study(record, QUICK if args.quick else CANDIDATES,
                              cross_check=not args.quick)
    numbers = {}
    for name, (selection, seconds) in selections.items():
        best = selection.best
        held = parts[SPLITS[name][1]]
        spectrum = residual_spectrum(held, measured_alpha(best))
        print(f"\n== {name} ({seconds:.0f} s for {len(selection.ranked)} candidates)")
        print(selection_table(selection))
        print(f"held-out α error: {100 * spectrum['share_above']:.0f} % of its variance above "
              f"{spectrum['split_hz']:g} Hz (voltage coherence there "
              f"{spectrum['coherence_above']:.2f}); 40-80 Hz: "
              f"{100 * spectrum['share_40_80_hz']:.0f} % of it, coherence "
              f"{spectrum['coherence_40_80_hz']:.2f}")
        numbers[name] = {**selection.to_dict(), "seconds": seconds, "residual_spectrum": spectrum}
    chosen = selections["first half -> second"][0].best
    measured = sysid.empirical_frequency_response(record, segment_length=512)
    plant = sysid.get_plant(chosen.candidate.plant)
    modes = sysid.modes(chosen.fit.params, plant=plant)
    pair_hz = [float(v) for v in np.asarray(modes.pair_hz) if np.isfinite(v)]
    peaks = []
    for hz in pair_hz:
        near = (measured.frequency_hz > 0.7 * hz) & (measured.frequency_hz < 1.3 * hz)
        if near.any():
            k = np.argmax(np.abs(measured.response[near, 1]))
            peaks.append(float(measured.frequency_hz[near][k]))
    print(f"\nchosen model's link modes {', '.join(f'{v:.2f}' for v in pair_hz)} Hz; the H1 "
          f"estimate's V->alpha peaks near them at {', '.join(f'{v:.2f}' for v in peaks)} Hz")
    numbers["modes_hz"], numbers["h1_peaks_hz"] = pair_hz, peaks

    from sysid.plots import plot_candidates

    first = next(iter(selections.values()))[0]
    plot_candidates([parts[1]], {
        f"{rank}. {r.candidate.plant}, {len(r.candidate.free)} free, d={r.delay}": [np.stack(
            [np.asarray(sysid.get_plant(r.candidate.plant).outputs(r.fit.params, x))[:, i]
             for i in (0, 1)], axis=1) for x in r.validation.states]
        for rank, r in enumerate(first.ranked[:3], start=1)}, args.out,
        title="SRV02 flexible link: fitted on the first half, open loop on the second")
    print(f"wrote {args.out}")
    if args.json:
        args.json.write_text(json.dumps(numbers, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
