import math

import numpy as np
import pytest

from vpsim.fly.wind import VERTICAL_GUST_RATIO, Wind


def _series(wind, times):
    return np.array([wind.velocity(t) for t in times])


def test_steady_wind_without_gusts_is_exact():
    w = Wind(mean_mps=3.0, direction_deg=90.0, gust_mps=0.0, seed=1)
    v = _series(w, np.linspace(0.0, 50.0, 101))
    np.testing.assert_allclose(v, np.broadcast_to([0.0, 3.0, 0.0], v.shape), atol=1e-12)


def test_mean_and_gust_statistics_over_a_long_run():
    mean, gust, tau = 4.0, 0.8, 2.0
    w = Wind(mean, 30.0, gust, tau, seed=3)
    dt = 0.1
    v = _series(w, np.arange(0.0, 20000.0, dt))  # 10^4 correlation times
    expected = mean * np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    # the standard error of the mean of an OU process is sigma sqrt(2 tau / T) ~ 0.011 m/s
    np.testing.assert_allclose(v.mean(axis=0), expected, atol=0.05)
    std = v.std(axis=0)
    np.testing.assert_allclose(std, gust * np.array([1.0, 1.0, VERTICAL_GUST_RATIO]), rtol=0.05)
    # first-order correlation: rho(lag) = exp(-lag / tau)
    g = v[:, 0] - v[:, 0].mean()
    lag = int(tau / dt)
    rho = float(g[:-lag] @ g[lag:]) / float(g @ g)
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)


def test_statistics_do_not_depend_on_the_step():
    coarse = _series(Wind(0.0, 0.0, 1.0, 1.0, seed=5), np.arange(0.0, 5000.0, 0.5))
    fine = _series(Wind(0.0, 0.0, 1.0, 1.0, seed=6), np.arange(0.0, 5000.0, 1.0 / 48.0))
    np.testing.assert_allclose(coarse.std(axis=0), fine.std(axis=0), rtol=0.1)


def test_deterministic_by_seed_and_repeatable_at_equal_times():
    times = np.cumsum(np.full(500, 1.0 / 240.0))
    a = _series(Wind(2.0, 45.0, 0.5, 2.0, seed=7), times)
    b = _series(Wind(2.0, 45.0, 0.5, 2.0, seed=7), times)
    c = _series(Wind(2.0, 45.0, 0.5, 2.0, seed=8), times)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    w = Wind(2.0, 45.0, 0.5, 2.0, seed=7)
    np.testing.assert_array_equal(w.velocity(1.0), w.velocity(1.0))


def test_gusts_are_smooth_and_time_must_not_go_back():
    w = Wind(0.0, 0.0, 1.0, 2.0, seed=0)
    v = _series(w, np.arange(0.0, 100.0, 1.0 / 240.0))
    # increments over dt have std sigma sqrt(2 dt / tau) ~ 0.046 m/s
    assert np.abs(np.diff(v[:, 0])).max() < 0.3
    with pytest.raises(ValueError):
        w.velocity(50.0)
    with pytest.raises(ValueError):
        Wind(-1.0)


def test_the_height_profile_is_monotone_exact_at_the_reference_and_finite_at_the_ground():
    from vpsim.fly.wind import MIN_HEIGHT_M, profile_factor

    heights = np.array([0.0, 0.05, MIN_HEIGHT_M, 2.0, 10.0, 50.0, 200.0])
    factors = np.array([profile_factor(h) for h in heights])
    assert np.all(np.diff(factors) >= 0) and np.all(np.diff(factors[2:]) > 0)
    assert profile_factor(10.0) == pytest.approx(1.0)
    assert factors[0] == factors[1] == profile_factor(MIN_HEIGHT_M) > 0  # held, not zero
    assert profile_factor(200.0) == pytest.approx(20.0 ** 0.14)  # ~1.52 at a tower's top
    w = Wind(mean_mps=2.0, direction_deg=0.0, gust_mps=0.0, seed=1)
    np.testing.assert_allclose(w.velocity(0.0, 10.0), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(w.velocity(1.0, 160.0), [2.0 * 16.0 ** 0.14, 0.0, 0.0])
    uniform = Wind(mean_mps=2.0, gust_mps=0.0, shear_exponent=0.0)
    np.testing.assert_allclose(uniform.velocity(0.0, 200.0), [2.0, 0.0, 0.0])
