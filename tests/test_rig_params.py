"""Parameter files that build on a named set, a starting set from rig constants, and the
validation workflow (``sysid compare``, per-log validation in ``sysid fit``)."""

import json
import math

import numpy as np
import pytest

import sysid
from sysid.cli import main
from sysid.rig import from_rig
from sysid.simulate import synthesize


def test_a_parameter_file_names_a_base_and_overrides_some_keys(tmp_path):
    (tmp_path / "a.json").write_text('{"base": "quanser2010", "Ks": 1.1}')
    (tmp_path / "b.json").write_text('{"base": "a.json", "Jl": 0.003, "plant": "flexjoint"}')
    (tmp_path / "loop.json").write_text('{"base": "loop.json"}')
    (tmp_path / "bad.json").write_text('{"base": 3}')
    nominal = sysid.load_params("quanser2010")
    a, structure = sysid.read_params(tmp_path / "a.json")
    assert float(a.Ks) == 1.1 and structure.recorded == frozenset()  # nothing recorded
    assert a.replace(Ks=nominal.Ks).to_dict() == nominal.to_dict()
    b, structure = sysid.read_params(tmp_path / "b.json")
    assert (float(b.Ks), float(b.Jl), structure.plant) == (1.1, 0.003, "flexjoint")
    assert structure.recorded == {"plant"}
    with pytest.raises(sysid.ParamsError, match=r"leads back to .* \(a cycle\)"):
        sysid.read_params(tmp_path / "loop.json")
    with pytest.raises(sysid.ParamsError, match='"base" must name a parameter set'):
        sysid.read_params(tmp_path / "bad.json")


def test_rig_constants_give_the_inertia_gravity_arm_and_the_stiffness_of_the_measured_mode():
    base = sysid.load_params("thesis_vertical")
    params, steps = from_rig(base, hub_inertia=0.002, arm_mass=0.06, arm_length=0.45,
                             tip_mass=0.05, Rm=3.29, Kg=48.4, Km=0.0107, mode_hz=1.8,
                             vertical=True)
    jl = 0.06 * 0.45**2 / 3 + 0.05 * 0.45**2
    assert float(params.Jl) == pytest.approx(jl)
    assert float(params.m) == pytest.approx(0.11)
    assert float(params.h) == pytest.approx((0.06 * 0.225 + 0.05 * 0.45) / 0.11)
    assert float(params.Kt) == 0.0107 and float(params.g) == 9.81
    # the derived Ks puts the hub-held mode of the model at the measured frequency
    # a hub 10⁵ times heavier is held still: the link's pair (gravity included) is at 1.8 Hz
    held = sysid.modes(params.replace(Jh=1e3))
    assert float(np.nanmax(np.asarray(held.pair_hz))) == pytest.approx(1.8, rel=2e-3)
    assert {s.name for s in steps} == {"Jh", "Rm", "Kg", "Km", "Kt", "Jl", "m", "h", "g", "Ks"}
    with pytest.raises(sysid.ArgumentError, match="below the arm's pendulum frequency"):
        from_rig(base, arm_mass=0.06, arm_length=0.45, mode_hz=0.1, vertical=True)
    with pytest.raises(sysid.ArgumentError, match="arm_length is missing"):
        from_rig(base, arm_mass=0.06)


def test_params_command_writes_a_set_that_fit_reads(tmp_path, capsys):
    out = tmp_path / "rig.json"
    code = main(["params", "--hub-inertia", "0.002", "--arm-mass", "0.06", "--arm-length",
                 "0.45", "--tip-mass", "0.05", "--Km", "0.0107", "--Kt", "0.011", "--mode-hz",
                 "1.8", "--horizontal", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "(2π · 1.8 Hz)² Jl − m g h" in text
    written, structure = sysid.read_params(out)
    assert structure.plant == "flexjoint" and float(written.g) == 0.0 and float(written.Kt) == 0.011
    jl = 0.06 * 0.45**2 / 3 + 0.05 * 0.45**2
    assert float(written.Ks) == pytest.approx((2 * math.pi * 1.8) ** 2 * jl)
    assert main(["params", "--out", str(out)]) == 2  # exists: not replaced without --force
    assert "exists" in capsys.readouterr().err


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Two short logs of the nominal rig (one to fit, two to validate)."""
    folder = tmp_path_factory.mktemp("logs")
    params = sysid.load_params("quanser2010")
    paths = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        commanded = np.repeat(rng.choice([-1.5, 1.5], 60), 25)
        log = synthesize(params, commanded, dt=0.002, method="zoh", noise=1e-4, seed=seed)
        path = folder / f"run{seed}.csv"
        sysid.save_experiment(log, path)
        paths.append(str(path))
    return params, paths


def test_compare_scores_saved_parameters_per_log_from_an_estimated_state_and_from_rest(
        logs, tmp_path, capsys):
    _, paths = logs
    code = main(["compare", *paths[1:], "--params", "quanser2010", "--out",
                 str(tmp_path / "c")])
    out = capsys.readouterr().out
    assert code == 0 and out.count("FIT θ") == 3  # two logs and the mean
    document = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert document["initial_state"] == "estimated" and len(document["logs"]) == 2
    for log in document["logs"]:
        assert min(log["fit_percent"].values()) > 97  # the true parameters
        assert log["source"].endswith(".csv") and len(log["x0"]) == 4
    assert sorted(p.name for p in (tmp_path / "c").glob("*.png")) == ["compare-1.png",
                                                                       "compare-2.png"]
    code = main(["compare", paths[1], "--params", "quanser2010", "--set", "Ks=0.6",
                 "--from-rest", "--out", str(tmp_path / "r")])
    assert code == 0
    wrong = json.loads((tmp_path / "r" / "compare.json").read_text())
    assert wrong["initial_state"] == "rest" and wrong["fit_percent"]["alpha"] < 90


def test_fit_reports_each_validation_log_and_draws_it(logs, tmp_path, capsys):
    _, paths = logs
    code = main(["fit", paths[0], "--init", "quanser2010", "--set", "Ks=1.6,Jl=0.004",
                 "--validate", *paths[1:], "--out", str(tmp_path / "f")])
    out = capsys.readouterr().out
    assert code == 0
    assert out.count("  validation ") == 2
    result = json.loads((tmp_path / "f" / "result.json").read_text())
    per_log = result["validation_fit_percent_per_log"]
    assert len(per_log) == 2 and all(min(f.values()) > 97 for f in per_log)
    assert result["validation_fit_percent"]["theta"] == pytest.approx(
        np.mean([f["theta"] for f in per_log]))
    assert len(result["validation_logs"]) == 2


def test_a_long_figure_title_wraps_inside_the_figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from sysid.plots import _title

    fig = Figure(figsize=(6.0, 7.0))
    FigureCanvasAgg(fig)
    _title(fig, "fit from quanser2010 with " + ", ".join(f"K{i}={i}.0e-3" for i in range(30)))
    fig.canvas.draw()
    box = fig._suptitle.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and "\n" in fig._suptitle.get_text()


def test_a_tie_fits_one_unknown_for_two_parameters(logs, tmp_path, capsys):
    truth = sysid.load_params("quanser2010")
    truth = truth.replace(Kt=truth.Km)  # a rig whose torque constant equals its back-emf one
    rng = np.random.default_rng(7)
    log = synthesize(truth, np.repeat(rng.choice([-1.5, 1.5], 60), 25), dt=0.002,
                     method="zoh", noise=1e-4)
    start = truth.replace(Ks=0.7 * truth.Ks, Jl=1.4 * truth.Jl, Km=1.3 * truth.Km, Kt=0.01)
    result = sysid.fit(log, start, free=("Ks", "Jl", "Km"), ties={"Kt": "Km"})
    assert float(result.params.Kt) == float(result.params.Km)
    assert float(result.params.Km) == pytest.approx(float(truth.Km), rel=0.01)
    assert result.covariance.shape[0] >= 3 and set(result.ci95) >= {"Ks", "Jl", "Km"}
    assert "Kt" not in result.free
    for ties, fragment in (({"Kt": "Kg"}, "'Kg' is not free"),
                           ({"Km": "Ks"}, "'Km' is free or leads another tie"),
                           ({"Kt": "Ks2"}, "has no parameter 'Ks2'")):
        with pytest.raises(ValueError, match=fragment):
            sysid.fit(log, start, free=("Ks", "Jl", "Km"), ties=ties)
    _, paths = logs
    capsys.readouterr()
    assert main(["fit", paths[0], "--init", "quanser2010", "--free", "Ks,Jl,Km", "--tie",
                 "Kt=Km", "--out", str(tmp_path / "t")]) == 0
    assert "(tied to Km)" in capsys.readouterr().out
    written = json.loads((tmp_path / "t" / "result.json").read_text())
    assert written["ties"] == {"Kt": "Km"}
    assert written["params"]["Kt"]["value"] == written["params"]["Km"]["value"]
    assert main(["fit", paths[0], "--init", "quanser2010", "--tie", "Kt", "--out",
                 str(tmp_path / "u")]) == 2
