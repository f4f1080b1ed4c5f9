"""Prediction error against output error on the real closed-loop logs (issue 18's study).

Both real rigs were logged in closed loop, where the voltage reacts to the disturbances and
output error (OE) can be biased; the prediction-error method (PEM, ``fit(criterion="pem")``)
fits the one-step predictor instead. On each rig's linear models, for each split, the script
fits both criteria and reports what tells them apart on data nobody here generated:

- the spread of each parameter between the two splits (SRV02: first half → second and the
  reverse) or the two lab stations (second rig: fit on the first 5 s of each);
- the held-out simulation FIT (``compare`` from an estimated initial state), and for PEM the
  held-out 1- and 10-step prediction FIT (``compare(horizon=K)``);
- the whiteness of the fitted residuals (OE) or innovations (PEM) and the fit's time.

The logs are read from ``../shared/data/real/`` (they may not be redistributed); without
them the script says so and exits 0.

    python experiments/real_pem.py [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import sysid  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_flexlink  # noqa: E402
import second_rig  # noqa: E402

SRV02_MODELS = {
    "flexjoint": (None, ("Ks", "Jl", "Km", "Kt"), 0, "zoh"),
    "flexjoint + Tc, nonlinear": (None, ("Ks", "Jl", "Km", "Kt", "Tc"), 0, "ode"),
    "flexlink:2 delay=1": ("flexlink:2", ("Ks", "Jl", "Km", "Kt", "u0", "gs", "Ks2", "Jl2",
                                          "c2"), 1, "zoh"),
}
"""The SRV02 log's models (plant, free set, delay, method): the one-mode joint, linear and
with the hub's Coulomb friction (nonlinear; PEM by the constant-gain extended predictor),
and the two-mode link of its structure selection (``experiments/real_flexlink.py``)."""

SECOND_RIG_MODELS = {
    "flexjoint": (("Ks", "Jl", "Km", "Kt"), "zoh"),
    "flexjoint + Tc, nonlinear": (("Ks", "Jl", "Km", "Kt", "Tc"), "ode"),
}
CRITERIA = ("oe", "pem")
HORIZONS = (1, 10)


def score(fitted: sysid.Experiment, held: sysid.Experiment, init: sysid.Params, *, plant,
          free, criterion: str, method: str) -> dict:
    """One fit and its held-out scores, as JSON-ready numbers."""
    tick = time.perf_counter()
    result = sysid.fit(fitted, init, free=free, plant=plant, criterion=criterion,
                       method=method)
    seconds = time.perf_counter() - tick
    simulated = sysid.compare(held, result.params, plant=plant, method=method)
    out = {"seconds": seconds, "iterations": result.iterations,
           "converged": bool(result.converged),
           "params": {n: float(getattr(result.params, n)) for n in free},
           "std": {n: (float("nan") if result.std.get(n) is None else float(result.std[n]))
                   for n in free},  # None: a parameter the data cannot tell apart
           "fit_percent": result.fit_percent[0],
           "held_out_simulation_fit_percent": simulated.fit_percent[0],
           "whiteness_p": {c: float(t.p_value) for c, t in result.whiteness[0].items()}}
    if criterion == "pem":
        out["held_out_prediction_fit_percent"] = {
            str(k): sysid.compare(held, result.params, plant=plant, method=method, horizon=k,
                                  predictor_gain=result.predictor_gain
                                  ).prediction_fit_percent[0]
            for k in HORIZONS}
    return out


def spread_percent(a: dict, b: dict) -> dict:
    """|a − b| over the mean magnitude of the pair, per parameter [%]."""
    return {n: float(abs(a[n] - b[n]) / (0.5 * (abs(a[n]) + abs(b[n]))) * 100) for n in a}


def srv02() -> dict | None:
    if not real_flexlink.DEFAULT_DATA.is_dir():
        return None
    parts = real_flexlink.halves(sysid.load_quanser_flexlink(real_flexlink.DEFAULT_DATA))
    start = real_flexlink.starting_parameters()
    out = {}
    for name, (plant, free, delay, method) in SRV02_MODELS.items():
        for criterion in CRITERIA:
            runs = {split: score(parts[a], parts[b], start.replace(delay=delay), plant=plant,
                                 free=free, criterion=criterion, method=method)
                    for split, (a, b) in real_flexlink.SPLITS.items()}
            first, second = runs.values()
            out[f"{name}, {criterion}"] = {
                "runs": runs, "spread_percent": spread_percent(first["params"],
                                                               second["params"])}
    return out


def second() -> dict | None:
    if not second_rig.DATA.is_dir():
        return None
    start = second_rig.rig_start()
    records = {name: second_rig.load_station(second_rig.DATA / file, start)[0]
               for name, file in second_rig.STATIONS.items()}
    out = {}
    for model, (free, method) in SECOND_RIG_MODELS.items():
        for criterion in CRITERIA:
            runs = {name: score(sysid.data.crop(r, None, 5.0), sysid.data.crop(r, 5.0, None),
                                start, plant=None, free=free, criterion=criterion,
                                method=method)
                    for name, r in records.items()}
            first, other = runs.values()
            out[f"{model}, {criterion}"] = {
                "runs": runs, "spread_percent": spread_percent(first["params"],
                                                               other["params"])}
    return out


def cells(scores: dict) -> str:
    return " / ".join(f"{v:.1f}" for v in scores.values())


def report(title: str, table: dict) -> None:
    print(f"\n{title}")
    for model, entry in table.items():
        print(f"  {model}: spread between the two: "
              + ", ".join(f"{n} {v:.0f} %" for n, v in entry["spread_percent"].items()))
        for split, run in entry["runs"].items():
            line = (f"    {split}: {run['seconds']:.1f} s, held-out simulation FIT θ/α "
                    f"{cells(run['held_out_simulation_fit_percent'])}")
            for k, scores in run.get("held_out_prediction_fit_percent", {}).items():
                line += f", {k}-step {cells(scores)}"
            line += f"; whiteness p {cells(run['whiteness_p'])}"
            print(line)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write every number here")
    args = parser.parse_args(argv)
    results = {"srv02": srv02()}
    if results["srv02"] is not None:
        report("SRV02 flexible link (fit one half, score the other):", results["srv02"])
    results["second_rig"] = second()
    if results["second_rig"] is not None:
        report("Second rig (fit each station's first 5 s, score its last 5 s):",
               results["second_rig"])
    if all(v is None for v in results.values()):
        print("skipped: the real log folders under ../shared/data/real are not here")
        return 0
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
