"""The second hostile-input catalogue: the readers' cases of
../shared/audits/hostile-2026-12-21.md, run in-process.

As in ``test_hostile.py``: every case is bad input, and the one right answer is the plain
refusal (exit status 2, exactly one line on stderr naming the flag, file, row or key, no
traceback, nothing created, changed or deleted). The memory cases test the mechanism on
small files (a bounded reader, the bytes per row of the text reader, an archive member that
is never inflated) instead of allocating gigabytes. The case IDs are the audit's.
"""

from __future__ import annotations

import json
import math
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
from refusal import assert_refused

import sysid
from sysid import limits, tables
from sysid.cli import main
from sysid.data import load_experiment, resample, shipped_log

PRBS = shipped_log("quanser2010_prbs.csv")
ZERO = "/dev/zero"


def _head(folder: Path, n: int = 1000, name: str = "log.csv") -> Path:
    lines = PRBS.read_text().splitlines()[: n + 1]
    path = folder / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _long_log(path: Path, rows: int) -> None:
    """The shipped log repeated to ``rows`` rows, its time continued (the audit's method)."""
    body = [line.split(",", 1)[1] for line in PRBS.read_text().splitlines()[1:]]
    with open(path, "w") as stream:
        stream.write("t,u,theta,alpha\n")
        stream.writelines(f"{k * 0.002:.3f},{body[k % len(body)]}\n" for k in range(rows))


def _float32_clock(folder: Path) -> None:
    """TXT08: the first 1000 samples with a float32 time column starting at 700 s."""
    table = np.loadtxt(PRBS, delimiter=",", skiprows=1)[:1000]
    t = (table[:, 0] + 700).astype(np.float32).astype(float)
    np.savetxt(folder / "log.csv", np.column_stack([t, table[:, 1:]]), delimiter=",",
               header="t,u,theta,alpha", comments="", fmt="%.9g")


def _base_chain(folder: Path, length: int) -> None:
    for i in range(length):
        (folder / f"p{i}.json").write_text(json.dumps(
            {"base": "quanser2010" if i == 0 else f"p{i - 1}.json"}))


def _zero_link(folder: Path) -> None:
    (folder / "log.csv").symlink_to(ZERO)


FIT = ["fit", "log.csv", "--init", "quanser2010", "--out", "out"]
SIM = ["simulate", "--params", "quanser2010", "--input", "step:1", "--duration", "0.1",
       "--dt", "0.002", "--out", "s.csv"]

# ID → (setup, argv, fragments of the one stderr line)
CASES: dict[str, tuple] = {
    "BIG04": (_zero_link, FIT, ["log.csv", "NUL bytes"]),
    "BIG05": (_head, ["fit", "log.csv", "--init", ZERO, "--out", "out"],
              ["--init", ZERO, "not a parameter file", "16 MiB"]),
    "BIG06": (lambda f: (f / "p.json").write_text('{"base": "/dev/zero"}'),
              ["analyze", "--params", "p.json"], ["p.json: base:", "not a parameter file"]),
    "BIG07": (lambda f: None, [*SIM[:4], "file:" + ZERO, *SIM[5:]],
              ["--input", ZERO, "NUL bytes"]),
    "BIG08 (the row ceiling while reading)": (
        _head, [*FIT, "--max-samples", "2000"],
        ["log.csv", "more than 500 data rows", "--max-samples"]),
    "BAS06": (lambda f: _base_chain(f, 3000), ["analyze", "--params", "p2999.json"],
              ["p2999.json", "more than 32 files deep"]),
    "TXT08": (_float32_clock, FIT, ["not uniformly sampled", "--time-tolerance 0.031"]),
    "MAX04": (lambda f: None, ["simulate", "--params", "quanser2010", "--input", "step:1",
                               "--duration", "1e7", "--dt", "1e-3", "--max-samples", "1e20",
                               "--out", "s.csv"], ["GiB", "memory", "--duration or --dt"]),
    "FOLD03": (_head, [*FIT, "--folds", "1000"], ["--folds 1000", "at most 100 folds"]),
    "FOLD04": (_head, [*FIT, "--folds", "99999999999999999999"],
               ["--folds 99999999999999999999", "at most 100 folds"]),
    "PLT04": (lambda f: None, ["simulate", "--params", "quanser2010", "--set",
                               "Jl2=2e-4,Ks2=5.2,Bl2=2e-5,c2=0.6", "--plant", "flexlink:²",
                               "--input", "step:1", "--duration", "0.1", "--dt", "0.002",
                               "--out", "s.csv"], ["--plant", "unknown plant 'flexlink:²'"]),
}


@pytest.mark.parametrize("case", sorted(CASES), ids=lambda c: c.split(" ")[0])
def test_hostile_input_is_refused_in_one_line_and_changes_nothing(case, tmp_path, capsys,
                                                                  monkeypatch):
    setup, argv, fragments = CASES[case]
    assert_refused(setup, argv, fragments, tmp_path, capsys, monkeypatch)


# --- the mechanisms behind the memory cases ---------------------------------------------------


def _peak(function) -> tuple[object, int]:
    tracemalloc.start()
    try:
        value = function()
        return value, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_BIG01_the_text_reader_keeps_a_few_bytes_per_row_beyond_its_arrays(tmp_path):
    names = {name: name for name in ("t", "u", "theta", "alpha")}
    peaks = {}
    for rows in (200_000, 400_000):
        path = tmp_path / f"{rows}.csv"
        _long_log(path, rows)
        table, peaks[rows] = _peak(lambda p=path: tables.read_table(p, names))
        assert len(table.columns["t"]) == rows
        np.testing.assert_allclose(table.columns["t"][-3:], 0.002 * np.arange(rows - 3, rows),
                                   atol=5e-4)
    arrays = 4 * 8  # four float64 columns
    # the Python-list reader held about 780 bytes per row
    assert peaks[200_000] < 200_000 * arrays + 24 * 2**20  # the arrays and one piece of text
    per_row = (peaks[400_000] - peaks[200_000]) / 200_000
    assert per_row < arrays + 16, per_row


def test_BIG01_a_log_past_the_row_limit_is_refused_while_it_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr(tables, "CHUNK_CHARS", 4096)
    path = tmp_path / "long.csv"
    _long_log(path, 20_000)
    names = {"t": "t", "u": "u", "theta": "theta", "alpha": "alpha"}
    reads = []
    original = tables._Rows.add_text
    monkeypatch.setattr(tables._Rows, "add_text",
                        lambda self, start, text: (reads.append(len(text)),
                                                   original(self, start, text))[1])
    with pytest.raises(tables.RowLimitError, match="more than 6000 data rows"):
        tables.read_table(path, names, max_rows=6000)
    assert sum(reads) < path.stat().st_size / 3  # it stopped long before the end
    # a file whose size says it holds far more is refused after its first piece
    with pytest.raises(tables.RowLimitError, match="estimated from its size"):
        tables.read_table(path, names, max_rows=1000)
    assert load_experiment(path, max_rows=20_000).n == 20_000


def _refused_peak(path, limit: int) -> int:
    """The peak memory of a bounded read of ``path`` that is refused."""
    def read():
        with pytest.raises(sysid.WorkLimitError, match=f"larger than {limit} bytes"):
            limits.read_bounded(path, limit)
    return _peak(read)[1]


def test_BIG04_a_bounded_read_holds_at_most_its_limit(tmp_path):
    path = tmp_path / "big.json"
    path.write_bytes(b" " * (20 * 2**20))
    assert _refused_peak(path, 2**20) < 3 * 2**20  # a 20 MB file, 1 MiB allowed
    assert _refused_peak(ZERO, 2**20) < 3 * 2**20  # an endless device
    small = tmp_path / "p.json"
    small.write_text('{"Ks": 1.1}')
    assert limits.read_bounded(small) == b'{"Ks": 1.1}'


def _npz_with_unused_member(path: Path, junk_values: int):
    table = np.loadtxt(PRBS, delimiter=",", skiprows=1)[:1000]
    np.savez(path, t=table[:, 0], u=table[:, 1], theta=table[:, 2], alpha=table[:, 3])
    header = np.lib.format.header_data_from_array_1_0(np.zeros(1))
    header["shape"] = (junk_values,)
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("junk.npy", "w") as stream:
            np.lib.format.write_array_header_1_0(stream, header)
            block = bytes(2**20)
            for _ in range(junk_values * 8 // len(block)):
                stream.write(block)
    return table


def test_BIG03_an_archive_loads_only_its_named_members_and_checks_their_size(tmp_path):
    path = tmp_path / "log.npz"
    table = _npz_with_unused_member(path, 8 * 2**20)  # junk inflates to 64 MiB
    assert path.stat().st_size < 2**20
    record, peak = _peak(lambda: load_experiment(path))
    assert record.n == 1000 and np.array_equal(record.theta, table[:, 2])
    assert peak < 8 * 2**20  # the 64 MiB member was never inflated
    # a named member whose header declares more values than allowed is refused unread
    with pytest.raises(tables.RowLimitError, match="array 'junk \\(theta\\)' holds 8388608 "
                       "values"):
        load_experiment(path, columns="theta=junk", max_rows=10**6)
    with pytest.raises(sysid.DataError, match="array 'nope \\(u\\)' is missing"):
        load_experiment(path, columns="u=nope")


def test_API04_an_experiment_whose_t_contradicts_its_dt_is_refused():
    log = load_experiment(PRBS)
    with pytest.raises(sysid.ArgumentError, match="dt = 0.002 s contradicts t") as caught:
        sysid.Experiment(t=log.t / 2, u=log.u, theta=log.theta, alpha=log.alpha, dt=log.dt)
    assert caught.value.argument == "dt"
    same = sysid.Experiment(t=log.t, u=log.u, theta=log.theta, alpha=log.alpha, dt=log.dt)
    assert same.dt == log.dt


def test_TXT08_a_float32_clock_reads_with_a_time_tolerance_and_resamples(tmp_path, capsys):
    _float32_clock(tmp_path)
    path = tmp_path / "log.csv"
    record = load_experiment(path, time_tolerance=0.05, resample=0.01)
    assert record.n == 200 and record.dt == pytest.approx(0.01, rel=1e-4)
    assert record.provenance()["time_tolerance"] == 0.05
    assert main(["fit", "--help"]) == 0
    assert "--time-tolerance" in capsys.readouterr().out


def test_RS06_decimation_keeps_the_fit_unbiased_and_its_intervals_covering():
    log = load_experiment(PRBS)
    truth = log.metadata["sidecar"]["params"]
    coarse = resample(log, 0.01)
    # every 5th angle sample exactly, unfiltered; the held voltage's interval mean
    assert np.array_equal(coarse.theta, log.theta[::5])
    np.testing.assert_allclose(coarse.u, log.u.reshape(-1, 5).mean(axis=1), rtol=1e-12)
    fitted = sysid.fit(coarse, sysid.load_params("quanser2010"))
    for name in fitted.free:
        low, high = fitted.ci95[name]
        assert low <= truth[name] <= high, (name, low, truth[name], high)
        assert math.isclose(float(getattr(fitted.params, name)), truth[name], rel_tol=2e-3)
