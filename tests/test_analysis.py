"""Time-series analysis: error bars, power-law fits, replica averages."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.signal import lfilter

from torchrings.analysis import (
    autocorrelation_time,
    block_average,
    blocking_levels,
    fit_power_law,
    fit_power_law_replicas,
    local_slopes,
    replica_average,
    steady_state_mean,
)
from torchrings.observables import (
    interior_packing_fraction,
    neighbor_cutoff,
    ring_centres,
    type1_spanning,
)
from torchrings.params import ModelParams
from torchrings.state import init_state, regular_ring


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


# ---------------------------------------------------------------------- local slopes
def test_local_slopes_pure_power_law_with_noise() -> None:
    """gamma = 0.7 t^(-1/3) with 2% multiplicative noise, 8 replicas: every window gives
    -1/3 within its error bar (4 sigma), and the error bar is the replicas' spread."""
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 10001.0)
    Y = 0.7 * np.maximum(t, 1.0) ** (-1 / 3) * np.exp(0.02 * rng.standard_normal((8, t.size)))
    ls = local_slopes(t, Y, window_decades=0.5, points_per_decade=4, t_min=10.0)
    # windows centred on 10^(k/4) inside [10, 10^4] with half-width 0.25 decade
    np.testing.assert_allclose(np.log10(ls.t), np.arange(5, 16) / 4)
    np.testing.assert_allclose(ls.t_hi / ls.t_lo, 10**0.5)
    assert np.all(ls.replicas == 8)
    assert np.all(np.abs(ls.slope + 1 / 3) < 4 * ls.slope_err)
    assert np.all((ls.slope_err > 1e-4) & (ls.slope_err < 0.01))
    # later windows hold more points (linear times), so their slopes are better measured
    assert ls.slope_err[-1] < ls.slope_err[0]
    assert np.all(ls.n_points[1:] >= ls.n_points[:-1])


def test_local_slopes_crossover_from_quarter_to_third() -> None:
    """y = t^(-1/4) up to t_c = 100, then t^(-1/3) (continuous): windows entirely before
    t_c give -1/4 exactly, windows entirely after give -1/3, those across t_c in between,
    decreasing monotonically through the crossover."""
    t = np.geomspace(1.0, 1e5, 2001)
    tc = 100.0
    y = np.where(t < tc, t ** -0.25, tc ** -0.25 * (t / tc) ** (-1 / 3))
    ls = local_slopes(t, np.stack([y, 1.1 * y]), window_decades=0.5, points_per_decade=8)
    before = ls.t_hi <= tc
    after = ls.t_lo >= tc
    across = ~before & ~after
    assert before.sum() >= 10 and after.sum() >= 10 and across.sum() >= 3
    np.testing.assert_allclose(ls.slope[before], -0.25, atol=1e-12)
    np.testing.assert_allclose(ls.slope[after], -1 / 3, atol=1e-12)
    assert np.all((ls.slope[across] < -0.25) & (ls.slope[across] > -1 / 3))
    assert np.all(np.diff(ls.slope) <= 1e-12)
    # two replicas with the same exponent: no spread
    np.testing.assert_allclose(ls.slope_err, 0.0, atol=1e-12)


def test_local_slopes_error_is_standard_error_of_replica_slopes() -> None:
    """Replicas y_r = t^(-1/3 + d_r): each replica's slope is its own exponent, and the
    error bar is std(d, ddof=1)/sqrt(5) = 0.00707; the mean curve's slope lies in the
    replicas' range."""
    d = np.array([-0.02, -0.01, 0.0, 0.01, 0.02])
    t = np.geomspace(1.0, 1e4, 801)
    Y = t[None, :] ** (-1 / 3 + d[:, None])
    ls = local_slopes(t, Y, window_decades=1.0, points_per_decade=2)
    np.testing.assert_allclose(ls.per_replica, (-1 / 3 + d)[:, None] * np.ones_like(ls.t),
                               atol=1e-12)
    assert ls.slope_err == pytest.approx(np.full(ls.t.size, 0.0158113883 / math.sqrt(5)),
                                         rel=1e-8)
    assert np.all(np.abs(ls.slope + 1 / 3) < 0.02)


def test_local_slopes_shorter_replica_leaves_late_windows_and_one_replica_has_no_error() -> None:
    t = np.arange(1.0, 1001.0)
    a = t ** -0.3
    b = np.where(t <= 100.0, 2 * t ** -0.3, np.nan)  # a replica that stopped at t = 100
    ls = local_slopes(t, [a, b], window_decades=0.5, points_per_decade=4, t_min=10.0)
    assert list(ls.replicas) == [2, 2, 2, 1, 1, 1, 1]  # window 3 ends at t = 100
    np.testing.assert_allclose(ls.slope, -0.3, atol=1e-12)  # no jump where b drops out
    assert np.all(ls.slope_err[:3] < 1e-12) and np.all(np.isnan(ls.slope_err[3:]))
    one = local_slopes(t, a, window_decades=0.5, points_per_decade=4)
    assert one.n_points[0] == 3 and np.isnan(one.slope[0])  # [1, 3.2]: below min_points
    one = local_slopes(t, a, window_decades=0.5, points_per_decade=4, t_min=10.0)
    assert np.all(np.isnan(one.slope_err)) and np.all(np.isfinite(one.slope))


def test_local_slopes_too_short_or_empty_gives_empty_not_exception() -> None:
    t = np.linspace(0.0, 2.0, 21)
    short = local_slopes(t, np.exp(-t), window_decades=1.0, t_min=1.0)
    assert short.t.size == 0 and short.per_replica.shape == (1, 0)
    nan = local_slopes(t, np.full((2, t.size), np.nan))
    assert nan.t.size == 0 and nan.slope_err.size == 0
    with pytest.raises(ValueError, match="points"):
        local_slopes(t, np.ones(5))


# ---------------------------------------------------------------------- frame analyses
@pytest.fixture(scope="module")
def lattice() -> tuple[np.ndarray, np.ndarray, ModelParams]:
    """The N = 1000 initial hexagonal lattice (R0 = 60.16): centres and positions."""
    p = ModelParams(N=1000)
    st = init_state(p, seed=0)
    return ring_centres(st.positions).numpy(), st.positions.numpy(), p


def _types(mask: np.ndarray) -> np.ndarray:
    return np.where(mask, 1, 2)


def test_band_across_the_disc_spans(lattice) -> None:
    c, _, p = lattice
    span = type1_spanning(c, _types(np.abs(c[:, 1]) < 4.0), p.R0, neighbor_cutoff(p))
    assert span.spans and span.c_in == 1.0 and span.largest == span.N1
    assert span.wall_angle == pytest.approx(np.pi, abs=0.05)  # touches at 0 and pi
    assert span.extent > 0.95  # the band is nearly a diameter long
    # the same band with a gap in the middle is two clusters, neither spans
    cut = (np.abs(c[:, 1]) < 4.0) & (np.abs(c[:, 0]) > 6.0)
    two = type1_spanning(c, _types(cut), p.R0, neighbor_cutoff(p))
    assert not two.spans and two.c_in == pytest.approx(0.5, abs=0.05)
    assert two.wall_angle < 0.2 and 0.40 < two.extent < 0.48  # centres x = 6..58


def test_compact_blob_and_one_sided_domain_do_not_span(lattice) -> None:
    c, _, p = lattice
    r = np.hypot(c[:, 0], c[:, 1])
    blob = type1_spanning(c, _types(r < 20.0), p.R0, neighbor_cutoff(p))
    assert not blob.spans and blob.c_in == 1.0 and blob.wall_rings == 0
    assert np.isnan(blob.wall_angle)
    assert blob.extent == pytest.approx(40.0 / (2 * p.R0), abs=0.04)
    # a domain against the wall on one side only: it reaches the band, not across
    side = np.hypot(c[:, 0] - 50.0, c[:, 1]) < 20.0
    one = type1_spanning(c, _types(side), p.R0, neighbor_cutoff(p))
    assert not one.spans and one.wall_rings > 10 and one.wall_angle < np.pi / 2
    # an L from the wall at 0 degrees to the wall at 90 degrees: 90 degrees apart, no span
    ell = ((np.abs(c[:, 1]) < 4.0) & (c[:, 0] > -4.0)) | ((np.abs(c[:, 0]) < 4.0)
                                                          & (c[:, 1] > -4.0))
    quarter = type1_spanning(c, _types(ell), p.R0, neighbor_cutoff(p))
    assert not quarter.spans and quarter.wall_angle == pytest.approx(np.pi / 2, abs=0.2)
    # (the 8-sigma-wide arms reach the band within asin(4/50) = 0.08 of 0 and 90 degrees)
    # ... and it spans with a looser angle criterion
    assert type1_spanning(c, _types(ell), p.R0, neighbor_cutoff(p), min_angle=1.4).spans


def test_spanning_without_type1_and_largest_of_two(lattice) -> None:
    c, _, p = lattice
    none = type1_spanning(c, np.full(len(c), 2), p.R0)
    assert not none.spans and np.isnan(none.c_in) and none.largest == 0
    small = np.hypot(c[:, 0] + 30.0, c[:, 1]) < 8.0
    band = (np.abs(c[:, 1]) < 4.0) & (c[:, 0] > -10.0)  # reaches the wall at 0 only
    both = type1_spanning(torch.as_tensor(c), _types(small | band), p.R0)
    assert both.largest == int(band.sum()) and not both.spans
    assert both.c_in == pytest.approx(band.sum() / (band | small).sum())
    with pytest.raises(ValueError, match="centres"):
        type1_spanning(c[:, :1], np.ones(len(c)), p.R0)


def test_interior_packing_fraction_of_the_lattice_is_phi(lattice) -> None:
    """The initial lattice is built to have packing fraction phi = 0.895 exactly; with
    regular rings of area A0 the measured and nominal estimates agree."""
    _, pos, p = lattice
    d = interior_packing_fraction(pos, p.R0, p.A_r, margin=10.0)
    assert d.r_in == pytest.approx(p.R0 - 10.0)
    assert d.phi == pytest.approx(p.phi, rel=0.01)
    assert d.phi_nominal == pytest.approx(d.phi, rel=1e-9)
    assert d.rings * p.A_r / (np.pi * d.r_in**2) == pytest.approx(d.phi, rel=1e-12)
    # rings shrunk to 90% of A0 about their centres: the measured phi falls by
    # 0.1 A0 / A_r, the nominal one stays
    c = pos.mean(axis=1, keepdims=True)
    small = c + np.sqrt(0.9) * (pos - c)
    s = interior_packing_fraction(small, p.R0, p.A_r, margin=10.0)
    assert s.phi_nominal == pytest.approx(d.phi_nominal, rel=0.01)
    assert s.phi / s.phi_nominal == pytest.approx(1 - 0.1 * p.A0 / p.A_r, rel=1e-9)


def test_interior_packing_fraction_counts_particles_exactly() -> None:
    """One ring inside, one with half its particles inside: 1.5 rings of area A_r."""
    p = ModelParams(N=2)
    ring = regular_ring(p)  # 10 particles, ring radius 1.45
    inside = ring + np.array([0.0, 0.0])
    # particle angles 0, 36, ..., 324 degrees: x > 0 for 0, 36, 72, 288, 324 (five of ten)
    half = ring + np.array([20.0, 0.0])
    d = interior_packing_fraction(np.stack([inside, half]), R0=30.0, A_r=p.A_r, margin=10.0)
    assert d.rings == 1.5
    assert d.phi == pytest.approx(1.5 * p.A_r / (np.pi * 20.0**2), rel=1e-12)
    with pytest.raises(ValueError, match="interior"):
        interior_packing_fraction(np.stack([inside]), R0=5.0, A_r=p.A_r, margin=10.0)


def test_spanning_c_in_is_the_logged_observable() -> None:
    """type1_spanning uses the clusters of observables(): the same c_in and largest."""
    from torchrings.observables import observables

    p = ModelParams(N=500, f=0.5)
    st = init_state(p, seed=3)
    obs = observables(st, p)
    span = type1_spanning(ring_centres(st.positions), st.types, p.R0, neighbor_cutoff(p))
    assert span.c_in == obs["c_in"] and span.largest == obs["largest"]
    assert span.N1 == obs["N1"] == 250
