"""Test configuration: float64 on, as identification needs (the library never flips it), and
one persistent XLA compilation cache for the whole session, and the longest test files first.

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


# The files that take longest (seconds of the 2-core VM, measured 2026-12-16), started first:
# pytest-xdist's ``--dist loadfile`` hands files to workers in collection order, so a long
# file collected last would run alone at the end while the other worker sits idle.
LONGEST_FIRST = ("test_notebooks.py", "test_simulate.py", "test_control.py",
                 "test_identify.py", "test_plants.py", "test_select.py", "test_shaping.py",
                 "test_real_flexlink.py", "test_covariance.py", "test_outputs.py",
                 "test_analysis.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within


def pytest_unconfigure(config):
    if _CACHE is not None:
        shutil.rmtree(_CACHE, ignore_errors=True)
