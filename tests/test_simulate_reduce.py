"""``simulate_reduce`` against python-control, ``simulate``, finite differences and failures."""

import importlib

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid

Q = sysid.load_params("quanser2010")
V = sysid.load_params("thesis_vertical")
DT = 0.002
SIMULATE = importlib.import_module("sysid.simulate")


def _inputs(batch, n, seed=0):
    rng = np.random.default_rng(seed)
    levels = rng.choice([-0.5, 0.5], size=(batch, -(-n // 20)))
    return np.repeat(levels, 20, axis=1)[:, :n] + 0.05 * rng.standard_normal((batch, n))


def _peak_and_rms(y):
    return {"peak": jnp.max(jnp.abs(y[:, -1])), "rms": jnp.sqrt(jnp.mean(y[:, 0] ** 2))}


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 2 trajectories, so that a batch of 5 runs as 3 chunks, the last padded."""
    monkeypatch.setattr(SIMULATE, "_REDUCE_CHUNK", 2)
    SIMULATE._simulate._clear_cache()
    yield
    SIMULATE._simulate._clear_cache()


def test_zoh_reduction_matches_python_control_per_trajectory(small_chunks):
    n, ks = 1300, np.array([1.2, 1.4, 1.6, 1.8, 2.0])
    u = _inputs(5, n)
    x0 = np.array([0.1, -0.05, 0.2, 0.0])
    got = sysid.simulate_reduce(Q.replace(Ks=ks), u, _peak_and_rms, dt=DT, x0=x0,
                                outputs=("alpha", "tip"))
    assert got["peak"].shape == got["rms"].shape == (5,)
    for i, k in enumerate(ks):
        lin = sysid.linear_model(Q.replace(Ks=k))
        system = control.c2d(control.ss(np.asarray(lin.A), np.asarray(lin.B), np.asarray(lin.C),
                                        np.asarray(lin.D)), DT, "zoh")
        y = control.forced_response(system, np.arange(n) * DT, u[i], X0=x0).outputs
        np.testing.assert_allclose(got["peak"][i], np.max(np.abs(y[2])), rtol=1e-11)
        np.testing.assert_allclose(got["rms"][i], np.sqrt(np.mean(y[1] ** 2)), rtol=1e-11)


@pytest.mark.parametrize("method", ["zoh", "ode"])
def test_reduction_equals_simulate_then_reduce_with_batch_axes(small_chunks, method):
    """flexlink:2 with a gauge gain (C depends on the parameters), batch axes (2, 3)."""
    plant = sysid.get_plant("flexlink:2")
    link = Q.replace(Jl2=0.1 * Q.Jl, Ks2=0.1 * 6.3**2 * Q.Ks, Bl2=1e-5, c2=0.5,
                     gs=np.array([[0.9], [1.1]]), Ks=np.array([[1.0, 1.1, 1.2]]) * Q.Ks)
    u = _inputs(3, 400, seed=3)
    x0 = np.linspace(-0.1, 0.1, plant.n_states)
    traj = sysid.simulate(link, u, dt=DT, x0=x0, plant=plant, method=method)
    got = sysid.simulate_reduce(link, u, _peak_and_rms, dt=DT, x0=x0, plant=plant,
                                method=method, outputs=("theta", "alpha"))
    assert got["peak"].shape == (2, 3)
    np.testing.assert_allclose(got["peak"], jnp.max(jnp.abs(traj.alpha), -1), rtol=1e-12)
    np.testing.assert_allclose(got["rms"], jnp.sqrt(jnp.mean(traj.theta ** 2, -1)), rtol=1e-12)


def test_gradient_matches_finite_differences():
    u = _inputs(4, 600, seed=1)

    def loss(ks):
        stats = sysid.simulate_reduce(Q.replace(Ks=ks), u, _peak_and_rms, dt=DT,
                                      x0=[0.0, 0.2, 0.0, 0.0])
        return jnp.sum(stats["rms"])

    ks = jnp.array([1.3, 1.5, 1.7, 1.9])
    gradient = jax.grad(loss)(ks)
    step = 1e-4
    for i in range(4):
        e = jnp.zeros(4).at[i].set(step)
        numeric = (loss(ks + e) - loss(ks - e)) / (2 * step)
        np.testing.assert_allclose(gradient[i], numeric, rtol=1e-6)


def test_failures_surface():
    unstable = eqx.tree_at(lambda p: p.Ks, V.replace(g=0.0), -50.0)
    with pytest.raises(sysid.SimulationError, match="non-finite states"):
        sysid.simulate_reduce(unstable, np.zeros(4000), _peak_and_rms, dt=DT,
                              x0=[0, 0.1, 0, 0])
    run = jax.jit(lambda ks: sysid.simulate_reduce(
        V.replace(Ks=ks, g=0.0), jnp.zeros(20000), _peak_and_rms, dt=DT,
        x0=jnp.array([0, 0.1, 0, 0]))["rms"])
    assert np.isfinite(run(1.6))
    with pytest.raises(Exception, match="non-finite states"):
        jax.block_until_ready(run(-50.0))


@pytest.mark.parametrize("kwargs, fragment", [
    ({"outputs": ("hub",)}, "outputs must name some of theta, alpha, tip"),
    ({"outputs": ()}, "outputs must name"),
    ({"reduce": 3}, "reduce must be a function"),
    ({"dt": 0.0}, "dt must be a positive"),
])
def test_bad_arguments(kwargs, fragment):
    arguments = {"reduce": _peak_and_rms, "dt": DT, **kwargs}
    with pytest.raises(sysid.ArgumentError, match=fragment):
        sysid.simulate_reduce(Q, np.zeros(10), arguments.pop("reduce"), **arguments)
