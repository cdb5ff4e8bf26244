"""Rendered tags round-trip through detection: feature = projected centre, corners in order."""
import numpy as np
import pytest

from gpmpc_ros.core import camera
from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.image import array_to_image
from gpmpc_ros.perception.pipeline import perceive
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
from gpmpc_ros.perception.tags import APRILTAG_PIXEL_OFFSET, TagDetector

UP = np.array([0.0, 1.0, 0.0])
TOWARDS_CAMERA = np.array([0.0, 0.0, -1.0])
CAMERA = CameraModel.pinhole(**PAPER_INTRINSICS)
FX = PAPER_INTRINSICS['fx']
# (centre [m] in the camera frame: x left, y up, z forward; facing); u, v of the nearest corner noted
POSES = {
    'frontal': ((0.0, 0.0, 1.0), TOWARDS_CAMERA),
    'far': ((0.1, 0.05, 3.0), TOWARDS_CAMERA),
    'near': ((0.0, 0.0, 0.35), TOWARDS_CAMERA),
    'yawed': ((0.2, 0.1, 1.2), (0.6, 0.0, -1.0)),
    'pitched': ((-0.2, -0.1, 1.0), (0.0, -0.5, -1.0)),
    'rolled': ((0.05, 0.05, 1.0), TOWARDS_CAMERA),
    'left edge': ((0.44, 0.0, 1.0), TOWARDS_CAMERA),      # corner u ~ 9 px
    'right edge': ((-0.43, 0.0, 1.0), TOWARDS_CAMERA),    # corner u ~ 635 px
    'top edge': ((0.0, 0.31, 1.0), TOWARDS_CAMERA),       # corner v ~ 7 px
    'bottom edge': ((0.0, -0.3, 1.0), TOWARDS_CAMERA),    # corner v ~ 474 px
}
SIZE = 0.16  # [m]


def _corners(name: str) -> np.ndarray:
    centre, facing = POSES[name]
    up = np.array([0.5, 1.0, 0.0]) if name == 'rolled' else UP
    return tag_corners(np.array(centre), size=SIZE, facing=np.array(facing), up=up)


@pytest.mark.parametrize('quad_decimate', [1.0, 2.0])
@pytest.mark.parametrize('name', list(POSES))
def test_feature_is_the_projected_centre(name, quad_decimate):
    corners = _corners(name)
    image = array_to_image(TagRenderer(**PAPER_INTRINSICS, tag_id=5).render(corners))
    feature = perceive(image, detector=TagDetector(quad_decimate=quad_decimate), camera=CAMERA, tag_id=5)
    assert feature is not None
    centre = camera.project(np.array(POSES[name][0]))
    assert np.max(np.abs(feature.feature - centre)) * FX < 0.3  # [px]
    # corner i of tag_corners is corner i of the detector
    assert np.max(np.abs(feature.corners - camera.project(corners))) * FX < 0.5  # [px]


def test_detector_pixels_are_half_a_pixel_off_opencv():
    """The AprilTag library's pixel centres sit at +0.5: measure the mean offset over poses.

    Single corners scatter by about 0.25 px around it (the edge fit on interpolated edges).
    """
    renderer, detector = TagRenderer(**PAPER_INTRINSICS), TagDetector(quad_decimate=1.0)
    offsets = []
    for name in POSES:
        corners = _corners(name)
        detected = detector.detect(renderer.render(corners)[..., 0].copy()).corners[0]
        offsets.append(detected - camera.normalised_to_pixels(camera.project(corners), **PAPER_INTRINSICS))
    np.testing.assert_allclose(np.mean(offsets, axis=(0, 1)), APRILTAG_PIXEL_OFFSET, atol=0.1)


@pytest.mark.parametrize('tag_id', [0, 1, 42, 586])
def test_every_id_decodes(tag_id):
    detections = TagDetector().detect(TagRenderer(**PAPER_INTRINSICS, tag_id=tag_id).render(
        _corners('frontal'))[..., 0].copy())
    assert detections.ids.tolist() == [tag_id]


def test_tag_out_of_view_renders_the_background():
    behind_the_left_edge = tag_corners(np.array([2.0, 0.0, 1.0]), size=SIZE, facing=TOWARDS_CAMERA, up=UP)
    image = TagRenderer(**PAPER_INTRINSICS, wall=150, floor=100).render(behind_the_left_edge)
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    assert set(np.unique(image)) == {100, 150}


def test_noise_changes_per_frame_and_repeats_with_the_seed():
    corners = _corners('frontal')
    first, second = (TagRenderer(**PAPER_INTRINSICS, noise_std=3.0, seed=1) for _ in range(2))
    frames = [first.render(corners), first.render(corners)]
    assert not np.array_equal(frames[0], frames[1])
    np.testing.assert_array_equal(second.render(corners), frames[0])


@pytest.mark.parametrize('centre, facing, up', [((1.0, 2.0, 3.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
                                                ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
                                                ((0.5, 0.0, 0.2), (1.0, 1.0, 0.0), (0.3, 0.1, 1.0))])
def test_tag_corners_form_a_square_facing_the_given_way(centre, facing, up):
    corners = tag_corners(np.array(centre), size=0.2, facing=np.array(facing), up=np.array(up))
    np.testing.assert_allclose(corners.mean(axis=0), centre, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1), 0.2)
    np.testing.assert_allclose(np.linalg.norm(corners[0] - corners[2]), 0.2 * np.sqrt(2))
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[1])  # top edge leftwards, then down
    np.testing.assert_allclose(normal / np.linalg.norm(normal), np.array(facing) / np.linalg.norm(facing),
                               atol=1e-12)
    assert np.dot(corners[0] - corners[3], up) > 0  # top-right above bottom-right


@pytest.mark.parametrize('kwargs, message', [
    (dict(size=0.0, facing=TOWARDS_CAMERA, up=UP), 'size'),
    (dict(size=0.1, facing=TOWARDS_CAMERA, up=-TOWARDS_CAMERA), 'up'),
    (dict(size=0.1, facing=np.zeros(3), up=UP), 'up'),
])
def test_tag_corners_rejects_bad_placement(kwargs, message):
    with pytest.raises(ValueError, match=message):
        tag_corners(np.zeros(3), **kwargs)


@pytest.mark.parametrize('corners, message', [
    (np.zeros((3, 3)), 'shape'), (np.full((4, 3), np.nan), 'finite'),
    (tag_corners(np.array([0.0, 0.0, 0.05]), size=0.16, facing=np.array([1.0, 0.0, 0.0]), up=UP), 'z must be > 0'),
])
def test_render_rejects_bad_corners(corners, message):
    with pytest.raises(ValueError, match=message):
        TagRenderer(**PAPER_INTRINSICS).render(corners)


@pytest.mark.parametrize('kwargs, message', [(dict(fx=-607.5), 'focal'), (dict(tag_id=587), 'tag_id'),
                                             (dict(width=0), 'width'), (dict(noise_std=-1.0), 'noise_std')])
def test_renderer_rejects_bad_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TagRenderer(**{**PAPER_INTRINSICS, **kwargs})


def test_perception_runs_opencv_on_one_thread():
    import cv2

    import gpmpc_ros.perception  # noqa: F401  (sets it on import)
    assert cv2.getNumThreads() == 1
