"""ADM of eqs. (33)-(42): values against direct formulas, F_s and F_u against finite differences."""
import numpy as np
import pytest

from gpmpc_ros.core.adm import COMPLETE, PAPER, VARIANCE_FLOOR, covariance, initial_state, propagate
from gpmpc_ros.core.costs import N_ADM
from gpmpc_ros.core.gp import ResidualGP, posterior
from gpmpc_ros.core.nominal import lag_map, nominal_jacobian, nominal_step

T, Y_C = 0.05, 0.2
NOISE = np.full(5, 1e-3)
EYE = np.eye(7)


@pytest.fixture(scope='module')
def gp():
    rng = np.random.default_rng(0)
    model = ResidualGP(budget=40, lengthscales=0.5, signal_var=1e-2)
    for _ in range(40):
        z = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.5, 0.5, 2)])
        model.add(z, 0.1 * np.tanh(z[:5] + z[[5, 6, 5, 6, 5]]))
    return model


def state_with_covariance(rng):
    s = initial_state(np.array([0.3, 0.15, 0.2, 0.1, -0.05]))
    L = np.tril(rng.normal(scale=0.03, size=(5, 5)))
    L[np.diag_indices(5)] = np.abs(L[np.diag_indices(5)]) + 0.01
    s[5:] = L.T.reshape(-1)
    return s


@pytest.mark.parametrize('form', [PAPER, COMPLETE])
def test_propagate_matches_eqs_34_and_39(gp, form):
    rng = np.random.default_rng(1)
    s, u = state_with_covariance(rng), np.array([0.3, -0.2])
    s_next, _, _ = propagate(s, u, T, Y_C, EYE, NOISE, gp.kernel_arrays(), True, form, False)
    z = np.concatenate([s[:5], u])
    mean, dmean, _, var, _ = posterior(z, *gp.kernel_arrays(), 1)
    np.testing.assert_allclose(s_next[:5], nominal_step(s[:5], u, T, Y_C) + mean, atol=1e-12)   # (34)
    J = nominal_jacobian(s[:5], u, T, Y_C)[:, :5] + (dmean[:, :5] if form == COMPLETE else 0.0)
    expected = J @ covariance(s) @ J.T + np.diag(var + NOISE + VARIANCE_FLOOR)                   # (39)
    np.testing.assert_allclose(covariance(s_next), expected, atol=1e-12)
    L = s_next[5:].reshape(5, 5).T
    np.testing.assert_allclose(L, np.tril(L))                                                   # (42)


@pytest.mark.parametrize('gain', [(1.0, 1.0), (0.5, 0.7)])
@pytest.mark.parametrize('form', [PAPER, COMPLETE])
@pytest.mark.parametrize('zero_cov', [False, True])
def test_jacobians_against_finite_differences(gp, form, zero_cov, gain):
    LAG = lag_map(np.array(gain))
    rng = np.random.default_rng(2)
    s = initial_state(np.array([0.3, 0.15, 0.2, 0.1, -0.05])) if zero_cov else state_with_covariance(rng)
    u = np.array([0.3, -0.2])
    arrays = gp.kernel_arrays()
    f = lambda s_, u_: propagate(s_, u_, T, Y_C, LAG, NOISE, arrays, True, form, False)[0]
    _, F_s, F_u = propagate(s, u, T, Y_C, LAG, NOISE, arrays, True, form, True)
    eps = 1e-6
    fd_s = np.array([(f(s + eps * e, u) - f(s - eps * e, u)) / (2 * eps) for e in np.eye(N_ADM)]).T
    fd_u = np.array([(f(s, u + eps * e) - f(s, u - eps * e)) / (2 * eps) for e in np.eye(2)]).T
    lower = [5 + 5 * j + i for j in range(5) for i in range(5) if i >= j]   # the structurally used entries
    cols = list(range(5)) + lower
    np.testing.assert_allclose(F_s[:, cols], fd_s[:, cols], atol=2e-6)
    upper = sorted(set(range(5, N_ADM)) - set(lower))        # structural zeros of vec(L): never perturbed
    assert not F_s[:, upper].any() and not F_s[upper].any()
    np.testing.assert_allclose(F_u, fd_u, atol=2e-6)


def test_without_gp_is_the_nominal_model_with_zero_covariance(gp):
    s, u = initial_state(np.array([0.5, 0.1, 0.0, 0.0, 0.0])), np.array([0.5, 0.1])
    s_next, F_s, F_u = propagate(s, u, T, Y_C, EYE, NOISE, gp.kernel_arrays(), False, PAPER, True)
    np.testing.assert_allclose(s_next[:5], nominal_step(s[:5], u, T, Y_C))
    assert not s_next[5:].any() and not F_s[5:].any()
    np.testing.assert_allclose(F_u[:5], nominal_jacobian(s[:5], u, T, Y_C)[:, 5:])


def test_a_vanishing_gp_variance_still_has_a_cholesky_factor():
    """Near its data a GP with learned, tiny noise predicts a latent variance of ~0."""
    model = ResidualGP(budget=5, noise_var=1e-8, signal_var=1e-8)
    z = np.array([0.3, 0.15, 0.2, 0.0, 0.0, 0.0, 0.0])
    for _ in range(5):
        model.add(z, np.zeros(5))
    s_next, _, _ = propagate(initial_state(z[:5]), z[5:], T, Y_C, EYE, np.zeros(5), model.kernel_arrays(),
                             True, PAPER, True)
    assert np.all(np.isfinite(s_next))
