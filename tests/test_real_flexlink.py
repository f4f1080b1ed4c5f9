"""The real SRV02 flexible-link log (read from ../shared, skipped when it is not there):
structure selection from the CLI exactly as the README documents it, both splits."""

import importlib.util
import json
from pathlib import Path

import pytest

from sysid.cli import main

SCRIPT = Path(__file__).parents[1] / "experiments" / "real_flexlink.py"
spec = importlib.util.spec_from_file_location("real_flexlink", SCRIPT)
real_flexlink = importlib.util.module_from_spec(spec)
spec.loader.exec_module(real_flexlink)
RIG = real_flexlink.DEFAULT_DATA
needs_log = pytest.mark.skipif(not RIG.is_dir(), reason="no ../shared/data/real")

# the README's command (its rig constants as --set; the second mode's guess as in
# experiments/real_flexlink.py)
START = ("Jh=2.084e-3,Jl=3.804e-3,Ks=1.3,Beq=0.015,m=0.065,h=0.2095,Tc=0.01,"
         "Jl2=3.804e-4,Ks2=5.42,Bl2=2.72e-3,c2=1")
CANDIDATES = ("flexjoint free=Ks,Jl,Km,Kt,Tc; "
              "flexlink:2 free=Ks,Jl,Km,Kt,Tc,u0,gs,Ks2,Jl2,c2 delay=1")


@pytest.fixture(scope="module", params=[("@0:2.5", "@2.5:"), ("@2.5:", "@0:2.5")],
                ids=["first-half", "second-half"])
def selection(request, tmp_path_factory):
    fitted, held = request.param
    out = tmp_path_factory.mktemp("select") / "out"
    status = main(["select", f"{RIG}{fitted}", "--validate", f"{RIG}{held}", "--init",
                   "quanser2010", "--set", START, "--candidates", CANDIDATES,
                   "--no-cross-check", "--out", str(out)])
    assert status == 0
    return json.loads((out / "select.json").read_text())


@needs_log
def test_the_two_mode_link_is_chosen_and_holds_90_percent_on_held_out_data(selection):
    best, baseline = selection["ranked"]
    assert best["plant"] == "flexlink:2" and baseline["plant"] == "flexjoint"
    held = best["held_out_fit_percent"]
    assert held["theta"] >= 90 and held["alpha"] >= 90  # the target, both splits
    assert held["alpha"] > baseline["held_out_fit_percent"]["alpha"] + 3
    rest = best["held_out_fit_percent_from_rest"]
    assert rest["theta"] > 80 and rest["alpha"] > 80
    assert best["unphysical"] == [] and best["converged"]
    values = {k: v["value"] for k, v in best["params"].items()}
    assert 1.0 < values["Ks"] < 3.0 and values["Tc"] > 0.005 and 1.0 < values["gs"] < 1.5
    f2 = (values["Ks2"] / values["Jl2"]) ** 0.5 / (2 * 3.141592653589793)
    assert 15 < f2 < 25  # the second bending mode near 20 Hz (MODEL.md §9)


def test_missing_folder_is_skipped_cleanly(tmp_path, capsys):
    assert real_flexlink.main(["--data", str(tmp_path / "absent")]) == 0
    assert "skipped" in capsys.readouterr().out


@needs_log
def test_integral_action_tuned_on_the_fitted_rig_settles_within_a_quarter_degree():
    """Issue 17's real-rig target: the one-mode model fitted on the log's first half (the
    nonlinear model with hub Coulomb friction), tuned with the friction, the 50 Hz dirty
    derivative and integral action in the loop: within ±0.25° of 20° by 0.5 s, and no
    limit cycle over 3 s."""
    import math

    import numpy as np

    import sysid
    from sysid import control

    first, _ = real_flexlink.halves(sysid.load_quanser_flexlink(RIG))
    rig = sysid.fit(first, real_flexlink.starting_parameters(), free=("Ks", "Jl", "Km", "Kt",
                                                                      "Tc"), method="ode").params
    assert float(rig.Tc) > 0.01  # the friction the integral has to push through
    step = math.radians(20.0)
    design = control.tune(rig, method="ode", velocity="filtered", settle_band=0.25 / 20,
                          integral=True)
    assert design.feasible and design.gains.size == 5
    loop = control.closed_loop(rig, design.gains, control.step_reference(step, 3.0, 0.002),
                               method="ode", velocity="filtered")
    tip = np.degrees(np.asarray(loop.tip))
    t = np.asarray(loop.t)
    outside = np.flatnonzero(np.abs(tip - 20.0) > 0.25)
    assert t[outside[-1] + 1] <= 0.5
    last = t >= 2.0  # the final second: at rest, not hunting around the target
    assert np.ptp(tip[last]) < 0.05 and np.ptp(np.asarray(loop.u)[last]) < 0.1
    assert (tip.max() - 20.0) / 20.0 <= 0.02
