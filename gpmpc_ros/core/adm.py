"""Augmented deterministic model (ADM) of the paper, eqs. (33)-(42).

The ADM state is s = [mu; vec(L)] in R^30: the predicted mean of o and the column-major Cholesky
factor of its covariance. One step s' = F(s, u) is

    mu'    = m(mu, u) + mu_h(z),                        z = [mu; u]          (34)
    Sigma' = J Sigma J^T + Sigma_h(z) + Sigma_eps,      Sigma = L L^T         (39)
    L'     = chol(Sigma')                                                     (42)

where J is the propagation Jacobian w.r.t. o: the paper's eq. (39) uses dm/do only; the complete
first-order form (DESIGN.md erratum 5, Hewing et al. 2020) uses d(m + mu_h)/do. Without a GP
(T-MPC) the model is the nominal one and the covariance stays zero.

`propagate` returns F and, on request, the exact F_s (30x30) and F_u (30x2); the Cholesky factor's
derivative is dL = L Phi(L^-1 dSigma L^-T), Phi taking the lower triangle with a halved diagonal.
"""
from __future__ import annotations

import numpy as np

from .costs import N_ADM, lower_factor
from .gp import alone, moment_buffers, moment_slot, posterior_into, scratch_buffers
from .kernels import njit
from .nominal import N_FEATURE, N_INPUT, N_STATE, nominal_hessian, nominal_jacobian, nominal_step

PAPER = 0      # eq. (39): J = dm/do
COMPLETE = 1   # erratum 5: J = d(m + mu_h)/do
# The states F moves: the mean and the lower triangle of L (column-major, eq. 42). The other 10 entries
# of vec(L) are structural zeros of every ADM state (20 of 30 states are free).
FREE_STATES = np.array(list(range(N_STATE)) + [N_STATE + N_STATE * j + i for j in range(N_STATE)
                                                for i in range(j, N_STATE)])
# Added to every propagated variance: near its data a GP with learned, vanishing noise has a
# latent variance that rounds to 0, and Sigma' = diag(0) has no Cholesky factor (42).
VARIANCE_FLOOR = 1e-12


@njit(cache=True)
def _matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B for the ADM's 5x5 and 5x7 matrices: loops, since a BLAS call costs more than the product."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            a = A[i, p]
            if a != 0.0:
                for j in range(m):
                    C[i, j] += a * B[p, j]
    return C


@njit(cache=True)
def _lower_inverse(L: np.ndarray) -> np.ndarray:
    """L^-1 of a lower-triangular L by forward substitution (NaN if a pivot is 0)."""
    n = L.shape[0]
    X = np.zeros((n, n))
    for j in range(n):
        X[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            acc = 0.0
            for k in range(j, i):
                acc += L[i, k] * X[k, j]
            X[i, j] = -acc / L[i, i]
    return X


@njit(cache=True)
def _factor_derivative(L: np.ndarray, X: np.ndarray, out: np.ndarray) -> None:
    """vec(L Phi(X)) into out[5:]: Phi takes the lower triangle of the symmetric X, halving its diagonal."""
    n = N_STATE
    for j in range(n):
        for i in range(j, n):
            acc = 0.5 * L[i, j] * X[j, j]
            for k in range(j + 1, i + 1):
                acc += L[i, k] * X[k, j]
            out[N_STATE + N_STATE * j + i] = acc
        for i in range(j):
            out[N_STATE + N_STATE * j + i] = 0.0


@njit(cache=True)
def _write_vec(dst: np.ndarray, M: np.ndarray) -> None:
    for j in range(N_STATE):
        for i in range(N_STATE):
            dst[N_STATE + N_STATE * j + i] = M[i, j]


@njit(cache=True)
def _nominal_parts(mu: np.ndarray, u: np.ndarray, T: float, y_c: float, lag: np.ndarray):
    """z = [mu; u], the lag-corrected velocities' mu_l, u_l, and dm/dz through the lag (7 columns)."""
    z = np.empty(N_FEATURE)
    z[:N_STATE] = mu
    z[N_STATE:] = u
    zl = _matmul(lag, z.reshape(N_FEATURE, 1))[:, 0]   # the velocities the corrected nominal model applies
    mu_l = zl[:N_STATE].copy()
    u_l = zl[N_STATE:].copy()
    return z, mu_l, u_l, _matmul(nominal_jacobian(mu_l, u_l, T, y_c), lag)


@njit(cache=True)
def gp_order(form: int, keep: bool) -> int:
    """The derivative order of the GP posterior that `next_state` asks for: the mean's gradient for
    the complete form's J, and with `keep` what `next_state_jacobians` needs."""
    if keep:
        return 2 if form == COMPLETE else 1
    return 1 if form == COMPLETE else 0


@njit(cache=True)
def next_state(s: np.ndarray, u: np.ndarray, T: float, y_c: float, lag: np.ndarray, noise_var: np.ndarray,
               gp_arrays: tuple, use_gp: bool, form: int, scratch: tuple, moments: tuple, keep: bool,
               crew: tuple, stage: int) -> np.ndarray:
    """One ADM step F(s, u) (33)-(42); NaN where the new covariance has no Cholesky factor.

    Args:
        s: ADM state (30,). u: input (2,). T: sample time [s]. y_c: feature height [m].
        lag: `nominal.lag_map` D (7,7) of the nominal model's actuator correction (identity: eq. 11).
        noise_var: Sigma_eps diagonal (5,). gp_arrays: `ResidualGP.kernel_arrays()`.
        use_gp: False gives the nominal model with zero covariance (T-MPC).
        form: PAPER or COMPLETE covariance propagation.
        scratch, moments: `gp.posterior_into`'s, for the GP's posterior at z = [mu; u]: moments
            receives the mean and variance, and if `keep` the gradients `next_state_jacobians` needs.
        crew, stage: passed to `gp.posterior_into`: threads that share the GP's outputs, or `gp.alone()`.
    """
    z, mu_l, u_l, Jm = _nominal_parts(s[:N_STATE].copy(), u, T, y_c, lag)
    s_next = np.zeros(N_ADM)
    s_next[:N_STATE] = nominal_step(mu_l, u_l, T, y_c)
    if not use_gp:
        return s_next
    posterior_into(z, *gp_arrays, scratch, moments, gp_order(form, keep), crew, stage)
    mean, dmean, _, var, _ = moments
    s_next[:N_STATE] += mean
    J = Jm[:, :N_STATE].copy()
    if form == COMPLETE:                     # the complete form's J has the mean's gradient in it
        J += dmean[:, :N_STATE]
    JL = _matmul(J, lower_factor(s))
    Sigma = _matmul(JL, JL.T)
    for i in range(N_STATE):
        Sigma[i, i] += var[i] + noise_var[i] + VARIANCE_FLOOR
    try:
        L_next = np.linalg.cholesky(Sigma)
    except Exception:  # noqa: BLE001 - a diverging trial step lost definiteness in rounding: NaN, which
        s_next[:] = np.nan  # the line search rejects, instead of an exception that stops the controller
        return s_next
    _write_vec(s_next, L_next)
    return s_next


@njit(cache=True)
def next_state_jacobians(s: np.ndarray, u: np.ndarray, s_next: np.ndarray, T: float, y_c: float,
                         lag: np.ndarray, use_gp: bool, form: int, moments: tuple) -> tuple[np.ndarray, np.ndarray]:
    """F_s (30,30) and F_u (30,2) of the step `next_state` took from s to s_next, with the GP moments
    it kept; zero if s_next is not finite.

    Returns (F_s, F_u, ok): ok is False when s_next's factor has no finite inverse (seen at |s| ~
    1e120), a step to be treated as diverged.
    """
    F_s = np.zeros((N_ADM, N_ADM))
    F_u = np.zeros((N_ADM, N_INPUT))
    if not np.all(np.isfinite(s_next)):
        return F_s, F_u, True
    _, mu_l, u_l, Jm = _nominal_parts(s[:N_STATE].copy(), u, T, y_c, lag)
    if not use_gp:
        F_s[:N_STATE, :N_STATE] = Jm[:, :N_STATE]
        F_u[:N_STATE, :] = Jm[:, N_STATE:]
        return F_s, F_u, True

    _, dmean, d2mean, _, dvar = moments
    J = Jm[:, :N_STATE].copy()
    if form == COMPLETE:
        J += dmean[:, :N_STATE]
    L = lower_factor(s)
    JL = _matmul(J, L)
    L_next = lower_factor(s_next)
    Jfull = Jm + dmean                          # d mu' / dz
    F_s[:N_STATE, :N_STATE] = Jfull[:, :N_STATE]
    F_u[:N_STATE, :] = Jfull[:, N_STATE:]
    Hl = nominal_hessian(mu_l, u_l, T, y_c)
    Hprop = np.empty_like(Hl)                   # d J / dz (only the o-columns matter)
    for i in range(N_STATE):
        Hprop[i] = _matmul(_matmul(lag.T, Hl[i]), lag)
    if form == COMPLETE:
        Hprop += d2mean
    L_inv = _lower_inverse(L_next)
    if not np.all(np.isfinite(L_inv)):
        return F_s, F_u, False
    # dL = L_next Phi(L_next^-1 dSigma L_next^-T) for each direction of s and u.
    SJt = _matmul(_matmul(L, L.T), J.T)         # Sigma_o J^T
    col = np.empty(N_ADM)
    Ha = np.empty((N_STATE, N_STATE))
    for a in range(N_FEATURE):                  # directions of mu and u: dSigma = H_a Sigma_o J^T + (.)^T + diag(dvar)
        for i in range(N_STATE):
            for j in range(N_STATE):
                Ha[i, j] = Hprop[i, j, a]
        dSigma = _matmul(Ha, SJt)
        dSigma += dSigma.T.copy()
        for i in range(N_STATE):
            dSigma[i, i] += dvar[i, a]
        _factor_derivative(L_next, _matmul(_matmul(L_inv, dSigma), L_inv.T), col)
        if a < N_STATE:
            F_s[N_STATE:, a] = col[N_STATE:]
        else:
            F_u[N_STATE:, a - N_STATE] = col[N_STATE:]
    # Directions of L[p, q], p >= q: dSigma = a b^T + b a^T with a = J[:, p], b = (J L)[:, q], so
    # L_next^-1 dSigma L_next^-T = a' b'^T + b' a'^T with a' = L_next^-1 a, b' = L_next^-1 b. The upper
    # entries of vec(L) are structural zeros that every step keeps zero, so their columns of F_s stay 0.
    A_hat = _matmul(L_inv, J)
    B_hat = _matmul(L_inv, JL)
    X = np.empty((N_STATE, N_STATE))
    for q in range(N_STATE):
        for p in range(q, N_STATE):
            for i in range(N_STATE):
                for j in range(i + 1):
                    X[i, j] = X[j, i] = A_hat[i, p] * B_hat[j, q] + B_hat[i, q] * A_hat[j, p]
            _factor_derivative(L_next, X, col)
            F_s[N_STATE:, N_STATE + N_STATE * q + p] = col[N_STATE:]
    return F_s, F_u, True


@njit(cache=True)
def propagate(s: np.ndarray, u: np.ndarray, T: float, y_c: float, lag: np.ndarray, noise_var: np.ndarray,
              gp_arrays: tuple, use_gp: bool, form: int, with_jacobians: bool
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ADM step F(s, u) (`next_state`); with `with_jacobians`, also F_s (30,30) and F_u (30,2), else
    zeros. A step whose Jacobians are not finite is NaN, as a diverged one."""
    Z, signal_var = gp_arrays[0], gp_arrays[4]
    (n, d), p = Z.shape, signal_var.shape[0]
    moments = moment_slot(moment_buffers(1, d, p), 0)
    s_next = next_state(s, u, T, y_c, lag, noise_var, gp_arrays, use_gp, form, scratch_buffers(n, d, p), moments,
                        with_jacobians, alone(), 0)
    if not with_jacobians:
        return s_next, np.zeros((N_ADM, N_ADM)), np.zeros((N_ADM, N_INPUT))
    F_s, F_u, ok = next_state_jacobians(s, u, s_next, T, y_c, lag, use_gp, form, moments)
    if not ok:
        s_next[:] = np.nan
    return s_next, F_s, F_u


def initial_state(o: np.ndarray) -> np.ndarray:
    """ADM state of a measured o_k: mean o_k, zero covariance (Remark 1)."""
    s = np.zeros(N_ADM)
    s[:N_STATE] = o
    return s


def covariance(s: np.ndarray) -> np.ndarray:
    """Sigma = L L^T of an ADM state (or a stack of them, (..., 30) -> (..., 5, 5))."""
    L = np.swapaxes(np.reshape(np.asarray(s)[..., N_STATE:], s.shape[:-1] + (N_STATE, N_STATE)), -1, -2)
    return L @ np.swapaxes(L, -1, -2)
