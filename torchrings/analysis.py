"""Time-series analysis for turning runs into the paper's figures (numpy/scipy only).

- :func:`steady_state_mean`: mean of a stationary part of a series with an honest error bar,
  by Flyvbjerg-Petersen blocking (:func:`block_average`, default) or by the integrated
  autocorrelation time with Sokal's automatic window (:func:`autocorrelation_time`).
- :func:`fit_power_law`: log-log least-squares fit of ``y(t)/y0 = A t^lambda`` over a chosen
  window ``[t_min, t_max]``, e.g. ``gamma(t)/gamma_0 ~ t^(-1/3)`` and ``M(t)/M_0 ~ t^(2/3)``
  (MODEL.md, "What the paper reports", Fig. 4); :func:`fit_power_law_replicas` gives an error
  bar from the spread over independent replicas.
- :func:`replica_average`: mean, spread and standard error over replicas of aligned series,
  ignoring NaN (e.g. an undefined ``gamma``, see :mod:`torchrings.observables`).
- :func:`local_slopes`: the effective exponent ``lambda_eff(t) = d ln y / d ln t`` of a
  replica-averaged curve over log-spaced sliding windows, with an error bar from the spread
  over replicas (how coarsening studies tell ``t^(-1/3)`` from ``t^(-1/4)``).

NaN rule: NaN (and, for the power-law fit, non-positive) values are treated as missing data
and dropped before any estimate; a result that cannot be formed is NaN, never an exception
(a series that is too short for an error bar gives ``stderr = nan``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

ArrayLike = Sequence[float] | np.ndarray


# ---------------------------------------------------------------------- steady-state mean
@dataclass(frozen=True)
class BlockLevel:
    """One level of the blocking transformation.

    Attributes:
        block_size: samples per block (``2^level``).
        n_blocks: number of blocks at this level.
        stderr: standard error of the mean estimated from the block means.
        stderr_err: its own uncertainty, ``stderr / sqrt(2 (n_blocks - 1))``.
    """

    block_size: int
    n_blocks: int
    stderr: float
    stderr_err: float


@dataclass(frozen=True)
class SteadyStateMean:
    """Mean of a (stationary) series with its error bar.

    Attributes:
        mean: sample mean.
        stderr: standard error of the mean, correlations included.
        n_eff: effective number of independent samples, ``var(x) / stderr^2``.
        n_samples: number of (finite) samples used.
        inefficiency: statistical inefficiency ``g = n_samples / n_eff = 1 + 2 sum_k rho_k``
            (``= 2 tau_int`` in Sokal's convention; 1 for uncorrelated data).
        block_size: samples per block at the chosen blocking level (1 for ``method="acf"``).
        converged: False when the estimate is not trustworthy: no blocking level meets the
            optimal-block criterion, or the autocorrelation window did not close (the series
            is too short compared with its correlation time). ``stderr`` is then a lower
            bound at best.
        method: ``"blocking"`` or ``"acf"``.
        levels: the blocking levels (empty for ``"acf"``), for plotting the plateau.
    """

    mean: float
    stderr: float
    n_eff: float
    n_samples: int
    inefficiency: float
    block_size: int
    converged: bool
    method: str
    levels: tuple[BlockLevel, ...] = field(default=(), repr=False)


def _finite(x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    return a[np.isfinite(a)]


def blocking_levels(x: ArrayLike) -> list[BlockLevel]:
    """Flyvbjerg-Petersen blocking of ``x`` (NaN dropped).

    Level 0 is the data itself; each further level averages neighbouring pairs (dropping a
    last odd sample). Levels are kept while at least two blocks remain.
    """
    a = _finite(x)
    levels: list[BlockLevel] = []
    size = 1
    while a.size >= 2:
        nb = a.size
        sem = math.sqrt(float(np.var(a, ddof=1)) / nb)
        levels.append(BlockLevel(size, nb, sem, sem / math.sqrt(2.0 * (nb - 1))))
        m = nb // 2
        a = 0.5 * (a[0:2 * m:2] + a[1:2 * m:2])
        size *= 2
    return levels


def block_average(x: ArrayLike) -> SteadyStateMean:
    """Mean and error bar of ``x`` by Flyvbjerg-Petersen blocking.

    The blocking level is chosen automatically with the criterion of Lee, Needs and Towler
    (Phys. Rev. B 84, 224108 (2011), as in ``pyblock``): the smallest block size ``B`` with
    ``B^3 > 2 n (stderr_B / stderr_0)^4``. When no level satisfies it the series is too short;
    the largest stderr among levels with at least 4 blocks is returned with
    ``converged=False``.
    """
    a = _finite(x)
    n = int(a.size)
    if n == 0:
        return SteadyStateMean(math.nan, math.nan, math.nan, 0, math.nan, 1, False,
                               "blocking")
    mean = float(a.mean())
    levels = blocking_levels(a)
    if not levels or levels[0].stderr == 0.0:
        sem = levels[0].stderr if levels else math.nan
        return SteadyStateMean(mean, sem, float(n) if levels else math.nan, n,
                               1.0 if levels else math.nan, 1, bool(levels), "blocking",
                               tuple(levels))
    s0 = levels[0].stderr
    chosen = None
    for lev in levels:
        if lev.block_size ** 3 > 2.0 * n * (lev.stderr / s0) ** 4:
            chosen = lev
            break
    tiny = 1e-9 * s0  # (a vanishing error bar at a coarse level, e.g. of a series that
    # alternates between two values, says nothing: take the largest error bar instead)
    converged = chosen is not None and chosen.n_blocks >= 4 and chosen.stderr > tiny
    if not converged:
        usable = [lev for lev in levels if lev.n_blocks >= 4] or levels
        chosen = max(usable, key=lambda lev: lev.stderr)
    var = float(np.var(a, ddof=1))
    n_eff = var / chosen.stderr ** 2 if chosen.stderr > tiny else float(n)
    return SteadyStateMean(mean, chosen.stderr, n_eff, n, n / n_eff, chosen.block_size,
                           converged, "blocking", tuple(levels))


def autocorrelation_time(x: ArrayLike, c: float = 5.0) -> tuple[float, bool]:
    """Integrated autocorrelation time ``tau_int = 1/2 + sum_{k>=1} rho_k`` (Sokal), in samples.

    Uses an FFT autocorrelation and Sokal's automatic window (the smallest ``W`` with
    ``W >= c tau_int(W)``). Returns ``(tau_int, converged)``; ``converged`` is False when no
    window satisfies the criterion within the series (then ``tau_int`` at the longest window
    is returned).
    """
    a = _finite(x)
    n = a.size
    if n < 2:
        return math.nan, False
    a = a - a.mean()
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(a, nfft)
    acf = np.fft.irfft(f * np.conj(f), nfft)[:n]
    if acf[0] <= 0.0:
        return 0.5, True
    rho = acf / acf[0]
    taus = np.cumsum(rho) - 0.5  # tau(W) = 1/2 + sum_{k=1..W} rho_k
    w = np.arange(n)
    ok = w >= c * taus
    if np.any(ok[1:]):
        k = int(np.argmax(ok[1:])) + 1
        return float(taus[k]), True
    return float(taus[-1]), False


def steady_state_mean(y: ArrayLike, t: ArrayLike | None = None, t_min: float | None = None,
                      discard: float = 0.0, method: str = "blocking") -> SteadyStateMean:
    """Steady-state mean of a time series with an honest (correlation-aware) error bar.

    Args:
        y: the series (e.g. ``gamma`` at the recorded times). NaN samples are dropped.
        t: the times of ``y`` (needed only with ``t_min``).
        t_min: keep only samples with ``t >= t_min`` (the end of the transient).
        discard: otherwise, drop this leading fraction of the samples (``0 <= discard < 1``).
        method: ``"blocking"`` (Flyvbjerg-Petersen, :func:`block_average`) or ``"acf"``
            (``stderr^2 = 2 tau_int var / n`` with :func:`autocorrelation_time`).

    Returns:
        :class:`SteadyStateMean` (mean, stderr, effective number of samples ``n_eff``, ...).
    """
    a = np.asarray(y, dtype=np.float64).ravel()
    if t_min is not None:
        if t is None:
            raise ValueError("steady_state_mean: t_min needs the times t")
        tt = np.asarray(t, dtype=np.float64).ravel()
        if tt.shape != a.shape:
            raise ValueError(f"t has shape {tt.shape} but y has shape {a.shape}")
        a = a[tt >= t_min]
    elif not 0.0 <= discard < 1.0:
        raise ValueError(f"discard = {discard} is invalid: allowed range is 0 <= discard < 1")
    else:
        a = a[int(math.floor(discard * a.size)):]
    if method == "blocking":
        return block_average(a)
    if method != "acf":
        raise ValueError(f"method = {method!r} is invalid: allowed are 'blocking', 'acf'")
    a = _finite(a)
    n = int(a.size)
    if n < 2:
        mean = float(a.mean()) if n else math.nan
        return SteadyStateMean(mean, math.nan, math.nan, n, math.nan, 1, False, "acf")
    tau, conv = autocorrelation_time(a)
    g = max(2.0 * tau, 1e-12)
    var = float(np.var(a, ddof=1))
    return SteadyStateMean(float(a.mean()), math.sqrt(g * var / n), n / g, n, g, 1, conv,
                           "acf")


# ---------------------------------------------------------------------- power-law fits
@dataclass(frozen=True)
class PowerLawFit:
    """Result of a fit ``y(t)/y0 = prefactor * t^exponent``.

    Attributes:
        exponent: the power ``lambda``.
        exponent_err: its one-sigma uncertainty (see :func:`fit_power_law` for its meaning).
        prefactor: ``A`` (in units of ``y/y0``).
        prefactor_err: its one-sigma uncertainty.
        y0: the normalisation used.
        t_min, t_max: the window actually fitted (first and last time used).
        n_points: number of points fitted (bins, with ``log_bins``).
        residual_std: standard deviation of the residuals of ``log(y/y0)``.
        method: ``"ols"``, ``"weighted"`` or ``"replicas"``.
        per_replica: exponents of the individual replicas (``"replicas"`` only).
    """

    exponent: float
    exponent_err: float
    prefactor: float
    prefactor_err: float
    y0: float
    t_min: float
    t_max: float
    n_points: int
    residual_std: float
    method: str
    per_replica: tuple[float, ...] = ()

    def __call__(self, t: ArrayLike) -> np.ndarray:
        """The fitted ``y/y0`` at times ``t``."""
        return self.prefactor * np.asarray(t, dtype=np.float64) ** self.exponent


def _nan_fit(y0: float, method: str) -> PowerLawFit:
    nan = math.nan
    return PowerLawFit(nan, nan, nan, nan, y0, nan, nan, 0, nan, method)


def fit_power_law(t: ArrayLike, y: ArrayLike, t_min: float | None = None,
                  t_max: float | None = None, y0: float | None = None,
                  sigma: ArrayLike | None = None, log_bins: int | None = None
                  ) -> PowerLawFit:
    """Least-squares fit of ``log(y/y0) = log A + lambda log t`` on ``t_min <= t <= t_max``.

    Args:
        t, y: the series (e.g. ``t`` and ``gamma(t)``); points with ``t <= 0``, ``y <= 0`` or
            NaN are dropped.
        t_min, t_max: the fit window (default: all points).
        y0: normalisation (``gamma_0``, ``M_0``); default the first finite value of ``y``
            (the value at the first recorded time). Only the prefactor depends on it.
        sigma: optional one-sigma errors of ``y`` (e.g. replica standard errors); then the
            fit is weighted with ``sigma_log = sigma / y`` and the uncertainties follow from
            them (absolute sigma).
        log_bins: if given, average ``log t`` and ``log y`` in this many equal bins of
            ``log t`` inside the window before fitting (so every decade weighs the same when
            the times are linearly spaced). Not combinable with ``sigma``.

    Returns:
        :class:`PowerLawFit`. Without ``sigma`` the uncertainties come from the scatter of
        the residuals (ordinary least squares), which assumes independent points: for one
        long correlated run it underestimates the error; use :func:`fit_power_law_replicas`
        for an error bar from independent replicas. Fewer than 3 points give NaN errors;
        fewer than 2 give an all-NaN fit.
    """
    tt = np.asarray(t, dtype=np.float64).ravel()
    yy = np.asarray(y, dtype=np.float64).ravel()
    if tt.shape != yy.shape:
        raise ValueError(f"t has shape {tt.shape} but y has shape {yy.shape}")
    if y0 is None:
        fin = yy[np.isfinite(yy)]
        y0 = float(fin[0]) if fin.size else math.nan
    y0 = float(y0)
    method = "ols" if sigma is None else "weighted"
    if not (math.isfinite(y0) and y0 > 0):
        return _nan_fit(y0, method)
    ok = np.isfinite(tt) & np.isfinite(yy) & (tt > 0) & (yy > 0)
    if t_min is not None:
        ok &= tt >= t_min
    if t_max is not None:
        ok &= tt <= t_max
    ss = None
    if sigma is not None:
        if log_bins is not None:
            raise ValueError("fit_power_law: give sigma or log_bins, not both")
        ss = np.broadcast_to(np.asarray(sigma, dtype=np.float64), yy.shape).ravel()
        ok &= np.isfinite(ss) & (ss > 0)
    if ok.sum() < 2:
        return _nan_fit(y0, method)
    lt = np.log(tt[ok])
    ly = np.log(yy[ok] / y0)
    t_lo, t_hi = float(tt[ok].min()), float(tt[ok].max())
    if log_bins is not None:
        edges = np.linspace(lt.min(), lt.max(), int(log_bins) + 1)
        idx = np.clip(np.searchsorted(edges, lt, side="right") - 1, 0, int(log_bins) - 1)
        cnt = np.bincount(idx, minlength=int(log_bins))
        keep = cnt > 0
        lt = (np.bincount(idx, weights=lt, minlength=int(log_bins)))[keep] / cnt[keep]
        ly = (np.bincount(idx, weights=ly, minlength=int(log_bins)))[keep] / cnt[keep]
    npts = int(lt.size)
    if npts < 2 or np.ptp(lt) == 0.0:
        return _nan_fit(y0, method)
    X = np.stack([np.ones_like(lt), lt], axis=1)
    if ss is None:
        w = np.ones_like(lt)
    else:
        w = (yy[ok] / ss[ok]) ** 2  # 1 / sigma_log^2
    XtW = X.T * w
    cov_unscaled = np.linalg.inv(XtW @ X)
    coef = cov_unscaled @ (XtW @ ly)
    resid = ly - X @ coef
    if ss is None:
        cov = cov_unscaled * (float(resid @ resid) / (npts - 2)) if npts > 2 else \
            np.full((2, 2), math.nan)
    else:
        cov = cov_unscaled
    intercept, slope = float(coef[0]), float(coef[1])
    pref = math.exp(intercept)
    res_std = float(np.std(resid, ddof=2)) if npts > 2 else math.nan
    return PowerLawFit(slope, math.sqrt(cov[1, 1]), pref, pref * math.sqrt(cov[0, 0]), y0,
                       t_lo, t_hi, npts, res_std, method)


def fit_power_law_replicas(t: ArrayLike, ys: ArrayLike | Sequence[ArrayLike],
                           t_min: float | None = None, t_max: float | None = None,
                           normalize: str = "each", log_bins: int | None = None
                           ) -> PowerLawFit:
    """Power-law fit with an error bar from independent replicas.

    Each replica's series (rows of ``ys``, aligned on ``t``; shorter ones NaN-padded) is fitted
    with :func:`fit_power_law`. The returned exponent and prefactor are the means over the
    replicas with a finite fit, and their errors the standard errors of those means
    (``std(ddof=1)/sqrt(R)``), which include the time correlations of each run.

    Args:
        normalize: ``"each"``: each replica by its own first value; ``"mean"``: all by the
            first value of the replica mean (reported as ``y0``).
    """
    Y = _stack(ys)
    if normalize not in ("each", "mean"):
        raise ValueError(f"normalize = {normalize!r} is invalid: allowed are 'each', 'mean'")
    y0_mean = math.nan
    if normalize == "mean":
        m = replica_average(Y).mean
        fin = m[np.isfinite(m)]
        y0_mean = float(fin[0]) if fin.size else math.nan
    fits = [fit_power_law(t, row, t_min, t_max,
                          y0=None if normalize == "each" else y0_mean, log_bins=log_bins)
            for row in Y]
    ex = np.array([f.exponent for f in fits])
    pf = np.array([f.prefactor for f in fits])
    good = np.isfinite(ex) & np.isfinite(pf)
    R = int(good.sum())
    if R == 0:
        return _nan_fit(y0_mean, "replicas")
    def err(v: np.ndarray) -> float:
        return float(np.std(v, ddof=1) / math.sqrt(R)) if R > 1 else math.nan

    used = [f for f, g in zip(fits, good, strict=True) if g]
    return PowerLawFit(float(ex[good].mean()), err(ex[good]), float(pf[good].mean()),
                       err(pf[good]), y0_mean if normalize == "mean" else math.nan,
                       min(f.t_min for f in used), max(f.t_max for f in used),
                       int(sum(f.n_points for f in used)),
                       float(np.mean([f.residual_std for f in used])), "replicas",
                       tuple(float(v) for v in ex[good]))


# ---------------------------------------------------------------------- replica averages
@dataclass(frozen=True)
class ReplicaAverage:
    """Pointwise statistics over replicas of aligned series.

    Attributes:
        mean: mean over the finite replica values at each point (NaN where none).
        std: sample standard deviation (ddof = 1; NaN where fewer than 2 values).
        stderr: ``std / sqrt(count)``.
        count: number of finite replica values at each point.
    """

    mean: np.ndarray
    std: np.ndarray
    stderr: np.ndarray
    count: np.ndarray


def _stack(series: ArrayLike | Sequence[ArrayLike]) -> np.ndarray:
    if isinstance(series, np.ndarray):
        a = np.asarray(series, dtype=np.float64)
        return a[None, :] if a.ndim == 1 else a.reshape(a.shape[0], -1)
    rows = [np.asarray(s, dtype=np.float64).ravel() for s in series]
    if not rows:
        raise ValueError("no replica series given")
    T = max(r.size for r in rows)
    out = np.full((len(rows), T), np.nan)
    for k, r in enumerate(rows):
        out[k, :r.size] = r
    return out


def replica_average(series: ArrayLike | Sequence[ArrayLike]) -> ReplicaAverage:
    """Mean and spread over replicas, pointwise, ignoring NaN.

    Args:
        series: ``(R, T)`` array (one row per replica, aligned on the same times), or a list
            of 1-D series; shorter series are padded with NaN at the end (aligned on their
            start). A 1-D array is one replica.

    Returns:
        :class:`ReplicaAverage` of arrays of length ``T``.
    """
    Y = _stack(series)
    fin = np.isfinite(Y)
    count = fin.sum(axis=0)
    z = np.where(fin, Y, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, z.sum(axis=0) / np.maximum(count, 1), np.nan)
        dev = np.where(fin, Y - mean, 0.0)
        var = np.where(count > 1, (dev * dev).sum(axis=0) / np.maximum(count - 1, 1), np.nan)
        std = np.sqrt(var)
        stderr = np.where(count > 0, std / np.sqrt(np.maximum(count, 1)), np.nan)
    return ReplicaAverage(mean, std, stderr, count.astype(np.int64))


# ---------------------------------------------------------------------- local slopes
@dataclass(frozen=True)
class LocalSlopes:
    """Effective exponent ``lambda_eff = d ln y / d ln t`` in sliding windows.

    Arrays of length ``W`` (one entry per window), except ``per_replica``.

    Attributes:
        t: geometric centre of each window, ``sqrt(t_lo t_hi)``.
        t_lo, t_hi: the window edges (``t / t_lo = t_hi / t = 10^(window_decades/2)``).
        slope: least-squares slope of ``log(mean_r y_r)`` vs ``log t`` in the window (the
            replica-averaged curve, arithmetic mean over the replicas covering the window).
        slope_err: standard error of the mean of the per-replica slopes in the same window,
            ``std(ddof=1) / sqrt(replicas)``; NaN where fewer than 2 replicas cover it.
        per_replica: ``(R, W)`` slope of each replica's own curve (NaN where it does not
            cover the window).
        replicas: number of replicas covering each window (with a finite slope).
        n_points: number of time points inside each window (of the mean curve).
    """

    t: np.ndarray
    t_lo: np.ndarray
    t_hi: np.ndarray
    slope: np.ndarray
    slope_err: np.ndarray
    per_replica: np.ndarray
    replicas: np.ndarray
    n_points: np.ndarray


def local_slopes(t: ArrayLike, ys: ArrayLike | Sequence[ArrayLike],
                 window_decades: float = 0.5, points_per_decade: int = 8,
                 t_min: float | None = None, t_max: float | None = None,
                 log_bins: int | None = 10, min_points: int = 4) -> LocalSlopes:
    """Effective exponent ``lambda_eff(t) = d ln y / d ln t`` of replica-averaged curves.

    The standard diagnostic of coarsening exponents (e.g. ``gamma ~ t^(-1/3)`` against
    ``t^(-1/4)``, ``M ~ t^(2/3)`` against ``t^(1/2)``; MODEL.md, "What the paper reports",
    Fig. 4): a constant ``lambda_eff`` over a late range of ``t`` is a power law, a drift
    shows a crossover or a finite-size cut-off.

    Windows: ``[t_c 10^(-w/2), t_c 10^(w/2)]`` with ``w = window_decades``, their centres
    ``t_c`` on the fixed grid ``log10 t_c = k / points_per_decade`` (so curves of different
    runs share their ``t`` values), every window lying inside ``[t_min, t_max]`` (default:
    the positive times with data). Neighbouring windows overlap, so neighbouring values are
    correlated; windows ``window_decades`` apart are independent.

    In each window:

    - a replica *covers* it when its finite data start at or before the window's first time
      point and end at or after its last one (replicas of different lengths, NaN-padded,
      drop out of the late windows instead of biasing the mean);
    - ``slope``: least-squares fit (:func:`fit_power_law`, ``log_bins`` equal bins of
      ``log t`` so that the window's decade is weighted evenly with linearly spaced times)
      of ``log`` of the arithmetic mean over the covering replicas;
    - ``slope_err``: the per-replica slopes are fitted the same way, and the error is the
      standard error of their mean, ``std(ddof=1)/sqrt(R)``. This includes the time
      correlations within each run and is, to first order in the replica spread, the error
      of the slope of the mean curve. It is NaN with a single replica (no honest error bar
      from one correlated run).

    Args:
        t: ``(T,)`` times (e.g. ``obs["gamma"]["time"]``).
        ys: ``(R, T)`` series, one row per replica (or a 1-D series, or a list of series
            NaN-padded at the end); non-positive and NaN values are missing data.
        window_decades: window width in decades of ``t``.
        points_per_decade: window centres per decade.
        t_min, t_max: range the windows must lie in.
        log_bins: bins per window for the fit (``None``: fit the raw points).
        min_points: fewer time points than this in a window give NaN there.

    Returns:
        :class:`LocalSlopes`; empty arrays when the data span less than one window.
    """
    tt = np.asarray(t, dtype=np.float64).ravel()
    Y = _stack(ys)
    if Y.shape[1] != tt.size:
        raise ValueError(f"t has {tt.size} points but the series have {Y.shape[1]}")
    if window_decades <= 0 or points_per_decade < 1:
        raise ValueError("local_slopes: window_decades must be > 0 and points_per_decade >= 1")
    good = np.isfinite(Y) & (Y > 0) & np.isfinite(tt)[None, :] & (tt > 0)[None, :]
    R = Y.shape[0]
    empty = np.zeros(0)

    def result(centres: np.ndarray, lo: np.ndarray, hi: np.ndarray, sl: np.ndarray,
               err: np.ndarray, per: np.ndarray, reps: np.ndarray, npts: np.ndarray
               ) -> LocalSlopes:
        return LocalSlopes(centres, lo, hi, sl, err, per, reps.astype(np.int64),
                           npts.astype(np.int64))

    none = result(empty, empty, empty, empty, empty, np.zeros((R, 0)), empty, empty)
    if not good.any():
        return none
    has = good.any(axis=0)
    lo_t = float(tt[has].min()) if t_min is None else max(float(t_min), float(tt[has].min()))
    hi_t = float(tt[has].max()) if t_max is None else min(float(t_max), float(tt[has].max()))
    if not (lo_t > 0 and hi_t > lo_t):
        return none
    half = 0.5 * window_decades
    eps = 1e-9
    k0 = math.ceil((math.log10(lo_t) + half) * points_per_decade - eps)
    k1 = math.floor((math.log10(hi_t) - half) * points_per_decade + eps)
    if k1 < k0:
        return none
    lc = np.arange(k0, k1 + 1) / points_per_decade
    centres = 10.0 ** lc
    w_lo, w_hi = 10.0 ** (lc - half), 10.0 ** (lc + half)
    # first/last time with finite data, per replica
    idx = np.arange(tt.size)
    first = np.array([tt[idx[g][0]] if g.any() else np.inf for g in good])
    last = np.array([tt[idx[g][-1]] if g.any() else -np.inf for g in good])
    W = centres.size
    slope = np.full(W, np.nan)
    per = np.full((R, W), np.nan)
    npts = np.zeros(W)
    reps = np.zeros(W)
    tol = 1e-9
    for w in range(W):
        a, b = w_lo[w] * (1 - tol), w_hi[w] * (1 + tol)
        inside = (tt >= a) & (tt <= b) & has
        npts[w] = int(inside.sum())
        if npts[w] < min_points:
            continue
        t_first, t_last = float(tt[inside].min()), float(tt[inside].max())
        cover = (first <= t_first) & (last >= t_last)
        if not cover.any():
            continue
        mean = replica_average(np.where(good[cover], Y[cover], np.nan)).mean
        npts[w] = int((inside & np.isfinite(mean)).sum())
        if npts[w] < min_points:
            continue
        slope[w] = fit_power_law(tt, mean, a, b, y0=1.0, log_bins=log_bins).exponent
        for r in np.flatnonzero(cover):
            per[r, w] = fit_power_law(tt, np.where(good[r], Y[r], np.nan), a, b, y0=1.0,
                                      log_bins=log_bins).exponent
        reps[w] = int(np.isfinite(per[:, w]).sum())
    fin = np.isfinite(per)
    cnt = fin.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(fin, per, 0.0)
        m = z.sum(axis=0) / np.maximum(cnt, 1)
        var = (np.where(fin, per - m, 0.0) ** 2).sum(axis=0) / np.maximum(cnt - 1, 1)
        err = np.where(cnt > 1, np.sqrt(var) / np.sqrt(np.maximum(cnt, 1)), np.nan)
    return result(centres, w_lo, w_hi, slope, err, per, reps, npts)
