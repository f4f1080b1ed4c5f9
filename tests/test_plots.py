"""sysid.plots: the trajectory figure, and matplotlib staying out of the core import."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import sysid
from sysid.plots import plot_trajectory


def test_plot_trajectory_writes_a_png(tmp_path):
    params = sysid.load_params("quanser2010")
    traj = sysid.simulate(params, np.ones(1001), dt=0.002)
    path = tmp_path / "step.figure"  # written as PNG whatever the extension
    plot_trajectory(traj, path, title="step")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_trajectory_rejects_a_batch(tmp_path):
    params = sysid.load_params("quanser2010")
    traj = sysid.simulate(params, np.ones((2, 1001)), dt=0.002)
    with pytest.raises(ValueError, match="unbatched trajectory"):
        plot_trajectory(traj, tmp_path / "batch.png")
    assert not (tmp_path / "batch.png").exists()


def test_core_and_cli_import_without_matplotlib_or_global_side_effects():
    code = ("import sys, jax, sysid, sysid.signals, sysid.cli; "
            "assert not any(m.startswith('matplotlib') for m in sys.modules), 'matplotlib'; "
            "assert not jax.config.jax_enable_x64, 'import sysid enabled float64'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_bode_with_a_measured_response_and_pole_zero_map(tmp_path):
    from sysid import analysis
    from sysid.plots import plot_bode, plot_pole_zero

    params = sysid.load_params("quanser2010")
    u = sysid.signals.prbs(4096, 0.002, seed=1)
    traj = sysid.simulate(params, u, dt=0.002)
    measured = analysis.empirical_frequency_response(traj, segment_length=1024)
    model = analysis.frequency_response(params, 2 * np.pi * measured.frequency_hz, dt=0.002)
    plot_bode({"model": model}, tmp_path / "bode.png", measured=measured, title="t")
    plot_pole_zero(sysid.modes(params).poles, analysis.zeros(params), tmp_path / "pz.png")
    for name in ("bode.png", "pz.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
