"""CameraInfo model: validation, undistortion inverts each distortion model, paper axis signs."""
import cv2
import numpy as np
import pytest

from gpmpc_ros.perception.camera_model import CameraModel

K = [615.0, 0.0, 320.0, 0.0, 612.0, 240.0, 0.0, 0.0, 1.0]
DISTORTIONS = {
    'plumb_bob': [0.12, -0.25, 0.001, -0.002, 0.08],
    'rational_polynomial': [0.1, -0.2, 0.001, 0.002, 0.05, 0.02, -0.01, 0.01],
    'equidistant': [0.05, -0.02, 0.01, -0.003],
}


def _distort(points_3d: np.ndarray, model: str) -> np.ndarray:
    k, d = np.reshape(K, (3, 3)), np.array(DISTORTIONS[model])
    zero = np.zeros(3)
    if model == 'equidistant':
        pixels, _ = cv2.fisheye.projectPoints(points_3d.reshape(-1, 1, 3), zero, zero, k, d)
    else:
        pixels, _ = cv2.projectPoints(points_3d, zero, zero, k, d)
    return pixels.reshape(-1, 2)


@pytest.mark.parametrize('model', list(DISTORTIONS))
def test_undistort_inverts_the_distortion(model):
    # OpenCV optical frame (x right, y down) here: this tests pixels, not the paper's axes
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), np.ones(50)])
    camera = CameraModel.from_camera_info(k=K, d=DISTORTIONS[model], distortion_model=model)
    pinhole = points[:, :2] * [K[0], K[4]] + [K[2], K[5]]
    np.testing.assert_allclose(camera.undistort(_distort(points, model)), pinhole, atol=1e-3)


@pytest.mark.parametrize('d, model', [([], ''), ([0.0] * 5, 'plumb_bob'), ([0.0] * 5, 'unknown_model')])
def test_no_distortion_leaves_pixels(d, model):
    camera = CameraModel.from_camera_info(k=np.reshape(K, (3, 3)), d=d, distortion_model=model)
    pixels = np.array([[10.5, 20.0], [600.0, 470.25]])
    np.testing.assert_array_equal(camera.undistort(pixels), pixels)


@pytest.mark.parametrize('pixel, expected_signs', [((400.0, 240.0), (-1, 0)), ((200.0, 240.0), (1, 0)),
                                                   ((320.0, 100.0), (0, 1)), ((320.0, 400.0), (0, -1))])
def test_normalised_axes_point_left_and_up(pixel, expected_signs):
    xy = CameraModel.from_camera_info(k=K, d=[], distortion_model='').to_normalised(np.array(pixel))
    np.testing.assert_array_equal(np.sign(xy), expected_signs)


@pytest.mark.parametrize('k, d, model, message', [
    (K[:8], [], '', 'k must have 9'),
    ([np.nan] + K[1:], [], '', 'k has non-finite'),
    ([0.0] + K[1:], [], '', 'focal lengths must be > 0'),
    (K[:4] + [-612.0] + K[5:], [], '', 'focal lengths must be > 0'),
    (K[:1] + [2.0] + K[2:], [], '', r'k must be \[\[fx, 0, cx\]'),
    (K[:8] + [0.0], [], '', r'k must be \[\[fx, 0, cx\]'),
    (K, [0.1, np.inf, 0, 0, 0], 'plumb_bob', 'd has non-finite'),
    (K, [0.1, 0.0, 0.0], 'plumb_bob', 'd has 3 coefficients'),
    (K, [0.1] * 5, 'equidistant', 'd has 5 coefficients'),
    (K, [0.1] * 5, 'kannala', 'distortion_model'),
])
def test_invalid_camera_info_names_the_field(k, d, model, message):
    with pytest.raises(ValueError, match=message):
        CameraModel.from_camera_info(k=k, d=d, distortion_model=model)


@pytest.mark.parametrize('k, size, message', [
    ([1e300] + K[1:], (640, 480), r'k focal lengths fx=1e\+300, fy=612 px implausible, expected both in \[1, 100000\]'),
    ([1e-300] + K[1:], (640, 480), r'k focal lengths fx=1e-300, .* expected both in \[1, 100000\]'),
    (K[:4] + [2e5] + K[5:], (640, 480), 'k focal lengths'),
    (K[:2] + [700.0] + K[3:], (640, 480), r'k principal point cx=700, cy=240 px outside the 640x480 image, '
                                          r'expected cx in \[0, 640\] and cy in \[0, 480\]'),
    (K[:5] + [-1.0] + K[6:], (640, 480), 'k principal point'),
])
def test_an_implausible_k_is_refused_naming_it_and_the_range(k, size, message):
    """fx 1e300 gave a finite but wrong feature (0.0, 0.05) for (0.1, 0.05); fx 1e-300 non-finite ones."""
    with pytest.raises(ValueError, match=message):
        CameraModel.from_camera_info(k=k, d=[], distortion_model='', width=size[0], height=size[1])


FULL = (1280, 960)   # [px] the full resolution K is in


@pytest.mark.parametrize('binning, roi, image_size', [
    ((0, 0), (0, 0, 0, 0), FULL),                    # REP 104: 0 = no binning, an all-zero roi = the full image
    ((2, 2), (0, 0, 0, 0), (640, 480)),
    ((1, 1), (100, 50, 400, 300), (400, 300)),
    ((2, 4), (100, 52, 400, 300), (200, 75)),
])
def test_binned_and_roi_pixels_map_to_full_resolution(binning, roi, image_size):
    """Binning and roi were ignored: every binned frame skipped as of another size, an roi's features wrong."""
    k = [1215.0, 0.0, 640.0, 0.0, 1212.0, 480.0, 0.0, 0.0, 1.0]
    camera_model = CameraModel.from_camera_info(k=k, d=[], distortion_model='', width=FULL[0], height=FULL[1],
                                                binning_x=binning[0], binning_y=binning[1], roi=roi)
    assert camera_model.image_size == image_size
    pixels = np.array([[0.0, 0.0], [10.5, 20.25]])
    full = pixels * np.maximum(binning, 1) + roi[:2]
    full_model = CameraModel.from_camera_info(k=k, d=[], distortion_model='')
    np.testing.assert_array_equal(camera_model.to_normalised(pixels), full_model.to_normalised(full))


@pytest.mark.parametrize('binning, roi, message', [
    ((1, 1), (1000, 0, 400, 300), r'roi \(x_offset 1000, y_offset 0, width 400, height 300\) px not inside the 1280x960'),
    ((1, 1), (10, 10, 0, 0), 'roi .* not inside'),
    ((2000, 1), (0, 0, 0, 0), 'binning_x 2000, binning_y 1 leave no pixel of the 1280x960 px roi'),
])
def test_an_impossible_binning_or_roi_is_refused_naming_it(binning, roi, message):
    with pytest.raises(ValueError, match=message):
        CameraModel.from_camera_info(k=[1215.0, 0.0, 640.0, 0.0, 1212.0, 480.0, 0.0, 0.0, 1.0], d=[],
                                     distortion_model='', width=FULL[0], height=FULL[1], binning_x=binning[0],
                                     binning_y=binning[1], roi=roi)
