"""The `sysid tune` command: JSON schema, the targets through the CLI, bad input."""

import json

import pytest

from sysid.cli import main


def test_tune_nominal_json_and_plot(tmp_path, capsys):
    out, fig = tmp_path / "t.json", tmp_path / "t.png"
    # a coarse search (the library's own tests tune to the default 2 ms)
    assert main(["tune", "--params", "quanser2010", "--tolerance", "0.05", "--json", str(out),
                 "--plot", str(fig)]) == 0
    captured = capsys.readouterr()
    assert "settling target" in captured.err  # progress
    assert "LQR" in captured.out and "tuned" in captured.out and "meets" in captured.out
    doc = json.loads(out.read_text())
    assert set(doc) >= {"K", "law", "dt", "vmax", "shaper", "metrics", "worst_case",
                        "baseline_lqr"}
    assert doc["law"] == "u = K (x_ref - x)" and len(doc["K"]) == 4
    assert doc["dt"] == 0.002 and doc["vmax"] == 10.0
    assert doc["shaper"] is None and doc["worst_case"] is None
    m = doc["metrics"]
    assert set(m) == {"tip_settling_s", "tip_overshoot_pct", "max_alpha_deg", "max_voltage"}
    # the coarse search ends at 0.246 s or 0.253 s depending on rounding: scaling the plant's
    # e^{A dt} by 1 ± 2e-16 picks one or the other (the default tolerance reaches 0.231 s)
    assert m["tip_settling_s"] <= 0.26 and m["tip_overshoot_pct"] <= 2.0
    assert m["max_alpha_deg"] <= 3.0 and m["max_voltage"] <= 10.0
    assert doc["baseline_lqr"]["K"] == pytest.approx([13.038405, -26.663931, 1.0225408,
                                                      -0.452919], rel=1e-6)
    assert doc["baseline_lqr"]["metrics"]["tip_settling_s"] == pytest.approx(0.374, abs=0.005)
    assert fig.read_bytes()[:4] == b"\x89PNG"
    # the move's time bound, and the design as a multiple of it
    assert doc["bound"]["settling_s"] == pytest.approx(0.186) and doc["bound"]["plants"] == 1
    assert doc["bound_ratio"]["nominal"] == pytest.approx(m["tip_settling_s"] / 0.186)
    assert doc["bound_ratio"]["worst_case"] is None
    assert "x the bound" in captured.out
    assert main(["tune", "--params", "quanser2010", "--json", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_tune_robust_with_a_fixed_shaper(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["tune", "--params", "quanser2010", "--robust", "Ks=0.2,Jl=0.2",
                 "--max-overshoot-pct", "2.5", "--shaper", "zv", "--no-bound", "--json",
                 str(out)]) == 0
    doc = json.loads(out.read_text())
    assert "bound" not in doc
    assert doc["robust"] == {"Ks": 0.2, "Jl": 0.2}
    w = doc["worst_case"]
    assert w["tip_settling_s"] <= 0.50 and w["tip_overshoot_pct"] <= 2.5
    assert w["max_alpha_deg"] <= 3.0
    assert doc["baseline_lqr"]["worst_case"]["tip_settling_s"] > 0.6
    sh = doc["shaper"]
    assert len(sh["amplitudes"]) == 2 and sum(sh["amplitudes"]) == pytest.approx(1.0)
    assert sh["times"][0] == 0.0 and sh["duration"] > 0
    capsys.readouterr()


@pytest.mark.parametrize("args,message", [
    (["--robust", "Ks"], "--robust"),
    (["--robust", "Kx=0.2"], "unknown parameter"),
    (["--robust", "Ks=1.5"], "fraction"),
    (["--robust", "Ks=abc"], "not a number"),
    (["--step-deg", "0"], "--step-deg"),
    (["--dt", "0"], "--dt"),
    (["--vmax", "-3"], "--vmax"),
    (["--max-alpha-deg", "nan"], "--max-alpha-deg"),
    (["--horizon", "0.01"], "--horizon"),
    (["--tolerance", "0"], "--tolerance"),
    (["--shaper", "magic"], "--shaper"),
    (["--set", "Jl=0"], "Jl"),
    (["--json", "/nonexistent/x.json"], "does not exist"),
])
def test_tune_bad_input(args, message, capsys):
    assert main(["tune", "--params", "quanser2010", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and "Traceback" not in err


LINK2 = "Jl2=2.4e-4,Ks2=6.2586,Bl2=1e-5,c2=0.5"  # mode 2 at 6.3 x mode 1 with the hub held


def test_tune_with_integral_action_writes_its_gain_and_zone(tmp_path, capsys):
    out = tmp_path / "i.json"
    assert main(["tune", "--params", "quanser2010", "--set", "u0=0.5", "--integral",
                 "--integral-zone-deg", "2", "--tolerance", "0.05", "--no-bound", "--json",
                 str(out)]) == 0
    assert "Ki = " in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert len(doc["K"]) == 4 and doc["Ki"] > 0 and doc["integral_zone_deg"] == 2.0
    assert "Ki" in doc["law"] and doc["feasible"]
    assert main(["tune", "--params", "quanser2010", "--integral", "--integral-zone-deg", "0",
                 "--json", str(tmp_path / "j.json")]) == 2
    assert "--integral-zone-deg" in capsys.readouterr().err


def test_bound_nominal_and_without_the_deflection_limit(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bound", "--params", "quanser2010", "--json", str(out)]) == 0
    assert "bound: 0.186 s over 1 plant(s)" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["settling_s"] == pytest.approx(0.186) and doc["max_alpha_deg"] == pytest.approx(3)
    assert doc["params"] == "quanser2010" and doc["robust"] is None
    assert len(doc["u"]) == round(doc["input_horizon_s"] / doc["dt"])
    assert max(abs(v) for v in doc["u"]) <= 10.0 + 1e-9
    assert main(["bound", "--params", "quanser2010", "--json", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["bound", "--params", "quanser2010", "--no-alpha-limit", "--json", str(out),
                 "--force"]) == 0
    doc = json.loads(out.read_text())
    assert doc["settling_s"] == pytest.approx(0.106) and doc["max_alpha_deg"] is None


@pytest.mark.parametrize("args,message", [
    (["--band-pct", "0"], "--band-pct"), (["--band-pct", "120"], "--band-pct"),
    (["--input-horizon", "0.001"], "--input-horizon"), (["--robust", "Ks=2"], "fraction"),
    (["--vmax", "-1"], "--vmax"), (["--set", "u0=1,delay=1", "--dt", "1e-5"], "ceiling"),
])
def test_bound_bad_input(args, message, capsys, tmp_path):
    out = tmp_path / "b.json"
    assert main(["bound", "--params", "quanser2010", "--json", str(out)] + args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_tune_a_two_mode_link(tmp_path, capsys):
    out = tmp_path / "l.json"
    assert main(["tune", "--params", "quanser2010", "--plant", "flexlink:2", "--set", LINK2,
                 "--horizon", "0.8", "--json", str(out)]) == 0
    captured = capsys.readouterr()
    assert "(flexlink:2)" in captured.err and "settling target" in captured.err
    doc = json.loads(out.read_text())
    assert doc["plant"] == "flexlink:2" and len(doc["K"]) == 6
    assert doc["states"] == ["theta", "alpha1", "alpha2", "theta_dot", "alpha1_dot",
                             "alpha2_dot"]
    assert doc["feasible"]
    m, base = doc["metrics"], doc["baseline_lqr"]["metrics"]
    assert m["tip_overshoot_pct"] <= 2.0 and m["max_alpha_deg"] <= 3.0
    assert base["tip_overshoot_pct"] == pytest.approx(8.4, abs=0.3)  # LQR misses 2 %
    assert m["tip_settling_s"] < base["tip_settling_s"] - 0.05


@pytest.mark.parametrize("args,message", [
    (["--plant", "flexlink:9"], "--plant"),
    (["--plant", "flexlink:2"], "Jl2"),
])
def test_tune_bad_plant(args, message, capsys):
    assert main(["tune", "--params", "quanser2010", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and "Traceback" not in err


def test_tune_feedforward_writes_the_pair_and_refuses_a_shaper(tmp_path, capsys):
    out = tmp_path / "f.json"
    assert main(["tune", "--params", "quanser2010", "--feedforward", "--tolerance", "0.05",
                 "--no-bound", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert len(doc["u_ff"]) == len(doc["x_ref"]) and len(doc["x_ref"][0]) == 4
    assert doc["metrics"]["tip_settling_s"] <= 0.21 and doc["law"].startswith("u = u_ff")
    capsys.readouterr()
    assert main(["tune", "--params", "quanser2010", "--feedforward", "--shaper", "zv",
                 "--json", str(tmp_path / "g.json")]) == 2
    assert "--feedforward" in capsys.readouterr().err
    report = tmp_path / "c.json"
    assert main(["certify", "--tune", str(out), "--params", "quanser2010", "--vary",
                 "Ks=0.999:1.001", "--n", "4", "--json", str(report)]) == 0
    # within ±0.1 % of the design's plant, certify's replay settles as the design did
    worst = json.loads(report.read_text())["metrics"]["tip_settling_s"]["worst"]
    assert worst == pytest.approx(doc["metrics"]["tip_settling_s"], abs=0.01)
