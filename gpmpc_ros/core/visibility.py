"""The visibility filter: the first input re-chosen so that the model's next states stay in the box.

The barriers (48) are penalties, and C = 2 iterations do not converge: on Table 1 the plan's first
state left the box in 11 of 36 starts, predicted by the model to within 1e-4, and some input within
the bounds would have kept it in. The filter applies the input nearest to the plan's first one whose
predicted next state, tightened as the barriers tighten it (41), is inside the box it is given (the
controller shrinks the box by the model's recent errors), and from whose next state some input
keeps the state after inside as well:

    min_u0 ||u0 - u_0||^2   s.t.   lo <= mu_1(u0) -/+ q sigma_1 <= hi,
                                   some u1 in the bounds with lo <= mu_2(u0, u1) -/+ q sigma_2 <= hi,
                                   u_min <= u0 <= u_max

with mu_1, mu_2 linearised in the inputs (the ADM's F_s and F_u), re-linearised at each answer. The
second step matters because of the actuator lag: an input changes the velocity the next position
is reached with only by the lag's gain, so by the time one step is left, no input may keep the
feature in. With no input that keeps two steps inside, the nearest that keeps one; with none, the
nearest whose mean is inside; with none of those either, the plan's own. It is a safety filter (as
in Wabersich and Zeilinger 2021) with one step of look-ahead, not part of the paper's method, and
only as good as the model: T-MPC's nominal model, blind to the lag, still leaves the box with it.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .costs import N_BOX
from .nominal import N_INPUT, N_STATE

if TYPE_CHECKING:   # dmpc imports this module
    from .dmpc import DMPCProblem

PASSES = 5          # most answers, each from the constraints linearised at the last (one more checks the last)
CONVERGED = 1e-3    # [m/s, rad/s] an inside answer that moved less than this from the last is taken
_FEASIBLE = 1e-12   # constraint slack counted as met (rounding of the vertex solves)
# [-] each linearisation aims this far inside the box: the answers approach its edge from outside
# (the model curves), and would otherwise meet it only in the limit
_AIM_INSIDE = 1e-6


def spread(s: np.ndarray, quantile: float) -> np.ndarray:
    """(2,) quantile std of x_i, y_i in ADM state s: the tightening (41) of each side of the box."""
    # sigma_i = ||row i of L||; vec(L) is column-major (42), so row i is every N_STATE-th entry from i.
    L = s[N_STATE:].reshape(N_STATE, N_STATE)          # L transposed
    return quantile * np.sqrt(np.einsum('ji,ji->i', L[:, :N_BOX], L[:, :N_BOX]))


def box_slack(s: np.ndarray, *, box_lo: np.ndarray, box_hi: np.ndarray, quantile: float) -> np.ndarray:
    """(4,) distances inside the tightened box of ADM state s, negative outside:
    [hi - (mu + q sigma), (mu - q sigma) - lo] for x_i, y_i."""
    mu, q_sigma = s[:N_BOX], spread(s, quantile)
    return np.concatenate([box_hi - (mu + q_sigma), (mu - q_sigma) - box_lo])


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


def viable_halfplanes(mu2: np.ndarray, G0: np.ndarray, G1: np.ndarray, v: np.ndarray, u_next: np.ndarray, *,
                      lo: np.ndarray, hi: np.ndarray, u_min: np.ndarray, u_max: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(A, b): the first inputs u_0 with A u_0 <= b are those for which some second input u_1 within
    the bounds puts the linearised mean of s_2 in [lo, hi],

        mu_2 + G0 (u_0 - v) + G1 (u_1 - u_next) in [lo, hi]   <=>   G0 u_0 + c in R + (-G1 U),

    a Minkowski sum of two polygons (the box R, the inputs' parallelogram mapped by -G1), whose
    edge normals are those of either and whose support function is the sum of theirs.
    """
    c = mu2 - G0 @ v - G1 @ u_next
    edges = np.column_stack([-G1[1], G1[0]])     # row k: normal of the parallelogram's edges along G1[:, k]
    normals = np.vstack([np.eye(N_BOX), edges])
    normals = np.vstack([normals, -normals])
    box_support = np.sum(np.maximum(normals * lo, normals * hi), axis=1)
    g = normals @ G1
    input_support = np.sum(np.maximum(-g * u_min, -g * u_max), axis=1)
    return normals @ G0, box_support + input_support - normals @ c


def _linearised_constraints(problem, s0: np.ndarray, v: np.ndarray, u_next: np.ndarray | None, *,
                            box_lo: np.ndarray, box_hi: np.ndarray, quantile: float,
                            u_min: np.ndarray, u_max: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """(A, b, met) for u_0, linearised at v: A u_0 <= b puts s_1 inside the tightened box and u_0
    within the bounds and, with u_next, lets some u_1 keep s_2 inside too; met: v itself meets
    them, its s_1 (exact, not linearised) inside. None where the model gives no finite
    linearisation or s_2's tightened box is empty."""
    s1, _, F_u = problem.predict_linearized(s0, v)
    if not (np.all(np.isfinite(s1)) and np.all(np.isfinite(F_u[:N_BOX]))):
        return None
    # slack(v') ~ slack(v) -/+ J (v' - v) on the upper / lower sides: the spread moves far less than mu.
    J = np.vstack([F_u[:N_BOX], -F_u[:N_BOX]])
    slack = box_slack(s1, box_lo=box_lo, box_hi=box_hi, quantile=quantile)
    A = [J, np.eye(N_INPUT), -np.eye(N_INPUT)]
    b = [slack + J @ v - _AIM_INSIDE, u_max, -u_min]
    met = slack.min() >= 0.0
    if u_next is not None:
        s2, F_s, F_u1 = problem.predict_linearized(s1, u_next)
        q_sigma = spread(s2, quantile)
        lo, hi = box_lo + q_sigma, box_hi - q_sigma
        if not (np.all(np.isfinite(s2)) and np.all(np.isfinite(F_s[:N_BOX])) and np.all(lo < hi)):
            return None
        G0 = F_s[:N_BOX, :N_STATE] @ F_u[:N_STATE]       # d mu_2 / d u_0 through mu_1
        A2, b2 = viable_halfplanes(s2[:N_BOX], G0, F_u1[:N_BOX], v, u_next, lo=lo, hi=hi,
                                   u_min=u_min, u_max=u_max)
        A.append(A2)
        b.append(b2 - _AIM_INSIDE)
        met = met and bool(np.all(A2 @ v <= b2))
    return np.vstack(A), np.concatenate(b), met


def nearest_inside(problem: DMPCProblem, s0: np.ndarray, u: np.ndarray, *, box_lo: np.ndarray, box_hi: np.ndarray,
                   quantile: float, u_min: np.ndarray, u_max: np.ndarray, s1: np.ndarray | None = None,
                   u_next: np.ndarray | None = None, s2: np.ndarray | None = None) -> np.ndarray | None:
    """The input within the bounds nearest to u whose s_1 is inside the box tightened by `quantile`
    std and, given u_next, from whose s_1 some input keeps s_2 inside as well; by at most `PASSES`
    answers, each linearised at the last; None if none of them was inside.
    s1, s2: the model's s_1 for u and s_2 for (u, u_next), if known (the plan's)."""
    box = dict(box_lo=box_lo, box_hi=box_hi, quantile=quantile)
    s1 = problem.predict(s0, u) if s1 is None else s1
    if box_slack(s1, **box).min() >= 0.0:
        if u_next is None:
            return u
        s2 = problem.predict(s1, u_next) if s2 is None else s2
        if box_slack(s2, **box).min() >= 0.0:
            return u                # most steps: no linearisation needed
    v, found = u, None
    for passes in range(PASSES + 1):
        constraints = _linearised_constraints(problem, s0, v, u_next, u_min=u_min, u_max=u_max, **box)
        if constraints is None:
            return found            # far outside the model's range: nothing to linearise
        A, b, met = constraints
        if met:
            if found is not None and np.max(np.abs(v - found)) < CONVERGED:
                return v
            found = v
        if passes == PASSES:
            break
        step = nearest_input(u, A, b)
        if step is None:
            return found
        if found is v and np.array_equal(step, v):
            return v                # v is its own answer
        v = np.clip(step, u_min, u_max)
    return found


def filter_first_input(problem: DMPCProblem, s0: np.ndarray, u: np.ndarray, *, box_lo: np.ndarray, box_hi: np.ndarray,
                       quantile: float, u_min: np.ndarray, u_max: np.ndarray, s1: np.ndarray | None = None,
                       u_next: np.ndarray | None = None, s2: np.ndarray | None = None
                       ) -> tuple[np.ndarray, str]:
    """The input to apply instead of u (within the bounds) and what the filter did.

    Args:
        problem: the step's `DMPCProblem` (its ADM predicts s_1). s0: ADM state of the measurement.
        u: the plan's first input, within [u_min, u_max].
        s1: the model's s_1 for u, if known (the solve's trajectory has it); else predicted here.
        u_next, s2: the plan's second input and s_2, if it has them: then the filter also looks one
            step further (`nearest_inside`).

    Returns:
        (input, status), the first of: 'inside' (u: its s_1 is inside the tightened box and, with
        u_next, some input keeps s_2 inside); 'moved' (the nearest input that does); 'one-step' (no
        input keeps s_2 inside as well: the nearest whose s_1 is); 'mean-inside' (no input keeps
        the tightened s_1 inside, as at the start, when the GP knows nothing: the nearest one whose
        mean is); 'outside' (none keeps even the mean inside: u, the barriers' choice, as without
        the filter).
    """
    box = dict(box_lo=box_lo, box_hi=box_hi, u_min=u_min, u_max=u_max, s1=s1)
    if u_next is not None:
        v = nearest_inside(problem, s0, u, quantile=quantile, u_next=u_next, s2=s2, **box)
        if v is not None:
            return v, 'inside' if v is u else 'moved'
    v = nearest_inside(problem, s0, u, quantile=quantile, **box)
    if v is not None:
        return v, ('inside' if v is u else 'moved') if u_next is None else 'one-step'
    v = nearest_inside(problem, s0, u, quantile=0.0, **box)
    if v is not None:
        return v, 'mean-inside'
    return u, 'outside'
