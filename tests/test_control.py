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
