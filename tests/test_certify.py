"""sysid.certify and ``sysid certify``: a design over N drawn plants, on one device, several
devices and several processes (JAX's multi-controller runtime over localhost)."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

import sysid
from sysid import certify, control, shaping

NOMINAL = sysid.load_params("quanser2010")
RANGES = {"Ks": (0.8 * NOMINAL.Ks, 1.2 * NOMINAL.Ks), "Jl": (0.8 * NOMINAL.Jl, 1.2 * NOMINAL.Jl)}


@pytest.fixture(scope="module")
def lqr_design():
    gains = tuple(float(v) for v in np.asarray(control.lqr(NOMINAL)))
    return certify.LoopDesign(gains=gains, step_deg=20.0, dt=0.002, vmax=10.0, horizon=0.8)


def test_draws_are_seeded_log_uniform_within_the_ranges():
    draws = certify.draw_plants(NOMINAL, 20000, seed=3, ranges=RANGES)
    ks = np.asarray(draws.Ks)
    assert ks.shape == (20000,) and ks.min() >= RANGES["Ks"][0] and ks.max() <= RANGES["Ks"][1]
    # log-uniform: the log is uniform, so its mean is the middle of the log range
    assert np.mean(np.log(ks)) == pytest.approx(np.mean(np.log(RANGES["Ks"])), abs=2e-3)
    again = certify.draw_plants(NOMINAL, 20000, seed=3, ranges=RANGES)
    assert np.array_equal(np.asarray(again.Jl), np.asarray(draws.Jl))
    assert float(draws.Kt) == NOMINAL.Kt  # the others stay scalar
    with pytest.raises(sysid.ArgumentError, match="physical range"):
        certify.draw_plants(NOMINAL, 10, ranges={"eta_g": (0.5, 1.5)})


def test_each_plant_gets_the_loop_it_would_get_alone(lqr_design):
    draws = certify.draw_plants(NOMINAL, 600, seed=1, ranges=RANGES)  # two blocks, one padded
    result = certify.certify(lqr_design, draws, limits={"tip_settling_s": 0.5})
    reference = control.step_reference(np.radians(20.0), 0.8, 0.002)
    for i in (0, 300, 511, 512, 599):
        one = NOMINAL.replace(Ks=float(draws.Ks[i]), Jl=float(draws.Jl[i]))
        alone = control.loop_metrics(control.closed_loop(one, lqr_design.gains, reference,
                                                         dt=0.002, vmax=10.0))
        assert result.metrics["tip_settling_s"][i] == pytest.approx(
            float(alone.tip_settling_s), abs=1e-12)
        assert result.metrics["max_alpha_deg"][i] == pytest.approx(float(alone.max_alpha_deg),
                                                                   rel=1e-12)
    assert np.array_equal(result.meets, result.metrics["tip_settling_s"] <= 0.5)
    assert 0 < result.fraction_meeting() < 1
    worst = result.worst(3)
    assert worst[0]["metrics"]["tip_settling_s"] == pytest.approx(
        float(np.max(result.metrics["tip_settling_s"])))
    document = json.loads(json.dumps(result.to_dict(worst=3)))
    assert document["plants"] == 600 and document["metrics"]["tip_settling_s"]["limit"] == 0.5


def test_a_shaper_is_judged_at_each_plants_arm_mode():
    wn, zeta = shaping.arm_mode(NOMINAL)
    zv = shaping.zv(float(wn), float(zeta))
    draws = certify.draw_plants(NOMINAL, 700, seed=2, ranges={"Ks": RANGES["Ks"]})
    result = certify.certify(zv, draws, limits={"residual_vibration_pct": 10.0})
    w, z = shaping.arm_mode(draws)
    direct = 100 * np.asarray(shaping.residual_vibration(zv, w, z))
    np.testing.assert_allclose(result.metrics["residual_vibration_pct"], direct, rtol=1e-12)
    # ZV cancels the nominal mode exactly; draws near the nominal Ks vibrate least
    nominal = certify.certify(zv, NOMINAL.replace(Ks=np.array([NOMINAL.Ks])))
    assert nominal.metrics["residual_vibration_pct"][0] < 1e-9
    near = np.abs(np.log(np.asarray(draws.Ks) / NOMINAL.Ks)) < 0.02
    assert result.metrics["residual_vibration_pct"][near].max() < 3.0


def test_a_two_degree_of_freedom_design_is_replayed_on_each_plant(lqr_design):
    """A design as ``sysid tune --feedforward`` writes it (u_ff, x_ref; each holding its last
    entry past its end) gives, on each drawn plant, the loop written out sample by sample on
    that plant's exact ZOH."""
    bound = control.time_bound(NOMINAL)
    u_ff, x_ref = control.feedforward_pair(NOMINAL, bound.u, 300, dt=0.002, hold=bound.u_hold)
    k = 0.5 * np.asarray(lqr_design.gains)
    document = {"K": list(k), "u_ff": np.asarray(u_ff).tolist(),
                "x_ref": np.asarray(x_ref).tolist(), "dt": 0.002, "vmax": 10.0,
                "step_deg": 20.0, "horizon": 0.8}
    design = certify.LoopDesign.from_dict(document)
    draws = certify.draw_plants(NOMINAL, 6, seed=4, ranges=RANGES)
    result = certify.certify(design, draws)
    # no limits: ranked by settling (a plant that never settles, inf, is JSON null)
    slowest = float(np.max(result.metrics["tip_settling_s"]))
    ranked = result.worst(1)[0]["metrics"]["tip_settling_s"]
    assert ranked is None if slowest == np.inf else ranked == pytest.approx(slowest)
    step = np.radians(20.0)
    for i in range(6):
        one = NOMINAL.replace(Ks=float(draws.Ks[i]), Jl=float(draws.Jl[i]))
        ad, bd = (np.asarray(m) for m in sysid.discretize(one, 0.002))
        x, tip, alpha = np.zeros(4), [], []
        for j in range(400):  # samples 0 … 399, then the last below
            tip.append(x[0] + x[1])
            alpha.append(x[1])
            m = min(j, 299)
            u = float(np.clip(np.asarray(u_ff)[m] + k @ (np.asarray(x_ref)[m] - x), -10, 10))
            x = ad @ x + bd * u
        assert result.metrics["max_alpha_deg"][i] == pytest.approx(
            np.degrees(np.max(np.abs(alpha))), rel=1e-9)
        tip.append(x[0] + x[1])  # the record's last sample, t = 0.8 s
        tip = np.array(tip)
        # the metrics refine the peak by a parabola and interpolate the band crossing
        overshoot = 100 * (tip.max() - step) / step
        assert overshoot <= result.metrics["tip_overshoot_pct"][i] <= overshoot + 0.01
        # the bound's input is one optimum of a degenerate LP (which one depends on
        # roundoff); with some, the reference held past its end still vibrates within the
        # band and the loop is still moving at the record's end on some drawn plants: inf
        last_out = np.flatnonzero(np.abs(tip - step) > 0.02 * step)[-1]
        if result.metrics["tip_settling_s"][i] == np.inf:
            replayed = sysid.analysis.step_metrics(0.002 * np.arange(tip.size), tip,
                                                   final=step, initial=0.0)
            assert not replayed.settles
        else:
            assert (last_out * 0.002 <= result.metrics["tip_settling_s"][i]
                    <= (last_out + 1) * 0.002)
    alone = {k: v for k, v in document.items() if k != "x_ref"}
    for broken, message in ((alone, "both"),
                            (dict(document, u_ff=[0.0, 1.0], x_ref=[[0.0] * 4]), "one row"),
                            (dict(document, u_ff=["a"], x_ref=[[0.0] * 4]), "numbers")):
        with pytest.raises(sysid.ArgumentError, match=message):
            certify.LoopDesign.from_dict(broken)
    wrong_states = dict(document, x_ref=[[0.0] * 3] * 300)
    with pytest.raises(sysid.ArgumentError, match="states"):
        certify.certify(certify.LoopDesign.from_dict(wrong_states), draws)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _environment(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    env.update(JAX_PLATFORMS="cpu", SYSID_NO_CACHE="1",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    return env


def test_two_processes_of_two_devices_give_the_one_process_answer(tmp_path, lqr_design):
    design = tmp_path / "design.json"
    design.write_text(json.dumps({"K": list(lqr_design.gains), "dt": 0.002, "vmax": 10.0,
                                  "shaper": None, "step_deg": 20.0}))
    n = 1100  # three blocks of 512: dealt unevenly over processes and devices
    base = [sys.executable, "-m", "sysid.cli", "certify", "--tune", str(design), "--params",
            "quanser2010", "--vary", "Ks=0.8:1.2,Jl=0.8:1.2", "--n", str(n), "--horizon",
            "0.8", "--max-settling", "0.5", "--worst", str(n)]
    answers = {}
    for label, devices in (("1 process, 1 device", 1), ("1 process, 2 devices", 2)):
        out = tmp_path / f"{devices}.json"
        done = subprocess.run(base + ["--json", str(out)], env=_environment(devices),
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 3, done.stderr  # some plants miss the 0.5 s settling
        answers[label] = json.loads(out.read_text())
    port = _free_port()
    out = tmp_path / "two.json"
    runs = [subprocess.Popen(base + ["--coordinator", f"127.0.0.1:{port}", "--num-processes",
                                     "2", "--process-id", str(i)]
                             + (["--json", str(out)] if i == 0 else []),
                             env=_environment(2), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for i in range(2)]
    for run in runs:
        _, err = run.communicate(timeout=600)
        assert run.returncode == (3 if run is runs[0] else 0), err  # process 0 reports
    answers["2 processes, 2 devices each"] = json.loads(out.read_text())
    assert answers["1 process, 2 devices"]["devices"] == 2
    assert answers["2 processes, 2 devices each"]["processes"] == 2
    assert answers["2 processes, 2 devices each"]["devices"] == 4
    reference = answers["1 process, 1 device"]
    assert reference["verdict"] == "missed" and reference["fraction_meeting"] < 1
    for label, answer in answers.items():
        assert answer["worst_plants"] == reference["worst_plants"], label  # every plant
        assert answer["metrics"] == reference["metrics"], label
        assert answer["fraction_meeting"] == reference["fraction_meeting"], label
