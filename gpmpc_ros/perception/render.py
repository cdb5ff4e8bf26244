"""Camera images of a real tag36h11 marker placed in 3-D, for the simulated robot.

The marker is OpenCV's DICT_APRILTAG_36h11 bitmap with a white quiet border, warped by the
homography that maps its black square onto the pinhole projection of the tag's four corners.
"""
from __future__ import annotations

import cv2
import numpy as np

from gpmpc_ros.core import camera

# The paper's D435 intrinsics (Section 5) with positive focal lengths, as a CameraInfo carries them.
PAPER_INTRINSICS = {'fx': 607.5, 'fy': 606.2, 'cx': 325.5, 'cy': 243.8}  # [px]

TAG_CELLS = 8    # tag36h11: 6x6 data cells inside a one-cell black border; `size` spans these
QUIET_CELLS = 1  # white border outside the black square, which the detector needs
_MAX_CELL_PX = 64

# The detector reports an OpenCV-generated marker's corners in the bitmap order top-right,
# top-left, bottom-left, bottom-right (counter-clockwise on screen; test_render checks it).
_BITMAP_CORNERS = np.array([[1, 0], [0, 0], [0, 1], [1, 1]], dtype=float)


def tag_corners(centre: np.ndarray, *, size: float, facing: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The four corners of a square tag, in the order `TagDetector` reports them.

    Args:
        centre: (3,) the tag's centre [m], in any right-handed frame.
        size: side of the black square [m].
        facing: (3,) direction the printed face points to (towards the camera that sees it).
        up: (3,) direction of the top of the tag's bitmap; only its part orthogonal to `facing` counts.

    Returns:
        (4, 3) corners [m]: the bitmap's top-right, top-left, bottom-left and bottom-right, as seen
        from the front.
    """
    if not size > 0:
        raise ValueError(f'size: must be > 0 m, got {size}')
    facing = np.asarray(facing, dtype=float)
    right = np.cross(up, facing)
    if np.linalg.norm(facing) == 0 or np.linalg.norm(right) < 1e-9 * np.linalg.norm(facing):
        raise ValueError(f'up: {up} must not be parallel to facing {facing.tolist()}')
    right /= np.linalg.norm(right)
    top = np.cross(facing, right)
    top /= np.linalg.norm(top)
    half = 0.5 * size
    signs = 2.0 * _BITMAP_CORNERS - 1.0  # bitmap x right, y down -> (+-right, -+top)
    return np.asarray(centre, dtype=float) + half * (signs[:, :1] * right - signs[:, 1:] * top)


class TagRenderer:
    """Renders 8-bit RGB images of one tag36h11 marker seen by a distortion-free pinhole camera."""

    def __init__(self, *, fx: float, fy: float, cx: float, cy: float, width: int = 640, height: int = 480,
                 tag_id: int = 0, wall: int = 150, floor: int = 100, noise_std: float = 0.0,
                 seed: int = 0) -> None:
        """Camera intrinsics [px], image size [px], the marker id and the scene.

        Args:
            wall, floor: grey levels above and below the horizon (the row of the optical axis).
            noise_std: standard deviation of additive per-frame pixel noise [grey levels].
            seed: of the noise.
        """
        if not (fx > 0 and fy > 0):
            raise ValueError(f'fx, fy: focal lengths must be > 0 px, got {fx}, {fy}')
        if width <= 0 or height <= 0:
            raise ValueError(f'width, height: must be > 0 px, got {width}x{height}')
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        if not 0 <= tag_id < dictionary.bytesList.shape[0]:
            raise ValueError(f'tag_id: {tag_id} not in tag36h11 (0..{dictionary.bytesList.shape[0] - 1})')
        if noise_std < 0:
            raise ValueError(f'noise_std: must be >= 0, got {noise_std}')
        self.intrinsics = (float(fx), float(fy), float(cx), float(cy))
        self.size = (int(width), int(height))
        self._bitmap = cv2.aruco.generateImageMarker(dictionary, tag_id, TAG_CELLS, borderBits=1)
        self._markers: dict[int, np.ndarray] = {}
        horizon = int(np.clip(round(cy), 0, height))
        self._background = np.full((height, width), floor, dtype=np.uint8)
        self._background[:horizon] = wall
        self._rng = np.random.default_rng(seed)
        # One noise field twice the image size, cropped at a random offset per frame: drawing
        # 640x480 fresh normals would cost more than the whole render budget.
        self._noise = (self._rng.normal(0.0, noise_std, (2 * height, 2 * width)).astype(np.int16)
                       if noise_std > 0 else None)

    def _marker(self, cell_px: int) -> np.ndarray:
        """The marker with its quiet border at `cell_px` pixels per cell, cached."""
        if cell_px not in self._markers:
            square = cv2.resize(self._bitmap, (TAG_CELLS * cell_px,) * 2, interpolation=cv2.INTER_NEAREST)
            border = QUIET_CELLS * cell_px
            self._markers[cell_px] = cv2.copyMakeBorder(square, border, border, border, border,
                                                        cv2.BORDER_CONSTANT, value=255)
        return self._markers[cell_px]

    def render(self, corners_camera: np.ndarray) -> np.ndarray:
        """(height, width, 3) uint8 RGB image of the tag with `corners_camera` (`tag_corners` order).

        Args:
            corners_camera: (4, 3) corners in the camera frame (x left, y up, z forward) [m], z > 0.
        """
        corners_camera = np.asarray(corners_camera, dtype=float)
        if corners_camera.shape != (4, 3) or not np.all(np.isfinite(corners_camera)):
            raise ValueError(f'corners_camera: expected finite (4, 3) points, got shape {corners_camera.shape}')
        if np.any(corners_camera[:, 2] <= 0):
            raise ValueError(f'corners_camera: every z must be > 0 m, got {corners_camera[:, 2].tolist()}')
        width, height = self.size
        pixels = camera.normalised_to_pixels(camera.project(corners_camera), *self.intrinsics)
        frame = self._background.copy()
        # Source cells no larger than the smallest projected cell: the warp then only magnifies,
        # where bilinear interpolation does not alias.
        shortest_edge = np.min(np.linalg.norm(pixels - np.roll(pixels, 1, axis=0), axis=1))
        cell_px = int(np.clip(shortest_edge // TAG_CELLS, 1, _MAX_CELL_PX))
        marker = self._marker(cell_px)
        # Continuous coordinates of the black square in the source, pixel centres at integers.
        square = (QUIET_CELLS + TAG_CELLS * _BITMAP_CORNERS) * cell_px - 0.5
        homography = cv2.getPerspectiveTransform(square.astype(np.float32), pixels.astype(np.float32))
        outline = np.array([[-0.5, -0.5], [marker.shape[1] - 0.5, -0.5],
                            [marker.shape[1] - 0.5, marker.shape[0] - 0.5], [-0.5, marker.shape[0] - 0.5]])
        footprint = cv2.perspectiveTransform(outline.reshape(1, 4, 2), homography)[0]
        x0, y0 = np.maximum(np.floor(footprint.min(axis=0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(footprint.max(axis=0)).astype(int) + 2, (width, height))
        if x0 < x1 and y0 < y1:
            # Warp only the tag's bounding box: most of the frame is background.
            shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            frame[y0:y1, x0:x1] = cv2.warpPerspective(
                marker, shift @ homography, (int(x1 - x0), int(y1 - y0)), dst=frame[y0:y1, x0:x1].copy(),
                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        if self._noise is not None:
            dy, dx = self._rng.integers(0, height), self._rng.integers(0, width)
            frame = cv2.add(frame, self._noise[dy:dy + height, dx:dx + width], dtype=cv2.CV_8U)
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
