"""The plant protocol: flexlink:N against MODEL.md §6/§9 by hand, expm, energy, finite
differences and a synthetic fit; a toy plant defined only here runs through simulate, fit
and LQR."""

from __future__ import annotations

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import sysid
from sysid import signals
from sysid.plants import FLEXJOINT, FlexLink, LinearModel, Plant, get_plant

Q = sysid.NAMED_SETS["quanser2010"]
V = sysid.NAMED_SETS["thesis_vertical"]
LINK2 = get_plant("flexlink:2")
F1 = float(np.sqrt(Q.Ks / Q.Jl) / (2 * np.pi))  # mode 1 hub-held, 4.07956 Hz (MODEL.md §6)
JL2 = 2.0e-4
KS2 = JL2 * (2 * np.pi * 6.3 * F1) ** 2  # mode 2 at 6.3 f1 hub-held, as MODEL.md §9 found
TRUTH = Q.replace(Jl2=JL2, Ks2=KS2, Bl2=2e-5, c2=0.6, gs=0.8, u0=0.03)
"""A horizontal two-mode link with a gauge gain and an amplifier bias."""


def test_specs_resolve_and_bad_ones_are_refused():
    assert get_plant(None) is FLEXJOINT and get_plant("flexjoint") is FLEXJOINT
    assert get_plant("flexlink:3") == FlexLink(modes=3)
    assert get_plant("flexlink:2").state_names == (
        "theta", "alpha1", "alpha2", "theta_dot", "alpha1_dot", "alpha2_dot")
    for bad in ("flexlink:0", "flexlink:4", "flexlink", "beam", 3):
        with pytest.raises(sysid.ArgumentError, match="unknown plant"):
            get_plant(bad)
    with pytest.raises(sysid.ParamsError, match="needs parameter 'Jl2'"):
        sysid.simulate(Q, np.zeros(8), dt=0.002, plant="flexlink:2")


def test_flexlink_1_is_the_flexible_joint_of_model_md_6():
    one = get_plant("flexlink:1")
    a = one.linear_model(Q)
    np.testing.assert_allclose(a.A, FLEXJOINT.linear_model(Q).A, rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(a.B, FLEXJOINT.linear_model(Q).B)
    # MODEL.md §6, quanser2010: A32, A33, A42, A43, B3 and the poles
    np.testing.assert_allclose([a.A[2, 1], a.A[2, 2], a.A[3, 1], a.A[3, 2], a.B[2, 0]],
                               [483.12729, -27.296187, -1140.1583, 27.296187, 49.7073949],
                               rtol=1e-7)
    m = sysid.modes(Q, plant=one)
    np.testing.assert_allclose(sorted(m.poles.real), [-18.371684, -4.4622512, -4.4622512, 0],
                               atol=1e-6)
    assert m.oscillatory_hz == pytest.approx(4.97267, abs=1e-5)
    assert m.pair_hz.shape == (2,) and m.pair_hz[0] == pytest.approx(4.97267, abs=1e-5)
    # the nonlinear model with gravity: MODEL.md §6 thesis_vertical, x0 = [0, 1, 0, 0]
    u = np.zeros(501)
    a = sysid.simulate(V, u, dt=0.002, x0=[0, 1, 0, 0], method="ode", plant=one)
    b = sysid.simulate(V, u, dt=0.002, x0=[0, 1, 0, 0], method="ode")
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_allclose(a.x[-1], [-0.0138336, 0.0024578, 0.0376038, -0.0106525],
                               atol=1e-5)


def _hand_written_link2(p, gravity=True):
    """A, B of MODEL.md §9 with N = 2, linearised about the hanging rest, by hand."""
    b_v = p.eta_g * p.eta_m * p.Kt * p.Kg / p.Rm
    b_eff = p.Beq + b_v * p.Km * p.Kg
    jh, jl, ks, bl = p.Jh, p.Jl, p.Ks, p.Bl
    jl2, ks2, bl2 = p.Jl2, p.Ks2, p.Bl2
    w = p.m * p.g * p.h if gravity else 0.0
    # θ̈ = (bV V − Beff θ̇ + Ks α1 + Bl α̇1 + Ks2 α2 + Bl2 α̇2)/Jh
    hub = np.array([0, ks, ks2, -b_eff, bl, bl2]) / jh
    # α̈1 = −θ̈ − (Ks α1 + Bl α̇1 + m g h (θ + α1))/Jl;  α̈2 = −θ̈ − (Ks2 α2 + Bl2 α̇2)/Jl2
    mode1 = -hub - np.array([w, ks + w, 0, 0, bl, 0]) / jl
    mode2 = -hub - np.array([0, 0, ks2, 0, 0, bl2]) / jl2
    A = np.zeros((6, 6))
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3], A[4], A[5] = hub, mode1, mode2
    B = np.array([0, 0, 0, b_v / jh, -b_v / jh, -b_v / jh])[:, None]
    C = np.array([[1, 0, 0, 0, 0, 0], [0, p.gs, p.gs * p.c2, 0, 0, 0], [1, 1, 1, 0, 0, 0]])
    return A, B, C


@pytest.mark.parametrize("gravity", [True, False])
def test_flexlink_2_linear_model_equals_model_md_9_by_hand_and_autodiff(gravity):
    p = V.replace(Jl2=1.1e-3, Ks2=9.0, Bl2=3e-4, c2=-0.4, gs=1.25, Bl=2e-3)
    A, B, C = _hand_written_link2(p, gravity)
    lin = LINK2.linear_model(p, gravity=gravity)
    np.testing.assert_allclose(lin.A, A, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(lin.B, B, rtol=1e-13)
    np.testing.assert_allclose(lin.C, C, rtol=1e-15)
    assert lin.state_names == LINK2.state_names and lin.output_names == ("theta", "alpha", "tip")
    if gravity:  # the closed form equals the Jacobian of the vector field (Tc = 0)
        jac = LINK2.linearize(p)
        np.testing.assert_allclose(jac.A, lin.A, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(jac.B, lin.B, rtol=1e-13)


def test_zoh_simulation_with_bias_and_delay_equals_expm_stepping():
    p = TRUTH.replace(delay=3)
    dt, n = 0.002, 700
    u = signals.from_spec("prbs:1.0", n, dt)
    x0 = np.array([0.01, -0.002, 0.001, 0.1, 0.0, -0.05])
    traj = sysid.simulate(p, u, dt=dt, x0=x0, plant=LINK2)
    A, B, C = _hand_written_link2(p)
    m = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 7))]]) * dt)
    ad, bd = m[:6, :6], m[:6, 6]
    x, states = x0.copy(), []
    for k in range(n):
        states.append(x)
        u_eff = (u[k - 3] if k >= 3 else 0.0) + p.u0
        x = ad @ x + bd * u_eff
    states = np.array(states)
    np.testing.assert_allclose(traj.x, states, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(traj.y, states @ C.T, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(traj.alpha, 0.8 * (states[:, 1] + 0.6 * states[:, 2]),
                               rtol=1e-9, atol=1e-11)


def test_energy_is_conserved_without_damping_friction_and_motor():
    # vertical link (gravity on mode 1), the motor disconnected (Kt = 0: no torque, no EMF)
    p = V.replace(Kt=0.0, Beq=0.0, Bl=0.0, Tc=0.0, Jl2=1e-3, Ks2=12.0, Bl2=0.0, c2=0.5)
    x0 = np.array([0.3, 0.8, -0.2, 1.0, -2.0, 3.0])  # far from linear: sin(θ + α1) matters
    traj = sysid.simulate(p, np.zeros(1500), dt=0.002, x0=x0, method="ode", plant=LINK2,
                          rtol=1e-11, atol=1e-13)
    energy = np.asarray(LINK2.energy(p, traj.x))
    assert energy[0] > 0.1
    assert np.max(np.abs(energy / energy[0] - 1)) < 1e-8
    # a mode that moved: the test is not of a system at rest
    assert np.ptp(np.asarray(traj.x[:, 2])) > 0.1


@pytest.mark.parametrize("method", ["zoh", "ode"])
def test_gradients_in_the_new_parameters_match_finite_differences(method):
    names = ("u0", "gs", "Ks2", "Jl2", "Bl2", "c2")
    values = np.array([float(getattr(TRUTH, k)) for k in names])
    u = signals.from_spec("chirp:1:1:30", 100, 0.002)

    @jax.jit
    def loss(v):
        p = TRUTH.replace(**dict(zip(names, v, strict=True)))
        traj = sysid.simulate(p, u, dt=0.002, method=method, plant=LINK2)
        return jnp.sum(traj.alpha ** 2) + jnp.sum(traj.theta * traj.tip)

    grad = np.asarray(jax.grad(loss)(jnp.asarray(values)))
    for i in range(len(names)):
        # 1e-4: the loss carries ~1e-14 relative rounding noise from the stiff second
        # mode's matrix exponential, which a smaller step would amplify past the tolerance
        h = 1e-4 * max(abs(values[i]), 1e-3)
        up, down = values.copy(), values.copy()
        up[i] += h
        down[i] -= h
        fd = (float(loss(up)) - float(loss(down))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=2e-5, abs=1e-9 * abs(float(loss(values)))), \
            names[i]


def test_multimode_analysis_lists_both_link_modes():
    m = sysid.modes(TRUTH, plant=LINK2)
    poles = np.linalg.eigvals(np.asarray(LINK2.linear_model(TRUTH).A))
    upper = poles[poles.imag > 1e-6]
    assert m.pair_hz.shape == (3,) and np.isnan(m.pair_hz[2])  # n//2 slots, NaN-padded
    np.testing.assert_allclose(m.pair_hz[:2], np.sort(np.abs(upper)) / (2 * np.pi),
                               rtol=1e-12)
    assert m.pair_hz[1] / m.pair_hz[0] > 4  # the second bending mode is well above the first
    np.testing.assert_allclose(LINK2.hub_held_hz(TRUTH), [F1, 6.3 * F1], rtol=1e-12)


@pytest.fixture(scope="module")
def link2_log():
    """An 8 s PRBS log of the two-mode link, simulated by the nonlinear solver: θ on a
    4096-count encoder, α from a strain gauge (gain 0.8, white noise 2e-4 rad)."""
    dt, n = 0.002, 4000
    u = signals.from_spec("prbs:1.5", n, dt)
    traj = sysid.simulate(TRUTH, u, dt=dt, method="ode", plant=LINK2)
    count = 2 * np.pi / 4096
    theta = np.round(np.asarray(traj.theta) / count) * count
    alpha = np.asarray(traj.alpha) + np.random.default_rng(4).normal(0.0, 2e-4, n)
    return sysid.Experiment(t=dt * np.arange(n), u=u, theta=theta, alpha=alpha, dt=dt)


LINK2_FREE = ("Ks", "Jl", "Ks2", "Jl2", "c2", "gs", "Km", "Kt", "u0")


@pytest.fixture(scope="module")
def link2_fit(link2_log):
    # each factor in 0.6 … 1.6; mode 2 starts 41 % off in frequency, mode 1 17 % off
    factors = dict(Ks=1.5, Jl=0.65, Ks2=1.4, Jl2=0.7, c2=1.5, gs=0.7, Km=1.3, Kt=0.75)
    start = TRUTH.replace(**{k: getattr(TRUTH, k) * f for k, f in factors.items()}, u0=0.0)
    return sysid.fit(link2_log, start, free=LINK2_FREE, plant="flexlink:2")


def test_flexlink_2_fit_recovers_the_modes_gauge_and_bias(link2_fit):
    result = link2_fit
    assert result.converged and result.verdict == "ok" and result.plant == "flexlink:2"
    for name in LINK2_FREE[:-1]:
        true, got = float(getattr(TRUTH, name)), float(getattr(result.params, name))
        assert got == pytest.approx(true, rel=0.02), name
        low, high = result.ci95[name]
        assert low <= true <= high, name
    assert abs(float(result.params.u0) - 0.03) < 0.005
    low, high = result.ci95["u0"]
    assert low <= 0.03 <= high
    assert result.x0[0].shape == (6,) and result.states[0].shape == (4000, 6)
    assert result.fit_percent[0]["alpha"] > 95
    assert result.to_dict()["plant"] == "flexlink:2"


def test_without_the_mode_search_the_second_mode_is_lost(link2_log, link2_fit):
    """The reason for the search: from a start 41 % off in mode-2 frequency plain LM lets
    the mode's gauge weight collapse and settles far from the truth."""
    factors = dict(Ks=1.5, Jl=0.65, Ks2=1.4, Jl2=0.7, c2=1.5, gs=0.7, Km=1.3, Kt=0.75)
    start = TRUTH.replace(**{k: getattr(TRUTH, k) * f for k, f in factors.items()}, u0=0.0)
    plain = sysid.fit(link2_log, start, free=LINK2_FREE, plant="flexlink:2", mode_search=None)
    # measured: loss 3.7× the searched fit's (12× before LM-first with its Adam retry), and
    # Ks2 at 5 % of the truth: the mode is gone
    assert plain.loss > 3 * link2_fit.loss
    assert abs(float(plain.params.Ks2) / KS2 - 1) > 0.2


def test_flexlink_2_multiple_shooting_and_the_refusals(link2_log):
    # mode 2 starts 1 % off in frequency: with 1 s segments, each restarting the mode from
    # its own state, a fit of this ζ = 0.006 mode converges from 1 % off but not from 4 %
    # (single shooting: from 6 %); measured, see the session notes
    start = TRUTH.replace(Ks2=KS2 * 1.01 ** 2, c2=0.5)
    result = sysid.fit(link2_log, start, free=("Ks2", "Jl2", "c2"), plant="flexlink:2",
                       segment_duration=1.0, mode_search=None)
    assert result.segments == [8] and result.x0[0].shape == (6,)
    for name, true in (("Ks2", KS2), ("Jl2", JL2), ("c2", 0.6)):
        assert float(getattr(result.params, name)) == pytest.approx(true, rel=0.01), name
    assert result.identifiability.ok
    with pytest.raises(ValueError, match="'delay' is a whole number of samples"):
        sysid.fit(link2_log, TRUTH, free=("delay",), plant="flexlink:2")
    with pytest.raises(ValueError, match="flexlink:2 does not use parameter 'Ks3'"):
        sysid.fit(link2_log, TRUTH, free=("Ks3",), plant="flexlink:2")


# --- a plant defined only here: a DC motor with an inertia load (2 states) ---------------


class DCMotor(Plant):
    """θ̈ = (bV V − (Beq + Bemf) θ̇)/Jh; the encoder reads θ."""

    @property
    def spec(self):
        return "dc-motor"

    @property
    def state_names(self):
        return ("theta", "theta_dot")

    @property
    def output_names(self):
        return ("theta",)

    @property
    def measured(self):
        return ("theta",)

    @property
    def param_names(self):
        return ("Jh", "Beq", "Km", "Kt", "Kg", "Rm", "eta_g", "eta_m", "u0", "delay")

    @property
    def hub_position(self):
        return 0

    @property
    def hub_rate(self):
        return 1

    def coefficients(self, params):
        b_v, b_emf = sysid.motor_gains(params)
        return (b_v / params.Jh, (params.Beq + b_emf) / params.Jh)

    def rates(self, coefficients, x, u, *, coulomb_smoothing):
        gain, damping = coefficients
        return (x[1], gain * u - damping * x[1])

    def output_matrix(self, params):
        return jnp.array([[1.0, 0.0]])


class Record(NamedTuple):
    u: np.ndarray
    theta: np.ndarray
    dt: float


def test_a_plant_defined_outside_the_package_simulates_fits_and_designs():
    motor = DCMotor()
    p = Q.replace(Jh=Q.Jh + Q.Jl)  # the arm clamped to the hub
    gain, damping = (float(c) for c in motor.coefficients(p))
    dt, n = 0.002, 1500
    t = dt * np.arange(n)
    # a 1 V step from rest: θ̇(t) = (gain/damping)(1 − e^{−damping t}), and θ its integral
    ode = sysid.simulate(p, np.ones(n), dt=dt, method="ode", plant=motor)
    zoh = sysid.simulate(p, np.ones(n), dt=dt, method="zoh", plant=motor)
    speed = gain / damping * (1 - np.exp(-damping * t))
    angle = gain / damping * (t - (1 - np.exp(-damping * t)) / damping)
    np.testing.assert_allclose(ode.x[:, 1], speed, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(zoh.x[:, 0], angle, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(zoh.theta, angle, rtol=1e-9, atol=1e-12)
    # autodiff linearisation (the protocol's default) against the equations
    lin = motor.linear_model(p)
    assert isinstance(lin, LinearModel)
    np.testing.assert_allclose(lin.A, [[0, 1], [0, -damping]], rtol=1e-14)
    np.testing.assert_allclose(lin.B, [[0], [gain]], rtol=1e-14)

    # a fit of Kt and Beq from a PRBS log with encoder noise, from 40 % off
    u = signals.from_spec("prbs:2", n, dt)
    truth = p.replace(Beq=4e-3)
    clean = sysid.simulate(truth, u, dt=dt, method="ode", plant=motor).theta
    noisy = np.asarray(clean) + np.random.default_rng(1).normal(0, 1e-3, n)
    start = truth.replace(Kt=truth.Kt * 1.4, Beq=truth.Beq * 0.6)
    result = sysid.fit(Record(u, noisy, dt), start, free=("Kt", "Beq"), plant=motor)
    assert result.plant == "dc-motor" and result.x0[0].shape == (2,)
    assert float(result.params.Kt) == pytest.approx(float(truth.Kt), rel=0.01)
    assert float(result.params.Beq) == pytest.approx(float(truth.Beq), rel=0.05)
    assert set(result.fit_percent[0]) == {"theta"}

    # LQR on the plant's own linear model: the Riccati gain from scipy
    q, r = np.diag([10.0, 0.1]), np.eye(1)
    k = sysid.control.lqr(p, q, r, plant=motor)
    a, b = np.asarray(lin.A), np.asarray(lin.B)
    x = scipy.linalg.solve_continuous_are(a, b, q, r)
    np.testing.assert_allclose(k, (np.linalg.solve(r, b.T @ x)).ravel(), rtol=1e-10)
    assert np.all(np.linalg.eigvals(a - b @ k[None, :]).real < 0)


# --- the command line -------------------------------------------------------------------

LINK2_SET = "Jl2=1e-3,Ks2=12.0,Bl2=1e-4,c2=0.5,gs=1.2,u0=0.2,delay=2,Tc=2e-3"


def _read_csv(path):
    with open(path, newline="") as stream:
        lines = stream.read().splitlines()
    return lines[0].split(","), np.array([[float(v) for v in line.split(",")]
                                          for line in lines[1:]])


def test_cli_simulate_flexlink_2_agrees_with_an_independent_implementation(tmp_path, capsys):
    """`sysid simulate --plant flexlink:2 --method ode` against scipy's solve_ivp of MODEL.md
    §9 written out here: vertical link (gravity on mode 1), Coulomb friction, the bias and
    a 2-sample delay, the voltage held within each sample."""
    from sysid.cli import main

    out = tmp_path / "link.csv"
    status = main(["simulate", "--params", "thesis_vertical", "--plant", "flexlink:2",
                   "--set", LINK2_SET, "--input", "square:1:2", "--duration", "1",
                   "--dt", "0.002", "--method", "ode", "--x0", "0,0.2,0,0,0,0", "--out",
                   str(out)])
    assert status == 0, capsys.readouterr().err
    header, table = _read_csv(out)
    assert header == ["t", "u", "theta", "alpha", "tip", "alpha1", "alpha2", "theta_dot",
                      "alpha1_dot", "alpha2_dot"]

    from scipy.integrate import solve_ivp

    p = V.replace(Jl2=1e-3, Ks2=12.0, Bl2=1e-4, c2=0.5, gs=1.2, u0=0.2, Tc=2e-3)
    b_v = p.eta_g * p.eta_m * p.Kt * p.Kg / p.Rm

    def rhs(_, x, volts):
        th, a1, a2, thd, a1d, a2d = x
        torque = b_v * (volts - p.Kg * p.Km * thd)
        hub = (torque - p.Beq * thd - p.Tc * np.tanh(thd / 0.02) + p.Ks * a1 + p.Bl * a1d
               + p.Ks2 * a2 + p.Bl2 * a2d) / p.Jh
        mode1 = (-p.Ks * a1 - p.Bl * a1d - p.m * p.g * p.h * np.sin(th + a1)) / p.Jl - hub
        mode2 = (-p.Ks2 * a2 - p.Bl2 * a2d) / p.Jl2 - hub
        return [thd, a1d, a2d, hub, mode1, mode2]

    u = table[:, 1]
    x = np.array([0, 0.2, 0, 0, 0, 0], float)
    states = [x]
    for k in range(len(u) - 1):
        volts = (u[k - 2] if k >= 2 else 0.0) + 0.2
        x = solve_ivp(rhs, (0, 0.002), x, args=(volts,), rtol=1e-11, atol=1e-13).y[:, -1]
        states.append(x)
    states = np.array(states)
    np.testing.assert_allclose(table[:, 5:], states[:, 1:], atol=2e-6)
    np.testing.assert_allclose(table[:, 2], states[:, 0], atol=2e-6)
    np.testing.assert_allclose(table[:, 3], 1.2 * (states[:, 1] + 0.5 * states[:, 2]), atol=3e-6)
    np.testing.assert_allclose(table[:, 4], states[:, :3].sum(axis=1), atol=4e-6)
    assert np.ptp(states[:, 2]) > 1e-3  # the second mode moved


def test_cli_fit_records_the_plant_and_its_params_load_back(tmp_path, capsys):
    from sysid.cli import main

    log = tmp_path / "link.csv"
    truth = ["--params", "quanser2010", "--plant", "flexlink:2", "--set",
             "Jl2=2e-4,Ks2=5.2,Bl2=2e-5,c2=0.6,gs=0.8,u0=0.03"]
    assert main(["synth", *truth, "--input", "prbs:1.5", "--duration", "2", "--dt", "0.002",
                 "--noise", "1e-4", "--out", str(log)]) == 0
    sidecar = json.loads((tmp_path / "link.csv.json").read_text())
    assert sidecar["plant"] == "flexlink:2" and sidecar["params"]["Ks2"] == 5.2
    out = tmp_path / "fit"
    status = main(["fit", str(log), "--init", "quanser2010", "--plant", "flexlink:2", "--set",
                   "Jl2=2e-4,Ks2=5.2,Bl2=2e-5,c2=0.6,gs=1.0", "--free", "gs,u0,Kt",
                   "--out", str(out)])
    printed = capsys.readouterr()
    assert status == 0, printed.err
    document = json.loads((out / "params.json").read_text())
    assert document["plant"] == "flexlink:2"
    assert document["gs"] == pytest.approx(0.8, rel=5e-3)
    assert document["u0"] == pytest.approx(0.03, abs=2e-3)
    result = json.loads((out / "result.json").read_text())
    assert result["plant"] == "flexlink:2" and len(result["x0"][0]) == 6
    # the recorded plant is taken when --params names the file; a different --plant is refused
    sim = tmp_path / "again.csv"
    assert main(["simulate", "--params", str(out / "params.json"), "--input", "step:1",
                 "--duration", "0.1", "--dt", "0.002", "--out", str(sim)]) == 0
    assert _read_csv(sim)[0][5:7] == ["alpha1", "alpha2"]
    capsys.readouterr()
    assert main(["simulate", "--params", str(out / "params.json"), "--plant", "flexjoint",
                 "--input", "step:1", "--duration", "0.1", "--dt", "0.002", "--out",
                 str(tmp_path / "no.csv")]) == 2
    err = capsys.readouterr().err
    assert "holds parameters of plant flexlink:2" in err and err.count("\n") == 1
    assert not (tmp_path / "no.csv").exists()
