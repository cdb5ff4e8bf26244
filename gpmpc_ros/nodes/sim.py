"""The simulated robot without ROS: the core plant, a tag36h11 marker around its feature point, a camera."""
from __future__ import annotations

import numpy as np

from gpmpc_ros.core import camera
from gpmpc_ros.core.plant import Plant, PlantConfig
from gpmpc_ros.perception.render import TagRenderer, tag_corners


def check_in_image(name: str, points: np.ndarray, *, intrinsics: tuple[float, float, float, float],
                   width: int, height: int) -> None:
    """A ValueError naming `name` unless each normalised point [x_i, y_i] of `points` (N, 2) images inside
    the width × height [px] image of the pinhole `intrinsics` (fx, fy, cx, cy) [px], ahead of the camera.

    A start outside it (x_i = 5 was taken) leaves the robot at rest for good: no feature, no command.
    y_i > 0 is the feature ahead (it stands y_c above the optical axis).
    """
    fx, fy, cx, cy = intrinsics
    x_range = ((cx - (width - 1)) / fx, cx / fx)   # x_i is left, u right
    y_range = (max((cy - (height - 1)) / fy, 0.0), cy / fy)
    xy = np.asarray(points, dtype=float).reshape(-1, 2)
    inside = ((xy[:, 0] >= x_range[0]) & (xy[:, 0] <= x_range[1]) & (xy[:, 1] > 0.0)
              & (xy[:, 1] >= y_range[0]) & (xy[:, 1] <= y_range[1]))   # also NaN
    if not np.all(inside):
        raise ValueError(f'parameter {name}: point(s) {xy[~inside].tolist()} outside the {width}x{height} image, '
                         f'expected x_i in [{x_range[0]:.4g}, {x_range[1]:.4g}] and y_i in '
                         f'{"(" if y_range[0] == 0.0 else "["}{y_range[0]:.4g}, {y_range[1]:.4g}] '
                         '(ahead of the camera)')


class SimRobot:
    """A `Plant` whose feature point is the centre of an upright tag, imaged by a pinhole camera.

    The tag stands at the feature point facing world −X, i.e. square-on to a camera at heading 0
    (the experiment's target heading θ* = 0).
    """

    def __init__(self, config: PlantConfig, o0: np.ndarray, *, tag_size: float, tag_id: int,
                 intrinsics: tuple[float, float, float, float], width: int = 640, height: int = 480,
                 noise_std: float = 0.0, seed: int = 0) -> None:
        """Args:
            config, o0: the plant and its initial state [x, y, θ, v, w] (paper convention).
            tag_size: side of the tag's black square [m].
            tag_id: tag36h11 id rendered.
            intrinsics: (fx, fy, cx, cy) [px], positive focal lengths.
            width, height: image size [px].
            noise_std: pixel noise [grey levels].
            seed: of plant and pixel noise.
        """
        self.intrinsics = tuple(float(v) for v in intrinsics)
        self.size = (int(width), int(height))
        self._config, self._tag_size, self._seed = config, tag_size, seed
        self.restart(o0)
        fx, fy, cx, cy = self.intrinsics
        self._renderer = TagRenderer(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height,
                                     tag_id=tag_id, noise_std=noise_std, seed=seed)

    def restart(self, o0: np.ndarray, *, seed_offset: int = 0) -> None:
        """Start a new task: the robot at rest at o0 = [x, y, θ, v, w] before a tag placed accordingly."""
        self.plant = Plant(self._config, o0, seed=self._seed + seed_offset)
        self.corners_world = tag_corners(self.plant.feature_world, size=self._tag_size,
                                         facing=np.array([-1.0, 0.0, 0.0]), up=np.array([0.0, 0.0, 1.0]))

    def step(self, u: np.ndarray, dt: float) -> None:
        """Apply the desired [v_d m/s, w_d rad/s] for dt [s]."""
        self.plant.step(np.asarray(u, dtype=float), dt)

    def corners_camera(self) -> np.ndarray:
        """(4, 3) tag corners in the camera frame (left, up, forward) [m]."""
        return self.plant.points_in_camera(self.corners_world)

    def tag_in_view(self) -> bool:
        """Whether the tag's four corners project into the image (in front of the camera), i.e. whether
        a detector can find it; a frame without it has no feature, and no command, to wait for."""
        corners = self.corners_camera()
        if np.any(corners[:, 2] <= 0.0):
            return False
        pixels = camera.normalised_to_pixels(camera.project(corners), *self.intrinsics)
        width, height = self.size
        return bool(np.all((pixels >= 0.0) & (pixels <= (width - 1, height - 1))))

    def image(self) -> np.ndarray:
        """(height, width, 3) uint8 RGB camera image; black when the tag is behind the camera."""
        corners = self.corners_camera()
        if np.any(corners[:, 2] <= 0.0):
            return np.zeros((self.size[1], self.size[0], 3), np.uint8)
        return self._renderer.render(corners)

    def camera_info(self) -> dict:
        """CameraInfo fields (distortion-free pinhole, plumb_bob)."""
        fx, fy, cx, cy = self.intrinsics
        return {'width': self.size[0], 'height': self.size[1], 'distortion_model': 'plumb_bob',
                'd': [0.0] * 5, 'k': [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                'r': [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                'p': [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]}
