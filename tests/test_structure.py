"""What was fitted travels with the parameters (params.json's "structure", read by every
command that reads a params file), and no failure exits 0 (exit status 3 with a "verdict"
and its "reasons", no NaN printed or saved)."""

import dataclasses
import functools
import json

import numpy as np
import pytest

import sysid
from sysid.cli import main

NOMINAL = sysid.load_params("quanser2010")
FRICTION = NOMINAL.replace(Tc=0.05)  # N m: about 4 % of the hub's stall torque at 10 V
NONLINEAR = sysid.ModelStructure(method="ode", free=("Ks", "Jl", "Km", "Kt", "Tc"))


def _no_nan(text: str):
    """The JSON document of ``text``, refusing NaN and Infinity."""
    def refuse(constant):
        raise ValueError(f"{constant} in the JSON")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A nonlinear fit's params.json (method ode, Tc > 0), the same values written by hand
    (no structure), and a short log of the nonlinear plant."""
    folder = tmp_path_factory.mktemp("structure")
    sysid.save_params(FRICTION, folder / "ode.json", structure=NONLINEAR)
    sysid.save_params(FRICTION, folder / "hand.json")
    assert main(["synth", "--params", str(folder / "hand.json"), "--method", "ode", "--input",
                 "prbs:1.5:3", "--duration", "1", "--dt", "0.005", "--noise", "1e-4",
                 "--out", str(folder / "log.csv")]) == 0
    return folder


def test_params_json_records_the_structure_and_a_hand_written_file_keeps_the_defaults(
        tmp_path, files):
    params, structure = sysid.read_params(files / "ode.json")
    assert structure == NONLINEAR and structure.friction == "viscous+coulomb"
    assert structure.recorded >= {"method", "free", "plant", "criterion"}
    assert float(params.Tc) == 0.05
    document = json.loads((files / "ode.json").read_text())
    assert document["plant"] == "flexjoint" and document["structure"]["method"] == "ode"
    assert document["structure"]["free"][-1] == "Tc"
    _, hand = sysid.read_params(files / "hand.json")
    assert (hand.method, hand.plant, hand.recorded) == ("zoh", "flexjoint", frozenset())
    # a file that builds on the fit inherits its structure
    (tmp_path / "child.json").write_text(json.dumps({"base": str(files / "ode.json"),
                                                     "Ks": 1.3}))
    child, inherited = sysid.read_params(tmp_path / "child.json")
    assert float(child.Ks) == 1.3 and inherited == NONLINEAR
    for broken, message in (({"method": "rk4"}, "'method' must be one of"),
                            ({"friction": "viscous", "method": "ode"}, "'friction'"),
                            ({"delay": 2}, "delay 2 differs"),
                            ({"colour": 1}, "unknown key 'colour'")):
        (tmp_path / "bad.json").write_text(json.dumps({**NOMINAL.to_dict(),
                                                       "structure": broken}))
        with pytest.raises(sysid.ParamsError, match=message):
            sysid.read_params(tmp_path / "bad.json")


def _run(capsys, argv):
    status = main(argv)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _three(capsys, files, make, tmp_path):
    """The command ``make(params, extra, tag)`` from the fit's params.json, from the
    hand-written file with --method ode, and from the fit's with --method zoh (which must
    warn in one line): their (status, out, err)."""
    fitted = _run(capsys, make(files / "ode.json", [], "fitted"))
    explicit = _run(capsys, make(files / "hand.json", ["--method", "ode"], "explicit"))
    linear = _run(capsys, make(files / "ode.json", ["--method", "zoh"], "linear"))
    assert "warning: --method" not in fitted[2] + explicit[2]
    warnings = [line for line in linear[2].splitlines() if line.startswith("warning")]
    assert len(warnings) == 1 and "--method zoh" in warnings[0]
    assert "fitted with method ode" in warnings[0] and "Tc = 0.05 N m" in warnings[0]
    return fitted, explicit, linear


def test_compare_scores_the_fitted_model_by_default(tmp_path, files, capsys):
    def make(params, extra, tag):
        return ["compare", str(files / "log.csv"), "--params", str(params), *extra,
                "--out", str(tmp_path / tag)]

    runs = _three(capsys, files, make, tmp_path)
    assert all(status == 0 for status, _, _ in runs)
    fits = [_no_nan((tmp_path / tag / "compare.json").read_text())
            for tag in ("fitted", "explicit", "linear")]
    assert fits[0]["fit_percent"] == fits[1]["fit_percent"]
    assert fits[0]["structure"]["method"] == "ode" and fits[2]["structure"]["method"] == "zoh"
    # the log is of the nonlinear plant: the linear model, which drops Tc, scores worse
    assert fits[2]["fit_percent"]["theta"] < fits[0]["fit_percent"]["theta"] - 1


def test_simulate_follows_the_fitted_method(tmp_path, files, capsys):
    def make(params, extra, tag):
        return ["simulate", "--params", str(params), *extra, "--input", "step:1",
                "--duration", "0.5", "--dt", "0.005", "--out", str(tmp_path / f"{tag}.csv")]

    runs = _three(capsys, files, make, tmp_path)
    assert all(status == 0 for status, _, _ in runs)
    tables = [np.loadtxt(tmp_path / f"{tag}.csv", delimiter=",", skiprows=1)
              for tag in ("fitted", "explicit", "linear")]
    assert np.array_equal(tables[0], tables[1])
    # the steady hub speed of a 1 V step (theta over the last arm period; columns t,u,theta,
    # ...): b_V/B_eff on the linear model, (b_V - Tc)/B_eff with the fit's Coulomb friction
    b_v, b_emf = (float(v) for v in sysid.motor_gains(FRICTION))
    damping = float(FRICTION.Beq) + b_emf
    period = round(1 / float(np.ravel(sysid.modes(FRICTION).pair_hz)[0]) / 0.005)
    speed = [(t[-1, 2] - t[-1 - period, 2]) / (t[-1, 0] - t[-1 - period, 0]) for t in tables]
    assert speed[0] == pytest.approx((b_v - 0.05) / damping, rel=1e-2)
    assert speed[2] == pytest.approx(b_v / damping, rel=1e-2)


def test_analyze_steps_the_fitted_model(tmp_path, files, capsys):
    def make(params, extra, tag):
        return ["analyze", "--params", str(params), *extra, "--duration", "1", "--dt",
                "0.005", "--json", str(tmp_path / f"{tag}.json")]

    runs = _three(capsys, files, make, tmp_path)
    assert all(status == 0 for status, _, _ in runs)
    docs = [_no_nan((tmp_path / f"{tag}.json").read_text())
            for tag in ("fitted", "explicit", "linear")]
    assert docs[0]["step"] == docs[1]["step"] and docs[0]["step_method"] == "ode"
    # the hub turns through less in the 1 s step with the friction (the linear model's is
    # 1.7 rad)
    assert docs[0]["step"]["theta"]["peak"] < docs[2]["step"]["theta"]["peak"] - 0.5


def test_tune_designs_on_the_fitted_model(tmp_path, files, capsys):
    def make(params, extra, tag):
        return ["tune", "--params", str(params), *extra, "--horizon", "0.6", "--dt", "0.005",
                "--tolerance", "1", "--no-bound", "--json", str(tmp_path / f"{tag}.json")]

    runs = _three(capsys, files, make, tmp_path)
    docs = [_no_nan((tmp_path / f"{tag}.json").read_text())
            for tag in ("fitted", "explicit", "linear")]
    for (status, _, _), doc in zip(runs, docs, strict=True):
        assert status == (0 if doc["feasible"] else 3)
    assert docs[0]["method"] == docs[1]["method"] == "ode" and docs[2]["method"] == "zoh"
    assert docs[0]["K"] == docs[1]["K"] and docs[0]["metrics"] == docs[1]["metrics"]
    assert docs[0]["K"] != docs[2]["K"]
    assert docs[0]["structure"]["friction"] == "viscous+coulomb"


def test_certify_replays_the_loop_on_the_fitted_model(tmp_path, files, capsys):
    design = tmp_path / "lqr.json"  # a design tuned on the linear model
    status, _, _ = _run(capsys, ["tune", "--params", "quanser2010", "--horizon", "0.6",
                                 "--dt", "0.005", "--tolerance", "1", "--no-bound", "--json",
                                 str(design)])
    assert status == 0 and _no_nan(design.read_text())["verdict"] == "feasible"

    def make(params, extra, tag):
        return ["certify", "--tune", str(design), "--params", str(params), *extra, "--vary",
                "Ks=0.95:1.05", "--n", "4", "--horizon", "0.6", "--json",
                str(tmp_path / f"{tag}.json")]

    runs = _three(capsys, files, make, tmp_path)
    assert all(status == 0 for status, _, _ in runs)
    # the fit's method replaces the design's, saying so in one line
    assert runs[0][2].count("certified with method ode") == 1
    docs = [_no_nan((tmp_path / f"{tag}.json").read_text())
            for tag in ("fitted", "explicit", "linear")]
    assert docs[0]["metrics"] == docs[1]["metrics"] and docs[0]["structure"]["method"] == "ode"
    assert docs[0]["metrics"] != docs[2]["metrics"]
    assert docs[0]["verdict"] == "no specification"
    # a specification every plant misses: exit 3, and the reason names the limit
    status, out, _ = _run(capsys, make(files / "ode.json", ["--max-settling", "0.01"],
                                       "missed"))
    doc = _no_nan((tmp_path / "missed.json").read_text())
    assert status == 3 and doc["verdict"] == "missed" and "exit status 3" in out
    assert doc["reasons"][0].startswith("tip_settling_s: 4 of 4 plants above --max-settling "
                                        "0.01")
    assert "nan" not in out.lower()


def test_shape_takes_the_linear_modes_and_says_the_friction_is_left_out(tmp_path, files,
                                                                          capsys):
    status, _, err = _run(capsys, ["shape", "--params", str(files / "ode.json"), "--kind",
                                   "zvd", "--json", str(tmp_path / "fitted.json")])
    assert status == 0 and err.count("note: ") == 1 and "Coulomb friction" in err
    status, _, err = _run(capsys, ["shape", "--params", str(files / "hand.json"), "--kind",
                                   "zvd", "--json", str(tmp_path / "hand.json")])
    assert status == 0 and "note" not in err
    fitted, hand = (_no_nan((tmp_path / name).read_text()) for name in ("fitted.json",
                                                                         "hand.json"))
    assert fitted["amplitudes"] == hand["amplitudes"] and fitted["times"] == hand["times"]
    assert fitted["structure"]["method"] == "ode" and fitted["verdict"] == "ok"


def test_a_nonlinear_fit_writes_its_structure_and_the_next_command_uses_it(tmp_path, files,
                                                                           capsys):
    out = tmp_path / "fit"
    status, _, _ = _run(capsys, ["fit", str(files / "log.csv"), "--init",
                                 str(files / "hand.json"), "--method", "ode", "--free",
                                 "Ks,Jl,Tc", "--out", str(out)])
    assert status in (0, 3)
    params, structure = sysid.read_params(out / "params.json", ranges=False)
    assert (structure.method, structure.free, structure.plant) == ("ode", ("Ks", "Jl", "Tc"),
                                                                  "flexjoint")
    assert _no_nan((out / "result.json").read_text())["structure"] == structure.to_dict()
    tables = []
    for tag, extra in (("fitted", []), ("explicit", ["--method", "ode"])):
        source = out / "params.json" if tag == "fitted" else tmp_path / "hand.json"
        if tag == "explicit":
            sysid.save_params(params, source)
        assert main(["simulate", "--params", str(source), *extra, "--input", "step:1",
                     "--duration", "0.3", "--dt", "0.005", "--out",
                     str(tmp_path / f"{tag}.csv")]) == 0
        tables.append(np.loadtxt(tmp_path / f"{tag}.csv", delimiter=",", skiprows=1))
    assert np.array_equal(tables[0], tables[1])
    # a refit from the fit's params.json fits the nonlinear model again (Tc is free in it
    # only there), without a --method; --method zoh is honoured with one warning line
    again = tmp_path / "again"
    status, printed, err = _run(capsys, ["fit", str(files / "log.csv"), "--init",
                                         str(out / "params.json"), "--free", "Ks,Jl,Tc",
                                         "--starts", "1", "--out", str(again)])
    assert status in (0, 3) and "(ode)" in printed and "warning: --method" not in err
    assert sysid.read_params(again / "params.json", ranges=False)[1].method == "ode"
    status, _, err = _run(capsys, ["fit", str(files / "log.csv"), "--init",
                                   str(out / "params.json"), "--method", "zoh", "--free",
                                   "Ks,Jl", "--starts", "1", "--out", str(tmp_path / "zoh")])
    assert [line for line in err.splitlines() if line.startswith("warning: --method zoh")]


def test_an_unconverged_fit_is_suspect_in_the_api_too(files):
    log = sysid.load_experiment(files / "log.csv")
    result = sysid.fit(log, NOMINAL.replace(Ks=1.5), max_iterations=1, starts=1)
    assert not result.converged and result.verdict == "suspect"
    assert any("did not converge" in r for r in result.suspect_reasons)


def test_a_select_whose_chosen_fit_is_suspect_exits_3(tmp_path, files, capsys):
    # the angles scaled by 20 (a unit error): the fit reproduces them with Kt 20x and Km
    # 1/20x, so the chosen fit breaks the DC motor's Kt = Km and select must not exit 0
    log = sysid.load_experiment(files / "log.csv")
    scaled = tmp_path / "scaled.csv"
    sysid.save_experiment(dataclasses.replace(log, theta=log.theta * 20, alpha=log.alpha * 20,
                                              metadata={}), scaled)
    out = tmp_path / "sel"
    status, printed, _ = _run(capsys, [
        "select", f"{scaled}@0:0.6", "--validate", f"{scaled}@0.6:", "--init", "quanser2010",
        "--candidates", "flexjoint free=Ks,Jl,Km,Kt", "--no-cross-check", "--starts", "1",
        "--out", str(out)])
    document = _no_nan((out / "select.json").read_text())
    assert status == 3 and document["verdict"] == "suspect"
    assert any("Kt/Km" in r for r in document["reasons"]) and "exit status 3" in printed


def test_a_fit_that_did_not_converge_exits_3(tmp_path, files, capsys, monkeypatch):
    monkeypatch.setattr(sysid, "fit", functools.partial(sysid.fit, max_iterations=1))
    out = tmp_path / "fit"
    status, stdout, _ = _run(capsys, ["fit", str(files / "log.csv"), "--init", "quanser2010",
                                      "--set", "Ks=1.5", "--out", str(out)])
    result = _no_nan((out / "result.json").read_text())
    assert status == 3 and result["converged"] is False and result["verdict"] == "suspect"
    assert any("did not converge in 1 iterations" in r for r in result["suspect_reasons"])
    assert "NOT converged" in stdout and "exit status 3" in stdout


def test_an_infeasible_tune_exits_3_naming_the_constraints(tmp_path, capsys):
    out = tmp_path / "t.json"
    status, stdout, stderr = _run(capsys, ["tune", "--params", "quanser2010", "--vmax", "0.5",
                                           "--max-alpha-deg", "0.1", "--horizon", "0.5",
                                           "--tolerance", "0.05", "--json", str(out)])
    doc = _no_nan(out.read_text())
    assert status == 3 and doc["verdict"] == "infeasible" and doc["feasible"] is False
    assert "the tip does not settle within the horizon" in doc["reasons"]
    alpha = [r for r in doc["reasons"] if r.startswith("|alpha| peak")]
    assert len(alpha) == 1 and alpha[0].endswith("> max_alpha_deg 0.1 deg")
    assert float(alpha[0].split()[2]) == pytest.approx(doc["metrics"]["max_alpha_deg"],
                                                       rel=1e-3)
    assert doc["metrics"]["tip_settling_s"] is None
    assert "nan" not in (stdout + stderr).lower()
    assert "verdict: INFEASIBLE" in stdout and "not reached" in stdout
    progress = [line for line in stderr.splitlines() if "settling target" in line]
    assert progress and all("missed: " in line for line in progress)


def test_tune_prints_a_progress_line_once_per_change(tmp_path, capsys, monkeypatch):
    from sysid.cli import tune as tune_command

    real = tune_command.control.tune

    def twice(*args, progress, **kwargs):  # every report sent twice
        return real(*args, progress=lambda r: (progress(r), progress(r)), **kwargs)

    monkeypatch.setattr(tune_command.control, "tune", twice)
    status, _, stderr = _run(capsys, ["tune", "--params", "quanser2010", "--horizon", "0.6",
                                      "--dt", "0.005", "--tolerance", "1", "--no-bound"])
    lines = [line for line in stderr.splitlines() if "settling target" in line]
    assert status == 0 and lines
    assert all(a != b for a, b in zip(lines, lines[1:], strict=False))
