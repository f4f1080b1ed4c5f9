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


def test_a_repeated_fit_loads_its_traced_programs(tmp_path):
    cache = tmp_path / "cache"
    log = Path(__file__).parents[1] / "data" / "quanser2010_prbs.csv"
    args = ["fit", str(log), "--init", "quanser2010", "--set", "Ks=0.8,Jl=0.0025"]
    first = _command(args + ["--out", "a"], cache, tmp_path)
    assert first.returncode == 0, first.stderr
    exported = sorted(p.name for p in (cache / "exported").iterdir())
    assert any(name.startswith("linearize-") for name in exported), exported
    second = _command(args + ["--out", "b"], cache, tmp_path)
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in (cache / "exported").iterdir()) == exported
    assert (tmp_path / "a" / "result.json").read_text() == \
        (tmp_path / "b" / "result.json").read_text()


def test_an_exported_program_gives_the_direct_answer(tmp_path):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sysid import _export

    @jax.jit
    def scaled(x, params, *, power):
        return jnp.sum(x ** power) * params["k"], x[::2]

    x = jnp.linspace(0.0, 1.0, 9)
    params = {"k": np.float64(3.0)}
    direct = scaled(x, params, power=3)
    _export.set_directory(tmp_path)
    try:
        first = _export.call(scaled, {"power": 3}, x, params)
        _export._LOADED.clear()  # as a new process: read back from the file
        again = _export.call(scaled, {"power": 3}, x, params)
        assert len(list(tmp_path.iterdir())) == 1
        def host(x):  # a host callback cannot be exported: called directly instead
            return jax.pure_callback(lambda v: np.asarray(v) * 2, x, x)
        fallback = _export.call(jax.jit(host), {}, x)
        assert len(list(tmp_path.iterdir())) == 1  # nothing was exported for it
    finally:
        _export.set_directory(None)
        _export._LOADED.clear()
    for got in (first, again):
        assert float(got[0]) == float(direct[0])
        assert np.array_equal(np.asarray(got[1]), np.asarray(direct[1]))
    assert np.array_equal(np.asarray(fallback), 2 * np.asarray(x))
