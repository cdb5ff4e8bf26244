"""The deterministic MPC problem (54) over the ADM, as an iLQR `Problem`.

J'_k = sum_t [l(s_t, u_t) + l_bs(s_t)] + l_f(s_M) + l_bs(s_M)   (47), (51)-(53)

The barrier acts on s_1..s_M, the predicted states (47); s_0 is the measurement. Input barriers are
off (b_3 = b_4 = 0): inputs are saturated after the solve (paper, Section 4).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .adm import FREE_STATES, propagate
from .costs import (GAUSS_NEWTON, N_ADM, N_BOX, barrier_arguments, stage_cost, stage_cost_derivatives, terminal_cost,
                    terminal_cost_derivatives, visibility_barrier, visibility_barrier_derivatives)
from .kernels import njit
from .nominal import N_FEATURE, N_INPUT


@dataclass(frozen=True)
class CostWeights:
    """Weights and bounds of the DMPC problem, as the numba kernels take them."""

    Q: np.ndarray            # (5,5) state weight
    R: np.ndarray            # (2,2) input weight
    o_star: np.ndarray       # (5,) target
    eta: float               # terminal quadratic weight (28)
    lam: float               # Lorentzian weight (28); 0 gives the quadratic terminal cost
    alpha: float             # Lorentzian width (28)
    box_lo: np.ndarray       # (2,) visibility box lower bounds on x_i, y_i
    box_hi: np.ndarray       # (2,) upper bounds
    b_hi: float              # b_1 of (48)
    b_lo: float              # b_2 of (48)
    quantile: float          # std multiplier of the chance-constraint tightening (41)
    barrier_model_width: float = 0.0   # softplus width of the solver's barrier derivatives; 0 = the ramp's
    curvature: int = GAUSS_NEWTON   # terminal Hessian the solver uses: EXACT or GAUSS_NEWTON


@njit(cache=True, nogil=True)
def _rollout(s0, U, S_ref, k, K, alpha, linearize, T, y_c, lag, noise_var, gp_arrays, use_gp, form,
             Q, R, o_star, eta, lam, l_alpha, box_lo, box_hi, b_hi, b_lo, quantile, width, curvature):
    M = U.shape[0]
    S = np.zeros((M + 1, N_ADM))
    U_new = np.zeros((M, N_INPUT))
    L = M if linearize else 0      # derivative arrays are empty unless asked for
    F_s = np.zeros((L, N_ADM, N_ADM))
    F_u = np.zeros((L, N_ADM, N_INPUT))
    l_s = np.zeros((L, N_ADM))
    l_u = np.zeros((L, N_INPUT))
    l_ss = np.zeros((L, N_ADM, N_ADM))
    l_uu = np.zeros((L, N_INPUT, N_INPUT))
    l_us = np.zeros((L, N_INPUT, N_ADM))
    lf_s = np.zeros(N_ADM)
    lf_ss = np.zeros((N_ADM, N_ADM))
    S[0] = s0
    cost = 0.0
    for t in range(M):
        if not np.all(np.isfinite(S[t])):   # a diverged trial (see `propagate`): its cost is NaN
            S[t:] = np.nan
            return S, U_new, np.nan, (F_s, F_u, l_s, l_u, l_ss, l_uu, l_us, lf_s, lf_ss)
        u = U[t] + alpha * k[t] + K[t] @ (S[t] - S_ref[t])
        U_new[t] = u
        cost += stage_cost(S[t], u, o_star, Q, R)
        if t > 0:
            cost += visibility_barrier(S[t], box_lo, box_hi, b_hi, b_lo, quantile)
        S[t + 1], F_t, F_ut = propagate(S[t], u, T, y_c, lag, noise_var, gp_arrays, use_gp, form, linearize)
        if linearize:
            F_s[t], F_u[t] = F_t, F_ut
            l_s[t], l_u[t], l_ss[t], l_uu[t] = stage_cost_derivatives(S[t], u, o_star, Q, R)
            if t > 0:
                g, H = visibility_barrier_derivatives(S[t], box_lo, box_hi, b_hi, b_lo, quantile, width)
                l_s[t] += g
                l_ss[t] += H
    cost += terminal_cost(S[M], o_star, Q, eta, lam, l_alpha)
    cost += visibility_barrier(S[M], box_lo, box_hi, b_hi, b_lo, quantile)
    if linearize:
        lf_s, lf_ss = terminal_cost_derivatives(S[M], o_star, Q, eta, lam, l_alpha, curvature)
        g, H = visibility_barrier_derivatives(S[M], box_lo, box_hi, b_hi, b_lo, quantile, width)
        lf_s += g
        lf_ss += H
    return S, U_new, cost, (F_s, F_u, l_s, l_u, l_ss, l_uu, l_us, lf_s, lf_ss)


@njit(cache=True)
def _crosses_kink(S, D, alphas, box_lo, box_hi, quantile, upper, lower):
    crossing = np.zeros(len(alphas), dtype=np.bool_)
    for t in range(1, S.shape[0]):          # the barriers act from s_1 (54)
        clear = barrier_arguments(S[t], box_lo, box_hi, quantile) <= 0.0
        clear[:N_BOX] &= upper               # a side without a barrier has no kink
        clear[N_BOX:] &= lower
        if not np.any(clear):
            continue
        for a in range(len(alphas)):
            g = barrier_arguments(S[t] + alphas[a] * D[t], box_lo, box_hi, quantile)
            crossing[a] |= np.any(clear & (g > 0.0))
    return crossing


class DMPCProblem:
    """Problem (54) for one control step: the ADM with the current GP, and the cost weights."""

    free_states = FREE_STATES   # the backward pass leaves out vec(L)'s structural zeros

    def __init__(self, *, T: float, y_c: float, noise_var: np.ndarray, weights: CostWeights,
                 gp_arrays: tuple, use_gp: bool, form: int, lag: np.ndarray | None = None):
        lag = np.eye(N_FEATURE) if lag is None else np.ascontiguousarray(lag, dtype=float)
        self._model = (T, y_c, lag, np.ascontiguousarray(noise_var, dtype=float), gp_arrays, use_gp, form)
        w = weights
        self._cost = (w.Q, w.R, w.o_star, w.eta, w.lam, w.alpha, w.box_lo, w.box_hi, w.b_hi, w.b_lo,
                      w.quantile, w.barrier_model_width)
        self._curvature = w.curvature
        self._kinks = (w.box_lo, w.box_hi, w.quantile, w.b_hi > 0.0, w.b_lo > 0.0)

    def predict(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One ADM step F(s, u) (33)-(42): the model's distribution of the next state."""
        return propagate(np.ascontiguousarray(s, dtype=float), np.ascontiguousarray(u, dtype=float),
                         *self._model, False)[0]

    def predict_linearized(self, s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F(s, u) and its Jacobians F_s (30, 30) and F_u (30, 2)."""
        return propagate(np.ascontiguousarray(s, dtype=float), np.ascontiguousarray(u, dtype=float),
                         *self._model, True)

    def trajectory(self, s0: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, float]:
        """ADM trajectory (M+1, 30) and cost (54a) of the input sequence U from s0, without feedback."""
        M = U.shape[0]
        S, _, cost, _ = self.rollout(s0, np.ascontiguousarray(U, dtype=float), np.zeros((M + 1, N_ADM)),
                                     np.zeros((M, N_INPUT)), np.zeros((M, N_INPUT, N_ADM)), 0.0)
        return S, cost

    def crosses_kink(self, S: np.ndarray, D: np.ndarray, alphas: np.ndarray) -> np.ndarray:
        """Per step size alpha: whether S + alpha D (the forward pass linearised) takes some stage's
        tightened x_i or y_i across a side of the box that S keeps it inside, where the ramp of (48)
        starts: the backward pass sees the barrier's derivatives only where it is active, so such a
        step is a surprise (on Table 1 transients, 229 of 235 rejected first trials were)."""
        return _crosses_kink(np.ascontiguousarray(S), D, np.ascontiguousarray(alphas, dtype=float), *self._kinks)

    def rollout(self, s0, U, S_ref, k, K, alpha, linearize=False):
        """Forward pass (63), the cost (54a) of the new trajectory and, with `linearize`, F_s, F_u and
        the cost derivatives along it for the backward pass (else None)."""
        S, U_new, cost, derivs = _rollout(s0, U, S_ref, k, K, alpha, linearize, *self._model, *self._cost,
                                          self._curvature)
        return S, U_new, cost, derivs if linearize else None
