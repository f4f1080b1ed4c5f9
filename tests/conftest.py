"""Test configuration: float64 on, as identification needs (the library never flips it), and
one persistent XLA compilation cache for the whole session.

The cache lives in a temporary folder made for this session and removed after it. It is set
through the environment before JAX is imported, so the pytest-xdist workers (started after
this file is read, they inherit the environment), the notebook kernels and the ``sysid``
subprocesses the tests start share it: a function that one test, notebook or subprocess
compiled is loaded, not compiled again, by the next.
"""

import os
import shutil
import tempfile

_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="sysid-test-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

import jax  # noqa: E402  (after the cache settings, which JAX reads at import)

jax.config.update("jax_enable_x64", True)

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared")


def pytest_unconfigure(config):
    if _CACHE is not None:
        shutil.rmtree(_CACHE, ignore_errors=True)
