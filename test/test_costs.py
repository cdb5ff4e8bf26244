"""Costs of the DMPC problem: values against direct formulas, derivatives against finite differences."""
import numpy as np
import pytest

from gpmpc_ros.core.adm import covariance
from gpmpc_ros.core.costs import (EXACT, GAUSS_NEWTON, N_ADM, stage_cost, stage_cost_derivatives, terminal_cost,
                                  terminal_cost_derivatives, terminal_weight, visibility_barrier,
                                  visibility_barrier_derivatives)

Q = np.diag([1.0, 3.0, 0.5, 0.0, 0.0])
R = np.diag([0.01, 0.01])
O_STAR = np.array([-0.5, 0.35, np.pi / 6, 0.0, 0.0])
BOX_LO = np.array([-0.58, 0.0])
BOX_HI = np.array([0.58, 0.38])


def random_state(rng, mu=None, scale=0.05):
    L = np.tril(rng.normal(scale=scale, size=(5, 5)))
    s = np.zeros(N_ADM)
    s[:5] = rng.normal(scale=0.3, size=5) if mu is None else mu
    s[5:] = L.T.reshape(-1)          # column-major vec(L)
    return s


def fd_gradient(f, x, eps=1e-6):
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)])


def fd_jacobian(f, x, eps=1e-6):
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)]).T


@pytest.mark.parametrize('seed', range(4))
def test_stage_cost_matches_expectation_and_derivatives(seed):
    rng = np.random.default_rng(seed)
    s, u = random_state(rng), rng.normal(size=2)
    e = s[:5] - O_STAR
    expected = e @ Q @ e + np.trace(covariance(s) @ Q) + u @ R @ u       # eq. (29)
    assert stage_cost(s, u, O_STAR, Q, R) == pytest.approx(expected, rel=1e-12)
    l_s, l_u, l_ss, l_uu = stage_cost_derivatives(s, u, O_STAR, Q, R)
    np.testing.assert_allclose(l_s, fd_gradient(lambda x: stage_cost(x, u, O_STAR, Q, R), s), atol=1e-7)
    np.testing.assert_allclose(l_u, fd_gradient(lambda x: stage_cost(s, x, O_STAR, Q, R), u), atol=1e-7)
    np.testing.assert_allclose(l_ss, fd_jacobian(lambda x: stage_cost_derivatives(x, u, O_STAR, Q, R)[0], s),
                               atol=1e-6)
    np.testing.assert_allclose(l_uu, 2 * R)


@pytest.mark.parametrize('lam', [1.0, 0.0])
@pytest.mark.parametrize('seed', range(3))
def test_terminal_cost_value_gradient_hessian(seed, lam):
    rng = np.random.default_rng(10 + seed)
    s = random_state(rng, mu=O_STAR + rng.normal(scale=0.05, size=5))
    eta, alpha = 1.0, 1e-3
    e = s[:5] - O_STAR
    d2 = e @ Q @ e
    B = terminal_weight(s[:5], O_STAR, Q, eta, lam, alpha)
    expected = eta * d2 + lam * np.log(d2 + alpha) + np.trace(covariance(s) @ B)    # eq. (30)
    f = lambda x: terminal_cost(x, O_STAR, Q, eta, lam, alpha)
    assert f(s) == pytest.approx(expected, rel=1e-12)
    grad, hess = terminal_cost_derivatives(s, O_STAR, Q, eta, lam, alpha)
    np.testing.assert_allclose(grad, fd_gradient(f, s, 1e-7), rtol=1e-5, atol=1e-6)
    fd_h = fd_jacobian(lambda x: terminal_cost_derivatives(x, O_STAR, Q, eta, lam, alpha)[0], s, 1e-7)
    np.testing.assert_allclose(hess, fd_h, rtol=1e-4, atol=1e-4 * np.abs(fd_h).max())
    np.testing.assert_allclose(hess, hess.T)


def test_terminal_weight_is_half_the_hessian_of_the_mean_cost():
    mu = O_STAR + np.array([0.02, -0.01, 0.03, 0.0, 0.0])
    f = lambda m: (lambda e: e @ Q @ e + np.log(e @ Q @ e + 1e-3))(m - O_STAR)
    H = fd_jacobian(lambda m: fd_gradient(f, m, 1e-5), mu, 1e-5)
    np.testing.assert_allclose(2 * terminal_weight(mu, O_STAR, Q, 1.0, 1.0, 1e-3), H, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize('mu_xy, active', [((0.0, 0.2), False), ((0.62, 0.2), True), ((0.0, -0.03), True),
                                            ((-0.6, 0.4), True)])
def test_visibility_barrier(mu_xy, active):
    rng = np.random.default_rng(3)
    mu = np.array([mu_xy[0], mu_xy[1], 0.1, 0.0, 0.0])
    s = random_state(rng, mu=mu, scale=0.01)
    q = 2.0
    sd = q * np.sqrt(np.diag(covariance(s))[:2])
    expected = sum(100 * max(0.0, mu[i] + sd[i] - BOX_HI[i]) + 100 * max(0.0, BOX_LO[i] - mu[i] + sd[i])
                   for i in range(2))
    f = lambda x: visibility_barrier(x, BOX_LO, BOX_HI, 100.0, 100.0, q)
    assert f(s) == pytest.approx(expected)
    assert (f(s) > 0) == active
    _check_barrier_derivatives(s, f, q, 0.0)


def _softplus_barrier(s, q, width):
    """The barrier with each ramp max(0, g) replaced by width log(1 + e^(g/width)), directly."""
    sd = q * np.sqrt(np.diag(covariance(s))[:2])
    g = [s[i] + sd[i] - BOX_HI[i] for i in range(2)] + [BOX_LO[i] - s[i] + sd[i] for i in range(2)]
    return sum(100 * width * np.logaddexp(0.0, v / width) for v in g)


@pytest.mark.parametrize('margin', [-0.03, -0.002, 0.0, 0.001, 0.02])
def test_barrier_model_width_gives_the_derivatives_of_a_softplus_ramp(margin):
    """The solver's model of the barrier near its kink: derivatives of the softplus of that width."""
    rng = np.random.default_rng(5)
    s = random_state(rng, mu=np.array([0.0, 0.2, 0.1, 0.0, 0.0]), scale=0.01)
    q, width = 2.0, 1e-3
    sd = q * np.sqrt(np.diag(covariance(s))[:2])
    s[0] = BOX_HI[0] - sd[0] + margin                 # the upper x side at the given margin
    _check_barrier_derivatives(s, lambda x: _softplus_barrier(x, q, width), q, width)
    grad, hess = visibility_barrier_derivatives(s, BOX_LO, BOX_HI, 100.0, 100.0, q, width)
    assert hess[0, 0] > 0.0                           # curvature at the kink, on either side of it


def _check_barrier_derivatives(s, f, q, width):
    grad, hess = visibility_barrier_derivatives(s, BOX_LO, BOX_HI, 100.0, 100.0, q, width)
    np.testing.assert_allclose(grad, fd_gradient(f, s, 1e-8), atol=1e-4)
    fd_h = fd_jacobian(lambda x: visibility_barrier_derivatives(x, BOX_LO, BOX_HI, 100.0, 100.0, q, width)[0], s, 1e-8)
    np.testing.assert_allclose(hess, fd_h, rtol=1e-4, atol=1e-2)


def test_barrier_tightening_uses_standard_deviations():
    """Erratum 6: mu + q sqrt(Sigma_ii) crosses the bound, not mu + 2 Sigma_ii."""
    s = np.zeros(N_ADM)
    s[:5] = [0.50, 0.2, 0, 0, 0]
    s[5] = 0.05                       # L[0,0]: std of x_i = 0.05, variance 0.0025
    f = visibility_barrier(s, BOX_LO, BOX_HI, 100.0, 100.0, 2.0)
    assert f == pytest.approx(100 * (0.50 + 2 * 0.05 - 0.58))


def test_gauss_newton_terminal_curvature_is_psd_with_the_exact_gradient():
    rng = np.random.default_rng(7)
    s = random_state(rng, mu=O_STAR + 1e-3, scale=0.01)
    g_exact, H_exact = terminal_cost_derivatives(s, O_STAR, Q, 1.0, 1.0, 1e-3, EXACT)
    g_gn, H_gn = terminal_cost_derivatives(s, O_STAR, Q, 1.0, 1.0, 1e-3, GAUSS_NEWTON)
    np.testing.assert_allclose(g_gn, g_exact)
    assert np.linalg.eigvalsh(H_exact).min() < 0            # near the target the exact one is indefinite
    assert np.linalg.eigvalsh(H_gn).min() >= -1e-9
