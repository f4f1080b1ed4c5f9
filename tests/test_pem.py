"""Closed-loop logs (control.closed_loop_log) and the prediction-error criterion
(fit(criterion="pem")): the generator against the jitted loop, the innovations against a
predictor written out sample by sample, OE's closed-loop bias against PEM, and PEM against OE
on open-loop data."""

import json

import numpy as np
import pytest

import sysid
from sysid import control
from sysid.cli import main

Q = sysid.load_params("quanser2010")
FREE = ("Ks", "Jl", "Km", "Kt")
N = 5000
DT = 0.002
T = np.arange(N) * DT
SQUARE = np.radians(20.0) * np.sign(np.sin(2 * np.pi * 0.5 * T + 1e-9))  # ±20°, 1 s each
START = Q.replace(Ks=0.8 * Q.Ks, Jl=1.2 * Q.Jl, Km=1.1 * Q.Km, Kt=0.9 * Q.Kt)
K_LQR = np.asarray(control.lqr(Q))
TORQUE = 0.03  # N m per sample: the hub torque disturbance of the bias study
SEEDS = (100, 101, 102, 103)


def worst_error_pct(result):
    return max(abs(float(getattr(result.params, n)) / float(getattr(Q, n)) - 1) * 100
               for n in FREE)


@pytest.fixture(scope="module")
def closed_loop_fits():
    """OE and PEM fits of the same four closed-loop logs (one set shared by the tests)."""
    out = []
    for seed in SEEDS:
        log = control.closed_loop_log(Q, K_LQR, SQUARE, torque_noise=TORQUE, quantize=4096,
                                      seed=seed)
        out.append((log, sysid.fit(log, START, free=FREE),
                    sysid.fit(log, START, free=FREE, criterion="pem")))
    return out


def test_noiseless_log_is_the_filtered_loop_sample_by_sample():
    log = control.closed_loop_log(Q, K_LQR, SQUARE)
    loop = control.closed_loop(Q, K_LQR, SQUARE, velocity="filtered")
    np.testing.assert_allclose(log.u, np.asarray(loop.u), atol=1e-10)
    np.testing.assert_allclose(log.theta, np.asarray(loop.x)[:, 0], atol=1e-12)
    noisy = control.closed_loop_log(Q, K_LQR, SQUARE, torque_noise=0.01, quantize=4096, seed=1)
    counts = noisy.theta / (2 * np.pi / 4096)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)  # whole encoder counts
    assert np.max(np.abs(noisy.u - log.u)) > 0.1  # the controller reacts to the torque
    with pytest.raises(sysid.ArgumentError, match="gains"):
        control.closed_loop_log(Q, K_LQR[:3], SQUARE)


def test_pem_innovations_are_the_predictor_written_out(closed_loop_fits):
    log, _, pem = closed_loop_fits[0]
    ad, bd = (np.asarray(m) for m in sysid.discretize(pem.params, DT))
    c = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])  # θ and α, as flexjoint measures them
    gain = pem.predictor_gain
    assert gain.shape == (4, 2)
    assert np.max(np.abs(np.linalg.eigvals(ad - gain @ c))) < 1.0  # a stable predictor
    x = np.asarray(pem.x0[0], float)
    y = np.stack([log.theta, log.alpha])
    errors = np.empty((2, N))
    for k in range(N):
        errors[:, k] = y[:, k] - c @ x
        x = ad @ x + bd * log.u[k] + gain @ errors[:, k]
    rms = np.sqrt(np.mean(errors ** 2, axis=1))
    assert pem.innovation_std[0]["theta"] == pytest.approx(rms[0], rel=1e-6)
    assert pem.innovation_std[0]["alpha"] == pytest.approx(rms[1], rel=1e-6)
    # one step ahead beats the free run by far on a disturbed loop
    free_run = np.asarray(pem.states[0])[:, 0]
    assert rms[0] < 0.2 * np.sqrt(np.mean((log.theta - free_run) ** 2))
    document = json.loads(json.dumps(pem.to_dict()))
    assert document["criterion"] == "pem" and len(document["predictor_gain"]) == 4


def test_pem_removes_most_of_the_closed_loop_bias_of_output_error(closed_loop_fits):
    oe = [worst_error_pct(f) for _, f, _ in closed_loop_fits]
    pem = [worst_error_pct(f) for _, _, f in closed_loop_fits]
    # measured: OE 3.3-4.4 % (mean 3.8), PEM 0.9-3.0 % (mean 1.6; Ks's own spread at this
    # disturbance is about 2 %)
    assert np.mean(pem) < 0.6 * np.mean(oe)
    covered = sum(f.ci95[n][0] <= float(getattr(Q, n)) <= f.ci95[n][1]
                  for _, _, f in closed_loop_fits for n in FREE)
    assert covered >= 13  # of 16: 95 % intervals, four logs
    # OE's residuals are coloured at every lag tested; PEM's innovations nearly white (the
    # encoder's quantisation error, constant while the hub rests, is not)
    for _, oe_fit, pem_fit in closed_loop_fits:
        for channel in ("theta", "alpha"):
            assert oe_fit.whiteness[0][channel].fraction_outside >= 0.9
            assert pem_fit.whiteness[0][channel].fraction_outside <= 0.2


def test_with_white_encoder_noise_pem_is_within_one_percent_with_white_innovations():
    """Where the noise model holds (white encoder noise instead of quantisation, a small hub
    torque) the predictor is the right one: PEM within 1 % on each log and closer than OE,
    its innovations white, its intervals covering."""
    covered = 0
    for seed in (200, 201, 202):
        log = control.closed_loop_log(Q, K_LQR, SQUARE, torque_noise=0.005, noise=4.4e-4,
                                      seed=seed)
        oe = sysid.fit(log, START, free=FREE)
        pem = sysid.fit(log, START, free=FREE, criterion="pem")
        # measured: PEM 0.46, 0.22, 0.43 %; OE 0.57, 0.58, 0.47 %
        assert worst_error_pct(pem) <= 1.0 and worst_error_pct(pem) < worst_error_pct(oe)
        assert all(t.fraction_outside <= 0.1 for t in pem.whiteness[0].values())
        assert all(t.fraction_outside >= 0.9 for t in oe.whiteness[0].values())
        covered += sum(pem.ci95[n][0] <= float(getattr(Q, n)) <= pem.ci95[n][1] for n in FREE)
    assert covered >= 10  # of 12 (measured 11)


def test_on_open_loop_data_pem_agrees_with_oe_within_their_intervals():
    log = sysid.synthesize(Q, np.asarray(sysid.signals.prbs(N, DT, amplitude=3.0, seed=2)), dt=DT,
                           method="zoh", noise=2e-4, seed=5)
    oe = sysid.fit(log, START, free=FREE)
    pem = sysid.fit(log, START, free=FREE, criterion="pem")
    for name in FREE:
        a, b = float(getattr(oe.params, name)), float(getattr(pem.params, name))
        assert abs(a - b) <= 2 * max(oe.std[name], pem.std[name]), name
        low, high = pem.ci95[name]
        assert low <= float(getattr(Q, name)) <= high, name


@pytest.mark.parametrize("options, argument", [
    (dict(method="ode"), "method"), (dict(segment_duration=1.0), "segment_duration"),
    (dict(ci="bootstrap"), "ci"), (dict(criterion="ekf"), "criterion")])
def test_pem_refuses_what_it_does_not_do(options, argument):
    log = control.closed_loop_log(Q, K_LQR, SQUARE[:1000])
    kwargs = dict(criterion="pem") | options
    with pytest.raises(sysid.ArgumentError) as info:
        sysid.fit(log, START, free=FREE, **kwargs)
    assert info.value.argument == argument


def test_cli_fit_criterion_pem_writes_the_predictor(tmp_path, capsys):
    log = control.closed_loop_log(Q, K_LQR, SQUARE[:2500], torque_noise=TORQUE,
                                  quantize=4096, seed=3)
    path = tmp_path / "loop.csv"
    sysid.save_experiment(log, path)
    assert main(["fit", str(path), "--init", "quanser2010", "--set", "Ks=1.0",
                 "--free", "Ks,Jl,Km,Kt", "--criterion", "pem", "--out",
                 str(tmp_path / "out")]) == 0
    assert "innovations" in capsys.readouterr().out
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["criterion"] == "pem" and np.shape(result["predictor_gain"]) == (4, 2)
