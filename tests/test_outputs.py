"""Outputs are never lost: manifests, --force, crash-safe swaps, locks, interrupts.

The swap is tested by fault injection: a hook raises (as Ctrl-C would) or a forked child dies
with ``os._exit`` (as SIGKILL would) between the steps, over seeded random trials, on both the
atomic ``RENAME_EXCHANGE`` path and the two-rename fallback; afterwards the target must be the
complete previous output or the complete new one. The signal and concurrency cases run the
real command in subprocesses.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sysid import outputs
from sysid.cli import main
from sysid.data import shipped_log
from sysid.errors import OutputError

PRBS = shipped_log("quanser2010_prbs.csv")


class Fault(BaseException):
    """Raised by a hook, like a KeyboardInterrupt that cleanup code must survive."""


def _version(tag: str) -> dict[str, str]:
    files = {"result.json": json.dumps({"version": tag}), "note.txt": f"{tag}\n"}
    if tag == "new":
        files["extra.txt"] = "only in the new version\n"
    return files


def _fill(tag: str):
    def fill(folder: Path) -> None:
        for name, text in _version(tag).items():
            (folder / name).write_text(text)
    return fill


def _is_complete(path: Path, tag: str) -> bool:
    """``path`` holds exactly version ``tag`` with its manifest."""
    if not path.is_dir():
        return False
    expected = _version(tag)
    names = sorted(p.name for p in path.iterdir())
    if names != sorted([*expected, outputs.MANIFEST]):
        return False
    manifest = outputs.read_manifest(path)
    if manifest is None or sorted(manifest["files"]) != sorted(expected):
        return False
    return all((path / name).read_text() == text for name, text in expected.items())


def _leftovers(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}."))


def _write(out: Path, tag: str, *, force: bool, hook=outputs._no_hook) -> None:
    with outputs.plan_folder(out, force=force, command="test") as target:
        target.commit(_fill(tag), hook=hook)


def _exchange_works(folder: Path) -> bool:
    (folder / "x").mkdir()
    (folder / "y").mkdir()
    try:
        return outputs._rename2(folder / "x", folder / "y", outputs._RENAME_EXCHANGE)
    finally:
        shutil.rmtree(folder / "x")
        shutil.rmtree(folder / "y")


@pytest.fixture(params=["exchange", "two renames"])
def swap_path(request, monkeypatch, tmp_path):
    if request.param == "two renames":
        real = outputs._rename2
        monkeypatch.setattr(outputs, "_rename2", lambda source, target, flags: (
            False if flags == outputs._RENAME_EXCHANGE else real(source, target, flags)))
    elif not _exchange_works(tmp_path):
        pytest.skip("this file system has no renameat2(RENAME_EXCHANGE)")
    return request.param


SWAP_STEPS = {("exchange", True): ("filled", "manifest", "exchanged"),
              ("two renames", True): ("filled", "manifest", "old-moved", "installed"),
              ("exchange", False): ("filled", "manifest", "install"),
              ("two renames", False): ("filled", "manifest", "install")}


def test_a_folder_is_written_with_its_manifest_and_replaced_only_when_unchanged(tmp_path):
    out = tmp_path / "out"
    _write(out, "old", force=False)
    assert _is_complete(out, "old") and _leftovers(tmp_path, "out") == []
    with pytest.raises(OutputError, match="folder exists"):
        outputs.plan_folder(out, force=False, command="test")
    _write(out, "new", force=True)
    assert _is_complete(out, "new") and _leftovers(tmp_path, "out") == []
    (out / "note.txt").write_text("edited by hand\n")
    with pytest.raises(OutputError, match="changed since sysid wrote it"):
        outputs.plan_folder(out, force=True, command="test")
    (out / "note.txt").write_text("new\n")
    (out / "mine.txt").write_text("the user's\n")
    with pytest.raises(OutputError, match="mine.txt was not written by sysid"):
        outputs.plan_folder(out, force=True, command="test")
    assert (out / "mine.txt").read_text() == "the user's\n"


def test_a_second_plan_of_a_locked_target_fails_at_once(tmp_path):
    out = tmp_path / "out"
    with outputs.plan_folder(out, force=False, command="test"):
        with pytest.raises(OutputError, match="another sysid run is writing it"):
            outputs.plan_folder(out, force=False, command="test")
    with outputs.plan_folder(out, force=False, command="test"):  # released: plans again
        pass
    assert list(tmp_path.iterdir()) == []  # the lock file goes with the lock


@pytest.mark.parametrize("seed", range(12))
def test_an_interrupted_swap_leaves_the_previous_or_the_new_output(seed, tmp_path, swap_path):
    rng = np.random.default_rng(seed)
    out = tmp_path / "out"
    previous = bool(rng.integers(2))
    if previous:
        _write(out, "old", force=False)
    fault_at = str(rng.choice(SWAP_STEPS[swap_path, previous]))

    def hook(step):
        if step == fault_at:
            raise Fault(step)

    with pytest.raises(Fault):
        _write(out, "new", force=True, hook=hook)
    # right after the fault: cleanup ran, and the target is one complete version
    versions = [tag for tag in ("old", "new") if _is_complete(out, tag)]
    if fault_at in ("filled", "manifest", "install"):
        assert versions == (["old"] if previous else []), fault_at
        if not previous:
            assert not out.exists()
    else:
        assert versions in (["old"], ["new"]), fault_at
    assert _leftovers(tmp_path, "out") == []


# the forked children only rename and write files, then os._exit: JAX's threads are not used
FORK_IS_SAFE_HERE = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")


@FORK_IS_SAFE_HERE
@pytest.mark.parametrize("seed", range(12))
def test_a_killed_swap_leaves_the_previous_or_the_new_output(seed, tmp_path, swap_path):
    rng = np.random.default_rng(100 + seed)
    out = tmp_path / "out"
    _write(out, "old", force=False)
    kill_at = str(rng.choice(SWAP_STEPS[swap_path, True]))

    def hook(step):
        if step == kill_at:
            os._exit(137)  # no cleanup at all, as after SIGKILL

    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            _write(out, "new", force=True, hook=hook)
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 137
    if swap_path == "exchange" or kill_at != "old-moved":
        # at every instant the target was one complete version
        assert _is_complete(out, "old") or _is_complete(out, "new"), kill_at
    # the next run mends what the kill left: a complete version and no litter
    with outputs.plan_folder(out, force=True, command="test"):
        pass
    assert _is_complete(out, "old") or _is_complete(out, "new"), kill_at
    if kill_at in ("filled", "manifest"):
        assert _is_complete(out, "old")
    assert _leftovers(tmp_path, "out") == []


@pytest.mark.parametrize("step", ["exchanged", "old-moved", "installed"])
def test_a_signal_during_the_swap_arrives_once_it_is_complete(step, tmp_path, monkeypatch):
    # Python's own Ctrl-C handler, whatever this process inherited (a job started in the
    # background by a shell ignores SIGINT, and the deferred signal is then rightly dropped)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _signal_during_the_swap(step, tmp_path, monkeypatch)
    finally:
        signal.signal(signal.SIGINT, previous)


def _signal_during_the_swap(step, tmp_path, monkeypatch):
    if step != "exchanged":
        real = outputs._rename2
        monkeypatch.setattr(outputs, "_rename2", lambda source, target, flags: (
            False if flags == outputs._RENAME_EXCHANGE else real(source, target, flags)))
    elif not _exchange_works(tmp_path):
        pytest.skip("this file system has no renameat2(RENAME_EXCHANGE)")
    out = tmp_path / "out"
    _write(out, "old", force=False)
    target = outputs.plan_folder(out, force=True, command="test")

    def hook(name):
        if name == step:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        target.commit(_fill("new"), hook=hook)
    assert target.committed  # the Ctrl-C came after the swap, not in its middle
    assert _is_complete(out, "new") and _leftovers(tmp_path, "out") == []


def test_files_are_replaced_only_when_sysid_wrote_them(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("the user's\n")
    targets = outputs.FileTargets("test")
    with pytest.raises(OutputError, match="was not written by sysid"):
        outputs.plan_file(targets, path, force=True, label="--json a.json")
    path.unlink()
    for text in ("one", "two"):
        with outputs.FileTargets("test") as targets:
            planned = outputs.plan_file(targets, path, force=True, label="--json a.json")
            targets.commit({planned: lambda tmp, text=text: tmp.write_text(text)})
        assert path.read_text() == text
    manifest = outputs.read_manifest(tmp_path)
    assert manifest["kind"] == "files" and list(manifest["files"]) == ["a.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [outputs.MANIFEST, "a.json"]


@FORK_IS_SAFE_HERE
def test_a_killed_multi_file_write_leaves_whole_files_and_no_litter(tmp_path):
    first, second = tmp_path / "log.csv", tmp_path / "log.csv.json"
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            with outputs.FileTargets("test") as targets:
                for path in (first, second):
                    outputs.plan_file(targets, path, force=False, label=str(path))
                targets.commit({first: lambda tmp: tmp.write_text("csv"),
                                second: lambda tmp: tmp.write_text("json")},
                               hook=lambda step: step == "wrote log.csv.json" and os._exit(137))
        finally:
            os._exit(0)
    os.waitpid(pid, 0)
    assert not first.exists() and not second.exists()  # killed before any rename
    with outputs.FileTargets("test") as targets:  # the next plan removes the temporaries
        for path in (first, second):
            outputs.plan_file(targets, path, force=False, label=str(path))
    assert list(tmp_path.iterdir()) == []


# --- the command: --force on a real fit folder ------------------------------------------------


@pytest.fixture(scope="module")
def fitted_folder(tmp_path_factory):
    """One fit of a 300-sample log into ``out`` (shared; copied by each test)."""
    folder = tmp_path_factory.mktemp("fit")
    lines = PRBS.read_text().splitlines()[:301]
    (folder / "log.csv").write_text("\n".join(lines) + "\n")
    status = main(["fit", str(folder / "log.csv"), "--init", "quanser2010", "--set", "Ks=0.9",
                   "--out", str(folder / "out")])
    assert status == 0
    return folder


def test_fit_force_replaces_its_own_folder_and_refuses_a_changed_one(fitted_folder, tmp_path,
                                                                     capsys):
    folder = tmp_path / "case"
    shutil.copytree(fitted_folder, folder)
    out = folder / "out"
    assert sorted(p.name for p in out.iterdir()) == [outputs.MANIFEST, "fit.png", "params.json",
                                                     "result.json"]
    args = ["fit", str(folder / "log.csv"), "--init", "quanser2010", "--set", "Ks=1.1",
            "--out", str(out), "--force"]
    assert main(args) == 0
    assert json.loads((out / "result.json").read_text())["verdict"] == "ok"
    capsys.readouterr()
    (out / "notes.txt").write_text("mine\n")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "notes.txt was not written by sysid" in err and len(err.splitlines()) == 1
    assert (out / "notes.txt").read_text() == "mine\n"


def test_a_suspect_fit_is_written_with_its_reasons_and_exit_status_3(tmp_path, capsys):
    """Audit G27/P08: a start 100x off 'converged' to Jl = 8e7 kg m^2 with FIT 2 %, exit 0."""
    lines = PRBS.read_text().splitlines()[:1001]
    (tmp_path / "short.csv").write_text("\n".join(lines) + "\n")
    status = main(["fit", str(tmp_path / "short.csv"), "--init", "quanser2010", "--set",
                   "Ks=0.01248497532,Jl=0.1900211,Km=0.7678,Kt=0.00007683",
                   "--out", str(tmp_path / "o")])
    printed = capsys.readouterr().out
    assert status == 3
    assert "verdict: SUSPECT" in printed.splitlines()[-1]
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    assert result["verdict"] == "suspect"
    reasons = " | ".join(result["suspect_reasons"])
    assert "FIT of theta" in reasons and "Jl" in reasons and "physical range" in reasons


# --- real processes: signals and concurrency --------------------------------------------------


def _sysid(*args, cwd):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-m", "_sysid_launch", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(process, text: str, timeout: float = 120.0) -> str:
    """Read stdout lines until one contains ``text``."""
    deadline = time.monotonic() + timeout
    seen = ""
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        seen += line
        if text in line:
            return seen
    raise AssertionError(f"never printed {text!r}: {seen!r}")


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def slow_fit_folder(tmp_path_factory):
    """A folder with the full PRBS log and a previous fit output ``out`` of it."""
    folder = tmp_path_factory.mktemp("slow")
    shutil.copy(PRBS, folder / "log.csv")
    lines = PRBS.read_text().splitlines()[:301]
    (folder / "small.csv").write_text("\n".join(lines) + "\n")
    assert main(["fit", str(folder / "small.csv"), "--init", "quanser2010",
                 "--out", str(folder / "out")]) == 0
    return folder


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_mid_fit_ends_in_one_line_and_keeps_the_previous_output(
        signum, status, slow_fit_folder, tmp_path):
    folder = tmp_path / "case"
    shutil.copytree(slow_fit_folder, folder)
    before = _snapshot(folder)
    process = _sysid("fit", "log.csv", "--init", "quanser2010", "--set", "Ks=0.7,Jl=0.003",
                     "--method", "ode", "--out", "out", "--force", cwd=folder)
    _wait_for(process, "fitting")
    time.sleep(1.0)
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    lines = [line for line in err.splitlines() if not line.startswith("  ")]  # progress
    assert process.returncode == status, err
    assert lines == ["sysid fit: error: interrupted; the previous output is unchanged"], err
    assert "Traceback" not in err
    assert _snapshot(folder) == before


def test_two_runs_into_one_output_the_second_fails_before_computing(slow_fit_folder, tmp_path):
    folder = tmp_path / "case"
    folder.mkdir()
    shutil.copy(slow_fit_folder / "small.csv", folder / "a.csv")
    shutil.copy(slow_fit_folder / "small.csv", folder / "b.csv")
    first = _sysid("fit", "a.csv", "--init", "quanser2010", "--out", "out", cwd=folder)
    _wait_for(first, "fitting")  # its lock on out is held from before this line
    first.send_signal(signal.SIGSTOP)  # held mid-fit however fast this host compiles and fits
    try:
        second = _sysid("fit", "b.csv", "--init", "quanser2010", "--out", "out", cwd=folder)
        out_b, err_b = second.communicate(timeout=120)
    finally:
        first.send_signal(signal.SIGCONT)
    first.communicate(timeout=300)
    assert first.returncode == 0
    assert second.returncode == 2
    assert err_b.splitlines() == [f"sysid fit: error: --out out: another sysid run is writing "
                                  f"it (lock {Path('.out.sysid-lock')}); wait for it to finish "
                                  "or choose another output"]
    assert "fitting" not in out_b  # refused before any work
    assert json.loads((folder / "out" / "result.json").read_text())["data"] == ["a.csv"]
    assert sorted(p.name for p in folder.iterdir()) == ["a.csv", "b.csv", "out"]


def test_a_signal_during_simulate_writes_nothing(tmp_path):
    process = _sysid("simulate", "--params", "thesis_vertical", "--input", "prbs:1",
                     "--duration", "200", "--dt", "0.002", "--method", "ode", "--out",
                     "sim.csv", cwd=tmp_path)
    time.sleep(4.0)
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=120)
    if process.returncode == 0:  # pragma: no cover - finished before the signal on a fast host
        pytest.skip("the simulation finished before the signal")
    assert process.returncode == 130, err
    # "sysid:" while Python still imports, "sysid simulate:" once the command runs
    assert len(err.splitlines()) == 1, err
    assert err.startswith(("sysid: error: ", "sysid simulate: error: ")), err
    assert err.rstrip().endswith("interrupted; nothing was written"), err
    assert list(tmp_path.iterdir()) == []


def test_a_signal_raised_inside_a_gc_callback_is_dropped_silently_and_raised_again(
        capsys, monkeypatch):
    # JAX's garbage-collection callback cannot propagate the KeyboardInterrupt that the SIGINT
    # handler raises inside it; Python would print it as "Exception ignored in ...".
    from sysid.cli._common import Run

    class RaisesWhenCollected:
        def __init__(self, error):
            self.error = error

        def __del__(self):
            raise self.error

    run = Run()
    with pytest.raises(KeyboardInterrupt):
        run.on_signal(signal.SIGINT, None)
    monkeypatch.setattr(sys, "unraisablehook", run.unraisable)
    RaisesWhenCollected(KeyboardInterrupt())  # collected at once
    assert capsys.readouterr().err == ""
    with pytest.raises(KeyboardInterrupt):
        run.check_signals()
    RaisesWhenCollected(ValueError("not ours"))
    assert "not ours" in capsys.readouterr().err
