"""Scoring fixed parameters on records they were not fitted to, as MATLAB's ``compare``
does: :func:`compare` simulates each record open loop from its logged voltage and, with a
prediction horizon, predicts it K samples ahead (:mod:`sysid.prediction`)."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from .fit_problem import _channels, _measured, _records
from .fit_result import _fit_percent, free_run
from .identify import fit
from .metrics import WhitenessTest
from .model import COULOMB_SMOOTHING
from .params import Params, as_params
from .plants import Plant, get_plant


class Comparison(NamedTuple):
    """:func:`compare`'s scores of fixed parameters on records: per record the estimated
    initial state ``x0`` (n,), the simulated ``states`` (N, n), ``fit_percent`` and
    ``whiteness`` per measured channel (of the simulation). With a finite ``horizon`` K,
    ``predictions`` (N, m) are each record's measured channels predicted K samples ahead
    and ``prediction_fit_percent`` their FIT per channel, and ``prediction_x0`` (n,) per
    record the predictor's initial state (None when ``horizon`` is inf or without a gain)."""

    x0: list[np.ndarray]
    states: list[np.ndarray]
    fit_percent: list[dict[str, float]]
    whiteness: list[dict[str, WhitenessTest]]
    horizon: float = math.inf
    predictions: list[np.ndarray] | None = None
    prediction_fit_percent: list[dict[str, float]] | None = None
    prediction_x0: list[np.ndarray] | None = None


def compare(
    experiments: Any,
    params: Params,
    *,
    method: str = "zoh",
    plant: str | Plant | None = None,
    estimate_x0: bool = True,
    coulomb_smoothing: float = COULOMB_SMOOTHING,
    horizon: float = math.inf,
    predictor_gain: Any = None,
) -> Comparison:
    """Score ``params`` of ``plant`` on records it was not fitted to, as MATLAB ``compare``
    does: each record simulated open-loop from its logged voltage, from an initial state
    estimated on that record (``estimate_x0``, the parameters held fixed) or from rest at
    its first measured values.

    With a finite ``horizon`` K (samples) each record is also predicted K samples ahead
    (:func:`sysid.prediction.predict`) by the innovations predictor of ``predictor_gain`` L
    (n, m; a prediction-error fit's ``predictor_gain``), from the initial state that
    minimises its one-step prediction errors (:func:`sysid.prediction.predictor_x0`, the
    criterion of the prediction-error fit: on the fitted record K = 1 gives the fit's
    ``prediction_fit_percent``), and scored (``prediction_fit_percent``); with
    ``method="ode"`` by the nonlinear model's extended predictor. A gain whose predictor is
    unstable with ``params`` (spectral radius of Ad − L C ≥ 1) is refused,
    :class:`~sysid.ArgumentError`. Without a gain the model has no noise model and, as in
    MATLAB, its K-step prediction is the simulation."""
    from .prediction import check_horizon, check_predictor_gain, predict, predictor_x0

    as_params(params, "params")
    plant = get_plant(plant)
    horizon = check_horizon(horizon)
    if predictor_gain is not None:
        predictor_gain = check_predictor_gain(predictor_gain, plant)
    records = _records(experiments)
    if estimate_x0:
        result = fit(records, params, free=(), method=method, warm_start_steps=0, ci="white",
                     coulomb_smoothing=coulomb_smoothing, plant=plant)
        comparison = Comparison(result.x0, result.states, result.fit_percent,
                                result.whiteness)
    else:
        x0s, scores = [], []
        for record in records:
            y = _channels(record, plant)  # the record's own arrays, not an (m, N) copy
            x0s.append(np.asarray(plant.state_guess(params, np.array([c[0] for c in y]),
                                                    np.zeros(len(y))), float))
            scores.append(free_run(params, np.asarray(record.u, float), y, float(record.dt),
                                   x0s[-1], method, coulomb_smoothing, plant))
        states, fits, white = (list(column) for column in zip(*scores, strict=True))
        comparison = Comparison(x0s, states, fits, white)
    if horizon == math.inf:
        return comparison
    rows = [plant.output_names.index(name) for name in plant.measured]
    predictions, scores, starts = [], [], []
    for record, x0, states in zip(records, comparison.x0, comparison.states, strict=True):
        y = _measured(record, plant)
        if predictor_gain is None:  # no noise model: the prediction is the simulation
            predicted = np.asarray(plant.outputs(params, states))[:, rows]
        else:  # the predictor starts where the prediction-error criterion puts it
            u, dt = np.asarray(record.u, float), float(record.dt)
            start = predictor_x0(params, u, y, dt=dt, predictor_gain=predictor_gain, x0=x0,
                                 plant=plant, method=method,
                                 coulomb_smoothing=coulomb_smoothing)
            predicted = predict(params, u, y, dt=dt, predictor_gain=predictor_gain,
                                horizon=horizon, x0=start, plant=plant, method=method,
                                coulomb_smoothing=coulomb_smoothing)
            starts.append(start)
        predictions.append(predicted)
        scores.append({c: _fit_percent(y[i], predicted[:, i])
                       for i, c in enumerate(plant.measured)})
    return comparison._replace(horizon=horizon, predictions=predictions,
                               prediction_fit_percent=scores,
                               prediction_x0=starts if predictor_gain is not None else None)
