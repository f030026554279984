"""Time-series analysis: error bars, power-law fits, replica averages."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from torchrings.analysis import (
    autocorrelation_time,
    block_average,
    blocking_levels,
    fit_power_law,
    fit_power_law_replicas,
    replica_average,
    steady_state_mean,
)


def ar1(a: float, n: int, rng: np.random.Generator, reps: int | None = None) -> np.ndarray:
    """x_t = a x_{t-1} + e_t, e ~ N(0, 1), started from the stationary distribution."""
    shape = (n,) if reps is None else (reps, n)
    e = rng.standard_normal(shape)
    x0 = rng.standard_normal(shape[:-1]) / math.sqrt(1 - a * a)
    zi = (a * x0)[..., None]
    return lfilter([1.0], [1.0, -a], e, axis=-1, zi=zi)[0]


def ar1_exact_stderr(a: float, n: int) -> float:
    """sqrt(Var(mean)) of a stationary AR(1) of unit innovations, finite n exactly."""
    k = np.arange(1, n)
    var_x = 1.0 / (1 - a * a)
    return math.sqrt(var_x / n * (1 + 2 * np.sum((1 - k / n) * a**k)))


# ---------------------------------------------------------------------- error bars
def test_block_average_ar1_matches_exact_stderr() -> None:
    a, n = 0.9, 1 << 16
    x = ar1(a, n, np.random.default_rng(0))
    exact = ar1_exact_stderr(a, n)  # ~ 0.039; inefficiency (1 + a)/(1 - a) = 19
    res = block_average(x)
    assert res.converged
    assert res.stderr == pytest.approx(exact, rel=0.15)
    assert res.n_eff == pytest.approx(n * (1 - a) / (1 + a), rel=0.3)
    assert res.inefficiency == pytest.approx(19.0, rel=0.3)
    # the naive error bar is sqrt(19) ~ 4.4 times too small
    assert res.levels[0].stderr < exact / 3.5
    acf = steady_state_mean(x, method="acf")
    assert acf.converged and acf.stderr == pytest.approx(exact, rel=0.15)
    tau, ok = autocorrelation_time(x)
    assert ok and tau == pytest.approx(0.5 * (1 + a) / (1 - a), rel=0.2)


def test_block_average_error_bar_is_calibrated() -> None:
    """Over 200 independent AR(1) runs the quoted stderr matches the scatter of the means."""
    a, n, reps = 0.8, 1 << 13, 200
    X = ar1(a, n, np.random.default_rng(1), reps=reps)
    res = [block_average(row) for row in X]
    means = np.array([r.mean for r in res])
    errs = np.array([r.stderr for r in res])
    exact = ar1_exact_stderr(a, n)
    assert np.std(means, ddof=1) == pytest.approx(exact, rel=0.15)
    assert math.sqrt(np.mean(errs**2)) == pytest.approx(exact, rel=0.12)
    cover = np.mean(np.abs(means) <= errs)
    assert 0.58 <= cover <= 0.78  # nominal 68 %


def test_uncorrelated_data_and_short_or_nan_series() -> None:
    x = np.random.default_rng(2).standard_normal(4096)
    r = block_average(x)
    assert r.stderr == pytest.approx(1 / 64, rel=0.15)
    assert r.inefficiency == pytest.approx(1.0, abs=0.35)
    levels = blocking_levels(x)
    assert [lv.block_size for lv in levels[:3]] == [1, 2, 4]
    assert levels[-1].n_blocks == 2
    # NaN samples are dropped
    y = x.copy()
    y[::10] = np.nan
    assert steady_state_mean(y).n_samples == 4096 - 410
    assert math.isnan(block_average([]).mean)
    assert math.isnan(block_average([1.0]).stderr)
    # too short for its correlation time: flagged
    z = ar1(0.999, 256, np.random.default_rng(3))
    assert not block_average(z).converged


def test_steady_state_window_selection() -> None:
    t = np.arange(2000) * 0.5
    y = np.where(t < 200, 5.0, 0.0) + 0.01 * np.random.default_rng(4).standard_normal(t.size)
    full = steady_state_mean(y)
    tail = steady_state_mean(y, t=t, t_min=200.0)
    assert full.mean > 0.5
    assert tail.n_samples == 1600 and abs(tail.mean) < 3 * tail.stderr + 1e-3
    assert steady_state_mean(y, discard=0.25).n_samples == 1500
    with pytest.raises(ValueError):
        steady_state_mean(y, t_min=1.0)
    with pytest.raises(ValueError):
        steady_state_mean(y, method="nope")


# ---------------------------------------------------------------------- power-law fits
def test_power_law_fit_recovers_exponent_within_error_bar() -> None:
    rng = np.random.default_rng(5)
    t = np.logspace(0, 3, 60)
    lam, amp, noise = -1.0 / 3.0, 0.7, 0.03
    y = amp * t**lam * np.exp(noise * rng.standard_normal(t.size))
    fit = fit_power_law(t, y, y0=amp)
    assert abs(fit.exponent - lam) <= 2 * fit.exponent_err
    assert fit.exponent_err == pytest.approx(noise / math.sqrt(np.sum(
        (np.log(t) - np.log(t).mean()) ** 2)), rel=0.3)
    assert fit.prefactor == pytest.approx(1.0, abs=3 * fit.prefactor_err)
    assert fit.n_points == 60 and fit(1.0) == pytest.approx(fit.prefactor)
    # weighted with the true sigma: the same exponent within errors
    w = fit_power_law(t, y, y0=amp, sigma=noise * y)
    assert w.method == "weighted" and abs(w.exponent - lam) <= 2 * w.exponent_err


def test_power_law_error_bar_is_calibrated() -> None:
    rng = np.random.default_rng(6)
    t = np.logspace(0, 2, 40)
    hits = 0
    for _ in range(300):
        y = 2.0 * t ** (2 / 3) * np.exp(0.05 * rng.standard_normal(t.size))
        f = fit_power_law(t, y)
        hits += abs(f.exponent - 2 / 3) <= f.exponent_err
    assert 0.60 <= hits / 300 <= 0.76  # nominal 68 %


def test_power_law_window_excludes_transient_and_saturation() -> None:
    """gamma/gamma_0: flat until t = 10, t^(-1/3) until t = 1000, then saturates."""
    rng = np.random.default_rng(7)
    t = np.arange(1, 20001) * 0.5
    g = np.clip((t / 10.0) ** (-1 / 3), 0.1, 1.0) * 0.7
    g[t > 1000] = 0.7 * (100.0) ** (-1 / 3)
    g *= np.exp(0.02 * rng.standard_normal(t.size))
    bad = fit_power_law(t, g)
    good = fit_power_law(t, g, t_min=20.0, t_max=800.0, log_bins=30)
    assert abs(bad.exponent + 1 / 3) > 0.1
    assert abs(good.exponent + 1 / 3) <= 3 * good.exponent_err
    assert abs(good.exponent + 1 / 3) < 0.01
    assert good.t_min >= 20.0 and good.t_max <= 800.0 and good.n_points <= 30
    assert good.y0 == pytest.approx(g[0])


def test_power_law_replicas_and_degenerate_inputs() -> None:
    rng = np.random.default_rng(8)
    t = np.logspace(0, 3, 50)
    # correlated noise in each run (random walk in log y): OLS error is too small,
    # the replica spread is honest
    Y = np.array([3.0 * t ** (2 / 3) * np.exp(np.cumsum(0.02 * rng.standard_normal(t.size)))
                  for _ in range(16)])
    rep = fit_power_law_replicas(t, Y)
    assert rep.method == "replicas" and len(rep.per_replica) == 16
    assert abs(rep.exponent - 2 / 3) <= 3 * rep.exponent_err
    assert rep.exponent_err == pytest.approx(np.std(rep.per_replica, ddof=1) / 4)
    # degenerate inputs give NaN, never an exception
    assert math.isnan(fit_power_law([1.0], [1.0]).exponent)
    two = fit_power_law([1.0, 10.0], [1.0, 0.1])
    assert two.exponent == pytest.approx(-1.0) and math.isnan(two.exponent_err)
    assert math.isnan(fit_power_law(t, -np.ones_like(t)).exponent)
    with_nan = 2.0 * t**-0.5
    with_nan[::5] = np.nan
    assert fit_power_law(t, with_nan, y0=2.0).exponent == pytest.approx(-0.5)


# ---------------------------------------------------------------------- replica averages
def test_replica_average_with_nan_and_ragged_series() -> None:
    Y = np.array([[1.0, 2.0, np.nan], [3.0, np.nan, np.nan], [5.0, 4.0, np.nan]])
    r = replica_average(Y)
    np.testing.assert_allclose(r.mean[:2], [3.0, 3.0])
    assert math.isnan(r.mean[2])
    np.testing.assert_array_equal(r.count, [3, 2, 0])
    np.testing.assert_allclose(r.std[:2], [2.0, math.sqrt(2.0)])
    np.testing.assert_allclose(r.stderr[:2], [2.0 / math.sqrt(3), 1.0])
    rag = replica_average([[1.0, 2.0], [3.0]])
    np.testing.assert_allclose(rag.mean, [2.0, 2.0])
    assert rag.count.tolist() == [2, 1] and math.isnan(rag.std[1])
    one = replica_average(np.array([1.0, 2.0]))
    assert one.mean.tolist() == [1.0, 2.0] and one.count.tolist() == [1, 1]


def test_block_average_of_an_alternating_series_has_a_finite_error_bar() -> None:
    """Pair averages of 0.5, 0.6, 0.5, ... are all 0.55 (a zero error bar at level 1): the
    blocking must not divide by it. Seen with c_in of a Fig. 3 run."""
    x = np.tile([0.5, 0.6], 64)
    r = block_average(x)
    assert r.mean == pytest.approx(0.55)
    assert math.isfinite(r.stderr) and r.stderr > 0
    assert math.isfinite(r.n_eff) and not r.converged
