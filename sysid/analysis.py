r"""Time and frequency responses of the model and of logs: step metrics, exact and empirical
frequency responses, zeros and resonances, python-control export, and how far the vertical
arm's nonlinear response departs from its linearisation.

The exact frequency response is a jnp function (jit-, vmap- and grad-compatible); the rest
works on concrete numbers with numpy/scipy and returns typed containers.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._checks import concrete_reals, first_bad
from .errors import ArgumentError
from .limits import MAX_STATE_SAMPLES, check_work
from .model import OUTPUT_NAMES, LinearModel, linear_model, modes
from .params import Params
from .plants import Plant, get_plant
from .simulate import Trajectory, check_dt, simulate
from .zoh import zoh_matrices

# --- step metrics ----------------------------------------------------------------------------


class StepMetrics(NamedTuple):
    """Step-response metrics of one signal; times in s from the first sample.

    - ``initial``, ``final``: the value at the start and the steady-state value (the mean
      of the record's last ``tail`` fraction, or the target given); ``final`` is NaN when
      the response does not settle.
    - ``peak``, ``peak_time``: the extreme excursion from ``initial`` and when it occurs.
    - ``overshoot_pct``: how far the response goes beyond ``final``, in % of the step
      ``final − initial`` (0 when it never passes it).
    - ``rise_time``: 10 % → 90 % of the step.
    - ``settling_time``: when the response enters the band ±``settle_band``·|step| about
      ``final``
      for good.
    - ``settles``: the response stays in that band over the record's last ``tail`` fraction
      and the trend of a line fitted there moves less than the band across it (so a ramp
      does not pass for a band up to about the tail fraction).
      When False (e.g. θ ramping under an open-loop voltage step) ``final``, ``overshoot_pct``,
      ``rise_time`` and ``settling_time`` are NaN and ``note`` says why.
    - A response that returns to its initial value (α under a voltage step) has no step:
      its band is relative to the peak excursion, and rise time and overshoot are NaN.
    """

    initial: float
    final: float
    peak: float
    peak_time: float
    overshoot_pct: float
    rise_time: float
    settling_time: float
    settles: bool
    note: str

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN becomes None)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self._asdict().items()}


def _crossing(t: np.ndarray, y: np.ndarray, i: int, level: float) -> float:
    """Time where y crosses ``level`` between samples i and i+1 (linear interpolation)."""
    y0, y1 = y[i], y[i + 1]
    if y1 == y0:
        return float(t[i])
    return float(t[i] + (level - y0) / (y1 - y0) * (t[i + 1] - t[i]))


def step_metrics(
    t: ArrayLike,
    y: ArrayLike,
    *,
    settle_band: float = 0.02,
    final: float | None = None,
    initial: float | None = None,
    tail: float = 0.1,
) -> StepMetrics:
    """Step metrics (:class:`StepMetrics`) of a response ``y`` (N,) sampled at ``t`` (N,) s.

    The step is taken to start at ``t[0]``. ``settle_band`` is the settling band as a
    fraction of the step (default 2 %); ``final`` fixes the target value (e.g. the reference
    in a closed loop) instead of estimating it from the last ``tail`` fraction of the
    record; ``initial`` defaults to ``y[0]``. Crossing times are interpolated between samples
    and the peak is refined by a parabola through its three samples.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or y.shape != t.shape or t.size < 5:
        raise ArgumentError(f"t and y must be 1-D of one length >= 5, got {t.shape} and "
                            f"{y.shape}", argument="t" if t.ndim != 1 or t.size < 5 else "y")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ArgumentError("t and y must be finite",
                            argument="y" if np.all(np.isfinite(t)) else "t")
    if np.any(np.diff(t) <= 0):
        raise ArgumentError("t must be strictly increasing", argument="t")
    if not 0 < settle_band < 1:
        raise ArgumentError(f"settle_band must be a fraction in (0, 1), got {settle_band}",
                            argument="settle_band")
    if not 0 < tail < 0.5:
        raise ArgumentError(f"tail must be a fraction in (0, 0.5), got {tail}", argument="tail")
    time = t - t[0]
    n = t.size
    start = float(y[0]) if initial is None else float(initial)
    tail_start = min(n - 3, int(math.floor((1 - tail) * n)))
    slope, _ = np.polyfit(time[tail_start:], y[tail_start:], 1)
    target = float(np.mean(y[tail_start:])) if final is None else float(final)
    change = target - start
    excursion = y - start
    largest = float(np.max(np.abs(excursion)))
    transient = abs(change) <= 0.01 * largest
    scale = largest if transient else abs(change)

    direction = math.copysign(1.0, change) if not transient and change != 0 else 0.0
    k = int(np.argmax(excursion * direction)) if direction else int(np.argmax(np.abs(excursion)))
    peak, peak_time = float(y[k]), float(time[k])
    if 0 < k < n - 1:  # parabola through the three samples around the extreme
        y0, y1, y2 = y[k - 1], y[k], y[k + 1]
        curvature = y0 - 2 * y1 + y2
        if curvature != 0:
            shift = 0.5 * (y0 - y2) / curvature
            if abs(shift) <= 1:
                h = time[k + 1] - time[k]
                peak = float(y1 - 0.25 * (y0 - y2) * shift)
                peak_time = float(time[k] + shift * h)

    nan = float("nan")
    if scale == 0.0:
        return StepMetrics(start, target, peak, peak_time, nan, nan, 0.0, True,
                           "constant signal")
    tolerance = settle_band * scale
    outside = np.abs(y - target) > tolerance
    drift = abs(slope) * (time[-1] - time[tail_start])
    if np.any(outside[tail_start:]) or drift > tolerance:
        return StepMetrics(start, nan, peak, peak_time, nan, nan, nan, False,
                           f"does not settle: still moving at {slope:.4g} per s at the end "
                           "of the record")
    last = np.flatnonzero(outside)
    if last.size == 0:
        settling = 0.0
    else:
        i = int(last[-1])
        edge = target + math.copysign(tolerance, y[i] - target)
        settling = _crossing(time, y, i, edge)
    if transient:
        return StepMetrics(start, target, peak, peak_time, nan, nan, settling, True,
                           "returns to its initial value: band relative to the peak excursion")
    # a peak inside the tail is the end of a monotone approach, not an overshoot
    overshoot = 0.0 if k >= tail_start else max(0.0, 100.0 * (peak - target) / change)
    rise = nan
    low, high = start + 0.1 * change, start + 0.9 * change
    reached_low = np.flatnonzero((y - low) * direction >= 0)
    reached_high = np.flatnonzero((y - high) * direction >= 0)
    if reached_low.size and reached_high.size:
        i_low, i_high = int(reached_low[0]), int(reached_high[0])
        t_low = 0.0 if i_low == 0 else _crossing(time, y, i_low - 1, low)
        t_high = 0.0 if i_high == 0 else _crossing(time, y, i_high - 1, high)
        rise = t_high - t_low
    return StepMetrics(start, target, peak, peak_time, overshoot, rise, settling, True, "")


class StepResponse(NamedTuple):
    """The open-loop response to a voltage step and its metrics per output.

    ``trajectory`` is the simulated record; ``metrics`` maps each of the plant's outputs
    (``"theta"``, ``"alpha"``, ``"tip"`` for the link plants) to :class:`StepMetrics`;
    ``volts`` and ``method`` say what was simulated.
    """

    trajectory: Trajectory
    metrics: dict[str, StepMetrics]
    volts: float
    method: str


def default_duration(params: Params, *, gravity: bool = True,
                     plant: str | Plant | None = None) -> float:
    """A record length [s] long enough for the slowest non-zero pole of ``plant`` (default
    ``flexjoint``) to die out: 8 time constants, clipped to 1–20 s."""
    poles = np.asarray(modes(params, gravity=gravity, plant=plant).poles)
    decay = np.abs(poles.real[np.abs(poles) > 1e-9])
    slowest = float(decay.min()) if decay.size else 1.0
    return float(min(20.0, max(1.0, 8.0 / slowest)))


def _record_length(duration, dt, *, samples_per_step: int, max_samples: float,
                   what: str) -> int:
    """round(duration/dt) + 1 samples, after checking ``duration`` [s] and ``dt`` [s] and that
    ``samples_per_step`` × that many state samples stay within ``max_samples``."""
    if isinstance(duration, bool) or not isinstance(duration, int | float | np.integer
                                                    | np.floating) or not (
            math.isfinite(duration) and duration > 0):
        raise ArgumentError(f"duration must be a positive, finite number of seconds, got "
                            f"{duration!r}", argument="duration")
    check_dt(dt)
    steps = float(duration) / float(dt)
    check_work((steps + 1) * samples_per_step, what=f"{what} of {float(duration):g} s at dt = "
               f"{float(dt):g} s", argument="duration/dt", limit=max_samples)
    return int(round(steps)) + 1


def step_response(
    params: Params,
    *,
    volts: float = 1.0,
    duration: float | None = None,
    dt: float = 0.002,
    method: str = "zoh",
    settle_band: float = 0.02,
    max_samples: float = MAX_STATE_SAMPLES,
    plant: str | Plant | None = None,
) -> StepResponse:
    """Simulate a ``volts`` [V] step from the rest state of ``plant`` (default ``flexjoint``:
    the hanging rest) and measure each of its outputs (θ, α and tip for the link plants).

    ``duration`` [s] defaults to :func:`default_duration`; ``dt`` [s] is the sample time;
    ``method`` is ``"zoh"`` (linear model) or ``"ode"`` (nonlinear). Unbatched parameters.
    A record of more than ``max_samples`` state samples (n per time sample) is refused
    (:class:`~sysid.WorkLimitError`) before anything is allocated.
    """
    if not math.isfinite(volts) or volts == 0:
        raise ArgumentError(f"volts must be a non-zero number, got {volts}", argument="volts")
    plant = get_plant(plant)
    duration = default_duration(params, plant=plant) if duration is None else duration
    n = _record_length(duration, dt, samples_per_step=plant.n_states, max_samples=max_samples,
                       what="a step response")
    u = np.full(n, float(volts))
    traj = simulate(params, u, dt=dt, method=method, plant=plant)
    t = np.asarray(traj.t)
    y = np.asarray(traj.y)
    metrics = {name: step_metrics(t, y[:, k], settle_band=settle_band)
               for k, name in enumerate(traj.output_names)}
    return StepResponse(traj, metrics, float(volts), method)


# --- exact frequency response ----------------------------------------------------------------


def _state_space(system: Params | LinearModel, gravity: bool,
                 plant: str | Plant | None = None) -> LinearModel:
    """The linear model of ``system``: itself, or the ``plant``'s linear model of a Params
    (``plant`` only with Params)."""
    if isinstance(system, LinearModel):
        if plant is not None:
            raise ArgumentError("plant= applies to Params; a LinearModel carries its own "
                                "structure", argument="plant")
        return system
    if isinstance(system, Params):
        return linear_model(system, gravity=gravity, plant=plant)
    raise TypeError(f"system must be Params or LinearModel, got {type(system).__name__}")


def _output_names(lin: LinearModel) -> tuple[str, ...]:
    """The names of the rows of C: the LinearModel's ``output_names``, or ``y0``, ``y1`` …
    for a model built by hand whose (default) names do not match the rows of its C."""
    rows = jnp.shape(lin.C)[-2]
    if len(lin.output_names) == rows:
        return tuple(lin.output_names)
    return tuple(f"y{i}" for i in range(rows))


class FrequencyResponse(eqx.Module):
    """A frequency response G(jω) from the voltage to the outputs.

    ``omega`` (F,) rad/s; ``response`` (..., F, p) complex, output per column in
    ``outputs`` (the LinearModel's ``output_names``; θ, α, tip in rad/V for the link
    plants); ``dt`` is None for the continuous model or
    the sample time of the ZOH-sampled one.
    """

    omega: Array
    response: Array
    outputs: tuple[str, ...] = eqx.field(static=True)
    dt: float | None = eqx.field(static=True, default=None)

    @property
    def frequency_hz(self) -> Array:
        """ω/2π [Hz], shape (F,)."""
        return self.omega / (2 * jnp.pi)

    @property
    def magnitude_db(self) -> Array:
        """20 log₁₀|G| [dB], shape (..., F, p)."""
        return 20 * jnp.log10(jnp.abs(self.response))

    @property
    def phase_deg(self) -> Array:
        """Phase [deg], unwrapped along frequency, shape (..., F, p)."""
        return jnp.degrees(jnp.unwrap(jnp.angle(self.response), axis=-2))


def frequency_response(
    system: Params | LinearModel,
    omega: ArrayLike,
    *,
    gravity: bool = True,
    dt: float | None = None,
    plant: str | Plant | None = None,
) -> FrequencyResponse:
    """Exact frequency response C (jωI − A)⁻¹ B + D at ``omega`` (F,) rad/s, ω >= 0, one
    column per output (``outputs``: the LinearModel's ``output_names``).

    ``system`` is a :class:`~sysid.params.Params` (the :func:`~sysid.model.linear_model` of
    ``plant``, default ``flexjoint``, with ``gravity``) or any
    :class:`~sysid.model.LinearModel` (batched A and B allowed; ``plant`` not given).
    With ``dt`` it is the response of the ZOH-sampled system, Cd (e^{jω dt} I − Ad)⁻¹ Bd,
    which is what a log sampled at ``dt`` measures (up to ω < π/dt). Jit/grad-compatible.
    A concrete ``omega`` with a NaN, infinite or negative entry, or a concrete ``dt`` that
    is not positive and finite, raises :class:`~sysid.ArgumentError`.
    """
    _check_omega(omega)
    if dt is not None:
        check_dt(dt)
    lin = _state_space(system, gravity, plant)
    outputs = _output_names(lin)
    A, B = jnp.asarray(lin.A), jnp.asarray(lin.B)
    C, D = jnp.asarray(lin.C), jnp.asarray(lin.D)
    omega = jnp.asarray(omega, dtype=A.dtype)
    if omega.ndim != 1:
        raise ArgumentError(f"omega must be 1-D (F,), got shape {omega.shape}", argument="omega")
    if dt is None:
        s = 1j * omega
    else:
        A, B = zoh_matrices(A, B, dt)
        s = jnp.exp(1j * omega * dt)
    n = A.shape[-1]
    eye = jnp.eye(n, dtype=s.dtype)
    M = s[:, None, None] * eye - A[..., None, :, :]
    X = jnp.linalg.solve(M, jnp.broadcast_to(B[..., None, :, :], M.shape[:-1] + B.shape[-1:]))
    G = C @ X + D
    return FrequencyResponse(omega=omega, response=G[..., 0], outputs=outputs, dt=dt)


def _check_omega(omega) -> None:
    """Refuse a concrete ``omega`` [rad/s] with a NaN, infinite or negative entry (a traced
    one passes unchecked)."""
    try:
        values = concrete_reals(omega)
    except TypeError:
        raise ArgumentError(f"omega must be real frequencies in rad/s, got {omega!r}",
                            argument="omega") from None
    if values is None:
        return
    with np.errstate(invalid="ignore"):
        found = first_bad(values, ~(np.isfinite(values) & (values >= 0)))
    if found is not None:
        raise ArgumentError(f"omega must be finite frequencies >= 0 rad/s, got "
                            f"{found[0]!r}{found[1]}", argument="omega")


def zeros(system: Params | LinearModel, *, gravity: bool = True,
          plant: str | Plant | None = None) -> dict[str, np.ndarray]:
    """Finite zeros [1/s] of each output's transfer function from the voltage (``system``
    and ``plant`` as in :func:`frequency_response`).

    The roots of each numerator polynomial (from ``scipy.signal.ss2tf``) after dropping
    leading coefficients that are round-off, judged with s scaled by the largest pole
    magnitude (a zero beyond ~1e9 times that is dropped). Unbatched; a dict output name →
    complex array, sorted by imaginary part.
    """
    lin = _state_space(system, gravity, plant)
    names = _output_names(lin)
    A, B = np.asarray(lin.A, float), np.asarray(lin.B, float)
    C, D = np.asarray(lin.C, float), np.asarray(lin.D, float)
    if A.ndim != 2:
        raise ArgumentError("zeros needs an unbatched system", argument="system")
    scale = max(1.0, float(np.max(np.abs(np.linalg.eigvals(A)))))
    result = {}
    import scipy.signal

    for name, c, d in zip(names, C, D, strict=True):
        num, _ = scipy.signal.ss2tf(A, B, c[None, :], d[None, :])
        num = num[0]
        powers = np.arange(num.size - 1, -1, -1)
        scaled = np.abs(num) * scale ** powers.astype(float)
        keep = np.flatnonzero(scaled > 1e-9 * scaled.max()) if scaled.max() > 0 else []
        z = np.roots(num[keep[0]:]) if len(keep) else np.array([], complex)
        z = z.astype(complex)
        result[name] = z[np.lexsort((z.real, z.imag))]
    return result


class Resonances(NamedTuple):
    """Resonances (local maxima of |G|) and anti-resonances (local minima) of one output.

    ``resonance_hz`` and ``peak_gain`` (|G| in the output's unit per volt) pair up;
    ``antiresonance_hz`` and ``notch_gain`` likewise. Empty arrays when there is none.
    """

    resonance_hz: np.ndarray
    peak_gain: np.ndarray
    antiresonance_hz: np.ndarray
    notch_gain: np.ndarray


def resonances(
    system: Params | LinearModel,
    *,
    gravity: bool = True,
    band_hz: tuple[float, float] = (0.05, 200.0),
    points: int = 4000,
    plant: str | Plant | None = None,
) -> dict[str, Resonances]:
    """Resonance and anti-resonance frequencies [Hz] and gains of each output over
    ``band_hz``, a dict output name (the LinearModel's ``output_names``) → :class:`Resonances`.

    Local extrema of |G(j2πf)| on a log grid of ``points`` frequencies, each refined by a
    bounded scalar search between its neighbours (relative accuracy ~1e-9). Unbatched;
    ``system`` and ``plant`` as in :func:`frequency_response` (a ``flexlink:N`` α channel
    has a resonance near each of its N pole pairs).
    """
    lo, hi = band_hz
    if not 0 < lo < hi:
        raise ArgumentError(f"band_hz must be (low, high) with 0 < low < high, got {band_hz}",
                            argument="band_hz")
    lin = _state_space(system, gravity, plant)
    names = _output_names(lin)
    f = np.geomspace(lo, hi, points)
    G = np.abs(np.asarray(frequency_response(lin, 2 * np.pi * f).response))
    if G.ndim != 2:
        raise ArgumentError("resonances needs an unbatched system", argument="system")
    A, B = np.asarray(lin.A, float), np.asarray(lin.B, float)
    C, D = np.asarray(lin.C, float), np.asarray(lin.D, float)
    eye = np.eye(A.shape[0])

    import scipy.optimize

    def gain(freq: float, row: int) -> float:
        x = np.linalg.solve(2j * np.pi * freq * eye - A, B)
        return float(abs((C[row] @ x + D[row])[0]))

    out = {}
    for row, name in enumerate(names):
        g = G[:, row]
        found = {}
        for sign, key in ((1.0, "max"), (-1.0, "min")):
            s = sign * g
            idx = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:])) + 1
            freqs, gains = [], []
            for i in idx:
                res = scipy.optimize.minimize_scalar(
                    lambda lf, r=row, sg=sign: -sg * gain(math.exp(lf), r),
                    bounds=(math.log(f[i - 1]), math.log(f[i + 1])), method="bounded",
                    options={"xatol": 1e-10})
                freqs.append(math.exp(res.x))
                gains.append(gain(math.exp(res.x), row))
            found[key] = (np.array(freqs), np.array(gains))
        out[name] = Resonances(found["max"][0], found["max"][1], found["min"][0],
                               found["min"][1])
    return out


def to_control(system: Params | LinearModel, *, gravity: bool = True, dt: float | None = None,
               plant: str | Plant | None = None):
    """The model as a python-control ``StateSpace`` (input ``V``; outputs and states named by
    the LinearModel: θ, α, tip and the plant's states for the link plants; ``system`` and
    ``plant`` as in :func:`frequency_response`).

    With ``dt`` the exact ZOH-sampled system (sample time ``dt``). Needs the optional
    ``control`` package (``pip install control``); imported only here.
    """
    try:
        import control
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("to_control needs python-control: pip install control") from exc
    lin = _state_space(system, gravity, plant)
    outputs = list(_output_names(lin))
    A, B = jnp.asarray(lin.A), jnp.asarray(lin.B)
    if A.ndim != 2:
        raise ArgumentError("to_control needs an unbatched system", argument="system")
    states = list(lin.state_names) if len(lin.state_names) == A.shape[0] else None
    if dt is not None:
        A, B = zoh_matrices(A, B, dt)
    C = np.asarray(lin.C, float)
    return control.ss(np.asarray(A, float), np.asarray(B, float), C, np.asarray(lin.D, float),
                      *([] if dt is None else [dt]), inputs=["V"], outputs=outputs,
                      states=states)


# --- empirical frequency response ------------------------------------------------------------


class EmpiricalFrequencyResponse(NamedTuple):
    """Welch/H1 estimate of the voltage → output frequency responses of a log.

    ``frequency_hz`` (F,) (DC dropped); ``response`` (F, p) complex, H1 = S_uy/S_uu for each
    output in ``outputs`` (θ, α and tip, rad/V, for a log); ``coherence`` (F, p) in [0, 1] —
    where it is near 1 the output is linear in the input and noise-free; ``segment_length``
    samples per Welch segment and ``segments`` how many were averaged.
    """

    frequency_hz: np.ndarray
    response: np.ndarray
    coherence: np.ndarray
    outputs: tuple[str, ...]
    segment_length: int
    segments: int


def empirical_frequency_response(
    record,
    *,
    segment_length: int | None = None,
    overlap: float = 0.5,
    window: str = "hann",
    detrend: str = "linear",
) -> EmpiricalFrequencyResponse:
    """H1 frequency-response estimate with coherence from a log or simulated record.

    ``record`` is an :class:`~sysid.data.Experiment` (``u``, ``theta``, ``alpha`` (N,) and
    ``dt``: the outputs θ, α and the tip θ + α) or an unbatched
    :class:`~sysid.simulate.Trajectory` (``u`` (N,), ``t``: every output of its plant, named
    by its ``output_names``). Welch averaging over segments of ``segment_length`` samples
    (default N/4, so 7 segments at 50 % ``overlap``) with a ``window`` and a per-segment
    ``detrend`` (linear by default, which removes the hub's drift). Compare it with
    :func:`frequency_response` at the same ``dt``: the log sees the ZOH-sampled plant.
    """
    u = np.asarray(record.u, dtype=float)
    if isinstance(record, Trajectory):
        names = tuple(record.output_names)
        ys = np.moveaxis(np.asarray(record.y, dtype=float), -1, 0)
    else:
        names = OUTPUT_NAMES
        theta = np.asarray(record.theta, dtype=float)
        alpha = np.asarray(record.alpha, dtype=float)
        ys = np.stack([theta, alpha, theta + alpha]) if theta.shape == alpha.shape else None
    if u.ndim != 1 or ys is None or ys.shape[1:] != u.shape:
        raise ArgumentError("record must hold one unbatched record: u, theta, alpha of shape "
                            "(N,)", argument="record")
    dt = getattr(record, "dt", None)
    if dt is None:
        t = np.asarray(record.t, dtype=float)
        dt = float(t[1] - t[0])
    n = u.size
    nperseg = n // 4 if segment_length is None else int(segment_length)
    if not 16 <= nperseg <= n:
        raise ArgumentError(f"segment_length must be between 16 and N = {n}, got {nperseg}",
                            argument="segment_length")
    if not 0 <= overlap < 1:
        raise ArgumentError(f"overlap must be in [0, 1), got {overlap}", argument="overlap")
    if np.std(u) == 0:
        raise ArgumentError("the input is constant: it carries no frequency information",
                            argument="record")
    noverlap = int(overlap * nperseg)
    options = dict(fs=1.0 / dt, window=window, nperseg=nperseg, noverlap=noverlap,
                   detrend=detrend)
    import scipy.signal

    f, s_uu = scipy.signal.welch(u, **options)
    _, s_uy = scipy.signal.csd(u[None, :], ys, **options)
    _, s_yy = scipy.signal.welch(ys, **options)
    h1 = (s_uy / s_uu).T
    with np.errstate(invalid="ignore", divide="ignore"):
        coherence = (np.abs(s_uy) ** 2 / (s_uu * s_yy)).T
    coherence = np.clip(np.nan_to_num(coherence), 0.0, 1.0)
    keep = f > 0
    segments = 1 + (n - nperseg) // (nperseg - noverlap)
    return EmpiricalFrequencyResponse(f[keep], h1[keep], coherence[keep], names, nperseg,
                                      segments)


# --- the vertical arm's nonlinearity ---------------------------------------------------------


class NonlinearDeparture(NamedTuple):
    """How far the nonlinear response departs from the linear model, per amplitude.

    ``kind`` is ``"swing"`` (free swing from rest with the arm raised by the amplitude, in
    rad, zero voltage) or ``"step"`` (a voltage step of the amplitude, in V, from the
    hanging rest). ``relative_error`` (A, p) is ‖y_nonlinear − y_linear‖/‖y_linear‖ over
    the record for each output in ``outputs`` (θ, α and tip for the link plants);
    ``linear`` and ``nonlinear`` are the batched trajectories.
    """

    kind: str
    amplitudes: np.ndarray
    relative_error: np.ndarray
    linear: Trajectory
    nonlinear: Trajectory
    outputs: tuple[str, ...] = OUTPUT_NAMES

    def linear_range(self, tolerance: float = 0.05, *, output: str = "tip") -> float:
        """The amplitude where ``output``'s relative error first reaches ``tolerance``
        (interpolated; inf when it stays below over the amplitudes given)."""
        if output not in self.outputs:
            raise ArgumentError(f"output must be one of {self.outputs}, got {output!r}",
                                argument="output")
        err = self.relative_error[:, self.outputs.index(output)]
        above = np.flatnonzero(err >= tolerance)
        if above.size == 0:
            return math.inf
        i = int(above[0])
        if i == 0:
            return float(self.amplitudes[0])
        a0, a1, e0, e1 = self.amplitudes[i - 1], self.amplitudes[i], err[i - 1], err[i]
        return float(a0 + (tolerance - e0) / (e1 - e0) * (a1 - a0))


def nonlinear_departure(
    params: Params,
    amplitudes: ArrayLike,
    *,
    kind: str = "swing",
    duration: float = 3.0,
    dt: float = 0.002,
    max_samples: float = MAX_STATE_SAMPLES,
    plant: str | Plant | None = None,
) -> NonlinearDeparture:
    """Measure the nonlinear model's departure from the hanging-rest linearisation of
    ``plant`` (default ``flexjoint``).

    Both models are simulated over ``duration`` s from the same start for each of the
    ``amplitudes`` (A,) (rad for ``kind="swing"``, V for ``"step"``), as one batch each.
    A swing starts with the first state that is neither the hub angle nor its rate (the
    deflection α, α₁ for ``flexlink:N``) displaced by the amplitude.
    For a vertical arm the error grows as the amplitude squared at first (sin x ≈ x − x³/6)
    and without bound as a step approaches the critical voltage; with g = 0 and no Coulomb
    friction it is zero. ``duration`` and ``dt`` are in s; more than ``max_samples`` state
    samples per model (A × N × n) are refused (:class:`~sysid.WorkLimitError`).
    """
    a = np.asarray(amplitudes, dtype=float)
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a == 0):
        raise ArgumentError("amplitudes must be a non-empty 1-D array of finite, non-zero "
                            "values", argument="amplitudes")
    if kind not in ("swing", "step"):
        raise ArgumentError(f"kind must be 'swing' or 'step', got {kind!r}", argument="kind")
    plant = get_plant(plant)
    size = plant.n_states
    n = _record_length(duration, dt, samples_per_step=size * a.size, max_samples=max_samples,
                       what=f"{a.size} records")
    x0 = np.zeros((a.size, size))
    u = np.zeros((a.size, n))
    if kind == "swing":
        deflection = [i for i in range(size) if i not in (plant.hub_position, plant.hub_rate)]
        if not deflection:
            raise ArgumentError(f"plant {plant.spec} has no state besides the hub's to swing",
                                argument="kind")
        x0[:, deflection[0]] = a
    else:
        u[:] = a[:, None]
    lin = simulate(params, u, dt=dt, x0=x0, method="zoh", plant=plant)
    nl = simulate(params, u, dt=dt, x0=x0, method="ode", plant=plant)
    y_lin, y_nl = np.asarray(lin.y), np.asarray(nl.y)
    with np.errstate(invalid="ignore", divide="ignore"):
        error = np.linalg.norm(y_nl - y_lin, axis=1) / np.linalg.norm(y_lin, axis=1)
    return NonlinearDeparture(kind, a, error, lin, nl, tuple(lin.output_names))
