"""Step metrics, frequency responses, zeros, resonances and the nonlinearity measure, against
closed forms, python-control, finite differences and MODEL.md."""

import math

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import scipy.signal

import sysid
from sysid import analysis
from sysid.model import LinearModel

Q = sysid.load_params("quanser2010")
V = sysid.load_params("thesis_vertical")


def second_order(wn, zeta):
    wd = wn * math.sqrt(1 - zeta**2)

    def y(t):
        return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t)
                                             + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    return y, wd


def last_root(f, t, level):
    """The last time f(t) crosses ``level`` on the grid, refined by brentq."""
    g = f(t) - level
    i = np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1]))[-1]
    return scipy.optimize.brentq(lambda s: f(s) - level, t[i], t[i + 1], xtol=1e-14)


def first_root(f, t, level):
    g = f(t) - level
    i = np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1]))[0]
    return scipy.optimize.brentq(lambda s: f(s) - level, t[i], t[i + 1], xtol=1e-14)


# --- step metrics ----------------------------------------------------------------------------


@pytest.mark.parametrize("wn,zeta", [(10.0, 0.3), (31.0, 0.14), (5.0, 0.7)])
def test_second_order_step_metrics_match_closed_forms(wn, zeta):
    y, wd = second_order(wn, zeta)
    t = np.arange(0, 16 / (zeta * wn), 1e-4)
    m = analysis.step_metrics(t, y(t))
    assert m.settles and m.note == ""
    assert m.final == pytest.approx(1.0, abs=1e-6)
    assert m.overshoot_pct == pytest.approx(
        100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), rel=1e-5)
    assert m.peak_time == pytest.approx(math.pi / wd, abs=1e-7)
    rise = first_root(y, t, 0.9) - first_root(y, t, 0.1)
    assert m.rise_time == pytest.approx(rise, abs=1e-6)
    # the 2 % settling time: the last crossing of 1 ± 0.02
    settle = max(last_root(y, t, 1.02) if np.any(y(t) > 1.02) else 0.0,
                 last_root(y, t, 0.98))
    assert m.settling_time == pytest.approx(settle, abs=1e-5)
    # a 5 % band settles earlier
    assert analysis.step_metrics(t, y(t), settle_band=0.05).settling_time < m.settling_time


def test_first_order_rise_and_settling_and_no_overshoot():
    tau = 0.2
    t = np.linspace(0, 5, 50001)
    y = 2.5 * (1 - np.exp(-t / tau))
    m = analysis.step_metrics(t, y)
    assert m.rise_time == pytest.approx(tau * math.log(9), abs=1e-6)
    assert m.settling_time == pytest.approx(tau * math.log(50), abs=1e-6)
    assert m.overshoot_pct == 0.0
    assert m.final == pytest.approx(2.5, rel=1e-5)


def test_given_final_and_negative_step():
    t = np.linspace(0, 3, 3001)
    y = -1.0 + 0.8 * np.exp(-5 * t)  # from -0.2 down to -1
    m = analysis.step_metrics(t, y, final=-1.0)
    assert m.initial == pytest.approx(-0.2)
    assert m.settling_time == pytest.approx(math.log(1 / 0.02) / 5, abs=1e-5)
    assert m.rise_time == pytest.approx(math.log(9) / 5, abs=1e-5)
    # a target the response never reaches: it does not settle
    assert not analysis.step_metrics(t, y, final=-1.5).settles


@pytest.mark.parametrize("band", [0.02, 0.05, 0.09])
def test_ramp_does_not_settle(band):
    t = np.linspace(0, 2, 1001)
    m = analysis.step_metrics(t, 1.8 * t - 0.3 * (1 - np.exp(-t / 0.05)), settle_band=band)
    assert not m.settles
    assert "does not settle" in m.note
    for value in (m.final, m.overshoot_pct, m.rise_time, m.settling_time):
        assert math.isnan(value)
    assert m.peak == pytest.approx(1.8 * 2 - 0.3, rel=1e-3)
    assert m.to_dict()["final"] is None


def test_transient_that_returns_to_zero():
    t = np.linspace(0, 6, 60001)
    y = np.exp(-t) * np.sin(5 * t)
    m = analysis.step_metrics(t, y)
    assert m.settles and "returns" in m.note
    assert math.isnan(m.rise_time) and math.isnan(m.overshoot_pct)
    peak_time = math.atan(5.0) / 5
    assert m.peak_time == pytest.approx(peak_time, abs=1e-7)
    level = 0.02 * abs(y).max()
    envelope_end = last_root(lambda s: np.abs(np.exp(-s) * np.sin(5 * s)), t, level)
    # the band is about the final value, estimated from the tail (~1e-4 here) ...
    assert m.settling_time == pytest.approx(envelope_end, abs=5e-3)
    # ... or given
    exact = analysis.step_metrics(t, y, final=0.0)
    assert exact.settles and "returns" in exact.note
    assert exact.settling_time == pytest.approx(envelope_end, abs=1e-6)


def test_noisy_step_is_measured_within_the_noise():
    rng = np.random.default_rng(0)
    y_exact, _ = second_order(20.0, 0.4)
    t = np.arange(0, 3, 1e-3)
    m = analysis.step_metrics(t, y_exact(t) + 1e-3 * rng.standard_normal(t.size))
    exact = analysis.step_metrics(t, y_exact(t))
    assert m.overshoot_pct == pytest.approx(exact.overshoot_pct, abs=0.3)
    assert m.settling_time == pytest.approx(exact.settling_time, abs=0.02)


@pytest.mark.parametrize("kwargs,match", [
    (dict(t=np.arange(4.0), y=np.arange(4.0)), "length"),
    (dict(t=np.arange(10.0), y=np.r_[np.arange(9.0), np.nan]), "finite"),
    (dict(t=np.r_[0, 2, 1, 3, 4, 5.0], y=np.arange(6.0)), "increasing"),
    (dict(t=np.arange(10.0), y=np.arange(10.0), settle_band=0), "settle_band"),
    (dict(t=np.arange(10.0), y=np.arange(10.0), tail=0.7), "tail"),
])
def test_step_metrics_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        analysis.step_metrics(**kwargs)


def test_open_loop_step_responses_of_both_sets():
    horizontal = analysis.step_response(Q, volts=1.0)
    assert not horizontal.metrics["theta"].settles  # the hub ramps at bV/Beff rad/s per V
    assert not horizontal.metrics["tip"].settles
    alpha = horizontal.metrics["alpha"]
    assert alpha.settles and math.isnan(alpha.rise_time)
    # the arm mode decays as e^(-4.462 t): the 2 % band of its peak is reached near 4/4.46 s
    assert 0.6 < alpha.settling_time < 1.1
    vertical = analysis.step_response(V, volts=0.5, method="ode")
    eq = np.asarray(sysid.static_equilibrium(V, 0.5))
    for name, value in (("theta", eq[0]), ("alpha", eq[1]), ("tip", eq[0] + eq[1])):
        assert vertical.metrics[name].settles
        assert vertical.metrics[name].final == pytest.approx(value, rel=2e-3)


# --- frequency response ----------------------------------------------------------------------


@pytest.mark.parametrize("params", [Q, V], ids=["quanser2010", "thesis_vertical"])
@pytest.mark.parametrize("gravity", [True, False])
def test_exact_response_matches_python_control(params, gravity):
    omega = np.geomspace(0.5, 600, 300)
    ours = analysis.frequency_response(params, omega, gravity=gravity)
    lin = sysid.linear_model(params, gravity=gravity)
    sys = control.ss(np.asarray(lin.A), np.asarray(lin.B), np.asarray(lin.C), np.asarray(lin.D))
    ref = sys(1j * omega)  # (outputs, inputs, F)
    np.testing.assert_allclose(np.asarray(ours.response), ref[:, 0, :].T, rtol=1e-10)
    assert ours.outputs == ("theta", "alpha", "tip")
    mag, phase, _ = control.frequency_response(sys[2, 0], omega)
    np.testing.assert_allclose(np.asarray(ours.magnitude_db[:, 2]), 20 * np.log10(mag),
                               rtol=1e-10)


def test_sampled_response_matches_python_control_c2d():
    dt = 0.002
    omega = np.geomspace(1.0, 0.9 * math.pi / dt, 200)
    ours = analysis.frequency_response(Q, omega, dt=dt)
    sysd = control.c2d(analysis.to_control(Q), dt, method="zoh")
    ref = sysd(np.exp(1j * omega * dt))
    np.testing.assert_allclose(np.asarray(ours.response), ref[:, 0, :].T, rtol=1e-8)
    # and to_control(dt=) is the same sampled system as sysid.discretize
    ad, bd = sysid.discretize(Q, dt)
    own = analysis.to_control(Q, dt=dt)
    np.testing.assert_allclose(own.A, np.asarray(ad), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(own.B[:, 0], np.asarray(bd), rtol=1e-12, atol=1e-18)
    assert own.dt == dt


def test_response_gradient_matches_finite_differences_and_batches():
    omega = jnp.array([2 * math.pi * 5.0])

    def gain(ks, jl):
        p = eqx.tree_at(lambda q: (q.Ks, q.Jl), Q, (ks, jl))
        return jnp.abs(analysis.frequency_response(p, omega).response[0, 1])

    g = jax.grad(gain, argnums=(0, 1))(Q.Ks, Q.Jl)
    for i, (h, base) in enumerate(((1e-6, Q.Ks), (1e-9, Q.Jl))):
        args = [Q.Ks, Q.Jl]
        args[i] = base + h
        up = gain(*args)
        args[i] = base - h
        down = gain(*args)
        assert float(g[i]) == pytest.approx(float((up - down) / (2 * h)), rel=1e-6)
    # a batch of parameters gives the batch of responses
    ks = jnp.array([0.8, 1.0, 1.2]) * Q.Ks
    batched = analysis.frequency_response(eqx.tree_at(lambda q: q.Ks, Q, ks), omega)
    assert batched.response.shape == (3, 1, 3)
    for k in range(3):
        single = analysis.frequency_response(eqx.tree_at(lambda q: q.Ks, Q, ks[k]), omega)
        np.testing.assert_allclose(batched.response[k], single.response, rtol=1e-12)


@pytest.mark.parametrize("zeta", [0.05, 0.2, 0.5])
def test_resonance_of_a_second_order_system(zeta):
    wn = 2 * math.pi * 7.0
    lin = LinearModel(A=jnp.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]]),
                      B=jnp.array([[0.0], [wn**2]]), C=jnp.array([[1.0, 0.0]]),
                      D=jnp.zeros((1, 1)))
    res = analysis.resonances(lin)["y0"]
    assert res.resonance_hz == pytest.approx([wn * math.sqrt(1 - 2 * zeta**2) / (2 * math.pi)],
                                             rel=1e-7)
    assert res.peak_gain == pytest.approx([1 / (2 * zeta * math.sqrt(1 - zeta**2))], rel=1e-9)
    assert res.antiresonance_hz.size == 0


def test_anti_resonances_are_the_hub_held_and_pendulum_frequencies():
    # V -> theta vanishes where the arm alone resonates on its springs (hub held still)
    q = analysis.resonances(Q)
    assert q["theta"].antiresonance_hz == pytest.approx([4.07956], rel=1e-5)
    assert q["theta"].notch_gain[0] < 1e-6
    assert analysis.zeros(Q)["theta"].imag == pytest.approx([-25.632616, 25.632616], rel=1e-6)
    assert analysis.zeros(Q)["tip"].size == 0  # non-collocated: no zeros
    # with gravity the hub-held arm is stiffened by m g h; V -> alpha vanishes at the
    # pendulum frequency sqrt(m g h / Jl)
    v = analysis.zeros(V)
    mgh = V.m * V.g * V.h
    assert np.abs(v["theta"]) == pytest.approx([math.sqrt((V.Ks + mgh) / V.Jl)] * 2, rel=1e-9)
    assert np.abs(v["alpha"]) == pytest.approx([math.sqrt(mgh / V.Jl)] * 2, rel=1e-9)
    assert analysis.resonances(V)["alpha"].antiresonance_hz == pytest.approx(
        [math.sqrt(mgh / V.Jl) / (2 * math.pi)], rel=1e-6)


def test_modal_table_per_pole():
    m = sysid.modes(Q)
    assert m.pole_hz[1] == pytest.approx(4.97267, rel=1e-5)
    assert m.pole_damping[1] == pytest.approx(0.14282, rel=1e-4)
    assert math.isnan(m.pole_damping[0]) and m.pole_hz[0] < 1e-9
    assert m.pole_damping[3] == pytest.approx(1.0)
    assert m.pole_hz[3] == pytest.approx(18.371684 / (2 * math.pi), rel=1e-7)


def test_to_control_matches_the_modal_table():
    sys = analysis.to_control(V)
    assert sys.output_labels == ["theta", "alpha", "tip"]
    assert sys.input_labels == ["V"]
    assert np.sort_complex(sys.poles()) == pytest.approx(
        np.sort_complex(sysid.modes(V).poles), rel=1e-10)
    assert np.sort_complex(analysis.to_control(V, gravity=False).poles()) == pytest.approx(
        np.sort_complex([0, -34.823428, -8.9858695 + 18.247318j, -8.9858695 - 18.247318j]),
        rel=1e-7, abs=1e-9)


# --- empirical frequency response ------------------------------------------------------------


def test_h1_estimate_recovers_the_sampled_response():
    dt = 0.002
    n = 32768
    u = sysid.signals.prbs(n, dt, amplitude=1.0, seed=3, bit_time=0.01)
    traj = sysid.simulate(Q, u, dt=dt)
    rng = np.random.default_rng(1)
    record = sysid.Experiment(t=np.asarray(traj.t), u=u,
                              theta=np.asarray(traj.theta) + 1e-4 * rng.standard_normal(n),
                              alpha=np.asarray(traj.alpha) + 1e-4 * rng.standard_normal(n),
                              dt=dt)
    est = analysis.empirical_frequency_response(record, segment_length=4096)
    assert est.segments == 15
    band = (est.frequency_hz > 1.0) & (est.frequency_hz < 30.0)
    exact = np.asarray(analysis.frequency_response(Q, 2 * math.pi * est.frequency_hz[band],
                                                   dt=dt).response)
    good = est.coherence[band] > 0.99
    assert good[:, 1].mean() > 0.9  # the arm is well excited over the band
    rel = np.abs(est.response[band] - exact) / np.abs(exact)
    assert np.median(rel[good]) < 0.01
    assert np.max(rel[good]) < 0.1
    # noise with no input behind it has no coherence
    noise = sysid.Experiment(t=record.t, u=u, theta=rng.standard_normal(n),
                             alpha=rng.standard_normal(n), dt=dt)
    # (its estimate is biased up by about 1/segments)
    blind = analysis.empirical_frequency_response(noise, segment_length=1024)
    assert blind.coherence.mean() < 2.0 / blind.segments


def test_empirical_response_bad_input():
    t = np.arange(100) * 0.01
    flat = sysid.Experiment(t=t, u=np.ones(100), theta=t, alpha=t, dt=0.01)
    with pytest.raises(ValueError, match="constant"):
        analysis.empirical_frequency_response(flat)
    with pytest.raises(ValueError, match="segment_length"):
        analysis.empirical_frequency_response(flat, segment_length=8)


# --- the vertical arm's nonlinearity ---------------------------------------------------------


def test_swing_departure_grows_as_amplitude_squared_and_vanishes_without_gravity():
    dep = analysis.nonlinear_departure(V, [0.05, 0.1, 0.2, 0.8], kind="swing", duration=2.0)
    ratio = dep.relative_error[1:3] / dep.relative_error[0:2]
    np.testing.assert_allclose(ratio, 4.0, rtol=0.03)  # sin x = x - x^3/6: error ~ amplitude^2
    assert np.all(dep.relative_error[-1] > 0.005)
    assert dep.linear_range(0.005) == pytest.approx(
        0.2 + (0.005 - dep.relative_error[2, 2]) / (dep.relative_error[3, 2]
                                                   - dep.relative_error[2, 2]) * 0.6)
    flat = analysis.nonlinear_departure(Q, [0.1, 0.5], kind="swing", duration=1.0)
    assert np.all(flat.relative_error < 1e-7)
    assert flat.linear_range() == math.inf


def test_step_departure_follows_the_static_equilibrium():
    # Long records are dominated by the rest state: the nonlinear tip settles at
    # arcsin(bV V / m g h), the linear one at bV V / m g h.
    volts = np.array([0.3, 0.9, 1.1])
    dep = analysis.nonlinear_departure(V, volts, kind="step", duration=30.0, dt=0.005)
    b_v, _ = sysid.motor_gains(V)
    r = float(b_v) * volts / (V.m * V.g * V.h)
    static = (np.arcsin(r) - r) / r
    np.testing.assert_allclose(dep.relative_error[:, 2], static, rtol=0.05)
    assert np.all(np.diff(dep.relative_error[:, 2]) > 0)


def test_departure_bad_input():
    with pytest.raises(ValueError, match="kind"):
        analysis.nonlinear_departure(V, [0.1], kind="sweep")
    with pytest.raises(ValueError, match="amplitudes"):
        analysis.nonlinear_departure(V, [0.0, 0.1])


# --- a plant with two link modes (flexlink:2, MODEL.md §9) -----------------------------------

# mode 2: a tenth of mode 1's inertia, hub-held frequency 6.3 × mode 1's, lightly damped, seen by
# the gauge with weight 1/2
LINK2 = Q.replace(Jl2=0.1 * Q.Jl, Ks2=0.1 * 6.3**2 * Q.Ks, Bl2=1e-5, c2=0.5)
FLEXLINK2 = sysid.plants.get_plant("flexlink:2")


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")  # scipy's own ss2tf
def test_flexlink2_response_of_each_output_is_the_state_space_formula():
    omega = 2 * np.pi * np.geomspace(0.5, 60.0, 301)
    ours = analysis.frequency_response(LINK2, omega, plant="flexlink:2")
    lin = FLEXLINK2.linear_model(LINK2)
    A, B, C, D = (np.asarray(m, float) for m in (lin.A, lin.B, lin.C, lin.D))
    assert A.shape == (6, 6) and ours.outputs == ("theta", "alpha", "tip")
    assert ours.response.shape == (301, 3)
    direct = np.stack([(C @ np.linalg.solve(1j * w * np.eye(6) - A, B) + D)[:, 0]
                       for w in omega])
    np.testing.assert_allclose(np.asarray(ours.response), direct, rtol=1e-10)
    for k, name in enumerate(ours.outputs):
        _, ref = scipy.signal.freqresp(scipy.signal.StateSpace(A, B, C[k:k + 1], D[k:k + 1]),
                                       w=omega)
        scale = np.max(np.abs(ref))
        # scipy evaluates a StateSpace through ss2tf, whose polynomial coefficients for this
        # lightly damped 6-state plant keep about six digits (it warns BadCoefficients;
        # scipy 1.17.1 is 1.6e-6 off near the antiresonance): the direct solve above is the
        # exact reference, scipy a second opinion to its own accuracy
        np.testing.assert_allclose(np.asarray(ours.response[:, k]), ref, rtol=1e-5,
                                   atol=1e-8 * scale, err_msg=name)
    # the gauge reads α₁ + c₂ α₂: its response is that combination of the two state responses
    x = np.stack([np.linalg.solve(1j * w * np.eye(6) - A, B)[:, 0] for w in omega])
    np.testing.assert_allclose(np.asarray(ours.response[:, 1]), x[:, 1] + 0.5 * x[:, 2],
                               rtol=1e-10)
    # python-control export names the plant's states and outputs
    sys = analysis.to_control(LINK2, plant="flexlink:2")
    assert sys.state_labels == list(FLEXLINK2.state_names)
    assert sys.output_labels == ["theta", "alpha", "tip"]


def test_flexlink2_resonances_are_at_both_pole_pairs_and_theta_notches_at_hub_held():
    lam = np.linalg.eigvals(np.asarray(FLEXLINK2.linear_model(LINK2).A, float))
    upper = np.sort(np.abs(lam[lam.imag > 1e-6])) / (2 * math.pi)  # 4.947 and 26.62 Hz
    res = analysis.resonances(LINK2, plant="flexlink:2")
    assert set(res) == {"theta", "alpha", "tip"}
    alpha = res["alpha"]
    assert alpha.resonance_hz.size == 2
    # mode 1 (ζ = 0.130) peaks 1.4 % below |λ|/2π (4.879 Hz), mode 2 (ζ = 0.0058) within 1e-4
    assert alpha.resonance_hz[0] == pytest.approx(upper[0], rel=0.02)
    assert alpha.resonance_hz[1] == pytest.approx(upper[1], rel=2e-4)
    for f, g in zip(alpha.resonance_hz, alpha.peak_gain, strict=True):
        direct = abs(analysis.frequency_response(LINK2, [2 * math.pi * f],
                                                 plant="flexlink:2").response[0, 1])
        assert g == pytest.approx(float(direct), rel=1e-12)
    # with the hub held still each link mode rings alone: V -> θ vanishes at √(Ks_i/Jl_i)
    held = FLEXLINK2.hub_held_hz(LINK2)  # 4.0796 and 25.7012 Hz
    assert res["theta"].antiresonance_hz == pytest.approx(held, rel=1e-6)
    z = analysis.zeros(LINK2, plant="flexlink:2")["theta"]
    assert np.sort(np.abs(z)) == pytest.approx(np.repeat(2 * math.pi * held, 2), rel=1e-9)


def test_flexlink2_step_and_departure_use_the_plant():
    step = analysis.step_response(LINK2, volts=1.0, duration=4.0, plant="flexlink:2")
    assert step.trajectory.x.shape == (2001, 6)
    assert set(step.metrics) == {"theta", "alpha", "tip"}
    assert not step.metrics["theta"].settles and step.metrics["alpha"].settles
    # the hub ends at the speed bV/(Beq + Bemf) per volt, whatever the link modes (to 1e-4:
    # mode 2 decays at only 0.97 /s and still wobbles the hub by 9e-6 of it after 4 s)
    b_v, b_emf = sysid.motor_gains(LINK2)
    theta = np.asarray(step.trajectory.theta)
    assert (theta[-1] - theta[-101]) / 0.2 == pytest.approx(float(b_v / (LINK2.Beq + b_emf)),
                                                            rel=1e-4)
    # the vertical arm's departure grows as the swing amplitude squared for two modes too
    dep = analysis.nonlinear_departure(LINK2.replace(g=9.81), [0.05, 0.1], duration=0.5,
                                       plant="flexlink:2")
    assert dep.outputs == ("theta", "alpha", "tip") and dep.relative_error.shape == (2, 3)
    np.testing.assert_allclose(dep.relative_error[1] / dep.relative_error[0], 4.0, rtol=0.03)
    assert dep.linear_range(0.5, output="alpha") == math.inf
