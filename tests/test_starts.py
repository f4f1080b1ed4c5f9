"""Checks before work and start independence (issue 31, items 3 and 4): every candidate of
``select`` and every start is checked before the first fit, a parameter freed at 0 starts
from its schema value, seeded starts say when the answer hangs on the start, and the
plant's physical relations (Kt/Km) enter the verdict."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

import sysid
from sysid import signals
from sysid.cli import main
from sysid.params import FREE_STARTS
from sysid.plants.link import TORQUE_TO_EMF_BAND
from sysid.select import Candidate, check_candidates
from sysid.starts import SIMILAR_LOSS, mode_frequency

Q = sysid.load_params("quanser2010")
SHIPPED = Path(__file__).parents[1] / "data" / "quanser2010_prbs.csv"
DT = 0.002


def _log(params, seed, n, *, method="ode"):
    """A PRBS log of ``params`` (nonlinear solver), θ on a 4096-count encoder, α with gauge
    noise of 2e-4 rad."""
    u = signals.prbs(n, DT, amplitude=1.5, seed=seed, bit_time=0.04)
    traj = sysid.simulate(params, u, dt=DT, method=method)
    count = 2 * np.pi / 4096
    theta = np.round(np.asarray(traj.theta) / count) * count
    alpha = np.asarray(traj.alpha) + np.random.default_rng(seed).normal(0.0, 2e-4, n)
    return sysid.Experiment(t=DT * np.arange(n), u=u, theta=theta, alpha=alpha, dt=DT)


def test_a_nonlinear_only_parameter_with_method_zoh_is_refused_before_any_fit():
    # audit 2 SEL06/API10: the second candidate used to be refused after the first was fitted
    record = _log(Q, 1, 600)
    reports = []
    with pytest.raises(sysid.ArgumentError, match=r"free=Ks,Tc method=zoh.*'Tc' acts only in "
                                                  r"the nonlinear model; drop method=zoh"):
        sysid.select(record, ["flexjoint", "flexjoint free=Ks,Tc method=zoh"], init=Q,
                     validate=record, cross_check=False, progress=reports.append)
    assert reports == []  # no fit started
    # a start outside its bounds, a bad starts= and an unknown option: also before any work
    for options, message in (({"bounds": {"Ks": (2.0, 3.0)}}, "outside its bounds"),
                             ({"starts": 0}, "starts must be"),
                             ({"start": 3}, "not an option of sysid.fit")):
        with pytest.raises(sysid.ArgumentError, match=message):
            sysid.select(record, ["flexjoint", "flexjoint free=Ks,Jl"], init=Q,
                         validate=record, cross_check=False, progress=reports.append,
                         **options)
    assert reports == []
    # the third candidate, Bl freed at Bl = 0, passes the checks: the fit starts it
    # from the schema value instead of refusing it after the other candidates' work
    (checked,) = check_candidates([Candidate.parse("flexjoint free=Ks,Jl,Km,Kt,Bl")], record,
                                  init=Q)
    assert checked[1].Bl == 0


def test_the_select_command_refuses_sel06_in_one_line_before_fitting(tmp_path, capsys):
    path = tmp_path / "log.csv"
    sysid.save_experiment(_log(Q, 2, 600), path)
    out = tmp_path / "sel"
    assert main(["select", f"{path}@0:0.8", "--validate", f"{path}@0.8:", "--init",
                 "quanser2010", "--no-cross-check", "--candidates",
                 "flexjoint; flexjoint free=Ks,Jl,Km,Kt,Tc method=zoh", "--out",
                 str(out)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "method=zoh" in err[0] and "'Tc'" in err[0], err
    assert "selecting" not in captured.out and not out.exists()
    assert main(["fit", str(path), "--init", "quanser2010", "--starts", "0", "--out",
                 str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--starts" in err[0]


def test_freeing_bl_or_tc_at_zero_starts_from_the_schema_value():
    record = _log(Q.replace(Bl=2e-3), 3, 1500, method="zoh")
    reports = []
    result = sysid.fit(record, Q, free=("Ks", "Jl", "Km", "Kt", "Bl"), starts=1,
                       progress=reports.append)
    assert Q.Bl == 0 and result.schema_starts == {"Bl": FREE_STARTS["Bl"]}
    assert result.converged and result.params.Bl == pytest.approx(2e-3, rel=0.05)
    assert result.to_dict()["schema_starts"] == {"Bl": 1e-3}
    # Tc with the nonlinear model: the README's snippet from the default start Tc = 0
    short = _log(Q.replace(Tc=0.02), 4, 500)
    friction = sysid.fit(short, Q, free=("Ks", "Jl", "Km", "Kt", "Tc"), method="ode",
                         starts=1, warm_start_steps=0)
    assert friction.schema_starts == {"Tc": 0.01}
    assert friction.params.Tc == pytest.approx(0.02, rel=0.1)
    # a field without a schema start is still refused, naming the fix, before any work
    reports.clear()
    with pytest.raises(sysid.ArgumentError, match=r"'g' must start positive \(give a start, "
                                                  r"e\.g\. --set g=VALUE"):
        sysid.fit(record, Q, free=("Ks", "g"), progress=reports.append)
    assert reports == []


def test_starts_agree_on_a_well_posed_log():
    truth = Q.replace(Ks=1.1, Jl=2.2e-3, Bl=1e-3, Tc=0.004)  # nonlinear truth, linear fit
    record = _log(truth, 5, 2500)
    result = sysid.fit(record, Q, starts=6)
    spread = result.start_spread
    assert len(spread.losses) == 6 and spread.origins[0] == "given"
    assert spread.origins[1].startswith("data: Ks")  # the mode-frequency start
    assert spread.distinct == () and result.verdict == "ok", result.suspect_reasons
    close = [k for k in range(6) if spread.relative_loss(k) < SIMILAR_LOSS]
    assert len(close) >= 4
    for k in close:  # each agrees with the final estimate within its interval
        for i, name in enumerate(spread.free):
            low, high = result.ci95[name]
            assert low <= spread.estimates[k][i] <= high, (k, name)
    # the linear model of a log with friction: Ks biased, measured +7 %, by the model error
    assert result.params.Ks == pytest.approx(1.1, rel=0.1)
    doc = result.to_dict()["starts"]
    assert len(doc["starts"]) == 6 and doc["distinct"] == []


def test_starts_that_reach_different_optima_with_similar_losses_turn_suspect():
    # Kt and Rm enter only as Kt/Rm: every start ends on a different point of that valley
    record = _log(Q, 6, 1500, method="zoh")
    result = sysid.fit(record, Q, free=("Ks", "Jl", "Km", "Kt", "Rm"), starts=4)
    spread = result.start_spread
    assert spread.distinct and result.verdict == "suspect"
    assert any("hangs on the start" in reason for reason in result.suspect_reasons)
    ratios = [est[3] / est[4] for est in spread.estimates]  # Kt/Rm agrees ...
    assert max(ratios) / min(ratios) == pytest.approx(1.0, abs=1e-3)
    kts = [est[3] for est in spread.estimates]  # ... Kt alone does not
    assert max(kts) / min(kts) > 1.1


def test_starts_one_gives_the_single_start_fit_and_the_default_ends_on_the_same_optimum():
    log = sysid.load_experiment(SHIPPED)
    single = sysid.fit(log, Q, starts=1)
    assert single.start_spread is None and single.to_dict()["starts"] is None
    default = sysid.fit(log, Q)
    assert default.start_spread.continued_from == 0
    for name in single.free:
        assert float(getattr(default.params, name)) == float(getattr(single.params, name))
    assert default.loss == single.loss and default.verdict == single.verdict == "ok"


def test_the_mode_frequency_start_finds_the_shipped_logs_hub_held_mode():
    log = sysid.load_experiment(SHIPPED)
    truth = log.metadata["sidecar"]["params"]
    hz = math.sqrt(truth["Ks"] / truth["Jl"]) / (2 * math.pi)
    assert mode_frequency(log, hz / 3, 3 * hz) == pytest.approx(hz, rel=0.01)
    flat = sysid.Experiment(t=log.t, u=log.u, theta=log.theta, dt=log.dt,
                            alpha=np.random.default_rng(0).normal(0, 1e-3, len(log.t)))
    # α that does not answer the voltage: no start (the ratio alone would peak at the
    # hub-held frequency, the zero of u → θ)
    assert mode_frequency(flat, hz / 3, 3 * hz) is None


def test_the_dc_motor_relation_kt_km_enters_the_verdict():
    plant = sysid.FLEXJOINT
    assert plant.consistency(Q) == []
    low, high = TORQUE_TO_EMF_BAND
    second_rig = Q.replace(Km=0.0107, Kt=0.106 * 0.0107)  # the README's second-rig fit
    (reason,) = plant.consistency(second_rig)
    assert "Kt/Km = 0.106" in reason and f"{low:g} … {high:g}" in reason
    assert plant.consistency(second_rig, free=("Ks", "Jl")) == []  # the user's own constants


def test_a_log_in_degrees_read_as_radians_ends_suspect_naming_kt_km(tmp_path, capsys):
    # audit 2 SC08 (critical): the shipped log with both angles × 180/π
    deg = tmp_path / "deg.csv"
    with open(SHIPPED, newline="") as src, open(deg, "w", newline="") as dst:
        rows = csv.reader(src)
        writer = csv.writer(dst)
        writer.writerow(next(rows))
        for t, u, theta, alpha in rows:
            writer.writerow([t, u, repr(math.degrees(float(theta))),
                             repr(math.degrees(float(alpha)))])
    assert main(["fit", str(deg), "--init", "quanser2010", "--out", str(tmp_path / "f")]) == 3
    out = capsys.readouterr().out
    verdict = [line for line in out.splitlines() if line.startswith("verdict: SUSPECT")]
    assert verdict and "Kt/Km = 3.28e+03" in verdict[0] and "--units deg" in verdict[0]
    assert "starts: 4" in out
    # read with --units deg, the same log is fine
    assert main(["fit", str(deg), "--units", "deg", "--init", "quanser2010", "--out",
                 str(tmp_path / "g")]) == 0
