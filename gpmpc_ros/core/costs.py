"""Costs of the DMPC problem on the ADM state s = [mu; vec(L)] (paper eqs. 28-32, 43-44, 47-50).

`vec(L)` is column-major: L[i, j] = s[N_STATE + N_STATE * j + i] (eq. 42). All functions are numba
kernels working on one state; derivatives are exact (checked against finite differences in tests).

The expected stage cost (29)/(43) is quadratic in s: ||mu - o*||_Q + tr(L^T Q L) + ||u||_R.
The expected terminal cost (30)/(44) with the Lorentzian rho-function is
    eta d^2 + lambda log(d^2 + alpha) + tr(L^T B L),  d^2 = ||mu - o*||_Q,
with B of eq. (32) depending on mu; lambda = 0, eta = 1 gives the quadratic terminal cost of Q-GPMPC.
The visibility barriers (48) act on the image coordinates, tightened by `quantile` standard deviations
(DESIGN.md erratum 6: mu +/- q sqrt(Sigma_ii), not 2 Sigma_ii).
"""
from __future__ import annotations

import numpy as np

from .kernels import njit
from .nominal import N_INPUT, N_STATE

N_ADM = N_STATE + N_STATE * N_STATE   # 30 = dim of s (eq. 42)
N_BOX = 2                             # only x_i and y_i are constrained (DESIGN.md erratum 9)
_SIGMA_FLOOR = 1e-12                  # below this the std is treated as 0 (non-smooth point of ||row||)


@njit(cache=True)
def lower_factor(s: np.ndarray) -> np.ndarray:
    """L (5, 5) of an ADM state s = [mu; vec(L)] (column-major vec, eq. 42)."""
    L = np.empty((N_STATE, N_STATE))
    for j in range(N_STATE):
        for i in range(N_STATE):
            L[i, j] = s[N_STATE + N_STATE * j + i]
    return L


@njit(cache=True)
def stage_cost(s: np.ndarray, u: np.ndarray, o_star: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    """Expected stage cost l(s, u) of eq. (43): ||mu - o*||_Q + tr(Sigma Q) + ||u||_R."""
    e = s[:N_STATE] - o_star
    L = lower_factor(s)
    return e @ Q @ e + np.sum(L * (Q @ L)) + u @ R @ u


@njit(cache=True)
def stage_cost_derivatives(s: np.ndarray, u: np.ndarray, o_star: np.ndarray, Q: np.ndarray,
                           R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gradient and Hessian of `stage_cost`: (l_s (30,), l_u (2,), l_ss (30,30), l_uu (2,2)); l_us = 0."""
    l_s = np.zeros(N_ADM)
    l_ss = np.zeros((N_ADM, N_ADM))
    e = s[:N_STATE] - o_star
    l_s[:N_STATE] = 2.0 * (Q @ e)
    L = lower_factor(s)
    QL = Q @ L
    for blk in range(N_STATE + 1):      # Q1 = diag(Q, ..., Q): six blocks (eq. 43)
        o = blk * N_STATE
        l_ss[o:o + N_STATE, o:o + N_STATE] = 2.0 * Q
    for j in range(N_STATE):
        l_s[N_STATE + N_STATE * j:N_STATE + N_STATE * (j + 1)] = 2.0 * QL[:, j]
    return l_s, 2.0 * (R @ u), l_ss, 2.0 * R


@njit(cache=True)
def terminal_weight(mu: np.ndarray, o_star: np.ndarray, Q: np.ndarray, eta: float, lam: float,
                    alpha: float) -> np.ndarray:
    """B of eq. (32): half the Hessian of eta d^2 + lambda log(d^2 + alpha) at mu."""
    e = mu - o_star
    g = Q @ e
    c = e @ g + alpha
    return (eta + lam / c) * Q - 2.0 * lam / (c * c) * np.outer(g, g)


@njit(cache=True)
def terminal_cost(s: np.ndarray, o_star: np.ndarray, Q: np.ndarray, eta: float, lam: float,
                  alpha: float) -> float:
    """Expected terminal cost of eqs. (30)/(44): eta d^2 + lambda log(d^2 + alpha) + tr(Sigma B)."""
    mu = s[:N_STATE]
    e = mu - o_star
    d2 = e @ Q @ e
    L = lower_factor(s)
    B = terminal_weight(mu, o_star, Q, eta, lam, alpha)
    return eta * d2 + lam * np.log(d2 + alpha) + np.sum(L * (B @ L))


EXACT = 0          # the Hessian of `terminal_cost`
GAUSS_NEWTON = 1   # its positive semi-definite part, for the solver


@njit(cache=True)
def terminal_cost_derivatives(s: np.ndarray, o_star: np.ndarray, Q: np.ndarray, eta: float, lam: float,
                              alpha: float, curvature: int = EXACT) -> tuple[np.ndarray, np.ndarray]:
    """Gradient (30,) and Hessian (30,30) of `terminal_cost`.

    The gradient is exact. With `curvature` EXACT so is the Hessian, including B's dependence on
    mu; with GAUSS_NEWTON it keeps only the curvature of the rho-function's argument,
    2 (eta + lambda / c) blockdiag(Q, ..., Q): near the target the exact Hessian's negative part
    grows like 1/alpha^2, which no modest Levenberg-Marquardt shift makes definite (erratum 7), while
    this is the robust-cost Gauss-Newton model of bundle adjustment (Triggs et al. 2000).
    """
    mu = s[:N_STATE]
    e = mu - o_star
    g = Q @ e
    c = e @ g + alpha
    L = lower_factor(s)
    S = L @ L.T
    a = g @ S @ g
    b = np.sum(S * Q)
    h = Q @ (S @ g)
    B = (eta + lam / c) * Q - 2.0 * lam / (c * c) * np.outer(g, g)
    beta = eta + lam / c - lam * b / c ** 2 + 4.0 * lam * a / c ** 3
    dbeta = (-lam / c ** 2 + 2.0 * lam * b / c ** 3 - 12.0 * lam * a / c ** 4) * 2.0 * g \
        + 8.0 * lam / c ** 3 * h

    grad = np.zeros(N_ADM)
    hess = np.zeros((N_ADM, N_ADM))
    grad[:N_STATE] = 2.0 * beta * g - 4.0 * lam / c ** 2 * h
    if curvature == GAUSS_NEWTON:
        BL = B @ L
        for blk in range(N_STATE + 1):
            o = blk * N_STATE
            hess[o:o + N_STATE, o:o + N_STATE] = 2.0 * (eta + lam / c) * Q
        for j in range(N_STATE):
            o = N_STATE + N_STATE * j
            grad[o:o + N_STATE] = 2.0 * BL[:, j]
        return grad, hess
    hess[:N_STATE, :N_STATE] = (2.0 * beta * Q + 2.0 * np.outer(g, dbeta)
                                - 4.0 * lam / c ** 2 * (Q @ S @ Q) + 16.0 * lam / c ** 3 * np.outer(h, g))
    BL = B @ L
    for j in range(N_STATE):
        o = N_STATE + N_STATE * j
        grad[o:o + N_STATE] = 2.0 * BL[:, j]
        hess[o:o + N_STATE, o:o + N_STATE] = 2.0 * B
    for m in range(N_STATE):             # d(2 B L)/d mu_m
        qm = Q[:, m]
        dB = (-2.0 * lam * g[m] / c ** 2) * Q - 2.0 * lam / c ** 2 * (np.outer(qm, g) + np.outer(g, qm)) \
            + 8.0 * lam * g[m] / c ** 3 * np.outer(g, g)
        dBL = 2.0 * (dB @ L)
        for j in range(N_STATE):
            o = N_STATE + N_STATE * j
            hess[o:o + N_STATE, m] = dBL[:, j]
            hess[m, o:o + N_STATE] = dBL[:, j]
    return grad, hess


@njit(cache=True)
def _row_std(s: np.ndarray, i: int) -> float:
    acc = 0.0
    for j in range(N_STATE):
        v = s[N_STATE + N_STATE * j + i]
        acc += v * v
    return np.sqrt(acc)


@njit(cache=True)
def _ramp_model(g: float, width: float):
    """Slope and curvature the solver takes for the ramp max(0, g) of (48): its own for width 0, else
    those of the softplus width log(1 + e^(g / width)), which has curvature on both sides of the kink."""
    if width == 0.0:
        return (1.0 if g > 0.0 else 0.0), 0.0
    z = g / width
    if z > 30.0:
        return 1.0, 0.0
    if z < -30.0:
        e = np.exp(z)
        return e, e / width
    slope = 1.0 / (1.0 + np.exp(-z))
    return slope, slope * (1.0 - slope) / width


@njit(cache=True)
def barrier_arguments(s: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, quantile: float) -> np.ndarray:
    """(4,) the ramps' arguments g of (48): [mu_i + q sigma_i - hi_i for x_i, y_i; lo_i - mu_i + q sigma_i
    for x_i, y_i]; a side's barrier is active where its g > 0."""
    g = np.empty(2 * N_BOX)
    for i in range(N_BOX):
        sd = quantile * _row_std(s, i)
        g[i] = s[i] + sd - box_hi[i]
        g[N_BOX + i] = box_lo[i] - s[i] + sd
    return g


@njit(cache=True)
def visibility_barrier(s: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, b_hi: float, b_lo: float,
                       quantile: float) -> float:
    """l_bs of eq. (48) with r of eq. (50), on x_i and y_i tightened by `quantile` std (erratum 6)."""
    g = barrier_arguments(s, box_lo, box_hi, quantile)
    total = 0.0
    for i in range(N_BOX):
        total += b_hi * max(0.0, g[i]) + b_lo * max(0.0, g[N_BOX + i])
    return total


@njit(cache=True)
def visibility_barrier_derivatives(s: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, b_hi: float,
                                   b_lo: float, quantile: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Gradient (30,) and Hessian (30,30) of `visibility_barrier` where it is smooth (width 0), or of
    its ramps smoothed to softplus functions of `width` (`ControllerConfig.barrier_model_width`)."""
    grad = np.zeros(N_ADM)
    hess = np.zeros((N_ADM, N_ADM))
    dg = np.zeros(N_ADM)              # gradient of a side's argument g
    for i in range(N_BOX):
        sigma = _row_std(s, i)
        sd = quantile * sigma
        has_sd = sigma >= _SIGMA_FLOOR
        w_sd = 0.0                     # weight of the std term over the sides
        for sign, g, b in ((1.0, s[i] + sd - box_hi[i], b_hi), (-1.0, box_lo[i] - s[i] + sd, b_lo)):
            slope, curvature = _ramp_model(g, width)
            grad[i] += sign * b * slope
            w_sd += b * slope
            if curvature > 0.0:        # smoothed: b r''(g) dg dg^T
                dg[:] = 0.0
                dg[i] = sign
                if has_sd:
                    for j in range(N_STATE):
                        p = N_STATE + N_STATE * j + i
                        dg[p] = quantile * s[p] / sigma
                c = b * curvature
                for a in range(N_ADM):
                    if dg[a] != 0.0:
                        for e in range(N_ADM):
                            hess[a, e] += c * dg[a] * dg[e]
        if w_sd == 0.0 or not has_sd:
            continue
        w = w_sd * quantile
        for j in range(N_STATE):       # d sigma / d L_ij = L_ij / sigma
            p = N_STATE + N_STATE * j + i
            grad[p] += w * s[p] / sigma
            for l in range(N_STATE):
                q = N_STATE + N_STATE * l + i
                hess[p, q] += w * ((1.0 if j == l else 0.0) - s[p] * s[q] / sigma ** 2) / sigma
    return grad, hess


def check_cost_inputs(*, Q: np.ndarray, R: np.ndarray, o_star: np.ndarray, box_lo: np.ndarray,
                      box_hi: np.ndarray) -> None:
    """Raise ValueError naming the first cost parameter that is malformed."""
    for name, M, n in (('Q', Q, N_STATE), ('R', R, N_INPUT)):
        if M.shape != (n, n) or not np.all(np.isfinite(M)):
            raise ValueError(f'{name}: expected a finite {n}x{n} matrix, got shape {M.shape}')
        if not np.allclose(M, M.T) or np.linalg.eigvalsh(M).min() < -1e-12:
            raise ValueError(f'{name}: must be symmetric positive semi-definite')
    if o_star.shape != (N_STATE,) or not np.all(np.isfinite(o_star)):
        raise ValueError(f'o_star: expected {N_STATE} finite values, got {o_star}')
    if np.any(box_lo >= box_hi):
        raise ValueError(f'box: need box_min < box_max for x and y, got min {box_lo} max {box_hi}')
