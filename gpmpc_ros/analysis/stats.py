"""Summaries of timings (`percentiles`); residual statistics: noise floor, whiteness (Ljung-Box),
cross-correlation, windowed chi-square."""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from scipy import stats

MAD_TO_STD = 1.4826  # std / median absolute deviation of a Gaussian


def percentiles(values: Iterable[float], *, quantiles: Sequence[float] = (50, 95, 99),
                empty: float | None = None) -> dict[str, Any]:
    """n, the percentiles `quantiles` (keys 'p50', 'p95', ...) and max of `values`; `empty` for each of
    them when there are no values."""
    a = np.fromiter(values, dtype=float) if not isinstance(values, np.ndarray) else values.astype(float).ravel()
    keys = [f'p{q:g}' for q in quantiles] + ['max']
    if a.size == 0:
        return {'n': 0, **dict.fromkeys(keys, empty)}
    return {'n': int(a.size), **dict(zip(keys, map(float, [*np.percentile(a, quantiles), a.max()])))}

def noise_floor(measured: np.ndarray) -> float:
    """Measurement-noise std of a piecewise-smooth signal, from the MAD of its second differences.

    White noise of std σ gives second differences of std σ √6; the signal's own curvature and its
    occasional steps barely move the median.
    """
    d2 = np.diff(np.asarray(measured, dtype=float), n=2)
    if d2.size == 0:
        raise ValueError('noise_floor needs at least 3 samples')
    return max(MAD_TO_STD * float(np.median(np.abs(d2 - np.median(d2)))) / np.sqrt(6.0), 1e-12)


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocorrelation ρ_1 … ρ_max_lag of x (mean removed)."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    denom = float(x @ x)
    if denom == 0.0:
        return np.zeros(max_lag)
    return np.array([float(x[:-k] @ x[k:]) / denom for k in range(1, max_lag + 1)])


def ljung_box(residual: np.ndarray, *, lags: int, fitted_params: int) -> dict[str, float]:
    """Ljung-Box Q over `lags` lags, chi-square with lags − fitted_params degrees of freedom."""
    n = len(residual)
    lags = int(min(lags, max(n // 5, 1)))
    rho = autocorrelation(residual, lags)
    q = n * (n + 2) * float(np.sum(rho ** 2 / (n - np.arange(1, lags + 1))))
    dof = max(lags - fitted_params, 1)
    return {'Q': q, 'dof': dof, 'p_value': float(stats.chi2.sf(q, dof))}


#: Largest autoregressive order `prewhitened` fits (by AIC): 10 samples of 50 Hz odometry are 0.2 s.
PREWHITEN_MAX_ORDER = 10


def prewhitened(x: np.ndarray, *, max_order: int = PREWHITEN_MAX_ORDER) -> tuple[np.ndarray, int]:
    """Innovations of x (mean removed) under its least-squares autoregression, of the order up to
    `max_order` with the lowest AIC, and that order; x[order:] minus its one-step prediction."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    n = len(x)
    best_aic, best = n * math.log(max(float(x @ x) / max(n, 1), 1e-300)), (x, 0)
    for p in range(1, min(max_order, n // 10) + 1):
        lagged = np.column_stack([x[p - j:n - j] for j in range(1, p + 1)])
        coef, *_ = np.linalg.lstsq(lagged, x[p:], rcond=None)
        e = x[p:] - lagged @ coef
        aic = (n - p) * math.log(max(float(e @ e) / (n - p), 1e-300)) + 2.0 * p
        if aic < best_aic:
            best_aic, best = aic, (e, p)
    return best


def cross_correlation(residual: np.ndarray, signal: np.ndarray, *, max_lag: int) -> dict[str, float]:
    """Largest |cross-correlation| of residual with signal over ±max_lag samples (`peak` its signed value,
    at `lag_samples`: positive when the residual follows the signal) and a portmanteau test of independence.

    The test (Haugh 1976) correlates the two series' innovations (`prewhitened`), for which n Σ_k ρ_k² is
    chi-square with 2 max_lag + 1 degrees of freedom under independence. On the raw series it is not: the
    lagged correlations of a held command are nearly equal, and effect-free white residuals gave p < 0.01
    in 19 % of draws, p < 1e-6 in 11 %.
    """
    r = np.asarray(residual, dtype=float) - np.mean(residual)
    s = np.asarray(signal, dtype=float) - np.mean(signal)
    n = len(r)
    if n < 3 or float(r @ r) == 0.0 or float(s @ s) == 0.0:
        return {'max_abs': 0.0, 'peak': 0.0, 'lag_samples': 0, 'p_value': 1.0}
    lags = np.arange(-max_lag, max_lag + 1)
    rho = _lagged_correlations(r, s, lags)
    (e_r, p_r), (e_s, p_s) = prewhitened(r), prewhitened(s)
    start = max(p_r, p_s)  # align the innovations on the samples both have
    e_r, e_s = e_r[start - p_r:], e_s[start - p_s:]
    q = len(e_r) * float(np.sum(_lagged_correlations(e_r - e_r.mean(), e_s - e_s.mean(), lags) ** 2))
    best = int(np.argmax(np.abs(rho)))
    return {'max_abs': float(abs(rho[best])), 'peak': float(rho[best]), 'lag_samples': int(lags[best]),
            'p_value': float(stats.chi2.sf(q, len(lags)))}


def _lagged_correlations(r: np.ndarray, s: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """Correlation of r[t + k] with s[t] for each lag k (zero-mean inputs, 0 when either is constant)."""
    n = len(r)
    denom = math.sqrt(float(r @ r) * float(s @ s))
    if denom == 0.0:
        return np.zeros(len(lags))
    return np.array([float(r[max(k, 0):n + min(k, 0)] @ s[max(-k, 0):n - max(k, 0)]) / denom for k in lags])


def chi_square_test(z: np.ndarray) -> tuple[float, float]:
    """(Σ z², p-value) for standardised residuals z that should be unit white noise."""
    stat = float(np.sum(np.square(z)))
    return stat, float(stats.chi2.sf(stat, max(len(z), 1)))


def white_weight(residual: np.ndarray) -> float:
    """Share of the samples that are effectively independent, (1 − ρ₁)/(1 + ρ₁) with ρ₁ ≥ 0.

    Scales a Gaussian log-likelihood so that autocorrelated residuals (slow unmodelled dynamics,
    filtered sensors) do not count every sample as new evidence.
    """
    if len(residual) < 3:
        return 1.0
    rho = float(np.clip(autocorrelation(residual, 1)[0], 0.0, 0.95))
    return (1.0 - rho) / (1.0 + rho)
