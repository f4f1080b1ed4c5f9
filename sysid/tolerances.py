"""Solver tolerances: one immutable record, shared by every layer that integrates the
nonlinear model (``simulate``, the fit, the closed loop).

A layer takes its ``rtol``/``atol``/``max_steps`` (and, for a sampled loop, ``substeps``)
keyword defaults from one of the records here, so a default changes in one place; a caller
overrides any of them per call as before, or builds its own with
``dataclasses.replace(DEFAULT_TOLERANCES, rtol=1e-9)``.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Tolerances:
    """Tolerances of an ODE solve.

    - ``rtol`` (1) and ``atol`` (state units: rad, rad/s) — the error a step may make,
      |err_i| ≤ atol + rtol·|x_i| (an RMS norm over the components);
    - ``max_steps`` — the most adaptive steps per sample before the solve is declared failed;
    - ``substeps`` — for a fixed-step integrator inside a sampled loop: equal Tsit5 steps
      per sample, each error estimate checked against rtol/atol; None: one, falling back to
      the adaptive solver (at most ``max_steps`` steps per sample) where a step misses.
    """

    rtol: float = 1e-7
    atol: float = 1e-9
    max_steps: int = 256
    substeps: int | None = None

    def __post_init__(self):
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and not isinstance(value, bool)
                    and value > 0):
                raise ValueError(f"Tolerances: {name} must be a positive number, got {value!r}")
        if isinstance(self.max_steps, bool) or not (isinstance(self.max_steps, int)
                                                    and self.max_steps >= 1):
            raise ValueError(f"Tolerances: max_steps must be an integer >= 1, got "
                             f"{self.max_steps!r}")
        if self.substeps is not None and (isinstance(self.substeps, bool) or not (
                isinstance(self.substeps, int) and self.substeps >= 0)):
            raise ValueError(f"Tolerances: substeps must be an integer >= 0 or None, got "
                             f"{self.substeps!r}")


DEFAULT_TOLERANCES = Tolerances()
"""Open-loop simulation and the fit: rtol 1e-7, atol 1e-9, at most 256 steps per sample."""

LOOP_TOLERANCES = Tolerances(rtol=1e-6, atol=1e-9, max_steps=4096)
"""The sampled closed loop (:func:`sysid.control.closed_loop`, :func:`sysid.control.tune`):
rtol 1e-6, atol 1e-9, one checked Tsit5 step per sample with the adaptive fallback (at most
4096 steps per sample: a stiff smoothed Coulomb hub under a high-gain loop needs many)."""
