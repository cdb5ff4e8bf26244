"""Nominal model m(o, u) of the paper's eq. (11) and its analytic derivatives.

State o = [x, y, theta, v_prev, w_prev] (DESIGN.md §2), input u = [v_d, w_d]. The nominal model
trusts the actuators: the actual velocity over the next interval equals the desired one.

`lag_map` optionally corrects it with a known first-order lag per channel (what the mismatch
analyser fits): the velocity applied is v = v_prev + a (v_d - v_prev), eq. (64)'s form, a = 1 being
eq. (11). That is a linear map of z = [o; u], so m_a(z) = m(D z) with Jacobian (dm) D and
Hessian D^T (d2m) D.
"""
from __future__ import annotations

import numpy as np

from .kernels import njit

N_STATE = 5   # o = [x, y, theta, v_prev, w_prev]
N_INPUT = 2   # u = [v_d, w_d]
N_FEATURE = N_STATE + N_INPUT   # GP input z = [o; u]


@njit(cache=True)
def nominal_step(o: np.ndarray, u: np.ndarray, T: float, y_c: float) -> np.ndarray:
    """m(o, u) of eq. (11): Euler step of eq. (6) with the desired velocities, which become v_prev."""
    x, y = o[0], o[1]
    v, w = u[0], u[1]
    out = np.empty(N_STATE)
    out[0] = x + T * (x * y / y_c * v - (1.0 + x * x) * w)
    out[1] = y + T * (y * y / y_c * v - x * y * w)
    out[2] = o[2] + T * w
    out[3] = v
    out[4] = w
    return out


@njit(cache=True)
def nominal_jacobian(o: np.ndarray, u: np.ndarray, T: float, y_c: float) -> np.ndarray:
    """dm/dz (5x7) at z = [o; u]."""
    x, y = o[0], o[1]
    v, w = u[0], u[1]
    J = np.zeros((N_STATE, N_FEATURE))
    J[0, 0] = 1.0 + T * (y / y_c * v - 2.0 * x * w)
    J[0, 1] = T * x / y_c * v
    J[0, 5] = T * x * y / y_c
    J[0, 6] = -T * (1.0 + x * x)
    J[1, 0] = -T * y * w
    J[1, 1] = 1.0 + T * (2.0 * y / y_c * v - x * w)
    J[1, 5] = T * y * y / y_c
    J[1, 6] = -T * x * y
    J[2, 2] = 1.0
    J[2, 6] = T
    J[3, 5] = 1.0
    J[4, 6] = 1.0
    return J


@njit(cache=True)
def nominal_hessian(o: np.ndarray, u: np.ndarray, T: float, y_c: float) -> np.ndarray:
    """d2m/dz2 (5x7x7) at z = [o; u]; only the image rows are curved."""
    x, y = o[0], o[1]
    v, w = u[0], u[1]
    H = np.zeros((N_STATE, N_FEATURE, N_FEATURE))
    # row x: T (x y v / y_c - (1 + x^2) w)
    H[0, 0, 0] = -2.0 * T * w
    H[0, 0, 1] = H[0, 1, 0] = T * v / y_c
    H[0, 0, 5] = H[0, 5, 0] = T * y / y_c
    H[0, 0, 6] = H[0, 6, 0] = -2.0 * T * x
    H[0, 1, 5] = H[0, 5, 1] = T * x / y_c
    # row y: T (y^2 v / y_c - x y w)
    H[1, 1, 1] = 2.0 * T * v / y_c
    H[1, 0, 1] = H[1, 1, 0] = -T * w
    H[1, 1, 5] = H[1, 5, 1] = 2.0 * T * y / y_c
    H[1, 0, 6] = H[1, 6, 0] = -T * y
    H[1, 1, 6] = H[1, 6, 1] = -T * x
    return H


def lag_map(gain: np.ndarray) -> np.ndarray:
    """D (7x7) with D z = [o; v_prev + a (v_d - v_prev), w_prev + a (w_d - w_prev)], a = `gain` (2,)."""
    gain = np.asarray(gain, dtype=float)
    if gain.shape != (N_INPUT,) or not np.all((gain > 0.0) & (gain <= 1.0)):
        raise ValueError(f'nominal_lag_gain: need two gains in (0, 1], got {gain}')
    D = np.eye(N_FEATURE)
    for j in range(N_INPUT):
        D[N_STATE + j, N_STATE + j] = gain[j]
        D[N_STATE + j, 3 + j] = 1.0 - gain[j]
    return D
