"""Image buffers <-> arrays: every encoding, padded rows, both byte orders, bad buffers."""
import array
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from gpmpc_ros.perception.image import ENCODINGS, array_to_image, image_to_array, image_to_grey, message_fields

HEIGHT, WIDTH = 5, 7


def _pixels(encoding: str) -> np.ndarray:
    channels, dtype, _ = ENCODINGS[encoding]
    shape = (HEIGHT, WIDTH) if channels == 1 else (HEIGHT, WIDTH, channels)
    return np.random.default_rng(0).integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)


def _buffer(pixels: np.ndarray, *, padding: int, big_endian: bool) -> tuple[int, bytes]:
    """(step, data) of `pixels` with `padding` garbage bytes after each row."""
    rows = pixels.astype(pixels.dtype.newbyteorder('>' if big_endian else '<')).reshape(HEIGHT, -1)
    raw = np.frombuffer(rows.tobytes(), np.uint8).reshape(HEIGHT, -1)
    padded = np.hstack([raw, np.full((HEIGHT, padding), 0xAB, np.uint8)])
    return padded.shape[1], padded.tobytes()


@pytest.mark.parametrize('encoding', list(ENCODINGS))
@pytest.mark.parametrize('padding', [0, 3, 64])
@pytest.mark.parametrize('big_endian', [False, True])
def test_padded_rows_decode_to_the_pixels(encoding, padding, big_endian):
    pixels = _pixels(encoding)
    step, data = _buffer(pixels, padding=padding, big_endian=big_endian)
    fields = dict(height=HEIGHT, width=WIDTH, encoding=encoding, step=step, data=data, is_bigendian=big_endian)
    np.testing.assert_array_equal(image_to_array(**fields), pixels)
    conversion = ENCODINGS[encoding][2]
    if conversion is not None:
        expected = cv2.cvtColor(pixels, conversion)
    elif pixels.dtype == np.uint16:
        expected = (pixels >> 8).astype(np.uint8)
    else:
        expected = pixels
    grey = image_to_grey(**fields)
    assert grey.dtype == np.uint8 and grey.shape == (HEIGHT, WIDTH)
    np.testing.assert_array_equal(grey, expected)


@pytest.mark.parametrize('container', [bytes, bytearray, lambda b: array.array('B', b),
                                       lambda b: np.frombuffer(b, np.uint8), memoryview])
def test_any_byte_buffer_is_accepted(container):
    pixels = _pixels('rgb8')
    step, data = _buffer(pixels, padding=2, big_endian=False)
    grey = image_to_grey(height=HEIGHT, width=WIDTH, encoding='rgb8', step=step, data=container(data))
    np.testing.assert_array_equal(grey, cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY))


@pytest.mark.parametrize('encoding', list(ENCODINGS))
def test_array_to_image_round_trips(encoding):
    pixels = _pixels(encoding)
    fields = array_to_image(pixels, encoding=encoding)
    assert fields['step'] == pixels.nbytes // HEIGHT
    np.testing.assert_array_equal(image_to_array(**fields), pixels)


@pytest.mark.parametrize('encoding, shape, dtype', [('mono8', (HEIGHT, WIDTH), np.uint8),
                                                    ('mono16', (HEIGHT, WIDTH), np.uint16),
                                                    ('rgb8', (HEIGHT, WIDTH, 3), np.uint8),
                                                    ('rgba8', (HEIGHT, WIDTH, 4), np.uint8)])
def test_array_to_image_default_encoding(encoding, shape, dtype):
    assert array_to_image(np.zeros(shape, dtype))['encoding'] == encoding


def test_fields_build_a_sensor_msgs_image_and_back():
    image_type = pytest.importorskip('sensor_msgs.msg').Image
    pixels = _pixels('rgb8')
    message = image_type(**array_to_image(pixels))
    np.testing.assert_array_equal(image_to_array(**message_fields(message)), pixels)


GOOD = dict(height=HEIGHT, width=WIDTH, encoding='rgb8', step=WIDTH * 3, data=bytes(HEIGHT * WIDTH * 3))


@pytest.mark.parametrize('change, message', [
    (dict(encoding='yuv422'), 'encoding'),
    (dict(encoding='16UC1'), 'encoding'),
    (dict(data=bytes(HEIGHT * WIDTH * 3 - 1)), 'data has'),
    (dict(data=bytes(HEIGHT * WIDTH * 3 + 5)), 'data has'),
    (dict(step=WIDTH * 3 - 1, data=bytes(HEIGHT * (WIDTH * 3 - 1))), 'step 20 < width'),
    (dict(height=0, data=b''), 'height'),
    (dict(width=0), 'width'),
    (dict(step=0), 'step'),
    (dict(height=-1), 'height'),
    (dict(width=2.5), 'width'),
    (dict(data=list(range(HEIGHT * WIDTH * 3))), 'data must be'),
    (dict(data=np.zeros((HEIGHT, 2 * WIDTH * 3), np.uint8)[:, ::2]), 'data must be'),
])
def test_bad_buffers_name_the_field(change, message):
    with pytest.raises(ValueError, match=message):
        image_to_grey(**{**GOOD, **change})


@pytest.mark.parametrize('pixels, encoding, message', [
    (np.zeros((HEIGHT, WIDTH, 3), np.float32), 'rgb8', 'pixels: rgb8 needs'),
    (np.zeros((HEIGHT, WIDTH), np.uint8), 'rgb8', 'pixels: rgb8 needs'),
    (np.zeros((HEIGHT, WIDTH, 5), np.uint8), None, '5 channels'),
    (np.zeros((0, WIDTH), np.uint8), None, 'non-empty'),
    (np.zeros((HEIGHT, WIDTH), np.uint8), 'jpeg', 'encoding'),
])
def test_array_to_image_rejects_bad_arrays(pixels, encoding, message):
    with pytest.raises(ValueError, match=message):
        array_to_image(pixels, encoding=encoding)


def test_message_fields_reads_the_attributes():
    message = SimpleNamespace(**GOOD, is_bigendian=0)
    assert message_fields(message) == {**GOOD, 'is_bigendian': False}
