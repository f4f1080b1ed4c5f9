"""Intervals that stay honest when the residuals are coloured (`sysid.covariance`, `fit(ci=)`):
the long-run variance against AR(1) theory and a brute-force sum, and a seeded Monte Carlo of
the fit's interval coverage under AR(1) output noise."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import sysid
from sysid.bootstrap import block_indices
from sysid.cli import main
from sysid.covariance import (
    andrews_bandwidth,
    ar_whitening,
    bartlett,
    effective_samples,
    hac_meat,
    whitened_scores,
)

SCRIPT = Path(__file__).parents[1] / "experiments" / "interval_coverage.py"
spec = importlib.util.spec_from_file_location("interval_coverage", SCRIPT)
coverage = importlib.util.module_from_spec(spec)
spec.loader.exec_module(coverage)


def test_bartlett_equals_the_weighted_double_sum():
    v = np.random.default_rng(0).normal(size=(40, 3))
    bandwidth = 6.5
    brute = np.zeros((3, 3))
    for s in range(40):
        for t in range(40):
            weight = max(0.0, 1 - abs(s - t) / bandwidth)
            brute += weight * np.outer(v[s], v[t])
    assert np.allclose(bartlett(v, bandwidth), brute, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("rho", [0.9, 0.98])
def test_hac_long_run_variance_of_ar1_matches_theory(rho):
    # Var(J' r) = J' S J exactly for AR(1) r with S_ij = sigma^2 rho^|i - j|
    rng = np.random.default_rng(1)
    t = 20000
    r = coverage.ar1(rng, rho, 1.0, (1, t))[0]
    time = np.arange(t) / t
    jac = np.stack([np.ones(t), np.sin(2 * np.pi * 3 * time)], axis=1)
    lags = np.arange(t)
    exact = np.empty(2)
    for i in range(2):  # J' S J by the autocovariance sum, O(t log t) through convolution
        cross = np.correlate(jac[:, i], jac[:, i], mode="full")[t - 1:]
        exact[i] = cross[0] + 2 * np.sum(cross[1:] * rho ** lags[1:])
    scores = whitened_scores([jac], [r])
    assert scores.sum(axis=0) == pytest.approx(jac.T @ r, rel=1e-9, abs=1e-9)  # same sum
    assert np.diag(hac_meat(scores).omega) / exact == pytest.approx([1, 1], rel=0.2)
    # without the autocovariances the same series looks (1 + rho) / (1 - rho) times surer
    lag0 = np.diag((jac * r[:, None]).T @ (jac * r[:, None]))
    assert lag0 / exact == pytest.approx([(1 - rho) / (1 + rho)] * 2, rel=0.3)


def test_ar_whitening_finds_the_order_and_the_coefficients():
    rng = np.random.default_rng(2)
    shocks = rng.normal(size=20000)
    x = np.zeros_like(shocks)
    for k in range(2, x.size):  # AR(2): 1.5 x_{k-1} - 0.7 x_{k-2}
        x[k] = 1.5 * x[k - 1] - 0.7 * x[k - 2] + shocks[k]
    assert ar_whitening(x) == pytest.approx([1.0, -1.5, 0.7], abs=0.02)
    assert ar_whitening(shocks).size <= 2  # white: order 0, or a negligible first lag
    assert list(ar_whitening(np.ones(100))) == [1.0]


def test_andrews_bandwidth_grows_with_the_autocorrelation():
    rng = np.random.default_rng(2)
    t = 5000
    white = andrews_bandwidth(rng.normal(size=(t, 2)))
    rho = 0.9
    coloured = andrews_bandwidth(coverage.ar1(rng, rho, 1.0, (2, t)).T)
    alpha = 4 * rho ** 2 / ((1 - rho) ** 2 * (1 + rho) ** 2)  # Andrews (1991), AR(1)
    assert white < 3
    assert coloured == pytest.approx(1.1447 * (alpha * t) ** (1 / 3), rel=0.1)


def test_effective_samples_of_ar1_noise():
    rng = np.random.default_rng(3)
    n = 20000
    assert effective_samples(rng.normal(size=n)) == pytest.approx(n, rel=0.03)
    for rho in (0.5, 0.9, 0.98):
        x = coverage.ar1(rng, rho, 1.0, (1, n))[0]
        assert effective_samples(x) == pytest.approx(n * (1 - rho) / (1 + rho), rel=0.15)


def test_hac_intervals_cover_the_truth_under_ar1_noise_where_white_ones_do_not():
    # 20 seeds of AR(1) rho = 0.9 output noise (the large runs: experiments/interval_coverage.py)
    seeds = 20
    hits = {m: dict.fromkeys(coverage.FREE, 0) for m in ("white", "auto")}
    for seed in range(seeds):
        record = coverage.coloured_log(seed, 0.9, 3e-3)
        for method in hits:
            result = sysid.fit(record, coverage.START, free=coverage.FREE, ci=method)
            assert result.ci_method == ("white" if method == "white" else "hac")
            for name, inside in coverage.covered(result).items():
                hits[method][name] += inside
        ess = result.effective_samples[0]
        assert 0.01 * 3000 < ess["theta"] < 0.15 * 3000  # N (1 - rho) / (1 + rho) = 158 for noise
    for name in coverage.FREE:
        assert hits["auto"][name] >= 17, (name, hits)  # 95 % nominal: at least 85 %
        assert hits["white"][name] <= 12, (name, hits)  # the white sandwich is overconfident


def test_a_log_decimated_to_2ms_keeps_its_estimates_and_its_intervals():
    # Noise-free: the decimated log fits the truth back (filtering the held voltage as well
    # as the angles, as before, biased Kt by 1.4 %).
    quiet = sysid.data.resample(coverage.fine_log(3, 0.0, sigma=0.0), coverage.DT)
    fitted = sysid.fit(quiet, coverage.START, free=coverage.FREE)
    for name in coverage.FREE:
        assert float(getattr(fitted.params, name)) == pytest.approx(
            float(getattr(coverage.TRUTH, name)), rel=1e-3), name
    # AR(1) noise of rho 0.95 per ms: the 1 ms log has twice the samples but no more
    # information. HAC intervals (auto) agree; the white sandwich narrows by about sqrt(2).
    auto = coverage.resampling_ratios(4, 0.95)
    white = coverage.resampling_ratios(4, 0.95, ci="white")
    assert np.all(np.abs(auto.mean(0) - 1) < 0.15), auto
    assert np.all(white.mean(0) > 1.3), white


def test_white_residuals_keep_the_white_intervals():
    record = coverage.coloured_log(0, 0.0, 3e-3)
    auto = sysid.fit(record, coverage.START, free=coverage.FREE)
    white = sysid.fit(record, coverage.START, free=coverage.FREE, ci="white")
    assert auto.ci_method == "white" and auto.hac_bandwidth == []
    assert auto.ci95 == white.ci95
    with pytest.raises(sysid.ArgumentError, match="ci must be one of"):
        sysid.fit(record, coverage.START, free=coverage.FREE, ci="sandwich")


def test_fit_command_reports_the_interval_basis(tmp_path, capsys):
    path = tmp_path / "log.csv"
    sysid.save_experiment(coverage.coloured_log(4, 0.9, 3e-3), path)
    assert main(["fit", str(path), "--init", "quanser2010", "--set", "Ks=1.0",
                 "--free", ",".join(coverage.FREE), "--out", str(tmp_path / "o")]) == 0
    printed = capsys.readouterr().out
    assert "intervals: HAC" in printed and "effective samples per channel: theta" in printed
    doc = json.loads((tmp_path / "o" / "result.json").read_text())
    assert doc["ci"] == "hac" and doc["hac_bandwidth_per_record"][0] >= 1
    assert set(doc["effective_samples_per_record"][0]) == {"theta", "alpha"}
    assert main(["fit", str(path), "--init", "quanser2010", "--ci", "bootstrapped",
                 "--out", str(tmp_path / "p")]) == 2
    assert not (tmp_path / "p").exists()


LINK, _chirp_log = coverage.LINK, coverage.chirp_log


def test_folds_flag_a_missing_mode_and_pass_the_right_structure():
    flagged = {"right": 0, "wrong": 0}
    seeds = 3  # the rates over many seeds: experiments/interval_coverage.py --folds
    for seed in range(seeds):
        right = sysid.fit(_chirp_log(coverage.TRUTH, "flexjoint", seed), coverage.START,
                          free=coverage.FREE, folds=3)
        wrong = sysid.fit(_chirp_log(LINK, "flexlink:2", seed), coverage.START,
                          free=coverage.FREE, folds=3)
        flagged["right"] += right.folds.model_error
        flagged["wrong"] += wrong.folds.model_error
        folds = right.folds
        assert len(folds.pieces) == 3 and folds.dof == 8 and folds.tested == coverage.FREE
        assert [round(b - a, 9) for _, a, b in folds.pieces] == [2.0, 2.0, 2.0]
        for k, (estimate, ci) in enumerate(zip(folds.estimates, folds.ci95, strict=True)):
            for name in coverage.FREE:  # each fold's estimate within 4 sigma of the truth ...
                sigma = (ci[name][1] - ci[name][0]) / (2 * 1.96)
                truth = float(getattr(coverage.TRUTH, name))
                assert abs(estimate[name] - truth) < 4 * sigma, (seed, k, name)
            assert min(folds.held_out_fit_percent[k].values()) > 80  # ... and on the rest
    assert flagged == {"right": 0, "wrong": seeds}
    assert "MODEL ERROR" in wrong.folds.summary() and "agree" in right.folds.summary()
    doc = json.loads(json.dumps(wrong.to_dict()))["folds"]
    assert doc["model_error"] and len(doc["estimates"]) == 3 and doc["p_value"] < 0.01


def test_folds_of_several_records_are_the_records(tmp_path, capsys):
    logs = [_chirp_log(coverage.TRUTH, "flexjoint", seed) for seed in (7, 8)]
    result = sysid.fit(logs, coverage.START, free=coverage.FREE, folds=5)  # K: the records
    assert [piece[0] for piece in result.folds.pieces] == [0, 1]
    with pytest.raises(sysid.ArgumentError, match="folds must be a whole number"):
        sysid.fit(logs[0], coverage.START, free=coverage.FREE, folds=1)
    with pytest.raises(ValueError, match="samples"):  # blocks too short: refused before work
        sysid.fit(logs[0], coverage.START, free=coverage.FREE, folds=500)
    path = tmp_path / "log.csv"
    sysid.save_experiment(_chirp_log(LINK, "flexlink:2", 9), path)
    assert main(["fit", str(path), "--init", "quanser2010", "--set", "Ks=1.0",
                 "--free", ",".join(coverage.FREE), "--folds", "3",
                 "--out", str(tmp_path / "o")]) in (0, 3)
    lines = [line for line in capsys.readouterr().out.splitlines() if "MODEL ERROR" in line]
    assert len(lines) == 1 and "3 folds disagree" in lines[0]
    assert json.loads((tmp_path / "o" / "result.json").read_text())["folds"]["model_error"]
    assert main(["fit", str(path), "--init", "quanser2010", "--folds", "1",
                 "--out", str(tmp_path / "p")]) == 2
    assert not (tmp_path / "p").exists()


def test_block_indices_are_whole_blocks_within_the_record():
    rng = np.random.default_rng(0)
    index = block_indices(1000, 30, rng)
    assert index.shape == (1000,) and index.min() >= 0 and index.max() < 1000
    blocks = index[:990].reshape(33, 30)
    assert np.all(np.diff(blocks, axis=1) == 1)  # consecutive samples inside each block


def test_bootstrap_intervals_agree_with_hac_and_are_seeded(tmp_path, capsys):
    record = coverage.coloured_log(5, 0.9, 3e-3)
    hac = sysid.fit(record, coverage.START, free=coverage.FREE, ci="hac")
    boot = sysid.fit(record, coverage.START, free=coverage.FREE, ci="bootstrap",
                     bootstrap_samples=60, seed=1)
    assert boot.ci_method == "bootstrap" and boot.bootstrap_samples == 60
    assert boot.bootstrap_block_length[0] > 5  # the AR(1) residuals need long blocks
    for name in coverage.FREE:
        width = boot.ci95[name][1] - boot.ci95[name][0]
        assert 0.5 < width / (hac.ci95[name][1] - hac.ci95[name][0]) < 2.0, name
        assert boot.ci95[name][0] < float(getattr(boot.params, name)) < boot.ci95[name][1]
    again = sysid.fit(record, coverage.START, free=coverage.FREE, ci="bootstrap",
                      bootstrap_samples=60, seed=1)
    assert again.ci95 == boot.ci95
    assert json.loads(json.dumps(boot.to_dict()))["bootstrap"]["samples"] == 60
    with pytest.raises(sysid.ArgumentError, match="bootstrap_samples"):
        sysid.fit(record, coverage.START, free=coverage.FREE, ci="bootstrap",
                  bootstrap_samples=1)
