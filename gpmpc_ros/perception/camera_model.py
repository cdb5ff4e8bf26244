"""The camera model of a sensor_msgs/CameraInfo: undistortion and the paper's normalised coordinates."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np

from gpmpc_ros.core import camera

# distortion_model -> admissible numbers of coefficients (OpenCV's plumb_bob accepts 4, 5, 8, 12, 14)
DISTORTION_MODELS: dict[str, tuple[int, ...]] = {
    'plumb_bob': (4, 5, 8, 12, 14),
    'rational_polynomial': (8, 12, 14),
    'equidistant': (4,),
}
#: [px] plausible focal lengths fx, fy of K: 1 px is a field of view near 180° for any image, 1e5 px a
#: telephoto on an 8K sensor (1e300 gave a finite but wrong feature, 1e-300 non-finite ones)
FOCAL_RANGE = (1.0, 1e5)


def camera_info_fields(msg: Any) -> dict[str, Any]:
    """The `CameraModel.from_camera_info` arguments of a sensor_msgs/CameraInfo (rclpy's or rosbags')."""
    roi = msg.roi
    return {'k': tuple(msg.k), 'd': tuple(msg.d), 'distortion_model': msg.distortion_model, 'width': msg.width,
            'height': msg.height, 'binning_x': msg.binning_x, 'binning_y': msg.binning_y,
            'roi': (roi.x_offset, roi.y_offset, roi.width, roi.height)}


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics K (3x3, positive focal lengths [px]) and distortion of a camera, and how the pixels of
    its images map to the full-resolution pixels K is in (REP 104 binning and region of interest)."""

    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    binning: tuple[int, int] = (1, 1)   # (x, y) full-resolution pixels per image pixel
    offset: tuple[int, int] = (0, 0)    # (x, y) [full-resolution px] of the image's top-left pixel (roi)
    image_size: tuple[int, int] | None = None  # (width, height) [px] of its images; None = not known

    @classmethod
    def from_camera_info(cls, *, k: Sequence[float] | np.ndarray, d: Sequence[float] | np.ndarray,
                         distortion_model: str, width: int | None = None, height: int | None = None,
                         binning_x: int = 0, binning_y: int = 0,
                         roi: tuple[int, int, int, int] = (0, 0, 0, 0)) -> CameraModel:
        """Validated model from CameraInfo's `k` (9 values or 3x3), `d`, `distortion_model` and, if given,
        `width`, `height` (the full resolution [px]), `binning_x`, `binning_y` and `roi` (x_offset,
        y_offset, width, height [full-resolution px]).

        An empty or all-zero `d` means no distortion, whatever the model name. Binning 0 is 1 and an
        all-zero roi the full image (REP 104); the images are then the binned roi, `image_size`.

        Raises:
            ValueError: naming the field (k, d, distortion_model, binning or roi) that is invalid.
        """
        K = np.asarray(k, dtype=float)
        if K.size != 9:
            raise ValueError(f'camera_info: k must have 9 entries (3x3), got shape {K.shape}')
        K = K.reshape(3, 3)
        if not np.all(np.isfinite(K)):
            raise ValueError(f'camera_info: k has non-finite entries: {K.ravel().tolist()}')
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f'camera_info: k focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}')
        if not all(FOCAL_RANGE[0] <= f <= FOCAL_RANGE[1] for f in (K[0, 0], K[1, 1])):
            raise ValueError(f'camera_info: k focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} px implausible, expected '
                             f'both in [{FOCAL_RANGE[0]:g}, {FOCAL_RANGE[1]:g}] px')
        if width is not None and height is not None and not (0 <= K[0, 2] <= width and 0 <= K[1, 2] <= height):
            raise ValueError(f'camera_info: k principal point cx={K[0, 2]:g}, cy={K[1, 2]:g} px outside the '
                             f'{width}x{height} image, expected cx in [0, {width}] and cy in [0, {height}] px')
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
        binning = (max(int(binning_x), 1), max(int(binning_y), 1))
        x_offset, y_offset, roi_width, roi_height = (int(v) for v in roi)
        image_size = None
        if width is not None and height is not None:
            if not (width > 0 and height > 0):
                raise ValueError(f'camera_info: width and height must be > 0, got {width}x{height}')
            if not any((x_offset, y_offset, roi_width, roi_height)):   # all zero: the full image
                roi_width, roi_height = width, height
            if not (0 < roi_width and 0 < roi_height and x_offset + roi_width <= width
                    and y_offset + roi_height <= height):
                raise ValueError(f'camera_info: roi (x_offset {x_offset}, y_offset {y_offset}, width {roi_width}, '
                                 f'height {roi_height}) px not inside the {width}x{height} image')
            image_size = (roi_width // binning[0], roi_height // binning[1])
            if 0 in image_size:
                raise ValueError(f'camera_info: binning_x {binning[0]}, binning_y {binning[1]} leave no pixel of '
                                 f'the {roi_width}x{roi_height} px roi')
        K.setflags(write=False)
        D.setflags(write=False)
        return cls(K=K, D=D, distortion_model=distortion_model, binning=binning, offset=(x_offset, y_offset),
                   image_size=image_size)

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

    def full_resolution(self, pixels: np.ndarray) -> np.ndarray:
        """Full-resolution (K's) pixel coordinates of (..., 2) image pixels: u_full = u · binning_x + x_offset,
        the same for v (REP 104, image_geometry's convention)."""
        return np.asarray(pixels, dtype=float) * self.binning + np.asarray(self.offset, dtype=float)

    def to_normalised(self, pixels: np.ndarray) -> np.ndarray:
        """Paper-convention normalised coordinates (x left, y up) of raw (distorted) image pixels."""
        return camera.pixels_to_normalised(self.undistort(self.full_resolution(pixels)), *self.intrinsics)
