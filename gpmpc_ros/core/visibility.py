"""The visibility filter: the first input re-chosen so that the model's next state stays in the box.

The barriers (48) are penalties, and C = 2 iterations do not converge: on Table 1 the plan's first
state left the box in 11 of 36 starts, predicted by the model to within 1e-4, and some input within
the bounds would have kept it in. The filter applies the input nearest to the plan's first one whose
predicted next state, tightened as the barriers tighten it (41), is inside the box it is given (the
controller shrinks the box by the model's recent errors):

    min_u ||u - u_0||^2   s.t.   lo <= mu_1(u) -/+ q sigma_1 <= hi,   u_min <= u <= u_max

with mu_1 linearised in u (F_u of the ADM), re-linearised at each answer; with no such input, the
nearest whose mean is inside; with none of those either, the plan's own. It is a one-step safety
filter (as in Wabersich and Zeilinger 2021), not part of the paper's method, and only as good as the
model: T-MPC's nominal model, blind to the actuator lag, still leaves the box with it.
"""
from __future__ import annotations

import numpy as np

from .costs import N_BOX
from .nominal import N_INPUT, N_STATE

PASSES = 5          # most linearisations of mu_1 in u (sequential: each at the last answer)
CONVERGED = 1e-3    # [m/s, rad/s] an inside answer that moved less than this from the last is taken
_FEASIBLE = 1e-12   # constraint slack counted as met (rounding of the vertex solves)


def box_slack(s: np.ndarray, *, box_lo: np.ndarray, box_hi: np.ndarray, quantile: float) -> np.ndarray:
    """(4,) distances inside the tightened box of ADM state s, negative outside:
    [hi - (mu + q sigma), (mu - q sigma) - lo] for x_i, y_i."""
    mu = s[:N_BOX]
    # sigma_i = ||row i of L||; vec(L) is column-major (42), so row i is every N_STATE-th entry from i.
    L = s[N_STATE:].reshape(N_STATE, N_STATE)          # L transposed
    spread = quantile * np.sqrt(np.einsum('ji,ji->i', L[:, :N_BOX], L[:, :N_BOX]))
    return np.concatenate([box_hi - (mu + spread), (mu - spread) - box_lo])


def nearest_input(u: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """argmin ||v - u||^2 over the 2-D v with A v <= b, exactly; None if no v meets them all.

    The minimiser is u itself, u projected onto one constraint's line, or a point where two lines
    meet: the nearest of these that meets every constraint.
    """
    if np.all(A @ u <= b + _FEASIBLE):
        return u
    norm2 = np.einsum('ij,ij->i', A, A)
    line = norm2 > 0.0      # a zero row (an input that does not move that side) is met everywhere or nowhere
    # Far outside the model's range the sides overflow: such candidates are not finite, and the
    # feasibility test below drops them.
    with np.errstate(over='ignore', invalid='ignore'):
        projections = u - A[line] * ((A[line] @ u - b[line]) / norm2[line])[:, None]
        i, j = np.triu_indices(len(b), 1)
        det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
        meet = np.abs(det) > 1e-12
        i, j, det = i[meet], j[meet], det[meet]
        vertices = np.column_stack([(b[i] * A[j, 1] - A[i, 1] * b[j]) / det,
                                    (A[i, 0] * b[j] - b[i] * A[j, 0]) / det])   # Cramer's rule
        candidates = np.vstack([projections, vertices])
        candidates = candidates[np.all(candidates @ A.T <= b + _FEASIBLE, axis=1)]
    if not len(candidates):
        return None
    return candidates[np.argmin(np.sum((candidates - u) ** 2, axis=1))]


def nearest_inside(problem, s0: np.ndarray, u: np.ndarray, *, box_lo: np.ndarray, box_hi: np.ndarray,
                   quantile: float, u_min: np.ndarray, u_max: np.ndarray, s1: np.ndarray | None = None
                   ) -> np.ndarray | None:
    """The input within the bounds nearest to u whose s_1 is inside the box tightened by `quantile`
    std, by at most `PASSES` linearisations of mu_1 in u; None if none of them was inside.
    s1: u's s_1, if known."""
    bounds = np.vstack([np.eye(N_INPUT), -np.eye(N_INPUT)])
    bound_rhs = np.concatenate([u_max, -u_min])
    s1 = problem.predict(s0, u) if s1 is None else s1
    if box_slack(s1, box_lo=box_lo, box_hi=box_hi, quantile=quantile).min() >= 0.0:
        return u                    # most steps: no linearisation needed
    v, found = u, None
    for _ in range(PASSES):
        s1, F_u = problem.predict_linearized(s0, v)
        if not (np.all(np.isfinite(s1)) and np.all(np.isfinite(F_u[:N_BOX]))):
            return found            # far outside the model's range: nothing to linearise
        slack = box_slack(s1, box_lo=box_lo, box_hi=box_hi, quantile=quantile)
        if slack.min() >= 0.0:
            if found is not None and np.max(np.abs(v - found)) < CONVERGED:
                return v
            found = v
        # slack(v') ~ slack(v) -/+ J (v' - v) on the upper / lower sides: the spread moves far less than mu.
        J = np.vstack([F_u[:N_BOX], -F_u[:N_BOX]])
        step = nearest_input(u, np.vstack([J, bounds]), np.concatenate([slack + J @ v, bound_rhs]))
        if step is None:
            return found
        v = np.clip(step, u_min, u_max)
    s1 = problem.predict(s0, v)
    return v if box_slack(s1, box_lo=box_lo, box_hi=box_hi, quantile=quantile).min() >= 0.0 else found


def filter_first_input(problem, s0: np.ndarray, u: np.ndarray, *, box_lo: np.ndarray, box_hi: np.ndarray,
                       quantile: float, u_min: np.ndarray, u_max: np.ndarray, s1: np.ndarray | None = None
                       ) -> tuple[np.ndarray, str]:
    """The input to apply instead of u (within the bounds) and what the filter did.

    Args:
        problem: the step's `DMPCProblem` (its ADM predicts s_1). s0: ADM state of the measurement.
        u: the plan's first input, within [u_min, u_max].
        s1: the model's s_1 for u, if known (the solve's trajectory has it); else predicted here.

    Returns:
        (input, status), the first of: 'inside' (u, its s_1 inside the tightened box); 'moved' (the
        nearest input whose s_1 is); 'mean-inside' (no input keeps the tightened s_1 inside, as at the
        start, when the GP knows nothing: the nearest one whose mean is inside); 'outside' (none was
        found that keeps even the mean inside: u, the barriers' choice, as without the filter).
    """
    box = dict(box_lo=box_lo, box_hi=box_hi, u_min=u_min, u_max=u_max)
    v = nearest_inside(problem, s0, u, quantile=quantile, s1=s1, **box)
    if v is not None:
        return v, 'inside' if v is u else 'moved'
    v = nearest_inside(problem, s0, u, quantile=0.0, s1=s1, **box)
    if v is not None:
        return v, 'mean-inside'
    return u, 'outside'
