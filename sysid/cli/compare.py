"""``sysid compare``: score saved parameters on logs, open loop from the logged voltage
(DIR/compare.json, one DIR/compare-K.png per log)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import sysid

from ..simulate import METHODS
from ._common import (
    CommandError,
    add_data_argument,
    add_log_arguments,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    commit_folder,
    fit_cells,
    parameters,
    plan_folder,
    read_logs,
    warn_reversed_deflections,
)


def register(commands) -> None:
    cmp_ = commands.add_parser(
        "compare", help="score saved parameters on logs (open loop, as MATLAB's compare)",
        description="Simulate the --params model open loop from each log's voltage and score "
        "it per log and channel (FIT %%, residual whiteness), from an initial state estimated "
        "on the log (the parameters held) or, with --from-rest, from rest at its first "
        "samples. Writes DIR/compare.json and one overlay-and-residual figure per log "
        "(DIR/compare-1.png, ...).",
    )
    cmp_.set_defaults(handler=run, prog=cmp_.prog)
    add_data_argument(cmp_, what="the logs to score")
    add_params_arguments(cmp_)
    add_plant_argument(cmp_)
    cmp_.add_argument("--method", choices=METHODS, default="zoh",
                      help="zoh (default): linear model; ode: nonlinear model")
    cmp_.add_argument("--from-rest", action="store_true",
                      help="start each log from rest at its first samples instead of an "
                      "estimated initial state")
    add_log_arguments(cmp_)
    cmp_.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_output_options(cmp_, folder=True)


def run(args: argparse.Namespace) -> int:
    params, label, plant = parameters(args.params, args.set, plant=args.plant)
    records = read_logs(args.data, args, flag="DATA")
    inputs = [str(r.metadata.get("source", "")) for r in records]
    if args.params not in sysid.NAMED_SETS:
        inputs.append(args.params)
    target = plan_folder(args.out, "--out", force=args.force, command="compare", inputs=inputs)
    warn_reversed_deflections(records, args.data, params)
    try:
        comparison = sysid.compare(records, params, method=args.method, plant=plant,
                                   estimate_x0=not args.from_rest)
    except (ValueError, sysid.ArgumentError) as err:
        raise CommandError(str(err)) from None
    except sysid.FitError as err:
        raise CommandError(f"the initial state could not be estimated: {err}",
                           status=1) from None
    start = "from rest" if args.from_rest else "from an estimated initial state"
    print(f"{label} ({plant.spec}, {args.method}), open loop {start}:")
    for text, scores, white in zip(args.data, comparison.fit_percent, comparison.whiteness,
                                   strict=True):
        coloured = [c for c, test in white.items() if not test.white]
        note = f" (residuals of {', '.join(coloured)} not white)" if coloured else ""
        print(f"  {text}: FIT {fit_cells(scores)}{note}")
    mean = {c: float(np.mean([f[c] for f in comparison.fit_percent])) for c in plant.measured}
    print(f"  mean: FIT {fit_cells(mean)}")
    document = {
        "params": label, "plant": plant.spec, "method": args.method,
        "initial_state": "rest" if args.from_rest else "estimated",
        "fit_percent": mean,
        "logs": [{**record.provenance(), "fit_percent": scores,
                  "whiteness": {c: {"p_value": t.p_value, "white": t.white}
                                for c, t in white.items()},
                  "x0": [float(v) for v in x0]}
                 for record, scores, white, x0 in zip(records, comparison.fit_percent,
                                                      comparison.whiteness, comparison.x0,
                                                      strict=True)],
        "sysid_version": sysid.__version__,
    }
    rows = [plant.output_names.index(c) for c in plant.measured]

    def fill(folder: Path) -> None:
        from ..plots import plot_fit

        (folder / "compare.json").write_text(json.dumps(document, indent=2) + "\n")
        for k, (record, states) in enumerate(zip(records, comparison.states, strict=True),
                                             start=1):
            predicted = np.asarray(plant.outputs(params, states))[:, rows]
            plot_fit([record], [predicted], folder / f"compare-{k}.png",
                     title=f"{label}: open loop {start}", label="model")

    commit_folder(target, fill)
    print(f"wrote {args.out}/compare.json and {len(records)} figure(s)")
    return 0
