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
    for i, channel in enumerate(("theta", "alpha")):
        expected = 100 * (1 - np.linalg.norm(errors[i]) / np.linalg.norm(y[i] - y[i].mean()))
        assert pem.prediction_fit_percent[0][channel] == pytest.approx(expected, rel=1e-9)
    # one step ahead beats the free run by far on a disturbed loop
    free_run = np.asarray(pem.states[0])[:, 0]
    assert rms[0] < 0.2 * np.sqrt(np.mean((log.theta - free_run) ** 2))
    # the verdict judges the fit on what it minimised, the one-step FIT
    assert pem.criterion_fit_percent == pem.prediction_fit_percent
    assert not any("FIT" in reason for reason in pem.suspect_reasons)
    document = json.loads(json.dumps(pem.to_dict()))
    assert document["criterion"] == "pem" and len(document["predictor_gain"]) == 4
    assert document["prediction_fit_percent"]["theta"] == pytest.approx(
        pem.prediction_fit_percent[0]["theta"])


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


def test_on_a_richly_excited_loop_pem_meets_the_bias_targets():
    """Issue 18's targets on the excitation of an identification run (a new ±20° level every
    0.1 s, experiments/pem_coverage.py --reference steps), 0.03 N m, four logs: OE biased by
    several percent, PEM within 1 % on average and under a third of OE's error, with its
    intervals covering. Measured: OE 1.9-7.6 % (mean 4.6), PEM 0.74-1.08 % (mean 0.88),
    14 of 16 intervals; over 100 seeds OE 4.4 %, PEM 0.91 %, coverage 94-95 %."""
    oe, pem, covered = [], [], 0
    for seed in SEEDS:
        levels = np.random.default_rng([seed, 1]).uniform(-20.0, 20.0, N // 50)
        log = control.closed_loop_log(Q, K_LQR, np.radians(np.repeat(levels, 50)),
                                      torque_noise=TORQUE, quantize=4096, seed=seed)
        oe.append(worst_error_pct(sysid.fit(log, START, free=FREE)))
        fitted = sysid.fit(log, START, free=FREE, criterion="pem")
        pem.append(worst_error_pct(fitted))
        covered += sum(fitted.ci95[n][0] <= float(getattr(Q, n)) <= fitted.ci95[n][1]
                       for n in FREE)
    assert np.mean(oe) > 3.0
    assert np.mean(pem) <= 1.0 and max(pem) < 1.5
    assert np.mean(pem) <= np.mean(oe) / 3
    assert covered >= 13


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
    (dict(segment_duration=1.0), "segment_duration"),
    (dict(ci="bootstrap"), "ci"), (dict(criterion="ekf"), "criterion")])
def test_pem_refuses_what_it_does_not_do(options, argument):
    log = control.closed_loop_log(Q, K_LQR, SQUARE[:1000])
    kwargs = dict(criterion="pem") | options
    with pytest.raises(sysid.ArgumentError) as info:
        sysid.fit(log, START, free=FREE, **kwargs)
    assert info.value.argument == argument


@pytest.fixture(scope="module")
def pem_command(tmp_path_factory):
    """One `sysid fit --criterion pem` of a closed-loop log written as a DAQ would, shared by
    the command-line tests: (the log's path, the output folder, what it printed)."""
    import contextlib
    import io

    folder = tmp_path_factory.mktemp("pem")
    log = control.closed_loop_log(Q, K_LQR, SQUARE[:2500], torque_noise=TORQUE,
                                  quantize=4096, seed=3)
    path = folder / "loop.csv"
    sysid.save_experiment(log, path)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = main(["fit", str(path), "--init", "quanser2010", "--set", "Ks=1.0",
                       "--free", "Ks,Jl,Km,Kt", "--criterion", "pem", "--out",
                       str(folder / "out")])
    assert status == 0
    return path, folder / "out", printed.getvalue()


def test_cli_fit_criterion_pem_writes_the_predictor(pem_command):
    _, out, printed = pem_command
    assert "innovations" in printed
    result = json.loads((out / "result.json").read_text())
    assert result["criterion"] == "pem" and np.shape(result["predictor_gain"]) == (4, 2)


def test_k_step_prediction_is_the_predictor_written_out(closed_loop_fits):
    """sysid.prediction.predict against the predictor run sample by sample in numpy, then
    each prediction propagated K − 1 samples on the input alone; K = 1 gives the fit's
    innovations, K past the record the simulation."""
    log, _, pem = closed_loop_fits[1]
    ad, bd = (np.asarray(m) for m in sysid.discretize(pem.params, DT))
    c = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    gain, x0 = pem.predictor_gain, np.asarray(pem.x0[0], float)
    y, u = np.stack([log.theta, log.alpha]), np.asarray(log.u)
    samples, horizon = 300, 7
    one_step = np.empty((samples + 1, 4))
    one_step[0] = x0
    for k in range(samples):
        one_step[k + 1] = ad @ one_step[k] + bd * u[k] + gain @ (y[:, k] - c @ one_step[k])
    expected = np.empty((samples, 2))
    for k in range(samples):
        start = max(k - horizon + 1, 0)
        x = one_step[start].copy()
        for i in range(start, k):
            x = ad @ x + bd * u[i]
        expected[k] = c @ x
    predicted = sysid.prediction.predict(pem.params, u, y, dt=DT, predictor_gain=gain,
                                         horizon=horizon, x0=x0)
    np.testing.assert_allclose(predicted[:samples], expected, rtol=0, atol=1e-12)
    innovations = y.T - sysid.prediction.predict(pem.params, u, y, dt=DT, predictor_gain=gain,
                                                 horizon=1, x0=x0)
    rms = np.sqrt(np.mean(innovations ** 2, axis=0))
    assert rms[0] == pytest.approx(pem.innovation_std[0]["theta"], rel=1e-9)
    assert rms[1] == pytest.approx(pem.innovation_std[0]["alpha"], rel=1e-9)
    simulated = np.asarray(sysid.simulate(pem.params, u, dt=DT, x0=x0).x)[:, :2]
    for far in (N, 10 * N, float("inf")):
        np.testing.assert_allclose(sysid.prediction.predict(
            pem.params, u, y, dt=DT, predictor_gain=gain, horizon=far, x0=x0), simulated,
            rtol=0, atol=1e-9)


def test_compare_scores_the_k_step_prediction_and_without_a_gain_the_simulation(
        closed_loop_fits):
    log, oe, pem = closed_loop_fits[2]
    simulation = sysid.compare(log, pem.params)
    assert simulation.prediction_fit_percent is None and simulation.horizon == float("inf")
    fits = {k: sysid.compare(log, pem.params, horizon=k, predictor_gain=pem.predictor_gain)
            for k in (1, 10)}
    for channel in ("theta", "alpha"):
        one, ten = (fits[k].prediction_fit_percent[0][channel] for k in (1, 10))
        assert one > ten > simulation.fit_percent[0][channel]  # less data, worse prediction
        assert fits[1].fit_percent[0][channel] == pytest.approx(
            simulation.fit_percent[0][channel])  # the simulation's score is still there
    no_noise_model = sysid.compare(log, oe.params, horizon=10)
    assert no_noise_model.prediction_fit_percent == no_noise_model.fit_percent  # as MATLAB
    for bad in (0, 2.5, -1, "3", True, float("nan")):
        with pytest.raises(sysid.ArgumentError) as info:
            sysid.compare(log, pem.params, horizon=bad, predictor_gain=pem.predictor_gain)
        assert info.value.argument == "horizon"
    with pytest.raises(sysid.ArgumentError) as info:
        sysid.compare(log, pem.params, horizon=5, predictor_gain=pem.predictor_gain[:3])
    assert info.value.argument == "predictor_gain"


def test_cli_compare_horizon_scores_the_prediction_of_a_pem_fit(pem_command, tmp_path, capsys):
    path, fitted, _ = pem_command
    out = tmp_path / "cmp"
    assert main(["compare", str(path), "--params", str(fitted / "params.json"), "--horizon",
                 "10", "--predictor", str(fitted / "result.json"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "10-step prediction: FIT" in printed
    document = json.loads((out / "compare.json").read_text())
    assert document["horizon"] == 10
    scores, simulated = document["prediction_fit_percent"], document["fit_percent"]
    assert scores["theta"] > simulated["theta"] and scores["alpha"] > simulated["alpha"]
    assert document["logs"][0]["prediction_fit_percent"] == scores
    assert (out / "compare-1.png").stat().st_size > 10_000


def test_cli_compare_horizon_bad_input_is_one_line(pem_command, tmp_path, capsys):
    path, fitted, _ = pem_command
    oe_result = tmp_path / "oe.json"
    document = json.loads((fitted / "result.json").read_text())
    oe_result.write_text(json.dumps(document | {"predictor_gain": None}))
    short = tmp_path / "short.json"
    short.write_text(json.dumps(document | {"predictor_gain": document["predictor_gain"][:3]}))
    other = tmp_path / "other.json"
    other.write_text(json.dumps(document | {"plant": "flexlink:2"}))
    cases = [(["--horizon", "0"], "--horizon"), (["--horizon", "ten"], "--horizon"),
             (["--predictor", str(fitted / "result.json")], "--horizon K"),
             (["--horizon", "5", "--predictor", str(oe_result)], "predictor_gain"),
             (["--horizon", "5", "--predictor", str(short)], "shape"),
             (["--horizon", "5", "--predictor", str(other)], "plant"),
             (["--horizon", "5", "--predictor", str(tmp_path / "absent.json")], "cannot read"),
             (["--horizon", "5", "--predictor", str(path)], "JSON")]
    for k, (extra, expected) in enumerate(cases):
        out = tmp_path / f"cmp{k}"
        status = main(["compare", str(path), "--params", str(fitted / "params.json"),
                       *extra, "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert status == 2 and expected in err and "\n" not in err and not out.exists(), extra


def test_nonlinear_pem_innovations_are_the_extended_predictor_written_out():
    """method="ode": the constant-gain extended predictor x̂_{k+1} = F(x̂_k, u_k) + L e_k,
    against the same predictor with F taken sample by sample from simulate(method="ode")
    (diffrax, adaptive) on a hub with Coulomb friction."""
    rough = Q.replace(Tc=0.01, Jh=2.084e-3, Beq=0.015)
    log = control.closed_loop_log(rough, K_LQR, SQUARE[:400], torque_noise=TORQUE,
                                  quantize=4096, seed=11)
    result = sysid.fit(log, rough, free=(), criterion="pem", method="ode")
    gain, x = result.predictor_gain, np.asarray(result.x0[0], float)
    y = np.stack([log.theta, log.alpha])
    errors = np.empty((2, y.shape[1]))
    for k in range(y.shape[1]):
        errors[:, k] = y[:, k] - x[:2]
        held = np.full(2, log.u[k])
        x = np.asarray(sysid.simulate(rough, held, dt=DT, x0=x, method="ode").x)[1] \
            + gain @ errors[:, k]
    rms = np.sqrt(np.mean(errors ** 2, axis=1))
    assert result.innovation_std[0]["theta"] == pytest.approx(rms[0], rel=1e-5)
    assert result.innovation_std[0]["alpha"] == pytest.approx(rms[1], rel=1e-5)


def test_nonlinear_pem_agrees_with_linear_pem_where_the_models_agree(closed_loop_fits):
    """On the horizontal, frictionless quanser2010 the nonlinear model is the linear one to
    within the solver: the two predictors' estimates agree far inside their intervals."""
    log, _, linear = closed_loop_fits[3]
    nonlinear = sysid.fit(log, START, free=FREE, criterion="pem", method="ode")
    assert nonlinear.criterion == "pem" and nonlinear.predictor_gain.shape == (4, 2)
    for name in FREE:
        a, b = float(getattr(nonlinear.params, name)), float(getattr(linear.params, name))
        assert abs(a / b - 1) < 1e-3 and abs(a - b) < 0.2 * linear.std[name]


def test_real_log_study_skips_cleanly_without_the_logs(tmp_path, monkeypatch, capsys):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).parents[1] / "experiments" / "real_pem.py"
    spec = importlib.util.spec_from_file_location("real_pem", script)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    monkeypatch.setattr(study.real_flexlink, "DEFAULT_DATA", tmp_path / "absent")
    monkeypatch.setattr(study.second_rig, "DATA", tmp_path / "absent")
    assert study.main([]) == 0
    assert "skipped" in capsys.readouterr().out


def test_nonlinear_k_step_prediction_runs_each_predicted_state_ahead():
    """compare(method="ode", horizon=K): from each state of the extended predictor, K − 1
    samples of simulate(method="ode") on the logged voltage, checked sample by sample; on a
    hub with friction, delay and bias, so the windows must carry the voltage as applied."""
    from sysid.prediction import extended_predictor_states
    from sysid.simulate import effective_input

    rough = Q.replace(Tc=0.01, Jh=2.084e-3, Beq=0.015, u0=0.05, delay=1)
    log = control.closed_loop_log(rough, K_LQR, SQUARE[:300], torque_noise=TORQUE,
                                  quantize=4096, seed=12)
    result = sysid.fit(log, rough, free=(), criterion="pem", method="ode")
    gain, x0 = result.predictor_gain, np.asarray(result.x0[0], float)
    y = np.stack([log.theta, log.alpha])
    horizon = 6
    comparison = sysid.compare(log, rough, method="ode", horizon=horizon, predictor_gain=gain)
    predicted = comparison.predictions[0]
    x0 = np.asarray(comparison.prediction_x0[0], float)  # the predictor's own start
    c = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    applied = np.asarray(effective_input(rough, log.u))
    states, ran = extended_predictor_states(rough, applied, y, x0, DT, gain, c,
                                            plant=sysid.FLEXJOINT,
                                            coulomb_smoothing=sysid.COULOMB_SMOOTHING)
    assert bool(ran)
    states = np.asarray(states)
    plain = rough.replace(u0=0.0, delay=0)
    for k in (horizon - 1, 40, 151, 299):
        j = k - horizon + 1
        window = np.r_[applied[j:k], 0.0]
        x = np.asarray(sysid.simulate(plain, window, dt=DT, x0=states[j], method="ode").x)
        np.testing.assert_allclose(predicted[k], c @ x[-1], rtol=0, atol=1e-9)
    one = sysid.compare(log, rough, method="ode", horizon=1, predictor_gain=gain)
    np.testing.assert_allclose(one.predictions[0], states @ c.T, rtol=0, atol=1e-12)
    scores = comparison.prediction_fit_percent[0]
    assert scores["theta"] > comparison.fit_percent[0]["theta"]


def test_a_pem_fit_is_suspect_on_a_poor_one_step_fit_not_on_its_free_run(closed_loop_fits):
    from sysid.fit_checks import suspect_reasons

    log, _, pem = closed_loop_fits[0]
    drifting = pem._replace(fit_percent=[{"theta": -40.0, "alpha": 90.0}])
    assert not any("FIT" in r for r in suspect_reasons(drifting, START, log))
    poor = pem._replace(prediction_fit_percent=[{"theta": 99.0, "alpha": 20.0}])
    reasons = suspect_reasons(poor, START, log)
    assert any(r.startswith("one-step prediction FIT of alpha is 20.0 %") for r in reasons)


def test_pem_on_two_closed_loop_records_of_the_two_mode_link():
    """The protocol's other plant, two records sharing one predictor gain, each with its own
    estimated initial state: OE biased by several percent with no interval covering, PEM
    within 1.5 % and covering. Measured: OE 1.6-7.9 %, PEM 0.12-1.38 %."""
    truth = Q.replace(Jl2=Q.Jl / 8, Ks2=Q.Ks * 4, Bl2=2e-5, c2=0.6, gs=0.8)
    gains = np.asarray(control.lqr(truth, plant="flexlink:2"))
    logs = []
    for seed in (5, 6):
        levels = np.random.default_rng([seed, 1]).uniform(-20.0, 20.0, 60)
        logs.append(control.closed_loop_log(truth, gains, np.radians(np.repeat(levels, 50)),
                                            torque_noise=TORQUE, quantize=4096, seed=seed,
                                            plant="flexlink:2"))
    start = truth.replace(Ks=0.8 * truth.Ks, Jl=1.2 * truth.Jl, Km=1.1 * truth.Km,
                          Kt=0.9 * truth.Kt)
    fits = {c: sysid.fit(logs, start, free=FREE, plant="flexlink:2", criterion=c)
            for c in ("oe", "pem")}

    def errors(result):
        return [abs(float(getattr(result.params, n)) / float(getattr(truth, n)) - 1) * 100
                for n in FREE]

    def covered(result):
        return sum(result.ci95[n][0] <= float(getattr(truth, n)) <= result.ci95[n][1]
                   for n in FREE)

    assert max(errors(fits["oe"])) > 5.0 and covered(fits["oe"]) <= 1
    pem = fits["pem"]
    assert pem.converged and pem.verdict == "ok"
    assert max(errors(pem)) < 1.5 and covered(pem) == 4
    assert pem.predictor_gain.shape == (6, 2) and len(pem.x0) == 2
    assert all(x0.shape == (6,) for x0 in pem.x0)
    assert len(pem.prediction_fit_percent) == 2
