"""Input generators of sysid.signals: values, lengths, spectra, PRBS maximality, spec parsing."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from sysid import signals
from sysid.signals import SignalError

GENERATORS = {
    "step": signals.step,
    "square": signals.square,
    "chirp": signals.chirp,
    "prbs": signals.prbs,
    "multisine": signals.multisine,
}


# --- shape, dtype and record checks ----------------------------------------------------------


@pytest.mark.parametrize("kind", GENERATORS)
@pytest.mark.parametrize("n", [1, 2, 999, 1000])
def test_length_and_dtype(kind, n):
    if kind == "multisine" and n == 1:
        with pytest.raises(SignalError, match="no frequency"):  # its grid starts above Nyquist
            signals.multisine(n, 0.002, f1=250.0)
        return
    u = GENERATORS[kind](n, 0.002, f1=250.0) if kind in ("chirp", "multisine") else (
        GENERATORS[kind](n, 0.002))
    assert u.shape == (n,)
    assert u.dtype == np.float64
    assert np.all(np.isfinite(u))


@pytest.mark.parametrize("kind", GENERATORS)
@pytest.mark.parametrize("n, dt, fragment", [
    (0, 0.01, "n must be"), (-3, 0.01, "n must be"), (2.5, 0.01, "n must be"),
    (True, 0.01, "n must be"), (10, 0.0, "dt must be"), (10, -0.01, "dt must be"),
    (10, math.nan, "dt must be"), (10, math.inf, "dt must be"),
])
def test_record_is_validated(kind, n, dt, fragment):
    with pytest.raises(SignalError, match=fragment):
        GENERATORS[kind](n, dt)


@pytest.mark.parametrize("kind", GENERATORS)
def test_non_finite_amplitude_is_rejected(kind):
    with pytest.raises(SignalError, match="amplitude must be a finite number"):
        GENERATORS[kind](10, 0.01, amplitude=math.nan)


@pytest.mark.parametrize("kind", GENERATORS)
def test_saturation_clips(kind):
    u = GENERATORS[kind](2000, 0.001, amplitude=3.0, saturation=1.25)
    assert np.max(np.abs(u)) == pytest.approx(1.25, rel=0, abs=0)
    unclipped = GENERATORS[kind](2000, 0.001, amplitude=3.0)
    np.testing.assert_array_equal(u, np.clip(unclipped, -1.25, 1.25))


@pytest.mark.parametrize("saturation", [0.0, -1.0, math.nan, math.inf])
def test_bad_saturation_is_rejected(saturation):
    with pytest.raises(SignalError, match="saturation"):
        signals.step(10, 0.01, saturation=saturation)


# --- step ------------------------------------------------------------------------------------


def test_step_values():
    np.testing.assert_array_equal(signals.step(5, 0.1, amplitude=-2.0), np.full(5, -2.0))
    u = signals.step(1000, 0.002, amplitude=1.5, delay=0.1)  # 0.1/0.002 is inexact in binary
    assert np.all(u[:50] == 0.0) and np.all(u[50:] == 1.5)
    u = signals.step(1000, 0.002, delay=0.1005)  # between samples 50 and 51
    assert u[50] == 0.0 and u[51] == 1.0
    assert np.all(signals.step(10, 0.1, delay=5.0) == 0.0)


def test_step_rejects_negative_delay():
    with pytest.raises(SignalError, match="delay must be >= 0"):
        signals.step(10, 0.1, delay=-0.1)


# --- square ----------------------------------------------------------------------------------


def _square_reference(n, dt, frequency):
    """Exact levels from rational arithmetic on the decimal values."""
    f, d = Fraction(str(frequency)), Fraction(str(dt))
    return np.array([1.0 if math.floor(2 * f * d * k) % 2 == 0 else -1.0 for k in range(n)])


@pytest.mark.parametrize("frequency, dt", [(1.0, 0.001), (3.0, 0.01), (7.3, 0.002),
                                           (0.1, 0.002), (250.0, 0.002)])
def test_square_edges_at_exact_sample_times(frequency, dt):
    n = 20000
    u = signals.square(n, dt, amplitude=2.0, frequency=frequency)
    np.testing.assert_array_equal(u, 2.0 * _square_reference(n, dt, frequency))


def test_square_starts_high_and_switches_on_the_half_period():
    u = signals.square(1001, 0.001, amplitude=0.5, frequency=1.0)
    assert np.all(u[:500] == 0.5) and np.all(u[500:1000] == -0.5) and u[1000] == 0.5


def test_square_at_nyquist_alternates():
    np.testing.assert_array_equal(signals.square(6, 0.01, frequency=50.0),
                                  [1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


@pytest.mark.parametrize("frequency, fragment", [(0.0, "> 0 Hz"), (-1.0, "> 0 Hz"),
                                                 (51.0, "Nyquist"), (math.inf, "finite")])
def test_square_rejects_bad_frequency(frequency, fragment):
    with pytest.raises(SignalError, match=fragment):
        signals.square(10, 0.01, frequency=frequency)


# --- chirp -----------------------------------------------------------------------------------


def test_chirp_values():
    n, dt, f0, f1 = 5000, 0.002, 0.5, 20.0
    t = dt * np.arange(n)
    expected = 1.5 * np.sin(2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * n * dt)))
    np.testing.assert_allclose(signals.chirp(n, dt, amplitude=1.5, f0=f0, f1=f1), expected,
                               rtol=0, atol=1e-12)


def test_chirp_instantaneous_frequency_is_linear():
    n, dt, f0, f1 = 20000, 0.001, 2.0, 40.0
    u = signals.chirp(n, dt, f0=f0, f1=f1)
    phase = np.unwrap(np.angle(scipy.signal.hilbert(u)))
    measured = np.gradient(phase, dt) / (2 * np.pi)
    t = dt * np.arange(n)
    middle = slice(n // 10, 9 * n // 10)  # away from the Hilbert transform's end effects
    np.testing.assert_allclose(measured[middle], (f0 + (f1 - f0) * t / (n * dt))[middle],
                               rtol=0.02)


def test_chirp_band_is_checked():
    with pytest.raises(SignalError, match="must be above f0"):
        signals.chirp(100, 0.01, f0=5.0, f1=5.0)
    with pytest.raises(SignalError, match="Nyquist"):
        signals.chirp(100, 0.01, f0=1.0, f1=60.0)
    with pytest.raises(SignalError, match="f0 must be > 0"):
        signals.chirp(100, 0.01, f0=0.0, f1=10.0)


# --- PRBS ------------------------------------------------------------------------------------


def _gf2_mulmod(a, b, poly, order):
    result = 0
    while b:
        if b & 1:
            result ^= a
        b >>= 1
        a <<= 1
        if a >> order & 1:
            a ^= poly
    return result


def _gf2_x_power(exponent, poly, order):
    result, base = 1, 2
    while exponent:
        if exponent & 1:
            result = _gf2_mulmod(result, base, poly, order)
        base = _gf2_mulmod(base, base, poly, order)
        exponent >>= 1
    return result


def _prime_factors(value):
    factors, d = set(), 2
    while d * d <= value:
        while value % d == 0:
            factors.add(d)
            value //= d
        d += 1
    if value > 1:
        factors.add(value)
    return factors


@pytest.mark.parametrize("order", sorted(signals.PRBS_TAPS))
def test_prbs_polynomials_are_primitive(order):
    """x has multiplicative order 2^m − 1 modulo the feedback polynomial (so period 2^m − 1)."""
    poly = (1 << order) | 1
    for tap in signals.PRBS_TAPS[order]:
        assert 0 < tap < order
        poly |= 1 << tap
    period = (1 << order) - 1
    assert _gf2_x_power(period, poly, order) == 1
    for q in _prime_factors(period):
        assert _gf2_x_power(period // q, poly, order) != 1


@pytest.mark.parametrize("order", range(2, 17))
def test_prbs_is_maximal_length(order):
    period = 2**order - 1
    u = signals.prbs(2 * period + 5, 0.01, amplitude=0.7, bit_time=0.01, order=order, seed=3)
    assert set(np.unique(u)) == {-0.7, 0.7}
    np.testing.assert_array_equal(u[period:2 * period], u[:period])
    for divisor in range(1, period):
        if period % divisor == 0:
            assert not np.array_equal(np.roll(u[:period], divisor), u[:period])
    # an m-sequence has 2^(m−1) ones and 2^(m−1) − 1 zeros per period
    assert np.count_nonzero(u[:period] > 0) == 2 ** (order - 1)


def test_prbs_hold_and_seeding():
    u = signals.prbs(2000, 0.002, bit_time=0.02, order=7, seed=5)
    bits = u.reshape(-1, 10)
    assert np.all(bits == bits[:, :1])  # each bit held round(0.02/0.002) = 10 samples
    np.testing.assert_array_equal(u, signals.prbs(2000, 0.002, bit_time=0.02, order=7, seed=5))
    period = 2**7 - 1
    one = signals.prbs(period, 0.01, bit_time=0.01, order=7, seed=0)
    other = signals.prbs(period, 0.01, bit_time=0.01, order=7, seed=1)
    assert not np.array_equal(one, other)
    assert any(np.array_equal(np.roll(one, s), other) for s in range(period))
    # the seed picks the register modulo the number of non-zero states
    np.testing.assert_array_equal(
        one, signals.prbs(period, 0.01, bit_time=0.01, order=7, seed=period))


@pytest.mark.parametrize("options, fragment", [
    ({"seed": -1}, "seed must be an integer >= 0"), ({"seed": 1.5}, "seed must be"),
    ({"order": 1}, "order must be"), ({"order": 40}, "order must be"),
    ({"bit_time": 0.004}, "shorter than half a sample"), ({"bit_time": math.nan}, "bit_time"),
])
def test_prbs_rejects_bad_options(options, fragment):
    with pytest.raises(SignalError, match=fragment):
        signals.prbs(100, 0.01, **options)


# --- multisine -------------------------------------------------------------------------------


@pytest.mark.parametrize("n, dt, f0, f1", [(1000, 0.002, 1.0, 20.0), (999, 0.002, 0.3, 249.0),
                                           (1000, 0.002, 5.0, 250.0)])
def test_multisine_peak_and_band(n, dt, f0, f1):
    u = signals.multisine(n, dt, amplitude=2.5, f0=f0, f1=f1, seed=7)
    assert np.max(np.abs(u)) == 2.5
    spectrum = np.abs(np.fft.rfft(u))
    freqs = np.fft.rfftfreq(n, dt)
    inside = (freqs >= f0 - 1e-9) & (freqs <= f1 + 1e-9)
    assert np.max(spectrum[~inside]) < 1e-10 * np.max(spectrum)
    interior = inside & (freqs < 0.5 / dt)  # every sine has the same amplitude
    np.testing.assert_allclose(spectrum[interior], spectrum[interior][0], rtol=1e-9)


def test_multisine_band_edges_on_the_grid_are_included():
    u = signals.multisine(1000, 0.001, f0=3.0, f1=5.0)  # grid step 1 Hz: bins 3, 4, 5
    spectrum = np.abs(np.fft.rfft(u))
    assert np.flatnonzero(spectrum > 1e-9 * spectrum.max()).tolist() == [3, 4, 5]


def test_multisine_seeding_and_sign():
    a = signals.multisine(500, 0.002, f0=1.0, f1=50.0, seed=1)
    np.testing.assert_array_equal(a, signals.multisine(500, 0.002, f0=1.0, f1=50.0, seed=1))
    assert not np.array_equal(a, signals.multisine(500, 0.002, f0=1.0, f1=50.0, seed=2))
    np.testing.assert_array_equal(
        signals.multisine(500, 0.002, amplitude=-1.0, f0=1.0, f1=50.0, seed=1), -a)


def test_multisine_needs_a_grid_frequency_in_the_band():
    with pytest.raises(SignalError, match="no frequency of the record's grid"):
        signals.multisine(100, 0.01, f0=0.2, f1=0.5)  # grid step 1 Hz


# --- property: every generator stays within its bounds ---------------------------------------


@settings(max_examples=150, deadline=None)
@given(
    kind=st.sampled_from(sorted(GENERATORS)),
    n=st.integers(2, 600),
    dt=st.floats(1e-4, 0.05),
    amplitude=st.floats(-10.0, 10.0),
    saturation=st.none() | st.floats(0.01, 10.0),
    low=st.floats(0.01, 0.5),
    high=st.floats(0.51, 1.0),
    seed=st.integers(0, 2**32),
)
def test_generators_have_length_n_and_stay_in_bounds(kind, n, dt, amplitude, saturation, low,
                                                     high, seed):
    nyquist = 0.5 / dt
    options = {"amplitude": amplitude, "saturation": saturation}
    if kind == "square":
        options["frequency"] = low * nyquist
    elif kind == "chirp":
        options.update(f0=low * nyquist, f1=high * nyquist)
    elif kind == "prbs":
        options.update(seed=seed, bit_time=dt * (1 + seed % 5), order=2 + seed % 15)
    elif kind == "multisine":
        # the band always holds the grid frequency nearest Nyquist
        options.update(f0=low / (n * dt), f1=nyquist, seed=seed)
    u = GENERATORS[kind](n, dt, **options)
    assert u.shape == (n,)
    assert np.all(np.isfinite(u))
    bound = abs(amplitude) if saturation is None else min(abs(amplitude), saturation)
    assert np.max(np.abs(u)) <= bound * (1 + 1e-12)


# --- from_spec -------------------------------------------------------------------------------


@pytest.mark.parametrize("spec, expected", [
    ("step:2.5", lambda n, dt: signals.step(n, dt, amplitude=2.5)),
    ("step:-1e-1", lambda n, dt: signals.step(n, dt, amplitude=-0.1)),
    ("square:1:2.5", lambda n, dt: signals.square(n, dt, frequency=2.5)),
    ("chirp:0.5:0.2:30", lambda n, dt: signals.chirp(n, dt, amplitude=0.5, f0=0.2, f1=30.0)),
    ("prbs:2", lambda n, dt: signals.prbs(n, dt, amplitude=2.0)),
    ("prbs:2:9", lambda n, dt: signals.prbs(n, dt, amplitude=2.0, seed=9)),
    ("multisine:1:0.5:40", lambda n, dt: signals.multisine(n, dt, f0=0.5, f1=40.0)),
    ("multisine:1:0.5:40:4", lambda n, dt: signals.multisine(n, dt, f0=0.5, f1=40.0, seed=4)),
])
def test_from_spec_matches_the_generators(spec, expected):
    np.testing.assert_array_equal(signals.from_spec(spec, 1500, 0.002), expected(1500, 0.002))


def test_from_spec_prbs_uses_one_sample_bits_when_dt_is_long():
    np.testing.assert_array_equal(signals.from_spec("prbs:1", 300, 0.05),
                                  signals.prbs(300, 0.05, bit_time=0.05))


@pytest.mark.parametrize("spec, fragment", [
    ("sine:1", "unknown signal kind 'sine'"),
    ("", "unknown signal kind ''"),
    ("file:u.csv", "file: inputs are read by the sysid command"),
    ("Step:1", "unknown signal kind 'Step'"),
    ("step", "step takes 1 field after the kind, got 0"),
    ("step:1:2", "step takes 1 field after the kind, got 2"),
    ("square:1", "square takes 2 fields after the kind, got 1"),
    ("chirp:1:2", "chirp takes 3 fields after the kind, got 2"),
    ("prbs:1:2:3", "prbs takes 1 or 2 fields after the kind, got 3"),
    ("multisine:1:2", "multisine takes 3 or 4 fields after the kind, got 2"),
    ("step:", "amplitude '' is not a number"),
    ("step:one", "amplitude 'one' is not a number"),
    ("step:nan", "amplitude 'nan' is not finite"),
    ("square:1:inf", "frequency 'inf' is not finite"),
    ("square:1:abc", "frequency 'abc' is not a number"),
    ("square:1:0", "frequency must be > 0 Hz"),
    ("square:1:-2", "frequency must be > 0 Hz"),
    ("square:1:300", "above the Nyquist frequency 250 Hz"),
    ("chirp:1:0:10", "f0 must be > 0 Hz"),
    ("chirp:1:10:10", "f1 (10 Hz) must be above f0 (10 Hz)"),
    ("chirp:1:10:5", "f1 (5 Hz) must be above f0 (10 Hz)"),
    ("chirp:1:1:251", "f1 = 251 Hz is above the Nyquist frequency"),
    ("multisine:1:5:1", "must be above f0"),
    ("multisine:1:0.1:0.2", "no frequency of the record's grid"),
    ("multisine:1:1:10:x", "seed 'x' is not an integer"),
    ("prbs:1:-1", "seed '-1' must be >= 0"),
    ("prbs:1:2.5", "seed '2.5' is not an integer"),
])
def test_malformed_specs(spec, fragment):
    with pytest.raises(SignalError) as info:
        signals.from_spec(spec, 1000, 0.002)
    message = str(info.value)
    assert fragment in message
    assert message.startswith(f"input spec {spec!r}: ")
    assert "expected" in message
    assert "\n" not in message
    kind = spec.split(":")[0]
    if kind in signals.SPEC_FORMS:
        assert f"(expected {signals.SPEC_FORMS[kind]})" in message


def test_from_spec_checks_the_record():
    with pytest.raises(SignalError, match="'step:1': dt must be"):
        signals.from_spec("step:1", 10, 0.0)
    with pytest.raises(SignalError, match="must be a string"):
        signals.from_spec(1.0, 10, 0.1)
