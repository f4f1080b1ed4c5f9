"""The ``sysid`` command's persistent XLA compilation cache.

Every command is a fresh process, and most of a cold command's time is XLA compiling the
same kernels as last time (a fit of the shipped PRBS log: 4.0 s compiling, 1.0 s with the
cache, ``../shared/NOTES.md``). So the command keeps JAX's persistent compilation cache in
the user's cache directory: ``$SYSID_CACHE_DIR`` if set; else ``$XDG_CACHE_HOME/sysid``
(``~/.cache/sysid`` where that is unset) on Linux and other Unix systems,
``~/Library/Caches/sysid`` on macOS and ``%LOCALAPPDATA%\\sysid\\cache`` on Windows.

The fit's and the simulation's traced programs are kept beside it, under ``exported/``
(:mod:`sysid._export`), so that a new process does not trace them again either.

It is off with ``--no-cache`` or ``SYSID_NO_CACHE=1``. A cache directory the caller chose for
JAX itself (``JAX_COMPILATION_CACHE_DIR``, or ``jax.config`` when :func:`sysid.cli.main` is
called in-process) is used instead, with its settings. JAX creates the directory at the first
compile, so a command refused for bad input creates nothing; least recently used entries are
removed past :data:`MAX_CACHE_BYTES`. A cache that cannot be written costs only speed: the
command runs without it, and JAX's warnings about cache entries are silenced.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Mapping
from pathlib import Path

import jax

DISABLE_ENV = "SYSID_NO_CACHE"
"""Set to anything but ``""``, ``0``, ``false`` or ``no`` to run without the cache."""

DIRECTORY_ENV = "SYSID_CACHE_DIR"
"""Where the cache lives, overriding the platform's user cache directory."""

MAX_CACHE_BYTES = 256 * 2 ** 20
"""The cache's size limit (a fit's kernels take about 0.4 MB)."""


def cache_directory(environ: Mapping[str, str] = os.environ) -> Path:
    """The directory the command's cache uses (not created here)."""
    chosen = environ.get(DIRECTORY_ENV, "")
    if chosen:
        return Path(chosen).expanduser()
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "sysid"
    if os.name == "nt" and environ.get("LOCALAPPDATA"):
        return Path(environ["LOCALAPPDATA"]) / "sysid" / "cache"
    base = environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".cache"
    return root / "sysid"


def cache_disabled(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether ``SYSID_NO_CACHE`` asks for no cache."""
    return environ.get(DISABLE_ENV, "").strip().lower() not in ("", "0", "false", "no")


def enable_compilation_cache(*, disabled: bool = False,
                             environ: Mapping[str, str] = os.environ) -> str | None:
    """Point JAX's persistent compilation cache at :func:`cache_directory`, caching every
    kernel however quick to compile; returns the directory in use, or None when off."""
    if disabled or cache_disabled(environ):
        return None
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return str(configured)
    try:
        directory = cache_directory(environ)
    except RuntimeError:  # no home directory to put it in
        return None
    existing = directory
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not (existing.is_dir() and os.access(existing, os.W_OK | os.X_OK)):
        return None  # somewhere it cannot be written: run without it
    # A cache entry that cannot be read or written costs a compile, not the command's line.
    warnings.filterwarnings("ignore", message=".*persistent compilation cache.*",
                            category=UserWarning)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    from .. import _export

    _export.set_directory(directory / "exported")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", MAX_CACHE_BYTES)
    return str(directory)
