"""perceive on Image fields and the perception benchmark's report."""
import numpy as np
import pytest

from gpmpc_ros.core import camera
from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.image import array_to_image
from gpmpc_ros.perception.pipeline import perceive
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
from gpmpc_ros.perception.tags import TagDetector


@pytest.mark.parametrize('encoding, channels', [('rgb8', [0, 1, 2]), ('bgr8', [2, 1, 0]),
                                                ('rgba8', [0, 1, 2, 2]), ('mono8', 0)])
def test_perceive_follows_the_configured_tag(encoding, channels):
    centre = np.array([0.1, 0.05, 1.0])
    corners = tag_corners(centre, size=0.16, facing=np.array([0.0, 0.0, -1.0]), up=np.array([0.0, 1.0, 0.0]))
    rgb = TagRenderer(**PAPER_INTRINSICS, tag_id=3).render(corners)
    image = array_to_image(np.ascontiguousarray(rgb[..., channels]), encoding=encoding)
    kwargs = dict(detector=TagDetector(), camera=CameraModel.pinhole(**PAPER_INTRINSICS))
    feature = perceive(image, tag_id=3, **kwargs)
    np.testing.assert_allclose(feature.feature, camera.project(centre), atol=0.3 / PAPER_INTRINSICS['fx'])
    assert perceive(image, tag_id=4, **kwargs) is None


@pytest.mark.parametrize('size', [(320, 240), (1280, 720), (640, 240)])
def test_perceive_refuses_an_image_of_another_size_than_its_camera_info(size):
    """A K is in its calibration's pixels: a 320x240 frame with a 640x480 K gave (0.518, 0.236) for (0.500, 0.070)."""
    rgb = TagRenderer(**PAPER_INTRINSICS).render(tag_corners(np.array([0.1, 0.05, 1.0]), size=0.16,
                                                             facing=np.array([0.0, 0.0, -1.0]),
                                                             up=np.array([0.0, 1.0, 0.0])))
    image = array_to_image(rgb)
    kwargs = dict(detector=TagDetector(), camera=CameraModel.pinhole(**PAPER_INTRINSICS))
    assert perceive(image, image_size=(640, 480), **kwargs) is not None
    with pytest.raises(ValueError, match=f'image is 640x480 px, its camera_info {size[0]}x{size[1]}'):
        perceive(image, image_size=size, **kwargs)


@pytest.mark.parametrize('binning, roi', [((2, 2), (0, 0, 0, 0)), ((1, 1), (400, 300, 400, 300)),
                                          ((2, 2), (200, 100, 800, 600))])
def test_perceive_a_binned_or_cropped_image_by_its_full_resolution_k(binning, roi):
    """REP 104: K in full-resolution pixels, the image binned and cropped (a binned frame was skipped as
    '640x480 px, its camera_info 1280x960', a cropped one gave no feature)."""
    full = dict(fx=1215.0, fy=1212.4, cx=651.0, cy=487.6, width=1280, height=960)
    centre = np.array([0.1, 0.05, 1.0])
    corners = tag_corners(centre, size=0.16, facing=np.array([0.0, 0.0, -1.0]), up=np.array([0.0, 1.0, 0.0]))
    rgb = TagRenderer(**full).render(corners)
    x, y, w, h = roi if any(roi) else (0, 0, full['width'], full['height'])
    bx, by = binning
    crop = rgb[y:y + h, x:x + w].astype(float)
    binned = crop.reshape(h // by, by, w // bx, bx, 3).mean(axis=(1, 3)).round().astype(np.uint8)
    model = CameraModel.from_camera_info(k=[full['fx'], 0.0, full['cx'], 0.0, full['fy'], full['cy'], 0.0, 0.0, 1.0],
                                         d=[], distortion_model='plumb_bob', width=full['width'],
                                         height=full['height'], binning_x=bx, binning_y=by, roi=roi)
    feature = perceive(array_to_image(binned), detector=TagDetector(), camera=model, image_size=model.image_size)
    np.testing.assert_allclose(feature.feature, camera.project(centre), atol=max(binning) / full['fx'])
