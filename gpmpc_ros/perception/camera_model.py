"""The camera model of a sensor_msgs/CameraInfo: undistortion and the paper's normalised coordinates."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from gpmpc_ros.core import camera

# distortion_model -> admissible numbers of coefficients (OpenCV's plumb_bob accepts 4, 5, 8, 12, 14)
DISTORTION_MODELS: dict[str, tuple[int, ...]] = {
    'plumb_bob': (4, 5, 8, 12, 14),
    'rational_polynomial': (8, 12, 14),
    'equidistant': (4,),
}


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics K (3x3, positive focal lengths [px]) and distortion of a camera."""

    K: np.ndarray
    D: np.ndarray
    distortion_model: str

    @classmethod
    def from_camera_info(cls, *, k: Sequence[float] | np.ndarray, d: Sequence[float] | np.ndarray,
                         distortion_model: str) -> CameraModel:
        """Validated model from CameraInfo's `k` (9 values or 3x3), `d` and `distortion_model`.

        An empty or all-zero `d` means no distortion, whatever the model name.

        Raises:
            ValueError: naming the field (k, d or distortion_model) that is invalid.
        """
        K = np.asarray(k, dtype=float)
        if K.size != 9:
            raise ValueError(f'camera_info: k must have 9 entries (3x3), got shape {K.shape}')
        K = K.reshape(3, 3)
        if not np.all(np.isfinite(K)):
            raise ValueError(f'camera_info: k has non-finite entries: {K.ravel().tolist()}')
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f'camera_info: k focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}')
        if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            # the paper's normalisation (DESIGN.md §2) has no skew term
            raise ValueError(f'camera_info: k must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}')
        D = np.asarray(d, dtype=float).ravel()
        if not np.all(np.isfinite(D)):
            raise ValueError(f'camera_info: d has non-finite entries: {D.tolist()}')
        if not np.any(D):
            D = np.zeros(0)
        elif distortion_model not in DISTORTION_MODELS:
            raise ValueError(f'camera_info: distortion_model {distortion_model!r} not supported '
                             f'(expected one of {", ".join(DISTORTION_MODELS)})')
        elif D.size not in DISTORTION_MODELS[distortion_model]:
            raise ValueError(f'camera_info: d has {D.size} coefficients, {distortion_model} takes '
                             f'{" or ".join(map(str, DISTORTION_MODELS[distortion_model]))}')
        K.setflags(write=False)
        D.setflags(write=False)
        return cls(K=K, D=D, distortion_model=distortion_model)

    @classmethod
    def pinhole(cls, *, fx: float, fy: float, cx: float, cy: float) -> CameraModel:
        """Distortion-free model with the given intrinsics [px]."""
        return cls.from_camera_info(k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], d=[],
                                    distortion_model='plumb_bob')

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) [px]."""
        return float(self.K[0, 0]), float(self.K[1, 1]), float(self.K[0, 2]), float(self.K[1, 2])

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted (..., 2) pixel coordinates (OpenCV convention: pixel centres at integers)."""
        uv = np.asarray(pixels, dtype=float)
        if self.D.size == 0:
            return uv
        points = uv.reshape(-1, 1, 2)
        if self.distortion_model == 'equidistant':
            undistorted = cv2.fisheye.undistortPoints(points, self.K, self.D, P=self.K)
        else:
            undistorted = cv2.undistortPoints(points, self.K, self.D, P=self.K)
        return undistorted.reshape(uv.shape)

    def to_normalised(self, pixels: np.ndarray) -> np.ndarray:
        """Paper-convention normalised coordinates (x left, y up) of raw (distorted) pixels."""
        return camera.pixels_to_normalised(self.undistort(pixels), *self.intrinsics)
