"""Audit 2 (../shared/audits/hostile-2026-12-21.md): outputs, locks, predictors, the API.

Each case is the audit's failure, run in-process where it can be: the refusal is exit status
2 (1 for a disk that fills), exactly one line on stderr naming the file, no traceback, and
nothing created, changed or deleted (:func:`tests.test_hostile.snapshot` of the whole
folder). The case IDs are the audit's.
"""

from __future__ import annotations

import errno
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from refusal import snapshot
from test_hostile import _small

import sysid
from sysid import control, outputs
from sysid.cli import main
from sysid.data import shipped_log
from sysid.errors import OutputError
from sysid.outputs import json_text

SIMULATE = ["simulate", "--params", "quanser2010", "--input", "step:1", "--duration", "0.1",
            "--dt", "0.002", "--out", "sim.csv"]
Q = sysid.load_params("quanser2010")


def _refused(capsys, status: int, expected_status: int, *fragments: str) -> str:
    """Assert one error line (with every fragment), no traceback; return the line."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert status == expected_status, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("sysid") and ": error: " in lines[0], lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


# --- MAN09, MAN10, DSK04: the manifest and the files are installed together -----------------


def test_man09_a_users_own_manifest_named_file_is_refused_not_overwritten(tmp_path, capsys,
                                                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / outputs.MANIFEST).write_text("my own notes, named oddly\n")
    before = snapshot(tmp_path)
    status = main(SIMULATE)
    _refused(capsys, status, 2, outputs.MANIFEST, "not a sysid manifest")
    assert snapshot(tmp_path) == before


def test_man10_a_folder_named_like_the_manifest_is_refused_before_any_work(tmp_path, capsys,
                                                                           monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / outputs.MANIFEST).mkdir()
    before = snapshot(tmp_path)
    status = main(SIMULATE)
    _refused(capsys, status, 2, outputs.MANIFEST, "is a folder")
    assert snapshot(tmp_path) == before


def test_man10_a_manifest_folder_appearing_after_the_plan_installs_nothing(tmp_path):
    targets = outputs.FileTargets("test")
    path = outputs.plan_file(targets, tmp_path / "a.csv", force=False, label="--out a.csv")
    (tmp_path / outputs.MANIFEST).mkdir()  # made while the command worked
    with pytest.raises(OutputError, match="is a folder"):
        targets.commit({path: lambda tmp: tmp.write_text("new")})
    assert sorted(p.name for p in tmp_path.iterdir()) == [outputs.MANIFEST]
    assert list((tmp_path / outputs.MANIFEST).iterdir()) == []


def _no_space(path, text):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def test_dsk04_a_full_disk_at_the_manifest_installs_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(outputs, "_write_synced", _no_space)  # the manifest's write
    before = snapshot(tmp_path)
    status = main(SIMULATE)
    _refused(capsys, status, 1, outputs.MANIFEST, "No space left on device",
             "nothing was written")
    assert snapshot(tmp_path) == before  # no sim.csv outside any manifest, no temporaries


def test_dsk04_a_full_disk_on_a_forced_rewrite_keeps_the_previous_output(tmp_path, capsys,
                                                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*SIMULATE[:-2], "--duration", "0.05", "--out", "sim.csv"]) == 0
    capsys.readouterr()
    before = snapshot(tmp_path)
    monkeypatch.setattr(outputs, "_write_synced", _no_space)
    status = main([*SIMULATE, "--force"])
    _refused(capsys, status, 1, outputs.MANIFEST, "No space left on device")
    assert snapshot(tmp_path) == before
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    assert main([*SIMULATE, "--force"]) == 0  # still sysid's, unchanged: --force replaces it


@pytest.mark.parametrize("replace", [False, True], ids=["new", "replacing"])
def test_a_failed_manifest_rename_rolls_the_installed_files_back(replace, tmp_path,
                                                                 monkeypatch):
    a, b = tmp_path / "a.csv", tmp_path / "b.json"
    if replace:
        with outputs.FileTargets("test") as targets:
            for path in (a, b):
                outputs.plan_file(targets, path, force=False, label=path.name)
            targets.commit({a: lambda tmp: tmp.write_text("old a"),
                            b: lambda tmp: tmp.write_text("old b")})
    before = snapshot(tmp_path)
    real = outputs._install_file

    def install(staged, target, *, replace):
        if target.name == outputs.MANIFEST:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(target))
        return real(staged, target, replace=replace)

    monkeypatch.setattr(outputs, "_install_file", install)
    targets = outputs.FileTargets("test")
    for path in (a, b):
        outputs.plan_file(targets, path, force=True, label=path.name)
    with pytest.raises(OutputError, match=r"cannot write .*\.sysid-manifest\.json"):
        targets.commit({a: lambda tmp: tmp.write_text("new a"),
                        b: lambda tmp: tmp.write_text("new b")})
    assert not targets.committed
    assert snapshot(tmp_path) == before  # both files back as they were, or gone


# --- LCK08: a lock path that is a link ------------------------------------------------------


def test_lck08_a_dangling_link_at_the_lock_path_is_refused_and_not_followed(tmp_path, capsys,
                                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    _small(tmp_path)
    (tmp_path / "elsewhere").mkdir()
    os.symlink("elsewhere/x", tmp_path / ".out.sysid-lock")
    before = snapshot(tmp_path)
    status = main(["fit", "log.csv", "--init", "quanser2010", "--out", "out"])
    _refused(capsys, status, 2, ".out.sysid-lock", "symbolic link")
    assert snapshot(tmp_path) == before  # elsewhere/x not created, the link left alone


# --- CMP07, CMP09: the predictor of compare --horizon ----------------------------------------


def _unstable_predictor(folder: Path) -> None:
    gain = 1e4 * np.ones((4, 2))
    (folder / "r.json").write_text(json.dumps({"plant": "flexjoint",
                                               "predictor_gain": gain.tolist()}))


def test_cmp07_an_unstable_predictor_gain_is_refused_naming_file_and_radius(tmp_path, capsys,
                                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    _small(tmp_path)
    _unstable_predictor(tmp_path)
    radius = sysid.prediction.predictor_radius(Q, 1e4 * np.ones((4, 2)), dt=0.002)
    assert radius > 1
    before = snapshot(tmp_path)
    status = main(["compare", "log.csv", "--params", "quanser2010", "--horizon", "10",
                   "--predictor", "r.json", "--out", "c"])
    line = _refused(capsys, status, 2, "--predictor r.json", "predictor_gain",
                    "spectral radius")
    assert f"{radius:.6g}" in line
    assert snapshot(tmp_path) == before


def test_cmp07_predict_refuses_an_unstable_predictor():
    log = sysid.load_experiment(shipped_log("quanser2010_prbs.csv"))
    y = np.stack([log.theta, log.alpha])[:, :200]
    with pytest.raises(sysid.ArgumentError, match="spectral radius") as caught:
        sysid.prediction.predict(Q, log.u[:200], y, dt=log.dt, horizon=1, x0=np.zeros(4),
                                 predictor_gain=1e4 * np.ones((4, 2)))
    assert caught.value.argument == "predictor_gain"
    # the rigid-body pole of Ad is 1: without feedback of θ (L = 0) the predictor never
    # forgets its start, and is refused too
    assert sysid.prediction.predictor_radius(Q, np.zeros((4, 2)), dt=log.dt) == \
        pytest.approx(1.0, abs=1e-9)


def test_json_text_is_strict_and_says_why_a_value_is_null():
    document = {"fit_percent": {"theta": math.nan, "alpha": 97.5},
                "logs": [{"condition": math.inf}, {"condition": np.float64(-np.inf)}]}
    text = json_text(document)
    parsed = json.loads(text, parse_constant=lambda token: pytest.fail(f"bare {token}"))
    assert parsed["fit_percent"] == {"theta": None, "alpha": 97.5}
    assert parsed["logs"] == [{"condition": None}, {"condition": None}]
    assert parsed["non_finite"] == {"fit_percent.theta": "nan", "logs[0].condition": "inf",
                                    "logs[1].condition": "-inf"}
    assert "non_finite" not in json.loads(json_text({"a": 1.0}))


def test_a_fit_with_an_unidentifiable_parameter_writes_strict_json(tmp_path, monkeypatch,
                                                                    capsys):
    """m acts only through gravity, which the horizontal rig lacks: its Jacobian column is
    zero and the condition number infinite, once written as a bare ``Infinity``. The seeded
    starts end anywhere in m at the same loss, so the fit is suspect (exit status 3) and says
    the answer hangs on the start."""
    monkeypatch.chdir(tmp_path)
    _small(tmp_path)
    assert main(["fit", "log.csv", "--init", "quanser2010", "--free", "Ks,Jl,m",
                 "--out", "out"]) == 3
    capsys.readouterr()
    text = (tmp_path / "out" / "result.json").read_text()
    document = json.loads(text, parse_constant=lambda token: pytest.fail(f"bare {token}"))
    assert document["identifiability"]["condition_number"] is None
    assert document["non_finite"]["identifiability.condition_number"] == "inf"
    assert document["verdict"] == "suspect"
    assert any("hangs on the start" in r and "m " in r for r in document["suspect_reasons"])


@pytest.fixture(scope="module")
def pem_fit():
    """A prediction-error fit of a closed-loop log (the audit's pemfixture, 1500 samples)."""
    jax = pytest.importorskip("jax")
    jax.config.update("jax_enable_x64", True)
    n = 3000
    reference = np.radians(20) * np.sign(np.sin(np.pi * np.arange(n) * 0.002 + 1e-9))
    log = control.closed_loop_log(Q, control.lqr(Q), reference, torque_noise=0.03,
                                  quantize=4096)
    half = n // 2
    first = sysid.Experiment(t=log.t[:half], u=log.u[:half], theta=log.theta[:half],
                             alpha=log.alpha[:half], dt=log.dt)
    second = sysid.Experiment(t=log.t[half:] - log.t[half], u=log.u[half:],
                              theta=log.theta[half:], alpha=log.alpha[half:], dt=log.dt)
    result = sysid.fit(first, Q.replace(Ks=1.0, Jl=0.0022), criterion="pem")
    return first, second, result


def test_cmp09_horizon_1_gives_the_fits_one_step_fit_on_the_fitted_record(pem_fit):
    first, _, result = pem_fit
    comparison = sysid.compare(first, result.params, horizon=1,
                               predictor_gain=result.predictor_gain)
    fitted = result.prediction_fit_percent[0]
    for channel in ("theta", "alpha"):  # to the fit's own stopping tolerance in x0 …
        assert comparison.prediction_fit_percent[0][channel] == pytest.approx(
            fitted[channel], abs=1e-4)
    y = np.stack([first.theta, first.alpha])
    start = sysid.prediction.predictor_x0(result.params, first.u, y, dt=first.dt,
                                          predictor_gain=result.predictor_gain,
                                          x0=comparison.x0[0])
    weight = 1 / y.std(axis=1)[:, None]

    def loss(x0):
        predicted = sysid.prediction.predict(result.params, first.u, y, dt=first.dt,
                                             predictor_gain=result.predictor_gain,
                                             horizon=1, x0=x0)
        return float(np.sum(((predicted.T - y) * weight) ** 2))

    # … which is all that separates the two: compare's start meets the fit's criterion at
    # least as well as the fit's own x0
    assert loss(start) <= loss(np.asarray(result.x0[0])) * (1 + 1e-12)
    # the output-error start (what compare used before) does not give the fit's FIT
    from_oe = sysid.prediction.predict(result.params, first.u, y, dt=first.dt, horizon=1,
                                       x0=comparison.x0[0],
                                       predictor_gain=result.predictor_gain)
    assert max(abs(sysid.fit_percent(y[i], from_oe[:, i]) - fitted[c])
               for i, c in enumerate(("theta", "alpha"))) > 1e-3


def test_cmp09_on_another_record_the_start_minimises_the_one_step_errors(pem_fit):
    _, second, result = pem_fit
    gain = np.asarray(result.predictor_gain)
    y = np.stack([second.theta, second.alpha])
    oe_x0 = sysid.compare(second, result.params).x0[0]
    start = sysid.prediction.predictor_x0(result.params, second.u, y, dt=second.dt,
                                          predictor_gain=gain, x0=oe_x0)
    weight = 1 / y.std(axis=1)[:, None]

    def loss(x0):
        predicted = sysid.prediction.predict(result.params, second.u, y, dt=second.dt,
                                             predictor_gain=gain, horizon=1, x0=x0)
        return float(np.sum(((predicted.T - y) * weight) ** 2))

    best = loss(start)
    assert best <= loss(oe_x0)
    for k in range(4):  # a minimum: every state moved either way raises the loss
        for sign in (-1, 1):
            assert loss(start + sign * 1e-3 * np.eye(4)[k]) > best


# --- CER13: a multi-process certify whose peer never comes ----------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cer13_a_peer_that_never_joins_ends_in_one_line_after_the_join_timeout(tmp_path):
    design = tmp_path / "design.json"
    design.write_text(json.dumps({"K": [1.0, -1.0, 0.1, 0.1], "dt": 0.002, "vmax": 10.0,
                                  "shaper": None, "step_deg": 20.0}))
    env = dict(os.environ, JAX_PLATFORMS="cpu", SYSID_NO_CACHE="1")
    done = subprocess.run(
        [sys.executable, "-m", "sysid.cli", "certify", "--tune", str(design), "--params",
         "quanser2010", "--vary", "Ks=0.8:1.2", "--n", "8", "--coordinator",
         f"127.0.0.1:{_free_port()}", "--num-processes", "2", "--process-id", "0",
         "--join-timeout", "2", "--json", str(tmp_path / "c.json")],
        env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 2, done.stderr  # the one progress line, then the one error line
    assert "waiting up to 2 s" in lines[0]
    assert lines[1].startswith("sysid certify: error: cannot join the processes")
    assert "--join-timeout 2 s" in lines[1]
    assert "Traceback" not in done.stderr and "Check failure" not in done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["design.json"]


# --- API05, API09 ----------------------------------------------------------------------------


def test_api05_a_dict_where_params_go_is_a_sysid_error_naming_the_argument():
    log = sysid.load_experiment(shipped_log("quanser2010_prbs.csv"))
    values = Q.to_dict()
    calls = {"init": lambda: sysid.fit(log, values),
             "init[1]": lambda: sysid.fit_batch(log, [Q, values]),
             "params": lambda: sysid.simulate(values, log.u[:10], dt=log.dt)}
    calls["params "] = lambda: sysid.compare(log, values)
    for argument, call in calls.items():
        with pytest.raises(sysid.ParamsError, match="from_dict") as caught:
            call()
        assert caught.value.argument == argument.strip()
        assert f"{argument.strip()} must be a sysid.Params, got a dict" in str(caught.value)


def test_api09_sysid_rig_is_reachable_as_the_readme_names_it():
    done = subprocess.run([sys.executable, "-c", "import sysid; print(sysid.rig.from_rig)"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "function from_rig" in done.stdout
