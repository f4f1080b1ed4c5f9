"""The `sysid shape` command: JSON schema, reference values and targets, bad input."""

import json
import math

import numpy as np
import pytest

import sysid
from sysid import shaping
from sysid.cli import main

WN, ZETA = 2 * math.pi * 3.0, 0.02
TD = 2 * math.pi / (WN * math.sqrt(1 - ZETA**2))


def run(tmp_path, *args):
    out = tmp_path / "s.json"
    assert main(["shape", *args, "--json", str(out), "--force"]) == 0
    return json.loads(out.read_text())


def test_zvd_json_matches_shaping_md(tmp_path, capsys):
    doc = run(tmp_path, "--wn", str(WN), "--zeta", str(ZETA), "--kind", "zvd")
    assert set(doc) >= {"kind", "wn", "zeta", "amplitudes", "times", "duration", "vmax_band",
                        "band", "insensitivity"}
    assert doc["kind"] == "zvd" and doc["band"] == pytest.approx([0.8, 1.2])
    assert doc["amplitudes"] == pytest.approx([0.265953, 0.499507, 0.234541], abs=1e-6)
    assert doc["times"] == pytest.approx([0, 0.16670, 0.33340], abs=1e-5)
    assert doc["duration"] == pytest.approx(TD, rel=1e-12)
    assert doc["vmax_band"] == pytest.approx(0.090757, abs=1e-6)  # V(0.8 wn) of the table
    assert doc["insensitivity"] == pytest.approx(0.29656, abs=1e-5)
    assert doc["excitation"]["step_range"] == pytest.approx([0.0, 1.0])
    assert "Td" in capsys.readouterr().out


def test_umzv_reports_what_its_negative_impulse_excites(tmp_path, capsys):
    doc = run(tmp_path, "--wn", str(WN), "--zeta", str(ZETA), "--kind", "umzv")
    assert min(doc["amplitudes"]) < 0 and doc["duration"] == pytest.approx(TD / 3, rel=0.05)
    assert doc["excitation"]["high_frequency_v"] > 1.0
    assert "negative impulses" in capsys.readouterr().out


@pytest.mark.parametrize("td,target", [(1.0, 0.0474), (1.5, 0.0073)])
def test_robust_design_reaches_the_optimum(tmp_path, td, target, capsys):
    doc = run(tmp_path, "--wn", str(WN), "--zeta", str(ZETA), "--kind", "robust",
              "--max-duration", str(td))
    assert doc["duration"] <= td * TD * (1 + 1e-9)
    assert doc["vmax_band"] <= target
    assert sum(doc["amplitudes"]) == pytest.approx(1.0) and min(doc["amplitudes"]) >= 0
    # the reported worst case is the true one: check it on a fine grid
    sh = shaping.Shaper(doc["amplitudes"], doc["times"])
    grid = np.linspace(0.8, 1.2, 20001) * WN
    assert float(np.max(shaping.residual_vibration(sh, grid, ZETA))) <= doc["vmax_band"] + 1e-9
    capsys.readouterr()


def test_si_on_a_sample_grid_from_params(tmp_path, capsys):
    doc = run(tmp_path, "--params", "quanser2010", "--kind", "si", "--band", "0.2", "--dt",
              "0.002")
    wn, zeta = (float(v) for v in shaping.arm_mode(sysid.load_params("quanser2010")))
    assert doc["wn"] == pytest.approx(wn) and doc["zeta"] == pytest.approx(zeta)
    assert "arm mode" in doc["mode_source"]
    assert doc["vmax_band"] <= 0.05 + 1e-9
    for t in doc["times"]:
        assert abs(t / 0.002 - round(t / 0.002)) < 1e-9  # on the controller's grid
    assert doc["insensitivity"] >= 0.4 - 1e-6
    capsys.readouterr()


def test_flexlink2_shaper_covers_both_link_modes(tmp_path, capsys):
    q = sysid.load_params("quanser2010")
    jl2, ks2 = 0.1 * q.Jl, 0.1 * 6.3**2 * q.Ks  # MODEL.md §9: f2/f1 = 6.3 with the hub held
    doc = run(tmp_path, "--params", "quanser2010", "--plant", "flexlink:2", "--set",
              f"Jl2={jl2!r},Ks2={ks2!r},Bl2=1e-5,c2=0.5", "--kind", "zv", "--band", "0.1")
    wn, zeta = shaping.oscillatory_modes(q.replace(Jl2=jl2, Ks2=ks2, Bl2=1e-5, c2=0.5),
                                         plant="flexlink:2")
    assert [m["wn"] for m in doc["modes"]] == pytest.approx(wn, rel=1e-12)
    assert [m["zeta"] for m in doc["modes"]] == pytest.approx(zeta, rel=1e-12)
    assert doc["wn"] == pytest.approx(wn[0], rel=1e-12)  # Td is the slowest mode's
    # one ZV per mode, convolved: 4 impulses, zero vibration at both modes
    sh = shaping.Shaper(doc["amplitudes"], doc["times"])
    assert sh.n_impulses == 4
    assert np.max(np.asarray(shaping.residual_vibration(sh, wn, zeta))) < 1e-12
    assert doc["duration"] == pytest.approx(sum(0.5 * m["td"] for m in doc["modes"]),
                                            rel=1e-12)
    # the worst case over both ±10 % bands is the larger of the per-mode ones (14.5 %)
    assert doc["vmax_band"] == pytest.approx(max(m["vmax_band"] for m in doc["modes"]))
    assert doc["vmax_band"] == pytest.approx(0.14509, rel=1e-3)
    assert "mode 2" in capsys.readouterr().out


def test_plot_is_written(tmp_path, capsys):
    fig = tmp_path / "s.png"
    assert main(["shape", "--wn", "10", "--zeta", "0.1", "--kind", "ei", "--plot",
                 str(fig)]) == 0
    assert fig.read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()


@pytest.mark.parametrize("args,message", [
    (["--kind", "zv"], "--wn"),
    (["--wn", "10", "--zeta", "0.1", "--plant", "flexlink:2", "--kind", "zv"], "--plant needs"),
    (["--wn", "10", "--kind", "zv"], "--wn"),
    (["--wn", "10", "--zeta", "0.1", "--params", "quanser2010", "--kind", "zv"], "either"),
    (["--wn", "-1", "--zeta", "0.1", "--kind", "zv"], "--wn"),
    (["--wn", "10", "--zeta", "1", "--kind", "zv"], "--zeta"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "zv", "--band", "0"], "--band"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "ei", "--vtol", "2"], "--vtol"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "zv", "--dt", "0.002"], "--dt"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "zvd", "--max-duration", "1"], "--max-duration"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "robust", "--max-duration", "-1"],
     "--max-duration"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "si", "--band", "0.4", "--max-duration",
      "0.6"], "--kind si"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "magic"], "--kind"),
    (["--params", "nosuch", "--kind", "zv"], "--params"),
    (["--wn", "10", "--zeta", "0.1", "--set", "Ks=1", "--kind", "zv"], "--set"),
    (["--wn", "10", "--zeta", "0.1", "--kind", "zv", "--json", "/nonexistent/a.json"],
     "does not exist"),
])
def test_shape_bad_input(args, message, capsys):
    assert main(["shape", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and "Traceback" not in err
