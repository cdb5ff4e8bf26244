"""Nominal model (eq. 11): the interaction matrix of eq. (4) and analytic derivatives."""
import numpy as np
import pytest

from gpmpc_ros.core.camera import interaction_matrix, normalised_to_pixels, pixels_to_normalised, project
from gpmpc_ros.core.nominal import lag_map, nominal_hessian, nominal_jacobian, nominal_step

T, Y_C = 0.05, 0.2


def fd(f, x, eps=1e-6):
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)]).T


@pytest.mark.parametrize('z', [np.array([0.3, 0.2, 0.1, 0.2, 0.1, 0.4, -0.2]),
                               np.array([-0.5, 0.35, 0.5, 0.0, 0.0, -1.0, 0.5]),
                               np.zeros(7)])
def test_jacobian_and_hessian_against_finite_differences(z):
    f = lambda q: nominal_step(q[:5].copy(), q[5:].copy(), T, Y_C)
    J = lambda q: nominal_jacobian(q[:5].copy(), q[5:].copy(), T, Y_C)
    np.testing.assert_allclose(J(z), fd(f, z), atol=1e-9)
    H = nominal_hessian(z[:5].copy(), z[5:].copy(), T, Y_C)
    np.testing.assert_allclose(H, np.stack([fd(lambda q, i=i: J(q)[i], z) for i in range(5)]), atol=1e-8)


def test_nominal_step_is_an_euler_step_of_eq_6():
    o, u = np.array([0.3, 0.2, 0.1, 9.0, 9.0]), np.array([0.4, -0.2])
    L = interaction_matrix(o[0], o[1], Y_C)
    expected = np.concatenate([o[:2] + T * L @ u, [o[2] + T * u[1]], u])
    np.testing.assert_allclose(nominal_step(o, u, T, Y_C), expected)


@pytest.mark.parametrize('v, w', [(0.3, 0.0), (0.0, 0.2), (-0.2, 0.3)])
@pytest.mark.parametrize('x, y', [(0.3, 0.15), (-0.4, 0.3), (0.0, 0.1)])
def test_interaction_matrix_against_moving_3d_point(x, y, v, w):
    """DESIGN.md §2: move a 3-D point through the camera's motion and compare with eq. (4)."""
    Z = Y_C / y
    P = np.array([x * Z, Y_C, Z])                   # camera frame: left, up, forward
    dt = 1e-6
    # The camera advances v dt along its z axis and yaws w dt to the left (about its up axis).
    c, s = np.cos(w * dt), np.sin(w * dt)
    moved = P - np.array([0.0, 0.0, v * dt])
    rotated = np.array([c * moved[0] - s * moved[2], moved[1], s * moved[0] + c * moved[2]])
    xy_dot = (project(rotated) - project(P)) / dt
    np.testing.assert_allclose(xy_dot, interaction_matrix(x, y, Y_C) @ [v, w], rtol=1e-4, atol=1e-6)


def test_pixels_and_normalised_coordinates_round_trip_in_the_paper_convention():
    fx, fy, cx, cy = 607.5, 606.2, 325.5, 243.8
    xy = pixels_to_normalised(np.array([[0.0, 0.0], [cx, cy]]), fx, fy, cx, cy)
    assert xy[0, 0] > 0 and xy[0, 1] > 0                       # top-left pixel: left and up
    np.testing.assert_allclose(xy[1], 0.0)
    np.testing.assert_allclose(normalised_to_pixels(xy, fx, fy, cx, cy), [[0.0, 0.0], [cx, cy]])


def test_lag_map_applies_the_eq64_velocity():
    o, u = np.array([0.3, 0.2, 0.1, 0.4, -0.2]), np.array([0.0, 0.2])
    z = lag_map(np.array([0.5, 0.25])) @ np.concatenate([o, u])
    np.testing.assert_allclose(z[5:], [0.4 + 0.5 * (0.0 - 0.4), -0.2 + 0.25 * (0.2 + 0.2)])
    np.testing.assert_allclose(lag_map(np.ones(2)), np.eye(7))
    with pytest.raises(ValueError, match='nominal_lag_gain'):
        lag_map(np.array([0.0, 1.0]))
