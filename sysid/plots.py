"""Figures of simulated or logged records (matplotlib; kept out of the core package import).

Uses matplotlib's object API (`matplotlib.figure.Figure` rendered by Agg), so no display
and no pyplot state are involved. Each function writes a PNG to a path or a binary file
object, at ``dpi`` dots per inch.
"""

from __future__ import annotations

import os
import textwrap

import numpy as np
from matplotlib.figure import Figure

from .simulate import Trajectory


def _title(fig: Figure, text: str, **options) -> None:
    """A figure title wrapped to the figure's width (10 characters per inch)."""
    width = max(30, int(fig.get_figwidth() * 10))
    fig.suptitle(textwrap.fill(text, width), **options)


def plot_trajectory(traj: Trajectory, path: str | os.PathLike, *, title: str | None = None,
                    dpi: int = 100) -> None:
    """Write a PNG of an unbatched trajectory to ``path``.

    Three panels over t [s]: the held voltage u [V]; hub angle θ and tip angle θ + α [deg];
    deflection α as its gauge reads it [deg]. ``traj`` must be unbatched: ``t`` (N,), ``u``
    (N,) and ``x`` (N, n) of a plant with outputs theta, alpha and tip. The file is written
    as PNG whatever the name's extension.
    """
    t = np.asarray(traj.t, dtype=float)
    u = np.asarray(traj.u, dtype=float)
    x = np.asarray(traj.x, dtype=float)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or u.shape != (n,) or x.shape[:-1] != (n,):
        raise ValueError("plot_trajectory needs an unbatched trajectory: t (N,), u (N,), "
                         f"x (N, n); got t {t.shape}, u {u.shape}, x {x.shape}")
    theta, alpha = np.degrees(np.asarray(traj.theta)), np.degrees(np.asarray(traj.alpha))
    tip = np.degrees(np.asarray(traj.tip))

    fig = Figure(figsize=(8.0, 7.0), layout="constrained")
    ax_u, ax_theta, ax_alpha = fig.subplots(3, 1, sharex=True)
    ax_u.step(t, u, where="post", color="tab:gray")  # u_k is held on [t_k, t_k+1)
    ax_u.set_ylabel("voltage u [V]")
    ax_theta.plot(t, theta, label="hub θ")
    ax_theta.plot(t, tip, label="tip")
    ax_theta.set_ylabel("angle [deg]")
    ax_theta.legend(loc="best")
    ax_alpha.plot(t, alpha, color="tab:red")
    ax_alpha.set_ylabel("deflection α [deg]")
    ax_alpha.set_xlabel("time t [s]")
    for ax in (ax_u, ax_theta, ax_alpha):
        ax.grid(True, alpha=0.3)
    if title is not None:
        _title(fig, title)
    fig.savefig(path, format="png", dpi=dpi)


PLOT_BINS = 4000
"""A line of more than twice this many points is drawn as its min/max envelope over this
many bins (a figure is some 500 pixels wide: it looks the same, and a 1e7-sample log costs
kilobytes to draw instead of gigabytes)."""


_BINS_PER_PIECE = 100
"""Bins of an envelope formed at a time: a line is computed piece by piece, never whole."""


def _envelope(t: np.ndarray, piece) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` as drawn, for the line y (N,) given by ``piece(a, b)`` = y[a:b]: unchanged
    up to 2·:data:`PLOT_BINS` points, else each bin's minimum and maximum at its first time,
    from pieces of :data:`_BINS_PER_PIECE` bins (a 1e7-sample log's lines are never formed
    whole: each would be 80 MB)."""
    n = len(t)
    if n <= 2 * PLOT_BINS:
        return t, piece(0, n)
    starts = np.linspace(0, n, PLOT_BINS, endpoint=False).astype(int)
    edges = np.append(starts, n)
    low, high = np.empty(PLOT_BINS), np.empty(PLOT_BINS)
    for i in range(0, PLOT_BINS, _BINS_PER_PIECE):
        j = min(i + _BINS_PER_PIECE, PLOT_BINS)
        y, bins = piece(edges[i], edges[j]), starts[i:j] - starts[i]
        low[i:j], high[i:j] = np.minimum.reduceat(y, bins), np.maximum.reduceat(y, bins)
    return np.repeat(t[starts], 2), np.column_stack([low, high]).ravel()


def _line(ax, t, piece, *args, **kwargs):
    """Draw the line ``piece(a, b)`` = y[a:b] over ``t`` (its :func:`_envelope`)."""
    ax.plot(*_envelope(t, piece), *args, **kwargs)


def _degrees(column: np.ndarray, minus: np.ndarray | None = None):
    """The line ``column`` [rad] in degrees, less ``minus`` [rad] in degrees, piece by piece."""
    if minus is None:
        return lambda a, b: np.degrees(column[a:b])
    return lambda a, b: np.degrees(column[a:b]) - np.degrees(minus[a:b])


def plot_fit(records, predictions, path: str | os.PathLike, *, title: str | None = None,
             dpi: int = 100, label: str = "fitted", held_out: int = 0,
             also: tuple[str, list] | None = None) -> None:
    """Write a PNG laying fitted responses over measured ones, with residuals.

    ``records`` have ``t``, ``theta``, ``alpha`` (N,) [s, rad]; ``predictions`` are the
    matching simulated (N, ≥ 2) arrays whose first two columns are θ and α as measured (the
    states of ``flexjoint``, or a plant's measured outputs), drawn as ``label``. One column
    per record: θ measured and modelled [deg], α measured and modelled [deg], and both
    residuals [deg]. The last ``held_out`` records are titled as validation records. The
    title wraps to the figure's width. ``also`` = (label, one (N, 2) array per record) draws
    a second model line, e.g. a K-step prediction next to the simulation, and its residuals.
    """
    fig = Figure(figsize=(5.0 * len(records) + 1.0, 7.0), layout="constrained")
    axes = np.atleast_2d(fig.subplots(3, len(records), sharex="col", squeeze=False))
    for k, (record, x) in enumerate(zip(records, predictions, strict=True)):
        t = np.asarray(record.t)
        x = np.asarray(x)
        theta, alpha = np.asarray(record.theta), np.asarray(record.alpha)
        ax_theta, ax_alpha, ax_res = axes[:, k]
        _line(ax_theta, t, _degrees(theta), color="0.6", label="measured")
        _line(ax_theta, t, _degrees(x[:, 0]), "--", label=label)
        ax_theta.set_ylabel("hub θ [deg]")
        ax_theta.legend(loc="best")
        _line(ax_alpha, t, _degrees(alpha), color="0.6", label="measured")
        _line(ax_alpha, t, _degrees(x[:, 1]), "--", color="tab:red", label=label)
        ax_alpha.set_ylabel("deflection α [deg]")
        _line(ax_res, t, _degrees(theta, x[:, 0]), label="θ residual")
        _line(ax_res, t, _degrees(alpha, x[:, 1]), color="tab:red", label="α residual")
        if also is not None:
            other_label, others = also
            other = np.asarray(others[k])
            _line(ax_theta, t, _degrees(other[:, 0]), ":", color="k", label=other_label)
            _line(ax_alpha, t, _degrees(other[:, 1]), ":", color="k", label=other_label)
            _line(ax_res, t, _degrees(theta, other[:, 0]), ":", color="tab:blue",
                  label=f"θ residual, {other_label}")
            _line(ax_res, t, _degrees(alpha, other[:, 1]), ":", color="tab:red",
                  label=f"α residual, {other_label}")
            ax_theta.legend(loc="best")
            ax_alpha.legend(loc="best")
        ax_res.set_ylabel("residual [deg]")
        ax_res.set_xlabel("time t [s]")
        ax_res.legend(loc="best")
        name = os.path.basename(str(record.metadata.get("source", f"record {k}")))
        validation = k >= len(records) - held_out
        ax_theta.set_title(f"validation: {name}" if validation else name)
        for ax in (ax_theta, ax_alpha, ax_res):
            ax.grid(True, alpha=0.3)
    if title is not None:
        _title(fig, title)
    fig.savefig(path, format="png", dpi=dpi)


def plot_candidates(records, predictions, path: str | os.PathLike, *, title: str | None = None,
                    dpi: int = 90) -> None:
    """Write a PNG of several models' open-loop predictions over measured records.

    ``predictions`` maps a label to one (N, ≥ 2) array per record whose first two columns
    are θ and α as measured [rad]. One column per record: θ [deg], α [deg], and each
    model's α residual [deg].
    """
    fig = Figure(figsize=(5.5 * len(records) + 1.0, 7.5), layout="constrained")
    axes = np.atleast_2d(fig.subplots(3, len(records), sharex="col", squeeze=False))
    for k, record in enumerate(records):
        t = np.asarray(record.t)
        theta, alpha = np.degrees(np.asarray(record.theta)), np.degrees(np.asarray(record.alpha))
        ax_theta, ax_alpha, ax_res = axes[:, k]
        ax_theta.plot(t, theta, color="0.6", lw=2.0, label="measured")
        ax_alpha.plot(t, alpha, color="0.6", lw=2.0, label="measured")
        for label, series in predictions.items():
            x = np.degrees(np.asarray(series[k]))
            ax_theta.plot(t, x[:, 0], "--", lw=1.0, label=label)
            line, = ax_alpha.plot(t, x[:, 1], "--", lw=1.0, label=label)
            ax_res.plot(t, alpha - x[:, 1], lw=0.8, color=line.get_color(), label=label)
        ax_theta.set_ylabel("hub θ [deg]")
        ax_alpha.set_ylabel("deflection α [deg]")
        ax_res.set_ylabel("α residual [deg]")
        ax_res.set_xlabel("time t [s]")
        ax_theta.legend(loc="best", fontsize="x-small")
        ax_theta.set_title(os.path.basename(str(record.metadata.get("source", f"record {k}"))),
                           fontsize="small")
        for ax in (ax_theta, ax_alpha, ax_res):
            ax.grid(True, alpha=0.3)
    if title is not None:
        _title(fig, title, fontsize="medium")
    fig.savefig(path, format="png", dpi=dpi)


_OUTPUT_LABELS = {"theta": "V → hub θ", "alpha": "V → deflection α", "tip": "V → tip θ + α"}


def plot_bode(models, path: str | os.PathLike, *, measured=None, coherence_floor: float = 0.8,
              title: str | None = None, dpi: int = 90) -> None:
    """Write a PNG Bode plot: magnitude [dB] and phase [deg] of V → θ, α and tip.

    ``models`` maps a label to a :class:`~sysid.analysis.FrequencyResponse` (unbatched);
    ``measured`` is an optional :class:`~sysid.analysis.EmpiricalFrequencyResponse` drawn
    as dots, faded where its coherence is below ``coherence_floor``, with the coherence in
    a third row.
    """
    rows = 3 if measured is not None else 2
    fig = Figure(figsize=(13.0, 2.6 * rows + 1.0), layout="constrained")
    axes = fig.subplots(rows, 3, sharex=True, squeeze=False)
    for col, name in enumerate(("theta", "alpha", "tip")):
        ax_mag, ax_phase = axes[0, col], axes[1, col]
        if measured is not None:
            k = measured.outputs.index(name)
            f = np.asarray(measured.frequency_hz)
            h = np.asarray(measured.response[:, k])
            good = np.asarray(measured.coherence[:, k]) >= coherence_floor
            for mask, alpha, label in ((good, 0.9, "measured (H1)"),
                                       (~good, 0.15, None)):
                ax_mag.semilogx(f[mask], 20 * np.log10(np.abs(h[mask])), ".", ms=3,
                                color="0.3", alpha=alpha, label=label)
                ax_phase.semilogx(f[mask], np.degrees(np.angle(h[mask])), ".", ms=3,
                                  color="0.3", alpha=alpha)
            axes[2, col].semilogx(f, measured.coherence[:, k], color="0.3")
            axes[2, col].axhline(coherence_floor, color="tab:red", lw=0.8, ls=":")
            axes[2, col].set_ylim(0, 1.05)
            axes[2, col].set_ylabel("coherence")
        for label, response in models.items():
            k = response.outputs.index(name)
            f = np.asarray(response.frequency_hz)
            ax_mag.semilogx(f, np.asarray(response.magnitude_db[:, k]), label=label)
            phase = np.asarray(response.phase_deg[:, k])
            if measured is not None:  # wrap like the measured dots
                phase = (phase + 180.0) % 360.0 - 180.0
            ax_phase.semilogx(f, phase)
        ax_mag.set_title(_OUTPUT_LABELS[name])
        ax_mag.set_ylabel("magnitude [dB rad/V]")
        ax_phase.set_ylabel("phase [deg]")
        axes[-1, col].set_xlabel("frequency [Hz]")
        for ax in axes[:, col]:
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    if title is not None:
        _title(fig, title)
    fig.savefig(path, format="png", dpi=dpi)


def plot_pole_zero(poles, zeros, path: str | os.PathLike, *, title: str | None = None,
                   dpi: int = 90) -> None:
    """Write a PNG pole-zero map: ``poles`` (n,) complex as crosses, ``zeros`` a dict output
    name → complex array as circles, one colour per output."""
    fig = Figure(figsize=(6.5, 5.5), layout="constrained")
    ax = fig.subplots()
    poles = np.asarray(poles)
    ax.plot(poles.real, poles.imag, "x", ms=10, mew=2, color="k", label="poles")
    for (name, z), colour in zip(zeros.items(), ("tab:blue", "tab:red", "tab:green"),
                                 strict=False):
        z = np.asarray(z)
        if z.size:
            ax.plot(z.real, z.imag, "o", ms=9, mfc="none", mew=1.5, color=colour,
                    label=f"zeros of {_OUTPUT_LABELS.get(name, name)}")
    ax.axhline(0, color="0.5", lw=0.8)
    ax.axvline(0, color="0.5", lw=0.8)
    ax.set_xlabel("Re s [1/s]")
    ax.set_ylabel("Im s [rad/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    if title is not None:
        ax.set_title(title)
    fig.savefig(path, format="png", dpi=dpi)


def plot_step(response, path: str | os.PathLike, *, title: str | None = None,
              dpi: int = 90) -> None:
    """Write a PNG of a :class:`~sysid.analysis.StepResponse`: θ and tip, and α [deg], with
    each settled output's final value, settling band and settling time marked."""
    traj = response.trajectory
    t = np.asarray(traj.t)
    fig = Figure(figsize=(8.0, 6.0), layout="constrained")
    ax_angle, ax_alpha = fig.subplots(2, 1, sharex=True)
    lines = {"theta": (ax_angle, np.asarray(traj.theta), "tab:blue"),
             "tip": (ax_angle, np.asarray(traj.tip), "tab:green"),
             "alpha": (ax_alpha, np.asarray(traj.alpha), "tab:red")}
    for name, (ax, y, colour) in lines.items():
        m = response.metrics[name]
        label = _OUTPUT_LABELS[name].split("→ ")[1]
        if m.settles:
            label += f" (settles {m.settling_time:.3f} s)"
        else:
            label += " (does not settle)"
        ax.plot(t, np.degrees(y), color=colour, label=label)
        if m.settles:
            ax.axhline(np.degrees(m.final), color=colour, lw=0.6, ls=":")
            ax.axvline(m.settling_time, color=colour, lw=0.8, ls="--")
    ax_angle.set_ylabel("angle [deg]")
    ax_alpha.set_ylabel("deflection α [deg]")
    ax_alpha.set_xlabel("time t [s]")
    for ax in (ax_angle, ax_alpha):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    _title(fig, title or f"{response.volts:g} V step ({response.method})")
    fig.savefig(path, format="png", dpi=dpi)


def plot_closed_loop(loops, path: str | os.PathLike, *, title: str | None = None,
                     dpi: int = 90) -> None:
    """Write a PNG of closed-loop step responses: tip and reference [deg], α [deg] and u [V].

    ``loops`` maps a label to a :class:`~sysid.control.ClosedLoop`; a batched one (parameter
    samples) is drawn as thin lines of one colour, its first record labelled.
    """
    fig = Figure(figsize=(8.5, 7.5), layout="constrained")
    ax_tip, ax_alpha, ax_u = fig.subplots(3, 1, sharex=True)
    colours = ("0.45", "tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange")
    for (label, loop), colour in zip(loops.items(), colours, strict=False):
        t = np.asarray(loop.t)
        tip = np.degrees(np.asarray(loop.tip)).reshape(-1, t.size)
        alpha = np.degrees(np.asarray(loop.alpha)).reshape(-1, t.size)
        u = np.asarray(loop.u).reshape(-1, t.size)
        ref = np.degrees(np.asarray(loop.reference)).reshape(-1, t.size)
        width = 1.6 if tip.shape[0] == 1 else 0.8
        for i in range(tip.shape[0]):
            name = label if i == 0 else None
            ax_tip.plot(t, tip[i], color=colour, lw=width, label=name)
            ax_alpha.plot(t, alpha[i], color=colour, lw=width, label=name)
            ax_u.step(t, u[i], where="post", color=colour, lw=width, label=name)
        ax_tip.plot(t, ref[0], ":", color=colour, lw=1.0)
    final = float(np.degrees(np.asarray(next(iter(loops.values())).reference).ravel()[-1]))
    for level in (0.98, 1.02):
        ax_tip.axhline(level * final, color="k", lw=0.5, ls="--")
    ax_tip.set_ylabel("tip θ + α [deg]\n(dotted: reference)")
    ax_alpha.set_ylabel("deflection α [deg]")
    ax_u.set_ylabel("voltage u [V]")
    ax_u.set_xlabel("time t [s]")
    for ax in (ax_tip, ax_alpha, ax_u):
        ax.grid(True, alpha=0.3)
    ax_tip.legend(loc="lower right", fontsize="small")
    if title is not None:
        _title(fig, title)
    fig.savefig(path, format="png", dpi=dpi)


def plot_shaper(shapers, wn: float, zeta: float, path: str | os.PathLike, *,
                band: tuple[float, float] | None = None, vtol: float | None = None,
                title: str | None = None, dpi: int = 90) -> None:
    """Write a PNG of shapers for one mode (``wn`` rad/s, ``zeta``): their impulses against
    t [s], and their residual vibration V [%] against ω/ωn, with the design ``band`` (ratios)
    shaded and ``vtol`` (fraction) drawn. ``shapers`` maps a label to a
    :class:`~sysid.shaping.Shaper`."""
    from .shaping import sensitivity_curve

    fig = Figure(figsize=(11.0, 4.2), layout="constrained")
    ax_imp, ax_v = fig.subplots(1, 2, width_ratios=(1, 1.6))
    for k, (label, shaper) in enumerate(shapers.items()):
        t = np.asarray(shaper.times, dtype=float)
        a = np.asarray(shaper.amplitudes, dtype=float)
        colour = f"C{k}"
        offset = 0.004 * k * max(float(t[-1]), 1e-3)  # keep coincident stems apart
        ax_imp.vlines(t + offset, 0, a, color=colour, lw=2)
        ax_imp.plot(t + offset, a, "o", color=colour, label=label)
        curve = sensitivity_curve(shaper, wn, zeta, low=0.0, high=2.0, num=801)
        ax_v.plot(curve.ratio, 100 * curve.vibration, color=colour, label=label)
    ax_imp.axhline(0, color="0.5", lw=0.8)
    ax_imp.set_xlabel("impulse time t [s]")
    ax_imp.set_ylabel("amplitude A")
    ax_imp.legend(loc="best", fontsize="small")
    if band is not None:
        ax_v.axvspan(band[0], band[1], color="tab:green", alpha=0.12, label="design band")
    if vtol is not None:
        ax_v.axhline(100 * vtol, color="tab:red", lw=0.8, ls=":", label=f"V = {100 * vtol:g} %")
    ax_v.set_xlabel("frequency ratio ω/ωn")
    ax_v.set_ylabel("residual vibration V [%]")
    ax_v.set_ylim(0, 100)
    ax_v.legend(loc="upper right", fontsize="small")
    for ax in (ax_imp, ax_v):
        ax.grid(True, alpha=0.3)
    _title(fig, title or f"shapers for ωn = {wn:.4g} rad/s, ζ = {zeta:.4g}")
    fig.savefig(path, format="png", dpi=dpi)
