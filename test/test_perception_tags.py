"""Tag selection, quad geometry, and the feature through each CameraInfo distortion model."""
import cv2
import numpy as np
import pytest

from gpmpc_ros.core import camera
from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
from gpmpc_ros.perception.tags import (APRILTAG_PIXEL_OFFSET, Detections, TagDetector, TagTracker, finder,
                                       quad_area, quad_centre, select_tag, tag_feature)

UP = np.array([0.0, 1.0, 0.0])
K = np.array([[615.0, 0.0, 320.0], [0.0, 612.0, 240.0], [0.0, 0.0, 1.0]])
DISTORTIONS = {
    '': [],
    'plumb_bob': [0.12, -0.25, 0.001, -0.002, 0.08],
    'rational_polynomial': [0.1, -0.2, 0.001, 0.002, 0.05, 0.02, -0.01, 0.01],
    'equidistant': [0.05, -0.02, 0.01, -0.003],
}
POSES = [((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),
         ((0.3, 0.1, 0.8), (0.8, 0.0, -1.0)),    # strongly yawed
         ((-0.35, -0.2, 1.2), (0.0, 0.7, -1.0))]  # strongly pitched


def _detections(corners: np.ndarray, ids: list[int]) -> Detections:
    corners = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    return Detections(ids=np.array(ids), corners=corners, centers=corners.mean(axis=1),
                      decision_margins=np.full(len(ids), 50.0))


@pytest.mark.parametrize('centre, facing', POSES)
def test_quad_centre_is_the_projected_centre_and_the_corner_mean_is_not(centre, facing):
    corners = tag_corners(np.array(centre), size=0.3, facing=np.array(facing), up=UP)
    projected = camera.project(corners)
    np.testing.assert_allclose(quad_centre(projected), camera.project(np.array(centre)), atol=1e-12)
    if facing != (0.0, 0.0, -1.0):
        assert np.linalg.norm(projected.mean(axis=0) - camera.project(np.array(centre))) > 1e-3


@pytest.mark.parametrize('model', list(DISTORTIONS))
@pytest.mark.parametrize('centre, facing', POSES)
def test_feature_of_distorted_corners_is_the_projected_centre(model, centre, facing):
    corners = tag_corners(np.array(centre), size=0.16, facing=np.array(facing), up=UP)
    optical = corners * [-1.0, -1.0, 1.0]  # OpenCV's optical frame: x right, y down
    d = np.array(DISTORTIONS[model])
    if model == 'equidistant':
        pixels, _ = cv2.fisheye.projectPoints(optical.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)
    else:
        pixels, _ = cv2.projectPoints(optical, np.zeros(3), np.zeros(3), K, d)
    detections = _detections(pixels.reshape(4, 2) + APRILTAG_PIXEL_OFFSET, [7])
    model_ = CameraModel.from_camera_info(k=K, d=d, distortion_model=model)
    feature = tag_feature(detections, model_, tag_id=7)
    assert feature.tag_id == 7
    np.testing.assert_allclose(feature.feature, camera.project(np.array(centre)), atol=1e-5)
    np.testing.assert_allclose(feature.corners, camera.project(corners), atol=1e-5)


SQUARE = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)


def test_quad_area():
    np.testing.assert_allclose(quad_area(np.stack([SQUARE, 3 * SQUARE[::-1]])), [1.0, 9.0])


@pytest.mark.parametrize('ids, tag_id, expected', [
    ([4, 2, 4], 4, 2),     # the larger of the two 4s
    ([4, 2, 4], 2, 1),
    ([4, 2, 4], -1, 2),    # the largest of all
    ([4, 2, 4], 9, None),
    ([], -1, None),
])
def test_select_tag(ids, tag_id, expected):
    sizes = [1.0, 0.5, 2.0][:len(ids)]
    detections = _detections([SQUARE * s for s in sizes], ids)
    assert select_tag(detections, tag_id=tag_id) == expected


def test_no_detection_no_feature():
    camera_model = CameraModel.from_camera_info(k=K, d=[], distortion_model='')
    assert tag_feature(_detections(np.zeros((0, 4, 2)), []), camera_model) is None


def test_blank_image_gives_empty_arrays():
    detections = TagDetector().detect(np.full((48, 64), 128, np.uint8))
    assert len(detections) == 0
    assert detections.corners.shape == (0, 4, 2) and detections.centers.shape == (0, 2)


@pytest.mark.parametrize('options, message', [
    (dict(family='tag99h99'), 'family'), (dict(nthreads=0), 'nthreads'),
    (dict(quad_decimate=0.5), 'quad_decimate'), (dict(quad_sigma=-1.0), 'quad_sigma'),
])
def test_bad_detector_options_name_the_option(options, message):
    with pytest.raises(ValueError, match=message) as error:
        TagDetector(**options)
    assert '\n' not in str(error.value)   # a node prints it as its one start-up error line


@pytest.mark.parametrize('grey', [np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32),
                                  np.zeros((0, 4), np.uint8)])
def test_detect_rejects_non_grey_images(grey):
    with pytest.raises(ValueError, match='grey'):
        TagDetector().detect(grey)


def _frame(centre, tag_id=0):
    from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
    corners = tag_corners(np.array(centre, dtype=float), size=0.16, facing=np.array([0.0, 0.0, -1.0]),
                          up=np.array([0.0, 1.0, 0.0]))
    return TagRenderer(**PAPER_INTRINSICS, tag_id=tag_id, noise_std=2.0).render(corners)[..., 1].copy()


def test_tracker_finds_what_the_whole_frame_search_finds_and_then_searches_a_window():
    tracker, detector = TagTracker(TagDetector(), tag_id=0), TagDetector()
    for x in np.linspace(0.1, 0.0, 6):  # the tag drifts across the view
        grey = _frame((x, 0.05, 1.0))
        tracked, whole = tracker.detect(grey), detector.detect(grey)
        assert list(tracked.ids) == list(whole.ids) == [0]
        assert np.max(np.abs(tracked.corners - whole.corners)) < 0.3  # [px] same pixels, other threshold tiles
        r0, r1, c0, c1 = tracker.window
        assert (r1 - r0) * (c1 - c0) < 0.25 * grey.size
        assert np.all(tracked.corners.min(axis=1) >= (c0, r0)) and np.all(tracked.corners.max(axis=1) <= (c1, r1))


def test_tracker_searches_the_whole_frame_when_the_tag_left_the_window_or_the_view():
    tracker = TagTracker(TagDetector(), tag_id=0)
    assert len(tracker.detect(_frame((0.25, 0.1, 1.0)))) == 1
    jumped = tracker.detect(_frame((-0.25, -0.1, 1.0)))          # far outside the last window
    assert len(jumped) == 1 and jumped.corners[0, :, 0].min() > 320
    assert len(tracker.detect(np.full((480, 640), 128, np.uint8))) == 0 and tracker.window is None
    assert len(tracker.detect(_frame((0.0, 0.0, 1.0)))) == 1 and tracker.window is not None


def test_tracker_follows_only_its_tag_and_rejects_a_bad_margin():
    tracker = TagTracker(TagDetector(), tag_id=7)
    assert len(tracker.detect(_frame((0.0, 0.0, 1.0), tag_id=3))) == 1 and tracker.window is None
    with pytest.raises(ValueError, match='margin'):
        TagTracker(TagDetector(), margin=0.0)


@pytest.mark.parametrize('family, options, message', [
    ('tag36h11', {'tag_id': -2, 'roi_margin': 0.5},
     r'tag_id: tag36h11 has ids 0 to 586, expected an integer in \[-1, 586\] \(-1 = the largest tag\), got -2'),
    ('tag36h11', {'tag_id': 1.0, 'roi_margin': 0.5}, r'tag_id: .* expected an integer in \[-1, 586\] .*, got 1\.0'),
    ('tag36h11', {'tag_id': 587, 'roi_margin': 0.5}, r'tag_id: tag36h11 has ids 0 to 586, .*, got 587'),
    ('tag16h5', {'tag_id': 30, 'roi_margin': 0.5}, r'tag_id: tag16h5 has ids 0 to 29, .*, got 30'),  # accepted before
    ('tag36h11', {'tag_id': 0, 'roi_margin': -0.1},
     r'roi_margin: must be >= 0 \(0 = the whole frame every time\), got -0\.1'),
    ('tag36h11', {'tag_id': 0, 'roi_margin': float('nan')}, r'roi_margin: must be >= 0 .*, got nan'),
    ('tag36h11', {'tag_id': 0, 'roi_margin': '1'}, r"roi_margin: must be >= 0 .*, got '1'"),
])
def test_finder_refuses_what_perception_node_refuses(family, options, message):
    with pytest.raises(ValueError, match=message):
        finder(TagDetector(family=family), **options)


@pytest.mark.parametrize('family, ids', [('tag36h11', 587), ('tag16h5', 30), ('tag25h9', 35),
                                         ('tagStandard41h12', 2115)])
def test_the_tag_id_range_follows_the_family(family, ids):
    """tag36h11's 0 to 586 held for every family: tagStandard41h12's id 1000 was refused, tag16h5's 100 taken."""
    detector = TagDetector(family=family)
    assert detector.id_count == ids
    for tag_id in (-1, 0, ids - 1):
        finder(detector, tag_id=tag_id, roi_margin=0.0)
    with pytest.raises(ValueError, match=rf'^tag_id: {family} has ids 0 to {ids - 1}'):
        finder(detector, tag_id=ids, roi_margin=0.0)


HD = dict(fx=910.0, fy=910.0, cx=640.0, cy=360.0, width=1280, height=720)   # a D435's 1280x720 profile
QVGA = dict(fx=303.75, fy=303.1, cx=162.75, cy=121.9, width=320, height=240)


@pytest.mark.parametrize('first, then', [(HD, dict(PAPER_INTRINSICS)), (HD, QVGA), (dict(PAPER_INTRINSICS), HD)],
                         ids=['1280x720-640x480', '1280x720-320x240', '640x480-1280x720'])
def test_tracker_searches_an_image_of_another_size_whole(first, then):
    """After one 1280x720 frame its window, cut out of each 640x480 frame after it, was empty: an error each."""
    def grey(intrinsics, centre):
        corners = tag_corners(np.array(centre), size=0.16, facing=np.array([0.0, 0.0, -1.0]), up=UP)
        return TagRenderer(**intrinsics, tag_id=0, noise_std=2.0).render(corners)[..., 1].copy()

    tracker = TagTracker(TagDetector(), tag_id=0)
    assert len(tracker.detect(grey(first, (-0.4, 0.03, 1.0)))) == 1   # tag on the right: u ~ 1000 px at 1280x720
    image = grey(then, (0.05, 0.03, 0.8))
    found = tracker.detect(image)
    assert list(found.ids) == [0]
    np.testing.assert_allclose(found.corners, TagDetector().detect(image).corners, atol=0.3)   # [px]
    r0, r1, c0, c1 = tracker.window
    assert r1 <= image.shape[0] and c1 <= image.shape[1]
