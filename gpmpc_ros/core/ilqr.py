"""Iterative LQR (paper eqs. 55-63) with Levenberg-Marquardt regularisation and a line search.

The paper's iLQR takes full steps with no regularisation; near the target the Lorentzian terminal
cost is concave in places, so Q_uu can be indefinite (DESIGN.md erratum 7). Following Tassa, Erez
and Todorov (2012) the backward pass regularises, raising mu until every Q_uu is positive definite,
either V_ss + mu I (`regularisation='state'`, their choice, the default) or Q_uu + mu I ('control',
plain Levenberg-Marquardt), and the forward pass backtracks on the step size alpha.

The solver is problem-agnostic: a problem supplies `rollout` (the forward pass, eq. 63, and on request
the derivatives along the new trajectory); `backward_pass` works on the stacked arrays. The first
trial step of each line search also linearises, since it is usually the one accepted (or, if the
problem can tell, the first trial not predicted to cross a kink of its cost); the last iteration's
never does.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .checks import check_field, is_integer, is_real
from .kernels import njit


#: The names of a linearisation's arrays, in `Problem.rollout`'s order.
DERIVATIVES = ('F_s', 'F_u', 'l_s', 'l_u', 'l_ss', 'l_uu', 'l_us', 'lf_s', 'lf_ss')


class Problem(Protocol):
    """What `solve` needs from a trajectory-optimisation problem.

    A problem may also name `free_states` (int array): the states its dynamics can move. A state
    that every F_s and F_u row leaves at zero (the ADM's upper entries of vec(L)) is then left out
    of the backward pass; without it, all states are free.

    And it may have `crosses_kink(S, D, alphas)` -> bool per step size: whether the linearised
    trajectory S + alpha D meets a kink of the cost that S is clear of (a ramp barrier's, which the
    quadratic model of the backward pass cannot see, so that such a step is mostly rejected). The
    line search then linearises its first trial that does not, instead of its first trial: the
    trials and their outcome are the same, only the derivatives are computed where they are used.
    """

    def rollout(self, s0: np.ndarray, U: np.ndarray, S_ref: np.ndarray, k: np.ndarray, K: np.ndarray,
                alpha: float, linearize: bool = False) -> tuple[np.ndarray, np.ndarray, float, tuple | None]:
        """Forward pass (63): u_t = U_t + alpha k_t + K_t (s_t - S_ref_t); returns (S, U_new, cost, derivs).

        derivs, with `linearize` (else None): (F_s, F_u, l_s, l_u, l_ss, l_uu, l_us, lf_s, lf_ss)
        along the new trajectory, stacked along the horizon. One pass computes both because the
        derivatives need the same GP evaluations as the states.
        """


@njit(cache=True)
def _restrict(X: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """X[rows][:, cols] (numba takes one index array at a time)."""
    Y = np.empty((rows.shape[0], cols.shape[0]))
    for i in range(rows.shape[0]):
        for j in range(cols.shape[0]):
            Y[i, j] = X[rows[i], cols[j]]
    return Y


@njit(cache=True, nogil=True)
def backward_pass(F_s: np.ndarray, F_u: np.ndarray, l_s: np.ndarray, l_u: np.ndarray, l_ss: np.ndarray,
                  l_uu: np.ndarray, l_us: np.ndarray, lf_s: np.ndarray, lf_ss: np.ndarray, reg: float,
                  state_reg: bool, free: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Riccati-like recursion (59)-(62), regularised by `reg` I on V_ss (`state_reg`) or on Q_uu.

    `free` indexes the states the dynamics move: the recursion runs on those alone, since a state
    whose rows of F_s and F_u are zero never deviates from the nominal trajectory, and so neither its
    value function nor its gains matter (their columns of K are zero).

    Returns (k (M,m), K (M,m,n), dV (2,), ok): dV holds the expected cost change's linear and
    quadratic coefficients in alpha; ok is False when some regularised Q_uu is not positive definite.
    """
    M, n, m = F_u.shape
    k = np.zeros((M, m))
    K = np.zeros((M, m, n))
    dV = np.zeros(2)
    inputs = np.arange(m)
    V_s = lf_s[free]
    V_ss = _restrict(lf_ss, free, free)
    eye = np.eye(free.shape[0])
    for t in range(M - 1, -1, -1):
        A = _restrict(F_s[t], free, free)
        B = _restrict(F_u[t], free, inputs)
        l_us_t = _restrict(l_us[t], inputs, free)
        Q_s = l_s[t][free] + A.T @ V_s               # (59a)
        Q_u = l_u[t] + B.T @ V_s                     # (59b)
        VA = V_ss @ A
        VB = V_ss @ B
        Q_ss = _restrict(l_ss[t], free, free) + A.T @ VA   # (59c) without the F_ss term
        Q_uu = l_uu[t] + B.T @ VB                    # (59d)
        Q_us = l_us_t + B.T @ VA                     # (59e)
        if state_reg:       # Tassa et al.: V_ss + mu I, a shift seen through F_u
            V_reg = V_ss + reg * eye
            Q_uu_reg = l_uu[t] + B.T @ V_reg @ B
            Q_us_reg = l_us_t + B.T @ V_reg @ A
        else:               # Levenberg-Marquardt on Q_uu itself
            Q_uu_reg = Q_uu + reg * np.eye(m)
            Q_us_reg = Q_us
        Q_uu_reg = 0.5 * (Q_uu_reg + Q_uu_reg.T)
        if np.linalg.eigvalsh(Q_uu_reg)[0] <= 0.0:
            return k, K, dV, False
        Q_uu_inv = np.linalg.inv(Q_uu_reg)
        kt = -Q_uu_inv @ Q_u                         # (60)
        Kt = -Q_uu_inv @ Q_us_reg
        k[t] = kt
        for j in range(free.shape[0]):
            K[t, :, free[j]] = Kt[:, j]
        dV[0] += kt @ Q_u
        dV[1] += 0.5 * (kt @ Q_uu @ kt)
        V_s = Q_s + Kt.T @ Q_uu @ kt + Kt.T @ Q_u + Q_us.T @ kt        # (61), Tassa's form
        V_ss = Q_ss + Kt.T @ Q_uu @ Kt + Kt.T @ Q_us + Q_us.T @ Kt     # (62)
        V_ss = 0.5 * (V_ss + V_ss.T)
    return k, K, dV, True


@njit(cache=True)
def linear_direction(F_s: np.ndarray, F_u: np.ndarray, k: np.ndarray, K: np.ndarray) -> np.ndarray:
    """D (M+1, n): the forward pass (63) linearised, d_{t+1} = F_s d_t + F_u (k_t + K_t d_t), d_0 = 0;
    a step of size alpha moves the trajectory by alpha D to first order."""
    M, n = F_s.shape[0], F_s.shape[1]
    D = np.zeros((M + 1, n))
    for t in range(M):
        D[t + 1] = F_s[t] @ D[t] + F_u[t] @ (k[t] + K[t] @ D[t])
    return D


@dataclass(frozen=True)
class ILQRSettings:
    """Iteration limits and the regularisation / line-search schedule."""

    max_iterations: int = 2          # C of Algorithm 1 (paper: 2)
    tolerance: float = 1e-6          # stop when the relative cost decrease (of a step taken, or expected
                                     #     of one when no step decreased the cost) falls below this
    reg_init: float = 1e-6           # initial mu
    reg_min: float = 1e-8
    reg_max: float = 1e8
    reg_factor: float = 10.0
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003, 0.001)
    armijo: float = 1e-4             # accept when actual decrease >= armijo * expected decrease
    longer_ratio: float = 0.5        # the next search starts one size longer after a first-trial step this good
    regularisation: str = 'state'    # state: V_ss + mu I | control: Q_uu + mu I

    def __post_init__(self):
        check_field(is_integer(self.max_iterations) and self.max_iterations >= 1, 'max_iterations', 'an integer >= 1',
               self.max_iterations)
        check_field(is_real(self.tolerance) and 0.0 <= self.tolerance < math.inf, 'tolerance', 'finite and >= 0',
               self.tolerance)
        check_field(all(is_real(v) and 0.0 < v < math.inf for v in (self.reg_min, self.reg_init, self.reg_max))
               and self.reg_min <= self.reg_init <= self.reg_max, 'reg_init',
               'finite, with 0 < reg_min <= reg_init <= reg_max', (self.reg_min, self.reg_init, self.reg_max))
        # mu must grow when multiplied: at <= 1 the regularisation loop of `solve` never ends
        check_field(is_real(self.reg_factor) and 1.0 < self.reg_factor < math.inf, 'reg_factor', 'finite and > 1',
               self.reg_factor)
        check_field(isinstance(self.alphas, (tuple, list)) and len(self.alphas) > 0
               and all(is_real(a) and 0.0 < a < math.inf for a in self.alphas), 'alphas',
               'a non-empty sequence of finite step sizes > 0', self.alphas)
        check_field(is_real(self.armijo) and 0.0 <= self.armijo < 1.0, 'armijo', 'in [0, 1)', self.armijo)
        check_field(is_real(self.longer_ratio) and self.longer_ratio >= 0.0, 'longer_ratio', '>= 0 (inf: never longer)',
               self.longer_ratio)
        check_field(self.regularisation in ('state', 'control'), 'regularisation', "'state' or 'control'",
               self.regularisation)
        # held as Python numbers: `range` takes no float, and a list given for alphas would stay mutable
        object.__setattr__(self, 'max_iterations', int(self.max_iterations))
        object.__setattr__(self, 'alphas', tuple(float(a) for a in self.alphas))


@dataclass
class ILQRResult:
    """Optimised trajectory and solver statistics."""

    S: np.ndarray
    U: np.ndarray
    cost: float
    iterations: int
    reg: float
    start_cost: float = np.nan   # cost of the warm start U0, before any iteration
    start_S: np.ndarray | None = None   # trajectory of the warm start U0
    accepted: list[float] = field(default_factory=list)   # accepted step size per iteration (0: rejected)
    first_alpha: int = 0      # index into `alphas` where the next solve's line search starts
    K: np.ndarray | None = None


def solve(problem: Problem, s0: np.ndarray, U0: np.ndarray, *, settings: ILQRSettings = ILQRSettings(),
          reg: float | None = None, first_alpha: int = 0, deadline: float | None = None) -> ILQRResult:
    """Optimise the input sequence from the warm start `U0` (M, m).

    `reg` and `first_alpha` carry the previous solve's mu and step size over (its result's `reg`,
    `first_alpha`): each line search starts at the step size last accepted, skipping the trials that
    recent steps showed too long. A step accepted at its first trial lets the next search start one
    size longer if it decreased the cost by at least `longer_ratio` of the expected decrease, as a
    trust region grows only where its model held. Measured on Table 1 transients: accepted steps
    are mostly 0.003-0.1, so starting at 1 wasted two or three rollouts per iteration; growing after
    every first-trial step wasted one in about half the iterations (3 trials in the median step
    against 2).

    `deadline` (a `time.perf_counter()` value), for a real-time loop: no iteration after the first
    starts unless it would end before the deadline at the pace of the iteration before it (so the
    solve ends near the deadline rather than up to an iteration past it); None (the default) runs
    the iterations the settings allow, reproducibly.
    """
    M, m = U0.shape
    n = s0.shape[0]
    zero_k = np.zeros((M, m))
    zero_K = np.zeros((M, m, n))
    free = np.asarray(getattr(problem, 'free_states', np.arange(n)), dtype=np.int64)
    crosses_kink = getattr(problem, 'crosses_kink', None)
    S, U, cost, derivs = problem.rollout(s0, U0, np.zeros((M + 1, n)), zero_k, zero_K, 0.0, linearize=True)
    reg = settings.reg_init if reg is None else float(np.clip(reg, settings.reg_min, settings.reg_max))
    result = ILQRResult(S=S, U=U, cost=cost, iterations=0, reg=reg, start_cost=cost, start_S=S)
    first = int(np.clip(first_alpha, 0, len(settings.alphas) - 1))
    started = None   # [s] perf_counter at the start of the last iteration, with a deadline
    for iteration in range(settings.max_iterations):
        if deadline is not None:
            now = time.perf_counter()
            if started is not None and now + (now - started) > deadline:
                break
            started = now
        if derivs is None:      # the accepted trial was not the linearised one
            derivs = problem.rollout(s0, result.U, result.S, zero_k, zero_K, 0.0, linearize=True)[3]
        while True:
            try:
                k, K, dV, ok = backward_pass(*derivs, reg, settings.regularisation == 'state', free)
            except np.linalg.LinAlgError as exc:   # numba's: a non-finite Q_uu, whatever made it so
                bad = [name for name, d in zip(DERIVATIVES, derivs) if not np.all(np.isfinite(d))]
                raise ValueError(f'backward pass of iteration {iteration + 1}: '
                                 + (f'non-finite {", ".join(bad)} along the trajectory (it diverged)' if bad
                                    else str(exc))) from exc
            if ok or reg >= settings.reg_max:
                break
            reg = min(reg * settings.reg_factor, settings.reg_max)
        result.iterations += 1
        another = iteration + 1 < settings.max_iterations
        accepted = 0.0
        if ok:
            linearised = first
            if another and crosses_kink is not None:
                clear = np.flatnonzero(~crosses_kink(result.S, linear_direction(derivs[0], derivs[1], k, K),
                                                     np.array(settings.alphas[first:])))
                linearised += int(clear[0]) if len(clear) else 0
            for i in range(first, len(settings.alphas)):
                alpha = settings.alphas[i]
                S_new, U_new, cost_new, derivs_new = problem.rollout(s0, result.U, result.S, k, K, alpha,
                                                                     linearize=another and i == linearised)
                expected = -(alpha * dV[0] + alpha * alpha * dV[1])
                actual = result.cost - cost_new
                if np.isfinite(cost_new) and actual >= settings.armijo * max(expected, 0.0) and actual > 0.0:
                    accepted = alpha
                    # a first trial that did what the model expected lets the next search try longer
                    longer = i == first and actual >= settings.longer_ratio * expected
                    first = max(i - 1, 0) if longer else i
                    break
        result.accepted.append(accepted)
        if not accepted and ok and -(dV[0] + dV[1]) <= settings.tolerance * max(abs(result.cost), 1.0):
            break   # no step decreased the cost and the model expected none: converged, not to be regularised
        if accepted:
            decrease = result.cost - cost_new
            result.S, result.U, result.cost, result.K = S_new, U_new, cost_new, K
            derivs = derivs_new
            reg = max(reg / settings.reg_factor, settings.reg_min)
            if decrease <= settings.tolerance * max(abs(cost_new), 1.0):
                break
        else:
            reg = min(reg * settings.reg_factor, settings.reg_max)
    result.reg = reg
    result.first_alpha = first
    return result
