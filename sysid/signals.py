"""Input voltage records: steps, squares, chirps, PRBS and multisines (numpy, float64).

Every generator returns an array of shape ``(n,)`` [V] sampled at ``dt`` [s]; following the
sampling convention of MODEL.md §1, element ``k`` is the voltage held on [k·dt, (k+1)·dt).
Options are keyword-only; ``saturation`` [V], when given, clips the record to ±saturation;
a record longer than ``max_samples`` samples is refused before it is allocated
(:class:`~sysid.WorkLimitError`, argument ``"n"``).
:func:`from_spec` turns the command line's ``--input`` strings into records.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import SignalError as SignalError
from .limits import MAX_STATE_SAMPLES, check_work

__all__ = [
    "PRBS_TAPS",
    "SPEC_FORMS",
    "SignalError",
    "chirp",
    "from_spec",
    "multisine",
    "prbs",
    "square",
    "step",
]

# An edge (step delay, square half period) this close to a sample time, relative to its
# position in samples, counts as falling on that sample: k·dt is rarely exact in binary.
_EDGE_TOLERANCE = 1e-9

PRBS_TAPS: dict[int, tuple[int, ...]] = {
    2: (1,), 3: (2,), 4: (3,), 5: (3,), 6: (5,), 7: (6,), 8: (6, 5, 4), 9: (5,), 10: (7,),
    11: (9,), 12: (6, 4, 1), 13: (4, 3, 1), 14: (5, 3, 1), 15: (14,), 16: (15, 13, 4),
    17: (14,), 18: (11,), 19: (6, 2, 1), 20: (17,), 21: (19,), 22: (21,), 23: (18,),
    24: (23, 22, 17), 25: (22,), 26: (6, 2, 1), 27: (5, 2, 1), 28: (25,), 29: (27,),
    30: (6, 4, 1), 31: (28,), 32: (22, 2, 1),
}
"""Register length m → middle exponents of a primitive feedback polynomial over GF(2):
m = 11 with taps (9,) is x¹¹ + x⁹ + 1, i.e. the recurrence b[k+11] = b[k+9] ⊕ b[k]."""

SPEC_FORMS: dict[str, str] = {
    "step": "step:A",
    "square": "square:A:FREQ_HZ",
    "chirp": "chirp:A:F0_HZ:F1_HZ",
    "prbs": "prbs:A[:SEED]",
    "multisine": "multisine:A:F0_HZ:F1_HZ[:SEED]",
}
"""The ``--input`` forms :func:`from_spec` understands (A in V, frequencies in Hz)."""




# --- shared checks --------------------------------------------------------------------------


def _check_record(n: int, dt: float, max_samples: float = MAX_STATE_SAMPLES) -> None:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise SignalError(f"n must be an integer number of samples >= 1, got {n!r}",
                          argument="n")
    if not _is_real(dt) or not math.isfinite(dt) or dt <= 0:
        raise SignalError(f"dt must be a positive, finite number of seconds, got {dt!r}",
                          argument="dt")
    check_work(int(n), what=f"an input record of {int(n)} samples", argument="n",
               limit=max_samples, unit="samples")


def _is_real(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)


def _check_finite(name: str, value: object, unit: str) -> float:
    if not _is_real(value) or not math.isfinite(value):
        raise SignalError(f"{name} must be a finite number ({unit}), got {value!r}",
                          argument=name)
    return float(value)


def _check_frequency(name: str, value: object, dt: float) -> float:
    """A frequency [Hz] in (0, Nyquist]."""
    f = _check_finite(name, value, "Hz")
    nyquist = 0.5 / dt
    if f <= 0:
        raise SignalError(f"{name} must be > 0 Hz, got {f:g}", argument=name)
    if f > nyquist:
        raise SignalError(f"{name} = {f:g} Hz is above the Nyquist frequency {nyquist:g} Hz "
                          f"of dt = {dt:g} s", argument=name)
    return f


def _check_band(f0: object, f1: object, dt: float) -> tuple[float, float]:
    f0 = _check_frequency("f0", f0, dt)
    f1 = _check_frequency("f1", f1, dt)
    if f1 <= f0:
        raise SignalError(f"f1 ({f1:g} Hz) must be above f0 ({f0:g} Hz)", argument="f1")
    return f0, f1


def _saturate(u: np.ndarray, saturation: float | None) -> np.ndarray:
    if saturation is None:
        return u
    limit = _check_finite("saturation", saturation, "V")
    if limit <= 0:
        raise SignalError(f"saturation must be > 0 V, got {limit:g}", argument="saturation")
    return np.clip(u, -limit, limit)


def _edges_passed(position: np.ndarray) -> np.ndarray:
    """floor(position), where a position within the edge tolerance below an integer rounds up."""
    return np.floor(position + _EDGE_TOLERANCE * (1.0 + np.abs(position)))


# --- generators ------------------------------------------------------------------------------


def step(n: int, dt: float, *, amplitude: float = 1.0, delay: float = 0.0,
         saturation: float | None = None,
         max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """Step of ``amplitude`` [V] at ``delay`` [s] (0 V before); shape ``(n,)``.

    Sample k is ``amplitude`` when t_k = k·dt >= delay.
    """
    _check_record(n, dt, max_samples)
    amplitude = _check_finite("amplitude", amplitude, "V")
    delay = _check_finite("delay", delay, "s")
    if delay < 0:
        raise SignalError(f"delay must be >= 0 s, got {delay:g}")
    position = delay / dt  # in samples
    first = math.ceil(position - _EDGE_TOLERANCE * (1.0 + position))
    return _saturate(np.where(np.arange(n) >= first, amplitude, 0.0), saturation)


def square(n: int, dt: float, *, amplitude: float = 1.0, frequency: float = 1.0,
           saturation: float | None = None,
           max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """Square wave of ±``amplitude`` [V] at ``frequency`` [Hz]; shape ``(n,)``.

    +amplitude on the first half period [0, 1/(2f)), then −amplitude, and so on. Each sample's
    level is computed from its own time k·dt (no accumulated drift).
    """
    _check_record(n, dt, max_samples)
    amplitude = _check_finite("amplitude", amplitude, "V")
    frequency = _check_frequency("frequency", frequency, dt)
    half_periods = _edges_passed(2.0 * frequency * dt * np.arange(n))
    sign = 1.0 - 2.0 * (half_periods % 2)
    return _saturate(amplitude * sign, saturation)


def chirp(n: int, dt: float, *, amplitude: float = 1.0, f0: float = 0.1, f1: float = 10.0,
          saturation: float | None = None,
          max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """Linear sweep A·sin(2π(f0·t + (f1 − f0)·t²/(2T))) over the record, T = n·dt; shape ``(n,)``.

    The instantaneous frequency rises from ``f0`` [Hz] at t = 0 to ``f1`` [Hz] at t = T.
    """
    _check_record(n, dt, max_samples)
    amplitude = _check_finite("amplitude", amplitude, "V")
    f0, f1 = _check_band(f0, f1, dt)
    duration = n * dt
    t = dt * np.arange(n)
    phase = 2.0 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2.0 * duration))
    return _saturate(amplitude * np.sin(phase), saturation)


def _lfsr_bits(order: int, register: int, count: int) -> np.ndarray:
    """``count`` output bits (0/1) of the Fibonacci LFSR of :data:`PRBS_TAPS` [order]."""
    mask = 1
    for tap in PRBS_TAPS[order]:
        mask |= 1 << tap
    period = (1 << order) - 1
    out = []
    for _ in range(min(count, period)):
        out.append(register & 1)
        feedback = (register & mask).bit_count() & 1
        register = (register >> 1) | (feedback << (order - 1))
    bits = np.array(out, dtype=np.int8)
    if count > period:  # an m-sequence repeats exactly after one period
        bits = np.tile(bits, -(-count // period))[:count]
    return bits


def prbs(n: int, dt: float, *, amplitude: float = 1.0, seed: int = 0, bit_time: float = 0.02,
         order: int = 11, saturation: float | None = None,
         max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """Maximum-length pseudo-random binary sequence of ±``amplitude`` [V]; shape ``(n,)``.

    An ``order``-bit linear feedback shift register (primitive polynomial of
    :data:`PRBS_TAPS`, period 2^order − 1 bits) starts from the non-zero register
    ``seed mod (2^order − 1) + 1``; a 1 bit is +amplitude, a 0 bit −amplitude, each held for
    round(bit_time/dt) samples. Different seeds give cyclic shifts of the same sequence.
    """
    _check_record(n, dt, max_samples)
    amplitude = _check_finite("amplitude", amplitude, "V")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise SignalError(f"seed must be an integer >= 0, got {seed!r}")
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order not in PRBS_TAPS:
        raise SignalError(f"order must be an integer register length in "
                          f"{min(PRBS_TAPS)}..{max(PRBS_TAPS)}, got {order!r}")
    bit_time = _check_finite("bit_time", bit_time, "s")
    hold = round(bit_time / dt)
    if hold < 1:
        raise SignalError(f"bit_time = {bit_time:g} s is shorter than half a sample "
                          f"(dt = {dt:g} s): each bit must last at least one sample")
    order = int(order)
    register = int(seed) % ((1 << order) - 1) + 1
    bits = _lfsr_bits(order, register, -(-n // hold))
    u = amplitude * (2.0 * np.repeat(bits, hold)[:n] - 1.0)
    return _saturate(u, saturation)


def multisine(n: int, dt: float, *, amplitude: float = 1.0, f0: float = 0.1, f1: float = 10.0,
              seed: int = 0, saturation: float | None = None,
              max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """Sum of equal sines at every FFT-grid frequency j/(n·dt) in [f0, f1] [Hz]; shape ``(n,)``.

    Phases are uniform on [0, 2π) from ``np.random.default_rng(seed)``; the sum is scaled so
    that max |u| = |amplitude| [V]. Being periodic in the record, its spectrum has no leakage
    outside the band. Raises :class:`SignalError` if no grid frequency lies in [f0, f1].
    """
    _check_record(n, dt, max_samples)
    amplitude = _check_finite("amplitude", amplitude, "V")
    f0, f1 = _check_band(f0, f1, dt)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise SignalError(f"seed must be an integer >= 0, got {seed!r}")
    resolution = 1.0 / (n * dt)
    first = max(1, math.ceil(f0 / resolution - _EDGE_TOLERANCE * (1 + f0 / resolution)))
    last = min(n // 2, math.floor(f1 / resolution + _EDGE_TOLERANCE * (1 + f1 / resolution)))
    if last < first:
        raise SignalError(f"no frequency of the record's grid (multiples of 1/(n*dt) = "
                          f"{resolution:g} Hz) lies in [{f0:g}, {f1:g}] Hz: widen the band or "
                          "lengthen the record")
    bins = np.arange(first, last + 1)
    phases = np.random.default_rng(int(seed)).uniform(0.0, 2.0 * np.pi, bins.size)
    # irfft of (n/2)·e^{i(φ − π/2)} at bin j is sin(2π j k/n + φ); the Nyquist bin is real.
    spectrum = np.zeros(n // 2 + 1, dtype=complex)
    spectrum[bins] = 0.5 * n * np.exp(1j * (phases - 0.5 * np.pi))
    if n % 2 == 0 and bins[-1] == n // 2:
        spectrum[-1] = n * np.sin(phases[-1])
    wave = np.fft.irfft(spectrum, n=n)
    peak = np.max(np.abs(wave))
    if peak == 0.0:
        raise SignalError(f"the multisine of seed {seed} in [{f0:g}, {f1:g}] Hz is identically "
                          "zero (only the Nyquist bin, at zero phase): choose another seed or band")
    return _saturate(amplitude * (wave / peak), saturation)


# --- command-line specs ----------------------------------------------------------------------


def _parse_float(field: str, name: str) -> float:
    try:
        value = float(field)
    except ValueError:
        raise SignalError(f"{name} {field!r} is not a number") from None
    if not math.isfinite(value):
        raise SignalError(f"{name} {field!r} is not finite")
    return value


def _parse_seed(field: str) -> int:
    try:
        value = int(field)
    except ValueError:
        raise SignalError(f"seed {field!r} is not an integer") from None
    if value < 0:
        raise SignalError(f"seed {field!r} must be >= 0")
    return value


def _from_fields(kind: str, fields: list[str], n: int, dt: float,
                 max_samples: float) -> np.ndarray:
    form = SPEC_FORMS[kind]
    required = form.split("[")[0].count(":")
    optional = form.count("[")
    if not required <= len(fields) <= required + optional:
        want = f"{required}" if not optional else f"{required} or {required + optional}"
        plural = "" if want == "1" else "s"
        raise SignalError(f"{kind} takes {want} field{plural} after the kind, got {len(fields)}")
    amplitude = _parse_float(fields[0], "amplitude")
    if kind == "step":
        return step(n, dt, amplitude=amplitude, max_samples=max_samples)
    if kind == "square":
        frequency = _parse_float(fields[1], "frequency")
        return square(n, dt, amplitude=amplitude, frequency=frequency,
                      max_samples=max_samples)
    if kind == "prbs":
        seed = _parse_seed(fields[1]) if len(fields) > 1 else 0
        # The spec has no bit-time field: 20 ms bits, or one sample where dt is longer.
        return prbs(n, dt, amplitude=amplitude, seed=seed, bit_time=max(0.02, dt),
                    max_samples=max_samples)
    f0 = _parse_float(fields[1], "f0")
    f1 = _parse_float(fields[2], "f1")
    if kind == "chirp":
        return chirp(n, dt, amplitude=amplitude, f0=f0, f1=f1, max_samples=max_samples)
    seed = _parse_seed(fields[3]) if len(fields) > 3 else 0
    return multisine(n, dt, amplitude=amplitude, f0=f0, f1=f1, seed=seed,
                     max_samples=max_samples)


def from_spec(spec: str, n: int, dt: float, *,
              max_samples: float = MAX_STATE_SAMPLES) -> np.ndarray:
    """The record, shape ``(n,)`` [V] at ``dt`` [s], described by a command-line spec string.

    Forms (A in V, frequencies in Hz, SEED an integer >= 0, default 0): ``step:A``,
    ``square:A:FREQ_HZ``, ``chirp:A:F0_HZ:F1_HZ``, ``prbs:A[:SEED]`` (order 11, 20 ms bits, or
    one sample per bit where dt is longer) and ``multisine:A:F0_HZ:F1_HZ[:SEED]``. Raises
    :class:`SignalError` naming the spec, the problem and the expected form, and
    :class:`~sysid.WorkLimitError` for more than ``max_samples`` samples.
    """
    if not isinstance(spec, str):
        raise SignalError(f"input spec must be a string, got {spec!r}", argument="spec")
    kind, *fields = spec.split(":")
    if kind not in SPEC_FORMS:
        if kind == "file":
            problem = "file: inputs are read by the sysid command, not by from_spec"
        else:
            problem = f"unknown signal kind {kind!r}"
        raise SignalError(f"input spec {spec!r}: {problem} "
                          f"(expected one of {', '.join(SPEC_FORMS.values())})",
                          argument="spec")
    try:
        return _from_fields(kind, fields, n, dt, max_samples)
    except SignalError as err:
        raise SignalError(f"input spec {spec!r}: {err} (expected {SPEC_FORMS[kind]})",
                          argument=err.argument or "spec") from None
