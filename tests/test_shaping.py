"""Input shapers against SHAPING.md, an impulse-driven oscillator, finite differences and the plant.

Reference numbers (ωn = 2π·3 rad/s, ζ = 0.02) are those of SHAPING.md and its
``shaping_reference.json``, copied here so that the tests need no file outside the repo.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import sysid
from sysid import shaping
from sysid.shaping import Shaper, _vibration

WN = 2 * math.pi * 3.0
ZETA = 0.02
TD = 0.333400020006669
K = 0.9390895629

# SHAPING.md, "Reference values" (6 decimals) -------------------------------------------------
TABLE_SHAPERS = {
    "ZV": ([0.515706, 0.484294], [0, 0.166700]),
    "ZVD": ([0.265953, 0.499507, 0.234541], [0, 0.16670, 0.33340]),
    "ZVDD": ([0.137153, 0.386398, 0.362862, 0.113587], [0, 0.1667, 0.3334, 0.5001]),
    "EI": ([0.279756, 0.472883, 0.247361], [0, 0.166828, 0.333186]),
    "EI2": ([0.176826, 0.347022, 0.327834, 0.148319], [0, 0.167294, 0.333499, 0.499079]),
}
TABLE_I5 = {"ZV": 0.06574, "ZVD": 0.29656, "ZVDD": 0.49673, "EI": 0.41239, "EI2": 0.74828}
RATIOS = [0.8, 0.9, 0.95, 1.05, 1.1, 1.2]
TABLE_V_PCT = {
    "ZV": [30.1259, 15.2028, 7.6129, 7.5890, 15.1076, 29.7497],
    "ZVD": [9.0757, 2.3113, 0.5796, 0.5759, 2.2824, 8.8504],
    "ZVDD": [2.7341, 0.3514, 0.0441, 0.0437, 0.3448, 2.6330],
    "EI": [4.5439, 2.5690, 4.3904, 4.3940, 2.5984, 4.3153],
}

# shaping_reference.json (full precision) ------------------------------------------------------
JSON_SHAPERS = {
    "EI": ([0.2797558600736996, 0.47288300184281684, 0.2473611380834836],
           [0.0, 0.16682753244350096, 0.3331857799236539]),
    "EI2": ([0.1768256505901793, 0.34702188904507936, 0.3278337427227558, 0.14831871764198556],
            [0.0, 0.16729383550376192, 0.3334986975672055, 0.4990788822170855]),
    "UMZV": ([1.0, -1.0, 1.0], [0.0, 0.0574960165552206, 0.11114264169910236]),
    "MINIMAX20": ([0.2780836541865783, 0.4743369325015198, 0.24757941331190195],
                  [0.0, 0.16684574032807228, 0.33340002000666885]),
}
JSON_V_PCT = {  # at r = 0.8, 0.9, 0.95, 1.05, 1.1, 1.2
    "EI2": [4.885940026302079, 3.7908249973859847, 2.068524204686826, 2.063072289331293,
            3.774721179828681, 4.908552080272822],
    "UMZV": [33.2589453784279, 17.226600050718673, 8.750622503937425, 9.000454258469091,
             18.225294692835906, 37.24361852959115],
    "MINIMAX20": [4.736653384145579, 2.339059883425274, 4.142952582186314, 4.116790896847522,
                  2.310835770431505, 4.626744588100816],
}
# band edges where V = 5 % + 1e-7 (the reference's slack), as ratios of ωn
JSON_BAND5 = {
    "ZV": (0.9671625531298917, 1.0329054125741268),
    "ZVD": (0.8524223039481001, 1.1489849999589756),
    "ZVDD": (0.7536783090318541, 1.2504074897099309),
    "EI": (0.7951408013117148, 1.2075309768262235),
    "EI2": (0.6302587269958868, 1.3785423507392025),
    "UMZV": (0.971614892902057, 1.0279385423107574),
    "MINIMAX20": (0.7971699537202871, 1.2041309466303018),
}

CONSTRUCTORS = {"ZV": shaping.zv, "ZVD": shaping.zvd, "ZVDD": shaping.zvdd, "EI": shaping.ei,
                "EI2": shaping.ei2, "UMZV": shaping.umzv}

Q = sysid.load_params("quanser2010")


def v_numpy(amplitudes, times, omega, zeta):
    """Residual vibration, written out in numpy (SHAPING.md), broadcast over omega."""
    a, t = np.asarray(amplitudes, float), np.asarray(times, float)
    omega = np.asarray(omega, float)[..., None]
    zeta = np.asarray(zeta, float)[..., None]
    wd = omega * np.sqrt(1 - zeta**2)
    decay = np.exp(-zeta * omega * (t.max() - t))
    c = np.sum(a * decay * np.cos(wd * t), -1)
    s = np.sum(a * decay * np.sin(wd * t), -1)
    return np.hypot(c, s)


def worst_on_band(shaper, wn, zeta, band, points=20001):
    """True worst case of V over [1 − band, 1 + band]·ωn on a fine grid (numpy)."""
    omega = np.linspace(1 - band, 1 + band, points) * wn
    return float(np.max(v_numpy(shaper.amplitudes, shaper.times, omega, zeta)))


# --- closed forms and exact solves ------------------------------------------------------------

@pytest.mark.parametrize("name", ["ZV", "ZVD", "ZVDD"])
def test_closed_forms_match_shaping_md(name):
    s = CONSTRUCTORS[name](WN, ZETA)
    a_ref, t_ref = TABLE_SHAPERS[name]
    np.testing.assert_allclose(s.amplitudes, a_ref, atol=1e-6)
    np.testing.assert_allclose(s.times, t_ref, atol=1e-6 if name != "ZVDD" else 1e-4)
    order = len(a_ref) - 1
    expected = np.array([math.comb(order, i) * K**i for i in range(order + 1)]) / (1 + K)**order
    np.testing.assert_allclose(s.amplitudes, expected, rtol=1e-9)
    np.testing.assert_allclose(s.times, np.arange(order + 1) * TD / 2, rtol=1e-12)
    assert float(s.duration) == pytest.approx(order * TD / 2, rel=1e-12)
    assert float(np.sum(s.amplitudes)) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("name", ["EI", "EI2", "UMZV"])
def test_exact_damped_shapers_match_reference(name):
    s = CONSTRUCTORS[name](WN, ZETA)
    a_ref, t_ref = JSON_SHAPERS[name]
    np.testing.assert_allclose(s.amplitudes, a_ref, atol=1e-8)
    np.testing.assert_allclose(s.times, t_ref, atol=1e-8)
    if name in TABLE_SHAPERS:
        np.testing.assert_allclose(s.amplitudes, TABLE_SHAPERS[name][0], atol=1e-6)
        np.testing.assert_allclose(s.times, TABLE_SHAPERS[name][1], atol=1e-6)


def test_ei_satisfies_its_defining_equations():
    s = shaping.ei(WN, ZETA, vtol=0.05)
    v = lambda w: shaping.residual_vibration(s, w, ZETA)  # noqa: E731
    assert float(v(WN)) == pytest.approx(0.05, abs=1e-12)
    assert float(jax.grad(v)(WN)) == pytest.approx(0.0, abs=1e-10)
    # two exact zeros flanking ωn (independent search on a numpy grid)
    r = np.linspace(0.7, 1.3, 60001)
    curve = v_numpy(s.amplitudes, s.times, r * WN, ZETA)
    lo, hi = curve[r < 1].min(), curve[r > 1].min()
    assert lo < 1e-5 and hi < 1e-5


def test_ei2_humps_are_at_vtol_and_zero_at_wn():
    s = shaping.ei2(WN, ZETA, vtol=0.05)
    r = np.linspace(0.7, 1.3, 120001)
    curve = v_numpy(s.amplitudes, s.times, r * WN, ZETA)
    assert v_numpy(s.amplitudes, s.times, WN, ZETA) < 1e-12
    assert curve[r < 1].max() == pytest.approx(0.05, abs=1e-9)
    assert curve[r > 1].max() == pytest.approx(0.05, abs=1e-9)


@pytest.mark.parametrize("vtol", [0.05, 0.02])
def test_undamped_limits_are_the_closed_forms(vtol):
    t = 2 * math.pi / WN
    e = shaping.ei(WN, 0.0, vtol=vtol)
    np.testing.assert_allclose(e.amplitudes, [(1 + vtol) / 4, (1 - vtol) / 2, (1 + vtol) / 4],
                               atol=1e-12)
    np.testing.assert_allclose(e.times, [0, t / 2, t], atol=1e-12)
    x = (vtol**2 * (math.sqrt(1 - vtol**2) + 1)) ** (1 / 3)
    a1 = (3 * x**2 + 2 * x + 3 * vtol**2) / (16 * x)
    e2 = shaping.ei2(WN, 0.0, vtol=vtol)
    np.testing.assert_allclose(e2.amplitudes, [a1, 0.5 - a1, 0.5 - a1, a1], atol=1e-12)
    np.testing.assert_allclose(e2.times, [0, t / 2, t, 1.5 * t], atol=1e-12)
    u = shaping.umzv(WN, 0.0)
    np.testing.assert_allclose(u.amplitudes, [1, -1, 1])
    np.testing.assert_allclose(u.times, [0, t / 6, t / 3], atol=1e-12)


def test_ei_at_heavier_damping_by_continuation():
    # the quanser2010 arm mode has ζ ≈ 0.143: the direct Newton start fails, continuation works
    wn, zeta = shaping.arm_mode(Q)
    s = shaping.ei(float(wn), float(zeta))
    assert float(shaping.residual_vibration(s, wn, zeta)) == pytest.approx(0.05, abs=1e-10)
    assert float(np.sum(s.amplitudes)) == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.asarray(s.amplitudes) > 0) and np.all(np.diff(s.times) > 0)


# --- residual vibration -----------------------------------------------------------------------

@pytest.mark.parametrize("name", ["ZV", "ZVD", "ZVDD", "EI"])
def test_vibration_table_of_shaping_md(name):
    s = CONSTRUCTORS[name](WN, ZETA)
    v = 100 * np.asarray(shaping.residual_vibration(s, np.array(RATIOS) * WN, ZETA))
    np.testing.assert_allclose(v, TABLE_V_PCT[name], atol=1e-4)


@pytest.mark.parametrize("name", ["EI2", "UMZV", "MINIMAX20"])
def test_vibration_of_reference_shapers(name):
    s = Shaper(*JSON_SHAPERS[name])
    v = 100 * np.asarray(shaping.residual_vibration(s, np.array(RATIOS) * WN, ZETA))
    np.testing.assert_allclose(v, JSON_V_PCT[name], rtol=1e-9, atol=1e-10)


def test_convention_against_unshaped_step_at_zero():
    # SHAPING.md: ZVD at 1.1 ωn is 2.282 % here and 2.621 % against an unshaped step at t = 0
    s = shaping.zvd(WN, ZETA)
    v = float(shaping.residual_vibration(s, 1.1 * WN, ZETA))
    assert 100 * v == pytest.approx(2.2824, abs=1e-4)
    assert 100 * v * math.exp(ZETA * 1.1 * WN * float(s.duration)) == pytest.approx(2.621,
                                                                                    abs=1e-3)


def _oscillator_amplitude_ratio(amplitudes, times, omega, zeta, t_end):
    """Integrate x'' + 2ζωx' + ω²x = Σ Aᵢ δ(t − tᵢ) (velocity jumps) with scipy and return the
    residual amplitude at t_end over that of one unit impulse at the last impulse time."""
    wd = omega * math.sqrt(1 - zeta**2)

    def rhs(_, y):
        return [y[1], -2 * zeta * omega * y[1] - omega**2 * y[0]]

    y = np.zeros(2)
    edges = list(times) + [t_end]
    for i, a in enumerate(amplitudes):
        y = y + np.array([0.0, a])
        if edges[i + 1] > edges[i]:
            sol = scipy.integrate.solve_ivp(rhs, (edges[i], edges[i + 1]), y, method="DOP853",
                                            rtol=1e-12, atol=1e-14)
            y = sol.y[:, -1]
    amplitude = math.hypot(y[0], (y[1] + zeta * omega * y[0]) / wd)
    single = math.exp(-zeta * omega * (t_end - max(times))) / wd
    return amplitude / single


@pytest.mark.parametrize("name,ratio,zeta", [
    ("ZVD", 0.9, 0.02), ("EI", 1.17, 0.02), ("EI2", 0.83, 0.05), ("UMZV", 1.05, 0.0),
    ("ZVDD", 1.0, 0.1),
])
def test_vibration_against_impulse_driven_oscillator(name, ratio, zeta):
    s = CONSTRUCTORS[name](WN, ZETA)
    omega = ratio * WN
    truth = _oscillator_amplitude_ratio(np.asarray(s.amplitudes), np.asarray(s.times), omega,
                                        zeta, float(s.duration) + 0.37)
    assert float(shaping.residual_vibration(s, omega, zeta)) == pytest.approx(truth, rel=1e-8,
                                                                               abs=1e-10)


def test_vibration_broadcasts_and_jits():
    s = shaping.ei(WN, ZETA)
    omega = np.linspace(0.8, 1.2, 4) * WN
    zeta = np.array([[0.0], [0.02], [0.1]])
    v = shaping.residual_vibration(s, omega, zeta)
    assert v.shape == (3, 4)
    np.testing.assert_allclose(v, v_numpy(s.amplitudes, s.times, omega, zeta), rtol=1e-12)
    jitted = jax.jit(shaping.residual_vibration)
    np.testing.assert_allclose(jitted(s, omega, zeta), v, rtol=1e-12)
    # a unity shaper at ω = 0 does nothing
    assert float(shaping.residual_vibration(s, 0.0, 0.0)) == pytest.approx(1.0, abs=1e-14)


def test_vibration_gradients_match_finite_differences():
    s = Shaper([0.3, 0.45, 0.25], [0.0, 0.17, 0.331])
    omega, zeta, h = 1.07 * WN, 0.03, 1e-6

    def f(shaper, w, z):
        return shaping.residual_vibration(shaper, w, z)

    g_shaper, g_w, g_z = jax.grad(f, argnums=(0, 1, 2))(s, omega, zeta)
    for field in ("amplitudes", "times"):
        base = np.asarray(getattr(s, field), float)
        fd = []
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            plus = Shaper(**{**dict(amplitudes=s.amplitudes, times=s.times), field: base + e})
            minus = Shaper(**{**dict(amplitudes=s.amplitudes, times=s.times), field: base - e})
            fd.append((float(f(plus, omega, zeta)) - float(f(minus, omega, zeta))) / (2 * h))
        np.testing.assert_allclose(getattr(g_shaper, field), fd, rtol=1e-6, atol=1e-9)
    fd_w = (float(f(s, omega + h, zeta)) - float(f(s, omega - h, zeta))) / (2 * h)
    fd_z = (float(f(s, omega, zeta + h)) - float(f(s, omega, zeta - h))) / (2 * h)
    assert float(g_w) == pytest.approx(fd_w, rel=1e-6)
    assert float(g_z) == pytest.approx(fd_z, rel=1e-6)
    # vmap(grad) over a batch of frequencies
    omegas = jnp.linspace(0.8, 1.2, 5) * WN
    batched = jax.vmap(jax.grad(lambda w: f(s, w, zeta)))(omegas)
    fd_batch = [(float(f(s, w + h, zeta)) - float(f(s, w - h, zeta))) / (2 * h)
                for w in np.asarray(omegas)]
    np.testing.assert_allclose(batched, fd_batch, rtol=1e-6, atol=1e-10)


def test_gradient_at_an_exact_zero_is_finite():
    s = Shaper([0.5, 0.5], [0.0, math.pi / WN])  # undamped ZV: V(ωn) = 0 exactly
    g = jax.grad(lambda w: shaping.residual_vibration(s, w, 0.0))(WN)
    assert np.isfinite(float(g))


# --- insensitivity ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(TABLE_I5))
def test_insensitivity_of_shaping_md(name):
    s = CONSTRUCTORS[name](WN, ZETA)
    assert shaping.insensitivity(s, WN, ZETA) == pytest.approx(TABLE_I5[name], abs=1e-5)


@pytest.mark.parametrize("name", list(JSON_BAND5))
def test_band_edges_are_root_found(name):
    s = Shaper(*JSON_SHAPERS[name]) if name in JSON_SHAPERS else CONSTRUCTORS[name](WN, ZETA)
    lo, hi = shaping.vibration_band(s, WN, ZETA, vtol=0.05 + 1e-7)
    assert (lo, hi) == pytest.approx(JSON_BAND5[name], abs=1e-8)
    edges = v_numpy(s.amplitudes, s.times, np.array([lo, hi]) * WN, ZETA)
    np.testing.assert_allclose(edges, 0.05 + 1e-7, atol=1e-12)


def test_insensitivity_with_a_hidden_excursion_and_none():
    s = shaping.zv(WN, ZETA)
    assert shaping.insensitivity(s, WN, ZETA, vtol=0.2) > shaping.insensitivity(s, WN, ZETA)
    assert shaping.insensitivity(Shaper([1.0], [0.0]), WN, ZETA) == 0.0
    curve = shaping.sensitivity_curve(s, WN, ZETA, low=0.5, high=1.5, num=11)
    np.testing.assert_allclose(curve.vibration, v_numpy(s.amplitudes, s.times,
                                                        curve.ratio * WN, ZETA), rtol=1e-12)


# --- container and convolution ----------------------------------------------------------------

def test_shaper_container_round_trips_and_is_immutable():
    s = shaping.ei2(WN, ZETA)
    d = json.loads(json.dumps(s.to_dict()))
    assert d["duration"] == pytest.approx(float(s.duration))
    back = Shaper.from_dict(d)
    np.testing.assert_array_equal(back.amplitudes, s.amplitudes)
    np.testing.assert_array_equal(back.times, s.times)
    assert back.name == "EI2" and back.n_impulses == 4
    with pytest.raises(AttributeError):
        s.amplitudes = np.ones(4)


def test_convolution_gives_zvd_and_multi_mode_zeros():
    zv = shaping.zv(WN, ZETA)
    both = shaping.convolve(zv, zv)
    ref = shaping.zvd(WN, ZETA)
    np.testing.assert_allclose(both.amplitudes, ref.amplitudes, rtol=1e-12)
    np.testing.assert_allclose(both.times, ref.times, rtol=1e-12)
    w2, z2 = 2 * math.pi * 7.3, 0.05
    multi = shaping.convolve(shaping.zvd(WN, ZETA), shaping.zv(w2, z2))
    assert multi.n_impulses == 6
    assert float(shaping.residual_vibration(multi, WN, ZETA)) < 1e-12
    assert float(shaping.residual_vibration(multi, w2, z2)) < 1e-12
    assert float(multi.duration) == pytest.approx(TD + math.pi / (w2 * math.sqrt(1 - z2**2)))


# --- the designers ----------------------------------------------------------------------------

def test_minimax_design_at_reference_mode_reaches_the_optimum():
    d1 = shaping.design(WN, ZETA, max_duration=TD, band=0.2)
    assert d1.duration <= TD * (1 + 1e-12)
    w1 = worst_on_band(d1.shaper, WN, ZETA, 0.2)
    assert 0.0473 < w1 <= 0.0474
    assert d1.max_vibration == pytest.approx(w1, rel=1e-6)
    np.testing.assert_allclose(d1.shaper.amplitudes, JSON_SHAPERS["MINIMAX20"][0], atol=1e-4)
    np.testing.assert_allclose(d1.shaper.times, JSON_SHAPERS["MINIMAX20"][1], atol=1e-5)
    d15 = shaping.design(WN, ZETA, max_duration=1.5 * TD, band=0.2)
    assert d15.duration <= 1.5 * TD * (1 + 1e-12)
    w15 = worst_on_band(d15.shaper, WN, ZETA, 0.2)
    assert 0.0072 < w15 <= 0.0073
    assert d15.converged and d15.elapsed_s < 30
    # ±30 %: 10.897 % at 1.0 Td (SHAPING.md)
    d30 = shaping.design(WN, ZETA, max_duration=TD, band=0.3)
    assert worst_on_band(d30.shaper, WN, ZETA, 0.3) == pytest.approx(0.10897, abs=2e-5)


@pytest.mark.parametrize("wn,zeta", [(2 * math.pi * 5, 0.1), (2 * math.pi * 1.5, 0.0)])
def test_minimax_design_beats_ei_ei2_and_zvdd(wn, zeta):
    td = 2 * math.pi / (wn * math.sqrt(1 - zeta**2))
    ei, ei2, zvdd = shaping.ei(wn, zeta), shaping.ei2(wn, zeta), shaping.zvdd(wn, zeta)
    short = min(td, float(ei.duration))
    d = shaping.design(wn, zeta, max_duration=short, band=0.2)
    assert d.duration <= short * (1 + 1e-12)
    assert worst_on_band(d.shaper, wn, zeta, 0.2) <= worst_on_band(ei, wn, zeta, 0.2)
    long = min(1.5 * td, float(ei2.duration))
    d = shaping.design(wn, zeta, max_duration=long, band=0.2)
    assert d.duration <= long * (1 + 1e-12)
    w = worst_on_band(d.shaper, wn, zeta, 0.2)
    assert w <= worst_on_band(ei2, wn, zeta, 0.2) and w <= worst_on_band(zvdd, wn, zeta, 0.2)
    assert w < 0.5 * worst_on_band(zvdd, wn, zeta, 0.2)


def test_designs_do_not_recompile():
    shaping.design(WN, ZETA, max_duration=TD, band=0.2)
    sizes = [f._cache_size() for f in (_vibration._v2_jac, _vibration._v2_only)]
    d = shaping.design(1.3 * WN, 0.04, max_duration=1.3 * TD, band=0.2)
    assert [f._cache_size() for f in (_vibration._v2_jac, _vibration._v2_only)] == sizes
    assert d.elapsed_s < 10


@pytest.mark.parametrize("insens,target", [(0.2, 0.8805), (0.4, 0.9933), (0.6, 1.3477),
                                           (0.8, 1.6521)])
def test_shortest_specified_insensitivity(insens, target):
    d = shaping.shortest(WN, ZETA, band=insens / 2, vtol=0.05)
    assert d.duration / TD == pytest.approx(target, rel=1e-3)
    assert worst_on_band(d.shaper, WN, ZETA, insens / 2) <= 0.05 * (1 + 1e-6)
    assert shaping.insensitivity(d.shaper, WN, ZETA) >= insens * (1 - 1e-6)


def test_negative_design_is_at_least_um_zv():
    um = shaping.umzv(WN, ZETA)
    d = shaping.design(WN, ZETA, max_duration=float(um.duration), band=0.05, negative=True)
    assert np.min(d.shaper.amplitudes) < 0 and np.max(np.abs(d.shaper.amplitudes)) <= 1 + 1e-9
    assert float(np.sum(d.shaper.amplitudes)) == pytest.approx(1.0, abs=1e-12)
    assert worst_on_band(d.shaper, WN, ZETA, 0.05) <= worst_on_band(um, WN, ZETA, 0.05)
    positive = shaping.design(WN, ZETA, max_duration=float(um.duration), band=0.05)
    assert positive.max_vibration > 5 * d.max_vibration
    # what negative impulses excite: the shaped step reverses, and more high-frequency
    # content passes than through a positive shaper
    neg, pos = shaping.excitation(d.shaper, WN, ZETA), shaping.excitation(shaping.zvd(WN, ZETA),
                                                                         WN, ZETA)
    assert neg.step_range[0] == 0.0 and neg.step_range[1] > 1.0 - 1e-9
    um_range = shaping.excitation(um, WN, ZETA).step_range
    assert um_range == pytest.approx((0.0, 1.0))  # partial sums 1, 0, 1: it stops dead
    assert pos.step_range == pytest.approx((0.0, 1.0)) and pos.high_frequency_v < 1.0
    assert neg.high_frequency_v > pos.high_frequency_v


def test_design_on_a_sample_grid():
    dt = 0.002
    d = shaping.design(WN, ZETA, max_duration=TD, band=0.2, dt=dt)
    steps = np.asarray(d.shaper.times) / dt
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert d.duration <= TD
    w = worst_on_band(d.shaper, WN, ZETA, 0.2)
    assert w == pytest.approx(d.max_vibration, rel=1e-6)
    assert 0.0473 < w < 0.0495  # a little worse than the continuous optimum (0.33 s, not Td)
    s = shaping.shortest(WN, ZETA, band=0.2, dt=dt)
    steps = np.asarray(s.shaper.times) / dt
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert worst_on_band(s.shaper, WN, ZETA, 0.2) <= 0.05 * (1 + 1e-6)
    assert 0.9933 * TD - dt < s.duration <= 0.9933 * TD + 2 * dt


def test_multi_mode_design_beats_convolution():
    modes = np.array([2 * math.pi * 1.0, 2 * math.pi * 3.3]), np.array([0.02, 0.05])
    conv = shaping.convolve(shaping.zvd(modes[0][0], modes[1][0]),
                            shaping.zv(modes[0][1], modes[1][1]))
    d = shaping.design(*modes, max_duration=float(conv.duration), band=0.15, initial=conv,
                       n_impulses=6, starts=1)
    worst_conv = max(worst_on_band(conv, w, z, 0.15) for w, z in zip(*modes, strict=True))
    worst = max(worst_on_band(d.shaper, w, z, 0.15) for w, z in zip(*modes, strict=True))
    assert d.duration <= float(conv.duration) * (1 + 1e-12)
    assert worst == pytest.approx(d.max_vibration, rel=1e-6)
    assert worst < 0.25 * worst_conv  # 2.4 % against 11.4 %


def _sample_grid():
    f = np.array([0.8, 1.0, 1.2])
    ks, jl = np.meshgrid(f * Q.Ks, f * Q.Jl)
    return Q.replace(Ks=ks.ravel(), Jl=jl.ravel())


def test_robust_design_over_parameter_samples():
    samples = _sample_grid()
    wn, zeta = shaping.arm_mode(samples)
    assert wn.shape == (9,)
    w0, z0 = shaping.arm_mode(Q)
    for nominal in (shaping.zv(float(w0), float(z0)), shaping.zvd(float(w0), float(z0))):
        d = shaping.robust(samples, max_duration=float(nominal.duration))
        assert d.duration <= float(nominal.duration) * (1 + 1e-12)
        worst = np.max(v_numpy(d.shaper.amplitudes, d.shaper.times, wn, zeta))
        worst_nominal = np.max(v_numpy(nominal.amplitudes, nominal.times, wn, zeta))
        assert worst == pytest.approx(d.max_vibration, rel=1e-9)
        assert worst < worst_nominal
    # at ZVD's duration: 2.76 % against ZVD's 6.38 % over the nine samples
    assert worst < 0.5 * worst_nominal
    # the same from frequencies and damping ratios
    d2 = shaping.robust(wn, zeta, max_duration=float(nominal.duration))
    assert d2.max_vibration == pytest.approx(d.max_vibration, rel=1e-6)


def test_arm_mode_and_parameter_draws():
    wn, zeta = shaping.arm_mode(Q)
    m = sysid.modes(Q)
    assert float(wn) == pytest.approx(2 * math.pi * float(m.oscillatory_hz), rel=1e-12)
    assert float(zeta) == pytest.approx(float(m.damping_ratio), rel=1e-12)
    pole = m.poles[np.argmax(m.poles.imag)]
    assert float(wn) == pytest.approx(abs(pole), rel=1e-12)
    cov = np.array([[0.05**2, 0.5 * 0.05 * 0.1, 0.0],
                    [0.5 * 0.05 * 0.1, 0.1**2, 0.0],
                    [0.0, 0.0, 1.0]])  # Ks, Jl in log, then an (ignored) state
    draws = shaping.draw_params(Q, ("Ks", "Jl"), cov, 4000, seed=1)
    logs = np.log(np.stack([draws.Ks / Q.Ks, draws.Jl / Q.Jl]))
    np.testing.assert_allclose(np.cov(logs), cov[:2, :2], rtol=0.08, atol=2e-5)
    np.testing.assert_allclose(logs.mean(axis=1), 0, atol=5e-3)
    wn_s, zeta_s = shaping.arm_mode(draws)
    assert wn_s.shape == zeta_s.shape == (4000,)
    one = Q.replace(Ks=float(draws.Ks[7]), Jl=float(draws.Jl[7]))
    assert float(shaping.arm_mode(one)[0]) == pytest.approx(wn_s[7], rel=1e-12)


# --- applying a shaper ------------------------------------------------------------------------

def test_shape_command_keeps_final_value_and_area():
    dt = 0.002
    s = shaping.zvd(WN, ZETA)
    step = shaping.shape_command(s, np.ones(300), dt=dt)
    delay = math.ceil(float(s.duration) / dt)
    assert step.shape == (300 + delay,)
    assert float(step[-1]) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(step[delay:], 1.0, atol=1e-14)
    assert float(step[0]) == pytest.approx(float(s.amplitudes[0]))
    pulse = np.concatenate([np.ones(40), -np.ones(40), np.zeros(20)])
    shaped = shaping.shape_command(s, pulse, dt=dt)
    assert float(jnp.sum(shaped)) == pytest.approx(float(np.sum(pulse)), abs=1e-12)
    assert float(jnp.max(jnp.abs(shaped))) <= 1 + 1e-12
    batch = shaping.shape_command(s, np.stack([pulse, 2 * pulse]), dt=dt)
    np.testing.assert_allclose(batch[1], 2 * np.asarray(shaped), rtol=1e-12)


def test_shape_command_on_and_off_the_grid():
    dt = 0.01
    rng = np.random.default_rng(3)
    command = np.concatenate([rng.standard_normal(50), np.zeros(10)])
    on_grid = Shaper([0.2, 0.5, 0.3], [0.0, 3 * dt, 7 * dt])
    kernel = np.zeros(8)
    kernel[[0, 3, 7]] = [0.2, 0.5, 0.3]
    expected = np.convolve(command, kernel)[: 60 + 7]
    np.testing.assert_allclose(shaping.shape_command(on_grid, command, dt=dt), expected,
                               atol=1e-14)
    off_grid = Shaper([0.4, 0.6], [0.0, 1.25 * dt])  # 0.6 split 0.75 / 0.25 onto samples 1, 2
    kernel = np.array([0.4, 0.6 * 0.75, 0.6 * 0.25])
    np.testing.assert_allclose(shaping.shape_command(off_grid, command, dt=dt),
                               np.convolve(command, kernel)[:62], atol=1e-14)
    # differentiable in the amplitudes (linear: the gradient is the shifted command)
    g = jax.grad(lambda s: jnp.sum(shaping.shape_command(s, command, dt=dt, length=67)))(on_grid)
    np.testing.assert_allclose(g.amplitudes, [np.sum(command)] * 3, rtol=1e-12)


def test_shaped_step_leaves_far_less_arm_vibration():
    wn, zeta = shaping.arm_mode(Q)
    s = shaping.zvd(float(wn), float(zeta))
    r = shaping.residual_arm_vibration(Q, s, np.ones(400), dt=0.002, method="zoh")
    # unshaped 1 V step: 1.9e-2 rad of arm oscillation left; ZVD (times split between samples)
    assert r.unshaped_amplitude == pytest.approx(0.0189, rel=0.01)
    assert r.shaped_amplitude < 1e-3 * r.unshaped_amplitude
    assert r.shaped_peak < r.unshaped_peak and r.shaped_rms < 0.7 * r.unshaped_rms
    assert r.shaped.x.shape == r.unshaped.x.shape


def test_arm_vibration_ratio_is_the_shaper_vibration():
    # impulse times on the grid, linear plant: the oscillation left over is exactly
    # V(ωn, ζ)·e^{ζ ωn tₙ} of the unshaped one, for any command that has ended
    wn, zeta = (float(v) for v in shaping.arm_mode(Q))
    dt = 0.002
    zv_off = shaping.zv(1.15 * wn, zeta)
    snapped = Shaper(zv_off.amplitudes, np.round(np.asarray(zv_off.times) / dt) * dt)
    bang = np.concatenate([np.ones(60), -np.ones(60), np.zeros(100)])
    for command in (np.ones(300), bang):
        r = shaping.residual_arm_vibration(Q, snapped, command, dt=dt)
        predicted = float(shaping.residual_vibration(snapped, wn, zeta)) * math.exp(
            zeta * wn * float(snapped.duration))
        assert r.reduction == pytest.approx(predicted, rel=1e-8)
    r_ode = shaping.residual_arm_vibration(Q, snapped, bang, dt=dt, method="ode")
    assert r_ode.reduction == pytest.approx(predicted, rel=1e-6)


def test_robust_shaper_judged_by_the_motion_it_produces():
    samples = _sample_grid()
    w0, z0 = (float(v) for v in shaping.arm_mode(Q))
    zvd = shaping.zvd(w0, z0)
    d = shaping.robust(samples, max_duration=float(zvd.duration), dt=0.002)
    off = Q.replace(Ks=0.8 * Q.Ks, Jl=1.2 * Q.Jl)  # the slowest corner
    bang = np.concatenate([np.ones(50), -np.ones(50), np.zeros(50)])
    r_robust = shaping.residual_arm_vibration(off, d.shaper, bang, dt=0.002)
    r_zvd = shaping.residual_arm_vibration(off, zvd, bang, dt=0.002)
    # each measured once its shaped command has ended (the robust one no later than ZVD's)
    assert r_robust.window_start <= r_zvd.window_start
    assert r_robust.shaped_amplitude < 0.6 * r_zvd.shaped_amplitude
    assert r_zvd.shaped_amplitude < 0.2 * r_zvd.unshaped_amplitude


# --- bad input --------------------------------------------------------------------------------

@pytest.mark.parametrize("call,match", [
    (lambda: shaping.zv(WN, -0.1), "zeta must be a damping ratio in"),
    (lambda: shaping.zvd(WN, 1.0), "zeta must be a damping ratio in"),
    (lambda: shaping.ei(-WN, 0.0), "wn must be a positive natural frequency"),
    (lambda: shaping.ei(WN, 0.0, vtol=0.0), "vtol must be a vibration fraction"),
    (lambda: shaping.ei2(WN, 0.0, vtol=1.5), "vtol must be a vibration fraction"),
    (lambda: shaping.zv(np.array([WN, WN]), 0.0), "scalar wn and zeta"),
    (lambda: shaping.residual_vibration(shaping.zv(WN), WN, 1.2), "zeta must be damping"),
    (lambda: shaping.residual_vibration(shaping.zv(WN), -WN, 0.0), "omega must be non-neg"),
    (lambda: shaping.design(WN, ZETA, max_duration=TD, band=0.0), "band must be"),
    (lambda: shaping.design(WN, ZETA, max_duration=TD, band=-0.1), "band must be"),
    (lambda: shaping.design(WN, -0.01, max_duration=TD), "zeta must be"),
    (lambda: shaping.design(WN, ZETA, max_duration=0.0), "max_duration must be a positive"),
    (lambda: shaping.design(WN, ZETA, max_duration=TD, n_impulses=1), "n_impulses"),
    (lambda: shaping.design(WN, ZETA, max_duration=0.01, dt=0.02), "longer than max_duration"),
    (lambda: shaping.shortest(WN, ZETA, band=0.0), "band must be"),
    (lambda: shaping.shortest(WN, ZETA, band=0.2, max_duration=0.5 * TD), "raise max_duration"),
    (lambda: shaping.robust(np.array([WN]), max_duration=TD), "needs zeta"),
    (lambda: shaping.robust(np.array([WN]), [0.0], max_duration=TD, band=-1), "band must be"),
    (lambda: shaping.insensitivity(shaping.zv(WN), WN, 0.0, vtol=2.0), "vtol must be"),
    (lambda: shaping.shape_command(shaping.zv(WN), np.ones(5), dt=0.0), "dt must be a positive"),
    (lambda: shaping.shape_command(shaping.zv(WN), 1.0, dt=0.01), "time axis"),
    (lambda: Shaper([1.0, 2.0], [0.0]), "same shape"),
    (lambda: Shaper([0.5, 0.5], [0.1, 0.0]), "non-decreasing"),
    (lambda: Shaper.from_dict({"times": [0.0]}), "needs 'amplitudes'"),
    (lambda: shaping.draw_params(Q, ("Kx",), np.eye(1), 3), "unknown parameter"),
    (lambda: shaping.draw_params(Q, ("Ks", "Jl"), np.eye(1), 3), "covariance must be"),
    (lambda: shaping.multimode([WN, 2 * WN], ZETA, kind="magic"), "kind must be one of"),
    (lambda: shaping.robust(np.array([WN]), [0.0], max_duration=TD, plant="flexlink:2"),
     "plant= applies"),
    (lambda: shaping.worst_vibration(shaping.zv(WN), [WN, 2 * WN], 0.0, band=[0.1, 0.2, 0.3]),
     "does not match the modes"),
    (lambda: shaping.design([WN, 2 * WN], ZETA, max_duration=TD, band=[0.1, 1.2]),
     "band must be"),
    (lambda: shaping.residual_arm_vibration(Q, shaping.zv(WN), np.ones(5), dt=0.01,
                                            output="beta"), "output must be one of"),
    (lambda: shaping.oscillatory_modes(Q, plant="flexlink:2"), "needs parameter 'Jl2'"),
])
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# --- the two link modes of flexlink:2 -----------------------------------------------------------

# MODEL.md §9: a second link mode with 1/10 of mode 1's inertia and a hub-held frequency 6.3 times
# mode 1's (√(Ks2/Jl2) = 6.3·√(Ks/Jl)), lightly damped, read by the gauge with weight 1/2
LINK2 = Q.replace(Jl2=0.1 * Q.Jl, Ks2=0.1 * 6.3**2 * Q.Ks, Bl2=1e-5, c2=0.5)
FLEXLINK2 = sysid.plants.get_plant("flexlink:2")


def link2_pairs(params=LINK2):
    """(ωn, ζ) of the upper members of A's complex eigenvalues, by rising |λ| (numpy)."""
    lam = np.linalg.eigvals(np.asarray(FLEXLINK2.linear_model(params).A, float))
    upper = lam[lam.imag > 1e-6]
    upper = upper[np.argsort(np.abs(upper))]
    return np.abs(upper), -upper.real / np.abs(upper)


def test_oscillatory_modes_are_the_pole_pairs_of_every_plant():
    wn, zeta = shaping.oscillatory_modes(LINK2, plant="flexlink:2")
    wn_np, zeta_np = link2_pairs()
    assert wn.shape == zeta.shape == (2,)
    np.testing.assert_allclose(wn, wn_np, rtol=1e-10)
    np.testing.assert_allclose(zeta, zeta_np, rtol=1e-8)
    # 4.947 and 26.62 Hz: mode 1 damped by the hub's back-EMF (ζ 0.130), mode 2 barely (0.0058)
    assert wn / (2 * math.pi) == pytest.approx([4.94718, 26.62258], rel=1e-5)
    assert zeta == pytest.approx([0.130445, 0.0058114], rel=1e-4)
    # arm_mode is the least-damped of them: flexjoint's one pair, flexlink:2's mode 2
    assert shaping.arm_mode(LINK2, plant="flexlink:2") == (wn[1], zeta[1])
    w_q, z_q = shaping.oscillatory_modes(Q)
    assert w_q.shape == (1,) and shaping.arm_mode(Q) == (w_q[0], z_q[0])
    # a batch of parameter sets: (M, K)
    batch = LINK2.replace(Ks2=np.array([0.9, 1.0, 1.1]) * LINK2.Ks2)
    wn_b, zeta_b = shaping.oscillatory_modes(batch, plant="flexlink:2")
    assert wn_b.shape == zeta_b.shape == (3, 2)
    np.testing.assert_allclose(wn_b[1], wn, rtol=1e-12)
    assert np.all(np.diff(wn_b[:, 1]) > 0)


def test_multimode_shaper_quiets_both_link_modes_where_one_zv_leaves_mode_2_ringing():
    wn, zeta = shaping.oscillatory_modes(LINK2, plant="flexlink:2")
    step = np.ones(200)
    zv1 = shaping.zv(wn[0], zeta[0])
    both = shaping.multimode(wn, zeta, kind="zv")
    assert both.n_impulses == 4
    assert float(both.duration) == pytest.approx(float(zv1.duration)
                                                 + float(shaping.zv(wn[1], zeta[1]).duration))
    r1 = shaping.residual_arm_vibration(LINK2, zv1, step, dt=0.002, plant="flexlink:2")
    r2 = shaping.residual_arm_vibration(LINK2, both, step, dt=0.002, plant="flexlink:2")
    np.testing.assert_allclose(r2.mode_hz, wn / (2 * math.pi), rtol=1e-10)
    # mode 1 is quieted by both (3.4e-5 and 1.4e-5 of the unshaped step's); mode 2 keeps 66 %
    # of its ringing under the mode-1 ZV and 0.43 % under the convolution (impulse times split
    # between samples of 2 ms, a twentieth of mode 2's period)
    assert r1.reductions[0] < 1e-3 and r1.reductions[1] > 0.5
    assert np.all(r2.reductions < 0.05)
    assert r2.reductions[1] < 0.01 * r1.reductions[1]
    assert r2.shaped_amplitude == pytest.approx(np.sum(r2.shaped_amplitudes))
    # the modal amplitudes are those of the simulated α: a least-squares fit of the window with
    # the plant's own exponentials (its real pole and both pairs) gives the same amplitudes
    lam = np.linalg.eigvals(np.asarray(FLEXLINK2.linear_model(LINK2).A, float))
    pairs = lam[lam.imag > 1e-6][np.argsort(np.abs(lam[lam.imag > 1e-6]))]
    real = lam[(np.abs(lam.imag) <= 1e-6) & (np.abs(lam) > 1e-6)]
    for r in (r1, r2):
        t = np.asarray(r.unshaped.t)
        window = t >= r.window_start - 1e-12
        s = t[window] - t[window][0]
        basis = [np.ones_like(s)] + [np.exp(p.real * s) for p in real]
        for p in pairs:
            decay = np.exp(p.real * s)
            basis += [decay * np.cos(p.imag * s), decay * np.sin(p.imag * s)]
        for record, amplitudes in ((r.unshaped, r.unshaped_amplitudes),
                                   (r.shaped, r.shaped_amplitudes)):
            y = np.asarray(record.alpha)[window]
            coef, *_ = np.linalg.lstsq(np.stack(basis, 1), y, rcond=None)
            fitted = np.hypot(coef[-4::2], coef[-3::2])
            np.testing.assert_allclose(fitted, amplitudes, rtol=1e-6,
                                       atol=1e-9 * r.unshaped_amplitude)


def test_two_mode_vibration_ratio_is_each_modes_shaper_vibration():
    # impulse times on the grid, linear plant: each mode's oscillation left over is exactly
    # V(ωₖ, ζₖ)·e^{ζₖ ωₖ tₙ} of the unshaped one
    wn, zeta = shaping.oscillatory_modes(LINK2, plant="flexlink:2")
    dt = 0.002
    off = shaping.multimode(1.1 * wn, zeta, kind="zv")
    snapped = Shaper(off.amplitudes, np.round(np.asarray(off.times) / dt) * dt)
    bang = np.concatenate([np.ones(60), -np.ones(60), np.zeros(100)])
    r = shaping.residual_arm_vibration(LINK2, snapped, bang, dt=dt, plant="flexlink:2")
    predicted = np.asarray(shaping.residual_vibration(snapped, wn, zeta)) * np.exp(
        zeta * wn * float(snapped.duration))
    np.testing.assert_allclose(r.reductions, predicted, rtol=1e-7)


def test_joint_two_mode_design_beats_the_convolved_zvs_over_10_percent_bands():
    wn, zeta = shaping.oscillatory_modes(LINK2, plant="flexlink:2")
    conv = shaping.multimode(wn, zeta, kind="zv")
    # the robust designer over both modes of the parameter set, within the convolution's time
    d = shaping.robust(LINK2, plant="flexlink:2", max_duration=float(conv.duration), band=0.1,
                       n_impulses=4, starts=1, initial=conv)
    assert d.duration <= float(conv.duration) * (1 + 1e-12)
    worst_conv = max(worst_on_band(conv, w, z, 0.1) for w, z in zip(wn, zeta, strict=True))
    worst = max(worst_on_band(d.shaper, w, z, 0.1) for w, z in zip(wn, zeta, strict=True))
    assert worst == pytest.approx(d.max_vibration, rel=1e-6)
    # measured: 11.59 % against ZV*ZV's 14.51 %, both 0.1207 s (ZVD*ZVD: 2.11 % in 0.2414 s)
    assert worst_conv == pytest.approx(0.14509, rel=1e-3)
    assert worst < 0.82 * worst_conv
    zvd2 = shaping.multimode(wn, zeta, kind="zvd")
    assert float(zvd2.duration) == pytest.approx(2 * d.duration, rel=1e-9)
    assert shaping.worst_vibration(zvd2, wn, zeta, band=0.1)[0] == pytest.approx(0.02105,
                                                                                   rel=1e-3)
    # one band per mode: ±10 % of mode 1 only, mode 2 at its nominal frequency
    v_per_mode, _ = shaping.worst_vibration(conv, wn, zeta, band=[0.1, 0.0])
    assert v_per_mode == pytest.approx(worst_on_band(conv, wn[0], zeta[0], 0.1), rel=1e-6)
