"""``sysid compare``: score saved parameters on logs, open loop from the logged voltage and,
with ``--horizon K``, K samples ahead by a prediction-error fit's predictor (DIR/compare.json,
one DIR/compare-K.png per log)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import sysid

from ..prediction import check_horizon, check_predictor_gain, check_predictor_stable
from ..simulate import plant_output_matrix
from ._common import (
    CommandError,
    add_data_argument,
    add_log_arguments,
    add_method_argument,
    add_output_options,
    add_params_arguments,
    add_plant_argument,
    commit_folder,
    fit_cells,
    json_text,
    plan_folder,
    read_json_object,
    read_logs,
    read_model,
    warn_reversed_deflections,
)


def register(commands) -> None:
    cmp_ = commands.add_parser(
        "compare", help="score saved parameters on logs (open loop, as MATLAB's compare)",
        description="Simulate the --params model open loop from each log's voltage and score "
        "it per log and channel (FIT %%, residual whiteness), from an initial state estimated "
        "on the log (the parameters held) or, with --from-rest, from rest at its first "
        "samples. With --horizon K it also scores the K-step-ahead prediction (by the "
        "--predictor of a 'sysid fit --criterion pem'). Writes DIR/compare.json and one "
        "overlay-and-residual figure per log (DIR/compare-1.png, ...).",
    )
    cmp_.set_defaults(handler=run, prog=cmp_.prog)
    add_data_argument(cmp_, what="the logs to score")
    add_params_arguments(cmp_)
    add_plant_argument(cmp_)
    add_method_argument(cmp_, "zoh: linear model; ode: nonlinear model (gravity, hub "
                        "Coulomb friction Tc)")
    cmp_.add_argument("--from-rest", action="store_true",
                      help="start each log from rest at its first samples instead of an "
                      "estimated initial state")
    cmp_.add_argument("--horizon", metavar="K", default="inf",
                      help="also score the K-step-ahead prediction (K samples, or inf: the "
                      "simulation, the default), as MATLAB's compare(data, model, K)")
    cmp_.add_argument("--predictor", metavar="RESULT_JSON",
                      help="the result.json of a 'sysid fit --criterion pem' whose "
                      "predictor_gain makes the predictions (without it the model has no "
                      "noise model and its prediction is the simulation)")
    add_log_arguments(cmp_)
    cmp_.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_output_options(cmp_, folder=True)


def _horizon(text: str) -> float:
    """--horizon as :func:`~sysid.prediction.check_horizon` takes it (one rule for both)."""
    try:
        return check_horizon(float(text))
    except (ValueError, sysid.ArgumentError):
        raise CommandError(f"--horizon {text!r}: write a whole number of samples >= 1, or "
                           "inf") from None


def _predictor_gain(path: str, plant) -> np.ndarray:
    """The predictor_gain of a prediction-error fit's result.json, checked for ``plant``."""
    document = read_json_object(path, "--predictor")
    gain = document.get("predictor_gain")
    if gain is None:
        raise CommandError(f"--predictor {path}: no key 'predictor_gain' with a value (write "
                           "it with 'sysid fit --criterion pem')")
    recorded = document.get("plant", sysid.FLEXJOINT.spec)
    if recorded != plant.spec:
        raise CommandError(f"--predictor {path}: key 'plant': its gain is for plant "
                           f"{recorded!r}, the parameters are of plant {plant.spec!r}")
    try:
        return check_predictor_gain(gain, plant)
    except sysid.ArgumentError as err:
        raise CommandError(f"--predictor {path}: key 'predictor_gain': {err}") from None


_ROWS_PER_PIECE = 1 << 17


def _outputs_over(states: list, index: int, output_rows: np.ndarray) -> np.ndarray:
    """The outputs x @ ``output_rows``.T (N, m) of the states x = ``states[index]`` (N, n),
    which it takes out of the list (setting None) and consumes: when m ≤ n they are written
    piece by piece over the front of the states' own buffer (each piece read before anything
    at or past it is written), whose tail is then given back unless another array shares it."""
    x, states[index] = states[index], None
    samples, size = x.shape
    width = output_rows.shape[0]
    if width > size or not (x.flags.c_contiguous and x.flags.writeable and x.flags.owndata):
        return x @ output_rows.T
    flat = x.reshape(-1)  # a view: row r is flat[r·n:(r + 1)·n]
    for a in range(0, samples, _ROWS_PER_PIECE):
        b = min(a + _ROWS_PER_PIECE, samples)
        flat[width * a:width * b] = (x[a:b] @ output_rows.T).ravel()
    del flat
    try:  # the buffer's first N·m values, in C order, are the outputs
        x.resize((samples, width), refcheck=True)
    except ValueError:  # another reference to the states: leave the buffer whole
        return x.reshape(-1)[:width * samples].reshape(samples, width)
    return x


def run(args: argparse.Namespace) -> int:
    model = read_model(args.params, args.set, plant=args.plant, method=args.method)
    params, label, plant, method = model.params, model.label, model.plant, model.method
    horizon = _horizon(args.horizon)
    if args.predictor is not None and horizon == math.inf:
        raise CommandError("--predictor makes K-step predictions: give --horizon K too")
    gain = None if args.predictor is None else _predictor_gain(args.predictor, plant)
    records = read_logs(args.data, args, flag="DATA")
    if gain is not None:
        for dt in sorted({float(record.dt) for record in records}):
            try:
                check_predictor_stable(params, gain, dt=dt, plant=plant)
            except sysid.ArgumentError as err:
                raise CommandError(f"--predictor {args.predictor}: key 'predictor_gain': "
                                   f"{err}") from None
    inputs = [str(r.metadata.get("source", "")) for r in records]
    if args.params not in sysid.NAMED_SETS:
        inputs.append(args.params)
    if args.predictor is not None:
        inputs.append(args.predictor)
    target = plan_folder(args.out, "--out", force=args.force, command="compare", inputs=inputs)
    warn_reversed_deflections(records, args.data, params)
    try:
        comparison = sysid.compare(records, params, method=method, plant=plant,
                                   estimate_x0=not args.from_rest, horizon=horizon,
                                   predictor_gain=gain,
                                   coulomb_smoothing=model.structure.coulomb_smoothing)
    except (ValueError, sysid.ArgumentError) as err:
        raise CommandError(str(err)) from None
    except sysid.FitError as err:
        raise CommandError(f"the initial state could not be estimated: {err}",
                           status=1) from None
    start = "from rest" if args.from_rest else "from an estimated initial state"
    print(f"{label} ({plant.spec}, {method}), open loop {start}:")
    predicting = horizon != math.inf
    ahead = f"{int(horizon)}-step prediction" if predicting else ""
    if predicting and gain is None:
        ahead += " (no noise model: the simulation)"
    for k, (text, scores, white) in enumerate(zip(args.data, comparison.fit_percent,
                                                  comparison.whiteness, strict=True)):
        coloured = [c for c, test in white.items() if not test.white]
        note = f" (residuals of {', '.join(coloured)} not white)" if coloured else ""
        print(f"  {text}: FIT {fit_cells(scores)}{note}")
        if predicting:
            print(f"    {ahead}: FIT {fit_cells(comparison.prediction_fit_percent[k])}")

    def mean_of(scores):
        return {c: float(np.mean([f[c] for f in scores])) for c in plant.measured}

    mean = mean_of(comparison.fit_percent)
    print(f"  mean: FIT {fit_cells(mean)}")
    if predicting:
        print(f"  mean, {ahead}: FIT {fit_cells(mean_of(comparison.prediction_fit_percent))}")
    document = {
        "params": label, "plant": plant.spec, "method": method,
        "structure": model.used().to_dict(),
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
    if predicting:
        document.update(horizon=int(horizon), predictor=args.predictor,
                        prediction_fit_percent=mean_of(comparison.prediction_fit_percent))
        for k, (entry, scores) in enumerate(zip(document["logs"],
                                                comparison.prediction_fit_percent,
                                                strict=True)):
            entry["prediction_fit_percent"] = scores
            if comparison.prediction_x0 is not None:  # the start the PEM criterion gives
                entry["prediction_x0"] = [float(v) for v in comparison.prediction_x0[k]]
    rows = [plant.output_names.index(c) for c in plant.measured]
    measured_outputs = np.asarray(plant_output_matrix(plant, params))[rows]  # (m, n)
    # the figures need each record's measured outputs (N, m) only: they are written over
    # its states (N, n), which nothing else here needs (a 1e7-sample log's are 320 MB)
    states = list(comparison.states)
    comparison = comparison._replace(states=None)

    def fill(folder: Path) -> None:
        from ..plots import plot_fit

        (folder / "compare.json").write_text(json_text(document))
        for k, record in enumerate(records, start=1):
            predicted = _outputs_over(states, k - 1, measured_outputs)
            also = None
            if predicting:
                also = (f"{int(horizon)} steps ahead", [comparison.predictions[k - 1]])
            plot_fit([record], [predicted], folder / f"compare-{k}.png",
                     title=f"{label}: open loop {start}", label="model", also=also)

    commit_folder(target, fill)
    print(f"wrote {args.out}/compare.json and {len(records)} figure(s)")
    return 0
