"""The intervals on the real logs (issue 15, part 5): each log's chosen structure fitted on
each half under ``ci="white"`` and ``ci="auto"``, whether one half's intervals hold the
other half's estimates, and the fold test on the whole record; for the second rig's logs,
recorded at 1 ms, also the intervals of the log as recorded against its 2 ms decimation.

Logs: the SRV02 flexible link (``experiments/real_flexlink.py``'s chosen two-mode structure)
and both stations of the second rig (``experiments/second_rig.py``'s chosen structures).
Skips a log whose folder is absent.

    python experiments/real_intervals.py [--folds 2] [--json intervals.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

import sysid

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_flexlink  # noqa: E402
import second_rig  # noqa: E402

jax.config.update("jax_enable_x64", True)


def _logs():
    """(name, record, start, plant, free) per available log."""
    if real_flexlink.DEFAULT_DATA.is_dir():
        yield ("SRV02 flexible link", sysid.load_quanser_flexlink(real_flexlink.DEFAULT_DATA),
               real_flexlink.starting_parameters().replace(delay=1), "flexlink:2",
               ("Ks", "Jl", "Km", "Kt", "Tc", "u0", "gs", "Ks2", "Jl2", "c2"))
    if second_rig.DATA.is_dir():
        start = second_rig.rig_start()
        chosen = {"unit 6": ("Ks", "Jl", "Km", "Kt", "Tc", "Beq", "Bl"),
                  "unit 7": ("Ks", "Jl", "Km", "Kt", "Tc")}
        for name, file in second_rig.STATIONS.items():
            record, _ = second_rig.load_station(second_rig.DATA / file, start)
            yield f"second rig {name}", record, start, "flexjoint", chosen[name]


def resampling(station: str, start: sysid.Params, plant: str, free: tuple[str, ...]) -> dict:
    """The station's log fitted as recorded (1 ms) and decimated to 2 ms, ``ci="auto"``:
    each parameter's 2 ms std over its 1 ms std (issue 15, part 3)."""
    fits = {}
    for label, dt in (("1 ms", None), ("2 ms", 0.002)):
        record, _ = second_rig.load_station(second_rig.DATA / second_rig.STATIONS[station],
                                            start, resample=dt)
        fits[label] = sysid.fit(record, start, free=free, method="ode", plant=plant)
    ratios = {p: (fits["2 ms"].std[p] / fits["1 ms"].std[p]
                  if fits["2 ms"].std[p] and fits["1 ms"].std[p] else None) for p in free}
    print(f"    2 ms std / 1 ms std (auto: {fits['1 ms'].ci_method} / {fits['2 ms'].ci_method}): "
          + ", ".join(f"{p} {'-' if r is None else f'{r:.2f}'}" for p, r in ratios.items()),
          flush=True)
    return {"ratio": ratios, "used": [f.ci_method for f in fits.values()]}


def _interval_text(result: sysid.FitResult, name: str) -> str:
    ci = result.ci95[name]
    return "none" if ci is None else f"{ci[0]:.4g} … {ci[1]:.4g}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--folds", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    table = {}
    for name, record, start, plant, free in _logs():
        tick = time.perf_counter()
        halves = real_flexlink.halves(record)
        row = {}
        for ci in ("white", "auto"):
            fits = [sysid.fit(half, start, free=free, method="ode", plant=plant, ci=ci)
                    for half in halves]
            holds = {p: [bool(fits[a].ci95[p] is not None and fits[a].ci95[p][0]
                              < float(getattr(fits[b].params, p)) < fits[a].ci95[p][1])
                         for a, b in ((0, 1), (1, 0))] for p in free}
            row[ci] = {"used": [f.ci_method for f in fits],
                       "intervals": [{p: _interval_text(f, p) for p in free} for f in fits],
                       "estimates": [{p: float(getattr(f.params, p)) for p in free}
                                     for f in fits],
                       "holds_other_half": holds,
                       "effective_samples": [f.effective_samples[0] for f in fits]}
            held = sum(sum(v) for v in holds.values())
            print(f"{name}, ci={ci} ({'/'.join(row[ci]['used'])}): one half's intervals hold "
                  f"the other's estimate in {held} of {2 * len(free)} cases; effective "
                  f"samples {row[ci]['effective_samples']}", flush=True)
            for p in free:
                print(f"    {p:<4} first {row[ci]['intervals'][0][p]:<24} second "
                      f"{row[ci]['intervals'][1][p]:<24} holds {holds[p]}")
        folded = sysid.fit(record, start, free=free, method="ode", plant=plant,
                           folds=args.folds).folds
        row["folds"] = folded.to_dict()
        row["seconds"] = time.perf_counter() - tick
        print(f"{name}: {folded.summary()} ({row['seconds']:.0f} s)", flush=True)
        if name.startswith("second rig"):
            row["resampling"] = resampling(name.removeprefix("second rig "), start, plant, free)
        table[name] = row
    if not table:
        print("skipped: no real logs under ../shared/data/real")
    if args.json:
        args.json.write_text(json.dumps(table, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
