"""Experiment files (csv, npz, mat), their validation messages, `sysid synth`, shipped logs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io

import sysid
from sysid import signals
from sysid.cli import main
from sysid.data import (
    DataError,
    Experiment,
    load_experiment,
    load_quanser_flexlink,
    parse_columns,
    save_experiment,
    sidecar_path,
)
from sysid.simulate import synthesize

DATA = Path(__file__).parents[1] / "data"
REAL = Path(__file__).parents[2] / "shared" / "data" / "real"
N, DT = 500, 0.002
COUNT = 2 * math.pi / 4096


def make_experiment(n=50, dt=0.01, *, sidecar=None):
    t = dt * np.arange(n)
    metadata = {} if sidecar is None else {"sidecar": sidecar}
    return Experiment(t=t, u=np.sin(t) / 3, theta=0.1 * t**2, alpha=np.cos(7 * t) / 7, dt=dt,
                      metadata=metadata)


def assert_same_signals(a, b):
    for name in ("t", "u", "theta", "alpha"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# --- the record ------------------------------------------------------------------------------


def test_experiment_is_immutable_and_read_only():
    e = make_experiment()
    with pytest.raises(AttributeError):
        e.dt = 1.0
    with pytest.raises(ValueError):
        e.theta[0] = 1.0
    assert e.n == 50
    np.testing.assert_array_equal(e.tip, e.theta + e.alpha)
    with pytest.raises(ValueError, match="one length"):
        Experiment(t=np.arange(3.0), u=np.zeros(2), theta=np.zeros(3), alpha=np.zeros(3), dt=1)


# --- round trips -----------------------------------------------------------------------------


def test_csv_round_trip_is_exact_with_sidecar(tmp_path):
    e = make_experiment(sidecar={"params": {"Ks": 1.25}, "note": "x"})
    path = tmp_path / "log.csv"
    save_experiment(e, path)
    assert path.read_text().splitlines()[0] == "t,u,theta,alpha"
    assert sidecar_path(path) == tmp_path / "log.csv.json"
    back = load_experiment(path)
    assert_same_signals(back, e)
    assert back.dt == pytest.approx(0.01, rel=1e-12)
    assert back.metadata["sidecar"] == {"params": {"Ks": 1.25}, "note": "x"}
    assert back.metadata["source"] == str(path)
    assert back.metadata["units"] == {"t": "s", "u": "V", "theta": "rad", "alpha": "rad"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "log.csv.json"]


def test_save_refuses_to_overwrite(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("keep\n")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_experiment(make_experiment(), path)
    assert path.read_text() == "keep\n"
    (tmp_path / "b.csv.json").write_text("keep")
    with pytest.raises(FileExistsError, match="b.csv.json"):
        save_experiment(make_experiment(sidecar={}), tmp_path / "b.csv")
    assert not (tmp_path / "b.csv").exists()
    save_experiment(make_experiment(), path, overwrite=True)
    assert_same_signals(load_experiment(path), make_experiment())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.csv.json", "log.csv"]


def test_npz_round_trip_and_mapping(tmp_path):
    e = make_experiment()
    np.savez(tmp_path / "a.npz", t=e.t, u=e.u, theta=e.theta, alpha=e.alpha)
    assert_same_signals(load_experiment(tmp_path / "a.npz"), e)
    np.savez(tmp_path / "b.npz", time=e.t, Vm=e.u[:, None], hub=e.theta, defl=e.alpha)
    back = load_experiment(tmp_path / "b.npz", columns={"t": "time", "u": "Vm", "theta": "hub",
                                                        "alpha": "defl"})
    assert_same_signals(back, e)
    assert back.metadata["format"] == "npz"


def test_mat_round_trip_column_vectors_and_degrees(tmp_path):
    e = make_experiment()
    scipy.io.savemat(tmp_path / "a.mat", {"time": e.t[:, None], "Vm": e.u[:, None],
                                          "hub": np.degrees(e.theta)[:, None],
                                          "defl": np.degrees(e.alpha)})
    back = load_experiment(tmp_path / "a.mat", columns="t=time,u=Vm,theta=hub,alpha=defl",
                           units="deg")
    np.testing.assert_array_equal(back.t, e.t)
    np.testing.assert_array_equal(back.u, e.u)
    np.testing.assert_allclose(back.theta, e.theta, rtol=1e-15, atol=1e-17)
    np.testing.assert_allclose(back.alpha, e.alpha, rtol=1e-15, atol=1e-17)
    assert back.metadata["file_units"] == "deg"


def test_csv_column_mapping_and_degrees(tmp_path):
    path = tmp_path / "rig.csv"
    rows = [f"{k * 0.002!r}, {0.5:g}, 9.0, {k - 3}, extra" for k in range(20)]
    path.write_text("time, Vm, defl, hub, note\n" + "\n".join(rows) + "\n\n")
    e = load_experiment(path, columns="t=time,u=Vm,theta=hub,alpha=defl", units="deg")
    np.testing.assert_allclose(e.theta, np.radians(np.arange(20) - 3.0), rtol=1e-15)
    np.testing.assert_allclose(e.alpha, np.full(20, math.radians(9.0)), rtol=1e-15)
    assert e.n == 20 and e.dt == pytest.approx(0.002)
    assert e.metadata["columns"] == {"t": "time", "u": "Vm", "theta": "hub", "alpha": "defl"}


def test_parse_columns():
    assert parse_columns("t=time, u = Vm") == {"t": "time", "u": "Vm"}
    with pytest.raises(DataError, match="unknown signal 'x'"):
        parse_columns("x=time")
    with pytest.raises(DataError, match="expected NAME=COLUMN"):
        parse_columns("t")
    with pytest.raises(DataError, match="mapped twice"):
        parse_columns("t=a,t=b")


def test_printed_decimal_times_are_accepted_and_tolerance_widens(tmp_path):
    path = tmp_path / "printed.csv"
    rows = [f"{0.002 * k:.6f},0,0,0" for k in range(100)]
    path.write_text("t,u,theta,alpha\n" + "\n".join(rows) + "\n")
    assert load_experiment(path).dt == pytest.approx(0.002, rel=1e-9)
    rows[50] = f"{0.002 * 50 + 1e-6:.7f},0,0,0"
    path.write_text("t,u,theta,alpha\n" + "\n".join(rows) + "\n")
    with pytest.raises(DataError, match="relative deviation 0.0005 > tolerance 1e-06"):
        load_experiment(path)
    assert load_experiment(path, time_tolerance=1e-3).n == 100


# --- validation: one message naming the file, the column and the row --------------------------

HEADER = "t,u,theta,alpha\n"
GOOD_ROWS = [f"{0.01 * k!r},1,0,0" for k in range(12)]


def csv_with(row_index=None, row=None, *, header=HEADER, rows=None):
    rows = list(GOOD_ROWS if rows is None else rows)
    if row_index is not None:
        rows[row_index] = row
    return header + "\n".join(rows) + "\n"


CSV_ERRORS = {
    "empty": ("", "the file is empty"),
    "missing column": (csv_with(header="t,u,theta,beta\n"),
                       "column 'alpha' is missing in the header row (columns: 't', 'u', "
                       "'theta', 'beta')"),
    "duplicate column": (csv_with(header="t,u,theta,alpha,u\n"), "column 'u' appears more "
                         "than once"),
    "non-numeric": (csv_with(4, "0.04,1,abc,0"),
                    "row 5 (line 6), column 'theta': 'abc' is not a number"),
    "nan": (csv_with(2, "0.02,nan,0,0"), "row 3 (line 4), column 'u': 'nan' is not finite"),
    "inf": (csv_with(6, "0.06,1,0,-inf"), "row 7 (line 8), column 'alpha': '-inf' is not"),
    "short row": (csv_with(1, "0.01,1"), "row 2 (line 3), column 'theta': no value"),
    "non-increasing time": (csv_with(5, "0.04,1,0,0"),
                            "row 6, column 't': time 0.04 s is not after the previous row's "
                            "0.04 s"),
    "non-uniform time": (csv_with(rows=[f"{0.01 * k + (0.002 if k >= 8 else 0)!r},1,0,0"
                                        for k in range(12)]),
                         "column 't': time is not uniformly sampled: the step from row 8 to "
                         "row 9 is"),
    "too few": (csv_with(rows=GOOD_ROWS[:9]), "has 9 samples; at least 10 are needed"),
    "header only": (HEADER, "has 0 samples"),
}


@pytest.mark.parametrize("case", CSV_ERRORS)
def test_csv_errors(case, tmp_path):
    text, fragment = CSV_ERRORS[case]
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(DataError) as caught:
        load_experiment(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ")
    assert fragment in message
    assert "\n" not in message


def test_non_uniform_message_says_by_how_much(tmp_path):
    path = tmp_path / "jitter.csv"
    path.write_text(CSV_ERRORS["non-uniform time"][0])
    with pytest.raises(DataError, match=r"median step of 0\.01 s \(relative deviation 0\.2 > "
                                        r"tolerance 1e-06"):
        load_experiment(path)


def test_mapped_column_is_named_both_ways(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text(csv_with(3, "0.03,1,x,0", header="time,Vm,hub,defl\n"))
    with pytest.raises(DataError, match=r"row 4 \(line 5\), column 'hub' \(theta\): 'x'"):
        load_experiment(path, columns="t=time,u=Vm,theta=hub,alpha=defl")


def test_array_file_errors(tmp_path):
    t = 0.01 * np.arange(12)
    np.savez(tmp_path / "short.npz", t=t, u=t, theta=t[:11], alpha=t)
    with pytest.raises(DataError, match=r"short.npz: array 'theta' \(theta\) has 11 samples but "
                                        r"array 't' \(t\) has 12"):
        load_experiment(tmp_path / "short.npz")
    np.savez(tmp_path / "missing.npz", t=t, u=t, theta=t)
    with pytest.raises(DataError, match=r"missing.npz: array 'alpha' is missing \(arrays: 't', "
                                        r"'theta', 'u'\)"):
        load_experiment(tmp_path / "missing.npz")
    bad = t.copy()
    bad[4] = np.nan
    scipy.io.savemat(tmp_path / "nan.mat", {"t": t, "u": t, "theta": t, "alpha": bad})
    with pytest.raises(DataError, match=r"nan.mat: row 5, variable 'alpha': value nan is not"):
        load_experiment(tmp_path / "nan.mat")
    scipy.io.savemat(tmp_path / "wide.mat", {"t": t, "u": np.ones((12, 2)), "theta": t,
                                             "alpha": t})
    with pytest.raises(DataError, match=r"variable 'u' has shape \(12, 2\); expected a vector"):
        load_experiment(tmp_path / "wide.mat")
    scipy.io.savemat(tmp_path / "empty.mat", {})
    with pytest.raises(DataError, match="empty.mat: the file is empty"):
        load_experiment(tmp_path / "empty.mat")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="junk.npz: not a readable .npz"):
        load_experiment(tmp_path / "junk.npz")


def test_file_level_errors(tmp_path):
    with pytest.raises(DataError, match="none.csv: file not found"):
        load_experiment(tmp_path / "none.csv")
    with pytest.raises(DataError, match=r"unknown file type '\.xlsx'"):
        load_experiment(tmp_path / "log.xlsx")
    path = tmp_path / "ok.csv"
    path.write_text(csv_with())
    with pytest.raises(DataError, match="units must be one of rad, deg, got 'grad'"):
        load_experiment(path, units="grad")
    sidecar_path(path).write_text("{oops")
    with pytest.raises(DataError, match=r"ok.csv.json: not valid JSON \(line 1"):
        load_experiment(path)


# --- sysid synth ---------------------------------------------------------------------------

RECORD = ["--duration", f"{N * DT!r}", "--dt", f"{DT!r}"]


def synth_args(out, *extra, params="quanser2010", spec="prbs:1:1", method="zoh"):
    return ["synth", "--params", params, "--input", spec, *RECORD, "--method", method,
            "--out", str(out), *extra]


def run_synth(capsys, out, *extra, **kwargs):
    status = main(synth_args(out, *extra, **kwargs))
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert captured.err == ""
    return load_experiment(out)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "clean.csv"
    assert main(synth_args(out)) == 0
    return load_experiment(out)


def test_clean_synth_equals_the_simulation(clean):
    params = sysid.load_params("quanser2010")
    u = signals.from_spec("prbs:1:1", N, DT)
    direct = sysid.simulate(params, u, dt=DT)
    np.testing.assert_array_equal(clean.u, u)
    np.testing.assert_array_equal(clean.t, DT * np.arange(N))
    np.testing.assert_array_equal(clean.theta, np.asarray(direct.theta))
    np.testing.assert_array_equal(clean.alpha, np.asarray(direct.alpha))
    side = clean.metadata["sidecar"]
    assert side["params"] == params.to_dict()
    assert side["source"] == "sysid synth" and side["sysid_version"] == sysid.__version__
    assert (side["input"], side["dt"], side["method"], side["x0"]) == ("prbs:1:1", DT, "zoh",
                                                                       [0.0] * 4)
    assert (side["noise"], side["quantize"], side["saturate"], side["delay"], side["seed"]) == \
        (0.0, None, None, 0, 0)


def test_quantisation(tmp_path, capsys):
    e = run_synth(capsys, tmp_path / "q.csv", "--quantize", "4096", "--noise", "1e-4")
    for angle in (e.theta, e.alpha):
        counts = angle / COUNT
        np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-12)
    assert np.ptp(e.theta) > 100 * COUNT  # it moved through many counts
    assert "-0.0," not in (tmp_path / "q.csv").read_text()
    assert e.metadata["sidecar"]["quantize"] == 4096


def test_noise_statistics_and_seed(clean, tmp_path, capsys):
    noisy = run_synth(capsys, tmp_path / "n.csv", "--noise", "0.01", "--seed", "7")
    residual = np.stack([noisy.theta - clean.theta, noisy.alpha - clean.alpha])
    assert abs(residual.mean()) < 4 * 0.01 / math.sqrt(2 * N)
    assert residual.std() == pytest.approx(0.01, rel=0.1)
    assert abs(np.corrcoef(residual)[0, 1]) < 0.15  # independent draws on the two angles
    np.testing.assert_array_equal(noisy.u, clean.u)
    again = run_synth(capsys, tmp_path / "n2.csv", "--noise", "0.01", "--seed", "7")
    assert_same_signals(again, noisy)
    other = run_synth(capsys, tmp_path / "n3.csv", "--noise", "0.01", "--seed", "8")
    assert not np.array_equal(other.theta, noisy.theta)


def test_saturation_clips_the_logged_and_applied_voltage(tmp_path, capsys):
    e = run_synth(capsys, tmp_path / "s.csv", "--saturate", "0.4", spec="prbs:1:1")
    assert set(np.unique(e.u)) == {-0.4, 0.4}
    small = run_synth(capsys, tmp_path / "small.csv", spec="prbs:0.4:1")
    assert_same_signals(e, small)


def test_delay_shifts_the_response(clean, tmp_path, capsys):
    delay = 7
    e = run_synth(capsys, tmp_path / "d.csv", "--delay", str(delay))
    np.testing.assert_array_equal(e.u, clean.u)  # the log records the commanded voltage
    np.testing.assert_array_equal(e.theta[:delay + 1], 0.0)
    np.testing.assert_allclose(e.theta[delay:], clean.theta[:-delay], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(e.alpha[delay:], clean.alpha[:-delay], rtol=1e-12, atol=1e-14)
    assert e.metadata["sidecar"]["delay"] == delay


def test_default_method_is_the_nonlinear_model(tmp_path, capsys):
    out = tmp_path / "v.csv"
    status = main(["synth", "--params", "thesis_vertical", "--set", "Ks=1.5", "--input", "step:0",
                   *RECORD, "--x0", "0,0.5,0,0", "--out", str(out)])
    printed = capsys.readouterr().out
    assert status == 0
    assert printed == (f"wrote {N} rows to {out} and its sidecar v.csv.json (thesis_vertical "
                       f"with Ks=1.5, ode, 1 s at 2 ms)\n")
    e = load_experiment(out)
    params = sysid.load_params("thesis_vertical").replace(Ks=1.5)
    direct = sysid.simulate(params, np.zeros(N), dt=DT, x0=np.array([0, 0.5, 0, 0]),
                            method="ode")
    np.testing.assert_array_equal(e.alpha, np.asarray(direct.alpha))
    assert e.metadata["sidecar"]["method"] == "ode"
    assert e.metadata["sidecar"]["params"]["Ks"] == 1.5
    assert e.metadata["sidecar"]["x0"] == [0.0, 0.5, 0.0, 0.0]


def test_synthesize_function_matches_the_command(clean):
    u = signals.from_spec("prbs:1:1", N, DT)
    e = synthesize(sysid.load_params("quanser2010"), u, dt=DT, method="zoh")
    assert_same_signals(e, clean)


def test_force_overwrites_both_files(tmp_path, capsys):
    # --force replaces sysid's own earlier output (audit G19: not a file sysid did not write)
    out = tmp_path / "f.csv"
    run_synth(capsys, out, spec="step:1")
    first = out.read_bytes()
    run_synth(capsys, out, "--force")
    assert out.read_bytes() != first
    assert json.loads(sidecar_path(out).read_text())["input"] == "prbs:1:1"
    names = {p.name for p in tmp_path.iterdir()}
    assert {"f.csv", "f.csv.json"} <= names and not any("tmp" in name for name in names)


SYNTH_BAD_INPUT = {
    "negative noise": (["--noise", "-1e-3"], "--noise must be a finite number of rad >= 0"),
    "nan noise": (["--noise", "nan"], "--noise must be a finite"),
    "zero quantize": (["--quantize", "0"], "--quantize must be a whole number"),
    "fractional quantize": (["--quantize", "4096.5"], "argument --quantize: invalid int value"),
    "zero saturate": (["--saturate", "0"], "--saturate must be a positive"),
    "negative saturate": (["--saturate", "-5"], "--saturate must be a positive"),
    "inf saturate": (["--saturate", "inf"], "--saturate must be a positive"),
    "negative delay": (["--delay", "-1"], "--delay must be a whole number of samples >= 0"),
    "delay too long": (["--delay", str(N)], f"shorter than the record (N = {N})"),
    "fractional delay": (["--delay", "1.5"], "argument --delay: invalid int value"),
    "negative seed": (["--seed", "-2"], "--seed must be an integer >= 0"),
    "unknown set": (["--params", "nope"], "unknown parameter set 'nope'"),
    "unknown key": (["--set", "Kx=1"], "unknown parameter 'Kx'"),
    "bad spec": (["--input", "sine:1"], "unknown signal kind 'sine'"),
    "zero dt": (["--dt", "0"], "--dt must be a positive"),
    "bad x0": (["--x0", "1,2"], "needs 4 comma-separated numbers"),
    "existing out": (["--out", "{d}/exists.csv"], "file exists (pass --force"),
    "existing sidecar": (["--out", "{d}/side.csv"], "side.csv.json: file exists"),
    "missing folder": (["--out", "{d}/nowhere/x.csv"], "does not exist"),
    "bogus method": (["--method", "euler"], "invalid choice: 'euler'"),
}


@pytest.mark.parametrize("case", SYNTH_BAD_INPUT)
def test_synth_bad_input(case, tmp_path, capsys):
    (tmp_path / "exists.csv").write_text("keep\n")
    (tmp_path / "side.csv.json").write_text("keep\n")
    before = {p: p.read_bytes() for p in tmp_path.iterdir()}
    extra, fragment = SYNTH_BAD_INPUT[case]
    extra = [a.replace("{d}", str(tmp_path)) for a in extra]
    status = main(synth_args(tmp_path / "out.csv") + extra)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert status == 2
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sysid synth: error: ")
    assert fragment in lines[0]
    assert captured.out == ""
    assert {p: p.read_bytes() for p in tmp_path.iterdir()} == before  # nothing written


# --- the shipped logs ------------------------------------------------------------------------

SHIPPED = {
    "quanser2010_prbs.csv": "quanser2010",
    "quanser2010_square.csv": "quanser2010",
    "quanser2010_chirp.csv": "quanser2010",
    "thesis_vertical_prbs.csv": "thesis_vertical",
}


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_logs(name):
    path = DATA / name
    assert path.stat().st_size < 400_000
    e = load_experiment(path)
    side = e.metadata["sidecar"]
    assert side["params"] == sysid.load_params(SHIPPED[name]).to_dict()
    assert side["source"] == "sysid synth"
    assert (side["quantize"], side["saturate"], side["noise"]) == (4096, 10.0, 1e-4)
    assert e.n == 5000 and e.dt == pytest.approx(0.002, rel=1e-12)
    np.testing.assert_array_equal(e.u, signals.from_spec(side["input"], e.n, e.dt))
    counts = e.theta / COUNT
    np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-9)
    assert math.radians(10) < np.ptp(e.theta) < math.radians(90)  # realistic hub motion
    assert math.radians(1) < np.max(np.abs(e.alpha)) < math.radians(20)
    assert name in (DATA / "README.md").read_text()


# --- the real Quanser SRV02 flexible-link log (not shipped) ---------------------------------


def test_real_quanser_flexlink():
    folder = REAL / "quanser_srv02_flexlink_leylaz2020"
    if not folder.is_dir():
        pytest.skip(f"real data not present ({folder})")
    e = load_quanser_flexlink(folder)
    assert e.n == 2500
    assert e.dt == pytest.approx(0.002, rel=1e-9)
    assert e.t[0] == pytest.approx(0.002) and e.t[-1] == pytest.approx(5.0)
    assert -6.5 < e.u.min() < -5.5 and 5.5 < e.u.max() < 6.5
    # a ±30° square reference; the encoder has 4096 counts/rev
    assert math.radians(25) < np.max(np.abs(e.theta)) < math.radians(45)
    assert np.max(np.abs(e.alpha)) <= math.radians(10.5)
    assert np.max(np.abs(e.metadata["theta_ref"])) == pytest.approx(math.radians(30), rel=0.05)
    assert "Leylaz" in e.metadata["rig"] and e.metadata["source"] == str(folder)


def test_quanser_flexlink_missing_folder(tmp_path):
    with pytest.raises(DataError, match="data_vm.mat: file not found"):
        load_quanser_flexlink(tmp_path)
