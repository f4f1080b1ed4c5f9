"""Audit 2, BIG02: a long record is scored by :func:`sysid.fit_result.free_run` in fixed
chunks carrying the state, equal to the one-shot simulation, in memory linear in N with a
small constant (the states and a few (N,) arrays)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

import sysid
from sysid import fit_result
from sysid.metrics import whiteness
from sysid.plants import get_plant


def _record(samples: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.choice([-1.0, 1.0], samples // 50 + 1), 50)[:samples]
    return u, 0.05 * rng.normal(size=(2, samples))


def test_a_record_simulated_in_chunks_equals_the_one_shot_simulation(monkeypatch):
    plant = get_plant(None)
    params = sysid.NAMED_SETS["quanser2010"].replace(delay=3, u0=0.05)
    u, noise = _record(1000)
    x0 = np.array([0.01, -0.002, 0.1, 0.0])
    direct = sysid.simulate(params, u, dt=0.002, x0=x0)  # the delay applied by simulate
    y = np.asarray(direct.y)[:, :2].T + noise
    monkeypatch.setattr(fit_result, "FREE_RUN_CHUNK", 96)  # 11 chunks, the last one short
    states, fits, white = fit_result.free_run(params, u, y, 0.002, x0, "zoh",
                                              sysid.COULOMB_SMOOTHING, plant)
    assert states.shape == (1000, 4)
    np.testing.assert_allclose(states, np.asarray(direct.x), rtol=0, atol=1e-12)
    fitted = np.asarray(direct.y)[:, :2]
    for i, channel in enumerate(("theta", "alpha")):
        spread = np.linalg.norm(y[i] - y[i].mean())
        expected = 100 * (1 - np.linalg.norm(y[i] - fitted[:, i]) / spread)
        assert abs(fits[channel] - expected) < 1e-9
        assert abs(white[channel].statistic
                   - whiteness(y[i] - fitted[:, i], lags=25).statistic) < 1e-8


_CHILD = textwrap.dedent("""
    import resource
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import sysid
    from sysid.fit_result import free_run
    from sysid.plants import get_plant
    plant, params = get_plant(None), sysid.NAMED_SETS["quanser2010"]
    peaks = []
    for samples in (300_000, 2_300_000):  # both in chunks: one compile, in the first
        u = np.sign(np.sin(np.linspace(0.0, 300.0, samples)))  # one (N,) temporary
        y = np.empty((2, samples))
        np.sin(u, out=y[0])
        np.cos(u, out=y[1])
        free_run(params, u, y, 0.002, np.zeros(4), "zoh", sysid.COULOMB_SMOOTHING, plant)
        del u, y
        peaks.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    print((peaks[1] - peaks[0]) / 2_000_000)
""")


def test_a_long_record_is_scored_in_a_few_float64_per_sample():
    child = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                           check=True, timeout=600)
    per_sample = float(child.stdout.split()[-1])
    # the inputs u and y (24 B) and the states (32 B): 61 B measured; the one-shot simulation
    # scored with (N,) outputs and residuals (before audit 2, BIG02): 120 B
    assert per_sample < 80, per_sample


def test_the_figure_outputs_are_written_over_the_states_piece_by_piece(monkeypatch):
    from sysid.cli import compare as command

    states = np.random.default_rng(1).normal(size=(1001, 4))
    rows = np.array([[1.0, 0.0, 0.0, 0.0], [0.3, -1.0, 0.0, 0.5]])
    expected = states @ rows.T
    monkeypatch.setattr(command, "_ROWS_PER_PIECE", 64)  # 16 pieces, the last one short
    kept = states.copy()
    held = [kept, kept[:, :1]]  # a view shares the buffer: it cannot be shrunk
    outputs = command._outputs_over(held, 0, rows)
    assert held[0] is None and np.shares_memory(outputs, kept)
    np.testing.assert_allclose(outputs, expected, rtol=1e-15, atol=1e-15)
    listed = [states]
    del states  # the list holds the only reference: the buffer shrinks to the outputs
    outputs = command._outputs_over(listed, 0, rows)
    assert listed == [None] and outputs.shape == (1001, 2) and outputs.flags.owndata
    np.testing.assert_allclose(outputs, expected, rtol=1e-15, atol=1e-15)


def test_a_long_line_is_drawn_as_the_envelope_of_the_whole_line(monkeypatch):
    from sysid import plots

    t = 0.002 * np.arange(50_001)
    y = np.cumsum(np.random.default_rng(2).normal(size=t.size))
    starts = np.linspace(0, t.size, plots.PLOT_BINS, endpoint=False).astype(int)
    monkeypatch.setattr(plots, "_BINS_PER_PIECE", 7)
    drawn_t, drawn_y = plots._envelope(t, lambda a, b: y[a:b])
    np.testing.assert_array_equal(drawn_t, np.repeat(t[starts], 2))
    np.testing.assert_array_equal(drawn_y[0::2], np.minimum.reduceat(y, starts))
    np.testing.assert_array_equal(drawn_y[1::2], np.maximum.reduceat(y, starts))
