"""iLQR against the discrete Riccati solution on a linear-quadratic problem."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from gpmpc_ros.core import ilqr
from gpmpc_ros.core.ilqr import ILQRSettings, solve


class LinearQuadratic:
    """x' = A x + B u, cost sum x'Qx + u'Ru + x_M' P x_M."""

    def __init__(self, A, B, Q, R, P):
        self.A, self.B, self.Q, self.R, self.P = A, B, Q, R, P

    def rollout(self, s0, U, S_ref, k, K, alpha, linearize=False):
        M = U.shape[0]
        S = np.zeros((M + 1, s0.size))
        U_new = np.zeros_like(U)
        S[0] = s0
        cost = 0.0
        for t in range(M):
            U_new[t] = U[t] + alpha * k[t] + K[t] @ (S[t] - S_ref[t])
            cost += S[t] @ self.Q @ S[t] + U_new[t] @ self.R @ U_new[t]
            S[t + 1] = self.A @ S[t] + self.B @ U_new[t]
        return S, U_new, cost + S[M] @ self.P @ S[M], self._derivatives(S, U_new) if linearize else None

    def _derivatives(self, S, U):
        M, n, m = U.shape[0], S.shape[1], U.shape[1]
        rep = lambda X: np.repeat(X[None], M, axis=0)
        return (rep(self.A), rep(self.B), 2 * S[:M] @ self.Q, 2 * U @ self.R, rep(2 * self.Q),
                rep(2 * self.R), np.zeros((M, m, n)), 2 * self.P @ S[M], 2 * self.P)


@pytest.mark.parametrize('regularisation', ['state', 'control'])
@pytest.mark.parametrize('seed', range(3))
def test_ilqr_matches_riccati_gain(seed, regularisation):
    rng = np.random.default_rng(seed)
    n, m, M = 4, 2, 15
    A = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    Q = np.diag(rng.uniform(0.5, 2.0, n))
    R = np.diag(rng.uniform(0.1, 1.0, m))
    P = solve_discrete_are(A, B, Q, R)
    K_dare = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    problem = LinearQuadratic(A, B, Q, R, P)
    x0 = rng.normal(size=n)
    result = solve(problem, x0, np.zeros((M, m)), settings=ILQRSettings(max_iterations=3, reg_init=1e-8,
                                                                         reg_min=1e-8, regularisation=regularisation))
    np.testing.assert_allclose(result.K[0], K_dare, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.U[0], K_dare @ x0, rtol=1e-5, atol=1e-6)
    start = problem.rollout(x0, np.zeros((M, m)), np.zeros((M + 1, n)), np.zeros((M, m)), np.zeros((M, m, n)), 0.0)
    assert result.start_cost == pytest.approx(start[2])    # the warm start's cost and trajectory
    np.testing.assert_array_equal(result.start_S, start[0])
    assert result.cost == pytest.approx(x0 @ P @ x0, rel=1e-6)   # the infinite-horizon cost-to-go


def test_no_iteration_after_the_first_starts_past_the_deadline():
    problem, x0 = lq_problem()
    settings = ILQRSettings(max_iterations=5, tolerance=0.0, alphas=(0.5,))     # half steps: never converged
    assert solve(problem, x0, np.zeros((10, 2)), settings=settings).iterations == 5
    assert solve(problem, x0, np.zeros((10, 2)), settings=settings, deadline=0.0).iterations == 1


@pytest.mark.parametrize('deadline, iterations', [(1.5, 1), (2.0, 2), (2.5, 2), (3.0, 3), (100.0, 5)])
def test_an_iteration_starts_only_if_it_ends_before_the_deadline_at_the_last_pace(monkeypatch, deadline, iterations):
    ticks = iter(range(100))   # a clock read once per iteration, each taking 1 s
    monkeypatch.setattr(ilqr.time, 'perf_counter', lambda: float(next(ticks)))
    problem, x0 = lq_problem()
    settings = ILQRSettings(max_iterations=5, tolerance=0.0, alphas=(0.5,))
    assert solve(problem, x0, np.zeros((10, 2)), settings=settings, deadline=deadline).iterations == iterations


@pytest.mark.parametrize('field, value', [
    ('max_iterations', 0), ('max_iterations', 1.5), ('max_iterations', True),
    ('regularisation', 'diagonal'),
    ('longer_ratio', -1.0), ('longer_ratio', float('nan')),
    ('reg_factor', 1.0), ('reg_factor', 0.5), ('reg_factor', float('inf')),   # 1 and 0.5 hung `solve`
    ('alphas', ()), ('alphas', (1.0, -0.5)), ('alphas', (1.0, float('nan'))), ('alphas', 0.5),
    ('armijo', -1e-4), ('armijo', 1.0), ('tolerance', float('nan')), ('tolerance', -1.0),
    ('reg_init', float('nan')), ('reg_max', float('inf')), ('reg_min', 0.0), ('reg_init', 1e9),
])
def test_ilqr_rejects_bad_settings_naming_the_field(field, value):
    name = 'reg_init' if field.startswith('reg_') and field != 'reg_factor' else field
    with pytest.raises(ValueError, match=f'^{name}: must be'):
        ILQRSettings(**{field: value})


def test_ilqr_settings_hold_python_numbers():
    settings = ILQRSettings(max_iterations=np.int64(3), alphas=[np.float64(1.0), 0.5])
    assert type(settings.max_iterations) is int and settings.alphas == (1.0, 0.5) and hash(settings)


class Diverged(LinearQuadratic):
    """The LQ problem whose dynamics' derivatives are not finite, as along a horizon that diverged."""

    def rollout(self, s0, U, S_ref, k, K, alpha, linearize=False):
        S, U_new, cost, derivs = super().rollout(s0, U, S_ref, k, K, alpha, linearize)
        if derivs is not None:
            derivs = (np.full_like(derivs[0], np.nan), *derivs[1:])
        return S, U_new, cost, derivs


def test_a_non_finite_linearisation_is_a_value_error_naming_it():
    """numba's LinAlgError ('Array must not contain infs or NaNs') named neither the pass nor the arrays."""
    problem, x0 = lq_problem(Diverged)
    with pytest.raises(ValueError, match=r'^backward pass of iteration 1: non-finite F_s along the trajectory') \
            as info:
        solve(problem, x0, np.zeros((5, 2)))
    assert not isinstance(info.value, np.linalg.LinAlgError)


class Recording(LinearQuadratic):
    """The LQ problem, remembering the step size and linearisation request of every forward pass."""

    def __init__(self, *args):
        super().__init__(*args)
        self.trials = []

    def rollout(self, s0, U, S_ref, k, K, alpha, linearize=False):
        self.trials.append((alpha, linearize))
        return super().rollout(s0, U, S_ref, k, K, alpha, linearize)


def lq_problem(cls=LinearQuadratic):
    rng = np.random.default_rng(3)
    n, m = 3, 2
    A = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    return cls(A, B, np.eye(n), 0.1 * np.eye(m), np.eye(n)), rng.normal(size=n)


@pytest.mark.parametrize('first_alpha', [0, 3])
def test_line_search_starts_at_the_carried_step_size(first_alpha):
    problem, x0 = lq_problem(Recording)
    settings = ILQRSettings(max_iterations=2)
    result = solve(problem, x0, np.zeros((10, 2)), settings=settings, first_alpha=first_alpha)
    alpha = settings.alphas[first_alpha]
    longer = settings.alphas[max(first_alpha - 1, 0)]     # accepted at once: the next search starts one size longer
    # the initial pass linearises; each search's first trial does too, except in the last iteration
    assert problem.trials[:3] == [(0.0, True), (alpha, True), (longer, False)]
    assert result.accepted[0] == alpha


class Damped(Recording):
    """The LQ problem whose trial steps decrease the cost by only 0.3 of what was expected."""

    def rollout(self, s0, U, S_ref, k, K, alpha, linearize=False):
        S, U_new, cost, derivs = super().rollout(s0, U, S_ref, k, K, alpha, linearize)
        if alpha == 0.0:
            self.start = cost
            return S, U_new, cost, derivs
        return S, U_new, self.start + 0.3 * (cost - self.start), derivs


@pytest.mark.parametrize('longer_ratio, longer', [(0.5, False), (0.2, True)])
def test_a_step_that_fell_short_of_the_model_does_not_lengthen_the_next_search(longer_ratio, longer):
    problem, x0 = lq_problem(Damped)
    settings = ILQRSettings(max_iterations=2, longer_ratio=longer_ratio)
    solve(problem, x0, np.zeros((10, 2)), settings=settings, first_alpha=3)
    assert problem.trials[2][0] == settings.alphas[2 if longer else 3]


class FirstSizeCrosses(Recording):
    """The LQ problem claiming that its search's first step size would cross a kink."""

    def crosses_kink(self, S, D, alphas):
        assert D.shape == S.shape
        return np.arange(len(alphas)) == 0


def test_the_first_trial_clear_of_a_kink_is_the_linearised_one():
    problem, x0 = lq_problem(FirstSizeCrosses)
    settings = ILQRSettings(max_iterations=2, alphas=(1.0, 0.5))
    result = solve(problem, x0, np.zeros((10, 2)), settings=settings)
    # tried all the same (1 is accepted: the LQ model is exact), but not linearised there, so the
    # derivatives are computed again at the accepted trajectory
    assert problem.trials[:4] == [(0.0, True), (1.0, False), (0.0, True), (1.0, False)]
    assert result.accepted == [1.0, 1.0]


def test_an_accepted_later_trial_is_linearised_before_the_next_iteration():
    problem, x0 = lq_problem(Recording)
    settings = ILQRSettings(max_iterations=2, alphas=(10.0, 1.0))   # 10 overshoots an LQ problem
    result = solve(problem, x0, np.zeros((10, 2)), settings=settings)
    assert result.accepted[0] == 1.0
    assert problem.trials[:5] == [(0.0, True), (10.0, True), (1.0, False), (0.0, True), (1.0, False)]


def test_a_solve_at_an_optimum_stops_instead_of_regularising_every_iteration():
    """From the LQ optimum no step decreases the cost: before, each of the 10 iterations searched every
    step size and raised mu; now the first such iteration ends the solve, the plan unchanged."""
    problem, x0 = lq_problem()
    M, m = 8, 2
    optimum = solve(problem, x0, np.zeros((M, m)), settings=ILQRSettings(max_iterations=50, tolerance=0.0)).U
    result = solve(problem, x0, optimum, settings=ILQRSettings(max_iterations=10))
    assert (result.iterations, result.accepted) == (1, [0.0])
    np.testing.assert_array_equal(result.U, optimum)
