"""The simulated robot without ROS: the core plant, a tag36h11 marker around its feature point, a camera."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from gpmpc_ros.core import camera
from gpmpc_ros.core.plant import Plant, PlantConfig, sustaining_command
from gpmpc_ros.perception.render import TagRenderer, tag_corners

#: [m/s, rad/s] larger commands are bad messages (no base follows them; the pose would overflow), and
#: larger initial velocities implausible on a plant without a saturation
MAX_COMMAND = 100.0
#: [rad] largest |θ| of a start, as gyro_node's initial_heading
MAX_HEADING = 2.0 * math.pi
#: [px] shortest side of the tag's image at a start: with quad_decimate 2 (perception's default) the
#: detector found the 0.16 m tag from ~15 px (at 14.5 px square-on, not at 12.6 px turned by π/6)
MIN_TAG_SIDE_PX = 16.0
#: Real time: the plant is stepped by at most this many frame periods at once (a frame late by more
#: is a pause of the robot, not a jump across the image)
MAX_STEP_PERIODS = 4


def real_time_step(elapsed_ns: int, period_ns: int) -> tuple[int, str | None]:
    """The step [ns] of a real-time frame `elapsed_ns` after the previous one, and why it is not that, if so.

    Returns (0, reason) when the clock did not advance (a frame would repeat a stamp), the elapsed time
    capped at `MAX_STEP_PERIODS` frame periods, and a reason for any frame late by more than a period.
    """
    if elapsed_ns <= 0:
        return 0, f'the clock went back by {-elapsed_ns / 1e6:.1f} ms: frame skipped'
    step_ns = min(elapsed_ns, MAX_STEP_PERIODS * period_ns)
    if elapsed_ns <= 2 * period_ns:
        return step_ns, None
    capped = f', the plant stepped {step_ns / 1e6:.1f} ms only' if step_ns < elapsed_ns else ''
    return step_ns, (f'frame {elapsed_ns / 1e6:.1f} ms after the previous one (period {period_ns / 1e6:.1f} ms)'
                     f'{capped}: the machine is too slow for frame_rate')


def _check_finite(name: str, values: np.ndarray) -> None:
    if not np.all(np.isfinite(values)):
        raise ValueError(f'parameter {name}: non-finite entries in {np.ravel(values).tolist()}')


def check_initial_state(name: str, values: Sequence[float], config: PlantConfig) -> np.ndarray:
    """`values` as the start o0 = [x_i, y_i, θ, v, w], or a ValueError naming `name` and what it takes.

    θ [rad] is limited to ±`MAX_HEADING`; v [m/s] and w [rad/s] to velocities the plant's actuator chain can
    hold (`plant.sustaining_command`: within scale × saturation, not inside scale × deadband), and to
    ±`MAX_COMMAND`. [x_i, y_i] are `check_in_image`'s.
    """
    o0 = np.asarray(values, dtype=float)
    if o0.shape != (5,):
        raise ValueError(f'parameter {name} must have 5 entries [x_i, y_i, theta, v, w], got {o0.tolist()}')
    _check_finite(name, o0)
    for label, value, limit in (('theta [rad]', o0[2], MAX_HEADING), ('v [m/s]', o0[3], MAX_COMMAND),
                                ('w [rad/s]', o0[4], MAX_COMMAND)):
        if abs(value) > limit:
            raise ValueError(f'parameter {name}: {label} = {value:g} beyond ±{limit:g}')
    for index, channel in ((3, config.linear), (4, config.angular)):
        try:
            sustaining_command(channel, o0[index], index)
        except ValueError as exc:
            raise ValueError(f'parameter {name}: {exc}') from None
    return o0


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
    _check_finite(name, xy)
    inside = ((xy[:, 0] >= x_range[0]) & (xy[:, 0] <= x_range[1]) & (xy[:, 1] > 0.0)
              & (xy[:, 1] >= y_range[0]) & (xy[:, 1] <= y_range[1]))
    if not np.all(inside):
        raise ValueError(f'parameter {name}: point(s) {xy[~inside].tolist()} outside the {width}x{height} image, '
                         f'expected x_i in [{x_range[0]:.4g}, {x_range[1]:.4g}] and y_i in '
                         f'{"(" if y_range[0] == 0.0 else "["}{y_range[0]:.4g}, {y_range[1]:.4g}] '
                         '(ahead of the camera)')


def check_tag_views(name: str, sim: SimRobot, starts: np.ndarray) -> list[str]:
    """A ValueError naming `name` unless from each start o0 of `starts` (N, 5) `sim` images its tag wholly
    (`SimRobot.view_problem`); returns a warning for each start whose tag is smaller than perception
    detects at its default `quad_decimate` (`MIN_TAG_SIDE_PX`).

    The centre inside the image (`check_in_image`) is not enough: from [0.53, 0.07] a corner was out of
    it, from [0.0, 0.01] the tag (20 m away) was 5 px across; either way no feature, no command, for good.
    A small tag only warns: a perception_node at quad_decimate 1, or a test of the sim alone in a small
    image, has its use for it.
    """
    warnings = []
    for o0 in np.reshape(starts, (-1, 5)):
        where = f'parameter {name}: from [x_i, y_i] = [{o0[0]:g}, {o0[1]:g}] at theta {o0[2]:.4g} rad'
        problem = sim.view_problem(o0)
        if problem is not None:
            raise ValueError(f'{where} {problem}')
        side = sim.tag_side_px(o0)
        if side < MIN_TAG_SIDE_PX:
            warnings.append(f'{where} the tag (tag_size {sim.tag_size:g} m, {sim.plant.config.y_c / o0[1]:.3g} m '
                            f'away) is {side:.1f} px across, below the {MIN_TAG_SIDE_PX:g} px perception detects at '
                            'quad_decimate 2: no feature will come (a larger y_i or tag_size)')
    return warnings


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
        self.corners_world = self._tag_world(self.plant)

    def _tag_world(self, plant: Plant) -> np.ndarray:
        """(4, 3) world corners of the tag around `plant`'s feature point [m]."""
        return tag_corners(plant.feature_world, size=self._tag_size, facing=np.array([-1.0, 0.0, 0.0]),
                           up=np.array([0.0, 0.0, 1.0]))

    def step(self, u: np.ndarray, dt: float) -> None:
        """Apply the desired [v_d m/s, w_d rad/s] for dt [s]."""
        self.plant.step(np.asarray(u, dtype=float), dt)

    def corners_camera(self) -> np.ndarray:
        """(4, 3) tag corners in the camera frame (left, up, forward) [m]."""
        return self.plant.points_in_camera(self.corners_world)

    def _tag_pixels(self, corners_camera: np.ndarray) -> np.ndarray | None:
        """(4, 2) pixels of camera-frame corners; None when one is not in front of the camera."""
        if np.any(corners_camera[:, 2] <= 0.0):
            return None
        return camera.normalised_to_pixels(camera.project(corners_camera), *self.intrinsics)

    def _in_image(self, pixels: np.ndarray | None) -> bool:
        width, height = self.size
        return pixels is not None and bool(np.all((pixels >= 0.0) & (pixels <= (width - 1, height - 1))))

    def tag_in_view(self) -> bool:
        """Whether the tag's four corners project into the image (in front of the camera), i.e. whether
        a detector can find it; a frame without it has no feature, and no command, to wait for."""
        return self._in_image(self._tag_pixels(self.corners_camera()))

    @property
    def tag_size(self) -> float:
        """Side of the tag's black square [m]."""
        return self._tag_size

    def _start_pixels(self, o0: np.ndarray) -> np.ndarray | None:
        """The tag's corner pixels (4, 2) from the start o0 = [x, y, θ, v, w]; None behind the camera."""
        plant = Plant(self._config, o0, seed=self._seed)
        return self._tag_pixels(plant.points_in_camera(self._tag_world(plant)))

    def view_problem(self, o0: np.ndarray) -> str | None:
        """Why the tag is not wholly in the image from the start o0 = [x, y, θ, v, w]; None if it is.
        The current task is left as it is."""
        pixels = self._start_pixels(o0)
        width, height = self.size
        if not self._in_image(pixels):
            where = 'behind the camera' if pixels is None else f'corners at {np.round(pixels, 1).tolist()} px'
            return (f'the tag (tag_size {self._tag_size:g} m) is not wholly in the {width}x{height} image '
                    f'({where}), expected its corners in [0, {width - 1}] x [0, {height - 1}] px')
        return None

    def tag_side_px(self, o0: np.ndarray) -> float:
        """The tag's shortest imaged side [px] from the start o0, which `view_problem` found in view."""
        pixels = self._start_pixels(o0)
        return float(np.min(np.linalg.norm(pixels - np.roll(pixels, 1, axis=0), axis=1)))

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
