"""`sysid demo` end to end: the files, and the numbers each stage must reach."""

import json

import pytest

from sysid.cli import main


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "sysid-demo"
    assert main(["demo", "--out", str(out)]) == 0
    return out


def test_demo_writes_its_report_and_figures(demo_folder):
    names = {p.name for p in demo_folder.iterdir()}
    assert {"report.md", "result.json", "fit.png", "bode.png", "shapers.png",
            "closed_loop.png"} <= names
    report = (demo_folder / "report.md").read_text()
    assert "95 % interval" in report and "![closed loop](closed_loop.png)" in report
    assert not any(p.name.startswith(".") for p in demo_folder.parent.iterdir())


def test_demo_numbers(demo_folder):
    r = json.loads((demo_folder / "result.json").read_text())
    for name, p in r["fit"]["params"].items():
        assert abs(p["estimate"] / p["truth"] - 1) < 0.01, name
        assert abs(p["start"] / p["truth"] - 1) > 0.19  # started far away
        assert p["ci95"][0] < p["truth"] < p["ci95"][1], name
    assert r["fit"]["validation_fit_percent"]["alpha"] > 95
    shapers = r["open_loop_shapers"]
    assert shapers["robust"]["duration_td"] <= 1.0 + 1e-9
    for other in ("ZVD", "EI"):
        assert shapers["robust"]["worst_v_over_grid"] < shapers[other]["worst_v_over_grid"]
        assert shapers["robust"]["worst_residual_deg"] < shapers[other]["worst_residual_deg"]
    tuned, lqr = r["closed_loop"]["tuned"]["worst_case"], r["closed_loop"]["LQR"]["worst_case"]
    assert tuned["tip_settling_s"] <= 0.50 < lqr["tip_settling_s"]
    assert tuned["tip_overshoot_pct"] <= 2.5 and tuned["max_alpha_deg"] <= 3.0
    assert r["closed_loop"]["tuned"]["nonlinear_filtered"]["tip_settling_s"] is not None
    assert r["seconds"] < 180


def test_demo_keeps_an_existing_folder_without_force(demo_folder, capsys):
    before = sorted(p.name for p in demo_folder.iterdir())
    assert main(["demo", "--out", str(demo_folder)]) == 2
    assert "exists" in capsys.readouterr().err
    assert sorted(p.name for p in demo_folder.iterdir()) == before
