"""The ``sysid`` command's persistent compilation cache (sysid.cli._cache)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sysid.cli._cache import cache_directory, cache_disabled


def test_cache_directory_follows_the_platform_conventions(monkeypatch):
    home = Path.home()
    assert cache_directory({"SYSID_CACHE_DIR": "/data/c"}) == Path("/data/c")
    if sys.platform.startswith("linux"):
        assert cache_directory({}) == home / ".cache" / "sysid"
        assert cache_directory({"XDG_CACHE_HOME": "/x/cache"}) == Path("/x/cache/sysid")
        # the XDG specification ignores a relative path
        assert cache_directory({"XDG_CACHE_HOME": "rel"}) == home / ".cache" / "sysid"
    for off in ("1", "yes", "true"):
        assert cache_disabled({"SYSID_NO_CACHE": off})
    for on in ("", "0", "false", "no"):
        assert not cache_disabled({"SYSID_NO_CACHE": on})
    assert not cache_disabled({})


def _command(args, cache: Path, cwd: Path, **extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}  # no test cache
    env.update(SYSID_CACHE_DIR=str(cache), **extra)
    return subprocess.run([sys.executable, "-m", "sysid.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


SIMULATE = ["simulate", "--params", "quanser2010", "--input", "step:1", "--duration", "0.5",
            "--dt", "0.002"]


@pytest.mark.parametrize("off", ["flag", "environment"])
def test_no_cache_writes_no_cache(tmp_path, off):
    cache = tmp_path / "cache"
    args = SIMULATE + ["--out", "a.csv"] + (["--no-cache"] if off == "flag" else [])
    done = _command(args, cache, tmp_path, **({"SYSID_NO_CACHE": "1"} if off != "flag" else {}))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "a.csv").is_file() and not cache.exists()


def test_a_repeated_command_loads_its_kernels_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    refused = _command(SIMULATE + ["--out", "a.csv", "--dt", "-1"], cache, tmp_path)
    assert refused.returncode == 2 and not cache.exists()  # bad input creates nothing
    first = _command(SIMULATE + ["--out", "a.csv"], cache, tmp_path)
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "the first run cached nothing"
    second = _command(SIMULATE + ["--out", "b.csv"], cache, tmp_path,
                      JAX_EXPLAIN_CACHE_MISSES="1")
    assert second.returncode == 0, second.stderr
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert sorted(p.name for p in cache.iterdir()) == entries  # all hits: nothing new


def test_an_unwritable_cache_costs_only_speed(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere")
        done = _command(SIMULATE + ["--out", "a.csv"], locked / "cache", tmp_path)
    finally:
        locked.chmod(0o700)
    assert done.returncode == 0 and done.stderr == ""
    assert not (locked / "cache").exists()
