"""sysid.fit_batch: many independent fits of one structure at once, each as sysid.fit."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import sysid

SCRIPT = Path(__file__).parents[1] / "experiments" / "interval_coverage.py"
spec = importlib.util.spec_from_file_location("interval_coverage", SCRIPT)
coverage = importlib.util.module_from_spec(spec)
spec.loader.exec_module(coverage)


@pytest.fixture(scope="module")
def problems():
    """Three 3000-sample logs: white noise, AR(1) noise, and a two-mode link (a model other
    than the flexjoint fitted), each with its own start."""
    records = [coverage.coloured_log(0, 0.0, 3e-3), coverage.coloured_log(1, 0.9, 3e-3),
               coverage.chirp_log(coverage.LINK, "flexlink:2", 2)]
    starts = [coverage.START, coverage.START.replace(Ks=1.3 * coverage.TRUTH.Ks),
              coverage.START]
    return records, starts, sysid.fit_batch(records, starts, free=coverage.FREE)


def test_each_problem_is_the_fit_sysid_fit_gives(problems):
    records, starts, batch = problems
    assert len(batch) == 3 and batch.converged.all() and batch.ok.all()
    for b, (record, start) in enumerate(zip(records, starts, strict=True)):
        one = sysid.fit(record, start, free=coverage.FREE, warm_start_steps=0, ci="white")
        for i, name in enumerate(coverage.FREE):
            assert batch.values[b, i] == pytest.approx(float(getattr(one.params, name)),
                                                       rel=1e-8), (b, name)
            assert batch.std[b, i] == pytest.approx(one.std[name], rel=1e-6), (b, name)
            low, high = one.ci95[name]
            assert batch.ci95[b, i] == pytest.approx([low, high], rel=1e-6)
        assert batch.loss[b] == pytest.approx(one.loss, rel=1e-9)
        assert batch.iterations[b] == one.iterations
        np.testing.assert_allclose(batch.x0[b], one.x0[0], rtol=1e-6, atol=1e-12)
        for c, channel in enumerate(batch.channels):
            assert batch.fit_percent[b, c] == pytest.approx(one.fit_percent[0][channel],
                                                            abs=1e-6)
    # the missing second mode shows in the FIT of the third problem, not the first
    assert batch.fit_percent[2, 1] < batch.fit_percent[0, 1]


def test_restarts_of_one_record_reach_one_optimum(problems):
    records, _, batch = problems
    rng = np.random.default_rng(5)
    factors = np.exp(rng.uniform(np.log(0.6), np.log(1.6), (6, len(coverage.FREE))))
    starts = [coverage.TRUTH.replace(**{n: float(getattr(coverage.TRUTH, n)) * f for n, f in
                                        zip(coverage.FREE, row, strict=True)})
              for row in factors]
    restarts = sysid.fit_batch(records[0], starts, free=coverage.FREE)
    assert restarts.converged.all()
    np.testing.assert_allclose(restarts.values, np.tile(batch.values[0], (6, 1)), rtol=1e-6)
    assert restarts.params(3).Ks == pytest.approx(batch.values[0, 0], rel=1e-6)
    document = json.loads(json.dumps(restarts.to_dict()))
    assert len(document["problems"]) == 6 and document["ci"] == "white"
    assert document["problems"][0]["params"]["Ks"] == pytest.approx(batch.values[0, 0])


def test_a_batch_shares_one_shape_and_is_bounded(problems):
    records, starts, _ = problems
    short = coverage.coloured_log(0, 0.0, 3e-3, samples=2000)
    with pytest.raises(sysid.ArgumentError, match="record 1 has 2000 samples"):
        sysid.fit_batch([records[0], short], starts[0])
    with pytest.raises(sysid.ArgumentError, match="3 records but 2 starts"):
        sysid.fit_batch(records, starts[:2])
    with pytest.raises(sysid.WorkLimitError, match="3 Jacobians"):
        sysid.fit_batch(records, starts, max_samples=1e5)
