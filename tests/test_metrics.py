"""FIT %, RMSE and the whiteness test against hand-computable cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sysid.metrics import fit_percent, rmse, whiteness


def test_fit_percent_limits_and_a_hand_value():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert float(fit_percent(y, y)) == 100.0
    assert float(fit_percent(y, np.full(4, 2.5))) == pytest.approx(0.0, abs=1e-12)
    # ‖y − ŷ‖ = √(0.25·4) = 1, ‖y − 2.5‖ = √5
    assert float(fit_percent(y, y + 0.5)) == pytest.approx(100 * (1 - 1 / np.sqrt(5)))
    assert float(fit_percent(y, -y)) < 0


def test_fit_percent_matches_matlab_compare_definition_on_batches():
    rng = np.random.default_rng(0)
    y = rng.standard_normal((3, 2, 500)).cumsum(-1)
    y_hat = y + 0.1 * rng.standard_normal(y.shape)
    got = np.asarray(fit_percent(y, y_hat))
    assert got.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            expected = 100 * (1 - np.linalg.norm(y[i, j] - y_hat[i, j])
                              / np.linalg.norm(y[i, j] - y[i, j].mean()))
            assert got[i, j] == pytest.approx(expected, rel=1e-12)


def test_rmse_and_gradients():
    y = jnp.array([0.0, 1.0, 2.0])
    assert float(rmse(y, y + 0.3)) == pytest.approx(0.3)
    grad = jax.grad(lambda s: fit_percent(y, y * s))(0.9)
    eps = 1e-6
    fd = (fit_percent(y, y * (0.9 + eps)) - fit_percent(y, y * (0.9 - eps))) / (2 * eps)
    assert float(grad) == pytest.approx(float(fd), rel=1e-6)


def test_white_noise_passes_at_about_the_nominal_rate():
    rejections = [not whiteness(np.random.default_rng(seed).standard_normal(2000),
                                alpha=0.05).white for seed in range(200)]
    assert 0.01 <= np.mean(rejections) <= 0.10  # 5 % nominal, 200 draws


def test_coloured_noise_fails_and_the_autocorrelation_is_right():
    rng = np.random.default_rng(1)
    n = 5000
    white = rng.standard_normal(n)
    ar = np.empty(n)
    ar[0] = white[0]
    for k in range(1, n):
        ar[k] = 0.5 * ar[k - 1] + white[k]
    test = whiteness(ar, lags=10)
    assert not test.white and test.p_value < 1e-10
    assert test.autocorrelation[0] == 1.0
    # AR(1) with φ = 0.5: r_k ≈ 0.5^k
    np.testing.assert_allclose(test.autocorrelation[1:4], [0.5, 0.25, 0.125], atol=0.04)
    assert test.fraction_outside > 0.3
    assert test.bound == pytest.approx(2.5758 / np.sqrt(n), rel=1e-4)


@pytest.mark.parametrize(
    "residual, kwargs, fragment",
    [(np.ones((2, 50)), {}, "one record"), (np.ones(50), {}, "constant"),
     (np.r_[np.ones(49), np.nan], {}, "NaN"), (np.arange(50.0), {"lags": 49}, "lags"),
     (np.arange(50.0), {"alpha": 1.5}, "alpha")],
)
def test_whiteness_bad_input(residual, kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        whiteness(residual, **kwargs)
