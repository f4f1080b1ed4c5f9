"""Structure selection (`sysid.select`, `sysid select`): it picks the structure that made
the data, the criteria are MATLAB's, and bad candidates are refused before any fit."""

import json
import math

import numpy as np
import pytest

import sysid
from sysid import signals
from sysid.cli import main
from sysid.select import Candidate, information_criteria

Q = sysid.load_params("quanser2010")
F1 = float(np.sqrt(Q.Ks / Q.Jl) / (2 * np.pi))
JL2 = 2.0e-4
KS2 = JL2 * (2 * np.pi * 6.3 * F1) ** 2
LINK = Q.replace(Jl2=JL2, Ks2=KS2, Bl2=2e-5, c2=0.6, gs=0.8, u0=0.03)
"""A two-mode link with a gauge gain and an amplifier bias (the truth of the first log)."""
DT = 0.002
COUNT = 2 * np.pi / 4096


def _log(params, plant, seed, n):
    """A PRBS log simulated by the nonlinear solver: θ on a 4096-count encoder, α with
    gauge noise (2e-4 rad)."""
    u = signals.prbs(n, DT, amplitude=1.5, seed=seed, bit_time=0.04)
    traj = sysid.simulate(params, u, dt=DT, method="ode", plant=plant)
    theta = np.round(np.asarray(traj.theta) / COUNT) * COUNT
    alpha = np.asarray(traj.alpha) + np.random.default_rng(seed).normal(0.0, 2e-4, n)
    return sysid.Experiment(t=DT * np.arange(n), u=u, theta=theta, alpha=alpha, dt=DT)


# the starting guess of a user: mode 1 from the nominal set, mode 2 guessed near 6.3 f1
START = Q.replace(Ks=1.3 * Q.Ks, Jl=0.8 * Q.Jl, Km=1.2 * Q.Km, Kt=0.85 * Q.Kt, Jl2=1.5 * JL2,
                  Ks2=1.5 * JL2 * (2 * np.pi * 5.5 * F1) ** 2, Bl2=4e-5, c2=1.0)
SMALL = "flexjoint free=Ks,Jl,Km,Kt"
BIG = "flexlink:2 free=Ks,Jl,Km,Kt,u0,gs,Ks2,Jl2,c2"


@pytest.fixture(scope="module")
def link_selection():
    return sysid.select(_log(LINK, "flexlink:2", 1, 3000), [SMALL, BIG], init=START,
                        validate=_log(LINK, "flexlink:2", 2, 1500))


@pytest.fixture(scope="module")
def joint_selection():
    return sysid.select(_log(Q, "flexjoint", 3, 3000), [SMALL, BIG], init=START,
                        validate=_log(Q, "flexjoint", 4, 1500), cross_check=False)


def test_a_two_mode_log_selects_the_two_mode_link(link_selection):
    best = link_selection.best
    assert best.candidate.plant == "flexlink:2"
    other = link_selection.ranked[1]
    assert best.held_out["alpha"] > other.held_out["alpha"] + 5  # the gauge gain and mode 2
    assert best.held_out["alpha"] > 95 and best.held_out["theta"] > 98
    assert best.criteria["aic"] < other.criteria["aic"]
    for name in ("Ks", "Jl", "gs"):
        assert float(getattr(best.fit.params, name)) == pytest.approx(
            float(getattr(LINK, name)), rel=0.01), name
    assert best.unphysical == ()
    # both modes' hub-held frequencies found (the split of mode 2 between Ks2, Jl2 and c2 is
    # the fit's business: tests/test_plants.py), and refit on the validation log they agree
    (f1, h1), (f2, h2) = best.modes_hz
    assert f1 == pytest.approx(F1, rel=0.005) and f2 == pytest.approx(6.3 * F1, rel=0.005)
    assert math.isfinite(h2) and h2 > 0
    assert best.cross_check_hz is not None and len(best.cross_check_hz) == 2


def test_a_one_mode_log_is_not_given_the_bigger_model(joint_selection):
    best = joint_selection.best
    assert best.candidate.plant == "flexjoint"
    big = next(r for r in joint_selection.ranked if r.candidate.plant == "flexlink:2")
    assert big.criteria["aic"] > best.criteria["aic"]  # the criterion must not prefer it
    assert best.held_out["alpha"] > 95


def test_the_selection_knows_its_json(link_selection):
    doc = json.loads(json.dumps(link_selection.to_dict()))
    assert doc["criterion"] == "aic" and len(doc["ranked"]) == 2
    first = doc["ranked"][0]
    assert first["plant"] == "flexlink:2" and first["delay"] == 0
    assert set(first["held_out_fit_percent"]) == {"theta", "alpha"}
    assert first["params"]["Ks2"]["ci95"][0] < first["params"]["Ks2"]["value"]


def test_information_criteria_are_matlabs():
    rng = np.random.default_rng(0)
    e = [rng.normal(size=(2, 300)) * [[0.1], [0.02]], rng.normal(size=(2, 200)) * [[0.1], [0.02]]]
    got = information_criteria(e, 5)
    stacked = np.hstack(e)
    n, p, d = 500, 2, 5
    det = np.linalg.det(stacked @ stacked.T / n)
    assert got["aic"] == pytest.approx(n * np.log(det) + 2 * d + n * p * (np.log(2 * np.pi) + 1))
    assert got["bic"] == pytest.approx(n * np.log(det) + d * np.log(n)
                                       + n * p * (np.log(2 * np.pi) + 1))
    assert got["fpe"] == pytest.approx(det * (1 + d / n) / (1 - d / n))


def test_candidates_parse_and_bad_ones_are_named():
    c = Candidate.parse("flexlink:2 free=Ks,Jl,Tc delay=0:3 c2=0.5")
    assert c.plant == "flexlink:2" and c.free == ("Ks", "Jl", "Tc")
    assert c.delays == (0, 1, 2, 3) and c.settings == (("c2", 0.5),)
    assert c.method_for(sysid.get_plant(c.plant)) == "ode"  # Tc is free
    assert Candidate.parse("flexjoint").method_for(sysid.FLEXJOINT) == "zoh"
    for text, message in (("rigid free=Ks", "unknown plant"), ("flexjoint free=Kx", "'Kx'"),
                          ("flexjoint delay=3:1", "delay"), ("flexjoint Ks=abc", "finite"),
                          ("flexjoint speed=2", "unknown setting"), ("flexjoint Ks", "NAME=VALUE"),
                          ("flexjoint method=rk4", "method")):
        with pytest.raises(sysid.ArgumentError, match=message):
            Candidate.parse(text)


def test_a_candidate_the_start_cannot_run_is_refused_before_any_fit():
    record = _log(Q, "flexjoint", 5, 400)
    with pytest.raises(sysid.ParamsError, match="Ks2"):
        sysid.select(record, ["flexjoint", "flexlink:2 free=Ks,Ks2"], init=Q, validate=record)
    with pytest.raises(sysid.ArgumentError, match="criterion"):
        sysid.select(record, ["flexjoint"], init=Q, validate=record, criterion="hqc")


def test_coulomb_friction_with_the_linear_method_is_refused_in_one_line(tmp_path, capsys):
    record = _log(Q, "flexjoint", 6, 400)
    with pytest.raises(ValueError, match="only in the nonlinear model.*method='ode'"):
        sysid.fit(record, Q, free=("Ks", "Tc"))
    path = tmp_path / "log.csv"
    sysid.save_experiment(record, path)
    assert main(["fit", str(path), "--init", "quanser2010", "--free", "Ks,Tc", "--out",
                 str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--method ode" in err[0] and "Tc" in err[0]
    assert not (tmp_path / "f").exists()


def test_select_command_writes_the_table_json_figure_and_params(tmp_path, capsys,
                                                               joint_selection):
    # the joint selection's problem through the CLI (record lengths, candidates and the
    # parameter structure alike, so its compiled fits are reused): one file, cut by @START:STOP
    path = tmp_path / "log.csv"
    sysid.save_experiment(_log(Q, "flexjoint", 7, 4500), path)
    out = tmp_path / "sel"
    start = ",".join(f"{name}={float(getattr(START, name))!r}"
                     for name in ("Ks", "Jl", "Km", "Kt", "Jl2", "Ks2", "Bl2", "c2"))
    assert main(["select", f"{path}@0:6", "--validate", f"{path}@6:", "--init",
                 "quanser2010", "--set", start, "--candidates", f"{SMALL}; {BIG}",
                 "--no-cross-check", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "held-out theta" in printed and f"chosen: {SMALL}" in printed
    doc = json.loads((out / "select.json").read_text())
    assert [r["candidate"] for r in doc["ranked"]][0] == SMALL
    assert doc["ranked"][0]["held_out_fit_percent"]["alpha"] > 95
    assert (out / "select.png").read_bytes()[:4] == b"\x89PNG"
    fitted = sysid.load_params(out / "params.json")
    assert fitted.Ks == pytest.approx(Q.Ks, rel=0.01)
    # bad input: one line, status 2, nothing written
    for args, message in (([f"{path}@x:2"], "crop"), ([f"{path}@3:1"], "crop"),
                          ([str(path), "--candidates", "flexjoint free=Zz"], "'Zz'")):
        argv = ["select", *args, "--validate", str(path), "--init", "quanser2010",
                "--out", str(tmp_path / "bad")]
        if "--candidates" not in args:
            argv += ["--candidates", "flexjoint"]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        assert not (tmp_path / "bad").exists()


def test_the_cross_check_refits_without_a_parameter_left_at_its_bound():
    # Q has no arm damping (Bl = 0): a start with some ends at the bound 0, and the
    # cross-check refit on the validation log holds it there instead of failing to start
    record = _log(Q, "flexjoint", 11, 1500)
    selection = sysid.select(record, ["flexjoint free=Ks,Jl,Km,Kt,Bl"],
                             init=Q.replace(Bl=2e-4), validate=_log(Q, "flexjoint", 12, 1500))
    best = selection.best
    assert "Bl" in best.fit.at_bound and best.cross_check_hz is not None
    assert best.cross_check_hz[0][0] == pytest.approx(F1, rel=0.01)
