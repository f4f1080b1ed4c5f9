"""The `sysid fit` command end to end, and its bad-input cases."""

import json
from pathlib import Path

import pytest

import sysid
from sysid.cli import main

DATA = Path(__file__).parents[1] / "data"


def test_fit_command_end_to_end(tmp_path, capsys):
    out = tmp_path / "fit"
    status = main(["fit", str(DATA / "quanser2010_prbs.csv"), "--init", "quanser2010",
                   "--set", "Ks=0.8,Jl=0.0025,Km=0.01", "--validate",
                   str(DATA / "quanser2010_square.csv"), "--out", str(out)])
    captured = capsys.readouterr()
    printed = captured.out
    assert status == 0
    assert "Levenberg-Marquardt   1: loss" in captured.err  # progress, one line per iteration
    assert "95 % interval" in printed and "true" in printed and "converged" in printed
    result = json.loads((out / "result.json").read_text())
    truth = json.loads((DATA / "quanser2010_prbs.csv.json").read_text())["params"]
    for name in ("Ks", "Jl", "Km", "Kt"):
        entry = result["params"][name]
        assert entry["free"] and abs(entry["value"] / truth[name] - 1) < 0.01
        assert entry["ci95"][0] < entry["value"] < entry["ci95"][1] and entry["std"] > 0
    assert result["params"]["Jh"] == {"value": truth["Jh"], "free": False, "std": None,
                                      "ci95": None}
    assert result["fit_percent"]["theta"] > 99 and result["validation_fit_percent"]["alpha"] > 95
    assert result["converged"] and result["identifiability"]["ok"]
    assert len(result["x0"]) == 1 and len(result["x0"][0]) == 4
    assert set(result["whiteness"][0]) == {"theta", "alpha"}
    assert 0 <= result["whiteness"][0]["alpha"]["p_value"] <= 1
    assert result["segments"] == [1] and result["at_bound"] == []
    fitted = sysid.load_params(out / "params.json")  # usable as --params / --init
    assert abs(fitted.Ks / truth["Ks"] - 1) < 0.01
    assert (out / "fit.png").read_bytes()[:4] == b"\x89PNG"
    # an existing folder is kept without --force, replaced with it
    assert main(["fit", str(DATA / "quanser2010_prbs.csv"), "--init", "quanser2010",
                 "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_fit_warns_about_an_unidentifiable_combination(tmp_path, capsys):
    status = main(["fit", str(DATA / "quanser2010_square.csv"), "--init", "quanser2010",
                   "--free", "Ks,Jl,Kt,Rm", "--set", "Rm=3", "--out", str(tmp_path / "f")])
    printed = capsys.readouterr().out
    # the seeded starts end at other points of the Kt/Rm valley: suspect (issue 31)
    assert status == 3
    assert "cannot determine" in printed and "Kt" in printed and "Rm" in printed
    result = json.loads((tmp_path / "f" / "result.json").read_text())
    assert any("hangs on the start" in r and "Kt" in r and "Rm" in r
               for r in result["suspect_reasons"])
    assert not result["identifiability"]["ok"]
    assert result["params"]["Rm"]["ci95"] is None


def test_fit_with_bounds_and_segments(tmp_path, capsys):
    out = tmp_path / "f"
    status = main(["fit", str(DATA / "quanser2010_square.csv"), "--init", "quanser2010",
                   "--set", "Ks=1.0", "--bounds", "Ks=0.5:1.1,Jl=:0.01", "--segment", "1",
                   "--out", str(out)])
    printed = capsys.readouterr().out
    # pressed against its bound, Levenberg-Marquardt runs out of its 100 iterations: an
    # unconverged fit is suspect (exit status 3), the output written all the same
    assert status == 3 and "NOT converged after 100" in printed
    assert "Ks ended at its bound" in printed and "(at bound)" in printed
    result = json.loads((out / "result.json").read_text())
    assert result["verdict"] == "suspect" and result["converged"] is False
    assert result["at_bound"] == ["Ks"] and result["params"]["Ks"]["value"] == pytest.approx(1.1)
    assert result["params"]["Ks"]["ci95"] is None and result["params"]["Jl"]["ci95"]
    assert result["segments"] == [10]  # the 10 s log in 1 s segments


@pytest.mark.parametrize(
    "extra, fragment",
    [(["--free", "Ks,Kx"], "unknown parameter 'Kx'"),
     (["--init", "nope"], "--init: unknown parameter set 'nope'"),
     (["--columns", "t=time"], "column 'time (t)' is missing"),
     (["--units", "grad"], "invalid choice: 'grad'"),
     (["--validate", "missing.csv"], "missing.csv: file not found"),
     (["--bounds", "Ks=1"], "expected NAME=LO:HI"),
     (["--bounds", "Rm=1:3"], "'Rm' is not among --free"),
     (["--bounds", "Ks=a:3"], "lower bound 'a' is not a number"),
     (["--bounds", "Ks=2:3"], "outside its bounds"),
     (["--segment", "-1"], "--segment must be a positive number"),
     (["--continuity", "nan"], "--continuity must be a finite weight")],
)
def test_fit_bad_input(tmp_path, capsys, extra, fragment):
    args = ["fit", str(DATA / "quanser2010_square.csv"), "--init", "quanser2010",
            "--out", str(tmp_path / "f"), *extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "f").exists()


def test_fit_missing_output_parent_and_data(tmp_path, capsys):
    assert main(["fit", str(DATA / "quanser2010_square.csv"), "--init", "quanser2010",
                 "--out", str(tmp_path / "no" / "f")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "absent.csv"), "--init", "quanser2010",
                 "--out", str(tmp_path / "f")]) == 2
    assert "absent.csv: file not found" in capsys.readouterr().err
