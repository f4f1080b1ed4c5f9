"""The hostile-input catalogue: the cases of ../shared/audits/hostile-2026-12.md, run in-process.

Every case here is bad input, and the one right answer is the plain refusal: exit status 2,
exactly one line on stderr (``sysid CMD: error: …`` naming the flag, file, row or key), no
traceback, and nothing created, changed or deleted in the folder it ran in — the user's
files above all. The case IDs are the audit's; the ones marked new are not in it.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from refusal import assert_refused

from sysid.data import shipped_log

PRBS = shipped_log("quanser2010_prbs.csv")


def _rows(n: int) -> list[list[str]]:
    with open(PRBS, newline="") as stream:
        return list(csv.reader(stream))[: n + 1]


def _write_rows(path: str, rows) -> None:
    with open(path, "w", newline="") as stream:
        csv.writer(stream).writerows(rows)


def _small(folder: Path, name: str = "log.csv", n: int = 300) -> None:
    _write_rows(str(folder / name), _rows(n))


def _edit_row(index: int, change):
    def setup(folder: Path) -> None:
        rows = _rows(300)
        rows[index] = change(rows[index])
        _write_rows(str(folder / "log.csv"), rows)
    return setup


def _text(name: str, content: str):
    def setup(folder: Path) -> None:
        (folder / name).write_text(content)
    return setup


def _both(*setups):
    def setup(folder: Path) -> None:
        for step in setups:
            step(folder)
    return setup


def _npz_then_truncate(folder: Path) -> None:
    a = np.arange(300.0)
    buffer = io.BytesIO()
    np.savez(buffer, t=a * 0.002, u=a, theta=a, alpha=a)
    raw = buffer.getvalue()
    (folder / "trunc.npz").write_bytes(raw[: len(raw) // 2])


def _npy_as_npz(folder: Path) -> None:
    with open(folder / "arr.npz", "wb") as stream:
        np.save(stream, np.ones((300, 4)))


def _mat_matrices(folder: Path) -> None:
    import scipy.io

    scipy.io.savemat(folder / "log.mat", {k: np.ones((300, 2)) for k in ("t", "u", "theta",
                                                                           "alpha")})


def _params_file(change):
    def setup(folder: Path) -> None:
        import sysid

        values = sysid.load_params("quanser2010").to_dict()
        change(values)
        (folder / "p.json").write_text(json.dumps(values))
    return setup


def _user_folder(name: str):
    def setup(folder: Path) -> None:
        (folder / name / "photos").mkdir(parents=True)
        (folder / name / "thesis.tex").write_text("my thesis chapter\n")
        (folder / name / "photos" / "a.jpg").write_text("x")
    return setup


def _log_folder(folder: Path) -> None:
    (folder / "logs").mkdir()
    _small(folder / "logs", "run.csv")
    shutil.copy(str(PRBS) + ".json", folder / "logs" / "run.csv.json")


def _link(target: str, name: str):
    def setup(folder: Path) -> None:
        os.symlink(target, folder / name)
    return setup


def _fifo(name: str):
    def setup(folder: Path) -> None:
        os.mkfifo(folder / name)
    return setup


def _mkdir(name: str):
    def setup(folder: Path) -> None:
        (folder / name).mkdir()
    return setup


def _nothing(folder: Path) -> None:
    pass


SIM = ["simulate", "--params", "quanser2010", "--input", "step:1", "--duration", "0.1", "--dt",
       "0.002"]
SYN = ["synth", "--params", "quanser2010", "--input", "prbs:1:1", "--duration", "0.1", "--dt",
       "0.002"]
FIT = ["fit", "log.csv", "--init", "quanser2010", "--out", "out"]
Q = ["--params", "quanser2010"]
LONG = "a" * 300

# ID → (setup, argv, fragment of the one stderr line)
CASES: dict[str, tuple] = {
    # data files
    "D01": (_text("log.csv", ""), FIT, "log.csv: the file is empty"),
    "D02": (_text("log.csv", "t,u,theta,alpha\n"), FIT, "has 0 samples"),
    "D03": (lambda f: (f / "log.csv").write_bytes(np.random.default_rng(0).bytes(4096)), FIT,
            "not a UTF-8 text"),
    "D05": (_edit_row(50, lambda r: [r[0], r[1], "nan", r[3]]), FIT,
            "row 50 (line 51), column 'theta': 'nan' is not finite"),
    "D06": (_edit_row(60, lambda r: [r[0], "-inf", r[2], r[3]]), FIT, "column 'u': '-inf'"),
    "D07": (_edit_row(70, lambda r: [r[0], r[1], r[2], "abc"]), FIT, "'abc' is not a number"),
    "D08": (lambda f: _write_rows(str(f / "log.csv"), _rows(300)[:101] + _rows(300)[100:]), FIT,
            "times must increase"),
    "D09": (lambda f: _write_rows(str(f / "log.csv"), [_rows(300)[0]] + _rows(300)[1:][::-1]),
            FIT, "times must increase"),
    "D11": (lambda f: _write_rows(str(f / "log.csv"), _rows(1)), FIT, "has 1 samples"),
    "D12": (_edit_row(80, lambda r: r[:3]), FIT, "row 80 (line 81)"),
    "D12b": (_edit_row(80, lambda r: r + ["9", "9"]), FIT, "row 80 (line 81)"),
    "D12c": (_edit_row(80, lambda r: [r[0], r[1], "0", "5", r[3]]), FIT, "decimal comma"),
    "D12d (new: a quoted decimal comma)": (_edit_row(80, lambda r: [r[0], r[1], "0,5", r[3]]),
                                           FIT, "decimal comma"),
    "D13": (lambda f: _write_rows(str(f / "log.csv"), [[r[0], r[2], r[3]] for r in _rows(300)]),
            FIT, "column 'u' is missing"),
    "D16": (_mkdir("log.csv"), FIT, "is a folder, not a file"),
    "D18": (lambda f: _small(f, "log.mat"), ["fit", "log.mat", "--init", "quanser2010", "--out",
                                             "out"], "log.mat: not a readable MATLAB"),
    "D18b": (_text("log.mat", ""), ["fit", "log.mat", "--init", "quanser2010", "--out", "out"],
             "log.mat"),
    "D18d": (_mat_matrices, ["fit", "log.mat", "--init", "quanser2010", "--out", "out"],
             "has shape (300, 2)"),
    "D19b": (_npy_as_npz, ["fit", "arr.npz", "--init", "quanser2010", "--out", "out"],
             "arr.npz"),
    "D19c": (_npz_then_truncate, ["fit", "trunc.npz", "--init", "quanser2010", "--out", "out"],
             "trunc.npz"),
    "D21": (_both(_small, _text("log.csv.json", '{"params": {"Ks": "abc", "Jl": null}}')), FIT,
            "log.csv.json"),
    "D21b (new: a sidecar that is a list)": (_both(_small, _text("log.csv.json", "[1, 2]")), FIT,
                                             "log.csv.json"),
    "D22": (_both(_small, _text("log.csv.json", "{oops")), FIT, "log.csv.json: not valid JSON"),
    "D27": (lambda f: _small(f, n=10), FIT, "needed"),
    "D28": (lambda f: _write_rows(str(f / "log.csv"), [["t", "u", "theta", "theta"]]
                                  + _rows(300)[1:]), FIT, "appears more than once"),
    "D30": (_text("u.csv", "u\n1\nnan\n1\n1\n1\n"),
            ["simulate", *Q, "--input", "file:u.csv", "--duration", "0.01", "--dt", "0.002",
             "--out", "sim.csv"], "is not finite"),
    "D31": (_text("u.csv", "u\n1\n1\n"),
            ["simulate", *Q, "--input", "file:u.csv", "--duration", "0.01", "--dt", "0.002",
             "--out", "sim.csv"], "are needed"),
    # simulate and synth
    "F01": (_nothing, [*SIM[:-1], "0", "--out", "sim.csv"], "--dt must be a positive"),
    "F02": (_nothing, [*SIM[:-1], "-0.002", "--out", "sim.csv"], "--dt must be a positive"),
    "F03": (_nothing, [*SIM[:-1], "nan", "--out", "sim.csv"], "--dt must be a positive"),
    "F04": (_nothing, [*SIM[:6], "0", "--dt", "0.002", "--out", "sim.csv"], "--duration"),
    "F05": (_nothing, [*SIM[:6], "inf", "--dt", "0.002", "--out", "sim.csv"], "--duration"),
    "F06": (_nothing, [*SIM[:6], "1e9", "--dt", "1e-3", "--out", "sim.csv"], "--max-samples"),
    "F06b": (_nothing, [*SIM[:6], "1", "--dt", "1e-300", "--out", "sim.csv"], "--max-samples"),
    "F06c": (_nothing, [*SYN[:6], "1e7", "--dt", "1e-3", "--out", "log.csv"], "--max-samples"),
    "F06d (new: --max-samples itself)": (_nothing, [*SIM, "--out", "sim.csv", "--max-samples",
                                                    "0"], "--max-samples must be"),
    "F06e (new: a raised ceiling still bounds)": (
        _nothing, [*SIM[:6], "10", "--dt", "1e-6", "--out", "sim.csv", "--max-samples", "1e7"],
        "past the ceiling of 1e+07"),
    "F07": (_nothing, [*SIM, "--out", "sim.csv", "--set", "Kz=1"], "Kz"),
    "F08": (_nothing, [*SIM, "--out", "sim.csv", "--set", "Ks=nan"], "Ks"),
    "F09": (_nothing, [*SIM, "--out", "sim.csv", "--set", "Ks=0"], "Ks"),
    "F10": (_nothing, [*SIM, "--out", "sim.csv", "--set", "Jl=-1"], "Jl"),
    "F10b": (_nothing, [*SIM, "--out", "sim.csv", "--set", "Ks=1,=2"], "expected NAME=VALUE"),
    "F11": (_nothing, [*SIM, "--out", "sim.csv", "--set", "Jh=1e-30"], "Jh"),
    "F12c": (_nothing, [*SIM[:4], "step:nan", *SIM[5:], "--out", "sim.csv"], "--input"),
    "F13": (_nothing, [*SIM, "--out", "sim.csv", "--x0", "1,2,3"], "--x0"),
    "F13b": (_nothing, [*SIM, "--out", "sim.csv", "--x0", "nan,0,0,0"], "is not finite"),
    "F14": (_nothing, [*SIM[:4], "bogus:1", *SIM[5:], "--out", "sim.csv"], "--input"),
    "F14c": (_nothing, [*SIM[:4], "file:", *SIM[5:], "--out", "sim.csv"], "no file name"),
    "F15": (_nothing, [*SIM, "--out", "nodir/sim.csv"], "does not exist"),
    "F16": (_text("sim.csv", "precious user data\n"), [*SIM, "--out", "sim.csv"],
            "file exists (pass --force"),
    "F16b": (_text("p.png", "user png"), [*SIM, "--out", "sim.csv", "--plot", "p.png"],
             "--plot p.png: file exists"),
    "F16c (new: a user's file, with --force)": (_text("sim.csv", "precious\n"),
                                                [*SIM, "--out", "sim.csv", "--force"],
                                                "was not written by sysid"),
    "F16d (new: a user's sidecar, with --force)": (_text("log.csv.json", '{"user": 1}'),
                                                   [*SYN, "--out", "log.csv", "--force"],
                                                   "log.csv.json: was not written by sysid"),
    "F17": (_nothing, [*SIM, "--out", "sim.csv", "--plot", "sim.csv"], "is the same file as"),
    "F17b": (_mkdir("sim.csv"), [*SIM, "--out", "sim.csv"], "is a folder, not a file"),
    "F18": (_nothing, [*SIM, "--out", "sim.csv", "--method", "rk4"], "invalid choice"),
    "F18b": (_nothing, [*SIM, "--out", "sim.csv", "--bogus", "3"], "unrecognized arguments"),
    "F18c": (_nothing, [], "required"),
    "F18d": (_nothing, ["frobnicate"], "invalid choice"),
    "F18e": (_nothing, ["simulate", "--params", "quanser2099", *SIM[3:], "--out", "sim.csv"],
             "unknown parameter set"),
    "F18f": (_mkdir("p.json"), ["simulate", "--params", "p.json", *SIM[3:], "--out", "sim.csv"],
             "p.json"),
    "F19": (_nothing, [*SYN, "--out", "log.csv", "--noise", "1e308"], "--noise"),
    "F19b": (_nothing, [*SYN, "--out", "log.csv", "--noise", "-1"], "--noise"),
    "F20": (_nothing, [*SYN, "--out", "log.csv", "--quantize", "0"], "--quantize"),
    "F21": (_nothing, [*SYN, "--out", "log.csv", "--delay", "1000000000"], "--delay"),
    "F22": (_nothing, [*SYN, "--out", "log.csv", "--saturate", "nan"], "--saturate"),
    "F23": (_text("log.csv.json", '{"user": 1}'), [*SYN, "--out", "log.csv"], "log.csv.json"),
    "F26": (_fifo("mynull"), [*SIM, "--out", "mynull", "--force"], "not a regular file"),
    "F26b (new: a symlink to a user file, with --force)": (
        _both(_text("mine.csv", "keep\n"), _link("mine.csv", "sim.csv")),
        [*SIM, "--out", "sim.csv", "--force"], "symbolic link"),
    "F27 (new: --out is the input file, with --force)": (
        _text("u.csv", "u\n" + "1\n" * 50), ["simulate", *Q, "--input", "file:u.csv",
                                             "--duration", "0.1", "--dt", "0.002", "--out",
                                             "u.csv", "--force"], "u.csv"),
    "F28": (_nothing, [*SIM, "--out", LONG + ".csv"], "too long"),
    # fit flags and the output folder
    "G01": (_small, [*FIT, "--free", "Ks,Foo"], "unknown parameter 'Foo'"),
    "G02": (_small, [*FIT, "--free", ","], "--free"),
    "G03": (_small, [*FIT, "--free", "Ks,Ks"], "twice"),
    "G04": (_small, [*FIT, "--bounds", "Ks=3:0.5"], "Ks"),
    "G05": (_small, [*FIT, "--bounds", "Ks=-1:3"], "Ks"),
    "G06": (_small, [*FIT, "--bounds", "Ks=nan:2"], "must be finite"),
    "G08": (_small, [*FIT, "--columns", "theta=hub"], "hub"),
    "G09": (_small, [*FIT, "--columns", "xyz"], "expected NAME=COLUMN"),
    "G10": (_small, [*FIT, "--units", "furlongs"], "invalid choice"),
    "G11": (_small, [*FIT, "--segment", "0"], "--segment"),
    "G11b": (_small, [*FIT, "--segment", "1e-9"], "needed"),
    "G12": (_small, [*FIT, "--continuity", "-1"], "--continuity"),
    "G12b": (_small, [*FIT, "--continuity", "nan"], "--continuity"),
    "G13": (_small, ["fit", "log.csv", "--init", "nonexistent.json", "--out", "out"],
            "not found"),
    "G14": (_both(_small, _params_file(lambda d: d.update(extra=1))),
            ["fit", "log.csv", "--init", "p.json", "--out", "out"], "extra"),
    "G15": (_both(_small, _params_file(lambda d: d.pop("Ks"))),
            ["fit", "log.csv", "--init", "p.json", "--out", "out"], "Ks"),
    "G16b": (_both(_small, _text("p.json", "[" * 100000)),
             ["fit", "log.csv", "--init", "p.json", "--out", "out"], "p.json"),
    "G17": (_both(_small, _mkdir("out"), _text("out/notes.txt", "mine")), FIT,
            "exists (pass --force"),
    "G18": (_both(_small, _user_folder("out")), [*FIT, "--force"], "not a sysid output folder"),
    "G19": (_log_folder, ["fit", "logs/run.csv", "--init", "quanser2010", "--out", "logs",
                          "--force"], "holds the input"),
    "G20": (_both(_small, _text("keep.txt", "keep")), [*FIT[:-1], ".", "--force"],
            "current folder"),
    "G20b (new: --out ..)": (_small, [*FIT[:-1], "..", "--force"], "current folder"),
    "G21": (_both(_small, _text("out", "userfile")), [*FIT, "--force"], "not a folder"),
    "G22": (_small, [*FIT[:-1], "no/such/out"], "does not exist"),
    "G23": (_both(_small, _text("v.csv", "")), [*FIT, "--validate", "v.csv"], "v.csv"),
    "G28": (_both(_small, _user_folder("userdir"), _link("userdir", "out")), [*FIT, "--force"],
            "symbolic link"),
    "G30": (_small, [*FIT, "--columns", "theta=alpha"], "alpha"),
    "G31 (new: --min-fit)": (_small, [*FIT, "--min-fit", "nan"], "--min-fit"),
    "G32 (new: a long --out name)": (_small, [*FIT[:-1], LONG], "too long"),
    # analyze
    "A01": (_nothing, ["analyze", *Q, "--settle-band", "2"], "--settle-band"),
    "A02": (_nothing, ["analyze", *Q, "--settle-band", "nan"], "--settle-band"),
    "A03": (_nothing, ["analyze", *Q, "--duration", "1e9"], "--max-samples"),
    "A04": (_nothing, ["analyze", *Q, "--step", "0"], "--step"),
    "A07": (_text("a.json", "mine"), ["analyze", *Q, "--json", "a.json"], "file exists"),
    "A07b (new: a user's JSON, with --force)": (_text("a.json", "mine"),
                                                ["analyze", *Q, "--json", "a.json", "--force"],
                                                "was not written by sysid"),
    "A08": (_text("figs", "mine"), ["analyze", *Q, "--plots", "figs"], "figs"),
    "A09": (_nothing, ["analyze", *Q, "--dt", "1e-12"], "--max-samples"),
    "A10": (_nothing, ["analyze", *Q, "--set", "Ks=1e-300", "--json", "a.json"], "Ks"),
    # shape
    "S01": (_nothing, ["shape", "--wn", "30", "--zeta", "0.1", "--kind", "bogus"],
            "invalid choice"),
    "S02": (_nothing, ["shape", "--wn", "30", "--zeta", "0.1", "--kind", "robust", "--band",
                       "2"], "--band"),
    "S03": (_nothing, ["shape", "--wn", "30", "--zeta", "0.1", "--kind", "robust",
                       "--max-duration", "0"], "--max-duration"),
    "S04": (_nothing, ["shape", "--wn", "nan", "--zeta", "0.1", "--kind", "zv"], "--wn"),
    "S05": (_nothing, ["shape", "--wn", "30", "--zeta", "1", "--kind", "zv"], "--zeta"),
    "S10": (_nothing, ["shape", *Q, "--wn", "30", "--zeta", "0.1", "--kind", "zv"], "not both"),
    "S13": (_nothing, ["shape", "--wn", "30", "--zeta", "0.1", "--kind", "ei", "--vtol", "0"],
            "--vtol"),
    "S14 (new: a user's plot, with --force)": (_text("s.png", "mine"),
                                               ["shape", "--wn", "30", "--zeta", "0.1", "--kind",
                                                "zv", "--plot", "s.png", "--force"],
                                               "was not written by sysid"),
    # tune
    "T01": (_nothing, ["tune", *Q, "--dt", "0"], "--dt"),
    "T02": (_nothing, ["tune", *Q, "--vmax", "-1"], "--vmax"),
    "T03": (_nothing, ["tune", *Q, "--robust", "Ks=2"], "--robust"),
    "T04": (_nothing, ["tune", *Q, "--horizon", "0.01"], "--horizon"),
    "T06": (_nothing, ["tune", *Q, "--horizon", "1e6"], "--max-samples"),
    "T07": (_nothing, ["tune", *Q, "--robust", "Jh=0.1,Jl=0.1,Ks=0.1,Beq=0.1,Bl=0.1,Km=0.1,"
                       "Kt=0.1,Kg=0.1,Rm=0.1,eta_g=0.1,eta_m=0.1,m=0.1,h=0.1,g=0.1,Tc=0.1"],
            "ceiling"),
    "T08": (_nothing, ["tune", *Q, "--robust", "eta_g=0.5"], "eta_g"),
    # demo
    "M01": (_both(_mkdir("sysid-demo"), _text("sysid-demo/notes.txt", "notes")), ["demo"],
            "exists (pass --force"),
    "M04": (_user_folder("mydemo"), ["demo", "--out", "mydemo", "--force"],
            "not a sysid output folder"),
    "M05": (_text("keep.txt", "keep"), ["demo", "--out", ".", "--force"], "current folder"),
}


@pytest.mark.parametrize("case", sorted(CASES), ids=lambda c: c.split(" ")[0])
def test_hostile_input_is_refused_in_one_line_and_changes_nothing(case, tmp_path, capsys,
                                                                  monkeypatch):
    setup, argv, fragment = CASES[case]
    assert_refused(setup, argv, [fragment], tmp_path, capsys, monkeypatch)


def test_the_catalogue_is_large_enough():
    assert len(CASES) >= 80
