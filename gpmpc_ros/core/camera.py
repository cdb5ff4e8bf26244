"""Camera and interaction model (paper eqs. 2-6) in the DESIGN.md axis convention.

Normalised image axes point left (x) and up (y), the camera's z axis forward: the paper's negative
focal lengths. A feature at camera coordinates (X, Y, Z) in that frame images at (X/Z, Y/Z) (eq. 2).
The feature sits at a constant height `y_c` above the optical axis, so its depth is `y_c / y` (eq. 4).
"""
from __future__ import annotations

import numpy as np


def project(points_camera: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (x, y) of camera-frame points (eq. 2).

    Args:
        points_camera: (..., 3) points (left, up, forward) [m], forward > 0.

    Returns:
        (..., 2) normalised coordinates.
    """
    p = np.asarray(points_camera, dtype=float)
    return p[..., :2] / p[..., 2:3]


def interaction_matrix(x: float, y: float, y_c: float) -> np.ndarray:
    """2x2 matrix mapping (v, w) to (x_dot, y_dot) for a feature at height `y_c` (eq. 4).

    v is the forward speed [m/s], w the counter-clockwise yaw rate [rad/s] (REP-103 angular.z). The model
    in matrix form: `nominal.nominal_step` writes eq. (11) out entry by entry (in a compiled kernel), and the
    tests hold both to a moving 3-D point and to the plant.
    """
    return np.array([[x * y / y_c, -(1.0 + x * x)],
                     [y * y / y_c, -x * y]])


def pixels_to_normalised(pixels: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Paper-convention normalised coordinates of undistorted pixels, for positive focal lengths.

    `x_i = -(u - cx)/fx`, `y_i = -(v - cy)/fy` (DESIGN.md §2): pixel u grows right and v down.
    """
    uv = np.asarray(pixels, dtype=float)
    return np.stack([-(uv[..., 0] - cx) / fx, -(uv[..., 1] - cy) / fy], axis=-1)


def normalised_to_pixels(normalised: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Inverse of `pixels_to_normalised` (distortion-free)."""
    xy = np.asarray(normalised, dtype=float)
    return np.stack([cx - fx * xy[..., 0], cy - fy * xy[..., 1]], axis=-1)
