"""Summaries of timings (`percentiles`); residual statistics: noise floor, whiteness (Ljung-Box),
cross-correlation, windowed chi-square."""
from __future__ import annotations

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


def cross_correlation(residual: np.ndarray, signal: np.ndarray, *, max_lag: int) -> dict[str, float]:
    """Largest |cross-correlation| of residual with signal over ±max_lag samples and a portmanteau test.

    Under independence n Σ_k ρ_k² is about chi-square with 2 max_lag + 1 degrees of freedom.
    """
    r = np.asarray(residual, dtype=float) - np.mean(residual)
    s = np.asarray(signal, dtype=float) - np.mean(signal)
    n = len(r)
    denom = np.sqrt(float(r @ r) * float(s @ s))
    if denom == 0.0 or n < 3:
        return {'max_abs': 0.0, 'lag_samples': 0, 'p_value': 1.0}
    lags = np.arange(-max_lag, max_lag + 1)
    rho = np.array([float(r[max(k, 0):n + min(k, 0)] @ s[max(-k, 0):n - max(k, 0)]) / denom for k in lags])
    q = n * float(np.sum(rho ** 2))
    best = int(np.argmax(np.abs(rho)))
    return {'max_abs': float(abs(rho[best])), 'lag_samples': int(lags[best]),
            'p_value': float(stats.chi2.sf(q, len(lags)))}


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
