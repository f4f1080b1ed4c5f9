"""The simulator against MODEL.md §6, python-control, expm, energy and finite differences."""

import json
import os
import subprocess
import sys
import textwrap

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import sysid

Q = sysid.load_params("quanser2010")
V = sysid.load_params("thesis_vertical")
DT = 0.002


def _ramp_input(n, seed=0):
    """A seeded sequence of ±0.5 V levels held for 20 samples, plus a little noise."""
    rng = np.random.default_rng(seed)
    levels = rng.choice([-0.5, 0.5], size=-(-n // 20))
    return np.repeat(levels, 20)[:n] + 0.05 * rng.standard_normal(n)


# --- MODEL.md §6 reference numbers ------------------------------------------------------------

def test_zoh_matrices_quanser2010():
    ad, bd = (np.asarray(a) for a in sysid.discretize(Q, DT))
    np.testing.assert_allclose(ad[2], [0, 0.93963277, 0.94688815, 9.4854705e-4], rtol=1e-7)
    np.testing.assert_allclose(ad[3], [0, -2.2527017, 0.05308827, 0.99773789], rtol=1e-7)
    np.testing.assert_allclose(
        bd, [9.7614454e-5, -9.7592920e-5, 0.096718707, -0.096675759], rtol=1e-7)
    lin = sysid.linear_model(Q)
    aug = np.zeros((5, 5))
    aug[:4, :4], aug[:4, 4] = lin.A, lin.B[:, 0]
    exact = scipy.linalg.expm(aug * DT)
    np.testing.assert_allclose(ad, exact[:4, :4], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, exact[:4, 4], rtol=1e-12, atol=1e-16)


@pytest.mark.parametrize("scale", [0.0, 1e-3, 0.3, 3.0, 30.0])
def test_batched_expm_matches_scipy_and_jax_gradients(scale):
    from sysid.zoh import expm

    rng = np.random.default_rng(7)
    m = rng.standard_normal((40, 6, 6)) * scale
    exact = np.stack([scipy.linalg.expm(a) for a in m])
    got = np.asarray(expm(m))
    # relative to each matrix's largest entry; scaling and squaring loses ~‖M‖ ε
    error = np.abs(got - exact).max((1, 2)) / np.abs(exact).max((1, 2))
    assert error.max() < 1e-15 * max(1.0, 40 * scale**2)
    direction = rng.standard_normal((6, 6))
    ours = jax.jvp(lambda a: expm(a), (jnp.asarray(m[0]),), (jnp.asarray(direction),))[1]
    theirs = jax.jvp(jax.scipy.linalg.expm, (jnp.asarray(m[0]),), (jnp.asarray(direction),))[1]
    np.testing.assert_allclose(ours, theirs, rtol=1e-10, atol=1e-12 * np.abs(theirs).max())
    assert np.all(np.isnan(np.asarray(expm(np.full((2, 2), 1e12)))))  # past the squarings


# MODEL.md's small α and α̇ entries are off by up to 5e-10 absolute (an expm loop and a
# DOP853 solve at rtol 1e-13 both give α̇ = 8.0023398e-5), hence atol = 1e-9 beside rtol.
STEP_AT_2S = [3.5263035, 5.3408199e-6, 1.8210440, 8.0023914e-5]


@pytest.mark.parametrize("method", ["zoh", "ode"])
def test_one_volt_step_quanser2010(method):
    traj = sysid.simulate(Q, np.ones(1001), dt=DT, method=method)
    assert traj.x.shape == (1001, 4) and float(traj.t[-1]) == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(traj.x[-1], STEP_AT_2S, rtol=1e-6, atol=1e-9)


def test_vertical_free_swing_from_one_radian():
    traj = sysid.simulate(V, np.zeros(501), dt=DT, x0=[0, 1, 0, 0], method="ode")
    np.testing.assert_allclose(traj.x[-1], [-0.0138336, 0.0024578, 0.0376038, -0.0106525],
                               atol=1e-5)


def test_vertical_half_volt_step_and_settling_to_the_equilibrium():
    traj = sysid.simulate(V, np.full(5001, 0.5), dt=DT, method="ode")
    np.testing.assert_allclose(
        traj.x[1500], [0.51279437, -0.063915977, 3.2320080e-3, -4.1250007e-4], atol=1e-6)
    np.testing.assert_allclose(traj.x[-1], sysid.static_equilibrium(V, 0.5), atol=1e-7)


def test_vertical_arm_goes_over_the_top_only_above_the_critical_voltage():
    below = sysid.simulate(V, np.full(5000, 0.9), dt=DT, method="ode")
    np.testing.assert_allclose(below.x[-1], sysid.static_equilibrium(V, 0.9), atol=1e-5)
    above = sysid.simulate(V, np.full(2500, 1.5), dt=DT, method="ode")
    assert float(above.tip[-1]) > 2 * np.pi


def test_pole_placement_and_lqr_gains_from_our_model():
    """MODEL.md §6 gains, recomputed by python-control from our (A, B) and (Ad, Bd)."""
    lin = sysid.linear_model(Q)
    ad, bd = sysid.discretize(Q, DT)
    poles = np.exp(np.array([-12 + 16j, -12 - 16j, -20, -25]) * DT)
    k_place = control.place(np.asarray(ad), np.asarray(bd)[:, None], poles)
    np.testing.assert_allclose(k_place[0], [5.8759834, -9.6400502, 0.3382178, -0.4607866],
                               rtol=1e-6)
    k_lqr, _, _ = control.lqr(np.asarray(lin.A), np.asarray(lin.B), np.diag([170, 50, 0.2, 2]),
                              1.0)
    np.testing.assert_allclose(k_lqr[0], [13.038405, -26.663931, 1.0225408, -0.452919],
                               rtol=1e-6)


# --- independent truths -----------------------------------------------------------------------

@pytest.mark.parametrize("params", [Q, V], ids=["quanser2010", "vertical"])
def test_zoh_matches_python_control_forced_response(params):
    n = 1500
    u = _ramp_input(n)
    x0 = np.array([0.1, -0.05, 0.2, 0.0])
    lin = sysid.linear_model(params)
    system = control.c2d(control.ss(np.asarray(lin.A), np.asarray(lin.B), np.asarray(lin.C),
                                    np.asarray(lin.D)), DT, "zoh")
    ref = control.forced_response(system, np.arange(n) * DT, u, X0=x0, return_x=True)
    traj = sysid.simulate(params, u, dt=DT, x0=x0)
    scale = np.max(np.abs(ref.states))
    np.testing.assert_allclose(traj.x, ref.states.T, rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(traj.tip, ref.outputs[2], rtol=0, atol=1e-11 * scale)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 50, 99, 1001])
def test_zoh_blocking_is_exact_for_any_length(n):
    ad, bd = (np.asarray(a) for a in sysid.discretize(V, DT))
    u = _ramp_input(n, seed=n)
    x = np.array([0.2, 0.1, -0.3, 0.4])
    expected = []
    for k in range(n):
        expected.append(x)
        x = ad @ x + bd * u[k]
    traj = sysid.simulate(V, u, dt=DT, x0=[0.2, 0.1, -0.3, 0.4])
    np.testing.assert_allclose(traj.x, np.array(expected), rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("n", [1, 26, 1013])
def test_multi_input_response_matches_the_recursion(n):
    from sysid.zoh import zoh_response

    rng = np.random.default_rng(n)
    ad, bd = (np.asarray(a) for a in sysid.discretize(V, DT))
    b = np.column_stack([bd, rng.normal(size=(4, 2))])  # three inputs, as the predictor's
    c = rng.normal(size=(2, 4))
    w = rng.normal(size=(3, n, 3))
    x0 = rng.normal(size=(3, 4))
    x = np.empty((3, n, 4))
    x[:, 0] = x0
    for k in range(n - 1):
        x[:, k + 1] = x[:, k] @ ad.T + w[:, k] @ b.T
    states = zoh_response(jnp.asarray(ad), jnp.asarray(b), jnp.asarray(w), jnp.asarray(x0))
    outputs = zoh_response(jnp.asarray(ad), jnp.asarray(b), jnp.asarray(w), jnp.asarray(x0),
                           jnp.asarray(c))
    np.testing.assert_allclose(states, x, rtol=0, atol=1e-12 * np.max(np.abs(x)))
    np.testing.assert_allclose(outputs, x @ c.T, rtol=0, atol=1e-12 * np.max(np.abs(x @ c.T)))


def test_discretize_called_outside_a_trace_compiles_once():
    from sysid.zoh import _discretize

    sysid.discretize(V, DT)
    before = _discretize._cache_size()
    ad, _ = sysid.discretize(V.replace(Ks=1.3 * V.Ks), 0.5 * DT)
    assert _discretize._cache_size() == before
    np.testing.assert_allclose(ad, scipy.linalg.expm(
        np.asarray(sysid.linearize(V.replace(Ks=1.3 * V.Ks)).A) * 0.5 * DT), rtol=1e-12,
        atol=1e-14)


def test_ode_equals_zoh_without_gravity_and_at_small_amplitude():
    u = _ramp_input(800)
    flat = V.replace(g=0.0)
    np.testing.assert_allclose(sysid.simulate(flat, u, dt=DT, method="ode").x,
                               sysid.simulate(flat, u, dt=DT).x, rtol=0, atol=2e-8)
    small = 1e-3 * u
    lin = sysid.simulate(V, small, dt=DT).x
    nonlin = sysid.simulate(V, small, dt=DT, method="ode").x
    assert np.max(np.abs(nonlin - lin)) < 1e-6 * np.max(np.abs(lin))


def test_ode_default_accuracy_against_a_tight_reference():
    u = _ramp_input(1000, seed=3)
    x0 = [0.0, 0.3, 0.0, 0.0]
    default = sysid.simulate(V, u, dt=DT, x0=x0, method="ode")
    tight = sysid.simulate(V, u, dt=DT, x0=x0, method="ode", rtol=1e-12, atol=1e-14)
    err = np.max(np.abs(np.asarray(default.x - tight.x)[..., :2]))
    assert err < 1e-6


def test_energy_is_conserved_without_damping_or_motor():
    conservative = V.replace(Beq=0.0, Bl=0.0, Tc=0.0, Kt=0.0)
    x0 = jnp.array([0.3, 1.2, 2.0, -3.0])  # a large swing: tip up to about 100°
    traj = sysid.simulate(conservative, np.zeros(1500), dt=DT, x0=x0, method="ode",
                          rtol=1e-11, atol=1e-13)
    e = np.asarray(sysid.energy(conservative, traj.x))
    assert np.ptp(traj.tip) > 2.0
    assert np.max(np.abs(e - e[0])) < 1e-8 * e[0]


def test_energy_balance_with_damping_and_motor():
    """E(T) − E(0) = ∫ ((τ − Beq θ̇) θ̇ − Bl α̇²) dt, the power integrated by Simpson's rule."""
    p = V.replace(Beq=2e-3, Bl=1e-3)
    u = _ramp_input(1000, seed=5)
    sub = 8
    fine = sysid.simulate(p, np.repeat(u, sub), dt=DT / sub, method="ode", rtol=1e-11,
                          atol=1e-13)
    coarse = sysid.simulate(p, u, dt=DT, method="ode", rtol=1e-11, atol=1e-13)
    e_fine = np.asarray(sysid.energy(p, fine.x))
    np.testing.assert_allclose(e_fine[::sub], sysid.energy(p, coarse.x), rtol=0, atol=1e-10)
    b_v, b_emf = (float(a) for a in sysid.motor_gains(p))
    rates = np.asarray(fine.x)[:, 2:]
    # sub-samples 0..sub of each hold interval, all under that interval's voltage
    idx = np.arange(len(u) - 1)[:, None] * sub + np.arange(sub + 1)
    th_d, al_d = rates[idx, 0], rates[idx, 1]
    power = ((b_v * u[:-1, None] - b_emf * th_d) - p.Beq * th_d) * th_d - p.Bl * al_d**2
    work = np.sum(scipy.integrate.simpson(power, dx=DT / sub, axis=1))
    change = e_fine[idx[-1, -1]] - e_fine[0]
    assert abs(change) > 1e-3
    assert work == pytest.approx(change, rel=1e-6)


# --- gradients --------------------------------------------------------------------------------

def _loss_factory(method, u, target):
    def loss(ks, jl, km, x0):
        p = V.replace(Ks=ks, Jl=jl, Km=km, Bl=1e-3)
        traj = sysid.simulate(p, u, dt=DT, x0=x0, method=method)
        return jnp.sum((traj.x[..., :2] - target) ** 2)
    return loss


@pytest.mark.parametrize("method", ["zoh", "ode"])
def test_gradients_match_finite_differences(method):
    n = 300
    u = _ramp_input(n, seed=1)
    target = 0.1 * np.sin(np.arange(n) * DT * 7)[:, None] * np.ones(2)
    loss = _loss_factory(method, u, target)
    args = (1.5, 0.006, 0.008, jnp.array([0.05, 0.2, 0.0, -0.1]))
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    for i in range(3):
        h = 1e-6 * args[i]
        up = list(args)
        down = list(args)
        up[i] += h
        down[i] -= h
        fd = (loss(*up) - loss(*down)) / (2 * h)
        assert float(grads[i]) == pytest.approx(float(fd), rel=2e-5), f"argument {i}"
    for j in range(4):
        e = jnp.zeros(4).at[j].set(1e-6)
        fd = (loss(*args[:3], args[3] + e) - loss(*args[:3], args[3] - e)) / 2e-6
        assert float(grads[3][j]) == pytest.approx(float(fd), rel=2e-5, abs=1e-8)


def test_gradient_through_10000_steps_fits_in_memory():
    u = jnp.asarray(_ramp_input(10_000, seed=2))

    def loss(ks, method):
        return jnp.sum(sysid.simulate(V.replace(Ks=ks), u, dt=DT, method=method).x ** 2)

    for method in ("zoh", "ode"):
        compiled = jax.jit(jax.grad(loss), static_argnums=1).lower(1.6, method).compile()
        stats = compiled.memory_analysis()
        if stats is None:
            pytest.skip("this backend reports no memory analysis")
        assert stats.temp_size_in_bytes < 64 * 2**20, (method, stats.temp_size_in_bytes)


# --- batching and compilation -----------------------------------------------------------------

@pytest.mark.parametrize("method", ["zoh", "ode"])
def test_batch_equals_loop(method):
    n = 200
    ks = np.array([[1.2], [1.6]])  # params batch (2, 1)
    u = np.stack([_ramp_input(n, seed=s) for s in range(3)])  # input batch (3, n)
    x0 = np.array([0.0, 0.4, 0.0, 0.0])
    batched = sysid.simulate(V.replace(Ks=ks), u, dt=DT, x0=x0, method=method)
    assert batched.x.shape == (2, 3, n, 4) and batched.u.shape == (2, 3, n)
    for i in range(2):
        for j in range(3):
            single = sysid.simulate(V.replace(Ks=float(ks[i, 0])), u[j], dt=DT, x0=x0,
                                    method=method)
            # ode batches share adaptive steps: equal to within the solver tolerance
            tol = 1e-12 if method == "zoh" else 1e-8
            np.testing.assert_allclose(batched.x[i, j], single.x, rtol=0, atol=tol)


def test_batched_initial_states_and_jl():
    x0 = np.array([[0, 0.1, 0, 0], [0, -0.2, 0.5, 0]])
    jl = np.array([0.005, 0.007])
    batched = sysid.simulate(V.replace(Jl=jl), np.zeros(100), dt=DT, x0=x0)
    for i in range(2):
        single = sysid.simulate(V.replace(Jl=jl[i]), np.zeros(100), dt=DT, x0=x0[i])
        np.testing.assert_allclose(batched.x[i], single.x, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("method", ["zoh", "ode"])
def test_second_call_with_new_values_does_not_recompile(method):
    from sysid.simulate import _simulate

    sysid.simulate(V.replace(Ks=np.array([1.5, 1.6])), np.zeros((2, 64)), dt=DT, method=method)
    before = _simulate._cache_size()
    traj = sysid.simulate(V.replace(Ks=np.array([1.1, 1.9]), Jl=0.004), np.ones((2, 64)),
                          dt=0.001, x0=[0.1, 0, 0, 0], method=method)
    assert _simulate._cache_size() == before
    assert float(traj.t[-1]) == pytest.approx(0.063)


def test_sharded_batch_equals_single_device(tmp_path):
    script = textwrap.dedent("""
        import json, sys
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        import sysid
        assert jax.device_count() == 4, jax.devices()
        p = sysid.load_params("thesis_vertical")
        ks = np.linspace(1.2, 2.0, 8)
        u = np.sin(np.arange(8 * 300).reshape(8, 300) * 0.01)
        out = {}
        for method in ("zoh", "ode"):
            plain = sysid.simulate(p.replace(Ks=ks), u, dt=0.002, method=method)
            sharded_ks, sharded_u = sysid.shard_batch((ks, u))
            sharded = sysid.simulate(p.replace(Ks=sharded_ks), sharded_u, dt=0.002,
                                     method=method)
            out[method] = {
                "max_diff": float(np.max(np.abs(np.asarray(sharded.x) - np.asarray(plain.x)))),
                "devices": len(sharded.x.sharding.device_set),
            }
        json.dump(out, sys.stdout)
    """)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu"}
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(run.stdout)
    for method in ("zoh", "ode"):
        assert result[method]["devices"] == 4
        assert result[method]["max_diff"] < 1e-12


# --- failures surface -------------------------------------------------------------------------

def test_unstable_parameters_raise_instead_of_returning_nan():
    with pytest.raises(sysid.ParamsError, match="'Ks'"):  # a physical law (audit P03)
        V.replace(Ks=-50.0, g=0.0)
    # a negative spring (exponential blow-up) set without construction, as tree_at and
    # jax.tree.map do: the simulator still raises rather than return NaN
    unstable = eqx.tree_at(lambda p: p.Ks, V.replace(g=0.0), -50.0)
    with pytest.raises(sysid.SimulationError, match="non-finite states"):
        sysid.simulate(unstable, np.zeros(4000), dt=DT, x0=[0, 0.1, 0, 0])
    with pytest.raises(sysid.SimulationError, match="non-finite states|solver failed"):
        sysid.simulate(unstable, np.zeros(4000), dt=DT, x0=[0, 0.1, 0, 0], method="ode")


def test_failures_inside_a_callers_jit_still_raise():
    run = jax.jit(lambda ks: sysid.simulate(V.replace(Ks=ks, g=0.0), jnp.zeros(20000), dt=DT,
                                            x0=jnp.array([0, 0.1, 0, 0])).x)
    assert np.all(np.isfinite(run(1.6)))
    with pytest.raises(Exception, match="non-finite states"):
        jax.block_until_ready(run(-50.0))


def test_solver_step_limit_is_reported():
    with pytest.raises(sysid.SimulationError, match="max_steps=1"):
        sysid.simulate(V, np.ones(10), dt=DT, method="ode", max_steps=1, rtol=1e-14, atol=1e-16)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [({"dt": 0.0}, "dt must be a positive"), ({"dt": -1.0}, "dt must be a positive"),
     ({"dt": DT, "method": "rk4"}, "method must be one of"),
     ({"dt": DT, "x0": [0, 0, 0]}, "x0 must have shape")],
)
def test_bad_arguments(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        sysid.simulate(Q, np.zeros(10), **kwargs)


def test_big_ode_batches_run_in_chunks_and_equal_single_runs(monkeypatch):
    import importlib

    simulate_module = importlib.import_module("sysid.simulate")
    monkeypatch.setattr(simulate_module, "_ODE_CHUNK", 2)
    simulate_module._simulate._clear_cache()
    ks = np.array([1.3, 1.5, 1.7, 1.9, 2.1])  # 5 trajectories: 3 chunks, the last padded
    u = np.stack([_ramp_input(120, seed=s) for s in range(5)])
    batched = sysid.simulate(V.replace(Ks=ks), u, dt=DT, x0=[0, 0.3, 0, 0], method="ode")
    simulate_module._simulate._clear_cache()
    for i in range(5):
        single = sysid.simulate(V.replace(Ks=ks[i]), u[i], dt=DT, x0=[0, 0.3, 0, 0],
                                method="ode")
        np.testing.assert_allclose(batched.x[i], single.x, rtol=0, atol=1e-8)


def test_ode_accuracy_when_single_steps_are_rejected():
    """Coulomb friction makes one step per sample too coarse: the adaptive pass takes over."""
    p = Q.replace(Tc=0.01)
    u = np.sign(np.sin(2 * np.pi * 0.5 * np.arange(2000) * DT))
    default = sysid.simulate(p, u, dt=DT, method="ode")
    tight = sysid.simulate(p, u, dt=DT, method="ode", rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(np.asarray(default.x - tight.x)[:, :2])) < 1e-6


def test_one_step_pass_is_exactly_diffrax_tsit5():
    """The unrolled first pass equals diffrax's own Tsit5 step of dt in each sample."""
    import diffrax

    u = _ramp_input(60, seed=4)
    x0 = jnp.array([0.1, 0.4, -0.2, 0.3])
    ours = sysid.simulate(V, u, dt=DT, x0=x0, method="ode")
    term = diffrax.ODETerm(lambda t, y, v: sysid.vector_field(V, y, v))
    x, expected = x0, []
    for u_k in u:
        expected.append(x)
        x = diffrax.diffeqsolve(term, diffrax.Tsit5(), 0.0, DT, DT, x, args=u_k,
                                stepsize_controller=diffrax.ConstantStepSize()).ys[-1]
    np.testing.assert_allclose(ours.x, np.array(expected), rtol=0, atol=1e-13)


@pytest.mark.parametrize("params", [V, Q.replace(Tc=0.01)], ids=["one-step", "adaptive"])
def test_ode_forward_mode_jacobian_matches_finite_differences(params):
    """jacfwd works through both ode passes (the fit's Jacobian needs it)."""
    u = np.sign(np.sin(2 * np.pi * 2.0 * np.arange(200) * DT))

    def states(ks):
        return sysid.simulate(params.replace(Ks=ks), u, dt=DT, method="ode",
                              autodiff="forward").x

    jac = jax.jacfwd(states)(1.5)
    fd = (states(1.5 + 1e-6) - states(1.5 - 1e-6)) / 2e-6
    np.testing.assert_allclose(jac, fd, rtol=1e-4, atol=1e-7)
