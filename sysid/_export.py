"""Traced and lowered programs kept across processes, for the ``sysid`` command.

JAX's persistent compilation cache keeps the compiled executables, but a new process still
traces each jitted function and lowers it to StableHLO before it can look the executable
up: for a fit of the shipped log that is 0.9 s of a 3.5 s command. :func:`call` runs a
jitted function through :mod:`jax.export` instead: the first process exports it (traced and
lowered once, for the shapes of its arguments) and writes the serialized program under
:func:`directory`; later processes read it back and only compile it, which the compilation
cache then serves. The key is the function, its static arguments, the arguments' tree
structure, shapes and dtypes, and the JAX and sysid versions.

Off unless :func:`set_directory` was called (the command does, beside its compilation
cache); the library itself never writes anything. Inside a caller's trace the function is
called directly.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

_DIRECTORY: Path | None = None
_LOADED: dict[str, Callable] = {}


def set_directory(path: str | os.PathLike | None) -> None:
    """Keep exported programs under ``path`` (None: do not)."""
    global _DIRECTORY
    _DIRECTORY = None if path is None else Path(path)


def call(function: Callable, static: Mapping[str, Any], *args: Any) -> Any:
    """``function(*args, **static)``, through an exported program when a directory is set.

    ``function`` is jitted with the names of ``static`` as static arguments; ``static``'s
    values must have a ``repr`` that names them fully (plants, tuples, numbers, strings)."""
    if _DIRECTORY is None:
        return function(*args, **static)
    leaves, tree = jax.tree.flatten(args)
    if any(isinstance(leaf, jax.core.Tracer) or (isinstance(leaf, jax.Array)
                                                  and len(leaf.sharding.device_set) > 1)
           for leaf in leaves):  # inside a trace, or spread over devices: as it is
        return function(*args, **static)
    # All on one device and committed to it: a jit of an exported program compiles again
    # for each mix of committed and uncommitted arguments.
    device = jax.devices()[0]
    leaves = [jax.device_put(leaf if isinstance(leaf, jax.Array) else np.asarray(leaf), device)
              for leaf in leaves]
    from . import __version__

    signature = repr((function.__module__, function.__qualname__, sorted(static.items()),
                      str(tree), [(leaf.shape, str(leaf.dtype)) for leaf in leaves],
                      jax.__version__, __version__, bool(jax.config.jax_enable_x64)))
    key = hashlib.sha256(signature.encode()).hexdigest()[:32]
    run = _LOADED.get(key)
    if run is None:
        try:
            run = _load_or_export(function, static, tree, leaves, key)
        except Exception:  # noqa: BLE001  (what cannot be exported is called directly)
            def run(*flat_leaves):
                return function(*jax.tree.unflatten(tree, flat_leaves), **static)
        _LOADED[key] = run
    return run(*leaves)


def _load_or_export(function, static, tree, leaves, key: str) -> Callable:
    path = _DIRECTORY / f"{function.__name__.strip('_')}-{key}.jaxexport"
    exported = None
    if path.is_file():
        try:
            exported = jax.export.deserialize(bytearray(path.read_bytes()))
        except Exception:  # noqa: BLE001  (a stale or damaged entry: export it again)
            exported = None
    if exported is None:
        def flat(*flat_leaves):
            return function(*jax.tree.unflatten(tree, flat_leaves), **static)

        exported = jax.export.export(jax.jit(flat))(
            *[jax.ShapeDtypeStruct(leaf.shape, leaf.dtype) for leaf in leaves])
        _write(path, exported.serialize())
    return jax.jit(exported.call)


def _write(path: Path, blob: bytes | bytearray) -> None:
    """Atomically, and not at all where the directory cannot be written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=".export-")
        with os.fdopen(handle, "wb") as stream:
            stream.write(bytes(blob))
        os.replace(temporary, path)
    except OSError:
        pass
