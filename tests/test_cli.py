"""The `sysid simulate` command: golden output, overrides, inputs, and every bad-input path.

Most runs use one record shape (1001 samples, zoh) so the simulator compiles once.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import sysid
from sysid import signals
from sysid.cli import csv_columns, main

N, DT = 1001, 0.002
RECORD = ["--duration", "2.002", "--dt", "0.002"]
HEADER = "t,u,theta,alpha,theta_dot,alpha_dot,tip"
STEP_STATE_AT_2S = [3.5263035, 5.3408199e-6, 1.8210440, 8.0023914e-5]  # MODEL.md §6


def simulate_args(out, *extra, params="quanser2010", spec="step:1"):
    return ["simulate", "--params", params, "--input", spec, *RECORD, "--out", str(out), *extra]


def read_output(path):
    with open(path, newline="") as stream:
        lines = stream.read().splitlines()
    return lines[0], np.array([[float(v) for v in line.split(",")] for line in lines[1:]])


def run_ok(capsys, args):
    status = main(args)
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert captured.err == ""
    return captured.out


@pytest.fixture(scope="module")
def golden(tmp_path_factory):
    out = tmp_path_factory.mktemp("golden") / "sim.csv"
    assert main(simulate_args(out)) == 0
    return out


def test_golden_step_response(golden, capsys):
    header, table = read_output(golden)
    assert header == HEADER == ",".join(csv_columns(sysid.FLEXJOINT))
    assert table.shape == (N, 7)
    np.testing.assert_array_equal(table[:, 0], DT * np.arange(N))
    np.testing.assert_array_equal(table[:, 1], np.ones(N))
    np.testing.assert_array_equal(table[0, 2:6], np.zeros(4))
    assert table[-1, 0] == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(table[-1, 2:6], STEP_STATE_AT_2S, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(table[:, 6], table[:, 2] + table[:, 3])


def test_output_is_full_precision(golden):
    direct = sysid.simulate(sysid.load_params("quanser2010"), np.ones(N), dt=DT)
    _, table = read_output(golden)
    np.testing.assert_array_equal(table[:, 2:6], np.asarray(direct.x))


def test_summary_line(tmp_path, capsys):
    out = tmp_path / "sim.csv"
    printed = run_ok(capsys, simulate_args(out))
    assert printed == f"wrote 1001 rows to {out} (quanser2010, zoh, 2.002 s at 2 ms)\n"


def test_set_changes_the_result_like_replace(golden, tmp_path, capsys):
    out = tmp_path / "ks.csv"
    printed = run_ok(capsys, simulate_args(out, "--set", "Ks=1.1"))
    assert "quanser2010 with Ks=1.1" in printed
    _, table = read_output(out)
    _, reference = read_output(golden)
    assert not np.allclose(table[:, 2:6], reference[:, 2:6])
    params = sysid.load_params("quanser2010").replace(Ks=1.1)
    direct = sysid.simulate(params, np.ones(N), dt=DT)
    np.testing.assert_allclose(table[:, 2:6], np.asarray(direct.x), rtol=1e-12, atol=1e-15)


def test_set_accepts_repeats_and_commas(tmp_path, capsys):
    out = tmp_path / "sets.csv"
    run_ok(capsys, simulate_args(out, "--set", "Ks=1.1,Bl=1e-4", "--set", "Jl=2e-3"))
    params = sysid.load_params("quanser2010").replace(Ks=1.1, Bl=1e-4, Jl=2e-3)
    _, table = read_output(out)
    np.testing.assert_allclose(table[:, 2:6], np.asarray(sysid.simulate(params, np.ones(N),
                                                                        dt=DT).x),
                               rtol=1e-12, atol=1e-15)


def test_json_params_x0_and_file_input(tmp_path, capsys):
    params = sysid.load_params("quanser2010").replace(Beq=4e-3)
    sysid.save_params(params, tmp_path / "p.json")
    u = signals.square(N, DT, amplitude=0.5, frequency=2.0)
    with open(tmp_path / "u.csv", "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["t", " u", "note"])  # other columns are ignored, names are stripped
        writer.writerows([k * DT, repr(v), "x"] for k, v in enumerate(u.tolist()))
    out = tmp_path / "file.csv"
    run_ok(capsys, ["simulate", "--params", str(tmp_path / "p.json"), "--input",
                    f"file:{tmp_path / 'u.csv'}", *RECORD, "--x0", "-0.1,0.05,0,1",
                    "--out", str(out)])
    _, table = read_output(out)
    np.testing.assert_array_equal(table[:, 1], u)
    direct = sysid.simulate(params, u, dt=DT, x0=np.array([-0.1, 0.05, 0.0, 1.0]))
    np.testing.assert_allclose(table[:, 2:6], np.asarray(direct.x), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("spec", ["square:1:2", "chirp:1:0.1:10", "prbs:1:3",
                                  "multisine:1:0.5:20:2"])
def test_spec_inputs(tmp_path, capsys, spec):
    out = tmp_path / "spec.csv"
    run_ok(capsys, simulate_args(out, spec=spec))
    _, table = read_output(out)
    np.testing.assert_array_equal(table[:, 1], signals.from_spec(spec, N, DT))


def test_plot_and_force(tmp_path, capsys):
    out, png = tmp_path / "sim.csv", tmp_path / "sim.png"
    printed = run_ok(capsys, simulate_args(out, "--plot", str(png)))
    assert f"and a plot to {png}" in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000
    before = out.read_bytes()
    run_ok(capsys, simulate_args(out, "--plot", str(png), "--force", spec="step:2"))
    assert out.read_text().startswith(HEADER + "\n") and out.read_bytes() != before
    assert png.read_bytes()[:4] == b"\x89PNG"
    # no temporary files left; the manifest records both outputs
    assert sorted(os.listdir(tmp_path)) == [".sysid-manifest.json", "sim.csv", "sim.png"]
    # --force replaces only what sysid wrote and is unchanged since
    png.write_bytes(b"edited by the user")
    status = main(simulate_args(out, "--plot", str(png), "--force"))
    assert status == 2 and "changed since sysid wrote it" in capsys.readouterr().err
    assert png.read_bytes() == b"edited by the user"


def test_ode_on_the_vertical_link(tmp_path, capsys):
    out = tmp_path / "ode.csv"
    run_ok(capsys, ["simulate", "--params", "thesis_vertical", "--input", "step:0.5",
                    "--duration", "0.2", "--dt", "0.002", "--method", "ode", "--out", str(out)])
    _, table = read_output(out)
    assert table.shape == (100, 7)
    direct = sysid.simulate(sysid.load_params("thesis_vertical"), np.full(100, 0.5), dt=DT,
                            method="ode")
    np.testing.assert_allclose(table[:, 2:6], np.asarray(direct.x), rtol=1e-12, atol=1e-15)


def test_version_and_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"sysid {sysid.__version__}"
    assert main(["--help"]) == 0
    assert "simulate" in capsys.readouterr().out
    assert main(["simulate", "--help"]) == 0
    assert "--params" in capsys.readouterr().out


# --- bad input: one line on stderr, status 2, nothing written --------------------------------

BAD_INPUT = {
    "unknown set": (["--params", "nope"], "unknown parameter set 'nope'"),
    "missing params file": (["--params", "{d}/missing.json"], "parameter file not found"),
    "invalid params file": (["--params", "{d}/bad.json"], "missing parameter 'Jh'"),
    "unknown set key": (["--set", "Kx=1"], "unknown parameter 'Kx'"),
    "negative set value": (["--set", "Ks=-1"], "parameter 'Ks'"),
    "negative efficiency": (["--set", "Ks=1,eta_g=-0.5"], "parameter 'eta_g'"),
    "non-numeric set value": (["--set", "Ks=abc"], "--set Ks: value 'abc' is not a number"),
    "set without value": (["--set", "Ks"], "expected NAME=VALUE"),
    "zero dt": (["--dt", "0"], "--dt must be a positive"),
    "negative dt": (["--dt", "-0.002"], "--dt must be a positive"),
    "nan dt": (["--dt", "nan"], "--dt must be a positive"),
    "non-numeric dt": (["--dt", "fast"], "argument --dt: invalid float value: 'fast'"),
    "zero duration": (["--duration", "0"], "--duration must be a positive"),
    "negative duration": (["--duration", "-2"], "--duration must be a positive"),
    "one sample": (["--duration", "0.002"], "at least 2 are needed"),
    "unknown spec kind": (["--input", "sine:1"], "unknown signal kind 'sine'"),
    "spec field count": (["--input", "chirp:1:2"], "chirp takes 3 fields"),
    "spec non-number": (["--input", "square:1:abc"], "frequency 'abc' is not a number"),
    "spec above nyquist": (["--input", "square:1:300"], "above the Nyquist frequency 250 Hz"),
    "spec reversed band": (["--input", "chirp:1:10:5"], "must be above f0"),
    "spec negative seed": (["--input", "prbs:1:-3"], "seed '-3' must be >= 0"),
    "spec empty band": (["--input", "multisine:1:0.1:0.2"], "no frequency of the record's grid"),
    "missing input file": (["--input", "file:{d}/none.csv"], "none.csv: file not found"),
    "input file is a folder": (["--input", "file:{d}"], "is a folder"),
    "empty input file": (["--input", "file:{d}/empty.csv"], "empty.csv: the file is empty"),
    "no u column": (["--input", "file:{d}/no_u.csv"], "column 'u' is missing"),
    "non-numeric cell": (["--input", "file:{d}/text.csv"],
                         "text.csv: row 3 (line 4), column 'u': 'abc' is not a number"),
    "nan cell": (["--input", "file:{d}/nan.csv"], "row 2 (line 3), column 'u': 'nan' is not"),
    "short row": (["--input", "file:{d}/short_row.csv"], "row 1 (line 2), column 'u': no value"),
    "wrong row count": (["--input", "file:{d}/short.csv"], "has 10 data rows in column 'u', but "
                        "round(duration/dt) = 1001 are needed"),
    "x0 with 3 numbers": (["--x0", "1,2,3"], "--x0 '1,2,3': needs 4 comma-separated numbers"),
    "x0 non-number": (["--x0", "0,a,0,0"], "alpha 'a' is not a number"),
    "x0 not finite": (["--x0", "0,0,inf,0"], "theta_dot 'inf' is not finite"),
    "missing output folder": (["--out", "{d}/nowhere/sim.csv"], "does not exist"),
    "existing out": (["--out", "{d}/exists.csv"], "file exists (pass --force"),
    "existing plot": (["--plot", "{d}/exists.png"], "--plot {d}/exists.png: file exists"),
    "plot folder missing": (["--plot", "{d}/nowhere/p.png"], "does not exist"),
    "out is a folder": (["--out", "{d}", "--force"], "is a folder, not a file"),
    "plot is out": (["--plot", "{d}/out.csv"], "is the same file as --out"),
    "bogus method": (["--method", "bogus"], "invalid choice: 'bogus'"),
    "unknown option": (["--bogus"], "unrecognized arguments: --bogus"),
}


@pytest.fixture
def bad_input_folder(tmp_path):
    (tmp_path / "bad.json").write_text(json.dumps({"Jl": 1.0}))
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "no_u.csv").write_text("t,v\n" + "0,1\n" * N)
    rows = ["1"] * N
    rows[2] = "abc"
    (tmp_path / "text.csv").write_text("u\n" + "\n".join(rows) + "\n")
    rows[2], rows[1] = "1", "nan"
    (tmp_path / "nan.csv").write_text("u\n" + "\n".join(rows) + "\n")
    (tmp_path / "short_row.csv").write_text("t,u\n0\n" + "0,1\n" * (N - 1))
    (tmp_path / "short.csv").write_text("u\n" + "1\n" * 10)
    (tmp_path / "exists.csv").write_text("keep\n")
    (tmp_path / "exists.png").write_text("keep\n")
    return tmp_path


@pytest.mark.parametrize("case", BAD_INPUT)
def test_bad_input(case, bad_input_folder, capsys):
    folder = bad_input_folder
    before = {p: p.read_bytes() for p in folder.iterdir()}
    extra, fragment = BAD_INPUT[case]
    extra = [a.replace("{d}", str(folder)) for a in extra]
    status = main(simulate_args(folder / "out.csv") + extra)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert status == 2
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sysid simulate: error: ")
    assert fragment.replace("{d}", str(folder)) in lines[0]
    assert "Traceback" not in captured.err
    assert captured.out == ""
    assert {p: p.read_bytes() for p in folder.iterdir()} == before  # nothing written


def test_missing_command_and_arguments(capsys):
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err == "sysid: error: the following arguments are required: COMMAND\n"
    assert main(["simulate", "--params", "quanser2010"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sysid simulate: error: the following arguments are required: --input")
    assert len(err.splitlines()) == 1


# --- the installed entry point, in a real process --------------------------------------------


def run_module(*args, cwd):
    return subprocess.run([sys.executable, "-m", "sysid.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_console_script_in_a_subprocess(tmp_path, golden):
    done = run_module(*simulate_args("sim.csv"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "wrote 1001 rows to sim.csv (quanser2010, zoh, 2.002 s at 2 ms)\n"
    assert (tmp_path / "sim.csv").read_bytes() == golden.read_bytes()

    done = run_module(*simulate_args("sim.csv"), cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr == "sysid simulate: error: --out sim.csv: file exists (pass --force to " \
                          "overwrite it)\n"


def test_solver_failure_is_one_line_in_a_subprocess(tmp_path):
    # 1e308 V overflows the states: the simulator's non-finite check fires inside jit
    done = run_module(*simulate_args("big.csv", spec="step:1e308"), cwd=tmp_path)
    assert done.returncode == 1
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("sysid simulate: error: simulation failed: simulation produced "
                               "non-finite states")
    assert list(tmp_path.iterdir()) == []


# --- a failing plot leaves nothing behind ----------------------------------------------------


def test_plot_write_failure_leaves_no_csv(tmp_path, capsys, monkeypatch):
    import sysid.plots

    def fail(traj, path, *, title=None):
        open(path, "wb").close()  # a partial temporary file, as a crash mid-write would leave
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(sysid.plots, "plot_trajectory", fail)
    status = main(simulate_args(tmp_path / "sim.csv", "--plot", str(tmp_path / "sim.png")))
    err = capsys.readouterr().err
    assert status == 1
    png = tmp_path / "sim.png"
    assert err == f"sysid simulate: error: cannot write {png} (Permission denied)\n"
    assert list(tmp_path.iterdir()) == []


def test_unexpected_plot_error_propagates_and_leaves_nothing(tmp_path, monkeypatch):
    import sysid.plots

    def fail(traj, path, *, title=None):
        raise RuntimeError("renderer exploded")

    assert main(simulate_args(tmp_path / "sim.csv")) == 0
    kept = (tmp_path / "sim.csv").read_bytes()
    monkeypatch.setattr(sysid.plots, "plot_trajectory", fail)
    with pytest.raises(RuntimeError, match="renderer exploded"):
        main(simulate_args(tmp_path / "sim.csv", "--plot", str(tmp_path / "sim.png"), "--force",
                           spec="step:2"))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".sysid-manifest.json", "sim.csv"]
    assert (tmp_path / "sim.csv").read_bytes() == kept
