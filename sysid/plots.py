"""Figures of simulated or logged records (matplotlib; kept out of the core package import).

Uses matplotlib's object API (`matplotlib.figure.Figure` rendered by Agg), so no display
and no pyplot state are involved.
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from .simulate import Trajectory


def plot_trajectory(traj: Trajectory, path: str | os.PathLike, *, title: str | None = None
                    ) -> None:
    """Write a PNG of an unbatched trajectory to ``path``.

    Three panels over t [s]: the held voltage u [V]; hub angle θ and tip angle θ + α [deg];
    deflection α [deg]. ``traj`` must have ``t`` (N,), ``u`` (N,) and ``x`` (N, 4). The file is
    written as PNG whatever the name's extension.
    """
    t = np.asarray(traj.t, dtype=float)
    u = np.asarray(traj.u, dtype=float)
    x = np.asarray(traj.x, dtype=float)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or u.shape != (n,) or x.shape != (n, 4):
        raise ValueError("plot_trajectory needs an unbatched trajectory: t (N,), u (N,), "
                         f"x (N, 4); got t {t.shape}, u {u.shape}, x {x.shape}")
    theta, alpha = np.degrees(x[:, 0]), np.degrees(x[:, 1])

    fig = Figure(figsize=(8.0, 7.0), layout="constrained")
    ax_u, ax_theta, ax_alpha = fig.subplots(3, 1, sharex=True)
    ax_u.step(t, u, where="post", color="tab:gray")  # u_k is held on [t_k, t_k+1)
    ax_u.set_ylabel("voltage u [V]")
    ax_theta.plot(t, theta, label="hub θ")
    ax_theta.plot(t, theta + alpha, label="tip θ + α")
    ax_theta.set_ylabel("angle [deg]")
    ax_theta.legend(loc="best")
    ax_alpha.plot(t, alpha, color="tab:red")
    ax_alpha.set_ylabel("deflection α [deg]")
    ax_alpha.set_xlabel("time t [s]")
    for ax in (ax_u, ax_theta, ax_alpha):
        ax.grid(True, alpha=0.3)
    if title is not None:
        fig.suptitle(title)
    fig.savefig(path, format="png", dpi=100)


def plot_fit(records, predictions, path: str | os.PathLike, *, title: str | None = None
             ) -> None:
    """Write a PNG laying fitted responses over measured ones, with residuals.

    ``records`` have ``t``, ``theta``, ``alpha`` (N,) [s, rad]; ``predictions`` are the
    matching (N, 4) simulated states. One column per record: θ measured and fitted [deg],
    α measured and fitted [deg], and both residuals [deg].
    """
    fig = Figure(figsize=(5.0 * len(records) + 1.0, 7.0), layout="constrained")
    axes = np.atleast_2d(fig.subplots(3, len(records), sharex="col", squeeze=False))
    for k, (record, x) in enumerate(zip(records, predictions, strict=True)):
        t = np.asarray(record.t)
        x = np.asarray(x)
        theta, alpha = np.degrees(np.asarray(record.theta)), np.degrees(np.asarray(record.alpha))
        ax_theta, ax_alpha, ax_res = axes[:, k]
        ax_theta.plot(t, theta, color="0.6", label="measured")
        ax_theta.plot(t, np.degrees(x[:, 0]), "--", label="fitted")
        ax_theta.set_ylabel("hub θ [deg]")
        ax_theta.legend(loc="best")
        ax_alpha.plot(t, alpha, color="0.6", label="measured")
        ax_alpha.plot(t, np.degrees(x[:, 1]), "--", color="tab:red", label="fitted")
        ax_alpha.set_ylabel("deflection α [deg]")
        ax_res.plot(t, theta - np.degrees(x[:, 0]), label="θ residual")
        ax_res.plot(t, alpha - np.degrees(x[:, 1]), color="tab:red", label="α residual")
        ax_res.set_ylabel("residual [deg]")
        ax_res.set_xlabel("time t [s]")
        ax_res.legend(loc="best")
        ax_theta.set_title(os.path.basename(str(record.metadata.get("source", f"record {k}"))))
        for ax in (ax_theta, ax_alpha, ax_res):
            ax.grid(True, alpha=0.3)
    if title is not None:
        fig.suptitle(title)
    fig.savefig(path, format="png", dpi=100)
