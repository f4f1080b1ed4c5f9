"""The second rig end to end: the CU Boulder ASEN 2003 rotary flexible arm, as recorded.

Reads both lab stations' runs from ``../shared/data/real/cu_asen2003_flexarm/`` with the
loader's options alone (columns by position, the millisecond clock, the tip deflection in m
over the 0.45 m arm, each station's sign as :func:`sysid.fit_checks.deflection_sign` finds
it), decimated to 2 ms; starts from the lab's rig constants (:func:`sysid.rig.from_rig`);
for each station fits candidate structures on the first 5 s and ranks them on the last 5 s
(:func:`sysid.select`), then scores the chosen model of each station on the other station's
last 5 s. Skips when the logs are absent.

    python experiments/second_rig.py [--json numbers.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

import sysid
from sysid.fit_checks import deflection_sign
from sysid.rig import from_rig

jax.config.update("jax_enable_x64", True)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "cu_asen2003_flexarm"
STATIONS = {"unit 6": "4PM_Group37_FlexArm_Unit6.txt", "unit 7": "Unit7_Flex_trial1.txt"}
ARM_LENGTH = 0.45
"""m: the arm of the lab's code; the tip deflection over it is α."""

CANDIDATES = (
    "flexjoint free=Ks,Jl,Km,Kt",
    "flexjoint free=Ks,Jl,Km,Kt,Beq,Bl,u0",
    "flexjoint free=Ks,Jl,Km,Kt,Tc",
    "flexjoint free=Ks,Jl,Km,Kt,Tc,Beq,Bl",
    "flexjoint free=Ks,Jl,Km,Kt,Beq,Bl,u0,Tc delay=0:3",
)


def rig_start() -> sysid.Params:
    """The lab's constants: J_hub 0.002 kg m², arm 0.06 kg × 0.45 m, tip 0.05 kg, Rm 3.29 Ω,
    Kg 48.4, Km 0.0107, the flexible mode at about 1.8 Hz; horizontal. Guesses for what the
    lab does not give: the arm mode 2 % damped, 20 mN m of hub friction (the logs' hub
    stands still through loop voltages of 0.2-0.4 V, :func:`hub_sticking`)."""
    params, _ = from_rig(sysid.load_params("quanser2010"), hub_inertia=0.002, arm_mass=0.06,
                         arm_length=ARM_LENGTH, tip_mass=0.05, Rm=3.29, Kg=48.4, Km=0.0107,
                         mode_hz=1.8, vertical=False)
    damping = 2 * 0.02 * float(np.sqrt(params.Ks * params.Jl))
    return params.replace(Bl=damping, Tc=0.02)


def hub_sticking(record: sysid.Experiment, window: float = 0.05) -> dict[str, float]:
    """How often the hub stands still (moves at most 1.5 mrad, about one count of the log's
    3-decimal angle, over ``window`` s) by the size of the logged voltage: the fraction per
    band of |u| [V]. A hub that sticks through loop voltages is held by static friction."""
    half = max(1, int(round(window / 2 / record.dt)))
    theta = np.asarray(record.theta)
    still = np.abs(theta[2 * half:] - theta[:-2 * half]) <= 0.0015
    volts = np.abs(np.asarray(record.u)[half:-half])
    bands = ((0.0, 0.1), (0.1, 0.2), (0.2, 0.4), (0.4, 0.8), (0.8, np.inf))
    return {f"{lo:g}-{hi:g} V": float(still[(volts >= lo) & (volts < hi)].mean())
            for lo, hi in bands if np.any((volts >= lo) & (volts < hi))}


def load_station(path: Path, start: sysid.Params, resample: float | None = 0.002
                 ) -> tuple[sysid.Experiment, float]:
    """The station's log (at 2 ms, or ``resample=None``: as recorded, 1 ms) with α in the
    plant's sign, and the sign used."""
    options = dict(columns="t=1,u=7,theta=2,alpha=3", time_unit="ms", resample=resample)
    record = sysid.load_experiment(path, scale={"alpha": 1 / ARM_LENGTH}, **options)
    sign = -1.0 if deflection_sign(record, start).reversed else 1.0
    if sign < 0:
        record = sysid.load_experiment(path, scale={"alpha": -1 / ARM_LENGTH}, **options)
    return record, sign


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--json", type=Path, help="write the numbers here")
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"skipped: the real log folder {args.data} is not here")
        return 0
    from sysid.cli.select import selection_table

    start = rig_start()
    candidates = [sysid.Candidate.parse(text) for text in CANDIDATES]
    numbers, chosen, halves = {}, {}, {}
    for name, file in STATIONS.items():
        record, sign = load_station(args.data / file, start)
        first, last = sysid.data.crop(record, 0, 5), sysid.data.crop(record, 5, None)
        halves[name] = last
        sticking = hub_sticking(record)
        print(f"{name}: hub still over 50 ms, by |u|: "
              + ", ".join(f"{band} {100 * v:.0f} %" for band, v in sticking.items()))
        tick = time.perf_counter()
        selection = sysid.select(first, candidates, init=start, validate=last)
        seconds = time.perf_counter() - tick
        print(f"\n== {name} (alpha sign {sign:+g}; {seconds:.0f} s): fitted on 0-5 s, "
              "held out 5-10 s")
        print(selection_table(selection))
        chosen[name] = selection.best
        numbers[name] = {"alpha_sign": sign, "seconds": seconds, "hub_still": sticking,
                         **selection.to_dict()}
    for name, best in chosen.items():
        for other, last in halves.items():
            if other == name:
                continue
            scores = sysid.compare(last, best.fit.params, method=best.method,
                                   plant=best.candidate.plant)
            fit = {c: round(v, 1) for c, v in scores.fit_percent[0].items()}
            print(f"{name}'s chosen model on {other}'s last 5 s: FIT {fit}")
            numbers[name][f"on {other}"] = fit
    values = {name: {k: float(getattr(best.fit.params, k)) for k in best.candidate.free}
              for name, best in chosen.items()}
    gains = {name: float(np.asarray(sysid.motor_gains(best.fit.params)[0]) / float(
        best.fit.params.Jh)) for name, best in chosen.items()}
    print("\nfitted values:", json.dumps(values, indent=1))
    print("voltage -> hub acceleration gain bV/Jh [rad/s^2/V]:",
          {k: round(v, 1) for k, v in gains.items()},
          f"(the lab's constants: {float(sysid.motor_gains(start)[0]) / float(start.Jh):.1f})")
    if args.json:
        args.json.write_text(json.dumps(numbers, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
