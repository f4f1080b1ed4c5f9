"""Recovery tests for sysid.fit: synthetic records, starts away from the truth, noise and
4096-count quantisation."""

from types import SimpleNamespace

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
    with pytest.raises(ValueError, match="'Bl' must start positive"):
        fit(record, Q, free=("Bl",))
    with pytest.raises(FitError, match="cannot be simulated"):
        fit(record, Q.replace(Ks=-5e3, Jh=1e-6), free=("Jl",))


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
