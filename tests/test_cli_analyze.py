"""The `sysid analyze` command: the JSON schema against MODEL.md §6, figures, bad input."""

import json
import math

import numpy as np
import pytest

import sysid
from sysid.cli import main


def test_analyze_json_reproduces_the_reference_numbers(tmp_path, capsys):
    out = tmp_path / "q.json"
    figs = tmp_path / "figs"
    assert main(["analyze", "--params", "quanser2010", "--json", str(out),
                 "--plots", str(figs)]) == 0
    printed = capsys.readouterr().out
    assert "4.97267" in printed and "0.14282" in printed and "5.37406" in printed
    assert "does not settle" in printed  # the hub ramps under a voltage step
    doc = json.loads(out.read_text())
    assert set(doc) >= {"poles", "frequencies_hz", "damping_ratio", "dc_speed_gain", "step"}
    def order(z):
        return (z.real, z.imag)

    poles = sorted((complex(re, im) for re, im in doc["poles"]), key=order)
    expected = sorted([0, -18.371684, -4.4622516 + 30.923912j, -4.4622516 - 30.923912j],
                      key=order)
    for got, want in zip(poles, expected, strict=True):
        assert abs(got - want) < 1e-5
    assert doc["frequencies_hz"] == pytest.approx(
        {"free_free": 5.37406, "hub_fixed": 4.07956, "oscillatory": 4.97267}, rel=1e-5)
    assert doc["damping_ratio"] == pytest.approx(0.14282, rel=1e-4)
    assert doc["plant"] == "flexjoint" and len(doc["modes"]) == 1  # its one pair, as above
    assert doc["modes"][0]["frequency_hz"] == doc["frequencies_hz"]["oscillatory"]
    assert doc["modes"][0]["damping_ratio"] == doc["damping_ratio"]
    assert doc["hub_held_hz"] == pytest.approx([4.07956], rel=1e-5)
    assert doc["dc_speed_gain"] == pytest.approx(1.8210380, rel=1e-7)
    assert doc["critical_voltage"] is None  # horizontal: no gravity limit
    assert set(doc["step"]) == {"theta", "alpha", "tip"}
    theta, alpha = doc["step"]["theta"], doc["step"]["alpha"]
    assert theta["settles"] is False and theta["settling_time"] is None
    assert alpha["settles"] is True and 0.6 < alpha["settling_time"] < 1.1
    assert set(theta) >= {"rise_time", "settling_time", "overshoot_pct", "peak", "peak_time",
                          "final"}
    assert doc["resonances"]["theta"]["antiresonance_hz"] == pytest.approx([4.07956], rel=1e-5)
    for name in ("bode.png", "pole_zero.png", "step.png"):
        assert (figs / name).read_bytes()[:4] == b"\x89PNG"
    # existing outputs are kept without --force
    assert main(["analyze", "--params", "quanser2010", "--json", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["analyze", "--params", "quanser2010", "--plots", str(figs)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["analyze", "--params", "quanser2010", "--plots", str(figs), "--force"]) == 0


def test_analyze_vertical_step_settles_at_the_static_equilibrium(tmp_path, capsys):
    out = tmp_path / "v.json"
    assert main(["analyze", "--params", "thesis_vertical", "--step", "0.5", "--method", "ode",
                 "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["critical_voltage"] == pytest.approx(1.1486964, rel=1e-7)
    tip = doc["step"]["tip"]
    assert tip["settles"] and tip["final"] == pytest.approx(0.45034486, rel=2e-3)
    assert doc["step"]["alpha"]["final"] == pytest.approx(-0.064130435, rel=2e-3)
    assert doc["damping_ratio"] == pytest.approx(0.39174, rel=1e-4)
    # without gravity the thesis's eigenvalues
    assert main(["analyze", "--params", "thesis_vertical", "--no-gravity", "--json",
                 str(tmp_path / "g0.json")]) == 0
    g0 = json.loads((tmp_path / "g0.json").read_text())
    assert g0["frequencies_hz"]["oscillatory"] == pytest.approx(3.23719, rel=1e-5)
    assert g0["damping_ratio"] == pytest.approx(0.44179, rel=1e-4)
    assert min(abs(complex(*p)) for p in g0["poles"]) < 1e-9
    capsys.readouterr()


def test_analyze_set_override_moves_the_arm_mode(tmp_path, capsys):
    out = tmp_path / "k.json"
    assert main(["analyze", "--params", "quanser2010", "--set", "Ks=2.5", "--json",
                 str(out)]) == 0
    doc = json.loads(out.read_text())
    jh, jl = 2.5842e-3, 1.900211e-3
    ft = math.sqrt(2.5 * (jh + jl) / (jh * jl)) / (2 * math.pi)
    assert doc["frequencies_hz"]["free_free"] == pytest.approx(ft, rel=1e-9)
    assert "with Ks=2.5" in doc["params"]
    capsys.readouterr()


def test_analyze_flexlink2_lists_both_link_modes(tmp_path, capsys):
    # MODEL.md §9: mode 2 with a tenth of the inertia and 6.3 × the hub-held frequency
    jl, ks = 1.900211e-3, 1.248497532
    jl2, ks2 = 0.1 * jl, 0.1 * 6.3**2 * ks
    out = tmp_path / "l2.json"
    assert main(["analyze", "--params", "quanser2010", "--plant", "flexlink:2", "--set",
                 f"Jl2={jl2!r},Ks2={ks2!r},Bl2=1e-5,c2=0.5", "--duration", "1", "--json",
                 str(out)]) == 0
    printed = capsys.readouterr().out
    assert "oscillatory pairs 4.94718 Hz (zeta 0.13045), 26.62258 Hz (zeta 0.00581)" in printed
    doc = json.loads(out.read_text())
    assert doc["plant"] == "flexlink:2" and len(doc["poles"]) == 6
    # every pair, by rising frequency, as numpy finds them in the linear model's A
    params = sysid.load_params("quanser2010").replace(Jl2=jl2, Ks2=ks2, Bl2=1e-5, c2=0.5)
    lam = np.linalg.eigvals(np.asarray(sysid.linear_model(params, plant="flexlink:2").A))
    upper = lam[lam.imag > 1e-6][np.argsort(np.abs(lam[lam.imag > 1e-6]))]
    assert [m["frequency_hz"] for m in doc["modes"]] == pytest.approx(
        np.abs(upper) / (2 * math.pi), rel=1e-10)
    assert [m["damping_ratio"] for m in doc["modes"]] == pytest.approx(
        -upper.real / np.abs(upper), rel=1e-8)
    assert doc["hub_held_hz"] == pytest.approx(
        [math.sqrt(ks / jl) / (2 * math.pi), math.sqrt(ks2 / jl2) / (2 * math.pi)], rel=1e-12)
    # the least-damped pair is mode 2; the α channel resonates at both
    assert doc["frequencies_hz"]["oscillatory"] == pytest.approx(26.62258, rel=1e-6)
    assert len(doc["resonances"]["alpha"]["resonance_hz"]) == 2
    assert set(doc["step"]) == {"theta", "alpha", "tip"}


@pytest.mark.parametrize("args,message", [
    (["--params", "nosuch"], "--params"),
    (["--params", "quanser2010", "--set", "Ks=abc"], "Ks"),
    (["--params", "quanser2010", "--set", "Ks=-1"], "Ks"),
    (["--params", "quanser2010", "--step", "0"], "--step"),
    (["--params", "quanser2010", "--step", "nan"], "--step"),
    (["--params", "quanser2010", "--settle-band", "1.5"], "--settle-band"),
    (["--params", "quanser2010", "--dt", "-0.1"], "--dt"),
    (["--params", "quanser2010", "--duration", "0"], "--duration"),
    (["--params", "quanser2010", "--method", "euler"], "--method"),
    (["--params", "quanser2010", "--json", "/nonexistent/dir/a.json"], "does not exist"),
    (["--params", "quanser2010", "--plots", "/nonexistent/dir/figs"], "does not exist"),
    (["--params", "quanser2010", "--bogus"], "unrecognized"),
    (["--params", "quanser2010", "--plant", "flexlink:2"], "needs parameter 'Jl2'"),
    (["--params", "quanser2010", "--plant", "flexbeam"], "--plant"),
])
def test_analyze_bad_input_is_one_line_and_status_2(args, message, capsys, tmp_path):
    assert main(["analyze", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_analyze_plots_into_a_file_is_refused(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("keep")
    assert main(["analyze", "--params", "quanser2010", "--plots", str(target)]) == 2
    assert "is a file" in capsys.readouterr().err
    assert target.read_text() == "keep"
