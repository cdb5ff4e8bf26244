"""The deterministic MPC problem (54) over the ADM, as an iLQR `Problem`.

J'_k = sum_t [l(s_t, u_t) + l_bs(s_t)] + l_f(s_M) + l_bs(s_M)   (47), (51)-(53)

The barrier acts on s_1..s_M, the predicted states (47); s_0 is the measurement. Input barriers are
off (b_3 = b_4 = 0): inputs are saturated after the solve (paper, Section 4).

A pass can share its work with a second thread (`threads` 2, `_assist`). The five GP outputs of a
stage are claimed one at a time (`gp.claim_outputs`), by the pass from the first and by the second
thread from the last; in a linearising pass the second thread also computes F_s, F_u and the cost
derivatives a stage behind, from the moments the stages left. Each output is computed by one thread
as it would be alone, so the numbers are the same however the work falls.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .adm import FREE_STATES, gp_order, next_state, next_state_jacobians, propagate
from .costs import (GAUSS_NEWTON, N_ADM, N_BOX, barrier_arguments, stage_cost, stage_cost_derivatives, terminal_cost,
                    terminal_cost_derivatives, visibility_barrier, visibility_barrier_derivatives)
from .gp import alone, claim_outputs, differences, moment_buffers, moment_slot, scratch_buffers
from .gp import crew as shared_crew
from .kernels import AwakeCall, load_acquire, njit, publish, spin, store_release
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


# What `_forward` does about derivatives
PLAIN = 0      # none: the states and the cost only
INLINE = 1     # each stage's right after the stage
FOLLOWED = 2   # none itself: `_assist` computes them on another thread


@njit(cache=True)
def _stage_derivatives(t, S, U_new, model, weights, moments, derivs) -> bool:
    """F_s[t], F_u[t] and the cost derivatives of stage t; False if its Jacobians are not finite."""
    T, y_c, lag, _, _, use_gp, form = model
    Q, R, o_star, _, _, _, box_lo, box_hi, b_hi, b_lo, quantile, width, _ = weights
    F_s, F_u, l_s, l_u, l_ss, l_uu, _, _, _ = derivs
    F_s[t], F_u[t], ok = next_state_jacobians(S[t], U_new[t], S[t + 1], T, y_c, lag, use_gp, form,
                                              moment_slot(moments, t))
    l_s[t], l_u[t], l_ss[t], l_uu[t] = stage_cost_derivatives(S[t], U_new[t], o_star, Q, R)
    if t > 0:
        g, H = visibility_barrier_derivatives(S[t], box_lo, box_hi, b_hi, b_lo, quantile, width)
        l_s[t] += g
        l_ss[t] += H
    return ok


@njit(cache=True)
def _terminal_derivatives(s, weights, derivs) -> None:
    Q, _, o_star, eta, lam, l_alpha, box_lo, box_hi, b_hi, b_lo, quantile, width, curvature = weights
    lf_s, lf_ss = derivs[7], derivs[8]
    f_s, f_ss = terminal_cost_derivatives(s, o_star, Q, eta, lam, l_alpha, curvature)
    g, H = visibility_barrier_derivatives(s, box_lo, box_hi, b_hi, b_lo, quantile, width)
    f_s += g
    f_ss += H
    lf_s[:] = f_s
    lf_ss[:] = f_ss


@njit(cache=True, nogil=True)
def _forward(s0, U, S_ref, k, K, alpha, model, weights, S, U_new, scratch, moments, derivs, derivatives, crew):
    """Forward pass (63) into S and U_new, and its cost (54a); the derivatives as `derivatives` says.

    Stage t's GP moments go to `gp.moment_slot(moments, t)`, shared with the `_assist` of `crew` if it
    has one. crew[0] says how far the pass is: t + 1 once stage t's state, input and GP input are
    written (`gp.posterior_into` publishes it), M + 1 once s_M is, and -(t + 1) once stage t diverged.
    """
    T, y_c, lag, noise_var, gp_arrays, use_gp, form = model
    Q, R, o_star, eta, lam, l_alpha, box_lo, box_hi, b_hi, b_lo, quantile, _, _ = weights
    opened = crew[0]
    M = U.shape[0]
    S[0] = s0
    cost = 0.0
    for t in range(M):
        if not np.all(np.isfinite(S[t])):   # a diverged trial (see `next_state`): its cost is NaN
            S[t:] = np.nan
            store_release(opened, -t - 1)
            return np.nan
        u = U[t] + alpha * k[t] + K[t] @ (S[t] - S_ref[t])
        U_new[t] = u
        cost += stage_cost(S[t], u, o_star, Q, R)
        if t > 0:
            cost += visibility_barrier(S[t], box_lo, box_hi, b_hi, b_lo, quantile)
        S[t + 1] = next_state(S[t], u, T, y_c, lag, noise_var, gp_arrays, use_gp, form, scratch,
                              moment_slot(moments, t), derivatives != PLAIN, crew, t)
        if derivatives == INLINE and not _stage_derivatives(t, S, U_new, model, weights, moments, derivs):
            S[t + 1] = np.nan               # a step without finite Jacobians counts as diverged
    store_release(opened, M + 1)
    cost += terminal_cost(S[M], o_star, Q, eta, lam, l_alpha)
    cost += visibility_barrier(S[M], box_lo, box_hi, b_hi, b_lo, quantile)
    if derivatives == INLINE:
        _terminal_derivatives(S[M], weights, derivs)
    return cost


@njit(cache=True, nogil=True)
def _assist(S, U_new, model, weights, moments, derivs, crew, with_derivatives) -> int:
    """The second thread of a `_forward` that shares with `crew`: claims GP outputs of each stage the
    pass opens and, `with_derivatives`, computes stage t's derivatives once stage t + 1 is open (its
    next state written). Returns the first stage whose Jacobians are not finite, or -1.

    With derivatives to do it claims one output of a new stage, then the derivatives it can do, then
    what outputs are left: the pass waits for every output of a stage before the next, and in the
    time of one stage's derivatives it computes about three outputs itself. The outputs' gradients
    come with their values (`gp.posterior_into`), from the thread whose cache holds the kernel rows.
    """
    gp_arrays, form = model[4], model[6]
    Z, signal_var = gp_arrays[0], gp_arrays[4]
    p = signal_var.shape[0]
    order = gp_order(form, with_derivatives)
    first = 1 if with_derivatives else p    # outputs claimed as a stage opens
    opened, inputs, claimed, done = crew
    scratch = scratch_buffers(Z.shape[0], Z.shape[1], p)
    M = U_new.shape[0]
    seen = 0                # stages opened, as last read
    left = False            # whether the stage seen may have outputs left to claim
    derived = 0             # stages whose derivatives are done
    spins = 0
    while True:
        now = load_acquire(opened)
        ready = min(-now - 1 if now < 0 else now - 1, M)   # stages whose next state is written
        if 0 < now <= M and now > seen:
            seen = now
            differences(inputs[now - 1], Z, scratch[2])
            claim_outputs(*gp_arrays, scratch, moment_slot(moments, now - 1), order, claimed[now - 1],
                          done[now - 1:], True, first)
            left = first < p
        elif with_derivatives and derived < ready:
            if not _stage_derivatives(derived, S, U_new, model, weights, moments, derivs):
                return derived
            derived += 1
        elif left and now == seen:
            claim_outputs(*gp_arrays, scratch, moment_slot(moments, now - 1), order, claimed[now - 1],
                          done[now - 1:], True, p)
            left = False
        elif now < 0 or now == M + 1:
            if with_derivatives and now == M + 1:
                _terminal_derivatives(S[M], weights, derivs)
            return -1
        else:
            spins = spin(spins)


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


_ASSISTANTS: ThreadPoolExecutor | None = None


def _assistants() -> ThreadPoolExecutor:
    """The process's threads that share forward passes (`_assist`): two, so that two controllers
    solving at once each have one."""
    global _ASSISTANTS
    if _ASSISTANTS is None:
        _ASSISTANTS = ThreadPoolExecutor(max_workers=2, thread_name_prefix='dmpc-assist')
    return _ASSISTANTS


class DMPCProblem:
    """Problem (54) for one control step: the ADM with the current GP, and the cost weights."""

    free_states = FREE_STATES   # the backward pass leaves out vec(L)'s structural zeros

    def __init__(self, *, T: float, y_c: float, noise_var: np.ndarray, weights: CostWeights,
                 gp_arrays: tuple, use_gp: bool, form: int, lag: np.ndarray | None = None,
                 threads: int = 1):
        lag = np.eye(N_FEATURE) if lag is None else np.ascontiguousarray(lag, dtype=float)
        self.threads = threads if use_gp else 1   # without a GP a pass is too short to share
        self._model = (T, y_c, lag, np.ascontiguousarray(noise_var, dtype=float), gp_arrays, use_gp, form)
        w = weights
        self._weights = (w.Q, w.R, w.o_star, w.eta, w.lam, w.alpha, w.box_lo, w.box_hi, w.b_hi, w.b_lo,
                         w.quantile, w.barrier_model_width, w.curvature)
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

    def rollout(self, s0: np.ndarray, U: np.ndarray, S_ref: np.ndarray, k: np.ndarray, K: np.ndarray,
                alpha: float, linearize: bool = False) -> tuple[np.ndarray, np.ndarray, float, tuple | None]:
        """Forward pass (63), the cost (54a) of the new trajectory and, with `linearize`, F_s, F_u and
        the cost derivatives along it for the backward pass (else None).

        With `threads` 2, a second thread shares the GP's outputs at each stage and computes the
        derivatives a stage behind the pass (`_assist`); the numbers are the same either way.
        """
        M = U.shape[0]
        S = np.zeros((M + 1, N_ADM))
        U_new = np.zeros((M, N_INPUT))
        shared = self.threads > 1
        followed = linearize and shared
        Z, _, _, _, signal_var = self._model[4]
        (n, d), p = Z.shape, signal_var.shape[0]
        moments = moment_buffers(M if linearize else 1, d, p)   # kept for the derivatives
        L = M if linearize else 0           # derivative arrays are empty unless asked for
        derivs = (np.zeros((L, N_ADM, N_ADM)), np.zeros((L, N_ADM, N_INPUT)), np.zeros((L, N_ADM)),
                  np.zeros((L, N_INPUT)), np.zeros((L, N_ADM, N_ADM)), np.zeros((L, N_INPUT, N_INPUT)),
                  np.zeros((L, N_INPUT, N_ADM)), np.zeros(N_ADM), np.zeros((N_ADM, N_ADM)))
        crew = shared_crew(M, d, p) if shared else alone()
        mode = FOLLOWED if followed else INLINE if linearize else PLAIN
        forward = (s0, U, S_ref, k, K, alpha, self._model, self._weights, S, U_new, scratch_buffers(n, d, p), moments,
                   derivs, mode, crew)
        if not shared:
            return S, U_new, _forward(*forward), derivs if linearize else None
        assistant = AwakeCall(_assistants(), _assist, S, U_new, self._model, self._weights, moments, derivs, crew,
                              followed)
        try:
            cost = _forward(*forward)
        except BaseException:
            publish(crew[0], -1)                # releases the assistant: no stage is there
            assistant.join()
            raise
        failed = assistant.result()
        if failed >= 0:                         # as INLINE does: the trial diverged after that stage
            S[failed + 1:] = np.nan
            U_new[failed + 1:] = 0.0
            cost = np.nan
        return S, U_new, cost, derivs if linearize else None
