"""Recovery tests for sysid.fit: synthetic records, starts away from the truth, noise and
4096-count quantisation."""

from types import SimpleNamespace

import equinox as eqx
import numpy as np
import pytest

import sysid
from sysid.identify import FitError, fit

Q = sysid.load_params("quanser2010")
V = sysid.load_params("thesis_vertical")
DT = 0.002
COUNT = 2 * np.pi / 4096


def _record(params, u, *, x0=None, method="zoh", noise=1e-4, seed=0):
    traj = sysid.simulate(params, u, dt=DT, x0=x0, method=method)
    rng = np.random.default_rng(seed)

    def measure(angle):
        noisy = np.asarray(angle) + noise * rng.standard_normal(angle.shape)
        return np.round(noisy / COUNT) * COUNT

    return SimpleNamespace(u=np.asarray(u), theta=measure(traj.theta),
                           alpha=measure(traj.alpha), dt=DT)


PRBS = sysid.signals.prbs(5000, DT, amplitude=1.0, seed=3, bit_time=0.05)
TRUE_FREE = {name: getattr(Q, name) for name in ("Ks", "Jl", "Km", "Kt")}


@pytest.mark.parametrize("factors", [(0.5, 2.0, 0.5, 2.0), (2.0, 0.5, 2.0, 0.5),
                                     (1.6, 0.7, 0.6, 1.4)])
def test_ten_second_prbs_recovers_ks_jl_km_kt_within_one_percent(factors):
    record = _record(Q, PRBS)
    start = Q.replace(**{k: v * f for (k, v), f in zip(TRUE_FREE.items(), factors,
                                                       strict=True)})
    result = fit(record, start)
    assert result.converged
    for name, truth in TRUE_FREE.items():
        assert abs(getattr(result.params, name) / truth - 1) < 0.01, name
        low, high = result.ci95[name]
        assert low < getattr(result.params, name) < high
        assert result.std[name] > 0
    assert result.fit_percent[0]["theta"] > 99 and result.fit_percent[0]["alpha"] > 95
    assert result.identifiability.ok
    assert result.std["Jh"] is None and result.ci95["Beq"] is None


def test_several_records_share_the_parameters_and_x0_is_estimated():
    square = sysid.signals.square(2500, DT, amplitude=1.0, frequency=0.7)
    moving = np.array([0.2, -0.05, 0.5, 0.3])
    records = [_record(Q, PRBS[:2500], seed=1), _record(Q, square, x0=moving, seed=2)]
    start = Q.replace(Ks=0.7 * Q.Ks, Jl=1.5 * Q.Jl, Km=1.3 * Q.Km, Kt=0.8 * Q.Kt)
    result = fit(records, start, estimate_x0=True)
    for name, truth in TRUE_FREE.items():
        assert abs(getattr(result.params, name) / truth - 1) < 0.01, name
    np.testing.assert_allclose(result.x0[1][:2], moving[:2], atol=2e-3)
    np.testing.assert_allclose(result.x0[1][2:], moving[2:], atol=0.05)
    assert len(result.fit_percent) == 2


def test_vertical_set_with_gravity_on_the_nonlinear_model():
    u = sysid.signals.prbs(1500, DT, amplitude=0.6, seed=5, bit_time=0.05)
    record = _record(V, u, method="ode", seed=3)
    start = V.replace(Ks=1.4 * V.Ks, Jl=0.7 * V.Jl)
    result = fit(record, start, free=("Ks", "Jl"), method="ode", warm_start_steps=20)
    assert abs(result.params.Ks / V.Ks - 1) < 0.01
    assert abs(result.params.Jl / V.Jl - 1) < 0.01


def test_unidentifiable_combination_is_named_and_gets_no_interval():
    record = _record(Q, PRBS[:2500])
    start = Q.replace(Km=1.2 * Q.Km, Kt=0.8 * Q.Kt, Rm=3.0)
    result = fit(record, start, free=("Ks", "Jl", "Km", "Kt", "Rm"), warm_start_steps=20)
    assert not result.identifiability.ok
    (combo,) = result.identifiability.unidentifiable
    assert set(combo) == {"Kt", "Rm"} and combo["Kt"] == pytest.approx(combo["Rm"], rel=1e-3)
    assert result.std["Kt"] is None and result.ci95["Rm"] is None
    assert result.std["Ks"] is not None


def test_bad_starts_and_arguments():
    record = _record(Q, PRBS[:500])
    with pytest.raises(ValueError, match="unknown parameter 'Kx'"):
        fit(record, Q, free=("Kx",))
    # Bl = 0 freed starts from its schema value (sysid.params.FREE_STARTS); g has none
    with pytest.raises(ValueError, match="'g' must start positive"):
        fit(record, Q, free=("g",))
    with pytest.raises(FitError, match="cannot be simulated"):
        fit(record, eqx.tree_at(lambda p: (p.Ks, p.Jh), Q, (-5e3, 1e-6)), free=("Jl",))


def test_fit_of_the_shipped_prbs_log_recovers_its_sidecar_truth():
    from pathlib import Path

    log = sysid.load_experiment(Path(__file__).parents[1] / "data" / "quanser2010_prbs.csv")
    truth = log.metadata["sidecar"]["params"]
    start = Q.replace(Ks=0.6 * Q.Ks, Jl=1.7 * Q.Jl, Km=1.5 * Q.Km, Kt=0.7 * Q.Kt)
    result = fit(log, start)  # the log was made on the nonlinear model; the fit is linear
    for name in ("Ks", "Jl", "Km", "Kt"):
        assert abs(getattr(result.params, name) / truth[name] - 1) < 0.01, name


def test_95_percent_intervals_cover_the_truth_in_seeded_monte_carlo():
    """A small Monte Carlo: 12 noisy records × 4 parameters; 95 % intervals, so ≈ 46 of 48."""
    u = sysid.signals.prbs(1500, DT, amplitude=1.0, seed=3, bit_time=0.05)
    traj = sysid.simulate(Q, u, dt=DT)
    start = Q.replace(Ks=0.8 * Q.Ks, Jl=1.2 * Q.Jl)
    covered = 0
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        record = SimpleNamespace(
            u=u, dt=DT, theta=np.asarray(traj.theta) + 1e-3 * rng.standard_normal(1500),
            alpha=np.asarray(traj.alpha) + 1e-3 * rng.standard_normal(1500))
        result = fit(record, start, warm_start_steps=0)
        for name, truth in TRUE_FREE.items():
            low, high = result.ci95[name]
            covered += low <= truth <= high
    assert 41 <= covered <= 48


def test_coulomb_friction_tc_is_recovered_with_the_other_free_parameters():
    truth = Q.replace(Tc=0.02)
    u = sysid.signals.prbs(1500, DT, amplitude=1.5, seed=7, bit_time=0.08)
    record = _record(truth, u, method="ode", seed=4)
    free = ("Ks", "Jl", "Km", "Kt", "Tc")
    start = truth.replace(Ks=1.5 * Q.Ks, Jl=0.7 * Q.Jl, Km=0.8 * Q.Km, Kt=1.25 * Q.Kt, Tc=0.05)
    result = fit(record, start, free=free, method="ode")
    assert result.converged
    for name in free:
        value = getattr(result.params, name)
        assert abs(value / getattr(truth, name) - 1) < 0.02, name
        low, high = result.ci95[name]
        assert low < getattr(truth, name) < high, name


def test_bounds_hold_a_parameter_and_it_is_reported_at_its_bound():
    record = _record(Q, PRBS[:2500])
    start = Q.replace(Ks=0.7 * Q.Ks, Jl=1.5 * Q.Jl)
    inside = fit(record, start, bounds={"Ks": (0.5, 3.0), "Jl": (None, 0.01)})
    free_run = fit(record, start)
    for name in TRUE_FREE:
        assert getattr(inside.params, name) == pytest.approx(getattr(free_run.params, name),
                                                             rel=1e-5)
        assert inside.std[name] == pytest.approx(free_run.std[name], rel=1e-3)
    assert inside.at_bound == ()
    # An upper bound below the truth: Ks ends on it, with no interval.
    capped = fit(record, start, bounds={"Ks": (None, 1.1)})
    assert capped.at_bound == ("Ks",)
    assert capped.params.Ks == pytest.approx(1.1, rel=2e-3) and capped.params.Ks <= 1.1
    assert capped.std["Ks"] is None and capped.ci95["Ks"] is None
    assert capped.std["Jl"] is not None


@pytest.mark.parametrize(("bounds", "message"), [
    ({"Rm": (1.0, 3.0)}, "'Rm' is not a free parameter"),
    ({"Ks": (2.0, 1.0)}, "needs 0 <= lower < upper"),
    ({"Ks": (2.0, 3.0)}, "outside its bounds"),
])
def test_bad_bounds_are_named(bounds, message):
    with pytest.raises(ValueError, match=message):
        fit(_record(Q, PRBS[:500]), Q, bounds=bounds)


def test_multiple_shooting_recovers_parameters_where_one_simulation_drifts():
    """A random-walk disturbance on the input (not in the model) makes one free-run
    simulation drift away from the data; 0.5 s segments each restart from their own state."""
    rng = np.random.default_rng(0)
    disturbance = np.cumsum(rng.standard_normal(PRBS.size)) * 0.002  # V, peak ≈ 0.22
    traj = sysid.simulate(Q, PRBS + disturbance, dt=DT)
    record = SimpleNamespace(u=PRBS, dt=DT,
                             theta=np.asarray(traj.theta) + 1e-4 * rng.standard_normal(5000),
                             alpha=np.asarray(traj.alpha) + 1e-4 * rng.standard_normal(5000))
    start = Q.replace(Ks=0.7 * Q.Ks, Jl=1.5 * Q.Jl, Km=1.3 * Q.Km, Kt=0.8 * Q.Kt)
    single = fit(record, start)
    errors = [abs(getattr(single.params, k) / v - 1) for k, v in TRUE_FREE.items()]
    assert max(errors) > 0.03  # the drift biases the single-shooting fit
    shooting = fit(record, start, segment_duration=0.5, continuity_weight=1.0)
    assert shooting.segments == [20]
    for name, truth in TRUE_FREE.items():
        assert abs(getattr(shooting.params, name) / truth - 1) < 0.01, name


def test_segments_with_a_stiff_continuity_weight_agree_with_single_shooting():
    record = _record(Q, PRBS[:2500], seed=5)
    start = Q.replace(Ks=0.8 * Q.Ks, Jl=1.2 * Q.Jl)
    single = fit(record, start)
    segmented = fit(record, start, segment_duration=1.25, continuity_weight=1e4)
    assert segmented.segments == [4]  # 2500 samples in 4 segments of 625
    for name in TRUE_FREE:
        assert getattr(segmented.params, name) == pytest.approx(getattr(single.params, name),
                                                                rel=1e-3)
        assert segmented.std[name] == pytest.approx(single.std[name], rel=0.05)
    np.testing.assert_allclose(segmented.x0[0], single.x0[0], atol=1e-4)


def test_progress_reports_each_iteration_and_lm_never_increases_the_loss():
    reports = []
    record = _record(Q, PRBS[:1500])
    result = fit(record, Q.replace(Ks=0.8 * Q.Ks), warm_start_steps=5, progress=reports.append)
    stages = [r.stage for r in reports]
    assert stages[:5] == ["adam"] * 5 and stages.count("lm") == result.iterations
    lm = [r.loss for r in reports if r.stage == "lm"]
    assert all(b <= a for a, b in zip(lm, lm[1:], strict=False))
    assert lm[-1] == pytest.approx(result.loss)


def test_residuals_are_white_for_the_right_model_and_coloured_for_a_wrong_one():
    rng = np.random.default_rng(11)
    traj = sysid.simulate(Q, PRBS[:2500], dt=DT)
    record = SimpleNamespace(u=PRBS[:2500], dt=DT,
                             theta=np.asarray(traj.theta) + 1e-3 * rng.standard_normal(2500),
                             alpha=np.asarray(traj.alpha) + 1e-3 * rng.standard_normal(2500))
    right = fit(record, Q.replace(Ks=0.8 * Q.Ks))
    assert right.whiteness[0]["theta"].white and right.whiteness[0]["alpha"].white
    wrong = fit(record, Q.replace(Ks=0.6 * Q.Ks), free=("Km", "Kt"))  # Ks held wrong
    assert not wrong.whiteness[0]["alpha"].white


def test_compare_estimates_the_initial_state_of_a_validation_record():
    moving = np.array([0.3, -0.05, 1.0, 0.5])
    record = _record(Q, PRBS[:1500], x0=moving, seed=8)
    scored = sysid.compare(record, Q)
    np.testing.assert_allclose(scored.x0[0][:2], moving[:2], atol=2e-3)
    assert scored.fit_percent[0]["theta"] > 99 and scored.fit_percent[0]["alpha"] > 97
    at_rest = sysid.compare(record, Q, estimate_x0=False)
    assert at_rest.fit_percent[0]["alpha"] < scored.fit_percent[0]["alpha"] - 5


def test_fit_result_knows_its_json():
    import json

    record = _record(Q, PRBS[:1500])
    result = fit(record, Q.replace(Ks=1.0, Jl=2.4e-3))
    document = json.loads(json.dumps(result.to_dict()))
    assert document["verdict"] == result.verdict == "ok"
    assert document["params"]["Ks"]["value"] == pytest.approx(float(result.params.Ks))
    assert document["params"]["Ks"]["free"] and not document["params"]["Jh"]["free"]
    assert document["params"]["Ks"]["ci95"] == list(result.ci95["Ks"])
    assert document["fit_percent_per_record"] == result.fit_percent
    assert len(document["correlation"]) == len(result.free)
