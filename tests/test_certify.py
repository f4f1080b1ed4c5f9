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
        assert done.returncode == 0, done.stderr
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
        assert run.returncode == 0, err
    answers["2 processes, 2 devices each"] = json.loads(out.read_text())
    assert answers["1 process, 2 devices"]["devices"] == 2
    assert answers["2 processes, 2 devices each"]["processes"] == 2
    assert answers["2 processes, 2 devices each"]["devices"] == 4
    reference = answers["1 process, 1 device"]
    for label, answer in answers.items():
        assert answer["worst_plants"] == reference["worst_plants"], label  # every plant
        assert answer["metrics"] == reference["metrics"], label
        assert answer["fraction_meeting"] == reference["fraction_meeting"], label
