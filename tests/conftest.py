"""Test configuration: float64 on, as identification needs (the library never flips it)."""

import os

import jax

jax.config.update("jax_enable_x64", True)

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared")
