"""The sampled closed loop against an independent simulation, the LQR and pole-placement
baselines against MODEL.md and SHAPING.md, and the gradient tuning against the targets."""

import math

import control as ct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import sysid
from sysid import control, shaping
from sysid.control._loss import _sampled_loop_matrix

Q = sysid.load_params("quanser2010")
V = sysid.load_params("thesis_vertical")
DT = 0.002
STEP = math.radians(20.0)
K_LQR = np.array([13.038405, -26.663931, 1.0225408, -0.452919])


def reference_loop(params, gains, reference, *, dt, vmax, filtered=False, hz=50.0, zeta=0.9):
    """A plain numpy/scipy loop: expm for the plant, cont2discrete for the filter."""
    lin = sysid.linear_model(params)
    a, b = np.asarray(lin.A), np.asarray(lin.B)
    m = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, 5))]]) * dt)
    ad, bd = m[:4, :4], m[:4, 4]
    w = 2 * math.pi * hz
    fa, fb, _, _, _ = scipy.signal.cont2discrete(
        (np.array([[0, 1], [-w * w, -2 * zeta * w]]), np.array([[0], [w * w]]),
         np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    x = np.zeros(4)
    filters = [np.zeros(2), np.zeros(2)]
    xs, us = [], []
    for r in reference:
        if filtered:
            estimate = np.array([x[0], x[1], filters[0][1], filters[1][1]])
            filters = [fa @ f + fb[:, 0] * y for f, y in zip(filters, x[:2], strict=True)]
        else:
            estimate = x
        u = float(np.clip(gains @ (np.array([r, 0, 0, 0]) - estimate), -vmax, vmax))
        xs.append(x)
        us.append(u)
        x = ad @ x + bd * u
    return np.array(xs), np.array(us)


@pytest.mark.parametrize("filtered", [False, True])
@pytest.mark.parametrize("vmax", [10.0, 2.0])
def test_loop_matches_an_independent_discrete_simulation(filtered, vmax):
    ref = control.step_reference(STEP, 1.0, DT)
    ours = control.closed_loop(Q, K_LQR, ref, dt=DT, vmax=vmax,
                               velocity="filtered" if filtered else "exact")
    xs, us = reference_loop(Q, K_LQR, ref, dt=DT, vmax=vmax, filtered=filtered)
    np.testing.assert_allclose(np.asarray(ours.x), xs, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ours.u), us, rtol=1e-9, atol=1e-12)
    if vmax == 2.0:
        assert np.max(np.abs(us)) == pytest.approx(2.0)  # the clip is active


def test_nonlinear_loop_agrees_with_linear_for_small_motion_and_differs_for_large():
    k = control.lqr(V)
    small = control.step_reference(math.radians(2.0), 2.0, DT)
    lin = control.closed_loop(V, k, small)
    nl = control.closed_loop(V, k, small, method="ode")
    assert float(jnp.max(jnp.abs(lin.tip - nl.tip))) < 2e-3 * math.radians(2.0)
    big = control.step_reference(math.radians(60.0), 2.0, DT)
    gap = float(jnp.max(jnp.abs(control.closed_loop(V, k, big).tip
                                - control.closed_loop(V, k, big, method="ode").tip)))
    assert gap > 0.02 * math.radians(60.0)
    # the per-step error estimate is checked: an impossible tolerance is reported
    with pytest.raises(sysid.SimulationError, match="substeps"):
        control.closed_loop(V, k, big, method="ode", rtol=1e-15, atol=1e-18, substeps=1)
    # two sub-steps per sample change the answer by far less than the tolerance
    two = control.closed_loop(V, k, big, method="ode", substeps=2)
    nl_big = control.closed_loop(V, k, big, method="ode")
    assert float(jnp.max(jnp.abs(two.x - nl_big.x))) < 1e-6


def test_stiff_hub_friction_gets_more_substeps_automatically():
    rough = Q.replace(Tc=0.03, Jh=2.084e-3)  # smoothed Coulomb friction: ~700 1/s near rest
    k = control.lqr(rough)
    ref = control.step_reference(STEP, 1.0, DT)
    with pytest.raises(sysid.SimulationError, match="1 sub-steps"):
        control.closed_loop(rough, k, ref, method="ode", substeps=1)
    auto = control.closed_loop(rough, k, ref, method="ode")  # falls back to adaptive
    fine = control.closed_loop(rough, k, ref, method="ode", substeps=64)
    assert float(jnp.max(jnp.abs(auto.x - fine.x))) < 1e-6
    # friction leaves the hub short of the reference: the loop is not the linear one
    linear = control.closed_loop(rough, k, ref)
    assert float(jnp.max(jnp.abs(auto.tip - linear.tip))) > 1e-3


def test_loop_is_batched_and_differentiable():
    ref = control.step_reference(STEP, 0.6, DT)
    grid = control.grid_samples(Q, {"Ks": 0.2, "Jl": 0.2})
    assert grid.Ks.shape == (9,)
    batch = control.closed_loop(grid, K_LQR, ref)
    assert batch.x.shape == (9, ref.size, 4)
    for i in (0, 4, 8):
        single = control.closed_loop(Q.replace(Ks=float(grid.Ks[i]), Jl=float(grid.Jl[i])),
                                     K_LQR, ref)
        np.testing.assert_allclose(batch.x[i], single.x, rtol=1e-10, atol=1e-14)

    def cost(k):
        loop = control.closed_loop(Q, k, ref)
        return jnp.sum((loop.tip - STEP) ** 2) * DT

    g = jax.grad(cost)(jnp.asarray(K_LQR))
    for i in range(4):
        h = 1e-6 * max(1.0, abs(K_LQR[i]))
        e = np.zeros(4)
        e[i] = h
        fd = (cost(jnp.asarray(K_LQR + e)) - cost(jnp.asarray(K_LQR - e))) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-5)


def test_lqr_and_pole_placement_reproduce_model_md():
    np.testing.assert_allclose(control.lqr(Q), K_LQR, rtol=1e-6)
    placed = control.place(Q, [-12 + 16j, -12 - 16j, -20, -25], dt=DT)
    np.testing.assert_allclose(placed, [5.8759834, -9.6400502, 0.3382178, -0.4607866],
                               rtol=1e-6)
    ad, bd = sysid.discretize(Q, DT)
    k_d, _, _ = ct.dlqr(np.asarray(ad), np.asarray(bd)[:, None], np.diag([170, 50, 0.2, 2]), 1)
    np.testing.assert_allclose(control.lqr(Q, dt=DT), k_d[0], rtol=1e-8)
    continuous = control.place(Q, [-12 + 16j, -12 - 16j, -20, -25])
    lin = sysid.linear_model(Q)
    closed = np.asarray(lin.A) - np.asarray(lin.B) @ continuous[None, :]
    assert sorted(np.linalg.eigvals(closed), key=lambda z: (z.real, z.imag)) == pytest.approx(
        sorted([-12 + 16j, -12 - 16j, -20, -25], key=lambda z: (z.real, z.imag)), rel=1e-8)


def test_lqr_baseline_metrics_match_shaping_md():
    # SHAPING.md's table is continuous and unsaturated; the 2 ms loop is within a few ms
    ref = control.step_reference(STEP, 1.5, DT)
    m = control.loop_metrics(control.closed_loop(Q, K_LQR, ref))
    assert float(m.tip_settling_s) == pytest.approx(0.374, abs=0.005)
    assert float(m.tip_overshoot_pct) == pytest.approx(8.3, abs=0.4)
    assert float(m.max_alpha_deg) == pytest.approx(3.07, abs=0.03)
    assert float(m.max_voltage) == pytest.approx(4.55, abs=0.01)
    # over the Ks, Jl x {0.8, 1, 1.2} grid the LQR worst case is 0.68 s and 18 % (issue 6)
    grid = control.grid_samples(Q, {"Ks": 0.2, "Jl": 0.2})
    worst = control.loop_metrics(control.closed_loop(grid, K_LQR, ref)).worst()
    assert worst.tip_settling_s == pytest.approx(0.68, abs=0.01)
    assert worst.tip_overshoot_pct == pytest.approx(18.4, abs=0.5)
    # with Ks x 0.8 alone (SHAPING.md's worst case of +-20 %): 0.581 s, 13.7 %
    low = control.loop_metrics(control.closed_loop(Q.replace(Ks=0.8 * Q.Ks), K_LQR, ref))
    assert float(low.tip_settling_s) == pytest.approx(0.581, abs=0.01)
    assert float(low.tip_overshoot_pct) == pytest.approx(13.7, abs=0.5)


def test_loop_metrics_say_when_the_tip_does_not_settle():
    ref = control.step_reference(STEP, 0.3, DT)  # far too short for the LQR loop
    m = control.loop_metrics(control.closed_loop(Q, K_LQR, ref))
    assert math.isnan(float(m.tip_settling_s))
    assert m.to_dict()["tip_settling_s"] is None


def test_tuned_gains_meet_the_nominal_targets():
    result = control.tune(Q)
    m = result.metrics
    assert result.feasible
    assert float(m.tip_settling_s) <= 0.25
    assert float(m.tip_overshoot_pct) <= 2.0
    assert float(m.max_alpha_deg) <= 3.0
    assert float(m.max_voltage) <= 10.0 + 1e-12
    assert float(result.baseline_metrics.tip_settling_s) == pytest.approx(0.374, abs=0.005)
    # the design holds on the nonlinear plant (g = 0 here: only the same dynamics) and is
    # stable with the rig's dirty-derivative velocities
    ref = control.step_reference(STEP, 1.5, DT)
    filtered = control.loop_metrics(control.closed_loop(Q, result.gains, ref,
                                                        velocity="filtered"))
    assert math.isfinite(float(filtered.tip_settling_s))


def test_robust_tuning_over_the_ks_jl_grid_meets_the_targets():
    grid = control.grid_samples(Q, {"Ks": 0.2, "Jl": 0.2})
    result = control.tune(Q, samples=grid, max_overshoot_pct=2.5)
    w = result.worst_case
    assert result.feasible
    assert w.tip_settling_s <= 0.50
    assert w.tip_overshoot_pct <= 2.5
    assert w.max_alpha_deg <= 3.0
    assert result.baseline_worst_case.tip_settling_s > 0.65  # LQR: 0.68 s
    assert result.sample_metrics.tip_settling_s.shape == (9,)


def test_co_designed_shaper_beats_lqr_with_zv_and_zvd_at_once():
    k = control.lqr(Q)
    wn, zeta = control.loop_mode(Q, k)
    assert wn / (2 * math.pi) == pytest.approx(2.952, abs=1e-3) and zeta == pytest.approx(
        0.5039, abs=1e-4)
    baselines = {}
    for name, make in (("zv", shaping.zv), ("zvd", shaping.zvd)):
        ref = control.step_reference(STEP, 1.5, DT, shaper=make(wn, zeta))
        baselines[name] = control.loop_metrics(control.closed_loop(Q, k, ref))
    # SHAPING.md (continuous): LQR + ZV 0.315 s, 2.64 deg; LQR + ZVD 0.417 s, 2.28 deg
    assert float(baselines["zv"].tip_settling_s) == pytest.approx(0.315, abs=0.01)
    assert float(baselines["zvd"].max_alpha_deg) == pytest.approx(2.28, abs=0.03)
    result = control.tune(Q, shaper=shaping.zv(wn, zeta), co_design=True, max_alpha_deg=2.2)
    m = result.metrics
    assert result.feasible and result.shaper.name == "co-designed"
    assert float(np.sum(result.shaper.amplitudes)) == pytest.approx(1.0)
    assert np.all(np.asarray(result.shaper.amplitudes) >= 0)
    for base in baselines.values():
        assert float(m.tip_settling_s) < float(base.tip_settling_s)
        assert float(m.max_alpha_deg) < float(base.max_alpha_deg)
    assert float(m.tip_overshoot_pct) <= 2.0


def test_tuning_on_the_nonlinear_plant_pushes_through_hub_friction():
    rough = Q.replace(Tc=0.03, Jh=2.084e-3, Beq=0.015)  # a real SRV02's hub
    ref = control.step_reference(STEP, 1.5, DT)
    linear = control.tune(rough, samples=control.grid_samples(rough, {"Ks": 0.2, "Jl": 0.2}),
                          max_overshoot_pct=2.5)
    stuck = control.loop_metrics(control.closed_loop(rough, linear.gains, ref,
                                                     method="ode"))
    assert math.isnan(float(stuck.tip_settling_s))  # friction holds the low-gain design back
    result = control.tune(rough, method="ode")
    m = result.metrics
    assert result.feasible and float(m.tip_settling_s) <= 0.5
    assert float(m.tip_overshoot_pct) <= 2.0 and float(m.max_alpha_deg) <= 3.0


def test_forward_and_reverse_mode_give_the_nonlinear_tuning_loss_the_same_gradient():
    """The single-plant nonlinear design takes its gradient in forward mode (faster there):
    it must be the reverse-mode gradient, and both the central finite difference."""
    from sysid.control import _loss, _tune
    from sysid.plants import get_plant

    rough = Q.replace(Tc=0.03, Jh=2.084e-3, Beq=0.015)
    problem = _tune._tuning_problem(
        rough, None, get_plant(None), None, step=STEP, dt=DT, vmax=10.0, horizon=0.6,
        settle_band=0.0125, max_alpha_deg=3.0, max_overshoot_pct=2.0, stability_margin=3.0,
        velocity="filtered", method="ode", design_substeps=4, max_samples=1e9, integral=True)
    assert _loss.use_forward_mode(method="ode", plants=1, size=5)
    assert not _loss.use_forward_mode(method="zoh", plants=1, size=5)
    assert not _loss.use_forward_mode(method="ode", plants=9, size=5)

    def loss_and_gradient(z, forward):
        value, gradient = _loss._tuning_loss(
            jnp.asarray(z), 0.3, problem.design_set, problem.scale, None, problem.step,
            problem.limits, problem.ad, problem.bd, plant=problem.plant, n=problem.n,
            dt=problem.dt, vmax=problem.vmax, velocity=problem.velocity, co_design=False,
            n_impulses=0, method="ode", substeps=problem.substeps,
            integral_zone=problem.integral_zone, forward_mode=forward)
        return float(value), np.asarray(gradient)

    z = np.array([1.3, 0.8, 1.1, 0.9, 2.0])
    value, forward = loss_and_gradient(z, True)
    reverse_value, reverse = loss_and_gradient(z, False)
    assert value > 0 and value == pytest.approx(reverse_value, rel=1e-12)
    np.testing.assert_allclose(forward, reverse, rtol=1e-9, atol=1e-9 * np.abs(reverse).max())
    for i in range(z.size):
        h = 1e-6 * abs(z[i])
        up, down = z.copy(), z.copy()
        up[i] += h
        down[i] -= h
        difference = (loss_and_gradient(up, True)[0] - loss_and_gradient(down, True)[0]) / (2 * h)
        assert difference == pytest.approx(forward[i], rel=1e-4, abs=1e-6 * np.abs(forward).max())


def test_shaped_reference_is_exact_on_the_grid_and_keeps_the_final_value():
    sh = shaping.Shaper(np.array([0.3, 0.7]), np.array([0.0, 0.1]))
    ref = np.asarray(control.step_reference(2.0, 199 * DT, DT, shaper=sh))
    assert ref.shape == (200,)
    assert ref[0] == pytest.approx(0.6) and ref[49] == pytest.approx(0.6)
    assert ref[50] == pytest.approx(2.0) and ref[-1] == pytest.approx(2.0)


@pytest.mark.parametrize("kwargs,match", [
    (dict(method="flexible"), "method"),
    (dict(velocity="guess"), "velocity"),
    (dict(dt=0.0), "dt"),
    (dict(vmax=-1.0), "vmax"),
    (dict(filter_hz=400.0), "Nyquist"),
    (dict(substeps=-1), "substeps"),
])
def test_closed_loop_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        control.closed_loop(Q, K_LQR, np.ones(10), **kwargs)


def test_tune_and_grid_bad_input():
    with pytest.raises(ValueError, match="step"):
        control.tune(Q, step=0.0)
    with pytest.raises(ValueError, match="co_design"):
        control.tune(Q, co_design=True)
    with pytest.raises(ValueError, match="method"):
        control.tune(Q, method="flexible")
    with pytest.raises(ValueError, match="unknown parameter"):
        control.grid_samples(Q, {"Kx": 0.2})
    with pytest.raises(ValueError, match="spread"):
        control.grid_samples(Q, {"Ks": 1.5})
    with pytest.raises(ValueError, match="gains"):
        control.closed_loop(Q, np.ones(3), np.ones(10))
    only_ks = control.grid_samples(Q, {"Ks": 0.1}, levels=3)
    np.testing.assert_allclose(only_ks.Ks, Q.Ks * np.array([0.9, 1.0, 1.1]))
    assert float(only_ks.Jl) == Q.Jl


# --- every plant: a two-mode link and a plant defined here ----------------------------------

FL2 = "flexlink:2"
JL2 = 2.4e-4
# mode 2 with the hub held at 6.3 x mode 1's frequency (4.08 Hz -> 25.7 Hz)
P2 = Q.replace(Jl2=JL2, Ks2=JL2 * 6.3**2 * Q.Ks / Q.Jl, Bl2=1e-5, c2=0.5)
# the same link on the vertical rig (gravity on mode 1)
V2 = V.replace(Jl2=JL2, Ks2=JL2 * 6.3**2 * V.Ks / V.Jl, Bl2=1e-5, c2=0.5)


def link_loop(params, gains, reference, *, dt, vmax, filtered=False, hz=50.0, zeta=0.9):
    """A plain numpy loop for flexlink:2: scipy's expm for the plant, cont2discrete for the
    filter, a list as the delay line, the gauge read as gs (alpha1 + c2 alpha2)."""
    lin = sysid.linear_model(params, plant=FL2)
    a, b = np.asarray(lin.A), np.asarray(lin.B)
    m = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, 7))]]) * dt)
    ad, bd = m[:6, :6], m[:6, 6]
    w = 2 * math.pi * hz
    fa, fb, _, _, _ = scipy.signal.cont2discrete(
        (np.array([[0, 1], [-w * w, -2 * zeta * w]]), np.array([[0], [w * w]]),
         np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    gs, c2 = params.gs, params.c2
    line = [0.0] * params.delay
    x = np.zeros(6)
    filters = [np.zeros(2), np.zeros(2)]
    xs, us = [], []
    for r in reference:
        measured = np.array([x[0], gs * (x[1] + c2 * x[2])])
        if filtered:
            estimate = np.array([measured[0], measured[1] / gs, 0.0,
                                 filters[0][1], filters[1][1] / gs, 0.0])
            filters = [fa @ f + fb[:, 0] * y for f, y in zip(filters, measured, strict=True)]
        else:
            estimate = x
        u = float(np.clip(gains @ (np.array([r, 0, 0, 0, 0, 0]) - estimate), -vmax, vmax))
        line.append(u)
        applied = line.pop(0) + params.u0
        xs.append(x)
        us.append(u)
        x = ad @ x + bd * applied
    return np.array(xs), np.array(us)


def test_lqr_weights_follow_the_plant_state_layout():
    q, r = control.lqr_weights()
    np.testing.assert_array_equal(q, np.diag([170.0, 50.0, 0.2, 2.0]))
    np.testing.assert_array_equal(r, [[1.0]])
    np.testing.assert_array_equal(control.lqr_weights("flexlink:1")[0], q)
    np.testing.assert_array_equal(control.lqr_weights(FL2)[0],
                                  np.diag([170.0, 50.0, 50.0, 0.2, 2.0, 2.0]))
    np.testing.assert_array_equal(control.lqr_weights("flexlink:3")[0],
                                  np.diag([170.0, 50, 50, 50, 0.2, 2, 2, 2]))


def test_two_mode_lqr_equals_python_control_and_its_loop_is_stable():
    weights = np.diag([170.0, 50.0, 50.0, 0.2, 2.0, 2.0])
    ad, bd = (np.asarray(v) for v in sysid.discretize(P2, DT, plant=FL2))
    k_ct, _, poles = ct.dlqr(ad, bd[:, None], weights, 1)
    k = control.lqr(P2, dt=DT, plant=FL2)
    assert k.shape == (6,)
    np.testing.assert_allclose(k, k_ct[0], rtol=1e-8)
    closed = np.linalg.eigvals(ad - bd[:, None] @ k[None])
    assert np.max(np.abs(closed)) < 0.9999  # inside the unit circle
    np.testing.assert_allclose(np.sort_complex(closed), np.sort_complex(poles), rtol=1e-8)
    lin = sysid.linear_model(P2, plant=FL2)
    k_c, _, _ = ct.lqr(np.asarray(lin.A), np.asarray(lin.B), weights, 1)
    np.testing.assert_allclose(control.lqr(P2, plant=FL2), k_c[0], rtol=1e-8)
    # pole placement on the six states reaches the poles asked for
    wanted = np.array([-12 + 16j, -12 - 16j, -20, -25, -30 + 150j, -30 - 150j])
    placed = control.place(P2, wanted, plant=FL2)
    got = np.linalg.eigvals(np.asarray(lin.A) - np.asarray(lin.B) @ placed[None])
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(wanted), rtol=1e-7)


def test_two_mode_loop_zoh_and_ode_agree_for_a_small_step():
    k = control.lqr(V2, plant=FL2)
    small = control.step_reference(math.radians(2.0), 1.0, DT, plant=FL2)
    lin = control.closed_loop(V2, k, small, plant=FL2)
    nl = control.closed_loop(V2, k, small, plant=FL2, method="ode")
    assert lin.x.shape == nl.x.shape == (small.size, 6)
    assert lin.state_names == ("theta", "alpha1", "alpha2", "theta_dot", "alpha1_dot",
                               "alpha2_dot")
    # gravity's sin(theta + alpha1) is within 0.1 % of linear at 2 degrees
    assert float(jnp.max(jnp.abs(lin.tip - nl.tip))) < 2e-3 * math.radians(2.0)
    assert float(jnp.max(jnp.abs(lin.alpha - nl.alpha))) < 2e-3 * float(
        jnp.max(jnp.abs(lin.alpha)))
    # the tip and the gauge are the plant's outputs: theta + alpha1 + alpha2, alpha1 + c2 alpha2
    x = np.asarray(lin.x)
    np.testing.assert_allclose(lin.tip, x[:, 0] + x[:, 1] + x[:, 2], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(lin.alpha, x[:, 1] + 0.5 * x[:, 2], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("delay,u0,filtered", [(1, 0.0, False), (1, 0.0, True),
                                               (2, 0.3, False)])
def test_two_mode_loop_with_delay_matches_a_hand_rolled_buffer(delay, u0, filtered):
    params = P2.replace(delay=delay, u0=u0, gs=1.1)
    k = control.lqr(params, plant=FL2)
    ref = control.step_reference(STEP, 0.6, DT, plant=FL2)
    ours = control.closed_loop(params, k, ref, plant=FL2, vmax=3.0,
                               velocity="filtered" if filtered else "exact")
    xs, us = link_loop(params, k, np.asarray(ref), dt=DT, vmax=3.0, filtered=filtered)
    np.testing.assert_allclose(np.asarray(ours.x), xs, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ours.u), us, rtol=1e-9, atol=1e-12)
    # the delay matters: without it the record differs by far more than the tolerance
    prompt = control.closed_loop(params.replace(delay=0), k, ref, plant=FL2, vmax=3.0,
                                 velocity="filtered" if filtered else "exact")
    assert float(jnp.max(jnp.abs(prompt.x - ours.x))) > 1e-3


def test_voltage_bias_shifts_the_rest_as_the_static_gain_predicts():
    u0 = 0.5
    params = P2.replace(u0=u0)
    k = control.lqr(params, plant=FL2)
    loop = control.closed_loop(params, k, np.zeros(round(3.0 / DT) + 1), plant=FL2)
    # equilibrium of x' = A x + B (u0 - K x): x = -(A - B K)^-1 B u0
    lin = sysid.linear_model(params, plant=FL2)
    a, b = np.asarray(lin.A), np.asarray(lin.B)
    expected = -np.linalg.solve(a - b @ k[None], b[:, 0] * u0)
    np.testing.assert_allclose(np.asarray(loop.x[-1]), expected, atol=1e-7)
    # with g = 0 the springs are relaxed at rest and the loop must cancel the bias:
    # u = -u0, theta = u0 / K_theta, no deflection
    assert float(loop.u[-1]) == pytest.approx(-u0, abs=1e-6)
    assert expected[0] == pytest.approx(u0 / k[0], rel=1e-9)
    assert abs(expected[0]) > 0.03 and np.max(np.abs(expected[1:])) < 1e-9


def test_short_tune_on_a_two_mode_link_beats_its_lqr_start():
    reports = []
    result = control.tune(P2, plant=FL2, horizon=1.0, max_rounds=3, progress=reports.append)
    base, m = result.baseline_metrics, result.metrics
    np.testing.assert_allclose(result.baseline_gains, control.lqr(P2, plant=FL2))
    # the LQR start breaks the 2 % overshoot and the 3 degree deflection limit ...
    assert float(base.tip_overshoot_pct) == pytest.approx(8.4, abs=0.3)
    assert float(base.max_alpha_deg) == pytest.approx(3.09, abs=0.03)
    # ... the tuned gains meet both and settle faster
    assert result.feasible and result.gains.shape == (6,)
    assert float(m.tip_overshoot_pct) <= 2.0 and float(m.max_alpha_deg) <= 3.0
    assert float(m.tip_settling_s) < float(base.tip_settling_s) - 0.05
    # progress: one report per solve, in the one protocol
    assert [p.iteration for p in reports] == list(range(1, len(result.history) + 1))
    assert all(p.task == "tune" and p.stage == "target" for p in reports)
    assert set(reports[-1].detail) == {"target", "met", "settling", "evaluations"}
    assert reports[-1].detail["evaluations"] == result.evaluations
    assert "settling target" in reports[-1].message and reports[-1].loss >= 0
    doc = result.to_dict(params="P2")
    assert doc["plant"] == FL2 and len(doc["K"]) == 6 and doc["states"][2] == "alpha2"
    assert doc["step_deg"] == 20.0 and doc["params"] == "P2" and doc["feasible"]


class Motor(sysid.plants.Plant):
    """A rigid hub (states theta, theta_dot): the smallest plant the loop must handle."""

    spec = "motor"
    state_names = ("theta", "theta_dot")
    output_names = ("theta",)
    measured = ("theta",)
    param_names = ("Jh", "Beq", "Km", "Kt", "Kg", "Rm", "eta_g", "eta_m")
    hub_position = 0
    hub_rate = 1

    def coefficients(self, params):
        gain, damping = sysid.plants.motor_gains(params)
        return (gain / params.Jh, (params.Beq + damping) / params.Jh)

    def rates(self, coefficients, x, u, *, coulomb_smoothing):
        gain, damping = coefficients
        return (x[1], gain * u - damping * x[1])

    def output_matrix(self, params):
        return jnp.array([[1.0, 0.0]])


def test_a_plant_defined_outside_the_package_runs_the_loop():
    motor = Motor()
    q, _ = control.lqr_weights(motor)
    np.testing.assert_array_equal(q, np.diag([170.0, 0.2]))
    k = control.lqr(Q, plant=motor)
    lin = motor.linear_model(Q)
    k_ct, _, _ = ct.lqr(np.asarray(lin.A), np.asarray(lin.B), q, 1)
    np.testing.assert_allclose(k, k_ct[0], rtol=1e-8)
    ref = control.step_reference(STEP, 0.5, DT, plant=motor)
    exact = control.closed_loop(Q, k, ref, plant=motor)
    filtered = control.closed_loop(Q, k, ref, plant=motor, velocity="filtered")
    ode = control.closed_loop(Q, k, ref, plant=motor, method="ode")
    assert exact.x.shape == (ref.size, 2)
    np.testing.assert_allclose(exact.tip, exact.x[:, 0])  # no tip output: the hub
    assert float(jnp.max(jnp.abs(exact.alpha))) == 0.0
    assert float(exact.tip[-1]) == pytest.approx(STEP, rel=1e-3)
    assert float(filtered.tip[-1]) == pytest.approx(STEP, rel=1e-2)
    assert float(jnp.max(jnp.abs(ode.x - exact.x))) < 1e-6
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        control.closed_loop(Q, np.ones(4), ref, plant=motor)


def test_the_stability_constraint_sees_the_delay_line():
    # tune's sampled closed-loop matrix with a d-sample delay line: its powers are the loop
    params = P2.replace(delay=2)
    k = control.lqr(params, plant=FL2)
    ad, bd = sysid.discretize(params, DT, plant=FL2)
    m = np.asarray(_sampled_loop_matrix(ad[None], bd[None], jnp.asarray(k), 2))[0]
    assert m.shape == (8, 8)
    x0 = np.array([0.1, 0.01, 0.0, 0.0, 0.0, 0.0])
    loop = control.closed_loop(params, k, np.zeros(80), x0=x0, plant=FL2, vmax=1e9)
    s, xs = np.r_[x0, 0.0, 0.0], []
    for _ in range(80):
        xs.append(s[:6])
        s = m @ s
    np.testing.assert_allclose(np.array(xs), np.asarray(loop.x), rtol=1e-9, atol=1e-14)
    # two samples of delay cost the LQR loop damping: its slowest pole moves out
    prompt = np.asarray(_sampled_loop_matrix(ad[None], bd[None], jnp.asarray(k), 0))[0]
    assert np.max(np.abs(np.linalg.eigvals(m))) > np.max(np.abs(np.linalg.eigvals(prompt)))


# --- integral action ---------------------------------------------------------------------------


def integral_reference_loop(params, gains, reference, *, dt, vmax, zone):
    """The law with integral action written out sample by sample: u = clip(K (x_ref − x) +
    Ki ξ), ξ += dt e unless saturated with e pushing further or |e| > zone."""
    ad, bd = (np.asarray(m) for m in sysid.discretize(params, dt))
    k, ki = np.asarray(gains[:4]), float(gains[4])
    x, xi, us, xs = np.zeros(4), 0.0, [], []
    for r in np.asarray(reference):
        xs.append(x)
        raw = k[0] * (r - x[0]) - k[1:] @ x[1:] + ki * xi
        e = r - x[0]
        if not ((abs(raw) > vmax and np.sign(ki * e) == np.sign(raw)) or abs(e) > zone):
            xi += dt * e
        u = float(np.clip(raw, -vmax, vmax))
        us.append(u)
        x = ad @ x + bd * (u + float(params.u0))
    return np.array(xs), np.array(us)


@pytest.mark.parametrize("vmax, zone", [(10.0, math.inf), (2.0, math.inf), (10.0, 0.02)])
def test_integral_action_matches_the_law_written_out(vmax, zone):
    biased = Q.replace(u0=0.5)
    gains = np.append(K_LQR, 2.0 * K_LQR[0])
    reference = control.step_reference(STEP, 2.0, DT)
    loop = control.closed_loop(biased, gains, reference, vmax=vmax, integral_zone=zone)
    x, u = integral_reference_loop(biased, gains, reference, dt=DT, vmax=vmax, zone=zone)
    np.testing.assert_allclose(np.asarray(loop.u), u, atol=1e-10)
    np.testing.assert_allclose(np.asarray(loop.x), x, atol=1e-12)
    if vmax == 2.0:
        assert np.abs(u).max() == pytest.approx(2.0)  # saturated, so the anti-windup acted


def test_integral_action_removes_the_offset_a_bias_leaves():
    biased = Q.replace(u0=0.5)
    reference = control.step_reference(STEP, 3.0, DT)
    plain = control.closed_loop(biased, K_LQR, reference)
    offset = math.degrees(float(plain.tip[-1]) - STEP)
    assert offset > 1.0  # full-state feedback alone: 0.5 V of bias holds the hub 2° off
    design = control.tune(biased, integral=True)
    assert design.feasible and design.gains.size == 5
    assert float(design.metrics.tip_settling_s) <= 0.3
    loop = control.closed_loop(biased, design.gains, reference)
    assert abs(math.degrees(float(loop.tip[-1]) - STEP)) < 0.01
    document = design.to_dict()
    assert document["Ki"] == pytest.approx(design.gains[4]) and len(document["K"]) == 4
    assert document["integral_zone_deg"] == pytest.approx(1.0)
    from sysid.certify import LoopDesign

    replayed = LoopDesign.from_dict(document)
    assert replayed.gains == tuple(design.gains)
    assert replayed.integral_zone == pytest.approx(math.radians(1.0))


@pytest.mark.parametrize("delay", [0, 2])
def test_the_stability_constraint_sees_the_integrator(delay):
    ad, bd = (np.asarray(m) for m in sysid.discretize(Q, DT))
    gains = np.append(K_LQR, 5.0)
    # the augmented loop written independently: [x, line, ξ] with ξ⁺ = ξ − dt θ
    n = 4 + delay + 1
    m = np.zeros((n, n))
    command = np.concatenate([-K_LQR, np.zeros(delay), [5.0]])
    if delay:
        m[:4, :4], m[:4, 4] = ad, bd
        for i in range(delay - 1):
            m[4 + i, 5 + i] = 1.0
        m[3 + delay] = command
    else:
        m[:4] = np.concatenate([ad, np.zeros((4, 1))], 1) + np.outer(bd, command)
    m[-1, 0], m[-1, -1] = -DT, 1.0
    ours = np.asarray(_sampled_loop_matrix(jnp.asarray(ad)[None], jnp.asarray(bd)[None],
                                           jnp.asarray(gains), delay, hub=0, dt=DT))[0]
    expected = np.sort_complex(np.linalg.eigvals(m))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(ours)), expected, atol=1e-9)


# --- two degrees of freedom ----------------------------------------------------------------------


def test_two_degree_of_freedom_loop_matches_the_law_written_out():
    reference = control.step_reference(STEP, 1.0, DT)
    n = reference.size
    u_ff, x_ref = control.feedforward_pair(Q, 4.0 * np.sin(np.linspace(0, 3, 100)), n,
                                           dt=DT)
    plant = Q.replace(Ks=1.2 * Q.Ks, u0=0.2)  # not the model x_ref came from
    loop = control.closed_loop(plant, K_LQR, reference, feedforward=u_ff,
                               state_reference=x_ref, vmax=3.0)
    ad, bd = (np.asarray(m) for m in sysid.discretize(plant, DT))
    x, xs, us = np.zeros(4), [], []
    for k in range(n):
        xs.append(x)
        u = float(np.clip(u_ff[k] + K_LQR @ (np.asarray(x_ref[k]) - x), -3.0, 3.0))
        us.append(u)
        x = ad @ x + bd * (u + 0.2)
    np.testing.assert_allclose(np.asarray(loop.u), us, atol=1e-10)
    np.testing.assert_allclose(np.asarray(loop.x), xs, atol=1e-12)
    # on the model it came from, the pair is tracked exactly: feedback has nothing to do
    exact = control.closed_loop(Q, K_LQR, reference, feedforward=u_ff, state_reference=x_ref)
    np.testing.assert_allclose(np.asarray(exact.x), np.asarray(x_ref), atol=1e-12)
    with pytest.raises(sysid.ArgumentError, match="together"):
        control.closed_loop(Q, K_LQR, reference, feedforward=u_ff)


def test_the_bound_input_as_feedforward_settles_the_nominal_loop_at_the_bound():
    # the LP input with a little margin (1.9 % band and overshoot, 2.95°), its nominal
    # response as x_ref: the nominal loop settles where no input can beat by more than 1 %
    bound = control.time_bound(Q, band=0.019, max_overshoot=0.019,
                               max_alpha=math.radians(2.95))
    reference = control.step_reference(STEP, 1.5, DT)
    u_ff, x_ref = control.feedforward_pair(Q, bound.u, reference.size, dt=DT,
                                           hold=bound.u_hold)
    m = control.loop_metrics(control.closed_loop(Q, K_LQR, reference, feedforward=u_ff,
                                                 state_reference=x_ref))
    exact_bound = control.time_bound(Q).settling_s
    assert float(m.tip_settling_s) <= 1.02 * exact_bound  # issue 17's nominal: ≤ 0.21 s
    assert float(m.tip_overshoot_pct) <= 2.0 and float(m.max_alpha_deg) <= 3.0


def replay_two_dof(params, document, n):
    """A tune --feedforward JSON replayed sample by sample: u_ff then its last value, x_ref
    then its last row, on the exact ZOH of ``params``."""
    ad, bd = (np.asarray(m) for m in sysid.discretize(params, DT))
    k = np.asarray(document["K"])
    u_ff, x_ref = np.asarray(document["u_ff"]), np.asarray(document["x_ref"])
    x, tip = np.zeros(4), []
    for i in range(n):
        tip.append(x[0] + x[1])
        j = min(i, len(u_ff) - 1)
        u = float(np.clip(u_ff[j] + k @ (x_ref[j] - x), -10, 10))
        x = ad @ x + bd * u
    tip = np.array(tip)
    outside = np.flatnonzero(np.abs(tip - STEP) > 0.02 * STEP)
    return (outside[-1] + 1) * DT, 100 * (tip.max() - STEP) / STEP


def test_feedforward_design_settles_near_the_bound_and_replays_from_its_json():
    design = control.tune(Q, feedforward=True)
    bound = control.time_bound(Q).settling_s
    settle = float(design.metrics.tip_settling_s)
    assert design.feasible and settle <= 0.21 and settle <= 1.06 * bound  # issue 17
    document = design.to_dict()
    assert document["law"].startswith("u = u_ff + K")
    # x_ref is the nominal model's own response to u_ff
    x = np.asarray(sysid.simulate(Q, np.asarray(document["u_ff"]), dt=DT).x)
    np.testing.assert_allclose(np.asarray(document["x_ref"]), x, atol=1e-12)
    replayed, overshoot = replay_two_dof(Q, document, 3000)  # 6 s, past the pair's end
    # loop_metrics interpolates the band crossing between samples; the replay counts samples
    assert settle <= replayed <= settle + DT and overshoot <= 2.0
    with pytest.raises(sysid.ArgumentError, match="shaper"):
        control.tune(Q, feedforward=True, shaper=shaping.zv(30.0, 0.1))


def test_robust_feedforward_design_beats_the_common_input_and_holds_between_grid_points():
    grid = control.grid_samples(Q, {"Ks": 0.2, "Jl": 0.2})
    design = control.tune(Q, samples=grid, feedforward=True)
    worst = design.worst_case
    assert design.feasible and float(worst.tip_settling_s) <= 0.30  # issue 17: <= 0.30 s
    assert float(worst.tip_overshoot_pct) <= 2.0 and float(worst.max_alpha_deg) <= 3.0
    fine = control.grid_samples(Q, {"Ks": 0.2, "Jl": 0.2}, levels=7)
    between = control.loop_metrics(control.closed_loop(
        fine, design.gains, control.step_reference(STEP, 1.5, DT),
        feedforward=design.feedforward, state_reference=design.state_reference)).worst()
    assert float(between.tip_settling_s) <= 0.30
    assert float(between.tip_overshoot_pct) <= 2.0 and float(between.max_alpha_deg) <= 3.0
