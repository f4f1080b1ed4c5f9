"""Parameters, spring geometry, vector field, linearisation and modes against MODEL.md."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid
from sysid.params import (
    ANCHOR_OFFSET,
    ARM_ANCHORS,
    HUB_ANCHORS,
    SPRINGS,
    ParamsError,
    spring_stiffness,
)

Q = sysid.load_params("quanser2010")
V = sysid.load_params("thesis_vertical")

MODEL_MD_SETS = {
    "quanser2010": dict(Jh=2.5842e-3, Jl=1.900211e-3, Ks=1.248497532, Beq=1.5e-3, Bl=0,
                        Km=7.678e-3, Kt=7.683e-3, Kg=70, Rm=2.6, eta_g=0.90, eta_m=0.69,
                        m=0.064, h=0.149225, g=0, Tc=0),
    "thesis_vertical": dict(Jh=0.0021, Jl=0.0059, Ks=1.61, Beq=0, Bl=0, Km=0.00767,
                            Kt=0.00767, Kg=70, Rm=2.6, eta_g=1, eta_m=1, m=0.403, h=0.06,
                            g=9.81, Tc=0),
}


@pytest.mark.parametrize("name", sorted(MODEL_MD_SETS))
def test_named_sets_are_exactly_model_md(name):
    assert sysid.load_params(name).to_dict() == {k: float(v) for k, v in
                                                 MODEL_MD_SETS[name].items()}


def test_params_is_an_immutable_pytree():
    with pytest.raises(AttributeError):
        Q.Ks = 2.0
    changed = Q.replace(Ks=2.0)
    assert changed.Ks == 2.0 and Q.Ks == 1.248497532
    # the 15 fields of §2 plus u0 and gs; delay is static and absent link modes are None
    assert len(jax.tree.leaves(Q)) == len(sysid.params.REQUIRED_PARAMS) + 2 == 17
    assert len(jax.tree.leaves(Q.replace(Jl2=1e-4, Ks2=2.0, Bl2=0.0, c2=0.5))) == 21
    with pytest.raises(ParamsError, match="'Kz'"):
        Q.replace(Kz=1.0)


def test_json_round_trip(tmp_path):
    path = tmp_path / "p.json"
    sysid.save_params(V, path)
    assert json.loads(path.read_text())["Jh"] == 0.0021
    assert sysid.load_params(path) == V
    assert sysid.load_params(str(path)).to_dict() == V.to_dict()
    with pytest.raises(FileExistsError):
        sysid.save_params(V, path)


@pytest.mark.parametrize(
    "change, fragment",
    [
        ({"Kx": 1.0}, "unknown parameter 'Kx'"),
        ({"Jh": None}, "'Jh' must be a number"),
        ({"Jh": "big"}, "'Jh' must be a number"),
        ({"Ks": -1.0}, "'Ks'"),
        ({"Jl": 0.0}, "'Jl'"),
        ({"Rm": -2.6}, "'Rm'"),
        ({"Beq": -1e-3}, "'Beq'"),
        ({"eta_g": 1.5}, "'eta_g'"),
        ({"Ks": float("nan")}, "'Ks' must be finite"),
        ({"Jh": float("inf")}, "'Jh' must be finite"),
    ],
)
def test_bad_parameter_files_name_the_key(tmp_path, change, fragment):
    values = {**Q.to_dict(), **change}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ParamsError, match=fragment.replace("(", r"\(")) as err:
        sysid.load_params(path)
    assert str(path) in str(err.value)


def test_missing_key_and_bad_files(tmp_path):
    values = Q.to_dict()
    del values["Kt"]
    path = tmp_path / "p.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ParamsError, match="missing parameter 'Kt'"):
        sysid.load_params(path)
    path.write_text("{not json")
    with pytest.raises(ParamsError, match="not valid JSON"):
        sysid.load_params(path)
    with pytest.raises(ParamsError, match="unknown parameter set 'quanser'"):
        sysid.load_params("quanser")
    with pytest.raises(ParamsError, match="not found"):
        sysid.load_params(tmp_path / "absent.json")


# --- spring geometry --------------------------------------------------------------------------

def _two_spring_torque(alpha, spring, hub, arm):
    """Exact restoring torque [N m] of the two springs at deflection alpha (geometry, not §4)."""
    free_length, tension, rate = SPRINGS[spring]
    d, R, r = HUB_ANCHORS[hub], ARM_ANCHORS[arm], ANCHOR_OFFSET
    arm_anchor = np.array([R * np.cos(alpha), R * np.sin(alpha)])
    total = 0.0
    for side in (1.0, -1.0):
        pull = np.array([d, side * r]) - arm_anchor
        length = np.linalg.norm(pull)
        force = (tension + rate * (length - free_length)) * pull / length
        total += arm_anchor[0] * force[1] - arm_anchor[1] * force[0]
    return total


def test_default_spring_setting_matches_model_md():
    assert spring_stiffness("2/B/2") == pytest.approx(1.248497532, rel=1e-9)
    assert spring_stiffness() == spring_stiffness("2/b/2")


@pytest.mark.parametrize("spring", sorted(SPRINGS))
@pytest.mark.parametrize("hub", sorted(HUB_ANCHORS))
@pytest.mark.parametrize("arm", sorted(ARM_ANCHORS))
def test_spring_stiffness_is_the_slope_of_the_exact_torque(spring, hub, arm):
    step = 1e-5
    slope = (_two_spring_torque(step, spring, hub, arm)
             - _two_spring_torque(-step, spring, hub, arm)) / (2 * step)
    assert spring_stiffness(f"{spring}/{hub}/{arm}") == pytest.approx(-slope, rel=1e-8)


def test_cubic_spring_term_of_model_md():
    alpha = np.linspace(-0.3, 0.3, 61)
    torque = [_two_spring_torque(a, "2", "B", "2") for a in alpha]
    coeffs = np.polyfit(alpha, torque, 5)
    assert coeffs[-2] == pytest.approx(-1.2485, abs=1e-4)
    assert coeffs[-4] == pytest.approx(0.4915, abs=0.01)


@pytest.mark.parametrize("setting", ["4/B/2", "2/D/2", "2/B/9", "2-B-2", "2/B"])
def test_bad_spring_setting(setting):
    with pytest.raises(ParamsError, match="SPRING/HUB/ARM"):
        spring_stiffness(setting)


# --- vector field, linear model ---------------------------------------------------------------

def test_motor_constants_quanser2010():
    b_v, b_emf = sysid.motor_gains(Q)
    assert float(b_v) == pytest.approx(0.12845385, rel=1e-6)
    assert float(b_emf) == pytest.approx(0.069038806, rel=1e-6)
    assert float(b_v / (Q.Beq + b_emf)) == pytest.approx(1.8210380, rel=1e-6)


def test_linear_model_entries_quanser2010():
    lin = sysid.linear_model(Q)
    A, B = np.asarray(lin.A), np.asarray(lin.B)[:, 0]
    assert A[2, 1] == pytest.approx(483.12729, rel=1e-6)
    assert A[2, 2] == pytest.approx(-27.296187, rel=1e-6)
    assert A[3, 1] == pytest.approx(-1140.1582, rel=1e-6)
    assert A[3, 2] == pytest.approx(27.296187, rel=1e-6)
    assert B[2] == pytest.approx(49.7073949, rel=1e-6) and B[3] == -B[2]
    np.testing.assert_array_equal(np.asarray(lin.C), [[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0]])


def test_linear_model_entries_thesis_vertical():
    no_gravity = np.asarray(sysid.linear_model(V, gravity=False).A)
    assert no_gravity[2, 1] == pytest.approx(766.66667, rel=1e-6)
    assert no_gravity[2, 2] == pytest.approx(-52.795167, rel=1e-6)
    assert no_gravity[3, 1] == pytest.approx(-1039.5480, rel=1e-6)
    assert no_gravity[3, 0] == 0
    assert float(sysid.linear_model(V).B[2, 0]) == pytest.approx(98.333333, rel=1e-6)
    hanging = np.asarray(sysid.linear_model(V).A)
    assert hanging[3, 0] == pytest.approx(-40.204373, rel=1e-6)
    assert hanging[3, 1] == pytest.approx(-1079.7524, rel=1e-6)
    light = np.asarray(sysid.linear_model(V.replace(m=0.4)).A)
    assert light[3, 0] == pytest.approx(-39.905085, rel=1e-6)
    assert light[3, 1] == pytest.approx(-1079.4531, rel=1e-6)


@pytest.mark.parametrize(
    "params",
    [Q, V, V.replace(g=0.0), Q.replace(Bl=2e-3, Beq=4e-3), V.replace(Bl=1e-3, Tc=0.0)],
    ids=["quanser2010", "vertical", "vertical-g0", "damped", "vertical-Bl"],
)
def test_closed_form_linear_model_equals_autodiff(params):
    closed = sysid.linear_model(params)
    auto = sysid.linearize(params)
    np.testing.assert_allclose(auto.A, closed.A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(auto.B, closed.B, rtol=1e-12, atol=1e-12)


def test_linearize_about_a_displaced_equilibrium_by_finite_differences():
    x_eq = np.asarray(sysid.static_equilibrium(V, 0.5))
    lin = sysid.linearize(V, x_eq, 0.5)
    f = lambda x, u: np.asarray(sysid.vector_field(V, x, u))  # noqa: E731
    assert np.max(np.abs(f(x_eq, 0.5))) < 1e-12
    eps = 1e-6
    fd = np.stack([(f(x_eq + eps * e, 0.5) - f(x_eq - eps * e, 0.5)) / (2 * eps)
                   for e in np.eye(4)], -1)
    np.testing.assert_allclose(lin.A, fd, rtol=1e-7, atol=1e-6)


def test_coulomb_friction_is_a_smooth_sign():
    p = Q.replace(Tc=0.01)
    fast = sysid.vector_field(p, jnp.array([0, 0, 5.0, 0]), 0.0)
    slow = sysid.vector_field(p.replace(Tc=0.0), jnp.array([0, 0, 5.0, 0]), 0.0)
    assert float(slow[2] - fast[2]) == pytest.approx(0.01 / Q.Jh, rel=1e-6)
    assert float(sysid.vector_field(p, jnp.zeros(4), 0.0)[2]) == 0.0


def test_vector_field_broadcasts_over_batches():
    ks = jnp.array([1.0, 1.2, 1.4])
    x = jnp.array([0.1, 0.2, 0.3, 0.4])
    batched = sysid.vector_field(Q.replace(Ks=ks), x, 1.0)
    assert batched.shape == (3, 4)
    for i in range(3):
        np.testing.assert_allclose(batched[i], sysid.vector_field(Q.replace(Ks=ks[i]), x, 1.0))
    assert sysid.linear_model(Q.replace(Ks=ks)).A.shape == (3, 4, 4)


def test_energy_terms():
    x = jnp.array([0.3, -0.2, 1.5, -0.5])
    expected = (0.5 * V.Jh * 1.5**2 + 0.5 * V.Jl * 1.0**2 + 0.5 * V.Ks * 0.04
                + V.m * V.g * V.h * (1 - math.cos(0.1)))
    assert float(sysid.energy(V, x)) == pytest.approx(expected, rel=1e-12)


# --- modes ------------------------------------------------------------------------------------

def test_modes_quanser2010():
    m = sysid.modes(Q)
    expected = [0, -4.4622516 + 30.923912j, -4.4622516 - 30.923912j, -18.371684]
    got = sorted(m.poles, key=lambda z: (-z.real, -z.imag))
    np.testing.assert_allclose(got, expected, rtol=1e-7, atol=1e-9)
    assert m.oscillatory_hz == pytest.approx(4.97267, rel=1e-5)
    assert m.damping_ratio == pytest.approx(0.14282, rel=1e-4)
    assert m.free_free_hz == pytest.approx(5.37406, rel=1e-6)
    assert m.hub_fixed_hz == pytest.approx(4.07956, rel=1e-6)
    # Quanser's free-oscillation identity Ks = Jl ω² (hub held)
    assert Q.Jl * (2 * math.pi * m.hub_fixed_hz) ** 2 == pytest.approx(Q.Ks, rel=1e-12)


def test_modes_thesis_vertical():
    flat = sysid.modes(V, gravity=False)
    np.testing.assert_allclose(
        sorted(flat.poles, key=lambda z: (-z.real, -z.imag)),
        [0, -8.9858695 + 18.247318j, -8.9858695 - 18.247318j, -34.823428], rtol=1e-7, atol=1e-9)
    assert flat.oscillatory_hz == pytest.approx(3.23719, rel=1e-5)
    assert flat.damping_ratio == pytest.approx(0.44179, rel=1e-4)
    assert flat.free_free_hz == pytest.approx(5.13148, rel=1e-6)
    assert flat.hub_fixed_hz == pytest.approx(2.62910, rel=1e-5)
    hanging = sysid.modes(V)
    np.testing.assert_allclose(
        sorted(hanging.poles, key=lambda z: (-z.real, -z.imag)),
        [-2.1319688, -8.0006235 + 18.790839j, -8.0006235 - 18.790839j, -34.661951], rtol=1e-7)


def test_modes_batched_and_overdamped():
    m = sysid.modes(Q.replace(Ks=np.array([1.0, 1.25, 1.5])))
    assert m.poles.shape == (3, 4) and m.oscillatory_hz.shape == (3,)
    assert np.all(np.diff(m.oscillatory_hz) > 0)
    stiff_damped = sysid.modes(Q.replace(Bl=1.0))
    assert np.isnan(stiff_damped.oscillatory_hz) and np.isnan(stiff_damped.damping_ratio)


# --- static equilibrium (MODEL.md §6, thesis_vertical) ----------------------------------------

def test_static_equilibrium_and_critical_voltage():
    x = np.asarray(sysid.static_equilibrium(V, 0.5))
    assert x[1] == pytest.approx(-0.064130435, rel=1e-7)
    assert x[0] + x[1] == pytest.approx(0.45034486, rel=1e-7)
    assert float(sysid.critical_voltage(V)) == pytest.approx(1.1486964, rel=1e-7)
    assert np.all(np.isnan(np.asarray(sysid.static_equilibrium(V, 1.2))[:2]))
    assert np.all(np.isnan(np.asarray(sysid.static_equilibrium(Q, 1.0))[:2]))
    np.testing.assert_array_equal(sysid.static_equilibrium(Q, 0.0), np.zeros(4))


def test_linear_model_batched_in_a_motor_constant_only():
    kt = Q.Kt * np.array([0.9, 1.0, 1.1])
    batch = sysid.linear_model(Q.replace(Kt=kt))
    assert batch.A.shape == (3, 4, 4) and batch.B.shape == (3, 4, 1)
    for i in range(3):
        single = sysid.linear_model(Q.replace(Kt=float(kt[i])))
        np.testing.assert_allclose(batch.A[i], single.A, rtol=1e-14)
        np.testing.assert_allclose(batch.B[i], single.B, rtol=1e-14)
