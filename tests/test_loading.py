"""Lab logs as recorded: delimiters, comment lines, columns by position, time units, scales,
crop and resampling; the checks that catch a wrong time unit or a reversed
deflection before any fit; and the record of what the loader did."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

import sysid
from sysid.cli import main
from sysid.data import DataError, load_experiment, resample
from sysid.fit_checks import deflection_sign
from sysid.simulate import synthesize

ASEN = Path(__file__).parents[2] / "shared" / "data" / "real" / "cu_asen2003_flexarm"
ASEN_FLAGS = ["--columns", "t=1,u=7,theta=2,alpha=3", "--time-unit", "ms"]


def lab_table(n=400, *, dt_ms=1.0, flip=False):
    """A text log in the manner of the ASEN lab's: time as a millisecond counter, then hub
    angle, tip deflection [m] on a 0.45 m arm, and the voltage in column 5."""
    k = np.arange(n)
    t = 718578.0 + dt_ms * k
    theta = 0.3 * np.sin(2 * np.pi * 0.7 * k * dt_ms / 1000)
    tip = (-1 if flip else 1) * 0.45 * 0.05 * np.cos(2 * np.pi * 1.9 * k * dt_ms / 1000)
    u = 2.0 * np.sign(np.sin(2 * np.pi * 0.5 * k * dt_ms / 1000))
    return np.column_stack([t, theta, tip, np.zeros(n), u])


def write_text(path, table, *, separator="\t", header="%Time (s)\tHub\tTip (m)\tRate\tVolts",
               comments=("% logged 4/18/2017",)):
    lines = list(comments) + ([header] if header else [])
    lines += [separator.join(f"{v:.6f}" for v in row) for row in table]
    path.write_text("\r\n".join(lines) + "\r\n")
    return path


@pytest.mark.parametrize("separator", ["\t", "   ", ",", ";"], ids=["tab", "spaces", "comma",
                                                                    "semicolon"])
def test_a_delimited_log_with_comments_reads_by_position_in_any_dialect(tmp_path, separator):
    table = lab_table()
    path = write_text(tmp_path / "run.txt", table, separator=separator,
                      header="% " + separator.join(["t_ms", "hub", "tip", "rate", "V"]))
    record = load_experiment(path, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms")
    np.testing.assert_allclose(record.u, table[:, 4], atol=1e-6)
    np.testing.assert_allclose(record.theta, table[:, 1], atol=1e-6)
    np.testing.assert_allclose(record.t, table[:, 0] / 1000, atol=1e-9)
    assert record.dt == pytest.approx(1e-3, rel=1e-9)
    expected = {",": "comma", ";": "semicolon", "\t": "tab"}.get(separator, "whitespace")
    assert record.metadata["delimiter"] == expected
    # the commented header names the columns: by name, too
    assert record.metadata["columns"] == {"t": "t_ms", "u": "V", "theta": "hub", "alpha": "tip"}
    by_name = load_experiment(path, columns="t=t_ms,u=V,theta=hub,alpha=tip", time_unit="ms")
    np.testing.assert_array_equal(by_name.alpha, record.alpha)


def test_the_delimiter_can_be_forced_and_a_header_row_still_reads_by_name(tmp_path):
    table = lab_table(50)
    path = tmp_path / "log.dat"
    path.write_text("# rig 3\nt;u;theta;alpha\n" + "\n".join(
        f"{r[0] / 1000:.6f};{r[4]};{r[1]:.6f};{r[2]:.6f}" for r in table) + "\n")
    record = load_experiment(path, delimiter="semicolon")
    np.testing.assert_allclose(record.alpha, table[:, 2], atol=1e-6)
    with pytest.raises(DataError, match="column 't' is missing in the header row"):
        load_experiment(path, delimiter="comma")


def test_a_millisecond_clock_read_as_seconds_is_refused_naming_the_unit(tmp_path):
    path = write_text(tmp_path / "run.txt", lab_table())
    with pytest.raises(DataError) as caught:
        load_experiment(path, columns="t=1,u=5,theta=2,alpha=3")
    message = str(caught.value)
    assert "column 'Time (s)' (t): a sample interval of 1 s" in message
    assert "time_unit='ms' (--time-unit ms), giving 0.001 s" in message
    fast = write_text(tmp_path / "fast.txt", lab_table(dt_ms=0.001))  # 1 µs in ms units
    with pytest.raises(DataError, match="outside 1e-05"):
        load_experiment(fast, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms")


def test_without_a_header_columns_must_be_positions(tmp_path):
    path = write_text(tmp_path / "bare.txt", lab_table(), header=None, comments=())
    with pytest.raises(DataError, match=r"no header row names the columns .* e\.g\. --columns"):
        load_experiment(path, time_unit="ms")
    with pytest.raises(DataError, match=r"column 9 \(alpha\) does not exist: the rows have 5"):
        load_experiment(path, columns="t=1,u=5,theta=2,alpha=9", time_unit="ms")
    with pytest.raises(DataError, match="'theta' and 'alpha' are both mapped to the file's column"):
        load_experiment(path, columns="t=1,u=5,theta=2,alpha=2", time_unit="ms")


def test_scales_multiply_before_the_angle_unit_and_a_negative_one_flips(tmp_path):
    table = lab_table()
    path = write_text(tmp_path / "run.txt", table)
    record = load_experiment(path, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms",
                             scale={"alpha": -1 / 0.45, "u": 2.0})
    np.testing.assert_allclose(record.alpha, -table[:, 2] / 0.45, atol=1e-5)
    np.testing.assert_allclose(record.u, 2 * table[:, 4], atol=1e-6)
    degrees = load_experiment(path, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms",
                              scale={"theta": 10.0}, units="deg")
    np.testing.assert_allclose(degrees.theta, np.deg2rad(10 * table[:, 1]), atol=1e-7)
    assert record.metadata["scale"] == {"alpha": -1 / 0.45, "u": 2.0}
    for bad, fragment in (({"t": 1e-3}, "the time column's unit is time_unit"),
                          ({"alpha": 0}, "finite, nonzero"), ({"beta": 1}, "scale names")):
        with pytest.raises(DataError, match=fragment):
            load_experiment(path, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms",
                            scale=bad)


def test_crop_and_resample_are_applied_in_seconds_after_the_time_unit(tmp_path):
    dt = 1e-3
    t = dt * np.arange(4000)
    slow = np.sin(2 * np.pi * 3.0 * t)
    fast = 0.5 * np.sin(2 * np.pi * 400.0 * t)  # above the 2 ms record's 250 Hz Nyquist
    table = np.column_stack([1000 * t, slow + fast, np.zeros_like(t), np.zeros_like(t),
                             np.cos(2 * np.pi * 3.0 * t)])
    path = write_text(tmp_path / "run.txt", table)
    record = load_experiment(path, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms",
                             start=0.5, stop=3.5, resample=0.002)
    assert record.n == 1500 and record.dt == pytest.approx(0.002)
    assert record.t[0] == 0.0
    kept = t[500:3500:2]
    # the angles are subsampled, unfiltered: the model predicts their values at the sample
    # times, the 400 Hz tone included (aliased), and a filter's local average would bias it
    np.testing.assert_allclose(record.theta, np.sin(2 * np.pi * 3.0 * kept)
                               + 0.5 * np.sin(2 * np.pi * 400.0 * kept), atol=1e-6)
    # the held voltage is the mean over each new interval: its timing is kept exactly
    held = np.cos(2 * np.pi * 3.0 * t[500:3500])
    np.testing.assert_allclose(record.u, 0.5 * (held[0::2] + held[1::2]), atol=1e-6)  # 6 digits
    provenance = record.provenance()
    assert provenance["crop"] == [0.5, 3.5] and provenance["time_unit"] == "ms"
    assert provenance["resample"]["factor"] == 2 and provenance["dt"] == pytest.approx(0.002)
    with pytest.raises(DataError, match="whole multiple of the sample interval"):
        resample(record, 0.003)
    assert resample(record, record.dt) is record


def _flexjoint_log(flip=False):
    params = sysid.load_params("quanser2010")
    rng = np.random.default_rng(3)
    commanded = np.repeat(rng.choice([-2.0, 2.0], 150), 20)
    log = synthesize(params, commanded, dt=0.002, method="zoh", noise=1e-4)
    if flip:
        log = sysid.Experiment(t=log.t, u=log.u, theta=log.theta, alpha=-log.alpha, dt=log.dt)
    return params, log


def test_a_reversed_deflection_is_told_from_the_hub_motion_alone():
    params, log = _flexjoint_log()
    right = deflection_sign(log, params)
    assert right.correlation > 0.8 and not right.reversed
    # the start need not be right: its frequency is only the middle of the search
    wrong = deflection_sign(_flexjoint_log(flip=True)[1], params.replace(Ks=0.6 * params.Ks))
    assert wrong.correlation < -0.8 and wrong.reversed


@pytest.mark.skipif(not ASEN.is_dir(), reason="the real logs are not here")
def test_the_two_asen_stations_load_with_flags_alone_and_their_signs_differ():
    params = sysid.load_params("quanser2010").replace(Jh=0.002, Kg=48.4, Rm=3.29, Km=0.0107,
                                                      Kt=0.0107, Jl=0.0142, Ks=1.82)
    signs = {}
    for path in sorted(ASEN.glob("*.txt")):
        record = load_experiment(path, columns="t=1,u=7,theta=2,alpha=3", time_unit="ms",
                                 scale={"alpha": 1 / 0.45})
        assert record.n == 10000 and record.dt == pytest.approx(1e-3, rel=1e-6)
        assert record.metadata["columns"]["alpha"] == "Tip Deflection(m)"
        signs[path.stem] = deflection_sign(record, params)
    assert signs["4PM_Group37_FlexArm_Unit6"].reversed
    assert not signs["Unit7_Flex_trial1"].reversed


@pytest.mark.skipif(not ASEN.is_dir(), reason="the real logs are not here")
def test_cli_refuses_the_millisecond_clock_in_one_line(tmp_path, capsys):
    log = ASEN / "Unit7_Flex_trial1.txt"
    code = main(["fit", str(log), "--columns", "t=1,u=7,theta=2,alpha=3", "--init",
                 "quanser2010", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "--time-unit ms" in err
    assert not (tmp_path / "out").exists()


def test_cli_fit_reads_a_lab_text_log_warns_of_a_reversed_alpha_and_records_the_loading(
        tmp_path, capsys):
    params, log = _flexjoint_log(flip=True)
    table = np.column_stack([1000 * log.t, log.theta, 0.45 * log.alpha, np.zeros(log.n), log.u])
    path = write_text(tmp_path / "station.txt", table)
    common = ["fit", str(path), "--columns", "t=1,u=5,theta=2,alpha=3", "--time-unit", "ms",
              "--init", "quanser2010", "--set", "Ks=1.6,Jl=0.004", "--stop", "5"]
    sysid.cli._common.warn_reversed_deflections(
        [load_experiment(path, columns="t=1,u=5,theta=2,alpha=3", time_unit="ms",
                         scale={"alpha": 1 / 0.45})], [str(path)], params)
    assert "pass --scale alpha=-2.22222" in capsys.readouterr().out
    code = main([*common, "--scale", "alpha=-2.22222222", "--out", str(tmp_path / "fit")])
    out = capsys.readouterr().out
    assert code == 0 and "looks reversed" not in out
    result = json.loads((tmp_path / "fit" / "result.json").read_text())
    (logged,) = result["logs"]
    assert logged["delimiter"] == "tab" and logged["time_unit"] == "ms"
    assert logged["columns"] == {"t": "Time (s)", "u": "Volts", "theta": "Hub",
                                 "alpha": "Tip (m)"}
    assert logged["scale"] == {"alpha": -2.22222222} and logged["crop"] == [0.0, 5.0]
    assert result["fit_percent"]["alpha"] > 95
    for name in ("Ks", "Jl"):
        assert result["params"][name]["value"] == pytest.approx(float(getattr(params, name)),
                                                                rel=0.02)
    assert math.isfinite(result["loss"])
